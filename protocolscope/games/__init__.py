"""The paper's games as batched engines, and :func:`make_game` to build one by name."""

from __future__ import annotations

from typing import Any

from protocolscope.errors import ProtocolscopeError
from protocolscope.games.base import Game, GameBatch, OptionSpec
from protocolscope.games.colour_digit import ColourDigit
from protocolscope.games.multi_step import MultiStep
from protocolscope.games.parity import Parity
from protocolscope.games.switch import Switch

GAMES: dict[str, type[Game]] = {
    cls.name: cls for cls in (Switch, ColourDigit, MultiStep, Parity)
}


def make_game(name: str, **options: Any) -> Game:
    """Build the game called ``name`` (see ``protocolscope games``) with ``options``."""
    if name not in GAMES:
        raise ProtocolscopeError(f"unknown game {name!r}; choose one of {', '.join(GAMES)}")
    cls = GAMES[name]
    known = {spec.name for spec in cls.options}
    unknown = sorted(set(options) - known)
    if unknown:
        allowed = ", ".join(sorted(known)) or "none"
        raise ProtocolscopeError(
            f"game {name!r} has no option {unknown[0]!r} (options: {allowed})"
        )
    return cls(**options)


__all__ = ["GAMES", "Game", "GameBatch", "OptionSpec", "make_game"]
