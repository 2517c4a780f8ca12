"""Plug-in (maximum likelihood) entropies of discrete samples, the estimators behind every
information metric (:mod:`~protocolscope.analysis.information`,
:mod:`~protocolscope.analysis.metrics`)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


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
