"""Branch and bound over sub-boxes of kernel-input boxes, on the enclosures of bounds/enclosures.py.

While the gap between a box's bound and the best value attained at sampled points of the box exceeds a
tolerance, its sub-boxes are halved along their widest side. A sub-box is dropped only if every one of its
four bounds is beaten (with margin) by a value attained in the same box, which cannot remove the sub-box
holding a true extreme; the box's bound is the extreme over ALL remaining sub-boxes (docs/soundness.md §4).

Speed (measured on the Dubins benchmark grid, m = 400, see BENCHMARKS.md): the element-wise work runs on
slices of 128 sub-boxes, whose temporaries stay in cache, and the trmm on slices of 512; BLAS is held to
one thread (its own threads spin between the small products; bounds/posterior.py sets the limit); chunks of
boxes can run on a thread pool (BranchAndBound.threads, off by default: it did not pay on two cores);
in branch and bound the halves of a sub-box recompute only the enclosures that can still tighten them
(see _bnb_chunk). Together 3-3.6x less CPU time than computing every enclosure on 2048-row slices, with
the same bounds on that benchmark.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from dkl2prism.bounds.device import kernel_ops
from dkl2prism.bounds.enclosures import (
    _bound_subboxes,
    _concat_subbox_bounds,
    _Prepared,
    _SubBoxBounds,
    _variance_bounds,
)
from dkl2prism.bounds.reference import _bound_subboxes_dense
from dkl2prism.errors import DataError


@dataclass(frozen=True)
class BranchAndBound:
    """How hard to tighten: split while a gap exceeds rel_tol * (attained range) + abs_tol * sqrt(s2) for the
    mean, or rel_tol * (attained range) + var_abs_tol * s2 for the variance (standardised units), for at
    most max_rounds halvings, with at most max_subboxes sub-boxes alive per chunk of chunk_boxes boxes."""

    max_rounds: int = 2
    rel_tol: float = 0.05
    abs_tol: float = 1e-3
    # the variance's absolute tolerance (times s2); its own, as the posterior variance is often far
    # below s2 (near the data it is of the order of the noise)
    var_abs_tol: float = 1e-4
    max_subboxes: int = 200_000
    chunk_boxes: int = 512
    # Sub-boxes bounded per vectorised call: (slice, m) temporaries of ~128 x 400 doubles stay in the CPU's
    # L2 cache; 2048-row slices spill to memory and run at half the speed (measured, m = 400).
    slice_subboxes: int = 128
    # The variance's triangular product runs at twice the speed on 512 sub-boxes at a time (BLAS blocks),
    # so it is computed on its own, larger slices.
    var_slice_subboxes: int = 512
    # Chunks of boxes are bounded on this many threads (numpy releases the GIL inside its loops); 0: one per
    # available core. One by default: on the 2-core development machine, quiet, two threads took 152 s of
    # wall and 195 s of CPU for the GP benchmark (bench_bounds.py), one thread 155 s / 157 s (the loops are
    # memory-bound: two threads contend for cache and memory bandwidth).
    threads: int = 1
    # Also intersect with interval arithmetic through L^{-1} (two more m x m products per sub-box). In the
    # measurements the Taylor/Lipschitz variance bounds were tighter nearly everywhere, so it is off by default.
    interval_cholesky: bool = False
    # One-dimensional kernel inputs are bounded on a shared grid of this many intervals per lengthscale
    # (0: bound every box directly with branch and bound).
    grid_per_lengthscale: int = 256
    # The kernel enclosures' array backend (bounds/device.py): None computes them in numpy (the default, and
    # what [compute] device = "cpu" runs); a torch device ("cuda", or "cpu" to test the torch path without a
    # GPU) computes them in torch float64 there. Branch and bound's bookkeeping stays in numpy either way.
    torch_device: str | None = None

    def __post_init__(self) -> None:
        sizes = (self.max_subboxes, self.chunk_boxes, self.slice_subboxes, self.var_slice_subboxes)
        if self.max_rounds < 0 or min(sizes) < 1:
            raise DataError(
                "BranchAndBound: max_rounds must be >= 0; max_subboxes, chunk_boxes and the slice sizes >= 1"
            )
        if self.threads < 0:
            raise DataError("BranchAndBound: threads must be >= 0 (0: one per available core)")
        if not (self.rel_tol >= 0 and self.abs_tol >= 0):
            raise DataError("BranchAndBound: rel_tol and abs_tol must be >= 0")
        if self.torch_device is not None and self.interval_cholesky:
            raise DataError(
                "BranchAndBound: interval_cholesky has only the numpy form (bounds/reference.py); it does not run "
                f"on torch device {self.torch_device!r}: leave torch_device None or interval_cholesky False"
            )


NO_SPLITTING = BranchAndBound(max_rounds=0)


def _bound_in_slices(
    pre: _Prepared,
    c: np.ndarray,
    h: np.ndarray,
    bnb: BranchAndBound,
    want_seen: bool = True,
    termwise: bool = True,
    variance: bool = True,
) -> _SubBoxBounds:
    """_bound_subboxes on slices of at most ``bnb.slice_subboxes`` sub-boxes (bounds the temporaries),
    the variance on slices of ``bnb.var_slice_subboxes``."""
    if bnb.interval_cholesky:
        size = bnb.slice_subboxes
        parts = [_bound_subboxes_dense(pre, c[s : s + size], h[s : s + size], True) for s in range(0, len(c), size)]
        return _concat_subbox_bounds(parts)
    # the arithmetic in numpy, or in torch on bnb.torch_device (c and h copied there once, results back)
    xp = kernel_ops(bnb.torch_device)
    cx, hx = xp.asarray(c), xp.asarray(h)
    size = xp.slice_size(bnb.slice_subboxes)
    parts = [
        _bound_subboxes(pre, cx[s : s + size], hx[s : s + size], False, want_seen, termwise, False, xp)
        for s in range(0, c.shape[0], size)
    ]
    sb = _concat_subbox_bounds(parts)
    if variance:
        vsize = xp.slice_size(bnb.var_slice_subboxes)
        for s in range(0, c.shape[0], vsize):
            e = min(c.shape[0], s + vsize)
            sb.var_lo[s:e], sb.var_hi[s:e], sb.var_seen[s:e] = _variance_bounds(pre, cx[s:e], hx[s:e], xp)
    return sb


def _branch_and_bound_boxes(
    pre: _Prepared, zlo: np.ndarray, zhi: np.ndarray, bnb: BranchAndBound
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Standardised (mu_lo, mu_hi, var_lo, var_hi) over the kernel-input boxes [zlo, zhi] (N, p): branch and
    bound on chunks of ``bnb.chunk_boxes`` boxes, on ``bnb.threads`` threads."""
    N = zlo.shape[0]
    out = [np.empty(N) for _ in range(4)]
    threads = _thread_count(bnb)
    # The chunks do not depend on the thread count, so neither do the results (float results of BLAS
    # products can depend on how rows are grouped).
    size = bnb.chunk_boxes
    starts = range(0, N, size)

    def run(s: int) -> None:
        e = min(N, s + size)
        res = _bnb_chunk(pre, zlo[s:e], zhi[s:e], bnb)
        for o, r in zip(out, res):
            o[s:e] = r

    if threads <= 1 or len(starts) == 1:
        for s in starts:
            run(s)
    else:
        # Chunks are independent and write disjoint slices of out; map re-raises any worker's error.
        with ThreadPoolExecutor(max_workers=threads) as pool:
            list(pool.map(run, starts))
    return out[0], out[1], out[2], out[3]


def _thread_count(bnb: BranchAndBound) -> int:
    if bnb.threads:
        return bnb.threads
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _bnb_chunk(
    pre: _Prepared, zlo: np.ndarray, zhi: np.ndarray, bnb: BranchAndBound
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Branch and bound over the boxes of one chunk.

    Each round bounds the *alive* sub-boxes. Afterwards every alive sub-box is either
      - dropped: each of its four bounds is beaten, with margin, by a value attained in its box, so no
        extreme of the box lies in it;
      - frozen: its bounds are within tolerance of the attained values; they stay in the box's
        accumulators (``frz_*``) and it is not bounded again;
      - split in two along its widest side; the halves are alive next round.
    A box's bound in a round is the extreme over its frozen and alive sub-boxes, i.e. over all sub-boxes
    that can hold an extreme; the result is the tightest bound of any round (each is sound).

    Work saved on the halves (both keep every bound sound, since a bound valid on a box is valid on its
    sub-boxes and an intersection of fewer enclosures still encloses):
      - the variance is recomputed only where the parent's variance gap exceeded the tolerance; other
        halves carry the parent's variance bounds and its attained variance (attained in the same box);
      - the term-by-term mean enclosures (the costliest part) only where one of them was the parent's
        tightest mean bound; elsewhere the RKHS/Taylor bounds were tighter and stay so as boxes shrink
        (their slack is second order in the box size).
    """
    n_box = zlo.shape[0]
    inf = np.inf
    m_lo, m_hi = np.full(n_box, -inf), np.full(n_box, inf)
    v_lo, v_hi = np.full(n_box, -inf), np.full(n_box, inf)
    frz_m_lo, frz_m_hi = np.full(n_box, inf), np.full(n_box, -inf)
    frz_v_lo, frz_v_hi = np.full(n_box, inf), np.full(n_box, -inf)
    seen_m_lo, seen_m_hi = np.full(n_box, inf), np.full(n_box, -inf)
    seen_v_lo, seen_v_hi = np.full(n_box, inf), np.full(n_box, -inf)
    owner = np.arange(n_box)
    c = 0.5 * (zlo + zhi)
    h = 0.5 * (zhi - zlo)
    termwise = np.ones(n_box, dtype=bool)  # bound with the term-by-term mean enclosures
    with_var = np.ones(n_box, dtype=bool)  # recompute the variance (else: inherited)
    inh_v_lo = np.full(n_box, np.nan)
    inh_v_hi = np.full(n_box, np.nan)
    inh_v_seen = np.full(n_box, np.nan)
    m_scale = np.sqrt(pre.s2)
    for rnd in range(bnb.max_rounds + 1):
        # the attained values of the last round steer nothing, so they are not evaluated there
        sb = _bound_grouped(pre, c, h, bnb, rnd < bnb.max_rounds, termwise, with_var)
        if not np.all(with_var):
            keep = ~with_var
            sb.var_lo[keep] = inh_v_lo[keep]
            sb.var_hi[keep] = inh_v_hi[keep]
            sb.var_seen[keep] = inh_v_seen[keep]
        active = np.zeros(n_box, dtype=bool)
        active[owner] = True
        r_m_hi, r_m_lo = frz_m_hi.copy(), frz_m_lo.copy()
        r_v_hi, r_v_lo = frz_v_hi.copy(), frz_v_lo.copy()
        np.maximum.at(r_m_hi, owner, sb.mean_hi)
        np.minimum.at(r_m_lo, owner, sb.mean_lo)
        np.maximum.at(r_v_hi, owner, sb.var_hi)
        np.minimum.at(r_v_lo, owner, sb.var_lo)
        m_hi[active] = np.minimum(m_hi[active], r_m_hi[active])
        m_lo[active] = np.maximum(m_lo[active], r_m_lo[active])
        v_hi[active] = np.minimum(v_hi[active], r_v_hi[active])
        v_lo[active] = np.maximum(v_lo[active], r_v_lo[active])
        np.minimum.at(seen_m_lo, owner, sb.mean_seen_lo)
        np.maximum.at(seen_m_hi, owner, sb.mean_seen_hi)
        np.minimum.at(seen_v_lo, owner, sb.var_seen)
        np.maximum.at(seen_v_hi, owner, sb.var_seen)
        if rnd == bnb.max_rounds:
            break
        o = owner
        tol_m = (bnb.rel_tol * (seen_m_hi - seen_m_lo) + bnb.abs_tol * m_scale)[o]
        tol_v = (bnb.rel_tol * (seen_v_hi - seen_v_lo) + bnb.var_abs_tol * pre.s2)[o]
        # Attained values carry float error: beat them by the margins before dropping a sub-box.
        mm = 2.0 * (pre.mean_margin_base + pre.mean_margin_per_z2 * np.sum((np.abs(c) + h) ** 2, axis=1))
        vm = 2.0 * pre.var_margin
        gap_m_hi = sb.mean_hi - seen_m_hi[o]
        gap_m_lo = seen_m_lo[o] - sb.mean_lo
        gap_v_hi = sb.var_hi - seen_v_hi[o]
        gap_v_lo = seen_v_lo[o] - sb.var_lo
        useful = (gap_m_hi > -mm) | (gap_m_lo > -mm) | (gap_v_hi > -vm) | (gap_v_lo > -vm)
        var_split = with_var & ((gap_v_hi > tol_v) | (gap_v_lo > tol_v))
        split = (gap_m_hi > tol_m) | (gap_m_lo > tol_m) | var_split
        n_split = int(np.count_nonzero(split))
        if n_split == 0 or 2 * n_split > bnb.max_subboxes:
            break
        frz = useful & ~split
        np.maximum.at(frz_m_hi, o[frz], sb.mean_hi[frz])
        np.minimum.at(frz_m_lo, o[frz], sb.mean_lo[frz])
        np.maximum.at(frz_v_hi, o[frz], sb.var_hi[frz])
        np.minimum.at(frz_v_lo, o[frz], sb.var_lo[frz])
        c, h, owner = c[split], h[split], owner[split]
        termwise = np.tile((termwise & sb.termwise_won)[split], 2)
        with_var = np.tile(var_split[split], 2)
        inh_v_lo = np.tile(sb.var_lo[split], 2)
        inh_v_hi = np.tile(sb.var_hi[split], 2)
        inh_v_seen = np.tile(sb.var_seen[split], 2)
        # halve every split sub-box along its widest side (one lengthscale for all sides)
        d = np.argmax(h, axis=1)
        rows = np.arange(c.shape[0])
        h = h.copy()
        h[rows, d] *= 0.5
        step = np.zeros_like(c)
        step[rows, d] = h[rows, d]
        c = np.concatenate([c - step, c + step])
        h = np.concatenate([h, h])
        owner = np.concatenate([owner, owner])
    return m_lo, m_hi, np.maximum(v_lo, 0.0), np.minimum(v_hi, pre.s2 + 2.0 * pre.var_margin)


def _bound_grouped(
    pre: _Prepared,
    c: np.ndarray,
    h: np.ndarray,
    bnb: BranchAndBound,
    want_seen: bool,
    termwise: np.ndarray,
    with_var: np.ndarray,
) -> _SubBoxBounds:
    """_bound_in_slices with the enclosures chosen per sub-box: one call per (termwise, with_var) group,
    results put back in the sub-boxes' order (variance fields NaN where with_var is False)."""
    if np.all(termwise) and np.all(with_var):
        return _bound_in_slices(pre, c, h, bnb, want_seen)
    n = c.shape[0]
    fields = _SubBoxBounds.__dataclass_fields__
    out = {f: np.empty(n, dtype=bool if f == "termwise_won" else np.float64) for f in fields}
    for tw in (True, False):
        for va in (True, False):
            idx = np.flatnonzero((termwise == tw) & (with_var == va))
            if idx.size == 0:
                continue
            part = _bound_in_slices(pre, c[idx], h[idx], bnb, want_seen, tw, va)
            for f in fields:
                out[f][idx] = getattr(part, f)
    return _SubBoxBounds(**out)
