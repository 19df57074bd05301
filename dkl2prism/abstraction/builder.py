"""The IMDP abstraction: one interval row per (cell, action), sparse, sound (paper §IV; docs/soundness.md §1-2).

States: the partition's cells 0..N−1, then ``outside`` (N, leaving X) and ``truncated`` (N+1, the lump
of dropped successors). Both special states are absorbing (one SINK_ACTION self-loop [1, 1]).

:func:`build_abstraction` builds it from the posterior bounds (one :class:`~dkl2prism.bounds.PosteriorBounds`,
arrays (n_actions, n_cells, n)). Row (q, a), with the mean box [m_lo, m_hi] and posterior-variance box
[v_lo, v_hi] of f(x, a) over q and total variance s² = v + noise per dimension:

- successor cell q': [Π_d min h_d, Π_d max h_d] with h_d the 1-D mass of q' in dimension d
  (the box is a product over dimensions and the per-dimension GPs and noises are independent, so the
  extremes of a product of non-negative factors are the products of the factors' extremes);
- ``outside``: [1 − max T(X | x), 1 − min T(X | x)] = [1 − Π(1 − min o_d), 1 − Π(1 − max o_d)] with o_d
  the 1-D mass outside X_d, evaluated as sums of tails and −expm1(Σ log1p(−o_d)) (no cancellation);
- sparse successors: only cells of the base-grid index box reached by [m_lo − kσ_max, m_hi + kσ_max]
  are enumerated (σ_max = sqrt(v_hi + noise), k from the truncation level). The mass of every cell
  outside that box is bounded soundly: such a cell lies, in some dimension d, in X_d left of the
  box's lowest grid interval or right of its highest, so their total mass is at most
  Σ_d [max mass of (X_lo_d, left edge)] + [max mass of (right edge, X_hi_d)] (union bound);
- truncation: enumerated successors whose upper bound is below ``truncation`` are dropped too. The
  dropped mass (enumerated + non-enumerated) goes to ``truncated`` with interval [δ, min(1, U)],
  U = Σ dropped upper bounds + the non-enumerated bound (rounded up, and at least ε), δ = min(ε,
  1 − Σ kept lower bounds) with ε = LUMP_EPSILON = 1e-300. Every distribution of the untruncated row
  maps to one of the new row that moves mass only into ``truncated`` (value 0 for p̌, 1 for p̂), taking
  any shortfall below δ from the kept successors' slack — which exists because δ ≤ 1 − Σ kept lower.
  So p̌ (lump = failure) and p̂ (lump = success) both stay sound (docs/soundness.md §2). ε is tiny so that the
  forced δ costs nothing measurable, and positive so that Storm accepts the row. If rounding made
  Σ kept lower > 1 − δ, the row's largest lower bound is lowered (loosening a lower bound is sound).
  A row that dropped nothing (all of X enumerated, nothing under the threshold) has no lump entry.

No lower bound is ever raised. Storm and PRISM need every stored lower bound to be positive (graph
preservation), and a true lower bound can be below the smallest normal double TINY = 2.2e-308 (a cell 40
standard deviations from the mean box's far end). Storing TINY there is *unsound* for unbounded
reachability in exact arithmetic: where every exit of a cell is below TINY, the forced TINY fixes the
ratio between the exits, and that ratio is the value (X = [0, 1], a = [.5, 1], mean box [0.2, 0.471],
noise 2.5e-5: the stored row gave P(F a) = 1/3 exactly, the model ≈ 1e-434; tests/abstraction/test_exact.py).
So a successor whose certified lower bound is below TINY — a cell, or ``outside`` — is *moved into the
lump*: its entry is left out of the row and its upper bound is added to the lump's. That is the
truncation argument above verbatim: every distribution of the row maps to one of the new row that moves
that successor's mass (at most its upper bound) into ``truncated``, a failure for p̌ and a success for
p̂; no stored lower bound exceeds the true one, and the files are sound as models in exact arithmetic.
For ``outside`` (a failure either way) p̌ does not change at all and p̂ only by the mass that the floor
forced before; on the demo, refined 2D and Dubins IMDPs no cell entry had a lower bound below TINY and
Q^yes/Q^no were unchanged (measured 2026-12-17). The cost is a looser p̌ where the mean box is wide against
the noise and a successor's lower bound is below TINY while its upper bound is not small.

Refinement: :func:`build_rows` computes the rows of any subset of cells against the full partition, and
:func:`rebuild_after_split` reuses every row of an unsplit cell whose box is unchanged and none of whose
kept successors was split (the dropped-mass bound stays valid: children of a dropped or non-enumerated
cell are covered by the same bound), recomputing only the rest. :func:`assemble_imdp` turns a complete
:class:`RowBlock` into the :class:`~dkl2prism.imdp.IMDP`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import special

from dkl2prism.bounds.artifact import PosteriorBounds
from dkl2prism.bounds.transitions import (
    EPS,
    REL_SPECIAL,
    TINY,
    _interval_bounds_from_sigma,
    complement_product_bounds,
    outside_terms,
)
from dkl2prism.compute import SERIAL, Executor, chunk_ranges
from dkl2prism.errors import ImdpError
from dkl2prism.imdp import IMDP, SINK_ACTION
from dkl2prism.imdp.rounding import room_below_one
from dkl2prism.partition import Partition
from dkl2prism.report import ProgressCallback

OUTSIDE = "outside"
TRUNCATED = "truncated"
LUMP_EPSILON = 1e-300  # ε: the lump's lower bound (positive for Storm, negligible for the values)
CHUNK_PAIRS = 1 << 21  # (row, candidate) pairs evaluated at once: bounds memory to a few hundred MB
REACH_TAIL_SHARE = 1e-2  # the per-side tail beyond the reach box is below truncation·share/(2n)
# Kept transitions one build_rows call may produce. The rows cost 24 bytes per transition here, the product
# as much again and Storm ≈ 110 bytes per transition (measured on the refined Dubins product): 10⁸ is about
# 16 GB in all, the most the 24 GB development machine can hold. Larger abstractions stop with an error that
# names the cause (usually wide mean boxes) instead of exhausting memory later.
MAX_TRANSITIONS = 100_000_000

Progress = ProgressCallback  # a line of text per chunk, with the rows done of all (report.py)


@dataclass(frozen=True)
class RowBlock:
    """Interval rows for the (cell, action) pairs of ``cells`` (row i·A + a is cell cells[i], action a).

    Columns refer to the states of a partition with ``n_cells`` cells: cells, then n_cells = outside,
    n_cells + 1 = truncated. ``lump_hi`` is the truncated entry's upper bound per row (0: no lump).
    The posterior bounds the rows were built from are kept so that a rebuild can tell which rows are
    reusable.
    """

    cells: np.ndarray  # (C,) int64, ascending
    n_actions: int
    n_cells: int
    row_ptr: np.ndarray  # (C·A + 1,)
    col: np.ndarray  # (E,)
    lo: np.ndarray  # (E,)
    hi: np.ndarray  # (E,)
    lump_hi: np.ndarray  # (C·A,)
    bounds: PosteriorBounds  # (A, C, n): the posterior bounds the rows were built from
    noise_var: np.ndarray  # (n,)
    truncation: float
    n_candidates: int  # (row, successor) pairs evaluated
    n_dropped: int  # enumerated successors dropped into the lump
    seconds: float

    @property
    def n_rows(self) -> int:
        return int(self.row_ptr.shape[0] - 1)

    @property
    def n_transitions(self) -> int:
        return int(self.col.shape[0])


@dataclass(frozen=True)
class AbstractionReport:
    n_states: int
    n_rows: int
    n_transitions: int
    n_candidates: int
    n_dropped: int
    rows_with_lump: int
    max_lump_upper: float  # the largest per-step probability the truncation can cost
    seconds: float

    @staticmethod
    def of(block: RowBlock, n_states: int) -> AbstractionReport:
        return AbstractionReport(
            n_states=n_states,
            n_rows=block.n_rows,
            n_transitions=block.n_transitions,
            n_candidates=block.n_candidates,
            n_dropped=block.n_dropped,
            rows_with_lump=int(np.count_nonzero(block.lump_hi)),
            max_lump_upper=float(block.lump_hi.max()) if block.lump_hi.size else 0.0,
            seconds=block.seconds,
        )


# ---------------------------------------------------------------------------------------------------
# Partition index: per-dimension interval tables over the base grid


@dataclass(frozen=True)
class _GridIndex:
    """Per dimension d: the distinct intervals [u_lo, u_hi] of the cells, sorted by base-grid index,
    with ``start[d][g]`` the first one in grid interval g and ``iv[:, d]`` each cell's interval."""

    grid_shape: np.ndarray  # (n,)
    x_lo: np.ndarray  # (n,)
    x_hi: np.ndarray  # (n,)
    step: np.ndarray  # (n,)
    u_lo: tuple[np.ndarray, ...]
    u_hi: tuple[np.ndarray, ...]
    start: tuple[np.ndarray, ...]  # (G_d + 1,)
    iv: np.ndarray  # (N, n)
    left_edge: tuple[np.ndarray, ...]  # (G_d,) max upper end of the cells in grid intervals ≤ g
    right_edge: tuple[np.ndarray, ...]  # (G_d,) min lower end of the cells in grid intervals ≥ g
    plain: bool  # the partition is the base grid itself, cell i = grid cell i
    order: np.ndarray  # cells sorted by grid cell
    grid_start: np.ndarray  # (n_grid,) first position in ``order`` of each grid cell
    grid_count: np.ndarray  # (n_grid,)
    max_count: int


def _grid_index(partition: Partition) -> _GridIndex:
    n = partition.dim
    shape = np.asarray(partition.grid_shape, dtype=np.int64)
    n_grid = int(np.prod(shape))
    N = partition.n_cells
    gc = np.asarray(partition.grid_cell, dtype=np.int64)
    if gc.min() < 0 or gc.max() >= n_grid:
        raise ImdpError("partition.grid_cell refers to a grid cell outside the base grid")
    gidx = np.stack(np.unravel_index(gc, tuple(shape)), axis=1)
    u_lo, u_hi, start, left, right = [], [], [], [], []
    iv = np.empty((N, n), dtype=np.int64)
    x_lo = np.minimum(partition.state_space.lower, partition.lower.min(axis=0))
    x_hi = np.maximum(partition.state_space.upper, partition.upper.max(axis=0))
    for d in range(n):  # loop over dimensions only
        keys = np.stack([gidx[:, d].astype(np.float64), partition.lower[:, d], partition.upper[:, d]], axis=1)
        uniq, inverse = np.unique(keys, axis=0, return_inverse=True)  # sorted by grid index, then ends
        iv[:, d] = inverse.reshape(-1)
        g_of = uniq[:, 0].astype(np.int64)
        u_lo.append(np.ascontiguousarray(uniq[:, 1]))
        u_hi.append(np.ascontiguousarray(uniq[:, 2]))
        start.append(np.searchsorted(g_of, np.arange(shape[d] + 1)).astype(np.int64))
        hi_max = np.full(shape[d], -np.inf)
        np.maximum.at(hi_max, g_of, uniq[:, 2])
        lo_min = np.full(shape[d], np.inf)
        np.minimum.at(lo_min, g_of, uniq[:, 1])
        left.append(np.maximum.accumulate(np.maximum(hi_max, x_lo[d])))
        right.append(np.minimum.accumulate(np.minimum(lo_min, x_hi[d])[::-1])[::-1])
    plain = N == n_grid and bool(np.all(gc == np.arange(N)))
    order = np.argsort(gc, kind="stable")
    count = np.bincount(gc, minlength=n_grid).astype(np.int64)
    gstart = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
    return _GridIndex(
        grid_shape=shape,
        x_lo=np.asarray(partition.state_space.lower, dtype=np.float64),
        x_hi=np.asarray(partition.state_space.upper, dtype=np.float64),
        step=np.asarray(partition.grid_step, dtype=np.float64),
        u_lo=tuple(u_lo),
        u_hi=tuple(u_hi),
        start=tuple(start),
        iv=iv,
        left_edge=tuple(left),
        right_edge=tuple(right),
        plain=plain,
        order=order,
        grid_start=gstart,
        grid_count=count,
        max_count=int(count.max()),
    )


# ---------------------------------------------------------------------------------------------------
# Input checks


def _check_bounds(bounds: PosteriorBounds, n_actions: int | None, n_cells: int, n: int, where: str) -> None:
    """The bounds fit (n_actions, n_cells, n) (any number of actions, at least one, where n_actions is None).
    Their values need no check here: a PosteriorBounds checks them when it is made (finite, lo <= hi, var >= 0)."""
    if not isinstance(bounds, PosteriorBounds):
        raise ImdpError(f"{where} needs the posterior bounds as a dkl2prism.bounds.PosteriorBounds, got "
                        f"{type(bounds).__name__}")
    actions = "n_actions" if n_actions is None else str(n_actions)
    if len(bounds.shape) != 3 or bounds.shape[1:] != (n_cells, n) or (
            n_actions is not None and bounds.shape[0] != n_actions):
        raise ImdpError(
            f"{where}: bounds of shape {bounds.shape} given; the arrays need shape ({actions}, {n_cells}, {n}) "
            "(actions × cells × state dimensions)"
        )
    if bounds.shape[0] < 1:
        raise ImdpError("the abstraction needs at least one action")


def _check_inputs(partition: Partition, bounds: PosteriorBounds, noise_var: np.ndarray, n_rows_cells: int,
                  truncation: float) -> None:
    n = partition.dim
    _check_bounds(bounds, None, n_rows_cells, n, "the abstraction")
    if noise_var.shape != (n,) or not np.all(np.isfinite(noise_var)) or np.any(noise_var <= 0):
        raise ImdpError(f"noise_var must be {n} positive finite variances, got {noise_var.tolist()}")
    if not (0.0 <= truncation < 1.0):
        raise ImdpError(
            f"truncation must be in [0, 1) (a probability threshold, e.g. 1e-9), got {truncation}"
        )


def _reach_factor(truncation: float, n: int) -> float:
    """k with Q(k) = truncation·share/(2n): the tails beyond the reach box are far below the threshold."""
    q = min(max(truncation * REACH_TAIL_SHARE / (2 * n), 1e-300), 0.25)
    return float(-special.ndtri(q))


# ---------------------------------------------------------------------------------------------------
# Rows


def build_rows(
    partition: Partition,
    cells: np.ndarray | None,
    bounds: PosteriorBounds,
    noise_var: np.ndarray,
    truncation: float = 1e-9,
    progress: Progress | None = None,
    executor: Executor | None = None,
) -> RowBlock:
    """Interval rows of the given cells (all cells if None) against every cell of ``partition``.

    bounds: arrays (n_actions, len(cells), n), the bounds of the posterior mean and posterior variance
    of f(x, a) over each of those cells; noise_var (n,) the system noise (total variance = posterior
    + noise). ``progress`` receives a line "transition rows done/total (p %)" and done, total after each chunk.

    The cells are cut into fixed chunks (compute/executor.py: chunk_ranges), each computed by
    :func:`_rows_of_cells` through ``executor`` (this process by default, or Dask workers: the same bits).
    The driver copies each chunk's rows into arrays that grow in place (:class:`_Growing`) and drops the
    chunk, so its peak is the rows plus one chunk.
    """
    t0 = time.perf_counter()
    N = partition.n_cells
    cell_ids = (
        np.arange(N, dtype=np.int64) if cells is None else np.asarray(cells, dtype=np.int64).reshape(-1)
    )
    if cell_ids.size and (cell_ids.min() < 0 or cell_ids.max() >= N or np.any(np.diff(cell_ids) <= 0)):
        raise ImdpError(f"cells must be ascending distinct indices in 0..{N - 1}")
    noise = np.asarray(noise_var, dtype=np.float64).reshape(-1)
    _check_inputs(partition, bounds, noise, cell_ids.size, float(truncation))
    A = bounds.shape[0]
    C = cell_ids.size
    R = C * A
    shared = _RowsShared(_grid_index(partition), N, noise, float(truncation), R)
    ranges = chunk_ranges(C)
    chunks = ((s * A, bounds.take(slice(s, e))) for s, e in ranges)  # built as they are sent
    out = _GrowingRows()
    for (_, e), piece in zip(ranges, (executor or SERIAL).map(_rows_of_cells, chunks, shared)):
        out.append(*piece)
        del piece
        if out.n_transitions > MAX_TRANSITIONS:
            _too_many_transitions(out.n_transitions, e * A, R,
                                  _rows(bounds.mean_hi[:, :e] - bounds.mean_lo[:, :e]), shared.index.step)
        if progress is not None:
            progress(f"transition rows {e * A}/{R} ({100.0 * e * A / max(R, 1):.0f} %)", e * A, R)
    return out.block(cell_ids, A, N, bounds, noise, float(truncation), time.perf_counter() - t0)


@dataclass(frozen=True)
class _RowsShared:
    """What every chunk of :func:`build_rows` needs: the partition's index, its size, noise, truncation and
    the number of rows of the whole call (for the error message of a chunk over MAX_TRANSITIONS)."""

    index: _GridIndex
    n_cells: int
    noise: np.ndarray
    truncation: float
    n_rows: int


def _rows(arr: np.ndarray) -> np.ndarray:
    """(A, C, n) bounds → (C·A, n) in row order (cell, action): row i·A + a."""
    A, C, n = arr.shape
    return np.ascontiguousarray(arr.transpose(1, 0, 2).reshape(C * A, n))


def _rows_of_cells(
    shared: _RowsShared, chunk: tuple[int, PosteriorBounds]
) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray], int, int]:
    """The rows of one chunk of cells (the executor's task): (counts, col, lo, hi, lump_hi) per row in
    (cell, action) order, the candidates evaluated and the successors dropped. ``chunk``: the index of its
    first row in the whole call, and the chunk's posterior bounds."""
    first_row, bounds = chunk
    index, N, noise, truncation = shared.index, shared.n_cells, shared.noise, shared.truncation
    n = noise.shape[0]
    m_lo, m_hi = _rows(bounds.mean_lo), _rows(bounds.mean_hi)
    # s² = posterior variance + noise variance (variances add); sqrt rounding is inside ARG_REL.
    s_lo, s_hi = np.sqrt(_rows(bounds.var_lo) + noise), np.sqrt(_rows(bounds.var_hi) + noise)
    k = _reach_factor(truncation, n)
    g0, g1 = _reach_ranges(index, m_lo - k * s_hi, m_hi + k * s_hi)

    out_lo, out_hi = _outside_bounds(index, m_lo, m_hi, s_lo, s_hi)
    unlisted_hi = _unlisted_bound(index, g0, g1, m_lo, m_hi, s_lo, s_hi)

    lens = g1 - g0 + 1
    row_edges = _chunk_bounds(lens, index.max_count, CHUNK_PAIRS)
    # one list per field, so that each can be joined and freed in turn (peak: the result + one field)
    parts: tuple[list[np.ndarray], ...] = ([], [], [], [], [])  # counts, col, lo, hi, lump_hi
    n_candidates = 0
    n_dropped = 0
    n_kept = 0
    for r0, r1 in zip(row_edges[:-1], row_edges[1:]):  # loop over sub-chunks of rows, not over cells
        sl = slice(int(r0), int(r1))
        piece, n_cand, n_drop = _rows_chunk(
            index,
            N,
            g0[sl],
            g1[sl],
            m_lo[sl],
            m_hi[sl],
            s_lo[sl],
            s_hi[sl],
            out_lo[sl],
            out_hi[sl],
            unlisted_hi[sl],
            truncation,
        )
        for part, arr in zip(parts, piece):
            part.append(arr)
        n_candidates += n_cand
        n_dropped += n_drop
        n_kept += int(piece[1].shape[0])
        if n_kept > MAX_TRANSITIONS:  # this chunk alone: stop before it exhausts a worker's memory
            _too_many_transitions(n_kept, first_row + int(r1), shared.n_rows, m_hi[:int(r1)] - m_lo[:int(r1)],
                                  index.step)
    if parts[0]:
        arrays = tuple(_join_and_clear(part) for part in parts)
    else:
        arrays = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0), np.zeros(0))
    return (arrays[0], arrays[1], arrays[2], arrays[3], arrays[4]), n_candidates, n_dropped


class _Growing:
    """A 1-D array that chunks are appended to, grown in place by ``ndarray.resize``: glibc's realloc moves a
    large (mmap-ed) block by remapping its pages, not by copying them, so the gathered rows never exist
    twice (a join of the chunks at the end would hold every chunk and the result at once). Where realloc
    copies (small blocks, other C libraries), growing by at least an eighth keeps the copies linear."""

    def __init__(self, dtype: type) -> None:
        self._a: np.ndarray = np.zeros(0, dtype=dtype)
        self.size = 0

    def append(self, x: np.ndarray) -> None:
        end = self.size + x.shape[0]
        if end > self._a.shape[0]:
            self._a.resize(max(end, self._a.shape[0] + self._a.shape[0] // 8), refcheck=False)
        self._a[self.size:end] = x
        self.size = end

    def array(self) -> np.ndarray:
        """The appended items: the array itself, trimmed (it owns its data, so :func:`assemble_imdp` can
        grow it once more for the special states' rows)."""
        self._a.resize(self.size, refcheck=False)
        return self._a


class _GrowingRows:
    """The rows of a call gathered chunk by chunk, in row order: per-row counts and lump bounds, per-entry
    col, lo, hi (each a :class:`_Growing`), and the candidates and drops counted; :meth:`block` makes the
    :class:`RowBlock` of them without copying the entries."""

    def __init__(self) -> None:
        self._fields = (_Growing(np.int64), _Growing(np.int64), _Growing(np.float64), _Growing(np.float64),
                        _Growing(np.float64))  # counts, col, lo, hi, lump_hi
        self.n_candidates = 0
        self.n_dropped = 0

    @property
    def n_transitions(self) -> int:
        return self._fields[1].size

    def append(self, arrays: tuple[np.ndarray, ...], n_candidates: int, n_dropped: int) -> None:
        for out, arr in zip(self._fields, arrays):
            out.append(arr)
        self.n_candidates += n_candidates
        self.n_dropped += n_dropped

    def block(self, cells: np.ndarray, n_actions: int, n_cells: int, bounds: PosteriorBounds, noise: np.ndarray,
              truncation: float, seconds: float) -> RowBlock:
        counts, col, lo, hi, lump_hi = (f.array() for f in self._fields)
        return RowBlock(cells=cells, n_actions=n_actions, n_cells=n_cells,
                        row_ptr=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64), col=col, lo=lo, hi=hi,
                        lump_hi=lump_hi, bounds=bounds, noise_var=noise, truncation=truncation,
                        n_candidates=self.n_candidates, n_dropped=self.n_dropped, seconds=seconds)


def _too_many_transitions(n_kept: int, rows_done: int, n_rows: int, mean_width: np.ndarray, step: np.ndarray) -> None:
    width = np.median(mean_width[:rows_done], axis=0) / step
    raise ImdpError(
        f"the abstraction would have more than {MAX_TRANSITIONS:,} transitions ({n_kept:,} after {rows_done:,} of "
        f"{n_rows:,} rows, {n_kept / max(rows_done, 1):,.0f} per row), more than Storm can hold in memory. The "
        f"posterior mean boxes span a median of {np.array2string(width, precision=2)} grid cells per dimension: "
        "tighten the bounds (a tighter network relaxation, e.g. on sub-boxes of each cell), or raise "
        "[abstraction] truncation, or use a coarser grid"
    )


def _join_and_clear(part: list[np.ndarray]) -> np.ndarray:
    """np.concatenate(part), emptying the list so that its pieces are freed right away."""
    out = np.concatenate(part)
    part.clear()
    return out


def _chunk_bounds(lens: np.ndarray, per_pair: int, budget: int) -> np.ndarray:
    """Row boundaries such that (rows in chunk) × Π_d (widest range in the chunk along d) × per_pair
    stays within ``budget`` (at least one row per chunk): the padded tables of a chunk fit the budget
    even when one row's range is much wider than the others'. A loop over chunks, not rows."""
    R = lens.shape[0]
    bounds = [0]
    r0 = 0
    while r0 < R:
        first = int(np.prod(lens[r0])) * per_pair
        window = min(R - r0, budget // max(first, 1) + 1, 1 << 16)
        run = np.maximum.accumulate(lens[r0 : r0 + window], axis=0).prod(axis=1) * per_pair
        run = run * np.arange(1, window + 1)
        k = max(int(np.searchsorted(run, budget, side="right")), 1)
        r0 += k
        bounds.append(r0)
    return np.asarray(bounds, dtype=np.int64)


def _reach_ranges(index: _GridIndex, r_lo: np.ndarray, r_hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Base-grid index range [g0, g1] per row and dimension that covers [r_lo, r_hi] ∩ X.

    Only efficiency depends on this (everything outside the range is bounded soundly).
    """
    top = index.grid_shape - 1
    with np.errstate(invalid="ignore", over="ignore"):
        g0 = np.floor((r_lo - index.x_lo) / index.step)
        g1 = np.floor((r_hi - index.x_lo) / index.step)
    g0 = np.clip(np.nan_to_num(g0, nan=0.0), 0, top).astype(np.int64)
    g1 = np.clip(np.nan_to_num(g1, nan=0.0), 0, top).astype(np.int64)
    return g0, np.maximum(g0, g1)


def _outside_bounds(
    index: _GridIndex, m_lo: np.ndarray, m_hi: np.ndarray, s_lo: np.ndarray, s_hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """[1 − max T(X|x), 1 − min T(X|x)] per row, from the per-dimension masses outside X_d."""
    o_lo, o_hi = outside_terms(index.x_lo, index.x_hi, m_lo, m_hi, s_lo, s_hi)
    return complement_product_bounds(o_lo, o_hi, axis=1, floor=0.0)  # below TINY: moved to the lump


def _unlisted_bound(
    index: _GridIndex,
    g0: np.ndarray,
    g1: np.ndarray,
    m_lo: np.ndarray,
    m_hi: np.ndarray,
    s_lo: np.ndarray,
    s_hi: np.ndarray,
) -> np.ndarray:
    """Sound upper bound on the total mass of the cells outside each row's grid index box.

    A cell outside the box lies, in some dimension d, in a grid interval < g0_d (so inside
    [X_lo_d, left_edge(g0_d − 1)]) or > g1_d (inside [right_edge(g1_d + 1), X_hi_d]); by the union bound
    the total is at most the sum of the 1-D upper bounds of those (at most 2n) intervals.
    """
    R, n = g0.shape
    total = np.zeros(R)
    for d in range(n):  # loop over dimensions only
        for side in (0, 1):
            if side == 0:
                has = g0[:, d] > 0
                a = np.full(R, index.x_lo[d])
                b = index.left_edge[d][np.maximum(g0[:, d] - 1, 0)]
            else:
                has = g1[:, d] < index.grid_shape[d] - 1
                a = index.right_edge[d][np.minimum(g1[:, d] + 1, index.grid_shape[d] - 1)]
                b = np.full(R, index.x_hi[d])
            has &= b > a
            if not has.any():
                continue
            _, hi = _interval_bounds_from_sigma(
                a[has], b[has], m_lo[has, d], m_hi[has, d], s_lo[has, d], s_hi[has, d]
            )
            total[has] += hi
    return np.where(total > 0, np.minimum(total * (1.0 + EPS * (2 * n + 2)) + TINY, 1.0), 0.0)


def _rows_chunk(
    index: _GridIndex,
    N: int,
    g0: np.ndarray,
    g1: np.ndarray,
    m_lo: np.ndarray,
    m_hi: np.ndarray,
    s_lo: np.ndarray,
    s_hi: np.ndarray,
    out_lo: np.ndarray,
    out_hi: np.ndarray,
    unlisted_hi: np.ndarray,
    truncation: float,
) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray], int, int]:
    Rc, n = g0.shape
    # 1-D mass tables: for row r and dimension d, the bounds on the distinct cell intervals of the grid
    # intervals g0..g1, at position r·width[d] + j (padded to the chunk's widest range)
    i0 = np.stack([index.start[d][g0[:, d]] for d in range(n)], axis=1)
    i1 = np.stack([index.start[d][g1[:, d] + 1] for d in range(n)], axis=1)
    width = (i1 - i0).max(axis=0)
    if index.plain:  # every position is gathered by the outer product
        t_lo, t_hi = _mass_tables(index, i0, width, m_lo, m_hi, s_lo, s_hi, None)
        rk, ck, hk, lk, dropped_sum, dropped_cnt, n_candidates = _candidates_dense(
            index, g0, g1, i1 - i0, width, t_lo, t_hi, truncation
        )
    else:
        rr, cell = _enumerate_candidates(index, g0, g1)
        pos = [rr * int(width[d]) + (index.iv[cell, d] - i0[rr, d]) for d in range(n)]
        t_lo, t_hi = _mass_tables(index, i0, width, m_lo, m_hi, s_lo, s_hi, pos)
        rk, ck, hk, lk, dropped_sum, dropped_cnt, n_candidates = _candidates_gather(
            N, Rc, rr, cell, pos, t_lo, t_hi, truncation
        )
    # Successors whose certified lower bound is below the smallest normal double (the outside state
    # included) join the lump instead of being stored with a raised lower bound (module docstring).
    unnormal = lk < TINY
    if unnormal.any():
        dropped_sum = dropped_sum + np.bincount(rk[unnormal], weights=hk[unnormal], minlength=Rc)
        dropped_cnt = dropped_cnt + np.bincount(rk[unnormal], minlength=Rc)
        normal = ~unnormal
        rk, ck, hk, lk = rk[normal], ck[normal], hk[normal], lk[normal]
    out_kept = out_lo >= TINY
    dropped_sum = dropped_sum + np.where(out_kept, 0.0, out_hi)
    dropped_cnt = dropped_cnt + ~out_kept
    out_lo = np.where(out_kept, out_lo, 0.0)  # a moved outside entry has no lower bound in the row
    n_dropped = int(dropped_cnt.sum())

    # the lump: everything dropped, moved or not enumerated
    kept_cnt = np.bincount(rk, minlength=Rc)
    lump_up = (dropped_sum * (1.0 + EPS * (dropped_cnt + 2)) + unlisted_hi) * (1.0 + 2.0 * EPS)
    need_lump = (dropped_cnt > 0) | (unlisted_hi > 0)
    lump_hi = np.where(need_lump, np.minimum(np.maximum(lump_up, LUMP_EPSILON), 1.0), 0.0)

    # room for δ: 1 − Σ kept lower (outside included), the sum rounded up
    lo_sum = np.bincount(rk, weights=lk, minlength=Rc) + out_lo
    need = np.where(need_lump, LUMP_EPSILON, 0.0)
    room = room_below_one(lo_sum, kept_cnt)
    bad = room < need
    if bad.any():
        # (a moved outside entry has out_lo 0 and is never the largest: kept lower bounds are ≥ TINY)
        lk, out_lo = _make_room(rk, lk, out_lo, kept_cnt, bad, need - room + need)
        lo_sum = np.bincount(rk, weights=lk, minlength=Rc) + out_lo
        room = room_below_one(lo_sum, kept_cnt)
        if np.any(room < need):
            r = int(np.argmax(room < need))
            raise ImdpError(f"internal error: row {r} of a chunk cannot fit its lower bounds (please report)")
    delta = np.minimum(need, room)

    # assemble rows: kept cells (ascending), outside (N) where kept, truncated (N + 1)
    counts = kept_cnt + out_kept + need_lump
    ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    E = int(ptr[-1])
    col = np.empty(E, dtype=np.int64)
    lo = np.empty(E)
    hi_out = np.empty(E)
    first_kept = np.concatenate([[0], np.cumsum(kept_cnt)[:-1]])
    pos = ptr[rk] + (np.arange(rk.size) - first_kept[rk])
    col[pos], lo[pos], hi_out[pos] = ck, lk, hk
    p_out = ptr[:-1] + kept_cnt
    ko = np.flatnonzero(out_kept)
    col[p_out[ko]], lo[p_out[ko]], hi_out[p_out[ko]] = N, out_lo[ko], out_hi[ko]
    lr = np.flatnonzero(need_lump)
    p_lump = p_out[lr] + out_kept[lr]
    col[p_lump], lo[p_lump], hi_out[p_lump] = N + 1, delta[lr], lump_hi[lr]
    return (counts, col, lo, hi_out, lump_hi), n_candidates, n_dropped


def _mass_tables(
    index: _GridIndex,
    i0: np.ndarray,
    width: np.ndarray,
    m_lo: np.ndarray,
    m_hi: np.ndarray,
    s_lo: np.ndarray,
    s_hi: np.ndarray,
    needed: list[np.ndarray] | None,
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per dimension d, the flat table (Rc·width[d],) of the 1-D mass bounds of interval i0[r, d] + j of
    row r at position r·width[d] + j (positions past the last interval repeat it; they are never read).

    ``needed``: per dimension the positions that will be read (the rows' candidate cells); only those are
    evaluated and the others are left 0. The bounds are elementwise in the interval and the row, so the
    entries read are bit for bit those of the full table (None: all of them; the plain grid reads every
    one). On a refined partition the range of a row holds every distinct interval of every cell in its grid
    intervals, most of which belong to no candidate of that row (Dubins, 5 × 3,680 splits, round 5: 47 per
    row and dimension on average)."""
    Rc = i0.shape[0]
    t_lo: list[np.ndarray] = []
    t_hi: list[np.ndarray] = []
    last = [u.shape[0] - 1 for u in index.u_lo]
    for d in range(i0.shape[1]):  # loop over dimensions only
        w = int(width[d])
        if needed is None:  # the whole (Rc, w) table, the row's parameters broadcast along it
            j = np.minimum(i0[:, d, None] + np.arange(w), last[d])
            lo_d, hi_d = _interval_bounds_from_sigma(
                index.u_lo[d][j], index.u_hi[d][j], m_lo[:, d, None], m_hi[:, d, None], s_lo[:, d, None],
                s_hi[:, d, None], floor=0.0,  # a product of factors floored at TINY would not be a lower bound
            )
            t_lo.append(lo_d.reshape(-1))
            t_hi.append(hi_d.reshape(-1))
            continue
        mask = np.zeros(Rc * w, dtype=bool)
        mask[needed[d]] = True
        where = np.flatnonzero(mask)
        r, jj = np.divmod(where, w)
        j = np.minimum(i0[r, d] + jj, last[d])
        lo_d, hi_d = _interval_bounds_from_sigma(
            index.u_lo[d][j], index.u_hi[d][j], m_lo[r, d], m_hi[r, d], s_lo[r, d], s_hi[r, d], floor=0.0,
        )
        full_lo, full_hi = np.zeros(Rc * w), np.zeros(Rc * w)
        full_lo[where], full_hi[where] = lo_d, hi_d
        t_lo.append(full_lo)
        t_hi.append(full_hi)
    return t_lo, t_hi


Candidates = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]


def _candidates_dense(
    index: _GridIndex,
    g0: np.ndarray,
    g1: np.ndarray,
    lens: np.ndarray,
    width: np.ndarray,
    t_lo: list[np.ndarray],
    t_hi: list[np.ndarray],
    truncation: float,
) -> Candidates:
    """Plain grid: the successor bounds of a row are an outer product of its 1-D tables.

    hi[r, j_1, …, j_n] = Π_d t_hi[d][r, j_d] over the (padded) index box; padding has upper bound 0 and
    is neither kept nor counted. Kept entries come out of np.nonzero in C order: rows ascending and,
    within a row, grid cells ascending (the flat grid index grows with the last dimension fastest).
    """
    Rc, n = g0.shape
    hi = np.ones((Rc,) + tuple(int(w) for w in width))
    for d in range(n):
        td = t_hi[d].reshape(Rc, int(width[d])).copy()
        td[np.arange(int(width[d]))[None, :] >= lens[:, d, None]] = 0.0  # padding
        shape = [Rc] + [1] * n
        shape[d + 1] = int(width[d])
        hi *= td.reshape(shape)
    hi *= 1.0 + REL_SPECIAL  # Π of upper bounds, rounded up (the + TINY pad is added to kept ones)
    keep = (hi >= truncation) & (hi > 0)
    dropped = np.where(keep, 0.0, hi).reshape(Rc, -1)
    dropped_sum = dropped.sum(axis=1) + TINY * (
        np.prod(lens, axis=1) - np.count_nonzero(keep.reshape(Rc, -1), axis=1)
    )
    n_valid = np.prod(lens, axis=1)
    idx = np.nonzero(keep)
    del keep, dropped
    rk = idx[0].astype(np.int64)
    hk = np.minimum(hi[idx] + TINY, 1.0)
    del hi
    lo = np.ones(rk.size)
    gm = []
    for d in range(n):
        jd = idx[d + 1]
        lo *= t_lo[d].reshape(Rc, int(width[d]))[rk, jd]
        gm.append(g0[rk, d] + jd)
    lk = np.minimum(lo * (1.0 - REL_SPECIAL), 1.0)  # Π of lower bounds, rounded down (may be < TINY)
    ck = np.asarray(np.ravel_multi_index(tuple(gm), tuple(index.grid_shape)), dtype=np.int64)
    dropped_cnt = n_valid - np.bincount(rk, minlength=Rc)
    return rk, ck, hk, lk, dropped_sum, dropped_cnt, int(n_valid.sum())


def _enumerate_candidates(index: _GridIndex, g0: np.ndarray, g1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row, cell) of every partition cell inside each row's grid index box [g0, g1]: the (row, grid cell)
    pairs in C order of the box (last dimension fastest), each grid cell expanded to the partition's cells
    inside it."""
    Rc, n = g0.shape
    lens = g1 - g0 + 1
    n_gc = np.prod(lens, axis=1)
    rr = np.repeat(np.arange(Rc, dtype=np.int64), n_gc)
    t = np.arange(rr.size, dtype=np.int64) - np.repeat(np.cumsum(n_gc) - n_gc, n_gc)
    gm = np.empty((rr.size, n), dtype=np.int64)
    for d in range(n - 1, -1, -1):
        ld = lens[rr, d]
        gm[:, d] = g0[rr, d] + t % ld
        t //= ld
    flat = np.asarray(np.ravel_multi_index(tuple(gm.T), tuple(index.grid_shape)), dtype=np.int64)
    del gm, t
    if index.plain:
        return rr, flat
    cnt = index.grid_count[flat]
    rr = np.repeat(rr, cnt)
    first = np.repeat(index.grid_start[flat], cnt)
    within = np.arange(rr.size, dtype=np.int64) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    return rr, index.order[first + within]


def _candidates_gather(
    N: int,
    Rc: int,
    rr: np.ndarray,
    cell: np.ndarray,
    pos: list[np.ndarray],
    t_lo: list[np.ndarray],
    t_hi: list[np.ndarray],
    truncation: float,
) -> Candidates:
    """Any partition: the candidates (rr, cell) of :func:`_enumerate_candidates`, each cell's 1-D factors
    gathered from the tables at its positions ``pos[d]`` (:func:`_mass_tables`)."""
    n = len(pos)
    # upper bounds first; lower bounds only for the kept successors
    hi_f = np.empty((n, rr.size))
    for d in range(n):
        hi_f[d] = t_hi[d][pos[d]]
    hi = np.minimum(np.prod(hi_f, axis=0) * (1.0 + REL_SPECIAL) + TINY, 1.0)  # Π of upper bounds, rounded up
    del hi_f
    keep = hi >= truncation
    dropped_sum = np.bincount(rr[~keep], weights=hi[~keep], minlength=Rc)
    dropped_cnt = np.bincount(rr[~keep], minlength=Rc)
    rk, ck, hk = rr[keep], cell[keep], hi[keep]
    lo_f = np.empty((n, rk.size))
    for d in range(n):
        lo_f[d] = t_lo[d][pos[d][keep]]
    lk = np.minimum(np.prod(lo_f, axis=0) * (1.0 - REL_SPECIAL), 1.0)  # Π of lower bounds, rounded down
    del lo_f
    o = np.argsort(rk * N + ck, kind="stable")  # columns ascending within each row
    rk, ck, hk, lk = rk[o], ck[o], hk[o], lk[o]
    return rk, ck, hk, lk, dropped_sum, dropped_cnt, int(rr.size)


def _make_room(
    rk: np.ndarray,
    lk: np.ndarray,
    out_lo: np.ndarray,
    kept_cnt: np.ndarray,
    bad: np.ndarray,
    amount: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Lower the largest lower bound of each ``bad`` row by at least ``amount`` (sound: looser)."""
    lk = lk.copy()
    out_lo = out_lo.copy()
    Rc = out_lo.shape[0]
    best = np.full(Rc, -1.0)
    np.maximum.at(best, rk, lk)
    use_out = out_lo >= best
    for_rows = bad & use_out
    out_lo[for_rows] = np.maximum(out_lo[for_rows] * (1.0 - 8.0 * EPS) - amount[for_rows], TINY)
    rows_k = bad & ~use_out
    if rows_k.any():
        is_best = rows_k[rk] & (lk == best[rk])
        # the first entry of each such row that attains the maximum
        idx = np.flatnonzero(is_best)
        _, first = np.unique(rk[idx], return_index=True)
        e = idx[first]
        lk[e] = np.maximum(lk[e] * (1.0 - 8.0 * EPS) - amount[rk[e]], TINY)
    return lk, out_lo


# ---------------------------------------------------------------------------------------------------
# Assembling the IMDP, merging and rebuilding blocks


def merge_blocks(blocks: Sequence[RowBlock]) -> RowBlock:
    """One block from blocks over disjoint cell sets of the same partition (rows sorted by cell)."""
    if not blocks:
        raise ImdpError("merge_blocks needs at least one block")
    A, N = blocks[0].n_actions, blocks[0].n_cells
    for b in blocks:
        if b.n_actions != A or b.n_cells != N:
            raise ImdpError("blocks to merge must come from the same partition and action set")
    if len(blocks) == 1 and np.all(np.diff(blocks[0].cells) > 0):
        return blocks[0]  # already one block in cell order
    cells = np.concatenate([b.cells for b in blocks])
    order = np.argsort(cells, kind="stable")
    if np.any(np.diff(cells[order]) == 0):
        raise ImdpError("blocks to merge overlap (a cell has rows in two blocks)")
    # rows of block-cell order → sorted order, moving whole rows
    counts = np.concatenate([np.diff(b.row_ptr) for b in blocks])
    starts = np.concatenate([b.row_ptr[:-1] + off for b, off in zip(blocks, _offsets(blocks))])
    row_order = (order[:, None] * A + np.arange(A)).reshape(-1)
    cnt = counts[row_order]
    src = np.repeat(starts[row_order], cnt) + (
        np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    )
    col = np.concatenate([b.col for b in blocks])[src]
    lo = np.concatenate([b.lo for b in blocks])[src]
    hi = np.concatenate([b.hi for b in blocks])[src]
    return RowBlock(
        cells=cells[order],
        n_actions=A,
        n_cells=N,
        row_ptr=np.concatenate([[0], np.cumsum(cnt)]).astype(np.int64),
        col=col,
        lo=lo,
        hi=hi,
        lump_hi=np.concatenate([b.lump_hi for b in blocks])[row_order],
        bounds=PosteriorBounds.concat([b.bounds for b in blocks]).take(order),
        noise_var=blocks[0].noise_var,
        truncation=max(b.truncation for b in blocks),
        n_candidates=sum(b.n_candidates for b in blocks),
        n_dropped=sum(b.n_dropped for b in blocks),
        seconds=sum(b.seconds for b in blocks),
    )


def _offsets(blocks: Sequence[RowBlock]) -> list[int]:
    out, acc = [], 0
    for b in blocks:
        out.append(acc)
        acc += b.n_transitions
    return out


def rebuild_after_split(
    old: RowBlock,
    partition: Partition,
    parent: np.ndarray,
    bounds: PosteriorBounds,
    noise_var: np.ndarray,
    truncation: float = 1e-9,
    progress: Progress | None = None,
    min_reuse_share: float = 0.0,
    executor: Executor | None = None,
) -> RowBlock:
    """Rows of a refined partition, reusing the old rows where that is exact.

    ``partition, parent = old_partition.split(...)``; ``bounds`` are the posterior bounds over the NEW
    partition's cells, arrays (n_actions, N_new, n). A row of an unsplit cell is reused (columns renumbered)
    when its box, noise and truncation are unchanged and none of its kept successors was split; every
    other row is recomputed. When the reusable rows hold less than ``min_reuse_share`` of the old
    transitions, all rows are recomputed instead: renumbering costs more than it saves then
    (Dubins, 9,200 of 25,600 cells split: 26 % of the cells, fewer of the transitions, reusable; 13.6 s
    against 12.0 s for a fresh build).

    Memory: the new rows are written in cell order, one piece of new cells at a time
    (:func:`_rebuilt_pieces`), into arrays grown in place, so besides the old rows (the previous round's
    IMDP, which the caller holds) the peak is the new rows plus one piece's reused and recomputed rows;
    no second copy of the transitions is made (it was three before: the reused block, the recomputed
    block and their merge).
    """
    t0 = time.perf_counter()
    parent = np.asarray(parent, dtype=np.int64).reshape(-1)
    N_new, N_old, A = partition.n_cells, old.n_cells, old.n_actions
    if parent.shape != (N_new,) or (parent.size and (parent.min() < 0 or parent.max() >= N_old)):
        raise ImdpError(f"parent must map each of the {N_new} new cells to an old cell in 0..{N_old - 1}")
    if old.cells.shape != (N_old,):
        raise ImdpError(
            "rebuild_after_split needs the old block of ALL cells (e.g. from build_rows(..., None))"
        )
    n_children = np.bincount(parent, minlength=N_old)
    split_old = n_children != 1
    new_of_old = np.full(N_old + 2, -1, dtype=np.int64)
    unsplit_new = np.flatnonzero(~split_old[parent])
    new_of_old[parent[unsplit_new]] = unsplit_new
    new_of_old[N_old], new_of_old[N_old + 1] = N_new, N_new + 1
    noise = np.asarray(noise_var, dtype=np.float64).reshape(-1)
    _check_bounds(bounds, A, N_new, partition.dim, "rebuild_after_split (the refined partition)")
    _check_inputs(partition, bounds, noise, N_new, float(truncation))
    same_setup = np.array_equal(noise, old.noise_var) and float(truncation) == old.truncation
    # reusable rows: unsplit cell, same box, no kept successor split
    touches = _rows_touching(old, split_old)
    reuse_row = np.zeros((N_new, A), dtype=bool)
    if same_setup and unsplit_new.size:
        po = parent[unsplit_new]
        same_box = _same_bounds(old.bounds.take(po), bounds.take(unsplit_new)).T  # (cells, A)
        reuse_row[unsplit_new] = same_box & ~touches.reshape(N_old, A)[po]
    reuse_cell: np.ndarray = np.asarray(reuse_row.all(axis=1))  # whole cells (all actions): pieces stay cell-aligned
    keep_new = np.flatnonzero(reuse_cell)
    row_entries = np.diff(old.row_ptr).reshape(N_old, A).sum(axis=1)
    reused_share = float(row_entries[parent[keep_new]].sum()) / max(1, old.n_transitions)
    if reused_share < min_reuse_share:
        reuse_cell[:] = False
        keep_new = keep_new[:0]
    n_recompute = N_new - keep_new.size
    if progress is not None:
        progress(f"{keep_new.size} of {N_new} cells keep their rows ({100 * reused_share:.0f} % of the "
                 f"transitions reusable), {n_recompute} recomputed")
    if keep_new.size == 0:
        return build_rows(partition, None, bounds, noise, truncation, progress, executor)

    out = _GrowingRows()
    for e, piece, n_cand, n_drop in _rebuilt_pieces(old, partition, parent, new_of_old, reuse_cell, bounds,
                                                    noise, float(truncation), executor):
        out.append(piece, n_cand, n_drop)
        del piece
        if out.n_transitions > MAX_TRANSITIONS:
            raise ImdpError(
                f"the refined abstraction would have more than {MAX_TRANSITIONS:,} transitions "
                f"({out.n_transitions:,} after {e:,} of {N_new:,} cells; about 16 GB for the product and Storm); "
                "refine fewer cells per round (--refine-count)"
            )
        if progress is not None:
            progress(f"transition rows {e * A}/{N_new * A} ({100.0 * e / max(N_new, 1):.0f} %)", e * A, N_new * A)
    return out.block(np.arange(N_new, dtype=np.int64), A, N_new, bounds, noise, float(truncation),
                     time.perf_counter() - t0)


def _rows_touching(old: RowBlock, split_old: np.ndarray, entries_per_slice: int = 1 << 22) -> np.ndarray:
    """(old rows,) bool: whether the row has a kept successor among the split cells. Computed over slices
    of rows of about ``entries_per_slice`` entries, so that no temporary is as long as the transitions."""
    N_old = old.n_cells
    R = old.n_rows
    touches = np.zeros(R, dtype=bool)
    ptr = old.row_ptr
    r0 = 0
    while r0 < R:
        r1 = int(np.searchsorted(ptr, ptr[r0] + entries_per_slice, side="right")) - 1
        r1 = min(R, max(r1, r0 + 1))
        e0, e1 = int(ptr[r0]), int(ptr[r1])
        c = old.col[e0:e1]
        hit = c < N_old
        hit[hit] = split_old[c[hit]]
        nonempty = np.flatnonzero(np.diff(ptr[r0:r1 + 1]) > 0)
        if nonempty.size:  # each non-empty row's segment runs to the next non-empty row's start: its own end
            touches[r0 + nonempty] = np.logical_or.reduceat(hit, ptr[r0 + nonempty] - e0)
        r0 = r1
    return touches


def _rebuilt_pieces(
    old: RowBlock,
    partition: Partition,
    parent: np.ndarray,
    new_of_old: np.ndarray,
    reuse_cell: np.ndarray,
    bounds: PosteriorBounds,
    noise: np.ndarray,
    truncation: float,
    executor: Executor | None,
):
    """The new rows in cell order, one piece of new cells (chunk_ranges: fixed, whatever the executor) at a
    time: (cells done, (counts, col, lo, hi, lump_hi), candidates, dropped). A piece's recomputed cells are
    one chunk of :func:`_rows_of_cells` (through ``executor``, so Dask workers compute them while the driver
    copies), its reused cells are the old rows renumbered; the two are interleaved by cell."""
    N_new, A = partition.n_cells, old.n_actions
    pieces = chunk_ranges(N_new)
    recompute = np.flatnonzero(~reuse_cell)
    shared = _RowsShared(_grid_index(partition), N_new, noise, truncation, recompute.size * A)
    rc_of_piece = [(int(np.searchsorted(recompute, s)), int(np.searchsorted(recompute, e))) for s, e in pieces]
    tasks = ((i0 * A, bounds.take(recompute[i0:i1])) for i0, i1 in rc_of_piece if i1 > i0)
    computed = iter((executor or SERIAL).map(_rows_of_cells, tasks, shared))
    for (s, e), (i0, i1) in zip(pieces, rc_of_piece):
        cells = np.arange(s, e, dtype=np.int64)
        kept = cells[reuse_cell[s:e]]
        reused = _renumbered_rows(old, parent[kept], new_of_old)
        if i1 > i0:
            fresh, n_cand, n_drop = next(computed)
        else:
            fresh, n_cand, n_drop = _no_rows(), 0, 0
        yield e, _interleaved(reuse_cell[s:e], reused, fresh, A), n_cand, n_drop


def _no_rows() -> tuple[np.ndarray, ...]:
    i, f = np.zeros(0, dtype=np.int64), np.zeros(0)
    return i, i, f, f, f


def _renumbered_rows(old: RowBlock, old_cells: np.ndarray, new_of_old: np.ndarray) -> tuple[np.ndarray, ...]:
    """The old rows of ``old_cells`` (unsplit, reusable) with their columns renumbered to the new partition,
    columns ascending within each row again: (counts, col, lo, hi, lump_hi) in (cell, action) row order."""
    A = old.n_actions
    old_rows = (old_cells[:, None] * A + np.arange(A)).reshape(-1)
    cnt = np.diff(old.row_ptr)[old_rows]
    src = np.repeat(old.row_ptr[old_rows], cnt) + (
        np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    )
    col = new_of_old[old.col[src]]
    # renumbering may reorder columns (the new cells of split cells come last): restore ascending order
    o = np.lexsort((col, np.repeat(np.arange(cnt.size), cnt)))
    return cnt, col[o], old.lo[src[o]], old.hi[src[o]], old.lump_hi[old_rows]


def _interleaved(is_reused: np.ndarray, reused: tuple[np.ndarray, ...], fresh: tuple[np.ndarray, ...],
                 A: int) -> tuple[np.ndarray, ...]:
    """Rows of consecutive cells in cell order from the reused cells' rows (``is_reused``) and the other
    cells' rows, both in cell order: (counts, col, lo, hi, lump_hi)."""
    C = is_reused.size
    if not is_reused.any():
        return fresh
    if is_reused.all():
        return reused
    # source row of each output row: reused rows come first in the concatenation, fresh rows after them
    n_re = int(is_reused.sum())
    src_cell = np.empty(C, dtype=np.int64)
    src_cell[is_reused] = np.arange(n_re)
    src_cell[~is_reused] = n_re + np.arange(C - n_re)
    row_src = (src_cell[:, None] * A + np.arange(A)).reshape(-1)
    counts = np.concatenate([reused[0], fresh[0]])
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    cnt = counts[row_src]
    src = np.repeat(starts[row_src], cnt) + (np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt))
    entries = tuple(np.concatenate([r, f])[src] for r, f in zip(reused[1:4], fresh[1:4]))
    return (cnt,) + entries + (np.concatenate([reused[4], fresh[4]])[row_src],)


def _same_bounds(a: PosteriorBounds, b: PosteriorBounds) -> np.ndarray:
    """(n_actions, n_cells): whether all four bounds of a (action, cell) pair are equal in a and b."""
    same = np.ones(a.shape[:2], dtype=bool)
    for x, y in zip(a.to_arrays().values(), b.to_arrays().values()):
        same &= np.all(x == y, axis=2)
    return same


def rows_of_imdp(imdp: IMDP, bounds: PosteriorBounds, noise_var: np.ndarray, truncation: float) -> RowBlock:
    """The :class:`RowBlock` an IMDP of :func:`assemble_imdp` was made from, given the posterior bounds it
    was built from (arrays (n_actions, n_cells, n)) and its noise and truncation: a stored round's rows for
    :func:`rebuild_after_split`. The cells' rows are the IMDP's first n_cells·A rows, in the same order."""
    N = imdp.n_cells
    A = len(imdp.action_names)
    n = imdp.cell_lower.shape[1] if imdp.cell_lower is not None else bounds.shape[-1]
    _check_bounds(bounds, A, N, n, "rows_of_imdp")
    expect_group = np.arange(N + 1, dtype=np.int64) * A
    if (imdp.special_states != {OUTSIDE: N, TRUNCATED: N + 1} or imdp.n_states != N + 2
            or not np.array_equal(imdp.row_group[: N + 1], expect_group)
            or not np.array_equal(imdp.row_action[: N * A], np.tile(np.arange(A), N))):
        raise ImdpError("rows_of_imdp needs an IMDP made by assemble_imdp (A rows per cell, outside, truncated)")
    R = N * A
    E = int(imdp.row_ptr[R])
    col = imdp.col[:E]
    entry_row = np.repeat(np.arange(R, dtype=np.int64), np.diff(imdp.row_ptr[: R + 1]))
    lump_hi = np.zeros(R)
    is_lump = col == N + 1
    lump_hi[entry_row[is_lump]] = imdp.hi[:E][is_lump]
    return RowBlock(
        # views, not copies: a rebuild only reads the old rows (5D: 32 M entries, 0.8 GB)
        cells=np.arange(N, dtype=np.int64), n_actions=A, n_cells=N, row_ptr=imdp.row_ptr[: R + 1],
        col=col, lo=imdp.lo[:E], hi=imdp.hi[:E], lump_hi=lump_hi, bounds=bounds,
        noise_var=np.asarray(noise_var, dtype=np.float64).reshape(-1), truncation=float(truncation),
        n_candidates=0, n_dropped=0, seconds=0.0,
    )


def assemble_imdp(
    partition: Partition, block: RowBlock, action_names: Sequence[str], check: bool = True, consume: bool = False
) -> IMDP:
    """The IMDP of a block holding the rows of every cell; adds the absorbing special states.

    ``consume``: the block's entry arrays become the IMDP's, grown in place by the two special rows (no
    second copy of the transitions); the block must not be used afterwards."""
    N, A = partition.n_cells, block.n_actions
    if block.n_cells != N or not np.array_equal(block.cells, np.arange(N)):
        raise ImdpError(
            "assemble_imdp needs the rows of every cell of this partition (merge the blocks first)"
        )
    if len(action_names) != A:
        raise ImdpError(f"{len(action_names)} action names given for {A} actions")
    S = N + 2
    row_group = np.concatenate([np.arange(N + 1) * A, [N * A + 1, N * A + 2]]).astype(np.int64)
    row_action = np.concatenate([np.tile(np.arange(A), N), [SINK_ACTION, SINK_ACTION]]).astype(np.int64)
    E = block.n_transitions
    row_ptr = np.concatenate([block.row_ptr, [E + 1, E + 2]]).astype(np.int64)
    col = _appended(block.col, [N, N + 1], consume)
    lo = _appended(block.lo, [1.0, 1.0], consume)
    hi = _appended(block.hi, [1.0, 1.0], consume)
    labels = tuple(
        np.flatnonzero(partition.label == p).astype(np.int64) for p in range(len(partition.propositions))
    )
    return IMDP(
        n_states=S,
        action_names=tuple(action_names),
        row_group=row_group,
        row_action=row_action,
        row_ptr=row_ptr,
        col=col,
        lo=lo,
        hi=hi,
        propositions=tuple(partition.propositions),
        labels=labels,
        n_cells=N,
        special_states={OUTSIDE: N, TRUNCATED: N + 1},
        cell_lower=partition.lower,
        cell_upper=partition.upper,
        check=check,
    )


def _appended(arr: np.ndarray, tail: list[float], in_place: bool) -> np.ndarray:
    """``arr`` followed by ``tail``: grown in place where allowed and ``arr`` owns its data (see _Growing)."""
    if not (in_place and arr.flags.owndata and arr.flags.c_contiguous):
        return np.concatenate([arr, tail])
    n = arr.shape[0]
    arr.resize(n + len(tail), refcheck=False)
    arr[n:] = tail
    return arr


@dataclass(frozen=True)
class Abstraction:
    """The IMDP with the rows it came from (for a later :func:`rebuild_after_split`) and a report."""

    imdp: IMDP
    rows: RowBlock = field(repr=False)
    report: AbstractionReport


def build_abstraction(
    partition: Partition,
    bounds: PosteriorBounds,
    noise_var: np.ndarray,
    action_names: Sequence[str],
    truncation: float = 1e-9,
    progress: Progress | None = None,
    executor: Executor | None = None,
) -> Abstraction:
    """The IMDP abstraction of the learned model over ``partition`` (see the module docstring), with the rows
    it came from and an :class:`AbstractionReport` (transitions, time).

    bounds: arrays (n_actions, n_cells, n), the bounds of the posterior mean and posterior variance of
    f(x, a) over each cell; noise_var (n,) the noise variances.
    """
    t0 = time.perf_counter()
    block = build_rows(partition, None, bounds, noise_var, truncation, progress, executor)
    imdp = assemble_imdp(partition, block, action_names)
    report = AbstractionReport.of(block, imdp.n_states)
    report = dataclasses.replace(report, seconds=time.perf_counter() - t0)  # rows + assembly + checks
    return Abstraction(imdp=imdp, rows=block, report=report)
