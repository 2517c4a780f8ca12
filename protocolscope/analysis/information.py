"""How much a sender's messages say about its private state, in bits.

:func:`message_state_information` estimates the mutual information between what a sender
sends (its discrete message sequence, as one code word) and a part of its private state
(its digit, its colour, its bit, or in the switch riddle how many prisoners have visited),
with the plug-in estimator, and compares it with the same estimate after the messages are
shuffled across samples.  The plug-in estimate is biased upwards in small samples, by about
``(K_messages - 1)(K_states - 1) / (2 N ln 2)`` bits for independent variables; the shuffled
baseline measures that bias directly, so ``mi_bits - baseline_mean_bits`` is what the
messages carry beyond it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from protocolscope.analysis.activations import used_message_mask
from protocolscope.analysis.codes import code_words, received_messages
from protocolscope.analysis.switch_tree import room_of, switch_features
from protocolscope.episodes import Episodes
from protocolscope.errors import require

#: the states each game offers; the first is what ``state="auto"`` picks
STATES = {
    "multi-step": ("digit", "parity"),
    "colour-digit": ("digit", "colour", "parity"),
    "parity": ("bit",),
    "switch": ("n_visited", "visited_before"),
}


def _labels(x: ArrayLike) -> NDArray[np.int64]:
    _, inverse = np.unique(np.asarray(x).reshape(-1), return_inverse=True)
    return inverse.reshape(-1).astype(np.int64)


def _entropy_bits(counts: NDArray) -> float:
    p = counts[counts > 0] / counts.sum()
    return float(-(p * np.log2(p)).sum())


def _mi_from_labels(x: NDArray[np.int64], y: NDArray[np.int64], ny: int) -> float:
    joint = np.bincount(x * ny + y, minlength=(int(x.max()) + 1) * ny)
    hx = _entropy_bits(np.bincount(x))
    hy = _entropy_bits(np.bincount(y, minlength=ny))
    return max(hx + hy - _entropy_bits(joint), 0.0)


def plugin_mutual_information(x: ArrayLike, y: ArrayLike) -> float:
    """Plug-in (maximum likelihood) mutual information of two discrete samples, in bits.

    ``I = H(X) + H(Y) - H(X, Y)`` with the entropies of the empirical distributions.  Any
    hashable values work: each distinct value is one symbol.

    Parameters
    ----------
    x, y : array_like
        Paired samples of equal length.

    Returns
    -------
    float
        ``0 <= I <= min(H(X), H(Y))``.
    """
    x, y = np.asarray(x).reshape(-1), np.asarray(y).reshape(-1)
    require(x.size == y.size and x.size > 0, "x and y must be non-empty and of the same length")
    yl = _labels(y)
    return _mi_from_labels(_labels(x), yl, int(yl.max()) + 1)


@dataclass(frozen=True)
class InformationResult:
    """The result of :func:`message_state_information`.

    Attributes
    ----------
    mi_bits : float
        Plug-in mutual information between message and state.
    baseline_mean_bits, baseline_std_bits : float
        Mean and standard deviation of the plug-in estimate over ``n_shuffles`` random
        permutations of the messages across samples (NaN when ``n_shuffles == 0``).
    excess_bits : float
        ``mi_bits - baseline_mean_bits``.
    state_entropy_bits : float
        ``H(state)``: the most the messages could say about it.
    message_entropy_bits : float
        ``H(message)``.
    n_samples : int
        Samples: episodes, or (switch) the days whose bulb is seen.
    n_messages, n_states : int
        Distinct messages (code words) and states observed.
    state : str
        Which state was used.
    game : str
        The episodes' game.
    shuffled_bits : numpy.ndarray
        The plug-in estimate of every shuffle.
    """

    mi_bits: float
    baseline_mean_bits: float
    baseline_std_bits: float
    excess_bits: float
    state_entropy_bits: float
    message_entropy_bits: float
    n_samples: int
    n_messages: int
    n_states: int
    state: str
    game: str
    shuffled_bits: NDArray[np.float64]


def message_state_samples(
    episodes: Episodes, state: str = "auto", agent: int = 0
) -> tuple[NDArray[np.int64], NDArray[np.int64], str]:
    """The paired (message, state) samples behind :func:`message_state_information`.

    Returns
    -------
    messages, states : numpy.ndarray
        (N,) integer labels of the code word and of the state of each sample.
    state : str
        The state used (``"auto"`` resolved).
    """
    require(episodes.game in STATES,
            f"message-state information knows games {', '.join(STATES)}, "
            f"not {episodes.game!r}")
    options = STATES[episodes.game]
    if state == "auto":
        state = options[0]
    require(state in options,
            f"state for {episodes.game!r} must be 'auto' or one of {options}, got {state!r}")
    if episodes.game == "switch":
        return (*_switch_samples(episodes, state), state)
    if episodes.game == "parity":
        require(agent == 0, f"in the parity game only agent 0 sends a message, got agent={agent!r}")
        require("bits" in episodes.state, "these parity episodes lack the hidden state 'bits'")
        require(bool(np.all(episodes.alive[:, 1])), "some parity episodes ended early")
        message = np.asarray(episodes.messages[:, 0, 0, :] > 0, dtype=np.uint8)
        return code_words(message), np.asarray(episodes.state["bits"])[:, 0].astype(np.int64), state
    message = code_words(received_messages(episodes, agent))  # checks the agent
    key = "colours" if state == "colour" else "digits"
    require(key in episodes.state, f"these {episodes.game} episodes lack the hidden state {key!r}")
    values = np.asarray(episodes.state[key])[:, agent].astype(np.int64)
    if state == "parity":
        values = values % 2
    return message, values, state


def _switch_samples(episodes: Episodes, state: str) -> tuple[NDArray, NDArray]:
    """Bulb left by the agent in the room on each day whose bulb is seen, and its state."""
    room = room_of(episodes)
    used = used_message_mask(episodes).any(axis=2)  # (E, T): the bulb of day t is seen
    require(bool(used.any()), "these switch episodes contain no bulb that is seen")
    idx = room[..., None]
    left = np.take_along_axis(episodes.messages[..., 0], idx, axis=2)[..., 0] > 0
    if state == "n_visited":  # distinct prisoners in the room so far, today included
        onehot = room[..., None] == np.arange(episodes.n_agents)
        values = np.maximum.accumulate(onehot, axis=1).sum(axis=2)
    else:
        seen = np.take_along_axis(episodes.received[..., 0], idx, axis=2)[..., 0]
        values = switch_features(room, seen, episodes.n_agents)["visited_before"]
    return left[used].astype(np.int64), np.asarray(values)[used].astype(np.int64)


def message_state_information(
    episodes: Episodes,
    state: str = "auto",
    agent: int = 0,
    n_shuffles: int = 20,
    seed: int = 0,
) -> InformationResult:
    """Mutual information between a sender's messages and its private state, with a baseline.

    Samples, message and state per game:

    * ``multi-step``, ``colour-digit``: one sample per episode; the message is ``agent``'s
      code word over the received steps ``0 .. T-2`` (all bits); the state is its
      ``"digit"`` (the default), its digit's ``"parity"``, or (colour-digit) its
      ``"colour"``;
    * ``parity``: one sample per episode; agent 0's bit message and its ``"bit"`` ``s^1``;
    * ``switch``: one sample per day whose bulb is seen (the next day happens); the message
      is the bulb the agent in the room leaves, the state ``"n_visited"`` (the default:
      how many distinct prisoners have been in the room, today included; hidden from every
      agent) or ``"visited_before"`` (whether the sender had been in the room before).
      ``agent`` is ignored: the sender is whoever is in the room.

    Parameters
    ----------
    episodes : Episodes
        Episodes of ``multi-step``, ``colour-digit``, ``parity`` or ``switch``.
    state : str, default "auto"
        Which state (see above); ``"auto"`` is the game's first.
    agent : int, default 0
        The sender in the two-agent games.
    n_shuffles : int, default 20
        Random permutations of the messages for the baseline (0: no baseline).
    seed : int, default 0
        Seed of the permutations.

    Returns
    -------
    InformationResult
        The estimate, its shuffled baseline and the entropies.
    """
    require(isinstance(n_shuffles, (int, np.integer)) and n_shuffles >= 0,
            f"n_shuffles must be a non-negative integer, got {n_shuffles!r}")
    messages, states, state = message_state_samples(episodes, state, agent)
    x, y = _labels(messages), _labels(states)
    ny = int(y.max()) + 1
    mi = _mi_from_labels(x, y, ny)
    rng = np.random.default_rng(seed)
    shuffled = np.array([_mi_from_labels(rng.permutation(x), y, ny) for _ in range(n_shuffles)])
    mean = float(shuffled.mean()) if n_shuffles else math.nan
    std = float(shuffled.std(ddof=1)) if n_shuffles > 1 else (0.0 if n_shuffles else math.nan)
    return InformationResult(
        mi_bits=mi,
        baseline_mean_bits=mean,
        baseline_std_bits=std,
        excess_bits=mi - mean,
        state_entropy_bits=_entropy_bits(np.bincount(y)),
        message_entropy_bits=_entropy_bits(np.bincount(x)),
        n_samples=int(x.size),
        n_messages=int(x.max()) + 1,
        n_states=ny,
        state=state,
        game=episodes.game,
        shuffled_bits=shuffled.astype(np.float64),
    )
