"""protocolscope: learn communication protocols with RIAL and DIAL, then open them up."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("protocolscope")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

from protocolscope.checkpoint import Checkpoint, load_checkpoint
from protocolscope.config import TrainConfig
from protocolscope.episodes import Episodes, sample_episodes
from protocolscope.errors import ProtocolscopeError
from protocolscope.evaluate import evaluate
from protocolscope.games import GAMES, Game, make_game
from protocolscope.mnist import load_mnist
from protocolscope.train import TrainResult, train

__all__ = [
    "GAMES",
    "Checkpoint",
    "Episodes",
    "Game",
    "ProtocolscopeError",
    "TrainConfig",
    "TrainResult",
    "__version__",
    "evaluate",
    "load_checkpoint",
    "load_mnist",
    "make_game",
    "sample_episodes",
    "train",
]


def __getattr__(name: str):
    # ``protocolscope.analysis`` loads scikit-learn and matplotlib: import it on first use
    import importlib

    if name == "analysis":
        return importlib.import_module("protocolscope.analysis")
    if name == "parallel_env":  # needs the optional pettingzoo extra
        return importlib.import_module("protocolscope.pettingzoo_env").parallel_env
    raise AttributeError(f"module 'protocolscope' has no attribute {name!r}")
