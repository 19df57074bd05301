"""Exact 1-D Gaussian interval bounds: soundness (sampling, quad, Monte Carlo, mpmath) and exactness."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import integrate, optimize, stats

from dkl2prism.bounds.transitions import (
    TINY,
    complement_product_bounds,
    gaussian_interval_mass,
    gaussian_outside_mass,
    product_bounds,
)
from dkl2prism.errors import ImdpError

mpmath = pytest.importorskip("mpmath")
mpmath.mp.dps = 60


def exact_mass(a: float, b: float, m: float, s: float) -> float:
    """Mass of N(m, s²) on [a, b] in 60-digit arithmetic (independent of the code under test)."""
    A = mpmath.mpf(a) if np.isfinite(a) else -mpmath.inf
    B = mpmath.mpf(b) if np.isfinite(b) else mpmath.inf
    m_, s_ = mpmath.mpf(m), mpmath.mpf(s)
    if A >= m_:  # right tail: difference of upper tails (relative precision at any magnitude)
        return float(
            (mpmath.erfc((A - m_) / (s_ * mpmath.sqrt(2))) - mpmath.erfc((B - m_) / (s_ * mpmath.sqrt(2))))
            / 2
        )
    if B <= m_:
        return exact_mass(-b, -a, -m, s)
    return float(mpmath.ncdf((B - m_) / s_) - mpmath.ncdf((A - m_) / s_))


def ref_mass(a: np.ndarray, b: np.ndarray, m: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Float reference: scipy.stats tails chosen by where the interval lies (no 1 − Φ cancellation)."""
    al, be = (a - m) / s, (b - m) / s
    right = stats.norm.sf(al) - stats.norm.sf(be)
    left = stats.norm.cdf(be) - stats.norm.cdf(al)
    mid = 1.0 - stats.norm.cdf(al) - stats.norm.sf(be)
    return np.where(al >= 0, right, np.where(be <= 0, left, mid))


def random_cases(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    """Intervals and boxes of every kind: narrow/wide, near/far (tails), half-lines, wide/narrow boxes."""
    a = rng.uniform(-3, 3, n)
    w = 10 ** rng.uniform(-2, 1, n)
    b = a + w
    half = rng.uniform(size=n)
    a = np.where(half < 0.1, -np.inf, a)
    b = np.where((half >= 0.1) & (half < 0.2), np.inf, b)
    m_lo = rng.uniform(-6, 6, n)
    m_hi = m_lo + np.where(rng.uniform(size=n) < 0.15, 0.0, 10 ** rng.uniform(-3, 0.7, n))
    s_lo = 10 ** rng.uniform(-1.5, 0.5, n)
    s_hi = s_lo * np.where(rng.uniform(size=n) < 0.15, 1.0, 10 ** rng.uniform(0, 1.2, n))
    return a, b, m_lo, m_hi, s_lo**2, s_hi**2


def check_samples(cases: tuple[np.ndarray, ...], per_case: int, rng: np.random.Generator) -> int:
    a, b, m_lo, m_hi, v_lo, v_hi = cases
    lo, hi = gaussian_interval_mass(a, b, m_lo, m_hi, v_lo, v_hi)
    assert np.all(lo > 0) and np.all(lo <= hi) and np.all(hi <= 1)
    u = rng.uniform(size=(per_case, a.size))
    # include the box corners (where the minimum is attained) among the samples
    u[:4] = np.array([0.0, 0.0, 1.0, 1.0])[:, None]
    m = m_lo + u * (m_hi - m_lo)
    uv = rng.uniform(size=(per_case, a.size))
    uv[:4] = np.array([0.0, 1.0, 0.0, 1.0])[:, None]
    s = np.sqrt(v_lo + uv * (v_hi - v_lo))
    h = ref_mass(a, b, m, s)
    # the float reference itself has relative error ~1e-15 (far below the bounds' 1e-12 margins); a true
    # mass below the smallest normal double has its lower bound stored as that double (by design)
    below_tiny = (lo == TINY) & (h < TINY)
    bad = ((h < lo) & ~below_tiny) | (h > hi)
    assert not bad.any(), f"{int(bad.sum())} samples outside their bounds"
    return int(h.size)


def test_interior_variance_peak_is_found() -> None:
    # a = 0, b = 1, m = −1, s ∈ [0.5, 3]: the paper's rule (max over the two variance ends) gives 0.1169
    lo, hi = gaussian_interval_mass(0.0, 1.0, -1.0, -1.0, 0.25, 9.0)
    ends = [exact_mass(0, 1, -1, s) for s in (0.5, 3.0)]
    assert ends[0] == pytest.approx(0.0227, abs=1e-4) and ends[1] == pytest.approx(0.1169, abs=1e-4)
    res = optimize.minimize_scalar(
        lambda s: -exact_mass(0, 1, -1, s), bounds=(0.5, 3.0), method="bounded", options={"xatol": 1e-10}
    )
    assert res.x == pytest.approx(1.471, abs=1e-3)
    peak = -res.fun
    assert peak == pytest.approx(0.1613, abs=1e-4)
    assert hi >= peak and hi - peak < 1e-10  # ours is the true maximum (rounded up), not 0.1169
    assert hi > max(ends) + 0.04
    assert lo <= ends[0] and ends[0] - lo < 1e-12


@pytest.mark.parametrize(
    "a, b, m_lo, m_hi, s_lo, s_hi",
    [
        (0.0, 1.0, 0.2, 0.4, 0.1, 0.3),  # mean box inside: max at c-nearest point, s_lo
        (0.0, 1.0, 0.7, 2.0, 0.5, 0.6),  # mean box straddles b
        (0.0, 1.0, -2.0, -1.5, 0.2, 4.0),  # outside, peak inside the s range
        (0.0, 1.0, 1.0, 1.0, 0.1, 2.0),  # m on an end (d1 = 0): max at s_lo
        (-np.inf, 0.5, 0.0, 1.0, 0.3, 1.0),  # half-lines
        (0.5, np.inf, -2.0, 0.0, 0.3, 1.0),
        (5.0, 5.01, 0.0, 0.1, 0.5, 0.8),  # narrow, in the tail
    ],
)
def test_exact_extremes_against_dense_search(
    a: float, b: float, m_lo: float, m_hi: float, s_lo: float, s_hi: float
) -> None:
    lo, hi = gaussian_interval_mass(a, b, m_lo, m_hi, s_lo**2, s_hi**2)
    mm, ss = np.meshgrid(np.linspace(m_lo, m_hi, 401), np.linspace(s_lo, s_hi, 401))
    h = ref_mass(np.full(mm.shape, a), np.full(mm.shape, b), mm, ss)
    true_min = min(exact_mass(a, b, m, s) for m in (m_lo, m_hi) for s in (s_lo, s_hi))
    assert lo <= true_min and true_min - lo <= 1e-10 * true_min + 1e-300  # exact min, rounded down
    assert h.min() >= lo
    assert hi >= h.max()
    # the maximum: refine the grid's best point with a bounded search over s at m_near
    c = 0.5 * (a + b) if np.isfinite(a) and np.isfinite(b) else (-np.inf if np.isinf(a) else np.inf)
    m_near = float(np.clip(c, m_lo, m_hi))
    res = optimize.minimize_scalar(
        lambda s: -exact_mass(a, b, m_near, s),
        bounds=(s_lo, s_hi),
        method="bounded",
        options={"xatol": 1e-12},
    )
    true_max = max(-res.fun, exact_mass(a, b, m_near, s_lo), exact_mass(a, b, m_near, s_hi))
    assert hi >= true_max and hi - true_max <= 1e-10 * true_max + 1e-300


def test_paper_rule_too_small_often_ours_never() -> None:
    rng = np.random.default_rng(1)
    n = 3000
    a = np.zeros(n)
    b = np.ones(n)
    m = rng.uniform(-3, -0.01, n)  # outside, left of the interval
    s_lo = rng.uniform(0.05, 1.0, n)
    s_hi = s_lo + rng.uniform(0.1, 3.0, n)
    lo, hi = gaussian_interval_mass(a, b, m, m, s_lo**2, s_hi**2)
    paper = np.maximum(ref_mass(a, b, m, s_lo), ref_mass(a, b, m, s_hi))
    grid = np.linspace(0, 1, 401)[:, None]
    dense = ref_mass(a, b, m, s_lo + grid * (s_hi - s_lo)).max(axis=0)
    assert np.all(hi >= dense)
    assert np.count_nonzero(paper < dense - 1e-6) > 300  # the paper's rule under-states many of them


def test_random_boxes_sampled_1e5() -> None:
    rng = np.random.default_rng(2)
    cases = random_cases(rng, 400)
    assert check_samples(cases, 250, rng) == 100_000


@pytest.mark.slow
def test_random_boxes_sampled_1e6() -> None:
    rng = np.random.default_rng(3)
    total = 0
    for _ in range(10):
        total += check_samples(random_cases(rng, 2000), 50, rng)
    assert total == 1_000_000


def test_quad_and_monte_carlo_inside_bounds() -> None:
    rng = np.random.default_rng(4)
    for _ in range(40):
        a = rng.uniform(-2, 2)
        b = a + rng.uniform(0.05, 2.0)
        m_lo = rng.uniform(-3, 3)
        m_hi = m_lo + rng.uniform(0, 1)
        s_lo = rng.uniform(0.1, 1)
        s_hi = s_lo + rng.uniform(0, 1)
        lo, hi = gaussian_interval_mass(a, b, m_lo, m_hi, s_lo**2, s_hi**2)
        m = rng.uniform(m_lo, m_hi)
        s = rng.uniform(s_lo, s_hi)
        q, qerr = integrate.quad(
            lambda x, m=m, s=s: stats.norm.pdf(x, m, s), a, b, epsabs=1e-14, epsrel=1e-12
        )
        assert lo - qerr <= q <= hi + qerr
        x = rng.normal(m, s, 200_000)
        frac = float(np.mean((x >= a) & (x <= b)))
        se = np.sqrt(max(frac * (1 - frac), 1e-6) / x.size)
        assert lo - 5 * se <= frac <= hi + 5 * se


def test_tails_positive_and_accurate() -> None:
    # far intervals: lower bounds stay positive with full relative precision (no 1 − Φ cancellation)
    for a, b, m, s in [
        (10.0, 11.0, 0.0, 1.0),
        (30.0, 30.001, 0.0, 1.0),
        (-11.0, -10.0, 0.0, 1.0),
        (0.0, 0.1, 3.0, 0.1),
        (1.0, 1.5, 0.0, 0.04),
    ]:
        lo, hi = gaussian_interval_mass(a, b, m, m, s * s, s * s)
        ex = exact_mass(a, b, m, s)
        assert ex > 1e-300
        assert 0 < lo <= ex <= hi
        assert (ex - lo) / ex < 1e-9 and (hi - ex) / ex < 1e-9
    # below the smallest normal double: stored as that double (the deliberate rounding up), upper ≥ truth
    lo, hi = gaussian_interval_mass(40.0, 41.0, 0.0, 0.0, 1.0, 1.0)
    assert lo == TINY and hi >= exact_mass(40, 41, 0, 1)


def test_half_infinite_intervals() -> None:
    lo, hi = gaussian_interval_mass(-np.inf, 0.0, 0.5, 1.0, 0.25, 1.0)
    ex = [exact_mass(-np.inf, 0.0, m, s) for m in (0.5, 1.0) for s in (0.5, 1.0)]
    assert lo <= min(ex) <= max(ex) <= hi
    assert min(ex) - lo < 1e-12 and hi - exact_mass(-np.inf, 0.0, 0.5, 1.0) < 1e-12  # max at the widest s
    lo, hi = gaussian_interval_mass(0.0, np.inf, -1.0, 0.5, 0.25, 1.0)
    assert lo == pytest.approx(exact_mass(0, np.inf, -1.0, 0.5), rel=1e-10)
    assert hi == pytest.approx(exact_mass(0, np.inf, 0.5, 0.5), rel=1e-10)
    lo, hi = gaussian_interval_mass(-np.inf, np.inf, 0.0, 1.0, 1.0, 2.0)
    assert lo == 1.0 and hi == 1.0
    lo, hi = gaussian_interval_mass(50.0, np.inf, 0.0, 0.0, 1.0, 1.0)
    assert lo == TINY and hi >= TINY


def test_outside_mass_is_the_complement_without_cancellation() -> None:
    rng = np.random.default_rng(5)
    a, b, m_lo, m_hi, v_lo, v_hi = random_cases(rng, 300)
    fin = np.isfinite(a) & np.isfinite(b)
    args = (a[fin], b[fin], m_lo[fin], m_hi[fin], v_lo[fin], v_hi[fin])
    lo_in, hi_in = gaussian_interval_mass(*args)
    lo_out, hi_out = gaussian_outside_mass(*args)
    assert np.all(lo_out <= hi_out) and np.all(lo_out > 0)
    np.testing.assert_allclose(lo_out, 1 - hi_in, atol=1e-11)
    np.testing.assert_allclose(hi_out, 1 - lo_in, atol=1e-11)
    # a box deep inside a wide interval: the outside mass is tiny and kept to full relative precision
    lo, hi = gaussian_outside_mass(-10.0, 10.0, 0.0, 0.0, 1.0, 1.0)
    ex = 2 * float(mpmath.ncdf(-10))
    assert lo <= ex <= hi and (hi - lo) / ex < 1e-9


def test_products_and_complements_round_outward() -> None:
    lo, hi = product_bounds(
        np.array([[0.5, 0.25], [1e-200, 1e-200]]), np.array([[0.5, 0.5], [1e-200, 1e-200]])
    )
    assert lo[0] <= 0.125 <= hi[0] and lo[1] == TINY and hi[1] >= TINY
    o = np.array([[1e-12, 1e-13, 2e-12]])
    lo, hi = complement_product_bounds(o, o)
    ex = float(1 - (1 - mpmath.mpf(1e-12)) * (1 - mpmath.mpf(1e-13)) * (1 - mpmath.mpf(2e-12)))
    assert lo[0] <= ex <= hi[0] and (hi[0] - lo[0]) / ex < 1e-10


@pytest.mark.parametrize(
    "args, words",
    [
        ((1.0, 1.0, 0.0, 0.0, 1.0, 1.0), "a < b"),
        ((1.0, 0.0, 0.0, 0.0, 1.0, 1.0), "a < b"),
        ((np.nan, 1.0, 0.0, 0.0, 1.0, 1.0), "a < b"),
        ((0.0, 1.0, 1.0, 0.0, 1.0, 1.0), "m_lo <= m_hi"),
        ((0.0, 1.0, np.inf, np.inf, 1.0, 1.0), "finite"),
        ((0.0, 1.0, 0.0, 0.0, 0.0, 1.0), "0 < v_lo"),
        ((0.0, 1.0, 0.0, 0.0, 2.0, 1.0), "v_lo <= v_hi"),
        ((np.zeros(2), np.ones(3), 0.0, 0.0, 1.0, 1.0), "broadcast"),
    ],
)
def test_bad_input_is_a_clear_error(args: tuple, words: str) -> None:
    with pytest.raises(ImdpError, match=words):
        gaussian_interval_mass(*args)
