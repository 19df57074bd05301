"""The IMDP abstraction builder (abstraction/builder.py): every row brackets the true transition masses,
truncation is sound, rebuilding after a split, and the transition budget (a clear error instead of
exhausting memory; chunked joins change no row)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from scipy import stats

from dkl2prism.abstraction import (
    LUMP_EPSILON,
    OUTSIDE,
    TRUNCATED,
    assemble_imdp,
    build_abstraction,
    build_rows,
    builder,
    rebuild_after_split,
    rows_of_imdp,
)

# the repair of one row's lower bounds, private to the builder: tested alone on purpose (no public call does only that)
from dkl2prism.abstraction.builder import _make_room
from dkl2prism.bounds import PosteriorBounds
from dkl2prism.bounds.transitions import TINY
from dkl2prism.errors import DataError, ImdpError
from dkl2prism.imdp import IMDP, SINK_ACTION
from dkl2prism.imdp.rounding import room_below_one
from dkl2prism.partition import Partition, grid_partition
from dkl2prism.systems import Box
from tests.bounds.test_transitions import ref_mass as mass_1d  # one float reference of the Gaussian interval mass

Boxes = PosteriorBounds  # arrays (n_actions, n_cells, n)


def imdp_of(partition: Partition, boxes: Boxes, noise: np.ndarray, names: list[str], **kw: Any) -> IMDP:
    """The IMDP of build_abstraction."""
    return build_abstraction(partition, boxes, noise, names, **kw).imdp


def true_masses(partition: Partition, m: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For K sampled (m, s) (each (K, n)): the mass of every cell (K, N) and of leaving X (K,)."""
    p = np.ones((m.shape[0], partition.n_cells))
    o = np.zeros(m.shape[0])
    X = partition.state_space
    for d in range(partition.dim):
        p *= mass_1d(partition.lower[None, :, d], partition.upper[None, :, d], m[:, d, None], s[:, d, None])
        al, be = (X.lower[d] - m[:, d]) / s[:, d], (X.upper[d] - m[:, d]) / s[:, d]
        with np.errstate(divide="ignore"):
            o += np.log1p(-(stats.norm.cdf(al) + stats.norm.sf(be)))
    return p, -np.expm1(o)


def made_up_boxes(
    partition: Partition, n_actions: int, rng: np.random.Generator, var_scale: float = 1e-3
) -> Boxes:
    """Mean boxes around a smooth made-up map of the cell centres, random widths; random variance boxes."""
    c = partition.centers
    n = partition.dim
    mean_lo = np.empty((n_actions, partition.n_cells, n))
    for a in range(n_actions):
        shift = 0.3 * np.cos(np.arange(n) + a)
        f = c + shift + 0.1 * np.sin(c[:, ::-1] * (a + 1))
        mean_lo[a] = f - rng.uniform(0, 0.08, f.shape)
    mean_hi = mean_lo + rng.uniform(0, 0.15, mean_lo.shape)
    mean_hi[:, ::7] = mean_lo[:, ::7]  # some point boxes
    var_lo = var_scale * rng.uniform(0.0, 2.0, mean_lo.shape)
    var_hi = var_lo * rng.uniform(1.0, 4.0, mean_lo.shape) + var_scale * rng.uniform(0, 1, mean_lo.shape)
    return PosteriorBounds(mean_lo, mean_hi, var_lo, var_hi)


def sample_row_boxes(
    boxes: Boxes, a: int, q: int, noise: np.ndarray, K: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    mean_lo, mean_hi, var_lo, var_hi = (t[a, q] for t in boxes.to_arrays().values())
    n = mean_lo.shape[0]
    u = rng.uniform(size=(K, n))
    w = rng.uniform(size=(K, n))
    corners = np.array([[0, 0], [0, 1], [1, 0], [1, 1]], dtype=float)
    u[:4], w[:4] = corners[:, :1], corners[:, 1:]  # the corners in every dimension
    m = mean_lo + u * (mean_hi - mean_lo)
    s = np.sqrt(var_lo + w * (var_hi - var_lo) + noise)
    return m, s


def assert_rows_sound(
    imdp: IMDP,
    partition: Partition,
    boxes: Boxes,
    noise: np.ndarray,
    K: int,
    rng: np.random.Generator,
) -> dict[str, int]:
    """Every sampled true distribution lies in its row (kept cells, outside) or maps into it (the lump)."""
    N = partition.n_cells
    A = boxes.shape[0]
    stats_ = {"rows": 0, "lumps": 0, "dropped_cells": 0}
    for q in range(N):
        for a in range(A):
            r = q * A + a
            e0, e1 = imdp.row_ptr[r], imdp.row_ptr[r + 1]
            col, lo, hi = imdp.col[e0:e1], imdp.lo[e0:e1], imdp.hi[e0:e1]
            assert imdp.row_action[r] == a
            m, s = sample_row_boxes(boxes, a, q, noise, K, rng)
            p, p_out = true_masses(partition, m, s)
            np.testing.assert_allclose(p.sum(axis=1) + p_out, 1.0, atol=1e-12)
            kept = col < N
            pk = p[:, col[kept]]
            # no raised lower bound anywhere: every stored lower bound is ≥ TINY and below the truth
            assert np.all(lo[kept] >= TINY)
            assert np.all(pk >= lo[kept]), f"row {r}: a true mass below its lower bound"
            assert np.all(pk <= hi[kept]), f"row {r}: a true mass above its upper bound"
            has_out = bool(np.any(col == N))
            dropped_cells = np.setdiff1d(np.arange(N), col[kept])
            p_drop = p[:, dropped_cells].sum(axis=1)
            if has_out:
                io = int(np.flatnonzero(col == N)[0])
                assert lo[io] >= TINY and np.all(p_out >= lo[io]) and np.all(p_out <= hi[io])
                out_slack = (p_out - lo[io]).clip(min=0)
            else:  # the outside entry's lower bound was below TINY: its mass is in the lump
                stats_["moved_outside"] = stats_.get("moved_outside", 0) + 1
                p_drop = p_drop + p_out
                out_slack = np.zeros_like(p_out)
            if col[-1] == N + 1:
                stats_["lumps"] += 1
                delta, lump_hi = lo[-1], hi[-1]
                assert 0 < delta <= LUMP_EPSILON and lump_hi >= LUMP_EPSILON
                # (a lump of upper bound 1 holds any mass; the float sum of the sampled masses may read 1 + 1e-16)
                assert np.all((p_drop <= lump_hi) | (lump_hi >= 1.0)), \
                    f"row {r}: dropped mass above the lump's upper bound"
                # the mapping of docs/soundness.md §2: a shortfall below δ is taken from the kept successors' slack
                slack = (pk - lo[kept]).clip(min=0).sum(axis=1) + out_slack
                assert np.all(slack >= np.maximum(delta - p_drop, 0))
            else:
                assert dropped_cells.size == 0  # no lump: nothing may be dropped
            stats_["rows"] += 1
            stats_["dropped_cells"] += int(dropped_cells.size)
    return stats_


def assert_structure(imdp: IMDP, partition: Partition, A: int) -> None:
    N = partition.n_cells
    assert imdp.n_states == N + 2 and imdp.n_cells == N
    assert imdp.special_states == {OUTSIDE: N, TRUNCATED: N + 1}
    assert np.all(imdp.lo > 0), "Storm refuses zero lower bounds"
    assert np.all(np.diff(imdp.row_group)[:N] == A)
    for s in (N, N + 1):  # absorbing special states
        r = imdp.row_group[s]
        assert imdp.row_group[s + 1] == r + 1 and imdp.row_action[r] == SINK_ACTION
        e = imdp.row_ptr[r]
        assert imdp.row_ptr[r + 1] == e + 1 and imdp.col[e] == s and imdp.lo[e] == imdp.hi[e] == 1.0
    for p, states in zip(imdp.propositions, imdp.labels):
        idx = partition.propositions.index(p)
        np.testing.assert_array_equal(states, np.flatnonzero(partition.label == idx))
    np.testing.assert_array_equal(imdp.cell_lower, partition.lower)
    imdp.validate()  # every row admits a distribution


@pytest.fixture
def small_grid() -> Partition:
    X = Box(np.array([0.0, 0.0]), np.array([1.0, 2.0]))
    regions: dict[str, tuple[Box, ...]] = {
        "goal": (Box(np.array([0.5, 1.0]), np.array([1.0, 2.0])),),
        "bad": (Box(np.array([0.0, 0.0]), np.array([0.25, 0.5])),),
    }
    return grid_partition(X, np.array([0.25, 0.25]), regions)


def test_small_grid_rows_contain_the_truth(small_grid: Partition) -> None:
    rng = np.random.default_rng(10)
    boxes = made_up_boxes(small_grid, 3, rng)
    noise = np.array([1e-3, 2e-3])
    ab = build_abstraction(small_grid, boxes, noise, ["a0", "a1", "a2"])
    assert_structure(ab.imdp, small_grid, 3)
    st = assert_rows_sound(ab.imdp, small_grid, boxes, noise, 40, rng)
    assert st["rows"] == 3 * small_grid.n_cells and st["lumps"] > 0
    rep = ab.report
    assert rep.n_transitions == ab.rows.n_transitions == ab.imdp.n_transitions - 2
    assert rep.n_rows == 3 * small_grid.n_cells and rep.seconds > 0
    assert rep.max_lump_upper < 1e-6  # the per-step truncation cost stays small


def test_high_truncation_lumps_soundly(small_grid: Partition) -> None:
    rng = np.random.default_rng(11)
    boxes = made_up_boxes(small_grid, 2, rng, var_scale=1e-2)
    noise = np.array([1e-2, 1e-2])
    imdp = imdp_of(small_grid, boxes, noise, ["a", "b"], truncation=1e-3)
    assert_structure(imdp, small_grid, 2)
    st = assert_rows_sound(imdp, small_grid, boxes, noise, 40, rng)
    assert st["dropped_cells"] > 100  # many successors really were dropped into the lump


def test_reach_box_smaller_than_X_bounds_unlisted_cells() -> None:
    X = Box(np.array([0.0, 0.0]), np.array([4.0, 4.0]))
    part = grid_partition(X, np.array([0.25, 0.25]), {})
    rng = np.random.default_rng(12)
    boxes = made_up_boxes(part, 2, rng, var_scale=2e-4)
    noise = np.array([1e-4, 1e-4])
    ab = build_abstraction(part, boxes, noise, ["a", "b"])
    assert_structure(ab.imdp, part, 2)
    assert ab.rows.n_candidates < 0.3 * part.n_cells * 2 * part.n_cells  # sparse enumeration
    st = assert_rows_sound(ab.imdp, part, boxes, noise, 12, rng)
    assert st["dropped_cells"] > 0.8 * st["rows"] * (part.n_cells - 30)


def test_rows_without_lump_when_nothing_is_dropped() -> None:
    X = Box(np.array([0.0, 0.0]), np.array([1.0, 1.0]))
    part = grid_partition(X, np.array([0.5, 0.5]), {})
    rng = np.random.default_rng(13)
    boxes = made_up_boxes(part, 2, rng, var_scale=0.1)
    noise = np.array([0.1, 0.1])
    imdp = imdp_of(part, boxes, noise, ["a", "b"], truncation=0.0)
    assert_structure(imdp, part, 2)
    assert not np.any(imdp.col[: imdp.row_ptr[part.n_cells * 2]] == part.n_cells + 1)  # no lump entries
    st = assert_rows_sound(imdp, part, boxes, noise, 60, rng)
    assert st["lumps"] == 0


def test_refined_partition_and_rebuild(small_grid: Partition) -> None:
    rng = np.random.default_rng(14)
    A = 2
    boxes = made_up_boxes(small_grid, A, rng)
    noise = np.array([1e-3, 1e-3])
    old = build_rows(small_grid, None, boxes, noise)
    split_cells = np.array([5, 6, 17])
    refined, parent = small_grid.split(split_cells, np.array([0, 1, 0]))
    refined2, parent2 = refined.split(np.array([refined.n_cells - 1, 0]), np.array([1, 0]))  # quarters too
    # the new partition's boxes: children inherit (a superset of) the parent's box
    boxes1 = boxes.take(parent)
    new = rebuild_after_split(old, refined, parent, boxes1, noise)
    fresh = build_rows(refined, None, boxes1, noise)
    imdp = assemble_imdp(refined, new, ["a", "b"])
    assert_structure(imdp, refined, A)
    assert_rows_sound(imdp, refined, boxes1, noise, 20, rng)
    assert_rows_sound(assemble_imdp(refined, fresh, ["a", "b"]), refined, boxes1, noise, 10, rng)
    # reused rows equal the fresh ones wherever no successor changed (the lump may differ: it is a bound)
    same = 0
    for r in range(new.n_rows):
        a0, a1 = new.row_ptr[r], new.row_ptr[r + 1]
        b0, b1 = fresh.row_ptr[r], fresh.row_ptr[r + 1]
        if np.array_equal(new.col[a0:a1], fresh.col[b0:b1]):
            k = new.col[a0:a1] <= refined.n_cells
            np.testing.assert_array_equal(new.lo[a0:a1][k], fresh.lo[b0:b1][k])
            np.testing.assert_array_equal(new.hi[a0:a1][k], fresh.hi[b0:b1][k])
            same += 1
    assert same > new.n_rows // 2
    assert new.n_candidates < fresh.n_candidates  # some rows were reused, not recomputed
    # a second refinement (cells of three sizes), from the rebuilt block
    boxes2 = boxes1.take(parent2)
    newer = rebuild_after_split(new, refined2, parent2, boxes2, noise)
    imdp2 = assemble_imdp(refined2, newer, ["a", "b"])
    assert_structure(imdp2, refined2, A)
    assert_rows_sound(imdp2, refined2, boxes2, noise, 15, rng)


def test_rows_of_imdp_round_trip_and_rebuild_from_a_stored_imdp(small_grid: Partition) -> None:
    """The runner keeps only the IMDP of a round: the rows recovered from it are the rows it was built from,
    and a refinement rebuilt from them is the one rebuilt from the original rows (and sound)."""
    rng = np.random.default_rng(21)
    boxes = made_up_boxes(small_grid, 2, rng)
    noise = np.array([1e-3, 2e-3])
    ab = build_abstraction(small_grid, boxes, noise, ["a", "b"], truncation=1e-6)
    back = rows_of_imdp(ab.imdp, boxes, noise, 1e-6)
    for name in ("cells", "row_ptr", "col", "lo", "hi", "lump_hi", "noise_var"):
        np.testing.assert_array_equal(getattr(back, name), getattr(ab.rows, name), err_msg=name)
    for name, arr in back.bounds.to_arrays().items():
        np.testing.assert_array_equal(arr, ab.rows.bounds.to_arrays()[name], err_msg=name)
    assert back.truncation == ab.rows.truncation and back.n_actions == 2
    refined, parent = small_grid.split(np.array([2, 9]), np.array([1, 0]))
    boxes1 = boxes.take(parent)
    from_rows = rebuild_after_split(ab.rows, refined, parent, boxes1, noise, 1e-6)
    from_imdp = rebuild_after_split(back, refined, parent, boxes1, noise, 1e-6)
    for name in ("row_ptr", "col", "lo", "hi", "lump_hi"):
        np.testing.assert_array_equal(getattr(from_imdp, name), getattr(from_rows, name), err_msg=name)
    imdp = assemble_imdp(refined, from_imdp, ["a", "b"])
    assert_rows_sound(imdp, refined, boxes1, noise, 15, rng)
    # too little to reuse: every row is recomputed, exactly as a fresh build
    everything = rebuild_after_split(back, refined, parent, boxes1, noise, 1e-6, min_reuse_share=1.01)
    fresh = build_rows(refined, None, boxes1, noise, 1e-6)
    for name in ("row_ptr", "col", "lo", "hi", "lump_hi"):
        np.testing.assert_array_equal(getattr(everything, name), getattr(fresh, name), err_msg=name)
    assert from_imdp.n_candidates < everything.n_candidates
    with pytest.raises(ImdpError, match="bounds of shape"):
        rows_of_imdp(ab.imdp, boxes.take(slice(0, 3)), noise, 1e-6)
    with pytest.raises(ImdpError, match="bounds of shape"):
        rebuild_after_split(back, refined, parent, boxes, noise, 1e-6)  # the old partition's bounds


def test_rebuild_writes_the_same_rows_whatever_the_pieces(small_grid: Partition,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """The rebuild streams the new rows piece by piece of new cells (reused and recomputed cells
    interleaved in each piece); the rows do not depend on the piece size: pieces of 1 cell (all reused or all
    recomputed), of a few cells (mixed) and one piece of everything give the same arrays, and every reused row
    is the old row renumbered."""
    from dkl2prism.compute import executor as compute_executor

    rng = np.random.default_rng(23)
    boxes = made_up_boxes(small_grid, 2, rng)
    noise = np.array([1e-3, 2e-3])
    old = build_rows(small_grid, None, boxes, noise, 1e-6)
    refined, parent = small_grid.split(np.array([4, 11, 12]), np.array([1, 0, 1]))
    boxes1 = boxes.take(parent)
    results = []
    for size in (1, 3, 7, 4096):
        monkeypatch.setattr(compute_executor, "CHUNK_CELLS", size)
        results.append(rebuild_after_split(old, refined, parent, boxes1, noise, 1e-6))
    for r in results[1:]:
        for name in ("cells", "row_ptr", "col", "lo", "hi", "lump_hi"):
            np.testing.assert_array_equal(getattr(r, name), getattr(results[0], name), err_msg=name)
    new = results[-1]
    assert new.n_candidates > 0 and np.array_equal(new.cells, np.arange(refined.n_cells))
    assert_rows_sound(assemble_imdp(refined, new, ["a", "b"]), refined, boxes1, noise, 10, rng)
    # an unsplit cell far from the split ones keeps its old row (columns renumbered: the same cells here)
    unsplit = np.flatnonzero(np.bincount(parent, minlength=small_grid.n_cells) == 1)
    reused = 0
    for c_new in range(refined.n_cells):
        c_old = parent[c_new]
        if c_old not in unsplit:
            continue
        for a in range(2):
            r_new, r_old = c_new * 2 + a, c_old * 2 + a
            o0, o1 = old.row_ptr[r_old], old.row_ptr[r_old + 1]
            n0, n1 = new.row_ptr[r_new], new.row_ptr[r_new + 1]
            if o1 - o0 == n1 - n0 and np.array_equal(old.lo[o0:o1], new.lo[n0:n1]) \
                    and np.array_equal(old.hi[o0:o1], new.hi[n0:n1]):
                reused += 1
    assert reused > 0


def test_rebuild_recomputes_rows_whose_box_changed(small_grid: Partition) -> None:
    rng = np.random.default_rng(15)
    boxes = made_up_boxes(small_grid, 2, rng)
    noise = np.array([1e-3, 1e-3])
    old = build_rows(small_grid, None, boxes, noise)
    refined, parent = small_grid.split(np.array([3]), np.array([0]))
    boxes1 = boxes.take(parent)
    boxes1.mean_hi[:, 0] += 0.05  # the refiner tightened/changed the box of an unsplit cell (a copy: fancy index)
    new = rebuild_after_split(old, refined, parent, boxes1, noise)
    fresh = build_rows(refined, None, boxes1, noise)
    np.testing.assert_array_equal(new.row_ptr[: 2 + 1] - new.row_ptr[0], fresh.row_ptr[: 2 + 1])
    np.testing.assert_array_equal(new.hi[: new.row_ptr[2]], fresh.hi[: fresh.row_ptr[2]])


def test_make_room_lowers_the_largest_lower_bound() -> None:
    # rows whose stored lower bounds (after rounding) leave no room for the lump's δ
    rk = np.array([0, 0, 1])
    lk = np.array([0.75, 0.25, 0.4])
    out_lo = np.array([TINY, 0.6])
    cnt = np.array([2, 1])
    room = room_below_one(np.array([1.0 + TINY, 1.0]), cnt)
    need = np.array([LUMP_EPSILON, LUMP_EPSILON])
    bad = room < need
    assert bad.all()
    lk2, out2 = _make_room(rk, lk, out_lo, cnt, bad, need - room + need)
    assert lk2[0] < 0.75 and lk2[1] == 0.25 and out2[1] < 0.6 and lk2[2] == 0.4
    new_room = room_below_one(np.array([lk2[0] + lk2[1] + out2[0], lk2[2] + out2[1]]), cnt)
    assert np.all(new_room >= need)


def test_build_rows_on_a_subset_matches_the_full_build(small_grid: Partition) -> None:
    rng = np.random.default_rng(16)
    boxes = made_up_boxes(small_grid, 2, rng)
    noise = np.array([1e-3, 1e-3])
    full = build_rows(small_grid, None, boxes, noise)
    cells = np.array([1, 4, 9])
    part = build_rows(small_grid, cells, boxes.take(cells), noise)
    for i, q in enumerate(cells):
        for a in range(2):
            r, rp = q * 2 + a, i * 2 + a
            sl_f = slice(full.row_ptr[r], full.row_ptr[r + 1])
            sl_p = slice(part.row_ptr[rp], part.row_ptr[rp + 1])
            np.testing.assert_array_equal(full.col[sl_f], part.col[sl_p])
            np.testing.assert_array_equal(full.lo[sl_f], part.lo[sl_p])
            np.testing.assert_array_equal(full.hi[sl_f], part.hi[sl_p])


def test_progress_is_reported(small_grid: Partition) -> None:
    rng = np.random.default_rng(17)
    boxes = made_up_boxes(small_grid, 2, rng)
    calls: list[tuple[str, int | None, int | None]] = []
    imdp_of(small_grid, boxes, np.array([1e-3, 1e-3]), ["a", "b"],
            progress=lambda message, done=None, total=None: calls.append((message, done, total)))
    R = 2 * small_grid.n_cells
    assert calls and calls[-1] == (f"transition rows {R}/{R} (100 %)", R, R)


Arrays = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


@pytest.mark.parametrize(
    "change, error, words",
    [
        (lambda b: (b[0][:, :3], b[1], b[2], b[3]), DataError, "one shape"),
        (lambda b: (b[0][:, :3], b[1][:, :3], b[2][:, :3], b[3][:, :3]), ImdpError, r"shape \(n_actions, 32, 2\)"),
        (lambda b: (b[0][0], b[1][0], b[2][0], b[3][0]), ImdpError, "shape"),  # no action axis
        (lambda b: (b[0], b[0] - 1.0, b[2], b[3]), DataError, "mean_lo > mean_hi"),
        (lambda b: (b[0] * np.nan, b[1], b[2], b[3]), DataError, "non-finite"),
        (lambda b: (b[0], b[1], b[2] - 1.0, b[3]), DataError, "var_lo"),
        (lambda b: (b[0], b[1], b[3] + 1.0, b[3]), DataError, "var_lo <= var_hi"),
    ],
)
def test_bad_boxes_are_clear_errors(
    small_grid: Partition, change: Callable[[Arrays], Arrays], error: type[Exception], words: str
) -> None:
    rng = np.random.default_rng(18)
    b = made_up_boxes(small_grid, 2, rng)
    arrays = change((b.mean_lo, b.mean_hi, b.var_lo, b.var_hi))
    with pytest.raises(error, match=words):
        imdp_of(small_grid, PosteriorBounds(*arrays), np.array([1e-3, 1e-3]), ["a", "b"])
    with pytest.raises(ImdpError, match="PosteriorBounds"):
        imdp_of(small_grid, b.to_arrays(), np.array([1e-3, 1e-3]), ["a", "b"])


def test_bad_settings_are_clear_errors(small_grid: Partition) -> None:
    rng = np.random.default_rng(19)
    boxes = made_up_boxes(small_grid, 2, rng)
    with pytest.raises(ImdpError, match="noise_var"):
        imdp_of(small_grid, boxes, np.array([1e-3, 0.0]), ["a", "b"])
    with pytest.raises(ImdpError, match="truncation"):
        imdp_of(small_grid, boxes, np.array([1e-3, 1e-3]), ["a", "b"], truncation=1.5)
    with pytest.raises(ImdpError, match="action names"):
        imdp_of(small_grid, boxes, np.array([1e-3, 1e-3]), ["a"])
    with pytest.raises(ImdpError, match="ascending"):
        build_rows(small_grid, np.array([3, 1]), boxes.take(slice(0, 2)), np.array([1e-3, 1e-3]))


def test_cell_order_does_not_matter(small_grid: Partition) -> None:
    # the same grid with its cells permuted takes the general (gather) path instead of the dense one
    rng = np.random.default_rng(20)
    boxes = made_up_boxes(small_grid, 2, rng)
    noise = np.array([1e-3, 1e-3])
    N = small_grid.n_cells
    perm = rng.permutation(N)
    shuffled = Partition(
        state_space=small_grid.state_space,
        grid_step=small_grid.grid_step,
        grid_shape=small_grid.grid_shape,
        lower=small_grid.lower[perm],
        upper=small_grid.upper[perm],
        grid_cell=small_grid.grid_cell[perm],
        label=small_grid.label[perm],
        propositions=small_grid.propositions,
    )
    plain = build_rows(small_grid, None, boxes, noise)
    mixed = build_rows(shuffled, None, boxes.take(perm), noise)
    new_of_old = np.empty(N + 2, dtype=np.int64)
    new_of_old[perm] = np.arange(N)
    new_of_old[N:] = [N, N + 1]
    for q in range(N):
        for a in range(2):
            r, rm = perm[q] * 2 + a, q * 2 + a
            sp = slice(plain.row_ptr[r], plain.row_ptr[r + 1])
            sm = slice(mixed.row_ptr[rm], mixed.row_ptr[rm + 1])
            col_p = new_of_old[plain.col[sp]]
            o = np.argsort(col_p)
            np.testing.assert_array_equal(col_p[o], mixed.col[sm])
            lo_p, hi_p = plain.lo[sp][o], plain.hi[sp][o]
            lump = mixed.col[sm] == N + 1
            np.testing.assert_array_equal(lo_p[~lump], mixed.lo[sm][~lump])
            np.testing.assert_array_equal(hi_p[~lump], mixed.hi[sm][~lump])
            np.testing.assert_allclose(hi_p[lump], mixed.hi[sm][lump], rtol=1e-12)


@pytest.mark.parametrize("n, cells_per_dim, K", [(1, 12, 60), (3, 6, 8), (5, 3, 4)])
def test_other_dimensions(n: int, cells_per_dim: int, K: int) -> None:
    X = Box(-np.ones(n), np.ones(n))
    part = grid_partition(X, np.full(n, 2.0 / cells_per_dim), {})
    rng = np.random.default_rng(21 + n)
    boxes = made_up_boxes(part, 2, rng, var_scale=3e-3)
    noise = np.full(n, 1e-3)
    imdp = imdp_of(part, boxes, noise, ["a", "b"])
    assert_structure(imdp, part, 2)
    st = assert_rows_sound(imdp, part, boxes, noise, K, rng)
    assert st["rows"] == 2 * part.n_cells


@pytest.mark.slow
def test_dubins_like_grid_sampled_rows() -> None:
    # a 3-D grid of the Dubins car's shape (true dynamics at the corners as the mean box), sampled rows
    X = Box(np.array([0.0, 0.0, -0.5]), np.array([4.0, 2.0, 0.5]))
    part = grid_partition(X, np.array([0.25, 0.25, 0.1]), {})
    phis = (-0.3, 0.0, 0.3)
    N, n = part.n_cells, 3
    mean_lo = np.full((3, N, n), np.inf)
    mean_hi = np.full((3, N, n), -np.inf)
    for corner in np.ndindex(2, 2, 2):
        x = np.where(np.array(corner, dtype=bool), part.upper, part.lower)
        for a, phi in enumerate(phis):
            f = np.stack(
                [x[:, 0] + np.cos(x[:, 2]), x[:, 1] + np.sin(x[:, 2]), x[:, 2] + (phi - x[:, 2]) * 0.5], 1
            )
            mean_lo[a] = np.minimum(mean_lo[a], f - 0.01)
            mean_hi[a] = np.maximum(mean_hi[a], f + 0.01)
    var_lo = np.full_like(mean_lo, 1e-5)
    var_hi = np.full_like(mean_lo, 4e-4)
    noise = np.full(3, 1e-4)
    boxes = PosteriorBounds(mean_lo, mean_hi, var_lo, var_hi)
    imdp = imdp_of(part, boxes, noise, [f"phi={p}" for p in phis])
    assert_structure(imdp, part, 3)
    assert_rows_sound(imdp, part, boxes, noise, 6, np.random.default_rng(30))


def test_hand_checked_two_cell_row() -> None:
    mpmath = pytest.importorskip("mpmath")
    mpmath.mp.dps = 40

    def h(a: float, b: float, m: float, s: float) -> float:
        return float(mpmath.ncdf((b - m) / mpmath.mpf(s)) - mpmath.ncdf((a - m) / mpmath.mpf(s)))

    part = grid_partition(Box(np.array([0.0]), np.array([2.0])), np.array([1.0]), {})
    one = np.ones((1, 2, 1))
    # cell 0: mean box [0.4, 0.6], posterior variance [0.01, 0.04], noise 0.01 → s ∈ [√0.02, √0.05]
    imdp = imdp_of(part, PosteriorBounds(0.4 * one, 0.6 * one, 0.01 * one, 0.04 * one), np.array([0.01]), ["u"])
    s_lo, s_hi = np.sqrt(0.02), np.sqrt(0.05)
    e0, e1 = imdp.row_ptr[0], imdp.row_ptr[1]
    np.testing.assert_array_equal(imdp.col[e0:e1], [0, 1, 2])  # both cells, outside; nothing dropped
    lo, hi = imdp.lo[e0:e1], imdp.hi[e0:e1]
    # successor [0, 1]: c = 0.5 inside the mean box → max at m = 0.5, s_lo; min at a mean-box end, s_hi
    want = [
        (h(0, 1, 0.4, s_hi), h(0, 1, 0.5, s_lo)),
        # successor [1, 2]: m_near = 0.6 outside, s* = 0.848 > s_hi → max at s_hi; min at m = 0.4, s_lo
        (h(1, 2, 0.4, s_lo), h(1, 2, 0.6, s_hi)),
        # outside: 1 − max T(X) (m = 0.6 nearest c = 1, inside X → s_lo), 1 − min T(X) (m = 0.4, s_hi)
        (1 - h(0, 2, 0.6, s_lo), 1 - h(0, 2, 0.4, s_hi)),
    ]
    for (l_, u_), lo_, hi_ in zip(want, lo, hi):
        assert lo_ <= l_ and hi_ >= u_
        assert l_ - lo_ < 1e-10 * l_ and hi_ - u_ < 1e-10 * u_


# ---------------------------------------------------------------------------------------------------
# The transition budget: a clear error instead of exhausting memory, and chunked joins change nothing
# ---------------------------------------------------------------------------------------------------


def grid_and_boxes(width: float):
    X = Box(np.array([0.0, 0.0]), np.array([2.0, 2.0]))
    part = grid_partition(X, np.array([0.125, 0.125]), {"a": (Box(np.array([1.5, 1.5]), np.array([2.0, 2.0])),)})
    c = part.centers
    mean_lo = np.stack([c - width / 2, c[:, ::-1] - width / 2])
    mean_hi = mean_lo + width
    var_lo = np.full(mean_lo.shape, 1e-4)
    return part, PosteriorBounds(mean_lo, mean_hi, var_lo, 2 * var_lo)


def test_wide_mean_boxes_stop_with_a_clear_error(monkeypatch):
    part, boxes = grid_and_boxes(1.0)
    noise = np.array([1e-3, 1e-3])
    full = build_abstraction(part, boxes, noise, ["u0", "u1"]).imdp
    monkeypatch.setattr(builder, "MAX_TRANSITIONS", full.n_transitions // 4)
    monkeypatch.setattr(builder, "CHUNK_PAIRS", 1 << 12)  # several chunks, so the check fires midway
    with pytest.raises(ImdpError, match=r"more than .* transitions .* per row.*grid cells per dimension"):
        build_abstraction(part, boxes, noise, ["u0", "u1"])


def test_the_budget_and_chunked_joins_leave_the_rows_unchanged(monkeypatch):
    part, boxes = grid_and_boxes(0.2)
    noise = np.array([1e-3, 1e-3])
    one = build_abstraction(part, boxes, noise, ["u0", "u1"]).imdp
    monkeypatch.setattr(builder, "CHUNK_PAIRS", 1 << 10)
    monkeypatch.setattr(builder, "MAX_TRANSITIONS", one.n_transitions)  # exactly at the budget: allowed
    many = build_abstraction(part, boxes, noise, ["u0", "u1"]).imdp
    for name in ("row_group", "row_ptr", "col", "lo", "hi"):
        np.testing.assert_array_equal(getattr(one, name), getattr(many, name), err_msg=name)


def test_refined_rows_evaluate_only_the_intervals_their_candidates_read(small_grid: Partition,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """On a refined partition the 1-D mass tables are evaluated only at the positions the rows' candidate
    cells read (builder._mass_tables); the rows are bit for bit those of the full tables, and fewer intervals
    are evaluated."""
    from dkl2prism.abstraction import builder as B

    rng = np.random.default_rng(5)
    refined, _ = small_grid.split(np.array([3, 4, 11, 12, 20]), np.array([1, 0, 1, 0, 1]))
    refined, _ = refined.split(np.array([refined.n_cells - 1, 2]), np.array([0, 1]))
    boxes = made_up_boxes(refined, 2, rng)
    noise = np.array([1e-3, 2e-3])
    evaluated = {"needed": 0, "full": 0}
    real = B._mass_tables

    def counting(index, i0, width, m_lo, m_hi, s_lo, s_hi, needed, key="needed"):  # type: ignore[no-untyped-def]
        t_lo, t_hi = real(index, i0, width, m_lo, m_hi, s_lo, s_hi, needed)
        if needed is None:
            evaluated[key] += sum(t.size for t in t_lo)
        else:
            evaluated[key] += sum(int(np.count_nonzero(np.bincount(p, minlength=t.size))) for p, t in zip(needed, t_lo))
        return t_lo, t_hi

    monkeypatch.setattr(B, "_mass_tables", counting)
    fast = build_rows(refined, None, boxes, noise, 1e-6)

    def full(index, i0, width, m_lo, m_hi, s_lo, s_hi, needed):  # type: ignore[no-untyped-def]
        return counting(index, i0, width, m_lo, m_hi, s_lo, s_hi, None, key="full")

    monkeypatch.setattr(B, "_mass_tables", full)
    slow = build_rows(refined, None, boxes, noise, 1e-6)
    for name in ("cells", "row_ptr", "col", "lo", "hi", "lump_hi"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name), err_msg=name)
    assert 0 < evaluated["needed"] < evaluated["full"]
    assert_rows_sound(assemble_imdp(refined, fast, ["a", "b"]), refined, boxes, noise, 10, rng)
