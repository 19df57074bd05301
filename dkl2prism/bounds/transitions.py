"""Exact, outward-rounded bounds on one-dimensional Gaussian interval masses (docs/soundness.md §1, §2).

For an interval [a, b] (a < b, either end may be infinite) let

    h(m, s) = Φ((b − m)/s) − Φ((a − m)/s)

be the mass of N(m, s²) on [a, b]. The mean ranges over [m_lo, m_hi] and the TOTAL variance
s² = (posterior variance) + (noise variance) over [v_lo, v_hi] (variances are added, not deviations).
With c = (a + b)/2:

- for fixed s, h is symmetric in m about c and falls as |m − c| grows;
- for fixed m strictly inside (a, b), h falls as s grows; for m outside (or on an end), h rises to a
  single peak at s* = sqrt((d2² − d1²) / (2 ln(d2/d1))) (d1, d2 = distances from m to the near and far
  ends) and then falls.

Hence (exactly, not as a relaxation):

- min h over the box is attained at a corner (m ∈ {m_lo, m_hi}, s ∈ {s_lo, s_hi}): we take the minimum
  over all four corners, which equals the true minimum (the true minimiser m_far is one of them) without
  deciding which end is farther from c in floating point;
- max h is attained at m_near = clip(c, m_lo, m_hi) and s = s_lo (m_near inside (a, b)) or
  s = clip(s*, s_lo, s_hi) (otherwise). We take the maximum over the three candidates
  s ∈ {s_lo, s_hi, clip(s*, s_lo, s_hi)} at m_near: each is a feasible value, one is the maximiser.

The paper's Theorem 1 takes the maximum over the two variance ends only and misses the interior peak
(a = 0, b = 1, m = −1, s ∈ [0.5, 3]: 0.1169 instead of 0.1613 at s ≈ 1.471).

Floating point. Masses are computed without cancellation: the interval is reflected (m ↦ −m) so that
it lies in the right tail or straddles 0; a tail mass is Q(α) − Q(β) with Q(x) = erfc(x/√2)/2 (both
terms small, each with full relative precision), a straddling mass is (erf(β/√2) − erf(α/√2))/2, a sum
of two positive terms. Each evaluation carries a rigorous-in-practice error bound

    err = REL_SPECIAL · (|X| + |Y| + D) + ARG_REL · (|α| φ(α) + |β| φ(β)),

covering (i) the special functions' relative error (Cephes/xsf document peaks of a few 1e-14; we allow
1e-12), (ii) the subtraction, and (iii) the rounding of the arguments α = (a − m)/s themselves
(≤ 8 ulp relative in α, amplified by the density φ). Lower bounds are value − err rounded toward −∞,
upper bounds value + err + TINY rounded toward +∞, both clipped to [0, 1]. Upper bounds at an
approximate s* lose only O(δ²) (s* is a stationary point), far inside REL_SPECIAL.

Lower bounds may come out below TINY = 2.2250738585072014e-308 (the smallest normal double) or as 0:
``floor`` says what to store then. The abstraction asks for 0 (a true lower bound, if a useless one) and
moves such successors into its ``truncated`` lump instead of raising their lower bound
(dkl2prism.abstraction.builder explains why a raised lower bound is unsound for unbounded reachability).
The stand-alone functions :func:`gaussian_interval_mass` and :func:`gaussian_outside_mass` keep the
default floor TINY and say so. Upper bounds are padded by TINY so that lower ≤ upper always holds and
underflowed upper bounds stay above the truth.

Every bound formed here carries a relative margin of at least REL_SPECIAL beyond its proof and one
``nextafter`` step, far more than the ≤ ½-ulp error of the 17-significant-digit decimal that the exported
files hold; so the decimals in the files are bounds too.
"""

from __future__ import annotations

import numpy as np
from scipy import special

from dkl2prism.errors import ImdpError

TINY = float(np.finfo(np.float64).tiny)  # 2.2250738585072014e-308, smallest normal double
EPS = float(np.finfo(np.float64).eps)
REL_SPECIAL = 1e-12  # allowed relative error of erf/erfc/log1p/expm1 and of short sums/products
ARG_REL = 16.0 * EPS  # relative error allowed in the arguments α = (a − m)/s (a few roundings, x2)
_SQRT_HALF = float(np.sqrt(0.5))
_INV_SQRT_2PI = float(1.0 / np.sqrt(2.0 * np.pi))


# ---------------------------------------------------------------------------------------------------
# Point evaluations with error bounds


def _density_term(x: np.ndarray) -> np.ndarray:
    """|x| φ(x), 0 at ±∞ (bounds how much Φ(x) moves when x has a small relative error)."""
    with np.errstate(over="ignore", invalid="ignore", under="ignore"):
        t = np.abs(x) * np.exp(-0.5 * x * x) * _INV_SQRT_2PI
    return np.where(np.isfinite(x), t, 0.0)


def _reflect(alpha: np.ndarray, beta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Map [α, β] to [−β, −α] where β ≤ 0 (mass is unchanged), so that afterwards α ≥ 0 or α < 0 < β."""
    flip = beta <= 0
    return np.where(flip, -beta, alpha), np.where(flip, -alpha, beta)


def _mass_and_error(alpha: np.ndarray, beta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Standard normal mass of [α, β] (α < β) and a bound on its absolute floating-point error."""
    alpha, beta = _reflect(alpha, beta)
    # Tail case (α ≥ 0): D = Q(α) − Q(β), Q(x) = erfc(x/√2)/2, both terms with full relative precision.
    x = 0.5 * special.erfc(alpha * _SQRT_HALF)
    y = 0.5 * special.erfc(beta * _SQRT_HALF)
    straddle = alpha < 0
    if np.any(straddle):
        # α < 0 < β: D = (erf(β/√2) + erf(−α/√2))/2, a sum of two non-negative terms.
        xs = 0.5 * special.erf(beta[straddle] * _SQRT_HALF)
        ys = 0.5 * special.erf(alpha[straddle] * _SQRT_HALF)  # ≤ 0
        x[straddle] = xs
        y[straddle] = ys
    d = x - y
    err = REL_SPECIAL * (np.abs(x) + np.abs(y) + np.abs(d)) + ARG_REL * (
        _density_term(alpha) + _density_term(beta)
    )
    return d, err


def _outside_and_error(alpha: np.ndarray, beta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Standard normal mass outside [α, β], Φ(α) + Q(β) (a sum, no cancellation), and its error bound."""
    o = 0.5 * special.erfc(-alpha * _SQRT_HALF) + 0.5 * special.erfc(beta * _SQRT_HALF)
    err = REL_SPECIAL * 2.0 * o + ARG_REL * (_density_term(alpha) + _density_term(beta))
    return o, err


def _standardise(a: np.ndarray, b: np.ndarray, m: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    with np.errstate(invalid="ignore"):
        return (a - m) / s, (b - m) / s


def _peak_sigma(a: np.ndarray, b: np.ndarray, m: np.ndarray) -> np.ndarray:
    """s* = sqrt((d2² − d1²) / (2 ln(d2/d1))) for m outside (a, b) (or on an end).

    Written without cancellation: d2² − d1² = w (d1 + d2) and ln(d2/d1) = log1p(w/d1), w = b − a.
    d1 = 0 (m on an end) gives s* = 0 (h then falls in s); an infinite far end gives s* = ∞ (the mass
    of a half-line not containing m grows with s).
    Values for m strictly inside (a, b) are meaningless and unused.
    """
    d1 = np.maximum(np.where(m <= a, a - m, m - b), 0.0)
    w = b - a
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        d2 = d1 + w
        s2 = w * (d1 + d2) / (2.0 * np.log1p(w / d1))
        s = np.sqrt(s2)
    s = np.where(d1 == 0, 0.0, s)
    s = np.where(np.isinf(w), np.inf, s)
    return np.where(np.isnan(s), 0.0, s)


# ---------------------------------------------------------------------------------------------------
# Box extrema


def _interval_bounds_from_sigma(
    a: np.ndarray,
    b: np.ndarray,
    m_lo: np.ndarray,
    m_hi: np.ndarray,
    s_lo: np.ndarray,
    s_hi: np.ndarray,
    outside: bool = False,
    floor: float = TINY,
) -> tuple[np.ndarray, np.ndarray]:
    """Outward-rounded [min, max] over the box of h (or of 1 − h if ``outside``), no input checks.

    a < b, m_lo ≤ m_hi, 0 < s_lo ≤ s_hi, broadcasting. See the module docstring for the maths. Lower
    bounds are stored as at least ``floor``: TINY for a final bound, 0 for a term that is summed
    afterwards (several TINY floors must not add up to more than one).
    """
    bc = np.broadcast_arrays(*(np.asarray(t, dtype=np.float64) for t in (a, b, m_lo, m_hi, s_lo, s_hi)))
    shape = bc[0].shape
    a, b, m_lo, m_hi, s_lo, s_hi = (t.reshape(-1) for t in bc)  # 1-D working copies (views where possible)
    # candidates for the minimum of h: the four corners; for the maximum: m_near with three s values
    with np.errstate(invalid="ignore"):
        c = 0.5 * a + 0.5 * b  # no overflow; nan for (−∞, ∞), inf-valued for half-lines
    c = np.where(np.isneginf(a), -np.inf, np.where(np.isposinf(b), np.inf, c))
    m_near = np.clip(c, m_lo, m_hi)
    s_star = np.clip(_peak_sigma(a, b, m_near), s_lo, s_hi)
    corners = [(m_lo, s_lo), (m_lo, s_hi), (m_hi, s_lo), (m_hi, s_hi)]
    nears = [(m_near, s_lo), (m_near, s_hi), (m_near, s_star)]
    evaluate = _outside_and_error if outside else _mass_and_error
    # h's minimisers (corners) are the complement's maximisers and vice versa.
    low_points, high_points = (nears, corners) if outside else (corners, nears)
    lo = np.full(a.shape, np.inf)
    for m, s in low_points:
        v, e = evaluate(*_standardise(a, b, m, s))
        lo = np.minimum(lo, v - e)
    hi = np.full(a.shape, -np.inf)
    for m, s in high_points:
        v, e = evaluate(*_standardise(a, b, m, s))
        hi = np.maximum(hi, v + e)
    lo = np.clip(np.nextafter(lo, -np.inf), floor, 1.0)
    hi = np.clip(np.nextafter(hi + TINY, np.inf), TINY, 1.0)
    whole_line = np.isneginf(a) & np.isposinf(b)
    if np.any(whole_line):  # mass exactly 1 (complement exactly 0, stored as [TINY, TINY])
        lo = np.where(whole_line, floor if outside else 1.0, lo)
        hi = np.where(whole_line, TINY if outside else 1.0, hi)
    return lo.reshape(shape), hi.reshape(shape)


def gaussian_interval_mass(
    a: np.ndarray | float,
    b: np.ndarray | float,
    m_lo: np.ndarray | float,
    m_hi: np.ndarray | float,
    v_lo: np.ndarray | float,
    v_hi: np.ndarray | float,
) -> tuple[np.ndarray, np.ndarray]:
    """Bounds [p_lo, p_hi] on the mass of N(m, s²) on [a, b] over m ∈ [m_lo, m_hi], s² ∈ [v_lo, v_hi].

    v_lo, v_hi are TOTAL variances (posterior variance + noise variance). All arguments broadcast; a
    may be −∞ and b +∞ (half-lines). The bounds are the exact extrema rounded outward: p_lo is rounded
    down but stored as at least the smallest normal double TINY — a deliberate rounding *up* where the
    true minimum is below TINY, so do not use these lower bounds where that matters (the abstraction does
    not: it uses floor 0); p_hi is rounded up; both lie in [0, 1] and p_lo ≤ p_hi.
    """
    arrs = [np.asarray(t, dtype=np.float64) for t in (a, b, m_lo, m_hi, v_lo, v_hi)]
    try:
        a_, b_, ml, mh, vl, vh = np.broadcast_arrays(*arrs)
    except ValueError as exc:
        raise ImdpError(f"gaussian_interval_mass: arguments do not broadcast together ({exc})") from None
    _check_interval_args(a_, b_, ml, mh, vl, vh)
    return _interval_bounds_from_sigma(a_, b_, ml, mh, np.sqrt(vl), np.sqrt(vh))


def _check_interval_args(
    a: np.ndarray, b: np.ndarray, m_lo: np.ndarray, m_hi: np.ndarray, v_lo: np.ndarray, v_hi: np.ndarray
) -> None:
    if np.any(np.isnan(a) | np.isnan(b) | np.isposinf(a) | np.isneginf(b)) or np.any(~(a < b)):
        raise ImdpError(
            "gaussian_interval_mass: every interval needs a < b (a may be -inf, b may be +inf, no NaN); "
            "check the partition's cell bounds"
        )
    if not (np.all(np.isfinite(m_lo)) and np.all(np.isfinite(m_hi))) or np.any(m_lo > m_hi):
        raise ImdpError(
            "gaussian_interval_mass: mean bounds must be finite with m_lo <= m_hi; check the posterior "
            "mean bounds from the bounds stage"
        )
    if (
        not (np.all(np.isfinite(v_lo)) and np.all(np.isfinite(v_hi)))
        or np.any(v_lo <= 0)
        or np.any(v_lo > v_hi)
    ):
        raise ImdpError(
            "gaussian_interval_mass: total variances must be finite with 0 < v_lo <= v_hi (posterior "
            "variance plus noise variance, added as variances)"
        )


def gaussian_outside_mass(
    a: np.ndarray | float,
    b: np.ndarray | float,
    m_lo: np.ndarray | float,
    m_hi: np.ndarray | float,
    v_lo: np.ndarray | float,
    v_hi: np.ndarray | float,
) -> tuple[np.ndarray, np.ndarray]:
    """Bounds on the mass of N(m, s²) OUTSIDE [a, b] (= 1 − h), computed as a sum of two tails.

    min (1 − h) = 1 − max h at h's maximiser, max (1 − h) = 1 − min h at a corner. Same rounding as
    :func:`gaussian_interval_mass` (lower bounds at least TINY, which for a true value of exactly 0,
    only possible for the whole line, is the deliberate rounding up).
    """
    arrs = [np.asarray(t, dtype=np.float64) for t in (a, b, m_lo, m_hi, v_lo, v_hi)]
    try:
        a_, b_, ml, mh, vl, vh = np.broadcast_arrays(*arrs)
    except ValueError as exc:
        raise ImdpError(f"gaussian_outside_mass: arguments do not broadcast together ({exc})") from None
    _check_interval_args(a_, b_, ml, mh, vl, vh)
    return _interval_bounds_from_sigma(a_, b_, ml, mh, np.sqrt(vl), np.sqrt(vh), outside=True)


def outside_terms(
    a: np.ndarray, b: np.ndarray, m_lo: np.ndarray, m_hi: np.ndarray, s_lo: np.ndarray, s_hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension bounds on the mass outside [a, b] (standard deviations, no checks, lower bounds
    not floored) to be combined by :func:`complement_product_bounds`."""
    return _interval_bounds_from_sigma(a, b, m_lo, m_hi, s_lo, s_hi, outside=True, floor=0.0)


def product_bounds(
    factor_lo: np.ndarray, factor_hi: np.ndarray, axis: int = -1
) -> tuple[np.ndarray, np.ndarray]:
    """Outward-rounded bounds on a product of independent non-negative factors along ``axis``.

    On a product domain min Π f_d = Π min f_d and max Π f_d = Π max f_d (non-negative factors). A
    product of n doubles has relative rounding error below n·EPS; we allow REL_SPECIAL.
    """
    lo = np.prod(factor_lo, axis=axis) * (1.0 - REL_SPECIAL)
    hi = np.prod(factor_hi, axis=axis) * (1.0 + REL_SPECIAL) + TINY
    return np.clip(lo, TINY, 1.0), np.minimum(hi, 1.0)


def complement_product_bounds(
    out_lo: np.ndarray, out_hi: np.ndarray, axis: int = -1, floor: float = TINY
) -> tuple[np.ndarray, np.ndarray]:
    """Bounds on 1 − Π_d (1 − o_d) given bounds on each o_d (e.g. the probability of leaving X).

    Computed as −expm1(Σ_d log1p(−o_d)), without cancellation for small o_d; 1 − Π(1 − o) increases in
    every o_d, so the bounds of the o_d give the bounds of the result. Relative margin REL_SPECIAL·4
    covers log1p, the sum and expm1 (see the module docstring). Lower bounds are stored as at least
    ``floor`` (0 keeps them sound when the true value is below TINY).
    """
    with np.errstate(divide="ignore"):
        lo = -np.expm1(np.sum(np.log1p(-np.minimum(out_lo, 1.0)), axis=axis))
        hi = -np.expm1(np.sum(np.log1p(-np.minimum(out_hi, 1.0)), axis=axis))
    lo = lo * (1.0 - 4.0 * REL_SPECIAL)
    hi = hi * (1.0 + 4.0 * REL_SPECIAL) + TINY
    return np.clip(lo, floor, 1.0), np.clip(hi, TINY, 1.0)
