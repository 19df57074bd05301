"""Refinement (paper §IV): split the undecided cells that matter most, reuse what is still valid.

Which cells. An undecided cell q (p̌(q) < threshold ≤ p̂(q)) is ranked by the volume a split of it
can be expected to decide, per added state (each split adds one):

  1. the look-ahead (when :func:`refine_partition` is given a :class:`ChildModel`): for every undecided
     cell and every dimension d, the two halves are bounded and their IMDP rows built exactly as a
     refined cell's would be (relaxation as in bounds/stage.py: child_relaxation, posterior bounds,
     transition intervals against the current partition), and one Bellman step is taken against this
     round's values,

         p̌'(c) = max_a min_{P ∈ [P̌, P̂](c, a)} Σ_q' P(q') p̌(q'),
         p̂'(c) = max over the actions attaining p̌'(c) of max_P Σ_q' P(q') p̂(q')

     (successor values from the DFA state the step leads to; leaving X counts 0, the truncation lump
     0 for p̌ and 1 for p̂). A half is predicted decided if p̌' ≥ threshold or p̂' < threshold. Cells with
     a predicted decided share s_d(q) > 0 come first, ordered by vol(q)·max_d s_d(q), and are split
     along argmax_d s_d(q);
  2. all other undecided cells by vol(q)·h(q), with

         h(q) = max( p̌(q)/threshold, (1 − p̂(q))/(1 − threshold), share of q's face neighbours decided ):

     how close q is to turning yes, to turning no, or to a decided region. Measured on Dubins (round
     1 → 2): split cells with p̌ ∈ [0.5, 0.95) were decided in 90 % of cases; cells with p̌ = 0 in
     3 % (no decided neighbour) to 45 % (half of them decided). The paper's β(q) = (p̂ − p̌) ·
     Σ_a Σ_q' (P̂ − P̌) ranks the other way (a wide gap first); it is kept as :func:`beta_scores`.
     The volume factor matters once cells differ in size: a split of a whole cell decides twice the
     volume of a split of a half for the same added state (decided shares 31.5 % and 35.7 %).

Along which dimension (cells without a predicted gain, and ties). Across the satisfaction boundary
that runs through the cell: along the dimension d in which the neighbouring cells' values differ most
from the cell's own,

    g_d(q) = mean over the neighbours q± = cell at centre(q) ± width_d(q)·e_d inside X of
             |v(q±) − v(q)|,   v = p̌ + p̂,

so that one child lands on the satisfying side and one on the failing side. The paper's rule (split
the dimension that most shrinks the network relaxation's output box) measures every output dimension
relative to its own width and so prefers a dimension whose image is already far narrower than a cell
(on Dubins the heading x3, 0.03 wide against a 0.05 grid step, while x2 decides the task); it is kept
as the fallback for cells whose neighbours all share their value (for the plain GP: the widest side
relative to the grid step).

Measured Q^? after one / two rounds, Dubins φ1, S-DKL, 9,200 cells a round (38,882 states; initial
43.72 %): β and the paper's split rule 42.30 / 41.98 %; β + locally-decidable tier + the boundary split
rule 30.62 / 19.87 %; vol·h alone (no look-ahead) 30.89 / 19.43 %; look-ahead + vol·h 28.06 / 18.74 %
(Q^yes 44.17 %, Q^no 37.10 %). Tried and dropped: an uneven count (11,192 then 7,211 cells: 30.31 / 24.83 %;
6,000 then 12,403: 30.94 / 20.02 %, round 2 had only 10,685 undecided cells), a multi-step look-ahead
(each split cell standing in for its parent with its worse child's p̌: 28.31 / 19.08 %), 2×2 splits
where no binary split decides anything but a quarter split does (look-ahead over the quarters, ranked
per added state: 25.27 / 18.49 %, for three times the look-ahead time). What limited it then: the
posterior-mean box in x1 kept a floor of ≈ 0.08 however small the cell (0.087 wide for a box 0.0156 wide
in x1, 0.21 for a whole cell against a true image 0.126 wide). With the linear part of the network (now
the default) the floor is gone: 0.134 / 0.069 / 0.038 / 0.022 for boxes 0.125 / 0.0625 / 0.031 / 0.0156
wide in x1, against sampled ranges of the mean 0.129 / 0.067 / 0.036 / 0.021 (action 3, one box at
(3, 1.3, 0.1), 2026-12-18); but a step moves the car ≈ 1 along x1 whatever x1 is, so splitting in x1
still decides little, and the initial grid is now coarser in x1 and finer in x2 (specs/dubins_phi1.toml). 2D φ2, 200
cells a round (initial 20.12 %): 17.92 / 16.19 % with β, 17.14 / 8.54 % with the boundary split rule,
17.24 / 8.74 % with vol·h alone, 9.91 / 7.74 % with the look-ahead (round 2 found only 197 undecided
cells). The look-ahead costs ≈ 20–40 s a round on Dubins (2 cores; rows of 3 × 2 halves of every
undecided cell), against ≈ 1 s without it.

Which cells are split, and how, only changes the refined partition that is built; soundness does not
depend on it. Children get a fresh CROWN pass intersected with their parent's linear relaxation
evaluated on the child box (a linear bound valid on a box is valid on every sub-box; the parent's alone
keeps a floor, see bounds/stage.py: child_relaxation). Posterior bounds are recomputed only
for the new cells; kept cells keep theirs. Children keep the parent's label, so the partition stays
region-respecting.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dkl2prism.refinement.lookahead import ChildModel, split_outlook
from dkl2prism.rounds import RoundPlan


def beta_scores(round_: Any, threshold: float) -> np.ndarray:
    """The paper's β(q) = (p̂ − p̌)·Σ_a Σ_q' (P̂ − P̌), plus B = 1 + max β where q is locally decidable; 0 for
    decided cells. The previous rule's ranking, kept for comparison (module docstring)."""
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


def decided_neighbour_share(round_: Any, threshold: float, cells: np.ndarray) -> np.ndarray:
    """Share of each cell's face neighbours (one cell width away, inside X) that are decided."""
    P = round_.partition
    p_lo, p_hi = round_.tables.cell_bounds()
    decided = (np.nan_to_num(p_lo) >= threshold) | (np.nan_to_num(p_hi, nan=1.0) < threshold)
    lo, hi = P.lower[cells], P.upper[cells]
    centre, width = 0.5 * (lo + hi), hi - lo
    X_lo, X_hi = P.state_space.lower, P.state_space.upper
    total = np.zeros(len(cells))
    sides = np.zeros(len(cells))
    for d in range(P.dim):
        for sign in (-1.0, 1.0):
            x = centre.copy()
            x[:, d] += sign * width[:, d]
            inside = (x[:, d] > X_lo[d]) & (x[:, d] < X_hi[d])
            total[inside] += decided[P.locate(x[inside])]
            sides[inside] += 1.0
    return total / np.maximum(sides, 1.0)


def priority(round_: Any, cells: np.ndarray, threshold: float) -> np.ndarray:
    """h(q) = max(p̌/threshold, (1 − p̂)/(1 − threshold), share of decided face neighbours) of undecided cells:
    how close a cell is to being decided (module docstring)."""
    p_lo, p_hi = round_.tables.cell_bounds()
    p_lo, p_hi = np.nan_to_num(p_lo[cells]), np.nan_to_num(p_hi[cells], nan=1.0)
    return np.maximum.reduce([p_lo / threshold, (1.0 - p_hi) / (1.0 - threshold),
                              decided_neighbour_share(round_, threshold, cells)])


def scores(round_: Any, threshold: float) -> np.ndarray:
    """The refinement priority of every cell without the look-ahead: vol(q)/max vol · (h(q) + 10⁻³) for
    undecided cells (so every one is above 0), 0 for decided ones; ties go to the lower index."""
    P = round_.partition
    p_lo, p_hi = round_.tables.cell_bounds()
    p_lo, p_hi = np.nan_to_num(p_lo), np.nan_to_num(p_hi, nan=1.0)
    cand = np.flatnonzero((p_lo < threshold) & (p_hi >= threshold))
    out = np.zeros(P.n_cells)
    out[cand] = P.volumes[cand] / P.volumes.max() * (priority(round_, cand, threshold) + 1e-3)
    return out


def refine_partition(round_: Any, count: int, threshold: float = 0.95,
                     child_model: ChildModel | None = None) -> RoundPlan:
    """Split (at most) ``count`` undecided cells of the round in half (module docstring).

    With ``child_model`` the halves that one Bellman step would decide are computed (the look-ahead) and
    those cells come first, split along the dimension that decides most; without it, cells are ranked by
    volume × :func:`priority` alone and split by :func:`choose_split_dims`."""
    P = round_.partition
    p_lo, p_hi = round_.tables.cell_bounds()
    p_lo, p_hi = np.nan_to_num(p_lo), np.nan_to_num(p_hi, nan=1.0)
    cand = np.flatnonzero((p_lo < threshold) & (p_hi >= threshold))
    if cand.size == 0 or count <= 0:
        return RoundPlan(P, np.arange(P.n_cells), P.n_cells)
    vol = P.volumes[cand] / P.volumes.max()
    key = scores(round_, threshold)[cand]
    dims = choose_split_dims(round_, cand)
    gain = np.zeros(cand.size)
    if child_model is not None:
        outlook = split_outlook(round_, child_model, cand, threshold)
        prefer = outlook + 1e-3 * (np.arange(P.dim)[None, :] == dims[:, None])  # ties → the boundary rule
        dims = np.argmax(prefer, axis=1)
        gain = outlook.max(axis=1)
        key = key + np.where(gain > 0, 10.0 + gain * vol, 0.0)  # above every key without a predicted gain
    chosen = np.argsort(-key, kind="stable")[:count]
    chosen = chosen[np.argsort(cand[chosen])]
    best, best_dims = cand[chosen], dims[chosen]
    new, parent = P.split(best, best_dims)
    return RoundPlan(new, parent, P.n_cells - len(best), best, best_dims, int(np.count_nonzero(gain[chosen])))
