"""Sums of interval bounds rounded outward, so that a merged bound stays a bound in exact arithmetic.

A float sum of k non-negative doubles, added in any order with round-to-nearest, differs from the exact
sum s by at most γ_{k−1}·s, γ_m = m·u/(1 − m·u), u = 2⁻⁵³ (Higham, Accuracy and Stability of Numerical
Algorithms, §4.2). With EPS = 2u and k ≤ 2⁴⁰, k·EPS ≥ 2·γ_{k−1}, so

    fl(Σ)·(1 − k·EPS) ≤ s ≤ fl(Σ)·(1 + k·EPS)

with room to spare for the rounding of the product itself, and one ``nextafter`` step outward makes the
stored double lie on the right side of the exact bound whatever that last rounding did. A single term
(k = 1) is exact and left as it is, so unmerged bounds keep their bits.
"""

from __future__ import annotations

import numpy as np

EPS = float(np.finfo(np.float64).eps)


def segment_sums_outward(lo: np.ndarray, hi: np.ndarray, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Σ lo rounded down, Σ hi rounded up) over the segments ``starts[i] .. starts[i+1]-1`` of the
    non-negative ``lo``/``hi`` (module docstring); a single-term segment is returned exactly."""
    count = np.diff(np.append(starts, lo.shape[0]))
    lo_sum = np.add.reduceat(lo, starts) if lo.size else np.zeros(0)
    hi_sum = np.add.reduceat(hi, starts) if hi.size else np.zeros(0)
    merged = count > 1
    if merged.any():
        k = count[merged].astype(np.float64)
        lo_sum[merged] = np.maximum(np.nextafter(lo_sum[merged] * (1.0 - k * EPS), -np.inf), 0.0)
        hi_sum[merged] = np.nextafter(hi_sum[merged] * (1.0 + k * EPS), np.inf)
    return lo_sum, hi_sum


def room_below_one(lo_sum: np.ndarray, count: np.ndarray) -> np.ndarray:
    """A lower bound on 1 − (the exact sum of ``count`` non-negative doubles whose float sum is ``lo_sum``):
    the sum is rounded up as above ((count + 4)·EPS covers it and the product's own rounding), and the
    factor 1 − 2·EPS covers the rounding of the subtraction (≤ u relative) and of that last product."""
    s_up = lo_sum * (1.0 + EPS * (count + 4))
    return (1.0 - s_up) * (1.0 - 2.0 * EPS)
