"""A smaller interval MDP for Storm's strategy: entries with a small upper bound lumped into "truncated".

Why. Storm's robust check costs a fixed amount per transition of the model it is handed (its time hardly
depends on the precision: BENCHMARKS.md, "Synthesis engines (issue 12)"), and on the abstraction's products
a large share of the entries can carry almost no mass (Dubins round 2: 43 % of the 11.5 M entries have
hi < 1e-4; 5D round 0: 35 %). Storm only chooses the strategy the certified engine starts from
(synthesis/certified.py improves it and certifies p̌, p̂ and p* on the FULL product), so what Storm sees
decides where the improvement starts, never a reported bound. Measured, it does not pay on those products
(BENCHMARKS.md, "A smaller model for Storm"): Storm's strategy on the full product is already the
improvement's fixed point, while on any pruned one hundreds of near-tied states start on another action and
the extra improvement rounds cost more than Storm saves; so ``synthesis.storm_prune`` is 0 (off) by default.

The reduction (:func:`prune_small_entries`), per row: every entry with hi < τ whose successor is not one of
the product's sinks is dropped, and its mass goes to the absorbing sink "truncated" (a failure of p̌). The
row's own "truncated" entry [l_t, u_t] (if any) and the dropped entries [l_j, u_j] become one entry

    [L, U],  L ≤ l_t + Σ_j l_j  (the float sum rounded down, and at least the largest term),
             U = min(1, ⌈u_t + Σ_j u_j⌉)  (the float sum rounded up).

Containment. Let p be any distribution of the full row (l ≤ p ≤ u entrywise, Σ p = 1) and p' the
distribution equal to p on the kept entries with p'(truncated) = p(t) + Σ_j p(j). Then L ≤ l_t + Σ l_j ≤
p'(truncated) ≤ u_t + Σ u_j ≤ U' and p'(truncated) ≤ 1, so p' lies in the reduced row's box: every
distribution of the full row maps to one of the reduced row that moves the dropped mass to "truncated".
In particular the reduced row admits a distribution (Σ lo ≤ 1 ≤ Σ hi) whenever the full one does.

Consequence for Storm. States, rows and actions are unchanged, so a strategy of the reduced model is one of
the full model, row for row. For a strategy σ and any resolution ν of the full model's intervals, resolving
the reduced model by the mapped distributions gives, by coupling the two chains until the first dropped
transition (after which the reduced run is stuck in "truncated"), a probability of reaching "accept" that
is at most ν's. Minimising over resolutions: the reduced model's robust value of σ is ≤ the full model's,
and so is its robust optimum. (Tested on random IMDPs against Storm: tests/synthesis/test_prune.py.)

Rounding. A float sum of k ≥ 2 non-negative terms differs from the exact sum by a relative ≤ k·EPS/2
(dkl2prism.imdp.rounding), so s·(1 + k·EPS) rounded up one more ulp is above the exact sum and
s·(1 − k·EPS) one ulp down is below it; a single term is exact. L is also at least the largest term (itself
a lower bound of the exact sum of non-negative terms), so L > 0 whenever the terms are (Storm needs every
lower bound positive: "graph-preservation"), whatever the rounding of sums of subnormal lower bounds does.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from dkl2prism.errors import ConfigError, ImdpError
from dkl2prism.imdp.rounding import EPS
from dkl2prism.spec.product import Product


def check_prune_threshold(tau: float, what: str = "synthesis.storm_prune") -> float:
    """τ as a float, or ConfigError: a number in [0, 1) (0 = no pruning)."""
    if isinstance(tau, bool) or not isinstance(tau, (int, float)) or not 0.0 <= float(tau) < 1.0:
        raise ConfigError(f"{what} must be a number in [0, 1) (the upper bound below which Storm's model drops "
                          f"an entry into 'truncated'; 0 turns pruning off). Got {tau!r} instead.")
    return float(tau)


def prune_small_entries(product: Product, tau: float) -> tuple[Product, int]:
    """The product with every entry of upper bound < ``tau`` (to a non-sink successor) lumped into its row's
    "truncated" entry (module docstring: each reduced row's box contains the image of the full row's), and
    the number of entries dropped. ``tau`` = 0: the product itself. Needs every lower bound > 0 (the caller
    lumps zero lower bounds first); the lumped entry's lower bound is then > 0 too."""
    tau = check_prune_threshold(tau, "the pruning threshold")
    if tau == 0.0:
        return product, 0
    col, lo, hi = product.col, product.lo, product.hi
    if lo.size and float(lo.min()) <= 0.0:
        raise ImdpError("pruning for Storm needs every lower bound > 0 (lump zero lower bounds first)")
    n_rows, trunc = product.n_rows, int(product.truncated)
    sinks = np.array([product.accept, product.reject, product.outside, product.truncated], dtype=np.int64)
    drop = (hi < tau) & ~np.isin(col, sinks)
    if not drop.any():
        return product, 0
    entry_row = np.repeat(np.arange(n_rows, dtype=np.int64), np.diff(product.row_ptr))
    part = drop | (col == trunc)  # the terms of each row's lump: its dropped entries and its own "truncated"
    part_idx = np.flatnonzero(part)
    part_row = entry_row[part_idx]
    k = np.bincount(part_row, minlength=n_rows)
    s_lo = np.bincount(part_row, weights=lo[part_idx], minlength=n_rows)
    s_hi = np.bincount(part_row, weights=hi[part_idx], minlength=n_rows)
    lumped = k > 0
    # the largest term of each lump (entries are in row order, so the lump's terms are contiguous in part_idx)
    starts = np.flatnonzero(np.r_[True, part_row[1:] != part_row[:-1]])
    big = np.zeros(n_rows)
    big[part_row[starts]] = np.maximum.reduceat(lo[part_idx], starts)
    many = k > 1
    kf = k.astype(np.float64)
    lump_lo, lump_hi = s_lo.copy(), s_hi.copy()  # a single term is exact (a row with nothing dropped: unchanged)
    lump_lo[many] = np.maximum(np.nextafter(s_lo[many] * (1.0 - kf[many] * EPS), -np.inf), big[many])
    lump_hi[many] = np.nextafter(s_hi[many] * (1.0 + kf[many] * EPS), np.inf)
    lump_hi = np.minimum(lump_hi, 1.0)
    lump_lo = np.minimum(lump_lo, lump_hi)  # only rounding could cross them (L ≤ exact sum ≤ U before the cap)

    keep_idx = np.flatnonzero(~part)
    keep_row = entry_row[keep_idx]
    keep_count = np.bincount(keep_row, minlength=n_rows)
    new_count = keep_count + lumped
    row_ptr = np.zeros(n_rows + 1, dtype=np.int64)
    np.cumsum(new_count, out=row_ptr[1:])
    # columns stay ascending in each row: the lump sits after the kept entries with a smaller column
    below = np.bincount(keep_row, weights=col[keep_idx] < trunc, minlength=n_rows).astype(np.int64)
    keep_start = np.zeros(n_rows, dtype=np.int64)
    np.cumsum(keep_count[:-1], out=keep_start[1:])
    rank = np.arange(keep_idx.size, dtype=np.int64) - keep_start[keep_row]
    keep_pos = row_ptr[keep_row] + rank + (lumped[keep_row] & (col[keep_idx] > trunc))
    lump_rows = np.flatnonzero(lumped)
    lump_pos = row_ptr[lump_rows] + below[lump_rows]
    n_new = int(row_ptr[-1])
    new_col = np.empty(n_new, dtype=np.int64)
    new_lo = np.empty(n_new)
    new_hi = np.empty(n_new)
    new_col[keep_pos], new_lo[keep_pos], new_hi[keep_pos] = col[keep_idx], lo[keep_idx], hi[keep_idx]
    new_col[lump_pos], new_lo[lump_pos], new_hi[lump_pos] = trunc, lump_lo[lump_rows], lump_hi[lump_rows]
    return replace(product, row_ptr=row_ptr, col=new_col, lo=new_lo, hi=new_hi), int(drop.sum())
