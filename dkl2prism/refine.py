"""Refinement (paper §IV): split the undecided cells that matter most, reuse what is still valid.

Score of an undecided cell q (p̌(q) < threshold ≤ p̂(q)):

    β(q) = (p̂(q) − p̌(q)) · Σ_a Σ_q' (P̂(q, a, q') − P̌(q, a, q'))

Cells that one refinement can decide come first. Refining q alone only narrows its own rows (a
child's intervals lie inside its parent's); with the successors' values held, q can turn yes only if
some action may send mass ≥ threshold into cells already yes, and no only if every action may send
mass < threshold into cells not yet no:

    can_yes(q) = max_a min(Σ_{q' yes} P̂(q,a,q'), 1 − Σ_{q' not yes} P̌(q,a,q')) ≥ threshold,
    can_no(q)  = max_a max(Σ_{q' not no} P̌(q,a,q'), 1 − Σ_{q' no} P̂(q,a,q')) < threshold.

The other undecided cells (on Dubins 6,723 of 11,192 have can_yes < 0.5: they wait on undecided
successors) are refined after these, by β. The score returned is β + B·[can_yes ∨ can_no] with
B = 1 + max β, so one sort gives that order.

The ``count`` best are split in half across the satisfaction boundary that runs through them: along
the dimension d in which the neighbouring cells' values differ most from the cell's own,

    g_d(q) = mean over the neighbours q± = cell at centre(q) ± width_d(q)·e_d inside X of
             |v(q±) − v(q)|,   v = p̌ + p̂,

so that one child lands on the satisfying side and one on the failing side. The paper's rule (split
the dimension that most shrinks the network relaxation's output box) measures every output dimension
relative to its own width and so prefers a dimension whose image is already far narrower than a cell
(on Dubins the heading x3, 0.03 wide against a 0.05 grid step, while x2 decides the task); it is kept
as the fallback for cells whose neighbours all share their value (for the plain GP: the widest side
relative to the grid step).

Measured Q^? after one / two rounds (same cell counts). Dubins φ1, S-DKL, 9,200 cells a round:
42.30 / 41.98 % with β and the paper's split rule (it splits x3 in every cell); 39.58 / 38.04 % with
β and this split rule; 30.62 / 19.87 % with both rules here (Q^yes 43.66 %). 2D φ2, 200 cells a
round: 17.92 / 16.19 % before, 17.14 / 8.54 % now. Which cells are split, and how, only changes the
refined partition that is built; soundness does not depend on it.

Children inherit their parent's linear relaxation (a linear bound valid on a box is valid on every
sub-box), evaluated on the child box: no CROWN re-run. Posterior bounds are recomputed only for the
new cells; kept cells keep theirs. Children keep the parent's label, so the partition stays
region-respecting.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from dkl2prism.partition import Partition


@dataclass(frozen=True)
class RefinementPlan:
    partition: Partition  # the refined partition (kept cells first, then the children)
    parent: np.ndarray  # (n_cells_new,) index of each new cell's cell in the previous partition
    split_cells: np.ndarray  # cells of the previous partition that were split
    split_dims: np.ndarray
    n_kept: int

    @property
    def n_new(self) -> int:
        return self.partition.n_cells - self.n_kept


def scores(round_: Any, threshold: float) -> np.ndarray:
    """The refinement priority of every cell: β(q), plus B = 1 + max β where q is locally decidable
    (module docstring); 0 for decided cells."""
    imdp = round_.imdp
    tables = round_.tables
    p_lo, p_hi = tables.cell_bounds()
    width = imdp.hi - imdp.lo
    row_width = np.add.reduceat(width, imdp.row_ptr[:-1])
    state_width = np.zeros(imdp.n_states)
    np.add.at(state_width, imdp.row_state, row_width)
    gap = np.nan_to_num(p_hi - p_lo)
    undecided = (p_lo < threshold) & (p_hi >= threshold)
    beta = np.where(undecided, gap * state_width[: imdp.n_cells], 0.0)
    boost = 1.0 + (float(beta.max()) if beta.size else 0.0)
    return np.where(undecided & locally_decidable(round_, threshold), beta + boost, beta)


def locally_decidable(round_: Any, threshold: float) -> np.ndarray:
    """can_yes(q) ∨ can_no(q) of every cell (see the module docstring); special states count as neither
    yes nor no."""
    imdp = round_.imdp
    p_lo, p_hi = round_.tables.cell_bounds()
    N = imdp.n_cells
    yes = np.zeros(imdp.n_states, dtype=bool)
    yes[:N] = np.nan_to_num(p_lo) >= threshold
    no = np.zeros(imdp.n_states, dtype=bool)
    no[:N] = np.nan_to_num(p_hi, nan=1.0) < threshold
    entry_row = np.repeat(np.arange(imdp.n_rows), np.diff(imdp.row_ptr))

    def row_sum(weights: np.ndarray) -> np.ndarray:
        return np.bincount(entry_row, weights=weights, minlength=imdp.n_rows)

    in_yes, not_no = yes[imdp.col], ~no[imdp.col]
    most_into_yes = np.minimum(row_sum(np.where(in_yes, imdp.hi, 0.0)), 1.0 - row_sum(np.where(in_yes, 0.0, imdp.lo)))
    least_into_not_no = np.maximum(row_sum(np.where(not_no, imdp.lo, 0.0)),
                                   1.0 - row_sum(np.where(not_no, 0.0, imdp.hi)))
    can_yes = np.zeros(imdp.n_states)
    np.maximum.at(can_yes, imdp.row_state, most_into_yes)
    must = np.zeros(imdp.n_states)
    np.maximum.at(must, imdp.row_state, least_into_not_no)
    return (can_yes[:N] >= threshold) | (must[:N] < threshold)


def value_change(round_: Any, cells: np.ndarray) -> np.ndarray:
    """g (len(cells), n): mean |v(q±) − v(q)| over the neighbours one cell width away in each dimension.

    v = p̌ + p̂ of each cell (from its initial DFA state; NaN as 0). A neighbour beyond X counts as no
    neighbour, so a cell at the border is judged by its inner side alone (g = 0 if it has none)."""
    P = round_.partition
    p_lo, p_hi = round_.tables.cell_bounds()
    v = np.nan_to_num(p_lo) + np.nan_to_num(p_hi)
    lo, hi = P.lower[cells], P.upper[cells]
    centre, width = 0.5 * (lo + hi), hi - lo
    X_lo, X_hi = P.state_space.lower, P.state_space.upper
    total = np.zeros((len(cells), P.dim))
    sides = np.zeros((len(cells), P.dim))
    for d in range(P.dim):
        for sign in (-1.0, 1.0):
            x = centre.copy()
            x[:, d] += sign * width[:, d]
            inside = (x[:, d] > X_lo[d]) & (x[:, d] < X_hi[d])
            neighbour = P.locate(x[inside])
            total[inside, d] += np.abs(v[neighbour] - v[cells[inside]])
            sides[inside, d] += 1.0
    return total / np.maximum(sides, 1.0)


def choose_split_dims(round_: Any, cells: np.ndarray) -> np.ndarray:
    """Per cell, the dimension of largest value change (see the module docstring); ties → the first.

    Cells with no value change in any dimension fall back to :func:`relaxation_split_dims`."""
    cells = np.asarray(cells, dtype=np.int64)
    if cells.size == 0:
        return np.zeros(0, np.int64)
    g = value_change(round_, cells)
    flat = g.max(axis=1) <= 1e-12
    dims = np.argmax(g, axis=1)
    if np.any(flat):
        dims[flat] = relaxation_split_dims(round_, cells[flat])
    return dims


def relaxation_split_dims(round_: Any, cells: np.ndarray) -> np.ndarray:
    """The paper's rule: the dimension whose halving most shrinks the relaxation's output box (relative
    widths, summed over actions, halves and output dimensions); for the GP, the widest relative side."""
    P = round_.partition
    lo, hi = P.lower[cells], P.upper[cells]
    n = P.dim
    if round_.relaxations is None:
        return np.argmax((hi - lo) / P.grid_step, axis=1)
    cost = np.zeros((len(cells), n))
    for r in round_.relaxations:
        ref = np.maximum(r.out_hi[cells] - r.out_lo[cells], 1e-12)
        for d in range(n):
            mid = 0.5 * (lo[:, d] + hi[:, d])
            for half in (0, 1):
                clo, chi = lo.copy(), hi.copy()
                if half == 0:
                    chi[:, d] = mid
                else:
                    clo[:, d] = mid
                child = r.on_boxes(cells, clo, chi)
                cost[:, d] += np.sum((child.out_hi - child.out_lo) / ref, axis=1)
    return np.argmin(cost, axis=1)


def refine_partition(round_: Any, count: int, threshold: float = 0.95) -> RefinementPlan:
    beta = scores(round_, threshold)
    cand = np.flatnonzero(beta > 0)
    if cand.size == 0:
        P = round_.partition
        return RefinementPlan(P, np.arange(P.n_cells), np.zeros(0, np.int64), np.zeros(0, np.int64), P.n_cells)
    best = cand[np.argsort(-beta[cand], kind="stable")[:count]]
    best = np.sort(best)
    dims = choose_split_dims(round_, best)
    new, parent = round_.partition.split(best, dims)
    return RefinementPlan(new, parent, best, dims, round_.partition.n_cells - len(best))


def bounds_for_refined(model: Any, prev: Any, plan: RefinementPlan) -> tuple[Any, Any]:
    """Relaxations and posterior bounds on the refined partition, recomputing only the new cells."""
    from dkl2prism.bounds.kernel import action_posterior_bounds
    from dkl2prism.pipeline import CellBounds

    P = plan.partition
    kept = np.arange(plan.n_kept)
    new = np.arange(plan.n_kept, P.n_cells)
    # The parent's linear bounds restricted to every cell of the refined partition (kept cells are their
    # own parents), computed once; the new cells' part feeds the posterior bounds.
    relaxations = None
    relax_new = None
    if prev.relaxations is not None:
        relaxations = tuple(r.on_boxes(plan.parent, P.lower, P.upper) for r in prev.relaxations)
        relax_new = tuple(dataclasses.replace(r, **{f.name: getattr(r, f.name)[new] for f in dataclasses.fields(r)})
                          for r in relaxations)
    parts = []
    for a, ap in enumerate(model.actions):
        r = None if relax_new is None else relax_new[a]
        parts.append(action_posterior_bounds(ap, P.lower[new], P.upper[new], relaxation=r))
    new_cb = CellBounds(
        mean_lo=np.stack([p.mean_lo for p in parts]), mean_hi=np.stack([p.mean_hi for p in parts]),
        var_lo=np.stack([p.var_lo for p in parts]), var_hi=np.stack([p.var_hi for p in parts]),
    )
    kept_cb = prev.cell_bounds.take(plan.parent[kept])
    cb = CellBounds.concat([kept_cb, new_cb])
    return relaxations, cb
