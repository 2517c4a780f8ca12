"""DIAL's message activations before the channel, and how bimodal they are (Fig. 5).

Section 6.4 of the paper shows that DIAL trained without channel noise learns centred
message activations ``m``, while noise (``sigma = 2``) pushes them into two modes, away from
the execution threshold.  This module histograms ``episodes.messages_raw`` over the messages
that are actually heard (:meth:`Episodes.heard_messages`) and scores the bimodality of the
values (:func:`bimodality`), and how far apart the activations of different meanings are
(:func:`activation_separation`), which shows a code starting before its thresholded words
differ.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from protocolscope.analysis.readable import Readable
from protocolscope.episodes import Episodes
from protocolscope.errors import require

if TYPE_CHECKING:  # matplotlib is imported lazily: only the plot needs it
    from matplotlib.figure import Figure

#: at most this many values go into the mixture fit of :func:`bimodality` (a random subset)
_MAX_FIT_VALUES = 50_000


def heard_activations(episodes: Episodes) -> NDArray[np.float64]:
    """The ``messages_raw`` values of the heard messages (:meth:`Episodes.heard_messages`:
    in the switch riddle only the bulb left by the agent in the room, when the next day
    happens; in the MNIST games both agents' messages of steps ``0 .. T-2``), all bits, as
    one flat array.  A record that does not say who heard what (no ``received_from``) is
    refused."""
    mask = episodes.heard_messages()
    return np.asarray(episodes.messages_raw, dtype=np.float64)[mask].reshape(-1)


def bimodality(
    values: ArrayLike,
    noise_sd: float = 0.0,
    min_weight: float = 0.02,
    seed: int = 0,
) -> float:
    """Ashman's D of a two-component Gaussian mixture fitted to ``values``.

    A two-component 1-D Gaussian mixture (weights ``w_k``, means ``mu_k``, standard
    deviations ``s_k``) is fitted by EM, and its separation is

        D = sqrt(2) |mu_1 - mu_2| / sqrt(s_1^2 + s_2^2 + 2 noise_sd^2).

    With ``noise_sd = 0`` this is Ashman's D: a mixture of two equal Gaussians is bimodal
    exactly when ``D > 2``, and clean separation needs ``D`` well above 2.  One Gaussian
    gives ``D`` about 1.5 (EM splits it into two overlapping halves) and the uniform
    distribution, the boundary case, about 3.5.  D does not change when the values are
    shifted or scaled.  ``noise_sd`` makes it channel-aware: with the DRU's ``sigma`` it is
    the separation of the two modes after the training-time noise ``N(0, sigma^2)`` is
    added, i.e. as a receiver sees them during centralised learning.

    Parameters
    ----------
    values : array_like
        The activations (flattened).
    noise_sd : float, default 0.0
        Standard deviation of noise added to each component, in the units of ``values``.
    min_weight : float, default 0.02
        If the lighter component holds less than this fraction of the mass (a few
        outliers), the distribution counts as unimodal and the result is 0.
    seed : int, default 0
        Seed of the mixture fit (and of the subsample when there are over 50,000 values).

    Returns
    -------
    float
        ``D >= 0``; 0 for fewer than two distinct values.
    """
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    require(x.size >= 2, f"bimodality needs at least 2 values, got {x.size}")
    require(bool(np.all(np.isfinite(x))), "bimodality: values must be finite")
    require(math.isfinite(noise_sd) and noise_sd >= 0, f"noise_sd must be >= 0, got {noise_sd!r}")
    require(0.0 <= min_weight < 0.5, f"min_weight must be in [0, 0.5), got {min_weight!r}")
    if np.unique(x).size < 2:
        return 0.0
    if x.size > _MAX_FIT_VALUES:
        x = np.random.default_rng(seed).choice(x, _MAX_FIT_VALUES, replace=False)
    spread = float(x.std())
    z = (x - x.mean()) / spread  # fit in standard units: reg_covar is then relative
    # scikit-learn on first use: it was 88 % of importing the analyses (python -X importtime,
    # AMD EPYC, 2026-12-24)
    from sklearn.mixture import GaussianMixture

    gmm = GaussianMixture(n_components=2, n_init=3, random_state=seed, reg_covar=1e-6)
    gmm.fit(z[:, None])
    if float(gmm.weights_.min()) < min_weight:
        return 0.0
    mu = gmm.means_.reshape(-1) * spread
    var = gmm.covariances_.reshape(-1) * spread**2
    return float(math.sqrt(2.0) * abs(mu[0] - mu[1]) / math.sqrt(var.sum() + 2.0 * noise_sd**2))


@dataclass(frozen=True)
class Histogram(Readable):
    """A histogram of received message activations (the result of
    :func:`activation_histogram`).

    Attributes
    ----------
    counts : numpy.ndarray
        (bins,) number of activations per bin; they sum to ``n_values`` (values outside an
        explicit ``range`` are not counted).
    edges : numpy.ndarray
        (bins + 1,) bin edges.
    values : numpy.ndarray
        The activations that were histogrammed.
    n_values : int
        ``values.size``.
    bimodality : float
        :func:`bimodality` of ``values`` with ``noise_sd``.
    noise_sd : float
        The noise used for ``bimodality``.
    fraction_positive : float
        Fraction of activations above 0, the execution threshold (they are sent as 1).
    """

    counts: NDArray[np.int64]
    edges: NDArray[np.float64]
    values: NDArray[np.float64]
    n_values: int
    bimodality: float
    noise_sd: float
    fraction_positive: float


def activation_histogram(
    episodes: Episodes,
    bins: int = 50,
    range: tuple[float, float] | None = None,  # numpy's name for it
    noise_sd: float = 0.0,
) -> Histogram:
    """Histogram of ``messages_raw`` over the messages that are received.

    Only messages that some agent receives are used (:meth:`Episodes.heard_messages`): in the
    switch riddle the bulb left by the agent in the room, on every day but an episode's
    last; in the MNIST games both agents' messages of steps ``0 .. T-2``.  Messages nobody
    receives get no gradient in DIAL and would blur the picture.  All bits are pooled.

    Parameters
    ----------
    episodes : Episodes
        Episodes of any game; for DIAL ``messages_raw`` is the real activation ``m``.
    bins : int, default 50
        Number of equal-width bins.
    range : (float, float), optional
        Lower and upper edge; by default the values' minimum and maximum.
    noise_sd : float, default 0.0
        Passed to :func:`bimodality` (e.g. the DRU's ``sigma``).

    Returns
    -------
    Histogram
        Counts, edges, the values and their bimodality.
    """
    require(isinstance(bins, (int, np.integer)) and bins >= 1,
            f"bins must be a positive integer, got {bins!r}")
    if range is not None:
        require(len(range) == 2 and float(range[0]) < float(range[1]),
                f"range must be (low, high) with low < high, got {range!r}")
    values = heard_activations(episodes)
    require(values.size > 0, "these episodes contain no received message")
    counts, edges = np.histogram(values, bins=int(bins), range=range)
    return Histogram(
        counts=counts.astype(np.int64),
        edges=edges,
        values=values,
        n_values=int(values.size),
        bimodality=bimodality(values, noise_sd=noise_sd) if values.size >= 2 else 0.0,
        noise_sd=float(noise_sd),
        fraction_positive=float(np.mean(values > 0)),
    )


def plot_activation_histograms(
    named_episodes: Mapping[str, Episodes],
    bins: int = 50,
    shared_range: bool = True,
    noise_sd: float = 0.0,
) -> Figure:
    """Side-by-side histograms of received message activations, one panel per run (Fig. 5).

    Parameters
    ----------
    named_episodes : mapping of str to Episodes
        Panel title -> episodes, e.g. ``{"sigma = 0": a, "sigma = 2": b}``.
    bins : int, default 50
        Bins per panel.
    shared_range : bool, default True
        Use the same bin range, and x axis, in every panel so that scales compare.
    noise_sd : float, default 0.0
        Passed to :func:`bimodality` for the ``D`` in each title.

    Returns
    -------
    matplotlib.figure.Figure
        One axes per entry; built without pyplot.
    """
    from matplotlib.figure import Figure

    require(len(named_episodes) > 0, "named_episodes must not be empty")
    values = {name: heard_activations(ep) for name, ep in named_episodes.items()}
    for name, v in values.items():
        require(v.size > 0, f"{name!r}: these episodes contain no received message")
    shared = None
    if shared_range:
        lo = min(float(v.min()) for v in values.values())
        hi = max(float(v.max()) for v in values.values())
        shared = (lo, hi) if hi > lo else (lo - 0.5, hi + 0.5)
    fig = Figure(figsize=(3.8 * len(values), 3.2), layout="constrained")
    axes = fig.subplots(1, len(values), squeeze=False)[0]
    for ax, (name, ep) in zip(axes, named_episodes.items(), strict=True):
        hist = activation_histogram(ep, bins=bins, range=shared, noise_sd=noise_sd)
        ax.stairs(hist.counts, hist.edges, fill=True, alpha=0.7)
        ax.axvline(0.0, color="0.3", ls="--", lw=0.8)
        ax.set_title(f"{name}: D = {hist.bimodality:.1f}", fontsize=9)
        ax.set_xlabel("message activation m")
        ax.set_ylabel("count")
    return fig


@dataclass(frozen=True)
class Separation(Readable):
    """How far apart the pre-channel activations of different meanings are (the result of
    :func:`activation_separation`).

    Attributes
    ----------
    feature : str
        The sender's feature whose values are the meanings.
    values : numpy.ndarray
        (V,) the feature's values among the heard messages, sorted.
    counts : numpy.ndarray
        (V,) heard messages of each value.
    means : numpy.ndarray
        (V, L) mean activation of each bit for each value.
    within_sd : numpy.ndarray
        (L,) pooled standard deviation of each bit within a value (ddof = V).
    eta_squared : numpy.ndarray
        (L,) the share of each bit's variance that the value explains (between-value sum
        of squares over the total): 0 when the activations ignore the meaning, 1 when
        they are a function of it.
    gap : float
        The largest difference of two values' means on any bit, in activation units: a
        channel with noise ``N(0, sigma^2)`` tells the values apart only once the gap is
        comparable to ``sigma``.
    """

    feature: str
    values: NDArray[np.int64]
    counts: NDArray[np.int64]
    means: NDArray[np.float64]
    within_sd: NDArray[np.float64]
    eta_squared: NDArray[np.float64]
    gap: float

    def as_table(self) -> tuple[list[str], list[list[Any]]]:
        bits = range(self.means.shape[1])
        rows: list[list[Any]] = [[f"{self.feature} = {v}", int(c), *self.means[i].tolist()]
                                 for i, (v, c) in enumerate(zip(self.values, self.counts,
                                                                strict=True))]
        rows.append(["within sd", int(self.counts.sum()), *self.within_sd.tolist()])
        rows.append(["eta^2", None, *self.eta_squared.tolist()])
        rows.append(["largest gap", None, self.gap, *[None] * (len(bits) - 1)])
        return ["meaning", "messages", *(f"bit {b}" for b in bits)], rows


def activation_separation(episodes: Episodes, feature: str) -> Separation:
    """The mean pre-channel activation of each bit per value of the sender's ``feature``.

    Over the heard messages (:meth:`Episodes.heard_messages`), message ``(e, t, a)``
    counts under ``features[feature][e, t, a]``, the value its sender had when it sent
    it.  Where the discrete code is flat (every meaning sent as the same word, mutual
    information 0), this still shows whether DIAL's activations have started to move
    apart, and how far that is from the channel's noise.

    Parameters
    ----------
    episodes : Episodes
        Episodes with ``received_from`` and an (E, T, n) integer feature ``feature``.
    feature : str
        A feature of the senders (``episodes.features``).

    Returns
    -------
    Separation
        Per-value means, the within-value spread, the share of variance explained and
        the largest gap.
    """
    require(feature in episodes.features,
            f"no feature {feature!r} in these episodes; they have "
            f"{', '.join(sorted(episodes.features)) or 'none'}")
    meaning = np.asarray(episodes.features[feature])
    require(meaning.ndim == 3 and np.issubdtype(meaning.dtype, np.integer),
            f"feature {feature!r} must be an (E, T, n) integer array, got shape "
            f"{meaning.shape} of {meaning.dtype}")
    mask = episodes.heard_messages()
    x = np.asarray(episodes.messages_raw, dtype=np.float64)[mask]  # (K, L)
    y = meaning[mask]
    require(x.shape[0] > 0, "these episodes contain no received message")
    values, inverse, counts = np.unique(y, return_inverse=True, return_counts=True)
    sums = np.zeros((values.size, x.shape[1]))
    np.add.at(sums, inverse, x)
    means = sums / counts[:, None]
    resid = x - means[inverse]
    total = ((x - x.mean(0)) ** 2).sum(0)
    between = (counts[:, None] * (means - x.mean(0)) ** 2).sum(0)
    dof = max(x.shape[0] - values.size, 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        eta = np.where(total > 0, between / total, 0.0)
    return Separation(feature=feature, values=values.astype(np.int64),
                      counts=counts.astype(np.int64), means=means,
                      within_sd=np.sqrt((resid ** 2).sum(0) / dof), eta_squared=eta,
                      gap=float((means.max(0) - means.min(0)).max()))
