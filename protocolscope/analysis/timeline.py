"""Protocols over training: when did the protocol form, and did it stay?

A run trained with ``--snapshot-every N`` keeps an inference-only checkpoint every ``N``
epochs in ``RUN/snapshots/``.  :func:`protocolscope.reports.runs.snapshot_timeline` samples
greedy episodes of each (and of the final checkpoint), and :func:`protocol_timeline`
measures on each record

* ``message_entropy``: bits of the heard messages
  (:func:`~protocolscope.analysis.metrics.message_entropy`);
* ``signalling``: bits the messages carry about their senders' features, above the
  permutation baseline (:func:`~protocolscope.analysis.metrics.signalling_information`,
  all features jointly);
* ``listening``: bits the listeners' actions share with the messages given their own
  observed features, above the baseline
  (:func:`~protocolscope.analysis.metrics.instantaneous_coordination`);
* ``agreement_with_final``: kappa of the snapshot's protocol against the last one's
  (:func:`~protocolscope.analysis.compare.compare_protocols`);

then, for each, the epoch at which it first reached its threshold and the epoch from which
it stayed there (:func:`formation_epoch`).  The protocol *formed* at the epoch from which
``agreement_with_final`` stays at or above the same-protocol threshold; *stability* is the
lowest agreement with the final protocol from then on.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from protocolscope.analysis.compare import SAME_THRESHOLD, compare_protocols
from protocolscope.analysis.metrics import (
    instantaneous_coordination,
    message_entropy,
    signalling_information,
)
from protocolscope.analysis.readable import Readable, plain
from protocolscope.episodes import Episodes
from protocolscope.errors import ProtocolscopeError, require

if TYPE_CHECKING:
    from matplotlib.figure import Figure

METRICS = ("message_entropy", "signalling", "listening", "agreement_with_final")
#: a metric other than the agreement has formed once it reaches this fraction of its final value
FRACTION = 0.9


def first_crossing(epochs: ArrayLike, values: ArrayLike, threshold: float) -> int | None:
    """The first epoch at which ``values >= threshold`` (None: never)."""
    e, v = np.asarray(epochs), np.asarray(values, dtype=np.float64)
    hit = np.flatnonzero(np.nan_to_num(v, nan=-np.inf) >= threshold)
    return int(e[hit[0]]) if hit.size else None


def formation_epoch(epochs: ArrayLike, values: ArrayLike, threshold: float) -> int | None:
    """The first epoch from which ``values >= threshold`` holds at every later epoch.

    Parameters
    ----------
    epochs : array_like
        (S,) increasing epochs.
    values : array_like
        (S,) the metric at each (NaN counts as below).
    threshold : float

    Returns
    -------
    int or None
        None when the last value is below the threshold.
    """
    e, v = np.asarray(epochs), np.asarray(values, dtype=np.float64)
    require(e.shape == v.shape and e.ndim == 1, "epochs and values must be (S,) arrays")
    above = np.nan_to_num(v, nan=-np.inf) >= threshold
    if not above.size or not above[-1]:
        return None
    below = np.flatnonzero(~above)
    start = below[-1] + 1 if below.size else 0
    return int(e[start])


@dataclass(frozen=True)
class Timeline(Readable):
    """A protocol through training (the result of :func:`protocol_timeline`).

    Attributes
    ----------
    epochs : numpy.ndarray
        (S,) epoch of each record.
    metrics : dict of str to numpy.ndarray
        (S,) each metric of :data:`METRICS` (NaN where it does not apply), plus
        ``agreement_with_previous`` (NaN for the first).
    thresholds : dict of str to float
        The threshold of each metric.
    formed : dict of str to int or None
        :func:`formation_epoch` of each metric.
    first_reached : dict of str to int or None
        :func:`first_crossing` of each metric.
    formed_epoch : int or None
        When the protocol formed: ``formed["agreement_with_final"]``.
    stability : float
        The lowest ``agreement_with_final`` from ``formed_epoch`` on (NaN if never formed).
    curve : dict of str to numpy.ndarray
        The run's learning curve (``epoch``, ``test_normalised``, ...), empty without one.
    tracked : dict of str to numpy.ndarray
        The metrics tracked during training (``--track-metrics``): ``epoch`` and one
        column per result key (NaN where it did not apply); empty without any.
    """

    epochs: NDArray[np.int64]
    metrics: dict[str, NDArray[np.float64]]
    thresholds: dict[str, float]
    formed: dict[str, int | None]
    first_reached: dict[str, int | None]
    formed_epoch: int | None
    stability: float
    curve: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    tracked: dict[str, NDArray[np.float64]] = field(default_factory=dict)

    def tracked_keys(self) -> list[str]:
        """The tracked result keys, without their ``:baseline`` columns."""
        return [k for k in self.tracked if k != "epoch" and not k.endswith(":baseline")]

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable values (NaN becomes None)."""
        return plain({"epochs": self.epochs, "metrics": self.metrics,
                      "thresholds": self.thresholds, "formed": self.formed,
                      "first_reached": self.first_reached, "formed_epoch": self.formed_epoch,
                      "stability": self.stability, "tracked": self.tracked})

    def to_text(self) -> str:
        """One line per metric: threshold, first reached, formed."""
        lines = [f"protocol formed at epoch {self.formed_epoch} (agreement with the final "
                 f"protocol >= {self.thresholds['agreement_with_final']:.2f} from then on); "
                 f"stability {self.stability:.3f}" if self.formed_epoch is not None
                 else "the protocol never settled on the final one"]
        for name in self.thresholds:
            lines.append(f"  {name}: threshold {self.thresholds[name]:.3f}, first reached "
                         f"{self.first_reached[name]}, formed {self.formed[name]}")
        if self.tracked_keys():
            lines.append(f"tracked during training ({len(self.tracked['epoch'])} evaluations):")
        for key in self.tracked_keys():
            values, epochs = self.tracked[key], self.tracked["epoch"]
            ok = np.isfinite(values)
            if not ok.any():
                lines.append(f"  {key}: never applied")
                continue
            best = int(np.nanargmax(values))
            lines.append(f"  {key}: last {values[ok][-1]:.3f} (epoch {int(epochs[ok][-1])}), "
                         f"highest {values[best]:.3f} (epoch {int(epochs[best])})")
        return "\n".join(lines)

    def plot(self) -> Figure:
        """The learning curve, the information metrics and the agreement, against epochs."""
        from matplotlib.figure import Figure

        fig = Figure(figsize=(7.0, 7.0), layout="constrained")
        axes = fig.subplots(3, 1, sharex=True)
        if "epoch" in self.curve and "test_normalised" in self.curve:
            axes[0].plot(self.curve["epoch"], self.curve["test_normalised"], color="black",
                         label="test (normalised)")
            if "train_reward" in self.curve:
                axes[0].plot(self.curve["epoch"], self.curve["train_reward"], color="grey",
                             alpha=0.6, label="train reward")
            axes[0].legend(fontsize=7)
        else:
            axes[0].text(0.5, 0.5, "no learning curve", ha="center", va="center",
                         transform=axes[0].transAxes)
        axes[0].set_ylabel("reward")
        for name, colour in (("message_entropy", "tab:grey"), ("signalling", "tab:blue"),
                             ("listening", "tab:orange")):
            values = self.metrics[name]
            if np.isfinite(values).any():
                axes[1].plot(self.epochs, values, marker="o", ms=3, color=colour, label=name)
        for key in self.tracked_keys():  # every evaluation, not only the snapshots
            axes[1].plot(self.tracked["epoch"], self.tracked[key], lw=1, ls="--", alpha=0.8,
                         label=f"{key} (tracked)")
        axes[1].set_ylabel("bits")
        axes[1].legend(fontsize=7)
        axes[2].plot(self.epochs, self.metrics["agreement_with_final"], marker="o", ms=3,
                     label="with the final protocol")
        axes[2].plot(self.epochs, self.metrics["agreement_with_previous"], marker=".", ms=3,
                     alpha=0.7, label="with the previous snapshot")
        axes[2].axhline(self.thresholds["agreement_with_final"], color="grey", ls=":", lw=1)
        axes[2].set_ylabel("protocol kappa")
        axes[2].set_xlabel("epoch")
        axes[2].legend(fontsize=7)
        if self.formed_epoch is not None:
            for ax in axes:
                ax.axvline(self.formed_epoch, color="tab:green", ls="--", lw=1)
            axes[0].set_title(f"protocol formed at epoch {self.formed_epoch}", fontsize=9)
        return fig


def _excess(fn: Any, *args: Any, **kwargs: Any) -> float:
    try:
        return float(fn(*args, **kwargs).excess)
    except ProtocolscopeError:
        return math.nan


def record_metrics(episodes: Episodes, final: Episodes | None = None,
                   n_shuffles: int = 5, seed: int = 0) -> dict[str, float]:
    """The timeline's metrics of one record (see the module docstring)."""
    out = {"message_entropy": _value(message_entropy, episodes)}
    features = sorted(episodes.features)
    out["signalling"] = (_excess(signalling_information, episodes, features,
                                 n_shuffles=n_shuffles, seed=seed) if features else math.nan)
    observed = list(episodes.observed_features) or None
    out["listening"] = (_excess(instantaneous_coordination, episodes, given=observed,
                                n_shuffles=n_shuffles, seed=seed)
                        if "actions" not in episodes.missing else math.nan)
    out["agreement_with_final"] = (compare_protocols(episodes, final).kappa
                                   if final is not None else math.nan)
    return out


def _value(fn: Any, *args: Any) -> float:
    try:
        return float(fn(*args).value)
    except ProtocolscopeError:
        return math.nan


def protocol_timeline(
    records: Sequence[tuple[int, Episodes]],
    curve: Mapping[str, ArrayLike] | None = None,
    thresholds: Mapping[str, float] | None = None,
    fraction: float = FRACTION,
    n_shuffles: int = 5,
    seed: int = 0,
    tracked: Mapping[str, ArrayLike] | None = None,
) -> Timeline:
    """Metrics of a protocol at successive epochs, and when each reached its threshold.

    Parameters
    ----------
    records : sequence of (int, Episodes)
        ``(epoch, record)`` pairs; the one with the largest epoch is the final protocol.
    curve : mapping of str to array_like, optional
        The learning curve to draw beside (``epoch``, ``test_normalised``, ...).
    thresholds : mapping of str to float, optional
        Thresholds by metric; by default ``agreement_with_final`` uses the same-protocol
        kappa (0.5) and every other metric ``fraction`` of its final value.
    fraction : float, default 0.9
    n_shuffles : int, default 5
        Permutations behind each baseline.
    seed : int, default 0
    tracked : mapping of str to array_like, optional
        Metrics tracked during training (``epoch`` and one column per key), shown beside.

    Returns
    -------
    Timeline
    """
    require(len(records) >= 1, "a timeline needs at least one record")
    require(0 < fraction <= 1, f"fraction must be in (0, 1], got {fraction!r}")
    ordered = sorted(records, key=lambda r: r[0])
    epochs = np.array([int(e) for e, _ in ordered], dtype=np.int64)
    require(len(set(epochs.tolist())) == len(epochs), "two records have the same epoch")
    final = ordered[-1][1]
    rows = [record_metrics(ep, final, n_shuffles, seed) for _, ep in ordered]
    metrics = {name: np.array([r[name] for r in rows], dtype=np.float64) for name in METRICS}
    previous = [math.nan] + [compare_protocols(ordered[i][1], ordered[i - 1][1]).kappa
                             for i in range(1, len(ordered))]
    metrics["agreement_with_previous"] = np.array(previous, dtype=np.float64)
    limits = {"agreement_with_final": SAME_THRESHOLD}
    for name in METRICS[:-1]:
        last = metrics[name][-1]
        limits[name] = fraction * last if math.isfinite(last) else math.nan
    limits.update(thresholds or {})
    formed = {k: (formation_epoch(epochs, metrics[k], t) if math.isfinite(t) else None)
              for k, t in limits.items()}
    first = {k: (first_crossing(epochs, metrics[k], t) if math.isfinite(t) else None)
             for k, t in limits.items()}
    formed_epoch = formed["agreement_with_final"]
    if formed_epoch is None:
        stability = math.nan
    else:
        stability = float(metrics["agreement_with_final"][epochs >= formed_epoch].min())
    curve_arrays = {k: np.asarray(v, dtype=np.float64) for k, v in (curve or {}).items()}
    tracked_arrays = {k: np.asarray(v, dtype=np.float64) for k, v in (tracked or {}).items()}
    require(not tracked_arrays or "epoch" in tracked_arrays, "tracked metrics need an epoch column")
    return Timeline(epochs=epochs, metrics=metrics, thresholds=limits, formed=formed,
                    first_reached=first, formed_epoch=formed_epoch, stability=stability,
                    curve=curve_arrays, tracked=tracked_arrays)
