"""Refinement (paper §IV): split the undecided cells that matter most, reuse what is still valid.

Score of an undecided cell q (p̌(q) < threshold ≤ p̂(q)):

    β(q) = (p̂(q) − p̌(q)) · Σ_a Σ_q' (P̂(q, a, q') − P̌(q, a, q'))

The ``count`` best are split in half along the dimension that most shrinks the network relaxation's
output box (summed over actions and output dimensions, relative widths); for the plain GP, along the
dimension with the widest side relative to the grid step. Children inherit their parent's linear
relaxation (a linear bound valid on a box is valid on every sub-box), evaluated on the child box: no
CROWN re-run. Posterior bounds are recomputed only for the new cells; kept cells keep theirs.
Children keep the parent's label, so the partition stays region-respecting.
"""

from __future__ import annotations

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
    """β(q) for every cell (0 for decided cells)."""
    imdp = round_.imdp
    tables = round_.tables
    p_lo, p_hi = tables.cell_bounds()
    width = imdp.hi - imdp.lo
    row_width = np.add.reduceat(width, imdp.row_ptr[:-1])
    state_width = np.zeros(imdp.n_states)
    np.add.at(state_width, imdp.row_state, row_width)
    gap = np.nan_to_num(p_hi - p_lo)
    undecided = (p_lo < threshold) & (p_hi >= threshold)
    beta = gap * state_width[: imdp.n_cells]
    return np.where(undecided, beta, 0.0)


def choose_split_dims(round_: Any, cells: np.ndarray) -> np.ndarray:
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
    par_new = plan.parent[new]
    relax_new = None
    if prev.relaxations is not None:
        relax_new = tuple(r.on_boxes(par_new, P.lower[new], P.upper[new]) for r in prev.relaxations)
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
    relaxations = None
    if prev.relaxations is not None:
        assert relax_new is not None
        relaxations = tuple(
            r.on_boxes(plan.parent, P.lower, P.upper) for r in prev.relaxations
        )
    return relaxations, cb
