"""protocolscope: learn communication protocols with RIAL and DIAL, then open them up."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("protocolscope")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

from protocolscope.errors import ProtocolscopeError
from protocolscope.games import GAMES, Game, make_game
from protocolscope.mnist import load_mnist

__all__ = ["GAMES", "Game", "ProtocolscopeError", "__version__", "load_mnist", "make_game"]
