"""Refinement priority and look-ahead (issue 5): the row resolution against an LP, the halves of a cell,
the priority h, the choice of cells, and the look-ahead on the tiny fixture task (plain GP, 64 cells)."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from scipy.optimize import linprog

from dkl2prism.partition import grid_partition
from dkl2prism.refinement import ChildModel, one_step_values, priority, refine_partition, scores, split_outlook
from dkl2prism.refinement.lookahead import halves, resolve_row_values
from dkl2prism.refinement.ranking import decided_neighbour_share
from dkl2prism.systems import Box
from tests.paths import TINY


class _Tables:
    def __init__(self, p_lo: np.ndarray, p_hi: np.ndarray) -> None:
        self.p_lo, self.p_hi = p_lo, p_hi

    def cell_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.p_lo, self.p_hi


def _grid_round(p_lo: np.ndarray, p_hi: np.ndarray, shape: tuple[int, int] = (4, 4)) -> SimpleNamespace:
    P = grid_partition(Box(np.zeros(2), np.array(shape, dtype=float)), np.ones(2), {})
    return SimpleNamespace(partition=P, tables=_Tables(p_lo, p_hi), relaxations=None)


def test_resolve_row_values_hand_checked() -> None:
    # one row, successor values 0, 0.5, 1 with intervals [0.1, 0.6], [0.2, 0.5], [0.1, 0.7]
    row_ptr = np.array([0, 3])
    lo, hi, v = np.array([0.1, 0.2, 0.1]), np.array([0.6, 0.5, 0.7]), np.array([0.0, 0.5, 1.0])
    # nature minimises: 0.6 free mass, first to value 0 (0.5 slack), then 0.1 to value 0.5 → p = (0.6, 0.3, 0.1)
    assert resolve_row_values(row_ptr, lo, hi, v, True)[0] == pytest.approx(0.6 * 0 + 0.3 * 0.5 + 0.1 * 1.0)
    # nature maximises: first to value 1 (0.6 slack) → p = (0.1, 0.2, 0.7)
    assert resolve_row_values(row_ptr, lo, hi, v, False)[0] == pytest.approx(0.2 * 0.5 + 0.7 * 1.0)


def test_resolve_row_values_matches_a_linear_programme() -> None:
    rng = np.random.default_rng(3)
    lens = rng.integers(1, 7, size=40)
    row_ptr = np.concatenate([[0], np.cumsum(lens)])
    lo: list[np.ndarray] = []
    hi: list[np.ndarray] = []
    v: list[np.ndarray] = []
    for n in lens:
        p = rng.dirichlet(np.ones(n))  # a feasible distribution inside every row's intervals
        lo.append(p * rng.uniform(0.0, 1.0, n))
        hi.append(np.minimum(1.0, p + rng.uniform(0.0, 0.5, n)))
        # every third row sees one value only (resolved without sorting)
        v.append(np.full(n, rng.uniform()) if len(v) % 3 == 0 else rng.uniform(0.0, 1.0, n))
    lo_a, hi_a, v_a = np.concatenate(lo), np.concatenate(hi), np.concatenate(v)
    for nature_min in (True, False):
        got = resolve_row_values(row_ptr, lo_a, hi_a, v_a, nature_min)
        for r, n in enumerate(lens):
            s = slice(int(row_ptr[r]), int(row_ptr[r + 1]))
            sign = 1.0 if nature_min else -1.0
            res = linprog(sign * v_a[s], A_eq=np.ones((1, n)), b_eq=[1.0], bounds=list(zip(lo_a[s], hi_a[s])))
            assert res.success
            assert got[r] == pytest.approx(sign * res.fun, abs=1e-9)


def test_halves_tile_their_parent() -> None:
    P = grid_partition(Box(np.zeros(3), np.array([2.0, 1.0, 1.0])), np.array([0.5, 0.5, 0.25]), {})
    cells = np.array([0, 5, 17, P.n_cells - 1])
    dims = np.array([0, 1, 2, 1])
    parent, lo, hi = halves(P, cells, dims)
    assert parent.tolist() == cells.tolist() * 2
    assert np.all(lo >= P.lower[parent]) and np.all(hi <= P.upper[parent])
    vol = np.prod(hi - lo, axis=1)
    np.testing.assert_allclose(vol[:4] + vol[4:], P.volumes[cells])
    k = np.arange(4)
    np.testing.assert_array_equal(hi[k, dims], lo[4 + k, dims])  # they meet at the midpoint


def test_priority_hand_checked() -> None:
    # 4×4 grid, threshold 0.9; column x1 = 0 yes, column x1 = 3 no, the rest undecided
    P = grid_partition(Box(np.zeros(2), np.array([4.0, 4.0])), np.ones(2), {})
    x1 = P.lower[:, 0]
    p_lo = np.where(x1 == 0, 0.95, np.where(x1 == 1, 0.45, 0.0))
    p_hi = np.where(x1 == 3, 0.5, np.where(x1 == 2, 0.98, 1.0))
    r = SimpleNamespace(partition=P, tables=_Tables(p_lo, p_hi), relaxations=None)
    cells = np.flatnonzero((x1 == 1) | (x1 == 2))
    share = decided_neighbour_share(r, 0.9, cells)
    y = P.lower[cells, 1]
    border = (y == 0) | (y == 3)  # three neighbours inside X, else four; one of them decided
    np.testing.assert_allclose(share, np.where(border, 1 / 3, 1 / 4))
    h = priority(r, cells, 0.9)
    # x1 = 1: max(0.45/0.9, 0, share) = 0.5; x1 = 2: max(0, 0.02/0.1, share) = max(0.2, share)
    expect = np.where(P.lower[cells, 0] == 1, 0.5, np.maximum(0.2, share))
    np.testing.assert_allclose(h, expect)


def test_refine_partition_prefers_large_close_cells_and_respects_count() -> None:
    P = grid_partition(Box(np.zeros(2), np.array([4.0, 4.0])), np.ones(2), {"a": (Box(np.zeros(2), np.ones(2)),)})
    x1 = P.lower[:, 0]
    p_lo = np.where(P.label == 0, 1.0, np.where(x1 == 3, 0.8, 0.0))
    p_hi = np.ones(P.n_cells)
    r = SimpleNamespace(partition=P, tables=_Tables(p_lo, p_hi), relaxations=None)
    key = scores(r, 0.9)
    assert np.all(key[P.label == 0] == 0.0) and np.all(key[P.label == -1] > 0.0)
    plan = refine_partition(r, 4, threshold=0.9)
    assert sorted(plan.split_cells.tolist()) == np.flatnonzero(x1 == 3).tolist()  # h = 0.8/0.9 beats the rest
    assert plan.n_kept == P.n_cells - 4 and plan.partition.n_cells == P.n_cells + 4 and plan.n_predicted == 0
    new = plan.partition
    assert np.all(new.lower >= P.lower[plan.parent]) and np.all(new.upper <= P.upper[plan.parent])
    np.testing.assert_array_equal(new.label, P.label[plan.parent])
    assert new.volumes.sum() == pytest.approx(P.volumes.sum())
    # a child has half its parent's volume: with p̌ = 0.3 (h = 1/3, key 1/6) it comes after a whole cell
    # beside the yes region (h = its decided-neighbour share 1/3, key 1/3)
    c_lo = np.where(np.arange(new.n_cells) >= plan.n_kept, 0.3, p_lo[plan.parent])
    r2 = SimpleNamespace(partition=new, tables=_Tables(c_lo, p_hi[plan.parent]), relaxations=None)
    plan2 = refine_partition(r2, 2, threshold=0.9)
    assert np.all(new.volumes[plan2.split_cells] == 1.0)
    cand = np.flatnonzero((c_lo < 0.9) & (new.label == -1))
    key = new.volumes[cand] * (priority(r2, cand, 0.9) + 1e-3)
    assert set(plan2.split_cells) == set(cand[np.argsort(-key, kind="stable")[:2]])
    # nothing undecided → nothing split
    done = SimpleNamespace(partition=P, tables=_Tables(np.ones(P.n_cells), np.ones(P.n_cells)), relaxations=None)
    assert refine_partition(done, 5, threshold=0.9).n_new == 0


@pytest.fixture(scope="module")
def tiny() -> tuple[Any, Any, Any]:
    """Round 0 of the tiny fixture task, with its model and task."""
    from dkl2prism.abstraction.stage import abstract
    from dkl2prism.bounds.stage import posterior_on_boxes
    from dkl2prism.config import load_task
    from dkl2prism.data import split_for_task
    from dkl2prism.learning import train_model
    from dkl2prism.learning.stage import load_data
    from dkl2prism.partition import grid_partition as grid
    from dkl2prism.rounds import Round, RoundPlan
    from dkl2prism.synthesis.stage import make_dfa, strategy_tables, synthesize_round

    task = load_task(TINY)
    data = load_data(task)
    parts = split_for_task(data, task.data.n_per_action, task.data.n_pred, task.data.n_holdout, task.seed)
    model = train_model(task.model, task.system, *parts, task.seed)
    P = grid(task.system.state_space, task.grid_step, task.regions)
    cb = posterior_on_boxes(model, P.lower, P.upper, None)
    imdp = abstract(task, P, cb)
    dfa = make_dfa(task)
    tables = strategy_tables(task, P, dfa, synthesize_round(task, imdp, dfa))
    round0 = Round(0, RoundPlan.initial(P), cb, None, imdp, tables, {})
    return task, model, round0


def test_one_step_of_a_cell_itself_reproduces_its_lower_bound(tiny: tuple[Any, Any, Any]) -> None:
    # the "child" equal to its parent has the parent's rows; one Bellman step of the converged values gives
    # back p̌ (Storm stops at precision 1e-6; the max over actions is at least the strategy's value)
    task, model, r0 = tiny
    P = r0.partition
    cm = ChildModel(model, task.system.noise_var, task.abstraction.truncation)
    cells = np.flatnonzero(P.label == -1)
    lo, _ = one_step_values(r0, cm, cells, P.lower[cells], P.upper[cells])
    p_lo, _ = r0.tables.cell_bounds()
    assert np.all(lo >= np.nan_to_num(p_lo[cells]) - 1e-5)
    assert np.all(lo <= np.nan_to_num(p_lo[cells]) + 1e-3)


def test_lookahead_refinement_on_the_tiny_task(tiny: tuple[Any, Any, Any]) -> None:
    task, model, r0 = tiny
    P = r0.partition
    cm = ChildModel(model, task.system.noise_var, task.abstraction.truncation)
    p_lo, p_hi = r0.tables.cell_bounds()
    undecided = np.flatnonzero((np.nan_to_num(p_lo) < 0.95) & (np.nan_to_num(p_hi, nan=1.0) >= 0.95))
    assert undecided.size > 0
    outlook = split_outlook(r0, cm, undecided, 0.95)
    assert outlook.shape == (undecided.size, P.dim) and set(np.unique(outlook)) <= {0.0, 0.5, 1.0}
    plan = refine_partition(r0, 5, threshold=0.95, child_model=cm)
    assert len(plan.split_cells) == min(5, undecided.size) and set(plan.split_cells) <= set(undecided)
    # cells the look-ahead decides come first
    gain = outlook.max(axis=1)
    if 0 < np.count_nonzero(gain > 0) <= 5:
        assert set(undecided[gain > 0]) <= set(plan.split_cells)
    assert plan.n_predicted == min(5, int(np.count_nonzero(gain > 0)))
    k = np.searchsorted(undecided, plan.split_cells)
    assert np.all(outlook[k, plan.split_dims] == outlook[k].max(axis=1))  # along the best dimension
    new = plan.partition
    assert np.all(new.lower >= P.lower[plan.parent] - 1e-15) and np.all(new.upper <= P.upper[plan.parent] + 1e-15)
    np.testing.assert_array_equal(new.label, P.label[plan.parent])
