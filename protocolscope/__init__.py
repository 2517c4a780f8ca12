"""protocolscope: learn communication protocols with RIAL and DIAL, then open them up.

The names below load their module on first use, so that ``import protocolscope.analysis``
(or reading an :class:`Episodes` record) loads nothing of the model or the trainer.
"""

from __future__ import annotations

import importlib

from protocolscope.errors import ProtocolscopeError as ProtocolscopeError
from protocolscope.version import __version__ as __version__

#: public name -> the module that defines it
_EXPORTS = {
    "GAMES": "protocolscope.games",
    "Game": "protocolscope.games",
    "make_game": "protocolscope.games",
    "register": "protocolscope.games",
    "load_mnist": "protocolscope.games.mnist",
    "Episodes": "protocolscope.episodes",
    "TrainConfig": "protocolscope.config",
    "Checkpoint": "protocolscope.runs.checkpoint",
    "load_checkpoint": "protocolscope.runs.checkpoint",
    "evaluate": "protocolscope.execution.evaluate",
    "sample_episodes": "protocolscope.execution.play",
    "Callback": "protocolscope.training.callbacks",
    "TrainResult": "protocolscope.training.loop",
    "train": "protocolscope.training.loop",
    "train_population": "protocolscope.training.loop",
    "teach": "protocolscope.training.teach",
    "decentralised_agents": "protocolscope.interop.agents",
    "parallel_env": "protocolscope.interop.pettingzoo_env",  # needs the pettingzoo extra
}
#: subpackages reachable as attributes (``ps.analysis``) without an explicit import
_SUBPACKAGES = ("analysis", "games", "reports")

__all__ = sorted([*_EXPORTS, "ProtocolscopeError", "__version__"])


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value  # the next lookup is a plain attribute
        return value
    if name in _SUBPACKAGES:
        return importlib.import_module(f"protocolscope.{name}")
    raise AttributeError(f"module 'protocolscope' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*__all__, *_SUBPACKAGES])
