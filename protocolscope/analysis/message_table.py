"""The generic protocol view: which message a sender sends for which value of a feature.

:func:`message_table` tabulates ``P(message | feature value)`` over the heard messages of
one sender (or of all, pooled) for any record; :func:`most_informative_feature` picks the
feature the messages say most about.  The game-specific views (the switch tree, the digit
code table) are in :mod:`~protocolscope.analysis.switch_tree` and
:mod:`~protocolscope.analysis.codes`; this one needs no game.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from protocolscope.analysis.metrics import (
    PAD,
    feature_names,
    message_samples,
    signalling_information,
)
from protocolscope.analysis.readable import Readable
from protocolscope.episodes import Episodes
from protocolscope.errors import require

if TYPE_CHECKING:
    from matplotlib.figure import Figure


@dataclass(frozen=True)
class MessageTable(Readable):
    """``P(message | feature value)`` of one sender (the result of :func:`message_table`).

    Attributes
    ----------
    feature : str
        The feature down the rows.
    values : tuple of str
        Its distinct values (rows), in sorted order.
    words : tuple of str
        The messages (columns), most frequent first: symbols joined by ``"."``, ``"_"``
        for a position that holds nothing; at most ``max_words``, the rest pooled as
        ``"other"``.
    counts : numpy.ndarray
        (values, words) samples.
    agent : int or None
        The sender (None: all pooled).
    unit : str
        ``"step"`` or ``"episode"`` (:func:`~protocolscope.analysis.metrics.message_samples`).
    """

    feature: str
    values: tuple[str, ...]
    words: tuple[str, ...]
    counts: NDArray[np.int64]
    agent: int | None
    unit: str

    @property
    def probabilities(self) -> NDArray[np.float64]:
        """(values, words) ``P(message | value)``."""
        totals = self.counts.sum(axis=1, keepdims=True)
        return self.counts / np.maximum(totals, 1)

    def plot(self) -> Figure:
        """Heatmap of :attr:`probabilities`, counts in the cells."""
        from matplotlib.figure import Figure

        r, w = self.counts.shape
        fig = Figure(figsize=(2.2 + 0.55 * w, 1.4 + 0.3 * r), layout="constrained")
        ax = fig.add_subplot()
        image = ax.imshow(self.probabilities, vmin=0, vmax=1, cmap="Greys", aspect="auto")
        for (i, j), p in np.ndenumerate(self.probabilities):
            ax.text(j, i, f"{p:.2f}", ha="center", va="center", fontsize=7,
                    color="white" if p > 0.5 else "black")
        ax.set_xticks(range(w), self.words, rotation=45 if w > 6 else 0, fontsize=7)
        ax.set_yticks(range(r), self.values, fontsize=7)
        ax.set_xlabel("message")
        ax.set_ylabel(self.feature)
        who = "all senders" if self.agent is None else f"agent {self.agent}"
        ax.set_title(f"P(message | {self.feature}), {who}", fontsize=9)
        fig.colorbar(image, ax=ax)
        return fig


def _word(row: NDArray) -> str:
    return ".".join("_" if v == PAD else str(int(v)) for v in row)


def _value(row: NDArray) -> str:
    return ",".join(f"{v:g}" for v in np.asarray(row, dtype=np.float64).reshape(-1))


def message_table(
    episodes: Episodes,
    feature: str,
    agent: int | None = None,
    unit: str = "step",
    max_words: int = 16,
    max_values: int = 40,
) -> MessageTable:
    """``P(message | feature)`` of a sender's heard messages.

    Parameters
    ----------
    episodes : Episodes
        Any record.
    feature : str
        A name in ``episodes.features``.
    agent : int, optional
        The sender (default: all, pooled).
    unit : {"step", "episode", "auto"}, default "step"
    max_words : int, default 16
        The most frequent messages get a column each; the others share ``"other"``.
    max_values : int, default 40
        At most this many feature values (the most frequent).

    Returns
    -------
    MessageTable
    """
    (name,) = feature_names(episodes, feature)
    require(max_words >= 1 and max_values >= 1, "max_words and max_values must be >= 1")
    samples = message_samples(episodes, agent, unit)
    values = samples.features[name].reshape(samples.n, -1)
    value_keys, value_index = np.unique(values, axis=0, return_inverse=True)
    word_keys, word_index, word_counts = np.unique(samples.messages, axis=0,
                                                   return_inverse=True, return_counts=True)
    value_index, word_index = value_index.reshape(-1), word_index.reshape(-1)
    order = np.argsort(-word_counts, kind="stable")
    column = np.full(len(word_keys), min(max_words, len(word_keys)), dtype=np.int64)
    column[order[:max_words]] = np.arange(min(max_words, len(word_keys)))
    words = [_word(word_keys[i]) for i in order[:max_words]]
    if len(word_keys) > max_words:
        words.append("other")
    counts = np.zeros((len(value_keys), len(words)), dtype=np.int64)
    np.add.at(counts, (value_index, column[word_index]), 1)
    rows = np.arange(len(value_keys))
    if len(value_keys) > max_values:
        rows = np.sort(np.argsort(-counts.sum(axis=1), kind="stable")[:max_values])
    return MessageTable(feature=name, values=tuple(_value(value_keys[i]) for i in rows),
                        words=tuple(words), counts=counts[rows], agent=agent, unit=samples.unit)


def most_informative_feature(
    episodes: Episodes,
    agent: int | None = None,
    features: Sequence[str] | None = None,
    tolerance: float = 0.95,
) -> str | None:
    """The feature the messages say most about: the coarsest of those whose information
    above the permutation baseline is at least ``tolerance`` times the largest.

    A message about a digit's parity carries as much about the digit as about its parity;
    the coarser feature (lower entropy) is the better description.  None when the record
    has no features.
    """
    names = list(features) if features is not None else sorted(episodes.features)
    if not names:
        return None
    scored = []
    for name in names:
        result = signalling_information(episodes, name, agent, n_shuffles=5)
        scored.append((result.excess, result.detail["entropy_y_bits"], name))
    best = max(s[0] for s in scored)
    close = [s for s in scored if s[0] >= tolerance * best] if best > 0 else scored
    return min(close, key=lambda s: (s[1], s[2]))[2]
