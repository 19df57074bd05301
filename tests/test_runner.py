"""End to end through the Python API on the tiny fixture task (sys2d, plain GP, 64 cells, a few seconds):
the run directory's files, the controller and bounds of a loaded run, point location, one refinement round,
validation by simulation, and the error a run built from a data file gives when asked to validate.

Determinism (same seed → bit-identical files and controller tables) is covered by tests/test_resume.py
(``test_same_seed_gives_bit_identical_outputs``), which runs the same task in two processes.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import dkl2prism
from dkl2prism.config import SynthesisConfig, Task, load_task
from dkl2prism.errors import Dkl2PrismError
from dkl2prism.partition import Partition
from dkl2prism.report import Reporter
from dkl2prism.strategy import NO_ACTION, StrategyTables
from tests.paths import TINY, TINY_DATA

ROUND_FIELDS = ("index", "cells", "states", "imdp_states", "actions", "transitions", "product_states", "q_yes", "q_no",
                "q_maybe", "q_maybe_no_guarantee", "synthesis", "timings_s")
ROUND_TIMINGS = ("relaxation", "posterior_bounds", "transitions", "product", "synthesis")
IN_A = np.array([0.1, -0.2])  # region a = [-0.5, 0.5]²
IN_B = np.array([1.5, 1.25])  # region b = [1, 2]²
IN_NEITHER = np.array([-1.75, -1.75])


@pytest.fixture(scope="module")
def task() -> Task:
    return load_task(TINY)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory, task: Task) -> Path:
    out = tmp_path_factory.mktemp("tiny") / "run"
    dkl2prism.run_task(task, out, Reporter(quiet=True), plots=True)
    return out


@pytest.fixture(scope="module")
def run(tiny_run: Path) -> Any:
    return dkl2prism.load_run(tiny_run)


@dataclass(frozen=True)
class Refined:
    out: Path
    summary: dict[str, Any]
    tables: StrategyTables
    rounds_seen: list[Any]  # the Round objects refine_partition was given
    plans: list[Any]  # and the plans it returned


@pytest.fixture(scope="module")
def refined(tmp_path_factory: pytest.TempPathFactory, task: Task) -> Refined:
    """The tiny task with one refinement round of (at most) 10 cells; refine_partition is wrapped to keep
    the round it refined (for ``refinement.scores``) and the plan it made."""
    from dkl2prism import refinement as refine

    seen: list[Any] = []
    plans: list[Any] = []
    original = refine.refine_partition

    def spy(round_: Any, count: int, threshold: float = 0.95, **kw: Any) -> Any:
        seen.append(round_)
        plan = original(round_, count, threshold=threshold, **kw)
        plans.append(plan)
        return plan

    out = tmp_path_factory.mktemp("refined") / "run"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(refine, "refine_partition", spy)  # the runner imports it from the module at call time
        result = dkl2prism.run_task(task.with_refinement(1, 10), out, Reporter(quiet=True), plots=False)
    return Refined(out, result.summary, result.tables, seen, plans)


def region_boxes(task: Task) -> dict[int, list[tuple[np.ndarray, np.ndarray]]]:
    return {r: [(np.asarray(b.lower), np.asarray(b.upper)) for b in task.regions[name]]
            for r, name in enumerate(task.regions)}


def assert_region_respecting(P: Partition, task: Task) -> None:
    """Each cell lies inside a box of the region it is labelled with, and meets no region's interior
    otherwise (a cell straddling a region boundary would make the labels, hence the guarantee, wrong)."""
    assert P.propositions == tuple(task.regions)
    boxes = region_boxes(task)
    for r, bs in boxes.items():
        for lo, hi in bs:
            inside = np.all((P.lower >= lo) & (P.upper <= hi), axis=1)
            overlap = np.all((P.lower < hi) & (P.upper > lo), axis=1)  # interiors intersect
            assert np.all(P.label[inside] == r), f"cells inside region {r} not labelled {r}"
            assert np.all(inside[overlap]), f"a cell straddles a boundary of region {r}"
        labelled = np.flatnonzero(P.label == r)
        in_some = np.zeros(P.n_cells, dtype=bool)
        for lo, hi in bs:
            in_some |= np.all((P.lower >= lo) & (P.upper <= hi), axis=1)
        assert np.all(in_some[labelled]), f"a cell labelled {r} is not inside region {r}"


def assert_tiles_x(P: Partition) -> None:
    X = P.state_space
    assert np.all(P.lower < P.upper)
    assert np.all(P.lower >= X.lower) and np.all(P.upper <= X.upper)
    assert np.isclose(P.volumes.sum(), X.volume, rtol=1e-12)


def assert_locates(P: Partition, n: int, seed: int) -> None:
    """Point location at n random points (plus the corners and edges of X): the cell found contains the point."""
    rng = np.random.default_rng(seed)
    X = P.state_space
    x = rng.uniform(X.lower, X.upper, size=(n, P.dim))
    # points on cell faces (including the top edge of X), where a floor-based lookup is most fragile
    faces = np.concatenate([P.lower, P.upper, 0.5 * (P.lower + P.upper)])
    x = np.concatenate([x, faces, X.lower[None], X.upper[None]])
    cells = P.locate(x)
    assert cells.shape == (x.shape[0],) and cells.dtype.kind == "i"
    assert np.all((cells >= 0) & (cells < P.n_cells))
    assert np.all((P.lower[cells] <= x) & (x <= P.upper[cells]))


# ---------------------------------------------------------------------------------------------------
# 1. End-to-end smoke


def test_run_writes_summary_with_all_fields(tiny_run: Path) -> None:
    top = json.loads((tiny_run / "summary.json").read_text())
    assert top["schema_version"] == 2 and top["task_file"] == "task.toml" and (tiny_run / top["task_file"]).is_file()
    (s,) = top["rounds"]
    assert s["index"] == 0 and set(s) == set(ROUND_FIELDS)
    cal = top["calibration"]  # numbers, not prose
    assert isinstance(cal["calibrated"], bool) and isinstance(cal["ok"], bool)
    assert 0.0 <= cal["holdout_coverage_min"] <= 1.0 and cal["coverage_required"] == 0.93
    assert np.asarray(cal["holdout_coverage"]).shape == (4, 2)
    for k in ("states", "actions", "transitions", "product_states", "q_yes", "q_no", "q_maybe", "cells"):
        assert k in s, k
    assert s["cells"] == 64 and s["actions"] == 4
    assert 0 < s["states"] <= s["imdp_states"] and s["transitions"] > 0 and s["product_states"] > 0
    for q in ("q_yes", "q_no", "q_maybe"):
        assert 0.0 <= s[q] <= 1.0
    assert abs(s["q_yes"] + s["q_no"] + s["q_maybe"] - 1.0) < 1e-9
    assert 0.0 <= s["q_maybe_no_guarantee"] <= s["q_maybe"]
    for k in ROUND_TIMINGS:
        assert isinstance(s["timings_s"][k], (int, float)) and s["timings_s"][k] >= 0.0, k
    assert s["timings_s"]["relaxation"] == 0.0  # plain GP: no network to relax
    assert top["timings_s"]["total"] >= top["timings_s"]["learn"] >= 0.0
    assert top["model"] == "gp" and top["task"] == "tiny" and top["seed"] == 0
    assert top["network"] is None  # plain GP
    assert top["final"] == {"round": 0, **{k: s[k] for k in ("cells", "states", "q_yes", "q_no", "q_maybe")}}
    syn = s["synthesis"]  # issue 12: the engine's record, per round
    assert set(syn) >= {"method", "certified", "optimality_gap_max", "optimality_gap_mean", "strategy_iterations",
                        "storm_precision"}
    assert syn["certified"] is True and "strategy improvement" in syn["method"]
    assert 0.0 <= syn["optimality_gap_mean"] <= syn["optimality_gap_max"] <= 1.0
    assert syn["storm_precision"] == 1e-3 and syn["strategy_iterations"] >= 1
    # what Storm was handed: the product's states, its (pruned) transitions and the threshold
    assert syn["storm_model"]["states"] == s["product_states"]
    assert syn["storm_model"]["pruned_below"] == SynthesisConfig().storm_prune
    assert 0 < syn["storm_model"]["transitions"] and syn["storm_model"]["entries_pruned"] >= 0


def test_run_writes_imdp_files_and_plots(tiny_run: Path) -> None:
    from dkl2prism.imdp.drn import read_drn

    for name in ("imdp.drn", "imdp.tra", "imdp.sta", "imdp.lab", "controller.npz", "manifest.json"):
        assert (tiny_run / name).is_file() and (tiny_run / name).stat().st_size > 0, name
    top = json.loads((tiny_run / "summary.json").read_text())
    (s,) = top["rounds"]
    imdp = read_drn(tiny_run / "imdp.drn")
    assert imdp.n_states == s["imdp_states"] and imdp.n_transitions == s["transitions"]
    assert imdp.n_cells == 64
    for name in ("p_lower.png", "q_map.png"):
        assert (tiny_run / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    assert sorted(top["plots"]) == ["p_lower.png", "q_map.png"]


# ---------------------------------------------------------------------------------------------------
# 2. Python API: Run, Controller, point location


def test_loaded_run_matches_its_files(run: Any, tiny_run: Path) -> None:
    assert run.directory == tiny_run
    assert run.summary == json.loads((tiny_run / "summary.json").read_text())
    t = run.tables
    n, q = t.partition.n_cells, t.dfa_delta.shape[0]
    assert t.strategy.shape == (n, q) and t.p_lo.shape == (n, q)
    ok = ~np.isnan(t.p_lo)
    assert np.all(np.isnan(t.p_hi[~ok]))
    assert np.all((0 <= t.p_lo[ok]) & (t.p_lo[ok] <= t.p_hi[ok]) & (t.p_hi[ok] <= 1))
    assert np.all(t.strategy[ok & ~(t.dfa_accepting | t.dfa_rejecting)[None, :]] >= 0)
    assert run.task.name == "tiny" and run.task is run.task  # read once


def test_cell_letters_follow_the_regions(run: Any, task: Task) -> None:
    """By hand: a cell's letter has the bit of a inside region a, of b inside b, none elsewhere."""
    from dkl2prism.synthesis.stage import make_dfa

    dfa = make_dfa(task)
    bit = {p: 1 << dfa.propositions.index(p) for p in ("a", "b")}
    t = run.tables
    P = t.partition
    want = np.zeros(P.n_cells, dtype=np.int64)
    for name in ("a", "b"):
        for box in task.regions[name]:
            want[np.all((P.lower >= box.lower) & (P.upper <= box.upper), axis=1)] |= bit[name]
    assert np.array_equal(t.cell_letter, want)
    assert int((want == bit["a"]).sum()) == 4 and int((want == bit["b"]).sum()) == 4
    assert np.array_equal(t.dfa_delta, np.asarray(dfa.delta)) and t.dfa_initial == int(dfa.initial)


def test_controller_tracks_the_dfa(run: Any) -> None:
    t = run.tables
    P = t.partition
    ctrl = run.controller()
    assert ctrl.action_names == run.tables.action_names and len(ctrl.action_names) == 4

    # neither region: the DFA reads ∅ and stays live; a defined action comes back
    ctrl.reset(IN_NEITHER)
    assert ctrl.dfa_state == t.dfa_initial
    a = ctrl.act(IN_NEITHER)
    c = int(P.locate(IN_NEITHER[None])[0])
    s = int(t.dfa_delta[t.dfa_initial, t.cell_letter[c]])
    assert t.cell_letter[c] == 0 and ctrl.dfa_state == s and not ctrl.done
    assert isinstance(a, int) and 0 <= a < len(ctrl.action_names) and a == t.strategy[c, s]

    # then into a: G(!b) & F(a) is satisfied, the run is over
    ca = int(P.locate(IN_A[None])[0])
    sa = int(t.dfa_delta[s, t.cell_letter[ca]])
    assert ctrl.act(IN_A) == NO_ACTION
    assert ctrl.dfa_state == sa and ctrl.accepted and ctrl.done and not ctrl.rejected
    assert ctrl.act(IN_NEITHER) == NO_ACTION and ctrl.accepted  # ∅ keeps G(!b) & F(a)'s accepting state

    # starting in b: rejected at once
    ctrl.reset(IN_B)
    cb = int(P.locate(IN_B[None])[0])
    assert ctrl.act(IN_B) == NO_ACTION
    assert ctrl.dfa_state == int(t.dfa_delta[t.dfa_initial, t.cell_letter[cb]])
    assert ctrl.rejected and ctrl.done and not ctrl.accepted

    # a fresh reset forgets the previous run
    ctrl.reset(IN_NEITHER)
    assert ctrl.dfa_state == t.dfa_initial and not ctrl.done


def test_bounds_are_the_cells_initial_product_state_entry(run: Any) -> None:
    t = run.tables
    P = t.partition
    for x in (IN_A, IN_B, IN_NEITHER, np.array([0.7, -1.3])):
        lo, hi = run.bound(x)
        assert isinstance(lo, float) and isinstance(hi, float)
        assert 0.0 <= lo <= hi <= 1.0
        c = int(P.locate(x[None])[0])
        s = int(t.dfa_delta[t.dfa_initial, t.cell_letter[c]])
        assert (lo, hi) == (float(t.p_lo[c, s]), float(t.p_hi[c, s]))
    assert run.bound(IN_A) == (1.0, 1.0)  # accepted on entry
    assert run.bound(IN_B) == (0.0, 0.0)  # rejected on entry
    # batch form agrees with the cell table
    rng = np.random.default_rng(3)
    xs = rng.uniform(P.state_space.lower, P.state_space.upper, size=(500, 2))
    lo, hi = run.bounds(xs)
    c_lo, c_hi = t.cell_bounds()
    cells = P.locate(xs)
    assert np.array_equal(lo, c_lo[cells]) and np.array_equal(hi, c_hi[cells])


def test_points_outside_x_and_act_before_reset_raise(run: Any) -> None:
    outside = np.array([2.5, 0.0])
    with pytest.raises(Dkl2PrismError, match="outside X"):
        run.bound(outside)
    with pytest.raises(Dkl2PrismError, match="outside X"):
        run.bounds(np.array([[0.0, 0.0], [0.0, -2.0000001]]))
    ctrl = run.controller()
    with pytest.raises(Dkl2PrismError, match="reset"):
        ctrl.act(IN_NEITHER)
    with pytest.raises(Dkl2PrismError, match="outside X"):
        ctrl.reset(outside)
    ctrl.reset(IN_NEITHER)
    with pytest.raises(Dkl2PrismError, match="outside X"):
        ctrl.act(outside)
    with pytest.raises(Dkl2PrismError, match="coordinates"):
        run.bound(np.zeros(3))
    with pytest.raises(Dkl2PrismError, match="for one point use bound"):
        run.bounds(IN_A)
    with pytest.raises(Dkl2PrismError, match="for many use bounds"):
        run.bound(np.zeros((2, 2)))


def test_act_batch_agrees_with_repeated_act(run: Any) -> None:
    rng = np.random.default_rng(7)
    P = run.tables.partition
    n_runs, steps = 40, 8
    # points biased towards the regions so that runs accept and reject along the way
    xs = rng.uniform(P.state_space.lower, P.state_space.upper, size=(steps, n_runs, 2))
    xs[rng.random((steps, n_runs)) < 0.1] = IN_A
    xs[rng.random((steps, n_runs)) < 0.1] = IN_B
    batch = run.controller()
    states = np.full(n_runs, run.tables.dfa_initial)
    singles = [run.controller() for _ in range(n_runs)]
    for c, x in zip(singles, xs[0]):
        c.reset(x)
    for k in range(steps):
        actions, states = batch.act_batch(xs[k], states)
        one_by_one = np.array([c.act(x) for c, x in zip(singles, xs[k])])
        assert np.array_equal(actions, one_by_one), f"step {k}"
        assert np.array_equal(states, [c.dfa_state for c in singles]), f"step {k}"
    assert np.any(actions == NO_ACTION) and np.any(actions >= 0)


def test_point_location_on_the_grid(run: Any) -> None:
    P = run.tables.partition
    assert P.n_cells == 64
    assert_tiles_x(P)
    assert_locates(P, 100_000, seed=11)
    # on the grid, the cell is the C-order grid index of floor((x - lower) / step) (top edge clamped)
    rng = np.random.default_rng(12)
    x = rng.uniform(P.state_space.lower, P.state_space.upper, size=(100_000, 2))
    k = np.minimum(np.floor((x - P.state_space.lower) / P.grid_step).astype(np.int64), P.grid_shape - 1)
    assert np.array_equal(P.locate(x), np.ravel_multi_index(tuple(k.T), tuple(P.grid_shape)))


def test_an_accepted_run_stays_accepted(run: Any) -> None:
    """dfa.py: 'a run succeeds once it visits an accepting state', and the product merges accepted pairs
    into the success sink (p̌ = p̂ = 1). For G(!b) & F(a) the accepting DFA state is not absorbing (b
    still leads to the rejecting sink), so the controller must stop reading labels once accepted."""
    t = run.tables
    assert not np.all(t.dfa_delta[t.dfa_accepting] == np.flatnonzero(t.dfa_accepting)[:, None])  # not absorbing
    ctrl = run.controller()
    ctrl.reset(IN_A)
    assert ctrl.act(IN_A) == NO_ACTION and ctrl.accepted
    assert ctrl.act(IN_B) == NO_ACTION
    assert ctrl.accepted and not ctrl.rejected


# ---------------------------------------------------------------------------------------------------
# 3. Refinement


def test_refinement_round_summary(refined: Refined) -> None:
    top = refined.summary
    s, r = top["rounds"]
    assert (s["index"], r["index"]) == (0, 1)
    assert set(r) == set(s) == set(ROUND_FIELDS)
    assert set(ROUND_TIMINGS) <= set(r["timings_s"])
    assert all(v >= 0 for v in r["timings_s"].values())
    (plan,) = refined.plans
    n_split = len(plan.split_cells)
    assert 0 < n_split <= 10
    assert r["cells"] == 64 + n_split == refined.tables.partition.n_cells
    assert abs(r["q_yes"] + r["q_no"] + r["q_maybe"] - 1.0) < 1e-9
    assert top["final"] == {"round": 1, **{k: r[k] for k in ("cells", "states", "q_yes", "q_no", "q_maybe")}}
    assert s["cells"] == 64
    # Q^? may grow in principle (the strategy changes with the abstraction; p̂ is the fixed strategy's);
    # only record it here, the assertions above and below are the structural/soundness ones.
    print(f"Q^? initial {s['q_maybe']:.6f} → refined {r['q_maybe']:.6f}")


def test_refinement_splits_only_undecided_cells(refined: Refined, task: Task) -> None:
    from dkl2prism.refinement import scores

    (round0,) = refined.rounds_seen
    (plan,) = refined.plans
    thr = task.synthesis.threshold
    beta = scores(round0, thr)
    p_lo, p_hi = round0.tables.cell_bounds()
    decided = (p_lo >= thr) | (p_hi < thr)
    assert beta.shape == (64,) and np.all(np.isfinite(beta)) and np.all(beta >= 0)
    assert np.all(beta[decided] == 0.0)
    assert np.any(beta[~decided] > 0)
    assert np.all(~decided[plan.split_cells])
    # the 10 best scores were split (ties broken by index)
    best = np.sort(np.argsort(-beta, kind="stable")[:len(plan.split_cells)])
    assert np.array_equal(np.sort(plan.split_cells), best)


def test_refined_partition_respects_regions_and_tiles_x(refined: Refined, task: Task) -> None:
    (round0,) = refined.rounds_seen
    (plan,) = refined.plans
    P0 = round0.partition
    P = refined.tables.partition
    assert_region_respecting(P, task)
    assert_tiles_x(P)
    # kept cells first, unchanged; each child inside its parent with the parent's label
    kept = plan.n_kept
    assert kept == 64 - len(plan.split_cells)
    keep_idx = np.setdiff1d(np.arange(64), plan.split_cells)
    assert np.array_equal(P.lower[:kept], P0.lower[keep_idx]) and np.array_equal(P.label[:kept], P0.label[keep_idx])
    par = plan.parent
    assert np.all(P.lower >= P0.lower[par]) and np.all(P.upper <= P0.upper[par])
    assert np.array_equal(P.label, P0.label[par])
    vol_children = np.zeros(64)
    np.add.at(vol_children, par, P.volumes)
    assert np.allclose(vol_children, P0.volumes, rtol=1e-12)


def test_refined_tables_are_consistent(refined: Refined) -> None:
    t = refined.tables
    ok = ~np.isnan(t.p_lo)
    assert np.array_equal(ok, ~np.isnan(t.p_hi))
    assert np.all((0 <= t.p_lo[ok]) & (t.p_lo[ok] <= t.p_hi[ok]) & (t.p_hi[ok] <= 1))
    lo, hi = t.cell_bounds()
    assert not np.any(np.isnan(lo)) and not np.any(np.isnan(hi))  # every cell's initial product state is built
    loaded = dkl2prism.load_run(refined.out)
    assert np.array_equal(loaded.tables.partition.lower, t.partition.lower)
    assert np.array_equal(loaded.tables.strategy, t.strategy)


def test_point_location_on_the_refined_partition(refined: Refined) -> None:
    P = refined.tables.partition
    assert P.n_cells > 64
    assert_locates(P, 100_000, seed=21)


# ---------------------------------------------------------------------------------------------------
# 4. Validation


@pytest.fixture(scope="module")
def validation(tiny_run: Path) -> dict[str, Any]:
    from dkl2prism.validate import validate_run

    return validate_run(tiny_run, cells=12, runs=50, horizon=60, seed=0, rep=Reporter(quiet=True))


def test_validate_run_writes_a_consistent_report(validation: dict[str, Any], tiny_run: Path) -> None:
    on_disk = json.loads((tiny_run / "validation.json").read_text())
    assert on_disk == json.loads(json.dumps(validation))
    for k in ("cells", "runs", "violations_low", "violations_high", "rows"):
        assert k in on_disk, k
    assert on_disk["runs"] == 50 and 0 < on_disk["cells"] <= 12 and len(on_disk["rows"]) == on_disk["cells"]
    rows = on_disk["rows"]
    assert len({r["cell"] for r in rows}) == len(rows)  # sampled without replacement
    for r in rows:
        assert 0.0 <= r["empirical"] <= 1.0
        assert abs(r["empirical"] * 50 - round(r["empirical"] * 50)) < 1e-9  # k successes out of 50
        assert 0.0 <= r["wilson_lo"] <= r["empirical"] <= r["wilson_hi"] <= 1.0
        assert 0.0 <= r["p_lo"] <= r["p_hi"] <= 1.0
        assert r["class"] in ("yes", "no", "maybe")
        assert r["violation_low"] == (r["wilson_hi"] < r["p_lo"])
        assert r["violation_high"] == (r["wilson_lo"] > r["p_hi"])
        assert np.all(np.asarray(r["box_lower"]) < np.asarray(r["box_upper"]))
    assert on_disk["violations_low"] == sum(r["violation_low"] for r in rows)
    assert on_disk["violations_high"] == sum(r["violation_high"] for r in rows)
    # a run cut at the horizon only lowers the empirical rate, so a rate confidently above p̂ would be a real
    # soundness failure of the bounds (fixed seed: this is deterministic)
    assert on_disk["violations_high"] == 0
    assert (tiny_run / "validation.png").is_file()


def test_validate_samples_the_requested_number_of_cells(validation: dict[str, Any], run: Any) -> None:
    t = run.tables
    s0 = t.initial_dfa_state(np.arange(t.partition.n_cells))
    live = int((~(t.dfa_accepting[s0] | t.dfa_rejecting[s0])).sum())
    assert live >= 12
    assert validation["cells"] == 12


def test_validate_uses_the_task_the_run_was_made_with(tmp_path: Path) -> None:
    from dkl2prism.validate import validate_run

    spec = tmp_path / "mine.toml"
    spec.write_text(TINY.read_text())
    out = tmp_path / "run"
    dkl2prism.run_task(load_task(spec), out, Reporter(quiet=True), plots=False)
    spec.write_text("this is no longer a task file [[\n")  # the user goes on editing their file
    report = validate_run(out, cells=3, runs=5, horizon=20, seed=0, rep=Reporter(quiet=True))
    assert report["cells"] > 0


def test_wilson_interval_hand_values() -> None:
    from scipy.stats import norm

    from dkl2prism.validate import wilson_interval

    z2 = norm.ppf(1 - 0.01 / 2) ** 2
    lo, hi = wilson_interval(np.array([0, 5, 10]), 10, alpha=0.01)
    assert np.all((0 <= lo) & (lo <= hi) & (hi <= 1))
    assert np.all((lo <= np.array([0.0, 0.5, 1.0])) & (np.array([0.0, 0.5, 1.0]) <= hi))
    # 0 of n: [0, z²/(n + z²)];  n of n: [n/(n + z²), 1];  n/2 of n: symmetric about 1/2
    assert lo[0] == 0.0 and hi[0] == pytest.approx(z2 / (10 + z2), rel=1e-12)
    assert hi[2] == 1.0 and lo[2] == pytest.approx(10 / (10 + z2), rel=1e-12)
    assert lo[1] + hi[1] == pytest.approx(1.0, abs=1e-12) and lo[1] < 0.5 < hi[1]
    # 5 of 10 at 99 %: centre 1/2, half-width z·sqrt(1/40 + z²/400)/(1 + z²/10)
    half = np.sqrt(z2) * np.sqrt(0.25 / 10 + z2 / 400) / (1 + z2 / 10)
    assert hi[1] - 0.5 == pytest.approx(half, rel=1e-12)
    # more runs, narrower interval; lower confidence, narrower interval
    lo100, hi100 = wilson_interval(np.array([50]), 100, alpha=0.01)
    assert hi100[0] - lo100[0] < hi[1] - lo[1]
    lo90, hi90 = wilson_interval(np.array([5]), 10, alpha=0.1)
    assert hi90[0] - lo90[0] < hi[1] - lo[1]


@pytest.fixture(scope="module")
def data_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    out = tmp_path_factory.mktemp("data") / "run"
    dkl2prism.run_task(load_task(TINY_DATA), out, Reporter(quiet=True), plots=False)
    yield out


def test_cli_validate_needs_a_simulator(data_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from dkl2prism.cli import main

    rc = main(["validate", str(data_run), "--cells", "4", "--runs", "5"])
    out, err = capsys.readouterr()
    assert rc != 0
    assert "validation needs a simulator" in err
    assert "Traceback" not in err + out
    assert not (data_run / "validation.json").exists()


def test_validate_run_needs_a_simulator(data_run: Path) -> None:
    from dkl2prism.validate import validate_run

    with pytest.raises(Dkl2PrismError, match="validation needs a simulator"):
        validate_run(data_run, cells=4, runs=5, horizon=10, seed=0, rep=Reporter(quiet=True))


def test_the_readme_api_loop_runs_and_run_task_takes_a_str(tiny_run: Path, task: Task) -> None:
    """README "Python API": run_task accepts a str (here: resuming the finished tiny run, every stage
    cached), and the control loop stops at NO_ACTION (exported at the package level)."""
    run = dkl2prism.run_task(task, str(tiny_run), Reporter(quiet=True), plots=False)
    assert dkl2prism.NO_ACTION == NO_ACTION
    ctrl = run.controller()
    x = IN_NEITHER.copy()
    ctrl.reset(x)
    rng = np.random.default_rng(0)
    steps = 0
    while not ctrl.done and steps < 200:
        a = ctrl.act(x)
        if a == dkl2prism.NO_ACTION:
            break
        x = np.clip(task.system.step(x[None], a, rng)[0], task.system.state_space.lower,
                    task.system.state_space.upper)
        steps += 1
    assert steps > 0


def test_the_manifest_lists_every_rounds_stage_results(refined: Refined) -> None:
    """A refined run uses each stage once per round: manifest.json lists the cached results of both rounds
    (the plain GP has no relaxation stage), and every file it names exists."""
    manifest = json.loads((refined.out / "manifest.json").read_text())
    names = [s["name"] for s in manifest["stages"]]
    for stage in ("posterior_bounds", "transitions", "synthesis"):
        assert names.count(stage) == 2, names
    assert names.count("learn") == 1 and "relaxation" not in names
    assert all((refined.out / f).is_file() for s in manifest["stages"] for f in s["files"])


def test_the_run_keeps_the_task_that_was_run(refined: Refined, tiny_run: Path, task: Task) -> None:
    """task.toml of a run is the task it ran: the file as given when nothing was overridden (comments kept),
    the overridden task (here refine.rounds = 1, refine.count = 10) written out otherwise."""
    from dkl2prism.config import load_task

    assert (tiny_run / "task.toml").read_text() == TINY.read_text()
    kept = load_task(refined.out / "task.toml")
    assert (kept.refine.rounds, kept.refine.count) == (1, 10)
    assert kept == task.with_refinement(1, 10)
    assert dkl2prism.load_run(refined.out).task == kept
