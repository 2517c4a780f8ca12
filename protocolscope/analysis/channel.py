"""The DRU as a noisy channel: its density, its distinguishable levels and its capacity.

During centralised learning DIAL's discretise/regularise unit maps a real message ``m`` to

    m_hat = Logistic(m + sigma * Z),   Z ~ N(0, 1),

and during execution to ``1{m > 0}`` (section 5.2 of the paper).  This module studies the
training-time channel ``m -> m_hat`` the way Appendix C of the paper does, and a little
further:

* :func:`dru_density` is the density ``p(m_hat | m)`` (the paper's printed formula has three
  errors, see ``docs/channel.md``);
* :func:`dru_support` and :func:`distinguishable_levels` implement the paper's
  "epsilon-support" construction of decodable message levels;
* :func:`channel_capacity` computes the Shannon capacity of the channel for inputs
  ``|m| <= m_range`` by Blahut-Arimoto, and :func:`capacity_convergence` checks the grid;
* :func:`plot_dru_density` redraws the first figure of Appendix C.

Everything works in the logit domain ``x = logit(m_hat) = m + sigma * Z``: the logistic is a
bijection, so the channel is an additive Gaussian channel in disguise.  Inputs are plain
floats or numpy arrays, outputs plain floats, tuples, numpy arrays or small dataclasses.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import brentq
from scipy.special import expit, logit, ndtr

from protocolscope.analysis.readable import Readable
from protocolscope.errors import require

if TYPE_CHECKING:  # matplotlib is imported lazily: only the plot needs it
    from matplotlib.figure import Figure

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)

#: scan points used to locate the outermost crossings of the epsilon threshold
_SCAN_POINTS = 4001

#: default resolution of the capacity grids, per noise standard deviation
_INPUTS_PER_SIGMA = 4.0
_BINS_PER_SIGMA = 8.0
#: the output bins cover [-m_range - _TAIL_SIGMAS * sigma, m_range + _TAIL_SIGMAS * sigma]
_TAIL_SIGMAS = 8.0
_MAX_AUTO_INPUTS = 2001
_MAX_AUTO_OUTPUTS = 4001
_MAX_MATRIX_ENTRIES = 50_000_000


def check_sigma(sigma: float) -> float:
    require(
        isinstance(sigma, (int, float, np.floating, np.integer)) and math.isfinite(sigma),
        f"sigma must be a finite number, got {sigma!r}",
    )
    require(
        sigma > 0,
        f"sigma must be > 0, got {sigma!r} (sigma = 0 is the noiseless logistic: its density "
        "is a point mass and its capacity is infinite)",
    )
    return float(sigma)


# ---------------------------------------------------------------------------------------------
# the density
# ---------------------------------------------------------------------------------------------


def dru_log_density(m_hat: ArrayLike, m: ArrayLike, sigma: float) -> NDArray[np.float64]:
    """Natural log of :func:`dru_density`; ``-inf`` where the density is zero.

    Parameters
    ----------
    m_hat, m : array_like
        Channel outputs and inputs; they broadcast against each other.
    sigma : float
        Standard deviation of the Gaussian noise, ``> 0``.

    Returns
    -------
    numpy.ndarray
        ``log p(m_hat | m)`` with the broadcast shape (a 0-d array for scalar inputs).
    """
    sigma = check_sigma(sigma)
    s = np.asarray(m_hat, dtype=np.float64)
    mu = np.asarray(m, dtype=np.float64)
    s, mu = np.broadcast_arrays(s, mu)
    inside = (s > 0.0) & (s < 1.0)
    safe = np.where(inside, s, 0.5)
    x = logit(safe)
    out = (
        -_LOG_SQRT_2PI
        - math.log(sigma)
        - np.log(safe)
        - np.log1p(-safe)
        - (x - mu) ** 2 / (2.0 * sigma * sigma)
    )
    out = np.where(inside, out, -np.inf)
    return np.where(np.isnan(s) | np.isnan(mu), np.nan, out)


def dru_density(m_hat: ArrayLike, m: ArrayLike, sigma: float) -> NDArray[np.float64]:
    """Density of the training-time DRU output ``m_hat = Logistic(m + N(0, sigma^2))``.

    With ``x = logit(m_hat)`` and the Jacobian ``dx/dm_hat = 1 / (m_hat (1 - m_hat))``::

        p(m_hat | m) = exp(-(logit(m_hat) - m)^2 / (2 sigma^2))
                       / (sqrt(2 pi) sigma m_hat (1 - m_hat)),   0 < m_hat < 1.

    This is the logit-normal density.  The density is zero off ``(0, 1)``; it tends to zero
    at both end points (the Gaussian factor beats the Jacobian), so ``m_hat = 0`` and
    ``m_hat = 1`` (and anything outside ``[0, 1]``) give 0.

    Parameters
    ----------
    m_hat : array_like
        Channel outputs.
    m : array_like
        Channel inputs (the real-valued messages); broadcasts against ``m_hat``.
    sigma : float
        Standard deviation of the noise, ``> 0``.

    Returns
    -------
    numpy.ndarray
        ``p(m_hat | m)`` with the broadcast shape of ``m_hat`` and ``m``.

    Raises
    ------
    ProtocolscopeError
        If ``sigma <= 0`` or is not a finite number.
    """
    return np.exp(dru_log_density(m_hat, m, sigma))


# ---------------------------------------------------------------------------------------------
# epsilon-supports and distinguishable levels
# ---------------------------------------------------------------------------------------------


def _log_excess(
    x: NDArray[np.float64] | float, m: float, sigma: float, log_eps: float
) -> NDArray[np.float64] | float:
    """``log p(sigmoid(x) | m) - log eps`` as a function of the logit ``x``."""
    # log(1 / (s (1 - s))) = log(2 + 2 cosh x) = 2 softplus(x) - x, written stably
    log_jacobian = 2.0 * np.logaddexp(0.0, x) - x
    return (
        -_LOG_SQRT_2PI
        - math.log(sigma)
        - (x - m) ** 2 / (2.0 * sigma * sigma)
        + (log_jacobian - log_eps)
    )


#: the largest ``m_range`` accepted: the level chain bisects in float64 logits, whose
#: spacing near 1e308 is larger than any support (an IndexError there), and at 1e5 the
#: count already takes seconds
M_RANGE_MAX = 1e6


def _check_m_range(m_range: float) -> None:
    require(
        isinstance(m_range, (int, float, np.floating, np.integer))
        and math.isfinite(m_range)
        and 0 < m_range <= M_RANGE_MAX,
        f"m_range must be a finite number in (0, {M_RANGE_MAX:g}], got {m_range!r}",
    )


def _check_eps(eps: float, sigma: float) -> float:
    require(
        isinstance(eps, (int, float, np.floating, np.integer)) and math.isfinite(eps) and eps > 0,
        f"eps must be a finite number > 0, got {eps!r}",
    )
    # the density at m_hat = sigmoid(m) is (2 + 2 cosh m) / (sqrt(2 pi) sigma) >= 4 / (...):
    # below this bound every support contains sigmoid(m) and moves monotonically with m
    bound = 4.0 / (math.sqrt(2.0 * math.pi) * sigma)
    require(
        eps < bound,
        f"eps={eps!r} is too large for sigma={sigma!r}: it must be below "
        f"4 / (sqrt(2 pi) sigma) = {bound:.4g}, or some supports are empty",
    )
    return float(eps)


def _support_logit(m: float, sigma: float, eps: float) -> tuple[float, float]:
    """Outermost ends, in logit space, of ``{x : p(sigmoid(x) | m) > eps}``."""
    log_eps = math.log(eps)
    # p > eps needs (x-m)^2 / (2 sigma^2) < |x| + log 4 - log(eps sqrt(2 pi) sigma), which
    # bounds |x - m| by reach (using 2 + 2 cosh x <= 4 exp|x| and |x| <= |m| + |x - m|)
    c = abs(m) + math.log(4.0) - log_eps - _LOG_SQRT_2PI - math.log(sigma)
    reach = sigma * sigma + math.sqrt(sigma**4 + 2.0 * sigma * sigma * max(c, 0.0)) + 1e-9
    ends = []
    for side in (-1.0, 1.0):
        xs = m + side * np.linspace(reach, 0.0, _SCAN_POINTS)  # from far out towards m
        above = np.nonzero(_log_excess(xs, m, sigma, log_eps) > 0)[0]
        i = int(above[0])  # xs[-1] == m is always above: _check_eps guarantees it
        if i == 0:  # cannot happen given reach, but never bracket outside the scan
            ends.append(float(xs[0]))
            continue
        ends.append(brentq(_log_excess, xs[i - 1], xs[i], args=(m, sigma, log_eps), xtol=1e-12))
    lo, hi = ends
    return float(lo), float(hi)


def dru_support(m: float, sigma: float, eps: float = 0.1) -> tuple[float, float]:
    """The paper's epsilon-support of one input: the hull of ``{m_hat : p(m_hat|m) > eps}``.

    Parameters
    ----------
    m : float
        Channel input.
    sigma : float
        Noise standard deviation, ``> 0``.
    eps : float, default 0.1
        Density threshold (the paper uses 0.1); must be below ``4 / (sqrt(2 pi) sigma)`` so
        that every support is non-empty.

    Returns
    -------
    tuple of float
        ``(lo, hi)``: the smallest and largest ``m_hat`` with ``p(m_hat | m) > eps``.  For
        ``sigma**2 <= 2`` the set is an interval; for larger ``sigma`` it is its hull, which
        is what the paper's ``min``/``max`` criterion uses.
    """
    sigma = check_sigma(sigma)
    eps = _check_eps(eps, sigma)
    lo, hi = _support_logit(float(m), sigma, eps)
    return float(expit(lo)), float(expit(hi))


@dataclass(frozen=True)
class Levels(Readable):
    """The distinguishable levels of the DRU channel (see :func:`distinguishable_levels`).

    Attributes
    ----------
    count : int
        Number of levels: the most inputs in ``[-m_range, m_range]`` whose epsilon-supports
        do not overlap.  ``log2(count)`` is the "reliable bits" estimate.
    m_values : tuple of float
        The chosen inputs ``m_1 < m_2 < ...``, starting at ``-m_range``.
    supports : tuple of (float, float)
        Each level's epsilon-support ``(lo, hi)`` in ``m_hat`` space.  Consecutive supports
        do not overlap, ``supports[k][1] <= supports[k + 1][0]``, and touch unless the lower
        end jumps at ``m_{k+1}`` (for ``sigma**2 > 2`` a support can have a small second
        piece near the far edge that vanishes as ``m`` grows).
    intervals : tuple of (float, float)
        The division of the input range the paper's figure shows as bars:
        ``[m_k, m_{k+1})``, the last one ending at ``m_range``.
    sigma, eps, m_range : float
        The parameters used.
    """

    count: int
    m_values: tuple[float, ...]
    supports: tuple[tuple[float, float], ...]
    intervals: tuple[tuple[float, float], ...]
    sigma: float
    eps: float
    m_range: float

    @property
    def bits(self) -> float:
        """``log2(count)``, the number of bits the levels can carry."""
        return math.log2(self.count)


def distinguishable_levels(sigma: float, eps: float = 0.1, m_range: float = 10.0) -> Levels:
    """Count the message levels the noisy DRU keeps apart (Appendix C of the paper).

    For an input ``m`` let ``S(m) = [L(m), U(m)]`` be its epsilon-support (:func:`dru_support`).
    Starting at ``m_1 = -m_range`` the chain picks ``m_{k+1}``, the smallest ``m > m_k`` with
    ``L(m) >= U(m_k)`` (the paper's ``max S(m_1) = min S(m_2)``), for as long as
    ``m_{k+1} <= m_range``.  Because ``L`` and ``U`` are non-decreasing in ``m`` this greedy
    chain is optimal: ``count`` is the largest number of inputs in ``[-m_range, m_range]``
    with pairwise non-overlapping epsilon-supports.

    Parameters
    ----------
    sigma : float
        Noise standard deviation, ``> 0``.
    eps : float, default 0.1
        Density threshold, as in the paper.
    m_range : float, default 10.0
        Half-width of the usable input range.  The count grows without bound (slowly) as
        ``m_range`` grows, so it is only meaningful for a stated range; the default is the
        range used throughout ``docs/channel.md`` and by :func:`channel_capacity`.

    Returns
    -------
    Levels
        The count, the chosen inputs, their supports and the input intervals.

    Examples
    --------
    With the paper's ``eps = 0.1`` and ``sigma = 2`` only two levels (one bit) survive:

    >>> distinguishable_levels(2.0).count
    2
    """
    sigma = check_sigma(sigma)
    eps = _check_eps(eps, sigma)
    _check_m_range(m_range)
    a = float(m_range)
    m_values = [-a]
    ends = [_support_logit(-a, sigma, eps)]
    while True:
        target = ends[-1][1]  # the upper end of the last support, in logit space

        def clear(m: float, target: float = target) -> bool:
            return _support_logit(m, sigma, eps)[0] >= target

        if not clear(a):  # even the right edge overlaps the last level: the chain is done
            break
        # bisect the monotone predicate; L(m) can jump (an island of the support near the
        # far edge vanishes, sigma^2 > 2), so keep the end of the bracket that satisfies it
        left, right = m_values[-1], a
        while right - left > 1e-9 * max(1.0, a):
            mid = 0.5 * (left + right)
            if clear(mid):
                right = mid
            else:
                left = mid
        m_values.append(right)
        ends.append(_support_logit(right, sigma, eps))
    supports = tuple((float(expit(lo)), float(expit(hi))) for lo, hi in ends)
    bounds = [*m_values, a]
    intervals = tuple((bounds[k], bounds[k + 1]) for k in range(len(m_values)))
    return Levels(
        count=len(m_values),
        m_values=tuple(m_values),
        supports=supports,
        intervals=intervals,
        sigma=sigma,
        eps=eps,
        m_range=a,
    )


# ---------------------------------------------------------------------------------------------
# capacity
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Capacity(Readable):
    """The result of :func:`channel_capacity`.

    Attributes
    ----------
    capacity_bits : float
        Mutual information of the final input distribution, in bits: a lower bound on the
        capacity of the discretised channel, within ``tol`` of it when ``converged``.
    upper_bound_bits : float
        Blahut-Arimoto's upper bound ``max_i D(W_i || q)`` on the discretised capacity.
    inputs : numpy.ndarray
        The input grid, ``n_inputs`` points uniform on ``[-m_range, m_range]``.
    input_probs : numpy.ndarray
        The capacity-achieving distribution on ``inputs`` (it concentrates on a few mass
        points, as Smith (1971) proved for amplitude-constrained Gaussian channels).
    output_edges : numpy.ndarray
        The bin edges in ``m_hat`` space, ``0`` and ``1`` included.
    iterations : int
        Blahut-Arimoto iterations run.
    converged : bool
        Whether the gap between the bounds fell below ``tol``.
    sigma, m_range : float
        The parameters used.
    """

    capacity_bits: float
    upper_bound_bits: float
    inputs: NDArray[np.float64]
    input_probs: NDArray[np.float64]
    output_edges: NDArray[np.float64]
    iterations: int
    converged: bool
    sigma: float
    m_range: float

    def support(self, threshold: float = 1e-3) -> NDArray[np.float64]:
        """Inputs that carry at least ``threshold`` of the probability."""
        return self.inputs[self.input_probs >= threshold]


def _gaussian_interval(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """``Phi(b) - Phi(a)`` for ``a <= b``, accurate in both tails."""
    upper = ndtr(-a) - ndtr(-b)  # accurate when a, b > 0
    lower = ndtr(b) - ndtr(a)  # accurate when a, b < 0
    return np.where(a > 0, upper, lower)


def _transition_matrix(
    inputs: NDArray[np.float64], logit_edges: NDArray[np.float64], sigma: float
) -> NDArray[np.float64]:
    """``W[i, j] = P(logit(m_hat) in [e_j, e_{j+1}) | m = inputs[i])``, exact Gaussian mass."""
    z = (logit_edges[None, :] - inputs[:, None]) / sigma
    w = _gaussian_interval(z[:, :-1], z[:, 1:])
    w = np.clip(w, 0.0, None)
    return w / w.sum(axis=1, keepdims=True)


def _row_neg_entropies(w: NDArray[np.float64]) -> NDArray[np.float64]:
    """``sum_j W_ij log W_ij`` in nats for every row ``i``, with ``0 log 0 = 0``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(w > 0, w * np.log(w), 0.0)
    return terms.sum(axis=1)


def _resolution(n: int | None, auto: float, cap: int, name: str, minimum: int) -> int:
    if n is None:
        return int(min(max(math.ceil(auto), minimum), cap))
    require(
        isinstance(n, (int, np.integer)) and n >= minimum,
        f"{name} must be an integer >= {minimum}, got {n!r}",
    )
    return int(n)


def channel_capacity(
    sigma: float,
    m_range: float = 10.0,
    n_inputs: int | None = None,
    n_outputs: int | None = None,
    tol: float = 1e-4,
    max_iter: int = 50_000,
    binning: Literal["logit", "mhat"] = "logit",
) -> Capacity:
    """Shannon capacity, in bits, of the DRU channel ``m -> m_hat`` for ``|m| <= m_range``.

    The input is restricted to a uniform grid on ``[-m_range, m_range]`` and the output
    ``m_hat`` to bins; the transition probabilities are exact Gaussian masses,
    ``P(bin | m) = Phi((logit(b_hi) - m) / sigma) - Phi((logit(b_lo) - m) / sigma)``, since
    ``logit(m_hat) = m + sigma Z``.  Blahut-Arimoto then finds the capacity of this discrete
    channel.  Refining either grid can only raise it (more inputs to choose from, finer
    outputs lose less), and it converges to the capacity of the continuous channel, which
    is that of the additive Gaussian channel with amplitude limit ``m_range`` and noise
    ``sigma``: it depends only on ``m_range / sigma``.

    Parameters
    ----------
    sigma : float
        Noise standard deviation, ``> 0``.  ``sigma = 0`` is refused: the noiseless channel
        carries a real number exactly and its capacity is infinite.
    m_range : float, default 10.0
        The amplitude limit: inputs satisfy ``|m| <= m_range``.
    n_inputs : int, optional
        Input grid size; by default 4 points per ``sigma`` (odd, at least 33, at most 2001).
    n_outputs : int, optional
        Number of output bins.  With ``binning="logit"`` (the default) ``n_outputs - 2`` bins
        are uniform in ``logit(m_hat)`` over ``[-m_range - 8 sigma, m_range + 8 sigma]`` and
        two tail bins take the rest of ``(0, 1)``; by default 8 bins per ``sigma`` (at
        most 4001).  With ``binning="mhat"`` the ``n_outputs`` bins are uniform in
        ``m_hat`` over ``(0, 1)``, which models a receiver with a fixed output resolution.
    tol : float, default 1e-4
        Stop when the Blahut-Arimoto upper and lower bounds agree within ``tol`` bits.
    max_iter : int, default 50000
        Iteration limit; ``converged`` reports whether ``tol`` was reached.
    binning : {"logit", "mhat"}, default "logit"
        How the output is binned (see ``n_outputs``).

    Returns
    -------
    Capacity
        ``capacity_bits``, the upper bound, the input grid, the optimal input distribution,
        the output bin edges, the iteration count and whether it converged.
    """
    sigma = check_sigma(sigma)
    _check_m_range(m_range)
    require(isinstance(tol, (int, float, np.floating)) and tol > 0, f"tol must be > 0, got {tol!r}")
    require(
        isinstance(max_iter, (int, np.integer)) and max_iter >= 1,
        f"max_iter must be a positive integer, got {max_iter!r}",
    )
    require(binning in ("logit", "mhat"), f"binning must be 'logit' or 'mhat', got {binning!r}")
    a = float(m_range)
    ratio = a / sigma
    auto_inputs = max(2.0 * _INPUTS_PER_SIGMA * ratio + 1.0, 33.0)
    n_in = _resolution(n_inputs, auto_inputs, _MAX_AUTO_INPUTS, "n_inputs", 2)
    if n_inputs is None and n_in % 2 == 0:
        n_in += 1  # odd: the grid contains m = 0
    auto_outputs = _BINS_PER_SIGMA * (2.0 * ratio + 2.0 * _TAIL_SIGMAS) + 2.0
    min_out = 3 if binning == "logit" else 2  # logit bins: two tails and at least one inside
    n_out = _resolution(n_outputs, auto_outputs, _MAX_AUTO_OUTPUTS, "n_outputs", min_out)
    require(
        n_in * n_out <= _MAX_MATRIX_ENTRIES,
        f"n_inputs * n_outputs = {n_in * n_out} is too large (at most {_MAX_MATRIX_ENTRIES})",
    )

    inputs = np.linspace(-a, a, n_in)
    if binning == "logit":
        reach = a + _TAIL_SIGMAS * sigma
        inner = np.linspace(-reach, reach, n_out - 1)
        logit_edges = np.concatenate(([-np.inf], inner, [np.inf]))
        edges = np.concatenate(([0.0], expit(inner), [1.0]))
    else:
        edges = np.linspace(0.0, 1.0, n_out + 1)
        with np.errstate(divide="ignore"):
            logit_edges = logit(edges)
    w = _transition_matrix(inputs, logit_edges, sigma)

    w = w[:, w.max(axis=0) > 0]  # drop bins no input can reach (underflow far in the tails)
    neg_entropy = _row_neg_entropies(w)
    p = np.full(n_in, 1.0 / n_in)
    lower = upper = 0.0
    converged = False
    iterations = 0
    tol_nats = tol * math.log(2.0)
    for iterations in range(1, max_iter + 1):  # noqa: B007 - the count is reported
        q = p @ w
        d = neg_entropy - w @ np.log(q)  # D(W_i || q), nats
        lower = float(p @ d)
        upper = float(d.max())
        if upper - lower < tol_nats:
            converged = True
            break
        logp = np.log(np.maximum(p, 1e-300)) + d
        logp -= logp.max()
        p = np.exp(logp)
        p /= p.sum()
    return Capacity(
        capacity_bits=lower / math.log(2.0),
        upper_bound_bits=upper / math.log(2.0),
        inputs=inputs,
        input_probs=p,
        output_edges=edges,
        iterations=iterations,
        converged=converged,
        sigma=sigma,
        m_range=a,
    )


@dataclass(frozen=True)
class ConvergenceCheck(Readable):
    """The result of :func:`capacity_convergence`.

    Attributes
    ----------
    coarse_bits, fine_bits : float
        Capacity on the given grids and on grids with twice the resolution.
    change_bits : float
        ``fine_bits - coarse_bits``; small when the grids are fine enough.
    n_inputs, n_outputs : tuple of int
        ``(coarse, fine)`` grid sizes.
    """

    coarse_bits: float
    fine_bits: float
    change_bits: float
    n_inputs: tuple[int, int]
    n_outputs: tuple[int, int]


def capacity_convergence(
    sigma: float,
    m_range: float = 10.0,
    n_inputs: int | None = None,
    n_outputs: int | None = None,
    tol: float = 1e-4,
) -> ConvergenceCheck:
    """Compare :func:`channel_capacity` with both grids at double resolution.

    The fine input grid contains the coarse one (``2 n - 1`` points); the fine output grid
    halves every inner logit bin.  Both refinements can only raise the discretised
    capacity, so ``change_bits`` measures how far the coarse value is from converged.

    Parameters
    ----------
    sigma, m_range, tol
        As in :func:`channel_capacity`.
    n_inputs, n_outputs : int, optional
        The coarse grid sizes; by default those :func:`channel_capacity` picks.

    Returns
    -------
    ConvergenceCheck
        Both capacities, their difference and the grid sizes.
    """
    coarse = channel_capacity(sigma, m_range, n_inputs, n_outputs, tol=tol)
    n_in = coarse.inputs.size
    n_out = coarse.output_edges.size - 1
    fine_in = 2 * n_in - 1
    fine_out = 2 * (n_out - 2) + 2  # the inner bins halved, the two tail bins kept
    fine = channel_capacity(sigma, m_range, fine_in, fine_out, tol=tol)
    return ConvergenceCheck(
        coarse_bits=coarse.capacity_bits,
        fine_bits=fine.capacity_bits,
        change_bits=fine.capacity_bits - coarse.capacity_bits,
        n_inputs=(n_in, fine_in),
        n_outputs=(n_out, fine_out),
    )


# ---------------------------------------------------------------------------------------------
# the figure
# ---------------------------------------------------------------------------------------------


def _density_grid(
    m_values: Sequence[float], sigma: float, lo: float, hi: float
) -> NDArray[np.float64]:
    """``m_hat`` points on ``[lo, hi]`` that resolve every curve: uniform in ``m_hat``, uniform
    in logit space, and dense in logit space around each ``m``, where the curves of large
    ``|m|`` have their narrow spikes next to 0 or 1."""
    pieces = [np.linspace(lo, hi, 401), expit(np.linspace(logit(lo), logit(hi), 401))]
    for m in m_values:
        pieces.append(expit(np.linspace(m - 8.0 * sigma, m + 8.0 * sigma, 401)))
    grid = np.unique(np.concatenate(pieces))
    return grid[(grid >= lo) & (grid <= hi)]


def _logit_ticks(lo: float) -> tuple[list[float], list[str]]:
    """A few symmetric ticks for a logit axis from ``lo`` to ``1 - lo``, compactly labelled."""
    decades = max(2, int(math.floor(-math.log10(lo))))
    step = max(1, math.ceil((decades - 1) / 2))
    powers = list(range(decades, 1, -step))  # 1e-1 would crowd 0.5
    ticks = [10.0**-j for j in powers] + [0.5] + [1.0 - 10.0**-j for j in reversed(powers)]
    labels = [f"1e-{j}" for j in powers] + ["0.5"] + [f"1-1e-{j}" for j in reversed(powers)]
    return ticks, labels


def plot_dru_density(
    sigmas: Sequence[float] = (0.5, 1.0, 2.0),
    eps: float = 0.1,
    m_values: Sequence[float] | None = None,
    m_range: float = 10.0,
    x_scale: Literal["logit", "linear"] = "logit",
) -> Figure:
    """Redraw the first figure of Appendix C: ``P(m_hat | m)`` for several ``m`` per ``sigma``.

    One panel per ``sigma``.  Each curve is ``p(m_hat | m)`` for one input ``m``, shaded
    where it exceeds ``eps`` (the dashed line).  The density axis is logarithmic because
    the curves of large ``|m|`` are tall, narrow spikes next to 0 and 1; for the same reason
    the ``m_hat`` axis is a logit axis by default.  The bars along the bottom mark the
    epsilon-supports of the levels of :func:`distinguishable_levels`, which tile ``(0, 1)``
    without overlapping (alternating colour and height); the title gives their count.

    Parameters
    ----------
    sigmas : sequence of float, default (0.5, 1.0, 2.0)
        Noise levels, one panel each.
    eps : float, default 0.1
        Density threshold for the shading and the levels.
    m_values : sequence of float, optional
        Inputs to draw curves for; by default each panel draws its own levels' inputs.
    m_range : float, default 10.0
        Input range for :func:`distinguishable_levels`.
    x_scale : {"logit", "linear"}, default "logit"
        Scale of the ``m_hat`` axis; ``"linear"`` looks like the paper's figure but squeezes
        the outermost levels against 0 and 1.

    Returns
    -------
    matplotlib.figure.Figure
        A figure with ``len(sigmas)`` axes.  It is built without pyplot, so nothing is shown
        and no GUI backend is needed; ``fig.savefig`` renders it with Agg.
    """
    from matplotlib.figure import Figure  # a plain Figure needs no pyplot or GUI backend
    from matplotlib.ticker import NullLocator

    sigmas = [float(s) for s in sigmas]
    require(len(sigmas) > 0, "sigmas must not be empty")
    require(x_scale in ("logit", "linear"), f"x_scale must be 'logit' or 'linear', got {x_scale!r}")
    if m_values is not None:
        m_values = [float(m) for m in m_values]
        require(len(m_values) > 0, "m_values must not be empty when given")
    fig = Figure(figsize=(4.4 * len(sigmas), 4.0), layout="constrained")
    axes = fig.subplots(1, len(sigmas), squeeze=False)[0]
    for ax, sigma in zip(axes, sigmas, strict=True):
        levels = distinguishable_levels(sigma, eps=eps, m_range=m_range)
        curves = levels.m_values if m_values is None else m_values
        if x_scale == "logit":  # show every support, however close to 0 or 1
            ends = [e for support in levels.supports for e in support]
            lo = float(np.clip(min(ends) / 3.0, 1e-12, 1e-3))
            hi = float(1.0 - np.clip((1.0 - max(ends)) / 3.0, 1e-12, 1e-3))
            lo = min(lo, 1.0 - hi)  # symmetric, so that the logit ticks are evenly spread
            hi = 1.0 - lo
        else:
            lo, hi = 1e-6, 1.0 - 1e-6
        s = _density_grid(curves, sigma, lo, hi)
        y_min, y_max = eps / 20.0, eps * 10.0
        for k, m in enumerate(curves):
            colour = f"C{k % 10}"
            p = dru_density(s, m, sigma)
            y_max = max(y_max, float(p.max()) * 2.0)
            ax.plot(s, np.maximum(p, y_min / 10.0), color=colour, lw=1.2, label=f"m = {m:.2f}")
            ax.fill_between(s, y_min, p, where=p > eps, color=colour, alpha=0.25, lw=0)
        ax.axhline(eps, color="0.4", ls="--", lw=0.8)
        ax.set_yscale("log")
        ax.set_ylim(y_min, y_max)
        if x_scale == "logit":
            ax.set_xscale("logit")
            ax.set_xlim(lo, hi)
            ax.set_xticks(*_logit_ticks(lo))
        else:
            ax.set_xlim(0.0, 1.0)
        transform = ax.get_xaxis_transform()  # x in data, y in axes coordinates
        for k, (a, b) in enumerate(levels.supports):
            ax.plot(
                [max(a, lo), min(b, hi)],
                [0.04 + 0.03 * (k % 2)] * 2,
                transform=transform,
                color="tab:blue" if k % 2 == 0 else "navy",
                lw=4,
                solid_capstyle="butt",
            )
        ax.xaxis.set_minor_locator(NullLocator())  # hundreds of minor ticks add only time
        ax.yaxis.set_minor_locator(NullLocator())
        ax.set_title(f"sigma = {sigma:g}: {levels.count} levels (eps = {eps:g})")
        ax.set_xlabel("m_hat")
        ax.set_ylabel("P(m_hat | m)")
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=3)
    return fig
