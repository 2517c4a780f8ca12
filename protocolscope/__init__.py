"""protocolscope: learn communication protocols with RIAL and DIAL, then open them up."""

from __future__ import annotations

from protocolscope.agents import decentralised_agents
from protocolscope.checkpoint import Checkpoint, load_checkpoint
from protocolscope.config import TrainConfig
from protocolscope.episodes import Episodes
from protocolscope.errors import ProtocolscopeError
from protocolscope.evaluate import evaluate
from protocolscope.games import GAMES, Game, make_game, register
from protocolscope.mnist import load_mnist
from protocolscope.play import sample_episodes
from protocolscope.train import TrainResult, train, train_population
from protocolscope.version import __version__

__all__ = [
    "GAMES",
    "Checkpoint",
    "Episodes",
    "Game",
    "ProtocolscopeError",
    "TrainConfig",
    "TrainResult",
    "__version__",
    "decentralised_agents",
    "evaluate",
    "load_checkpoint",
    "load_mnist",
    "make_game",
    "register",
    "sample_episodes",
    "train",
    "train_population",
]


def __getattr__(name: str):
    # ``protocolscope.analysis`` loads scikit-learn and matplotlib: import it on first use
    import importlib

    if name == "analysis":
        return importlib.import_module("protocolscope.analysis")
    if name == "parallel_env":  # needs the optional pettingzoo extra
        return importlib.import_module("protocolscope.pettingzoo_env").parallel_env
    raise AttributeError(f"module 'protocolscope' has no attribute {name!r}")
