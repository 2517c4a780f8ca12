"""How a game describes itself into an episode record (:class:`protocolscope.episodes.Episodes`).

A record made by playing holds the game's description (``describe_game`` in its
``meta``, the routing in ``received_from``, the features in ``features``), so reading
it never needs the game class.  :func:`describe_record` is the fallback for a record
that lacks them (a schema-1 file, a hand-built record naming a registered game): the
game derives them from the record's hidden state.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import TYPE_CHECKING, Any

import numpy as np

from protocolscope.errors import require
from protocolscope.games.base import Game

if TYPE_CHECKING:
    from protocolscope.episodes import Episodes


def derived_views(game: Game | None,
                  episodes: Episodes) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    """``features`` and ``received_from`` of a record, from its hidden state.

    ``game`` (the record's game, built with its options) derives them (``Game.features``
    and ``Game.received_from``; for the paper's games docs/games.md lists them).  No game,
    or a record without the state they need, gives ``({}, None)`` for what cannot be
    derived.
    """
    if game is None:
        return {}, None
    alive = np.asarray(episodes.alive, dtype=bool)
    state = episodes.state
    features = game.features(state, episodes.actions.shape)
    routing = game.received_from(state, alive, episodes.n_agents)
    return features, None if routing is None else np.where(alive[:, :, None], routing, -1)


def describe_record(game: Game | None, episodes: Episodes) -> dict[str, Any]:
    """What ``game`` says about a record that lacks its own description (empty without a
    game): ``features``, ``received_from`` and ``meta`` (:func:`describe_game`)."""
    if game is None:
        return {}
    features, routing = derived_views(game, episodes)
    return {"features": features, "received_from": routing, "meta": describe_game(game)}


def routing_from_heard(heard: np.ndarray, alive: np.ndarray) -> np.ndarray:
    """(E, T, n) ``received_from`` of an (E, T, n, n) ``heard`` record (``Game.heard``).

    The record keeps one sender per receiver and step; a game in which an agent hears
    several senders at once is refused (docs/extending.md).
    """
    counts = heard.sum(axis=-1)
    require(bool((counts <= 1).all()),
            "an agent hears several senders at one step; an episode record keeps one sender "
            "per receiver (Episodes.received_from)")
    routing = np.where(counts > 0, heard.argmax(axis=-1), -1)
    return np.where(alive[:, :, None], routing, -1).astype(np.int64)


def describe_game(game: Game) -> dict[str, Any]:
    """The game's description as a record's ``meta`` keeps it (plain JSON values):
    ``feature_specs``, ``state_specs``, ``hidden_features`` and, where the game has any,
    ``facts`` (``Game.record_facts``)."""
    features = game.feature_specs()
    described = {"feature_specs": [_plain_spec(s) for s in features],
                 "state_specs": [_plain_spec(s) for s in game.state_specs()],
                 "hidden_features": [s.name for s in features if not s.observed]}
    facts = game.record_facts() if hasattr(game, "record_facts") else {}
    return {**described, "facts": facts} if facts else described


def _plain_spec(spec: Any) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(spec).items()}
