"""The refinement's look-ahead: the IMDP rows that halving a cell would give its halves, and whether one
Bellman step against this round's values decides them (refinement/ranking.py's first tier)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dkl2prism.partition import Partition

if TYPE_CHECKING:
    from dkl2prism.bounds.artifact import PosteriorBounds


@dataclass(frozen=True)
class ChildModel:
    """What it takes to build a prospective child's IMDP rows: the learned model and the abstraction settings."""

    model: Any
    noise_var: np.ndarray
    truncation: float = 1e-9


def halves(P: Partition, cells: np.ndarray, dims: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(parent, lower, upper) of the two halves of cells[i] along dims[i]: lower half first, then upper."""
    lo, hi = P.lower[cells], P.upper[cells]
    k = np.arange(len(cells))
    mid = 0.5 * (lo[k, dims] + hi[k, dims])
    hi1, lo2 = hi.copy(), lo.copy()
    hi1[k, dims] = mid
    lo2[k, dims] = mid
    return np.concatenate([cells, cells]), np.concatenate([lo, lo2]), np.concatenate([hi1, hi])


def box_bounds(model: Any, prev: Any, parent: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> PosteriorBounds:
    """Posterior bounds over boxes inside cells ``parent`` of prev's partition, bounded as a refined cell's
    would be (bounds/stage.py: relax_boxes with the parent's relaxation, one box each)."""
    from dkl2prism.bounds.stage import posterior_on_boxes, relax_boxes

    relax = relax_boxes(model, lo, hi, parents=prev.relaxations, parent=parent)
    return posterior_on_boxes(model, lo, hi, relax)


def resolve_row_values(
    row_ptr: np.ndarray, lo: np.ndarray, hi: np.ndarray, v: np.ndarray, nature_min: bool
) -> np.ndarray:
    """Σ p·v of each row under nature's worst (min) or best (max) distribution within [lo, hi]:
    lower bounds first, then the remaining mass 1 − Σ lo poured into the successors in order of
    increasing (min) or decreasing (max) value, each up to its upper bound (rows with Σ lo ≤ 1 ≤ Σ hi).

    A row whose successors all have the same value v is worth v whatever nature does; only the other
    rows are sorted (in the '?' band most rows see only p̌ = 0). The sort key is row + value/2 (values
    in [0, 1]): values closer than ~1e-10 may swap, which moves the result by less than that."""
    n_rows = len(row_ptr) - 1
    out = np.zeros(n_rows)
    lens = np.diff(row_ptr)
    nonempty = lens > 0
    starts = row_ptr[:-1][nonempty]
    v_min = np.full(n_rows, np.inf)
    v_max = np.full(n_rows, -np.inf)
    v_min[nonempty] = np.minimum.reduceat(v, starts)
    v_max[nonempty] = np.maximum.reduceat(v, starts)
    flat = nonempty & (v_max - v_min <= 0.0)
    out[flat] = v_min[flat]
    rows = np.flatnonzero(nonempty & ~flat)
    if rows.size == 0:
        return out
    r_len = lens[rows]
    ptr = np.concatenate([[0], np.cumsum(r_len)])
    idx = np.repeat(row_ptr[rows] - ptr[:-1], r_len) + np.arange(ptr[-1])
    lo, hi, v = lo[idx], hi[idx], v[idx]
    entry_row = np.repeat(np.arange(rows.size), r_len)
    order = np.argsort(entry_row + 0.5 * (v if nature_min else 1.0 - v))
    lo, hi, v = lo[order], hi[order], v[order]
    slack = hi - lo
    remaining = 1.0 - np.bincount(entry_row, weights=lo, minlength=rows.size)
    csum = np.cumsum(slack)
    before = np.where(ptr[:-1] > 0, csum[np.maximum(ptr[:-1] - 1, 0)], 0.0)  # Σ slack of the earlier rows
    p = lo + np.clip(remaining[entry_row] - (csum - slack - before[entry_row]), 0.0, slack)
    out[rows] = np.bincount(entry_row, weights=p * v, minlength=rows.size)
    return out

def one_step_values(round_: Any, child_model: ChildModel, parent: np.ndarray, lo: np.ndarray,
                    hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(p̌', p̂') of boxes inside cells ``parent`` after one Bellman step against the round's values.

    Each box's rows are built as a refined cell's would be; successors keep this round's p̌ / p̂ (from
    the DFA state the box's first step leads to). p̌' = max_a of nature's worst value; p̂' = the best
    value of an action attaining p̌' (the strategy's choice among ties is not known)."""
    from dkl2prism.abstraction.builder import build_rows

    P, T = round_.partition, round_.tables
    N = P.n_cells
    cb = box_bounds(child_model.model, round_, parent, lo, hi)
    A = cb.mean_lo.shape[0]
    s0 = T.initial_dfa_state(parent)
    # successor values: cells by their DFA state, then outside (fails) and the truncation lump (0 for p̌,
    # 1 for p̂); a product pair never built counts as 0 / 1
    v_lo_all = np.nan_to_num(T.p_lo, nan=0.0)
    v_hi_all = np.nan_to_num(T.p_hi, nan=1.0)
    lower = np.zeros((len(parent), A))
    upper = np.zeros((len(parent), A))
    for c0 in range(0, len(parent), N):  # build_rows takes at most N boxes at once
        sl = slice(c0, min(c0 + N, len(parent)))
        C = sl.stop - sl.start
        block = build_rows(P, np.arange(C), cb.take(sl), child_model.noise_var, child_model.truncation)
        entry_row = np.repeat(np.arange(block.n_rows), np.diff(block.row_ptr))
        src_state = s0[sl][entry_row // A]
        col = block.col
        is_cell = col < N
        cc = np.where(is_cell, col, 0)
        nxt = T.dfa_delta[src_state, T.cell_letter[cc]]
        v_lo = np.where(is_cell, v_lo_all[cc, nxt], 0.0)
        v_hi = np.where(is_cell, v_hi_all[cc, nxt], np.where(col == N, 0.0, 1.0))
        lower[sl] = resolve_row_values(block.row_ptr, block.lo, block.hi, v_lo, True).reshape(C, A)
        upper[sl] = resolve_row_values(block.row_ptr, block.lo, block.hi, v_hi, False).reshape(C, A)
    best_lo = lower.max(axis=1)
    best_hi = np.where(lower >= best_lo[:, None] - 1e-12, upper, -np.inf).max(axis=1)
    return best_lo, best_hi


def split_outlook(round_: Any, child_model: ChildModel, cells: np.ndarray, threshold: float) -> np.ndarray:
    """(len(cells), n): share of each cell's volume that one Bellman step decides if it is halved along d."""
    P = round_.partition
    out = np.zeros((len(cells), P.dim))
    for d in range(P.dim):
        parent, lo, hi = halves(P, cells, np.full(len(cells), d))
        p_lo, p_hi = one_step_values(round_, child_model, parent, lo, hi)
        decided = (p_lo >= threshold) | (p_hi < threshold)
        out[:, d] = 0.5 * decided.reshape(2, -1).sum(axis=0)
    return out
