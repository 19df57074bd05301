"""Decoupled (per-dimension) bounds of a fixed strategy (synthesis/decoupled.py): one level and the
recursion against exact rationals, the slot → product-state assembly on 1-D and 2-D grids, the strict
certificate (a too-high vector fails), soundness by simulation on grid and refined partitions, and the
synthesis stage with ``synthesis.decoupled`` on the tiny task (bounds never worse, summary record)."""

from __future__ import annotations

import dataclasses
import json
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import dkl2prism
from dkl2prism.bounds.artifact import PosteriorBounds
from dkl2prism.config import ConfigError, SynthesisConfig, load_task
from dkl2prism.partition import Partition, grid_partition
from dkl2prism.report import Reporter
from dkl2prism.strategy import NO_ACTION, StrategyTables
from dkl2prism.synthesis import decoupled as D
from dkl2prism.systems import Box
from dkl2prism.validate import wilson_interval
from tests.paths import TINY

# G(!b) & F(a) by hand: letters are bitmasks (a = 1, b = 2); q0 live, q1 accepting, q2 rejecting
DELTA = np.array([[0, 1, 2, 2], [1, 1, 1, 1], [2, 2, 2, 2]])
ACC = np.array([False, True, False])
REJ = np.array([False, False, True])


def exact_min(W: list[Fraction], lo: list[Fraction], hi: list[Fraction]) -> Fraction:
    """min over {lo ≤ p ≤ hi, Σ p = 1} of p·W in rationals: the greedy (lower bounds, then the rest to the
    smallest values first)."""
    room = 1 - sum(lo)
    total = Fraction(0)
    for k in sorted(range(len(W)), key=lambda i: W[i]):
        extra = min(max(room, Fraction(0)), hi[k] - lo[k])
        room -= extra
        total += (lo[k] + extra) * W[k]
    return total


def exact_recursive(W: Any, lo: list[list[Fraction]], hi: list[list[Fraction]]) -> Fraction:
    """The recursive min of one row in rationals (W nested lists, dimension 0 outermost)."""
    if not isinstance(W, list) or not W or not isinstance(W[0], list):
        return exact_min([Fraction(x) for x in W], lo[-1], hi[-1])
    return exact_min([exact_recursive(w, lo[1:], hi[1:]) for w in W], lo[0], hi[0])


def fr(x: np.ndarray) -> list[Fraction]:
    return [Fraction(float(v)) for v in np.asarray(x).reshape(-1)]


# ---------------------------------------------------------------------------------------------------
# One level and the recursion, by hand


def test_level_min_by_hand() -> None:
    # lower bounds 1/4 each, the remaining 1/4 to the smallest value: p = (1/2, 1/4, 1/4), p·W = 3/8
    W, lo, hi = np.array([0.0, 0.5, 1.0]), np.full(3, 0.25), np.full(3, 0.5)
    assert D.level_min(W, lo, hi, sound=False) == 0.375
    low = D.level_min(W, lo, hi)
    assert low <= 0.375 and 0.375 - low < 1e-15


def test_recursive_min_beats_the_joint_box_by_hand() -> None:
    """Two dimensions, two slots each, every marginal in [1/4, 3/4], W = 1 on the diagonal. Decoupled: the
    inner min is 1/4 for either k_1, so the value is 1/4. The joint IMDP's product intervals [1/16, 9/16]
    per box allow 1/16 + 1/16 = 1/8 on the diagonal: the decoupled bound is twice as high."""
    W = np.array([[[1.0, 0.0], [0.0, 1.0]]])
    lo, hi = [np.full((1, 2), 0.25)] * 2, [np.full((1, 2), 0.75)] * 2
    assert D.recursive_min(W, lo, hi, sound=False)[0] == 0.25
    low = D.recursive_min(W, lo, hi)[0]
    assert low <= 0.25 and 0.25 - low < 1e-14  # two levels of rounding allowance
    joint = exact_min([Fraction(1), Fraction(0), Fraction(0), Fraction(1)], [Fraction(1, 16)] * 4,
                      [Fraction(9, 16)] * 4)
    assert joint == Fraction(1, 8)


def test_level_min_is_below_the_exact_minimum() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        L = int(rng.integers(2, 9))
        W = rng.random(L) * (rng.random(L) < 0.8)
        p = rng.dirichlet(np.ones(L))
        lo = p * rng.random(L)
        hi = np.minimum(p + rng.random(L) * 0.3, 1.0)
        exact = exact_min(fr(W), fr(lo), fr(hi))
        low = D.level_min(W, lo, hi)
        assert Fraction(float(low)) <= exact
        assert float(exact) - low < 1e-14


# ---------------------------------------------------------------------------------------------------
# Small partitions: the operator against rationals


def tables_for(P: Partition, actions: np.ndarray, p_lo: np.ndarray | None = None,
               p_hi: np.ndarray | None = None) -> StrategyTables:
    """G(!b) & F(a) tables over ``P`` (propositions ('a', 'b')) with strategy ``actions[c]`` at (c, q0) for
    the cells of no region; run bounds 0 / 1 (trivially certified) unless given."""
    letter = np.array([0, 1, 2])[P.label + 1]
    n = P.n_cells
    strategy = np.full((n, 3), NO_ACTION)
    plain = letter == 0
    strategy[plain, 0] = actions[plain]
    lo = np.full((n, 3), np.nan)
    hi = np.full((n, 3), np.nan)
    lo[plain, 0], hi[plain, 0] = 0.0, 1.0
    lo[:, 1], hi[:, 1], lo[:, 2], hi[:, 2] = 1.0, 1.0, 0.0, 0.0
    if p_lo is not None:
        lo[plain, 0] = p_lo[plain]
    if p_hi is not None:
        hi[plain, 0] = p_hi[plain]
    return StrategyTables(partition=P, action_names=("go", "back"), dfa_delta=DELTA, dfa_initial=0,
                          dfa_accepting=ACC, dfa_rejecting=REJ, cell_letter=letter, strategy=strategy,
                          p_lo=lo, p_hi=hi)


def affine_bounds(P: Partition, drifts: list[np.ndarray]) -> PosteriorBounds:
    """Exact posterior bounds of f(x, a) = x + drift_a (no posterior variance): the cell's box shifted."""
    lo = np.stack([P.lower + d for d in drifts])
    hi = np.stack([P.upper + d for d in drifts])
    return PosteriorBounds(lo, hi, np.zeros_like(lo), np.zeros_like(lo))


def line() -> tuple[Partition, PosteriorBounds, np.ndarray]:
    """X = [0, 3], cells [0,1], [1,2], [2,3]; a = [2, 3]; one action x + 0.5, noise variance 1/4."""
    P = grid_partition(Box(np.array([0.0]), np.array([3.0])), np.array([1.0]),
                       {"a": (Box(np.array([2.0]), np.array([3.0])),), "b": ()})
    return P, affine_bounds(P, [np.array([0.5]), np.array([-0.5])]), np.array([0.25])


def test_line_assembly_and_value_by_hand() -> None:
    """The 7σ window covers X, so the slots are: below X, (no left rest), cells 0, 1, 2, (no right rest),
    above X; cell 2 reads a, so its product state is (2, q1) = 7 (value 1), cells 0, 1 stay in q0 (states 0,
    3); in the full slot tensor outside is index n_states + 1, the empty rests n_states, and the evaluation
    indexes the window part only."""
    P, b, noise = line()
    op = D.Operator(P, b, noise, tables_for(P, np.zeros(3, dtype=int)))
    assert op.states.tolist() == [0, 3]
    (ch,) = op.chunks
    assert ch.g[0].tolist() == [[D.OUTSIDE, D.ZERO, 0, 1, 2, D.ZERO, D.OUTSIDE]] * 2
    assert op._index(ch, full=True).tolist() == [[10, 9, 0, 3, 7, 9, 10]] * 2
    assert ch.index is not None and ch.index.tolist() == [[0, 3, 7]] * 2
    assert np.all(ch.hi[0][:, [1, 5]] == 0)
    # T(v) at v(0, q0) = 0.2, v(1, q0) = 0.6 against the rational greedy over the same boxes
    v = np.zeros(op.n_states)
    v[[1, 4, 7]] = 1.0
    v[0], v[3] = 0.2, 0.6
    prob = op.problem(failure=False)
    t = op.bellman(v, prob.outside)
    for r, s in enumerate(op.states):
        W = [0.0, 0.0, 0.2, 0.6, 1.0, 0.0, 0.0]
        exact = exact_min(fr(np.array(W)), fr(ch.lo[0][r]), fr(ch.hi[0][r]))
        assert Fraction(float(t[s])) <= exact and float(exact) - t[s] < 1e-14


# name: (side of X = [0, side]², goal a = [goal, side]², noise standard deviation)
PLANES = {"grid": (2.0, 1.0, 0.2), "refined": (2.0, 1.0, 0.2), "corner": (4.0, 2.0, 0.1)}


def plane(kind: str) -> tuple[Partition, PosteriorBounds, np.ndarray]:
    """A grid of 0.5-cells over X = [0, side]² (PLANES), drifts DRIFTS.

    "grid": 4 × 4 cells, a = the top-right quarter [1, 2]², noise 0.2².
    "refined": the same, cell 0 split along dimension 0 and one half along dimension 1 (elementary intervals
    from the distinct edges: 5 × 5).
    "corner": 8 × 8 cells over [0, 4]², a = [2, 4]², noise 0.1²; the corner cell [0, 0.5]² split in four and
    one quarter again along dimension 0 (edges 0.125, 0.25 along 0 and 0.25 along 1 for the whole partition):
    the windows (7σ = 0.7 around a 0.5-wide mean range) of most rows do not meet the corner, so their local
    slots merge the new intervals (one slot [0, 0.5] where the window reaches the first row or column)."""
    side, goal, sd = PLANES[kind]
    P = grid_partition(Box(np.zeros(2), np.full(2, side)), np.full(2, 0.5),
                       {"a": (Box(np.full(2, goal), np.full(2, side)),), "b": ()})
    if kind == "refined":
        P, _ = P.split(np.array([0]), np.array([0]))
        P, _ = P.split(np.array([P.n_cells - 1]), np.array([1]))
    elif kind == "corner":
        P, _ = P.split(np.array([0]), np.array([0]))
        n = P.n_cells
        P, _ = P.split(np.array([n - 2, n - 1]), np.array([1, 1]))
        P, _ = P.split(np.array([P.n_cells - 1]), np.array([0]))
    return P, affine_bounds(P, list(DRIFTS)), np.full(2, sd ** 2)


DRIFTS = np.array([[0.3, 0.3], [0.1, 0.4]])


@pytest.mark.parametrize("kind", list(PLANES))
def test_square_against_rationals(kind: str) -> None:
    """Every row's T̃(v) is below, and within 1e-13 of, the recursive min in rationals of W built here
    independently (each slot box's cell located at the centre of its first elementary box: that the whole
    box lies in that cell is test_local_slot_boxes_lie_in_one_cell's)."""
    P, b, noise = plane(kind)
    actions = np.arange(P.n_cells) % 2
    tables = tables_for(P, actions)
    op = D.Operator(P, b, noise, tables)
    el = op.el
    assert el.shape == {"grid": (4, 4), "refined": (5, 5), "corner": (10, 9)}[kind]
    rng = np.random.default_rng(0)
    v = np.zeros(op.n_states)
    v[op.states] = rng.random(op.states.size)
    v.reshape(-1, 3)[:, 1] = 1.0
    t = op.bellman(v, 0.0)
    for ch in op.chunks:
        for r, s in enumerate(ch.states):
            q = s % 3
            g1, g2 = ch.g[0][r], ch.g[1][r]

            def value(k1: int, k2: int, q: int = int(q)) -> float:
                if D.OUTSIDE in (k1, k2):
                    return 0.0
                if D.ZERO in (k1, k2):
                    return 0.0
                centre = np.array([[0.5 * (el.edges[0][k1] + el.edges[0][k1 + 1]),
                                    0.5 * (el.edges[1][k2] + el.edges[1][k2 + 1])]])
                c = int(P.locate(centre)[0])
                return float(v[c * 3 + DELTA[q, tables.cell_letter[c]]])

            W = [[value(int(i), int(j)) for j in g2] for i in g1]
            exact = exact_recursive(W, [fr(ch.lo[0][r]), fr(ch.lo[1][r])], [fr(ch.hi[0][r]), fr(ch.hi[1][r])])
            assert Fraction(float(t[s])) <= exact and float(exact) - t[s] < 1e-13


@pytest.mark.parametrize("kind", list(PLANES))
@pytest.mark.parametrize("outside", [0.0, 1.0])
def test_window_recursion_is_the_full_recursion(kind: str, outside: float) -> None:
    """The evaluation's recursion over the window slot combinations (specials appended per level) against
    :func:`recursive_min` of the full slot tensor: plain floats agree to 1e-15; the sound one is never below
    the full one's by more than 1e-15 (it replaces the allowance on constant sub-vectors by the exact value)
    and never above its plain float value."""
    P, b, noise = plane(kind)
    op = D.Operator(P, b, noise, tables_for(P, np.arange(P.n_cells) % 2))
    v = np.random.default_rng(2).random(op.n_states)
    ext = np.concatenate([v, [0.0, outside]])
    for ch in op.chunks:
        full = ext[op._index(ch, full=True)]
        plain = D.recursive_min(full, ch.lo, ch.hi, sound=False)
        win = ext[op._index(ch)]
        assert np.allclose(D.window_recursive_min(win, ch.lo, ch.hi, outside, sound=False), plain, rtol=0, atol=1e-15)
        sound = D.window_recursive_min(win, ch.lo, ch.hi, outside)
        assert np.all(sound >= D.recursive_min(full, ch.lo, ch.hi) - 1e-15)
        assert np.all(sound <= plain)
        mx = -D.recursive_min(-full, ch.lo, ch.hi, sound=False)
        assert np.allclose(op.evaluate(ch, v, outside, maximise=True), mx, rtol=0, atol=1e-15)


# ---------------------------------------------------------------------------------------------------
# Local slots


def test_local_slots_by_hand() -> None:
    """X = [0, 2] × [0, 1], cells A = [0, 1] × [0, 1], B = [1, 2] × [0, 0.5], C = [1, 2] × [0.5, 1]: the
    edge 0.5 along dimension 1 is a cut only where the window box reaches B / C. Row 0 (window x ∈ [0, 1],
    y ∈ [0, 1]) gets one slot [0, 1] along y; row 1 (the whole of X) two, [0, 0.5] and [0.5, 1]; row 2
    (x ∈ [1, 2]) two. Along x the edge 1 (A | B, C) is a cut wherever the window has it. The merged slot's
    mass bounds are those of [0, 1] itself."""
    P = grid_partition(Box(np.zeros(2), np.array([2.0, 1.0])), np.array([1.0, 1.0]), {"a": (), "b": ()})
    P, _ = P.split(np.array([1]), np.array([1]))
    el = D.elementary_boxes(P)
    assert [e.tolist() for e in el.edges] == [[0.0, 1.0, 2.0], [0.0, 0.5, 1.0]]
    win = D.Windows(np.array([[0, 0], [0, 0], [1, 0]]), np.array([[1, 2], [2, 2], [1, 2]]))
    sl = D.window_slots(el, win, D.boundary_tables(el))
    assert sl.count.tolist() == [[1, 1], [2, 2], [1, 2]]
    assert sl.start[1].tolist() == [[0, 0], [0, 1], [0, 1]]  # row 0: one slot, then a dummy (start k0)
    assert sl.stop[1].tolist() == [[2, 1], [1, 2], [1, 2]]  # row 0: [0, 2) then the dummy [0, 1)
    assert sl.start[0].tolist() == [[0, 0], [0, 1], [1, 1]] and sl.stop[0].tolist() == [[1, 1], [1, 2], [2, 2]]
    elem = D.window_slots(el, win)  # elementary slots: every window interval its own slot
    assert elem.count.tolist() == [[1, 2], [2, 2], [1, 2]]
    # the merged slot's box: [0, 1] along y, the mass bounds of that interval
    b = affine_bounds(P, [np.array([0.0, 0.0])])
    noise = np.array([0.04, 0.04])
    cells, actions = np.array([0]), np.array([0])
    sub = D.Windows(win.k0[:1], win.nw[:1])
    sub_slots = D.Slots(tuple(x[:1] for x in sl.start), tuple(x[:1] for x in sl.stop), sl.count[:1])
    g, lo, hi = D.marginal_boxes(el, b, noise, cells, actions, sub, (1, 1), sub_slots)
    assert g[1].tolist() == [[D.OUTSIDE, D.ZERO, 0, D.ZERO, D.OUTSIDE]]
    from dkl2prism.bounds.transitions import _interval_bounds_from_sigma
    m_lo, m_hi = b.mean_lo[0, 0, 1:2][None, :], b.mean_hi[0, 0, 1:2][None, :]
    s = np.sqrt(np.array([[0.04]]))
    lo1, hi1 = _interval_bounds_from_sigma(np.array([[0.0]]), np.array([[1.0]]), m_lo, m_hi, s, s, floor=0.0)
    assert lo[1][0, 2] == lo1[0, 0] and hi[1][0, 2] == hi1[0, 0]


@pytest.mark.parametrize("kind", ["grid"])
def test_local_slots_are_the_elementary_ones_on_a_grid(kind: str) -> None:
    """On a grid of equal cells every edge is a cell boundary: the same slots, boxes and T̃ to the bit."""
    for P, b, noise in (plane(kind), line()):
        tables = tables_for(P, np.arange(P.n_cells) % 2)
        local, elem = D.Operator(P, b, noise, tables), D.Operator(P, b, noise, tables, local=False)
        assert np.array_equal(local.slot_counts, elem.slot_counts)
        assert len(local.chunks) == len(elem.chunks)
        for a, c in zip(local.chunks, elem.chunks):
            assert np.array_equal(a.states, c.states)
            for d in range(len(a.g)):
                assert np.array_equal(a.g[d], c.g[d])
                assert np.array_equal(a.lo[d], c.lo[d]) and np.array_equal(a.hi[d], c.hi[d])
        v = np.random.default_rng(1).random(local.n_states)
        assert np.array_equal(local.bellman(v, 0.0), elem.bellman(v, 0.0))


@pytest.mark.parametrize("kind", ["refined", "corner"])
def test_local_slot_boxes_lie_in_one_cell(kind: str) -> None:
    """The one property the soundness argument needs of the slots: every slot box (one window slot per
    dimension) lies in one cell; here by listing its elementary boxes. On "corner" some rows merge."""
    P, b, noise = plane(kind)
    op = D.Operator(P, b, noise, tables_for(P, np.arange(P.n_cells) % 2))
    el = op.el
    cell = el.cell.reshape(el.shape)
    win = D.windows(el, b, noise, op.states // op.n_dfa, np.arange(P.n_cells)[op.states // op.n_dfa] % 2)
    sl = D.window_slots(el, win, D.boundary_tables(el))
    merged = 0
    for r in range(op.states.size):
        for i in range(sl.count[r, 0]):
            for j in range(sl.count[r, 1]):
                box = cell[sl.start[0][r, i]:sl.stop[0][r, i], sl.start[1][r, j]:sl.stop[1][r, j]]
                assert box.size > 0 and np.all(box == box.flat[0])
        merged += int(np.any(sl.count[r] < win.nw[r]))
    assert np.array_equal(op.slot_counts, sl.count)
    if kind == "corner":
        assert merged > 0


@pytest.mark.parametrize("kind", ["refined", "corner"])
def test_local_slots_never_looser(kind: str) -> None:
    """T̃ with local slots ≥ T̃ with elementary slots (up to the rounding allowance) at random values: a merged
    slot's mass interval lies inside the sum of its parts'. On "corner" strictly tighter somewhere."""
    P, b, noise = plane(kind)
    tables = tables_for(P, np.arange(P.n_cells) % 2)
    local, elem = D.Operator(P, b, noise, tables), D.Operator(P, b, noise, tables, local=False)
    assert np.all(local.slot_counts <= elem.slot_counts)
    assert kind == "refined" or np.any(local.slot_counts < elem.slot_counts)
    rng = np.random.default_rng(5)
    gain = 0.0
    for outside in (0.0, 1.0):
        for _ in range(5):
            v = rng.random(local.n_states)
            t_loc, t_el = local.bellman(v, outside), elem.bellman(v, outside)
            assert np.all(t_loc[local.states] >= t_el[local.states] - 1e-13)
            gain = max(gain, float(np.max(t_loc[local.states] - t_el[local.states])))
    if kind == "corner":
        assert gain > 1e-6


# ---------------------------------------------------------------------------------------------------
# The certificate


@pytest.mark.parametrize("kind", list(PLANES))
def test_certificate_accepts_a_shifted_fixed_point_and_rejects_a_too_high_vector(kind: str) -> None:
    P, b, noise = plane(kind)
    op = D.Operator(P, b, noise, tables_for(P, np.arange(P.n_cells) % 2))
    prob = op.problem(failure=False)
    v, _, change = op.iterate(np.zeros(op.n_states), prob, 2000, 1e-15)  # Kleene from 0: ≤ lfp at every sweep
    assert change <= 1e-15
    live = op.states
    assert v[live].max() > 0.05  # something to certify
    cert = D.certify_lower(op, prob, v)
    assert cert.passed
    assert not D.check_lower_certificate(op, prob, cert.values).any()
    assert np.all(cert.values[live] <= v[live]) and np.all(v[live] - cert.values[live] < 1e-9)
    # the fixed point itself is not strictly below T̃ (no margin), and above it fails for sure
    too_high = v.copy()
    too_high[live] += 1e-3
    assert D.check_lower_certificate(op, prob, np.clip(too_high, 0, 1))[live].any()
    ones = v.copy()
    ones[live] = 1.0
    assert D.check_lower_certificate(op, prob, ones)[live].all()  # every row leaves X with positive mass
    wrong_fixed = cert.values.copy()
    wrong_fixed[1] = 0.5  # (0, q1) is accepting: must be 1
    assert D.check_lower_certificate(op, prob, wrong_fixed)[1]


# ---------------------------------------------------------------------------------------------------
# Soundness by simulation of the known system


@pytest.mark.parametrize("capped", [False, True], ids=["converged", "capped"])
@pytest.mark.parametrize("kind", list(PLANES))
def test_bounds_hold_in_simulation(kind: str, capped: bool) -> None:
    """Start from the trivial run bounds 0 / 1; the decoupled p̌, p̂ of every cell's initial product state
    must contain the empirical success rate of the true system (x + drift_σ + N(0, sd²)) from uniform
    points of the cell, up to a Wilson interval at α = 1e-4 (many cells). "corner": local slots that merge.
    "capped": the iteration stopped by a budget of 3 sweeps (tolerance 0) and without the strict certificate
    (synthesis.decoupled_sweeps / decoupled_check): looser than the converged bounds, still bounds."""
    P, b, noise = plane(kind)
    side, goal, sd = PLANES[kind]
    actions = np.arange(P.n_cells) % 2
    tables = tables_for(P, actions)
    if capped:
        full_lo, full_hi, _ = D.decoupled_bounds(P, b, noise, tables, sweeps=2000, tol=1e-14, independent=False)
        p_lo, p_hi, rec = D.decoupled_bounds(P, b, noise, tables, sweeps=3, tol=0.0, independent=False)
        assert rec["sweeps"] == [3, 3] and rec["capped"] == [True, True] and rec["max_sweeps"] == 3
        assert "independent" not in rec and rec["iteration_s"] >= 0
        ok = ~np.isnan(full_lo)
        assert np.all(p_lo[ok] <= full_lo[ok]) and np.all(p_hi[ok] >= full_hi[ok])  # the iterates only climb
        assert np.any(p_lo[ok] < full_lo[ok])  # the cap did stop it early
    else:
        p_lo, p_hi, rec = D.decoupled_bounds(P, b, noise, tables, sweeps=2000, tol=1e-14)
        assert rec["capped"] == [False, False] and max(rec["sweeps"]) < 2000
        ind = rec["independent"]
        assert ind["lower"]["passed"] and ind["upper"]["passed"]
        assert ind["lower"]["max_shortfall"] < 1e-9 and ind["upper"]["max_shortfall"] < 1e-9
    assert rec["certified"] and rec["states_raised"] > 0
    live = tables.strategy[:, 0] >= 0
    assert np.all(p_lo[live, 0] <= p_hi[live, 0])
    assert p_lo[live, 0].max() > 0.05 and p_hi[live, 0].min() < 0.95  # not trivial
    drifts = DRIFTS
    rng = np.random.default_rng(7)
    runs = 4000
    for c in np.flatnonzero(live):
        x = P.lower[c] + rng.random((runs, 2)) * (P.upper[c] - P.lower[c])
        active = np.ones(runs, dtype=bool)
        success = np.zeros(runs, dtype=bool)
        for _ in range(300):
            idx = np.flatnonzero(active)
            if idx.size == 0:
                break
            xa = x[idx]
            inside = np.all((xa >= 0) & (xa <= side), axis=1)
            reached = inside & np.all(xa >= goal, axis=1)
            success[idx[reached]] = True
            active[idx[reached | ~inside]] = False
            keep = idx[inside & ~reached]
            cells = P.locate(x[keep])
            x[keep] = x[keep] + drifts[actions[cells]] + rng.normal(0, sd, (keep.size, 2))
        assert not active.any()
        w_lo, w_hi = wilson_interval(np.array([success.sum()]), runs, alpha=1e-4)
        assert w_hi[0] >= p_lo[c, 0], (c, success.mean(), p_lo[c, 0])
        assert w_lo[0] <= p_hi[c, 0], (c, success.mean(), p_hi[c, 0])


# ---------------------------------------------------------------------------------------------------
# The setting and the synthesis stage on the tiny task


def test_setting_is_validated() -> None:
    cfg = SynthesisConfig()
    assert cfg.decoupled is False
    # the defaults are the step's own budget (Dubins' behaviour before the setting existed)
    assert (cfg.decoupled_sweeps, cfg.decoupled_tolerance, cfg.decoupled_check) == (D.SWEEPS, D.TOLERANCE, True)
    with pytest.raises(ConfigError, match="decoupled"):
        SynthesisConfig(decoupled="yes")  # type: ignore[arg-type]
    for bad in (0, -3):
        with pytest.raises(ConfigError, match="decoupled_sweeps must be ≥ 1"):
            SynthesisConfig(decoupled_sweeps=bad)
    for wrong_type in (2.5, "10", True):
        with pytest.raises(ConfigError, match="decoupled_sweeps"):
            SynthesisConfig(decoupled_sweeps=wrong_type)  # type: ignore[arg-type]
    for bad_tol in (-1e-9, 1.0, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match=r"decoupled_tolerance must be in \[0, 1\)"):
            SynthesisConfig(decoupled_tolerance=bad_tol)
    with pytest.raises(ConfigError, match="decoupled_tolerance"):
        SynthesisConfig(decoupled_tolerance="small")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="decoupled_check"):
        SynthesisConfig(decoupled_check=1)  # type: ignore[arg-type]
    ok = SynthesisConfig(decoupled_sweeps=10, decoupled_tolerance=0, decoupled_check=False)
    assert ok.decoupled_tolerance == 0.0 and isinstance(ok.decoupled_tolerance, float)


def test_budget_enters_the_stage_key() -> None:
    """The sweep budget, tolerance and check change the synthesis stage's results or record: part of its key."""
    from dkl2prism.synthesis.stage import SynthesisInputs, SynthesisStage

    task = load_task(TINY)
    keys = set()
    for change in ({}, {"decoupled_sweeps": 10}, {"decoupled_tolerance": 1e-6}, {"decoupled_check": False}):
        t = task._with_method(synthesis=dataclasses.replace(task.synthesis, decoupled=True, **change))
        keys.add(SynthesisStage().key(SynthesisInputs(t, None, "imdp-key", None)))  # type: ignore[arg-type]
    assert len(keys) == 4


@pytest.fixture(scope="module")
def tiny_pair(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The tiny task with one refinement round of 10 cells, without and with ``synthesis.decoupled``."""
    task = load_task(TINY).with_refinement(1, 10)
    on = task._with_method(synthesis=dataclasses.replace(task.synthesis, decoupled=True))
    base = tmp_path_factory.mktemp("decoupled")
    dkl2prism.run_task(task, base / "joint", Reporter(quiet=True), plots=False)
    dkl2prism.run_task(on, base / "decoupled", Reporter(quiet=True), plots=False)
    return base / "joint", base / "decoupled"


def test_tiny_run_never_worse_and_recorded(tiny_pair: tuple[Path, Path]) -> None:
    joint, dec = tiny_pair
    s_joint = json.loads((joint / "summary.json").read_text())
    s_dec = json.loads((dec / "summary.json").read_text())
    # the initial round has the same partition, IMDP and strategy: the decoupled bounds are never worse
    r0, d0 = s_joint["rounds"][0], s_dec["rounds"][0]
    assert "decoupled" not in r0["synthesis"]
    rec = d0["synthesis"]["decoupled"]
    assert rec["certified"] is True and rec["seconds"] >= 0 and rec["states_raised"] >= 0
    assert rec["independent"]["lower"]["passed"] and rec["independent"]["upper"]["passed"]
    assert d0["q_yes"] >= r0["q_yes"] and d0["q_no"] >= r0["q_no"]
    assert rec["joint"]["q_yes"] == pytest.approx(r0["q_yes"])
    assert rec["joint"]["q_maybe"] == pytest.approx(r0["q_maybe"])
    assert all("decoupled" in r["synthesis"] for r in s_dec["rounds"])  # every round, the refined one included


def test_tiny_run_capped_without_check(tmp_path: Path) -> None:
    """synthesis.decoupled_sweeps = 1 and decoupled_check = false reach the step: one sweep per problem, the
    cap says it stopped the iteration, no strict certificate; the bounds are still never worse than the joint
    ones, and the run's report says how the iteration ended."""
    import io

    task = load_task(TINY)
    on = task._with_method(synthesis=dataclasses.replace(task.synthesis, decoupled=True, decoupled_sweeps=1,
                                                         decoupled_tolerance=0.0, decoupled_check=False))
    out = io.StringIO()
    dkl2prism.run_task(on, tmp_path / "run", Reporter(stream=out), plots=False)
    d0 = json.loads((tmp_path / "run" / "summary.json").read_text())["rounds"][0]
    rec = d0["synthesis"]["decoupled"]
    assert rec["sweeps"] == [1, 1] and rec["max_sweeps"] == 1 and rec["tolerance"] == 0.0
    assert rec["capped"] == [rec["last_change"][0] > 0, rec["last_change"][1] > 0]
    assert "independent" not in rec
    assert d0["q_yes"] >= rec["joint"]["q_yes"] and d0["q_maybe"] <= rec["joint"]["q_maybe"] + 1e-12
    assert "sweeps 1 / 1" in out.getvalue()


def test_refined_tiny_round_never_worse(tiny_pair: tuple[Path, Path]) -> None:
    """decoupled_bounds on the refined (round 1) partition of the joint run: p̌_out ≥ p̌_run, p̂_out ≤ p̂_run."""
    from dkl2prism.io.rundir import RunDir

    joint, _ = tiny_pair
    r = dkl2prism.load_run(joint)
    tables = r.tables
    assert tables.partition.n_cells > 64  # refined
    manifest = json.loads((joint / "manifest.json").read_text())
    st = [s for s in manifest["stages"] if s["name"] == "posterior_bounds"][-1]
    arrays, _ = RunDir.open(joint).load_stage(st["name"], st["key"])
    b = PosteriorBounds.from_arrays(arrays)
    assert b.n_cells == tables.partition.n_cells
    noise = np.asarray(r.task.system.noise_var, dtype=np.float64)
    lo, hi, rec = D.decoupled_bounds(tables.partition, b, noise, tables)
    ok = ~np.isnan(tables.p_lo)
    assert np.array_equal(np.isnan(lo), ~ok)
    assert np.all(lo[ok] >= tables.p_lo[ok]) and np.all(hi[ok] <= tables.p_hi[ok])
    assert np.all(lo[ok] <= hi[ok])
    assert rec["certified"]
