"""Interval Bellman operators on sparse rows, each with a bound that is sound in floating point.

A row r is a set of distributions P_r = {p : lo ≤ p ≤ hi, Σ p = 1} over its successors (CSR: entries
``row_ptr[r] .. row_ptr[r+1]-1`` with successor ``col``, interval [``lo``, ``hi``]). For a value vector v
in [0, 1], nature's best response ("O-maximisation") to the minimising objective is the greedy
distribution: every successor gets its lower bound, the rest 1 − Σ lo goes to the successors in order of
increasing value, each capped by its slack hi − lo. The successor where the rest runs out is the row's
*breakpoint*, with value λ.

Two bounds of m_r(v) = min_{p ∈ P_r} p·v are computed here, and they are what the certificates rest on:

- **Lower (dual).** For every real λ, by weak duality of the linear programme (the Lagrangian of Σ p = 1):
      m_r(v) ≥ g_r(λ) := λ + Σ_j lo_j (v_j − λ)⁺ − Σ_j hi_j (λ − v_j)⁺.
  Proof: for p ∈ P_r, p·v = λ + Σ_j p_j (v_j − λ), and each term is ≥ lo_j (v_j − λ) where v_j ≥ λ and
  ≥ hi_j (v_j − λ) where v_j < λ. At the breakpoint λ the bound is attained (strong duality), so any λ
  is sound and the greedy's λ makes it tight. In floating point, with u = 2⁻⁵³ and L entries in the row,
  each term c_j (v_j − λ) is formed with two roundings and the L + 1 terms are summed in some order, so
  |fl(g) − g| ≤ γ_{L+4} (|λ| + Σ_j |t_j|) with t_j the computed terms, where γ_k = k u / (1 − k u)
  (Higham, *Accuracy and Stability of Numerical Algorithms*, §3.1 and §4.2; the bound in terms of the
  computed summands, plus γ_2 for forming each). :func:`min_lower` subtracts that and rounds down.
  The bound needs no property of the greedy's own arithmetic: a λ found with rounding errors is still a λ.

- **Upper (primal).** For any p̃ with lo ≤ p̃ ≤ hi (not necessarily summing to 1) in a row that admits a
  distribution (Σ lo ≤ 1 ≤ Σ hi):
      m_r(v) ≤ p̃·v + max(0, 1 − Σ p̃) · max_j v_j.
  Proof: if Σ p̃ ≤ 1, add the missing mass to entries below their upper bounds (possible, Σ hi ≥ 1): the
  result p is in P_r and p·v ≤ p̃·v + (1 − Σ p̃) max v. If Σ p̃ > 1, remove the excess from entries above
  their lower bounds (possible, Σ lo ≤ 1): p·v ≤ p̃·v as v ≥ 0. :func:`min_upper` evaluates the right-hand
  side with the rounding of both sums bounded by γ_{L+1} Σ p̃ and rounds the result up.

Both bounds are vectorised over all rows at once (one stable sort of the entries by (row, value rank)).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from dkl2prism.errors import ImdpError

UNIT_ROUNDOFF = float(np.finfo(np.float64).eps) / 2.0  # u = 2^-53


def gamma(k: np.ndarray | float) -> np.ndarray:
    """γ_k = k u / (1 − k u), Higham's bound on the relative error of k successive roundings."""
    ku = np.asarray(k, dtype=np.float64) * UNIT_ROUNDOFF
    return ku / (1.0 - ku)


class IntervalRows(Protocol):
    """CSR interval rows (an IMDP, a Product, or any object with these arrays)."""

    @property
    def row_ptr(self) -> np.ndarray: ...
    @property
    def col(self) -> np.ndarray: ...
    @property
    def lo(self) -> np.ndarray: ...
    @property
    def hi(self) -> np.ndarray: ...


@dataclass(frozen=True)
class Rows:
    """Plain CSR interval rows with their per-row constants, computed once and reused by every sweep."""

    row_ptr: np.ndarray  # (R+1,) int64
    col: np.ndarray  # (nnz,) int64
    lo: np.ndarray  # (nnz,) float64
    hi: np.ndarray  # (nnz,) float64
    entry_row: np.ndarray  # (nnz,) int64, the row of each entry
    length: np.ndarray  # (R,) float64, entries per row
    lo_sum: np.ndarray  # (R,) fl(Σ lo)
    hi_sum_up: np.ndarray  # (R,) an upper bound of the exact Σ hi

    @property
    def n_rows(self) -> int:
        return int(self.row_ptr.shape[0] - 1)

    @staticmethod
    def of(model: IntervalRows, check: bool = True) -> Rows:
        row_ptr = np.ascontiguousarray(model.row_ptr, dtype=np.int64)
        lo = np.ascontiguousarray(model.lo, dtype=np.float64)
        hi = np.ascontiguousarray(model.hi, dtype=np.float64)
        col = np.ascontiguousarray(model.col, dtype=np.int64)
        n_rows = row_ptr.shape[0] - 1
        counts = np.diff(row_ptr)
        entry_row = np.repeat(np.arange(n_rows, dtype=np.int64), counts)
        lo_sum = np.bincount(entry_row, weights=lo, minlength=n_rows)
        hi_sum = np.bincount(entry_row, weights=hi, minlength=n_rows)
        length = counts.astype(np.float64)
        rows = Rows(row_ptr, col, lo, hi, entry_row, length, lo_sum, hi_sum * (1.0 + gamma(length + 1)))
        if check:
            rows.check_distributions(hi_sum)
        return rows

    def subset(self, rows: np.ndarray) -> tuple[Rows, np.ndarray]:
        """The rows ``rows`` (sorted row indices) as a Rows of their own, and the indices of their entries
        in this one (to carry per-entry arrays across)."""
        rows = np.asarray(rows, dtype=np.int64)
        counts = self.row_ptr[rows + 1] - self.row_ptr[rows]
        starts = self.row_ptr[rows]
        offsets = np.cumsum(counts) - counts
        entries = np.repeat(starts - offsets, counts) + np.arange(int(counts.sum()), dtype=np.int64)
        row_ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        entry_row = np.repeat(np.arange(rows.size, dtype=np.int64), counts)
        sub = Rows(row_ptr, self.col[entries], self.lo[entries], self.hi[entries], entry_row, self.length[rows],
                   self.lo_sum[rows], self.hi_sum_up[rows])
        return sub, entries

    def check_distributions(self, hi_sum: np.ndarray) -> None:
        """Raise :class:`ImdpError` unless every row admits a distribution (0 ≤ lo ≤ hi ≤ 1, finite,
        Σ lo ≤ 1 ≤ Σ hi). Decided exactly: rows the float sums cannot decide (within γ_L of 1) are summed
        again with :func:`math.fsum`, which is correctly rounded."""
        import math

        lo, hi = self.lo, self.hi
        bad = ~(np.isfinite(lo) & np.isfinite(hi)) | (lo < 0) | (hi > 1) | (lo > hi)
        if bad.any():
            e = int(np.argmax(bad))
            raise ImdpError(f"row {int(self.entry_row[e])}: interval [{lo[e]}, {hi[e]}] to state {int(self.col[e])} "
                            "is not a sub-interval of [0, 1] with lower ≤ upper (or is not a number)")
        if np.any(self.length < 1):
            raise ImdpError(f"row {int(np.argmax(self.length < 1))} has no successor")
        tol = gamma(self.length + 1) * np.maximum(self.lo_sum, hi_sum)
        unsure = np.flatnonzero((self.lo_sum > 1 - tol) | (hi_sum < 1 + tol))
        for r in unsure.tolist():  # a handful of tight rows, not a hot path
            a, b = int(self.row_ptr[r]), int(self.row_ptr[r + 1])
            s_lo, s_hi = math.fsum(lo[a:b].tolist()), math.fsum(hi[a:b].tolist())
            # fsum is correctly rounded, so fl(Σ) > 1 ⇔ Σ > 1 (1 is a float)
            if s_lo > 1.0 or s_hi < 1.0:
                raise ImdpError(f"row {r} admits no distribution: sum of lower bounds {s_lo!r}, sum of upper "
                                f"bounds {s_hi!r} (need sum lower ≤ 1 ≤ sum upper)")


def sorted_order(rows: Rows, values: np.ndarray, descending: bool = False) -> np.ndarray:
    """(nnz,) permutation of the entries: by row, and within a row by successor value (ascending, or
    descending), ties by column. One stable sort of the int64 keys row·n + rank(value)."""
    n = values.shape[0]
    rank = np.empty(n, dtype=np.int64)
    by_value = np.argsort(-values if descending else values, kind="stable")
    rank[by_value] = np.arange(n, dtype=np.int64)
    return np.argsort(rows.entry_row * n + rank[rows.col], kind="stable")


@dataclass(frozen=True)
class Greedy:
    """Nature's greedy response to a value vector: distribution ``p`` (nnz,), clipped into [lo, hi], and
    the breakpoint value ``lam`` (R,) of every row."""

    p: np.ndarray
    lam: np.ndarray


def segmented_prefix(x: np.ndarray, row_ptr: np.ndarray) -> np.ndarray:
    """Σ of the earlier entries of the same row, for every entry (rows = ``row_ptr`` segments of ``x``),
    with the rounding of one row only: a running sum over the whole array would carry the rounding of
    everything before the row (its size ≈ the sum of all rows), so each row's total (a sum within the row)
    is subtracted at the start of the next, and what the running sum has drifted by is subtracted per row."""
    starts = row_ptr[:-1]
    counts = np.diff(row_ptr)
    if x.size == 0:
        return x.copy()
    totals = np.add.reduceat(x, starts)
    y = x.copy()
    y[starts[1:]] -= totals[:-1]
    run = np.cumsum(y)
    # the running sum just before each row, less that row's predecessor total: ≈ the accumulated drift
    base = np.zeros(starts.size)
    base[1:] = run[starts[1:] - 1] - totals[:-1]
    return run - x - np.repeat(base, counts)


def greedy(rows: Rows, values: np.ndarray, maximise: bool = False) -> Greedy:
    """Nature's greedy distribution for min_p p·v (``maximise`` False) or max_p p·v (True), all rows at once.

    The prefix sums of the slacks carry the rounding of their own row only (:func:`segmented_prefix`), so
    the distribution sums to 1 within about L u and the breakpoint is the right one up to ties within that.
    Neither bound below depends on it for soundness; their tightness does."""
    order = sorted_order(rows, values, descending=maximise)
    counts = np.diff(rows.row_ptr)
    start = rows.row_ptr[:-1]
    lo, hi = rows.lo[order], rows.hi[order]
    slack = hi - lo
    before = segmented_prefix(slack, rows.row_ptr)
    extra = np.repeat(1.0 - rows.lo_sum, counts)
    extra -= before
    np.clip(extra, 0.0, slack, out=extra)
    not_full = np.flatnonzero(extra < slack)  # positions (sorted order) of the entries not filled up
    extra += lo
    np.minimum(extra, hi, out=extra)  # lo + extra ≥ lo in floating point; the minimum keeps it ≤ hi
    p = np.empty_like(extra)
    p[order] = extra
    # breakpoint: the first entry of the row (in sorted order) whose slack is not filled up, else its last
    if not_full.size:
        k = np.minimum(np.searchsorted(not_full, start), not_full.size - 1)
        first = not_full[k]
    else:
        first = np.full(start.size, -1, dtype=np.int64)
    end = rows.row_ptr[1:]
    pick = np.where((first >= start) & (first < end), first, end - 1)
    return Greedy(p=p, lam=values[rows.col[order[pick]]])


def min_lower(rows: Rows, values: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """(R,) a lower bound, sound in floating point, of min_{p ∈ P_r} p·v for every row (dual bound with
    the given λ per row; values and λ in [0, 1]; module docstring)."""
    g, allowance = _dual_bound(rows, values, lam)
    return np.nextafter(g - allowance, -np.inf)


def lower_allowance(rows: Rows, values: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """(R,) the rounding allowance :func:`min_lower` subtracts at these values (how far below the dual bound
    it reports: what a certificate's margin must exceed)."""
    return _dual_bound(rows, values, lam)[1]


def _dual_bound(rows: Rows, values: np.ndarray, lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """fl(g_r(λ)) and a bound of its rounding error, per row."""
    d = values[rows.col] - lam[rows.entry_row]
    terms = np.where(d >= 0.0, rows.lo * d, rows.hi * d)
    g = lam + np.bincount(rows.entry_row, weights=terms, minlength=rows.n_rows)
    # |fl(g) − g| ≤ γ_{L+4} (|λ| + Σ |computed terms|): each term carries two roundings (≤ γ_2 of itself),
    # the sum of L + 1 terms γ_L of the sum of their magnitudes; relative to the actual sizes, so rows of
    # tiny values get tiny allowances
    magnitude = np.abs(lam) + np.bincount(rows.entry_row, weights=np.abs(terms), minlength=rows.n_rows)
    return g, gamma(rows.length + 4) * magnitude * (1.0 + 4 * UNIT_ROUNDOFF)


def min_upper(rows: Rows, values: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(R,) an upper bound, sound in floating point, of min_{p ∈ P_r} p·v for every row, from any p̃ in the
    box [lo, hi] (primal bound; values in [0, 1]; module docstring).

    Centred on the row's smallest successor value c (an exact float): for every distribution p of the row,
    p·v = c + p·(v − c) because Σ p = 1 exactly, so min_p p·v ≤ c + p̃·(v − c) + max(0, 1 − Σ p̃) max(v − c),
    and the rounding allowance is relative to the *spread* of v over the row, not to its size: a row whose
    successors all have one value is bounded by that value exactly (the end components of tied actions
    that a pre-fixed point must pass)."""
    er = rows.entry_row
    succ = values[rows.col]
    starts = rows.row_ptr[:-1]
    if succ.size == 0:
        return np.zeros(rows.n_rows)
    low = np.minimum.reduceat(succ, starts)
    # v_j − c ≥ 0, rounded up (one subtraction: relative error ≤ u, so one float up covers it)
    spread = succ - np.repeat(low, np.diff(rows.row_ptr))
    spread = np.where(spread > 0, np.nextafter(spread, np.inf), 0.0)
    dot = np.bincount(er, weights=p * spread, minlength=rows.n_rows)
    mass = np.bincount(er, weights=p, minlength=rows.n_rows)
    g = gamma(rows.length + 2)
    top = np.maximum.reduceat(spread, starts)
    # 1 − Σ p̃ ≤ 1 − mass (1 − g); the subtraction and the product round by at most 2u in absolute terms
    deficit = np.maximum(0.0, 1.0 - mass * (1.0 - g) + 4 * UNIT_ROUNDOFF)
    # Σ p̃ (v − c) ≤ fl(Σ) (1 + g): all terms are ≥ 0
    excess = dot * (1.0 + g) + deficit * top
    bound = low + np.nextafter(excess * (1.0 + 4 * UNIT_ROUNDOFF), np.inf) * (excess > 0)
    return np.where(excess > 0, np.nextafter(bound, np.inf), low)


def one_minus_up(x: np.ndarray) -> np.ndarray:
    """An upper bound of 1 − x for x in [0, 1]: exact where x ≥ 1/2 (Sterbenz: y/2 ≤ x ≤ 2y makes y − x
    exact), one float up elsewhere (the one rounding of the subtraction)."""
    r = 1.0 - x
    return np.where(x >= 0.5, r, np.nextafter(r, np.inf)).clip(0.0, 1.0)


def row_values(rows: Rows, p: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(R,) p·v per row, in plain floating point (for decisions, not for bounds)."""
    return np.bincount(rows.entry_row, weights=p * values[rows.col], minlength=rows.n_rows)
