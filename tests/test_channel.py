"""The DRU as a channel: density, distinguishable levels, capacity and the Appendix C figure."""

from __future__ import annotations

import math

import numpy as np
import pytest
from matplotlib.figure import Figure
from scipy.special import expit, logit

from protocolscope.analysis import (
    capacity_convergence,
    channel_capacity,
    distinguishable_levels,
    dru_density,
    dru_support,
    plot_dru_density,
)
from protocolscope.errors import ProtocolscopeError


def _paper_density_as_printed(m_hat: np.ndarray, m: float, sigma: float) -> np.ndarray:
    """Equation of Appendix C exactly as printed (three errors, see docs/channel.md)."""
    return np.exp(-((m - np.log(1.0 / m_hat - 1.0)) ** 2) / sigma**2) / (
        np.sqrt(2 * np.pi * sigma) * m_hat * (1 - m_hat)
    )


def _logit_grid(m: float, sigma: float, n: int = 20001) -> np.ndarray:
    """``m_hat`` points uniform in logit space around ``m``: they resolve the edge spikes."""
    return expit(np.linspace(m - 12 * sigma, m + 12 * sigma, n))


# --- density -----------------------------------------------------------------------------------


@pytest.mark.parametrize("sigma", [0.3, 1.0, 2.5])
@pytest.mark.parametrize("m", [-8.0, -2.0, 0.0, 1.5, 6.0])
def test_density_integrates_to_one(m: float, sigma: float) -> None:
    s = _logit_grid(m, sigma)  # a non-uniform grid in m_hat: plain trapezoid in m_hat space
    assert np.trapezoid(dru_density(s, m, sigma), s) == pytest.approx(1.0, abs=1e-4)


def test_density_integrates_to_one_on_a_uniform_grid() -> None:
    s = np.linspace(0.0, 1.0, 200_001)  # includes both end points, where the density is 0
    for m, sigma in [(0.5, 0.7), (-1.0, 1.0), (0.0, 2.0)]:
        assert np.trapezoid(dru_density(s, m, sigma), s) == pytest.approx(1.0, abs=1e-4)


@pytest.mark.parametrize(("m", "sigma"), [(0.5, 1.0), (-1.5, 0.5), (0.0, 2.0)])
def test_density_matches_a_monte_carlo_histogram(m: float, sigma: float) -> None:
    n = 200_000
    rng = np.random.default_rng(1234)
    samples = expit(m + sigma * rng.standard_normal(n))
    edges = np.linspace(0.0, 1.0, 41)
    observed, _ = np.histogram(samples, bins=edges)
    expected = np.empty(edges.size - 1)
    for k in range(expected.size):
        sub = np.linspace(edges[k], edges[k + 1], 401)
        expected[k] = n * np.trapezoid(dru_density(sub, m, sigma), sub)
    assert expected.sum() == pytest.approx(n, rel=1e-3)
    assert np.all(np.abs(observed - expected) <= 5.0 * np.sqrt(expected) + 5.0)


def test_density_is_zero_at_and_outside_the_end_points() -> None:
    p = dru_density([-0.5, 0.0, 1.0, 1.5], 0.0, 1.0)
    assert np.array_equal(p, np.zeros(4))
    assert dru_density(1e-12, 0.0, 1.0) < 1e-100  # and tends to 0 there


def test_density_broadcasts() -> None:
    m_hat = np.array([0.1, 0.5, 0.9])[:, None]
    m = np.array([-1.0, 0.0, 1.0, 2.0])
    p = dru_density(m_hat, m, 1.0)
    assert p.shape == (3, 4)
    assert p[1, 1] == pytest.approx(4.0 / math.sqrt(2 * math.pi))  # at m_hat = 1/2, m = 0
    assert dru_density(0.3, 0.2, 1.0).shape == ()


def test_density_is_the_change_of_variables_of_a_gaussian() -> None:
    x = np.linspace(-4, 4, 9)
    s = expit(x)
    gauss = np.exp(-((x - 0.7) ** 2) / (2 * 1.3**2)) / (math.sqrt(2 * math.pi) * 1.3)
    np.testing.assert_allclose(dru_density(s, 0.7, 1.3) * s * (1 - s), gauss, rtol=1e-10)


def test_the_papers_printed_formula_is_wrong() -> None:
    """As printed it integrates to sqrt(sigma / 2), not 1, and is mirrored in m."""
    for sigma in (0.5, 1.0, 3.0):
        s = _logit_grid(0.0, sigma)
        total = np.trapezoid(_paper_density_as_printed(s, 1.0, sigma), s)
        assert total == pytest.approx(math.sqrt(sigma / 2), rel=1e-4)
    # at sigma = 2 the two normalisation errors cancel: it is the true density of -m with
    # noise std sqrt(2), so its mass sits on the wrong side of 1/2
    s = np.linspace(0.01, 0.99, 99)
    np.testing.assert_allclose(
        _paper_density_as_printed(s, 1.5, 2.0), dru_density(s, -1.5, math.sqrt(2)), rtol=1e-10
    )
    assert dru_density(0.8, 1.5, 2.0) > dru_density(0.2, 1.5, 2.0)
    assert _paper_density_as_printed(np.array(0.8), 1.5, 2.0) < dru_density(0.8, 1.5, 2.0)


@pytest.mark.parametrize("sigma", [0.0, -1.0, float("nan"), float("inf")])
def test_sigma_must_be_positive(sigma: float) -> None:
    with pytest.raises(ProtocolscopeError, match="sigma"):
        dru_density(0.5, 0.0, sigma)
    with pytest.raises(ProtocolscopeError, match="sigma"):
        distinguishable_levels(sigma)
    with pytest.raises(ProtocolscopeError, match="sigma"):
        channel_capacity(sigma)


def test_bad_eps_and_range_are_refused() -> None:
    with pytest.raises(ProtocolscopeError, match="eps"):
        distinguishable_levels(1.0, eps=0.0)
    with pytest.raises(ProtocolscopeError, match="too large"):
        distinguishable_levels(20.0, eps=0.1)  # some supports would be empty
    with pytest.raises(ProtocolscopeError, match="m_range"):
        distinguishable_levels(1.0, m_range=-1.0)
    with pytest.raises(ProtocolscopeError, match="m_range"):
        channel_capacity(1.0, m_range=0.0)
    with pytest.raises(ProtocolscopeError, match="binning"):
        channel_capacity(1.0, binning="bits")  # type: ignore[arg-type]


# --- distinguishable levels ---------------------------------------------------------------------


def test_support_is_where_the_density_exceeds_eps() -> None:
    for m, sigma in [(-3.0, 0.5), (0.0, 1.0), (2.0, 1.4)]:
        lo, hi = dru_support(m, sigma, eps=0.1)
        assert dru_density(lo, m, sigma) == pytest.approx(0.1, rel=1e-6)
        assert dru_density(hi, m, sigma) == pytest.approx(0.1, rel=1e-6)
        inside = np.linspace(lo, hi, 1001)[1:-1]
        assert np.all(dru_density(inside, m, sigma) > 0.1)  # sigma^2 <= 2: one interval
        outside = np.concatenate([np.linspace(1e-9, lo, 200)[:-1], np.linspace(hi, 1, 200)[1:]])
        assert np.all(dru_density(outside, m, sigma) <= 0.1 + 1e-9)


@pytest.mark.parametrize("sigma", [2.0, 2.5, 3.0, 4.0])
def test_sigma_two_and_above_leave_one_bit(sigma: float) -> None:
    levels = distinguishable_levels(sigma, eps=0.1)
    assert levels.count == 2
    assert levels.bits == 1.0


def test_sigma_two_leaves_one_bit_on_the_papers_decodable_range() -> None:
    # the paper's "decodable range": m_hat in [0.01, 0.99]
    assert distinguishable_levels(2.0, m_range=float(logit(0.99))).count == 2


def test_less_noise_gives_more_levels() -> None:
    counts = {s: distinguishable_levels(s).count for s in (0.5, 1.0, 1.5, 2.0, 3.0)}
    assert counts[0.5] > counts[1.0] > counts[2.0]
    assert counts == {0.5: 6, 1.0: 3, 1.5: 2, 2.0: 2, 3.0: 2}


def test_levels_are_monotone_non_increasing_in_sigma() -> None:
    sigmas = np.arange(0.3, 4.45, 0.2)
    counts = [distinguishable_levels(float(s)).count for s in sigmas]
    assert all(a >= b for a, b in zip(counts, counts[1:], strict=False))
    assert counts[0] > 2 and counts[-1] == 2


def test_levels_form_a_tight_non_overlapping_chain() -> None:
    for sigma in (0.5, 1.0, 3.0):
        levels = distinguishable_levels(sigma)
        assert levels.m_values[0] == -levels.m_range
        steps = zip(levels.m_values, levels.m_values[1:], strict=False)
        assert all(a < b <= levels.m_range for a, b in steps)
        for k in range(levels.count - 1):
            assert levels.supports[k][1] <= levels.supports[k + 1][0] + 1e-12
            # greedy: a slightly smaller next value would overlap the previous support
            earlier = dru_support(levels.m_values[k + 1] - 1e-4, sigma)
            assert earlier[0] < levels.supports[k][1]
        assert levels.intervals[-1][1] == levels.m_range
        # no further level fits: the right edge still overlaps the last support
        assert dru_support(levels.m_range, sigma)[0] < levels.supports[-1][1] or (
            levels.m_values[-1] == levels.m_range
        )


def test_levels_depend_on_the_range() -> None:
    assert distinguishable_levels(2.0, m_range=50.0).count > 2  # more range, more levels
    assert distinguishable_levels(3.0, m_range=float(logit(0.99))).count == 1  # noise swamps it


# --- capacity ------------------------------------------------------------------------------------


def test_capacity_falls_as_noise_grows() -> None:
    caps = [channel_capacity(s, m_range=5.0).capacity_bits for s in (0.5, 1.0, 2.0, 4.0)]
    assert all(a > b for a, b in zip(caps, caps[1:], strict=False))


@pytest.mark.parametrize(("sigma", "m_range"), [(1.0, 3.0), (2.0, 6.0), (2.0, 10.0), (3.0, 10.0)])
def test_capacity_is_at_least_one_bit_when_the_range_is_wide(sigma: float, m_range: float) -> None:
    result = channel_capacity(sigma, m_range=m_range)
    assert result.converged
    assert result.capacity_bits >= 1.0


def test_capacity_depends_only_on_the_ratio() -> None:
    a = channel_capacity(1.0, m_range=4.0).capacity_bits
    b = channel_capacity(0.5, m_range=2.0).capacity_bits
    assert a == pytest.approx(b, abs=1e-6)
    # bins uniform in m_hat are not scaled with sigma, yet they reach the same value
    c = channel_capacity(0.5, m_range=1.5, binning="mhat", n_outputs=2000).capacity_bits
    d = channel_capacity(1.0, m_range=3.0, binning="mhat", n_outputs=2000).capacity_bits
    e = channel_capacity(1.0, m_range=3.0).capacity_bits
    assert c == pytest.approx(e, abs=2e-3)
    assert d == pytest.approx(e, abs=2e-3)


def test_capacity_grows_without_bound_with_the_range() -> None:
    ratios = (1.0, 3.0, 10.0, 30.0)
    caps = [channel_capacity(1.0, m_range=r).capacity_bits for r in ratios]
    assert all(a < b for a, b in zip(caps, caps[1:], strict=False))
    for r, c in zip(ratios, caps, strict=True):
        upper = 0.5 * math.log2(1 + r**2)  # the peak limit implies power <= r^2
        lower = 0.5 * math.log2(1 + 2 * r**2 / (math.pi * math.e))  # uniform input, EPI
        assert lower <= c <= upper
    assert caps[-1] - caps[-2] > 1.0  # about log2(3) more bits for 3 times the range


def test_small_ratio_capacity_is_the_binary_input_channel() -> None:
    """For m_range / sigma <= 1.6 the optimal input is +-m_range (Smith 1971)."""
    a = 1.0
    result = channel_capacity(1.0, m_range=a)
    near_the_ends = np.abs(result.inputs) >= 0.9 * a  # BA leaves a little mass a step inside
    assert result.input_probs[near_the_ends].sum() > 0.99
    assert result.input_probs[result.inputs < 0].sum() == pytest.approx(0.5, abs=1e-6)
    z = np.linspace(-12, 12, 200_001)
    phi = np.exp(-(z**2) / 2) / math.sqrt(2 * math.pi)
    binary = 1.0 - np.trapezoid(phi * np.logaddexp(0.0, -2 * a * (a + z)), z) / math.log(2)
    assert result.capacity_bits == pytest.approx(binary, abs=2e-3)


def test_capacity_grid_is_converged() -> None:
    check = capacity_convergence(1.0, m_range=5.0)
    assert check.n_inputs[1] == 2 * check.n_inputs[0] - 1
    assert abs(check.change_bits) < 0.01


def test_a_coarse_mhat_resolution_caps_the_information() -> None:
    exact = channel_capacity(1.0, m_range=10.0).capacity_bits
    coarse = channel_capacity(1.0, m_range=10.0, binning="mhat", n_outputs=200).capacity_bits
    assert coarse < exact - 0.2


def test_a_two_bin_receiver_is_a_binary_symmetric_channel() -> None:
    """Bins [0, 1/2) and [1/2, 1]: the sign of m + noise, at most one bit."""
    a, sigma = 3.0, 1.0
    result = channel_capacity(sigma, m_range=a, binning="mhat", n_outputs=2)
    flip = 0.5 * math.erfc(a / (sigma * math.sqrt(2)))  # best inputs are +-a
    h = -flip * math.log2(flip) - (1 - flip) * math.log2(1 - flip)
    assert result.capacity_bits == pytest.approx(1.0 - h, abs=1e-4)


def test_capacity_result_is_a_distribution() -> None:
    result = channel_capacity(2.0, m_range=4.0)
    assert result.input_probs.shape == result.inputs.shape
    assert result.input_probs.sum() == pytest.approx(1.0)
    assert result.capacity_bits <= result.upper_bound_bits
    assert result.output_edges[0] == 0.0 and result.output_edges[-1] == 1.0
    assert result.iterations >= 1


# --- figure -------------------------------------------------------------------------------------


def test_figure_builds_and_saves(tmp_path) -> None:
    fig = plot_dru_density()
    assert isinstance(fig, Figure)
    assert len(fig.axes) == 3
    out = tmp_path / "dru.png"
    fig.savefig(out, dpi=60)
    assert out.stat().st_size > 1000

    one = plot_dru_density(sigmas=(1.0,), m_values=[-3.0, 0.0, 3.0])
    assert len(one.axes) == 1
