"""Plug-in (maximum likelihood) entropies of discrete samples, the estimators behind every
information metric (:mod:`~protocolscope.analysis.information`,
:mod:`~protocolscope.analysis.metrics`)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def as_labels(x: ArrayLike) -> NDArray[np.int64]:
    """(N,) integers 0..K-1 naming the K distinct values of ``x`` (flattened)."""
    _, inverse = np.unique(np.asarray(x).reshape(-1), return_inverse=True)
    return inverse.reshape(-1).astype(np.int64)


def entropy_bits(counts: NDArray) -> float:
    """Plug-in entropy, in bits, of the distribution that ``counts`` are samples of."""
    p = counts[counts > 0] / counts.sum()
    return float(-(p * np.log2(p)).sum())


def mi_from_labels(x: NDArray[np.int64], y: NDArray[np.int64], ny: int) -> float:
    """Plug-in I(x; y) in bits of paired labels (``y`` in 0..ny-1), never below 0."""
    joint = np.bincount(x * ny + y, minlength=(int(x.max()) + 1) * ny)
    hx = entropy_bits(np.bincount(x))
    hy = entropy_bits(np.bincount(y, minlength=ny))
    return max(hx + hy - entropy_bits(joint), 0.0)
