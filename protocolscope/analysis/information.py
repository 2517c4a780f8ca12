"""How much a sender's messages say about its private state, in bits.

:func:`message_state_information` estimates the mutual information between what a sender
sends (its discrete message, or its code word over an episode) and one of its features (the
game's ``feature_specs``: its digit, its colour, its bit, how many prisoners have visited),
with the plug-in estimator, and compares it with the same estimate after the messages are
shuffled across samples.  The plug-in estimate is biased upwards in small samples, by about
``(K_messages - 1)(K_states - 1) / (2 N ln 2)`` bits for independent variables; the shuffled
baseline measures that bias directly, so ``mi_bits - baseline_mean_bits`` is what the
messages carry beyond it.  It reads only the record (:class:`Episodes`): which messages are
heard (``received_from``) and the senders' ``features``; no game is named here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from protocolscope.analysis.estimators import as_labels, entropy_bits, mi_from_labels
from protocolscope.analysis.metrics import (
    MetricResult,
    heard_mask,
    message_samples,
    mutual_information,
)
from protocolscope.analysis.readable import Readable
from protocolscope.episodes import Episodes
from protocolscope.errors import require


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
    yl = as_labels(y)
    return mi_from_labels(as_labels(x), yl, int(yl.max()) + 1)


@dataclass(frozen=True)
class InformationResult(Readable):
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
        Samples: heard messages, or (episode code words) senders and episodes.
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

    def as_metric(self) -> MetricResult:
        """The same estimate as a :class:`~protocolscope.analysis.metrics.MetricResult`
        (the one result type of the metrics): value, shuffled baseline, ``H(state)`` as its
        upper bound, the entropies and counts in ``detail``."""
        return MetricResult(
            name=f"message_state_information[{self.state}]", value=self.mi_bits,
            baseline_mean=self.baseline_mean_bits, baseline_std=self.baseline_std_bits,
            n_samples=self.n_samples, upper_bound=self.state_entropy_bits, unit="bits",
            shuffled=self.shuffled_bits,
            detail={"message_entropy_bits": self.message_entropy_bits,
                    "n_messages": self.n_messages, "n_states": self.n_states,
                    "state": self.state, "game": self.game})


def message_state_samples(
    episodes: Episodes, state: str = "auto", agent: int | str | None = "auto"
) -> tuple[NDArray[np.int64], NDArray[np.int64], str]:
    """The paired (message, state) samples behind :func:`message_state_information`.

    Returns
    -------
    messages, states : numpy.ndarray
        (N,) integer labels of the code word and of the state of each sample.
    state : str
        The state used (``"auto"`` resolved).
    """
    require(bool(episodes.features), "these episodes have no features to measure the "
                                     "messages against (Episodes.features is empty)")
    if state == "auto":
        state = episodes.meaning
    require(state in episodes.features,
            f"state must be 'auto' or a feature of these {episodes.game} episodes "
            f"({', '.join(sorted(episodes.features))}), got {state!r}")
    samples = message_samples(episodes, _sender(episodes, agent), unit="auto")
    values = samples.features[state].reshape(samples.n, -1)
    return _row_codes(samples.messages), _row_codes(values), state


def _sender(episodes: Episodes, agent: int | str | None) -> int | None:
    """``"auto"``: every sender pooled when at most one message is heard per step (the
    speaker of the step), else the first sender that is heard."""
    if agent != "auto":
        return agent  # type: ignore[return-value]
    mask = heard_mask(episodes)
    if mask.sum(axis=2).max() <= 1:
        return None
    return int(np.flatnonzero(mask.any(axis=(0, 1)))[0])


def _row_codes(x: NDArray) -> NDArray[np.int64]:
    """One label per row (a row of several symbols is one code word)."""
    _, labels = np.unique(x.reshape(len(x), -1), axis=0, return_inverse=True)
    return labels.reshape(-1).astype(np.int64)


def message_state_information(
    episodes: Episodes,
    state: str = "auto",
    agent: int | str | None = "auto",
    n_shuffles: int = 20,
    seed: int = 0,
) -> InformationResult:
    """Mutual information between a sender's messages and its private state, with a baseline.

    The samples are the heard messages (``Episodes.received_from``), as
    :func:`~protocolscope.analysis.metrics.message_samples` gives them with ``unit="auto"``:
    one per heard message and its sender's feature at that step, or, for a sender heard at
    several steps of an episode whose features do not change in it (Multi-Step MNIST), one
    code word over the episode.

    Parameters
    ----------
    episodes : Episodes
        Any record with features and routing.
    state : str, default "auto"
        A feature of the sender (``Episodes.features``); ``"auto"`` is the game's meaning
        (:attr:`Episodes.meaning`: the first of its ``feature_specs``).
    agent : int, None or "auto", default "auto"
        The sender; None pools every sender; ``"auto"`` pools them when at most one
        message is heard per step (the speaker of the step), else takes the first sender
        that is heard.
    n_shuffles : int, default 20
        Random permutations of the messages for the baseline (0: no baseline).
    seed : int, default 0
        Seed of the permutations.

    Returns
    -------
    InformationResult
        The estimate, its shuffled baseline and the entropies.
    """
    messages, states, state = message_state_samples(episodes, state, agent)
    x, y = as_labels(messages), as_labels(states)
    # the one estimate with its shuffled baseline (x permuted n_shuffles times)
    found = mutual_information(x, y, n_shuffles=n_shuffles, seed=seed)
    mi, mean, std, shuffled = found.value, found.baseline_mean, found.baseline_std, found.shuffled
    ny = int(y.max()) + 1
    return InformationResult(
        mi_bits=mi,
        baseline_mean_bits=mean,
        baseline_std_bits=std,
        excess_bits=mi - mean,
        state_entropy_bits=entropy_bits(np.bincount(y)),
        message_entropy_bits=entropy_bits(np.bincount(x)),
        n_samples=int(x.size),
        n_messages=int(x.max()) + 1,
        n_states=ny,
        state=state,
        game=episodes.game,
        shuffled_bits=shuffled.astype(np.float64),
    )
