"""How much would per-dimension (decoupled) transition sets tighten a run's bounds? (issue 15, step 2: measure)

The IMDP lets nature pick any distribution over successor cells within the intervals
[Π_d lo_d, Π_d hi_d]. The true successor distribution from x is a *product* of per-dimension Gaussians
(diagonal noise, one GP per output), so nature's real freedom is a choice of one marginal per dimension
(Mathiesen et al. 2024, arXiv 2411.11803: orthogonally decoupled IMDPs). This benchmark keeps the run's
strategy σ and its certified p̌ / p̂ and iterates the decoupled Bellman operator from them:

    v ← T_od^σ(v),  T_od^σ(v)(c, q) = min over p_1 ∈ B_1(c), …, p_n ∈ B_n(c) of the recursive sum
    min_{p_1} Σ_{k_1} p_1(k_1) min_{p_2} Σ_{k_2} p_2(k_2) … Σ_{k_n} p_n(k_n) V(k, δ(q, L(k)))

with B_d(c) the box of marginals of dimension d over its slots (below X, X left of the window, the
window's grid intervals, X right of it, above X; each slot's interval the exact outward-rounded 1-D
Gaussian mass bounds, bounds/transitions.py), value 0 outside X and 0 on the slots beyond the window for
p̌ (1 for p̂). Soundness (why every iterate is a bound, argued for p̌; p̂ is the mirror image):

1. The recursive min is at most the min over product distributions (each inner min is taken pointwise,
   for every prefix, over a set that contains the product's marginal), so T_od^σ ≤ the true one-step
   operator and V_od^σ = lfp(T_od^σ) ≤ the true P(φ) under σ.
2. Every decoupled choice maps into the run's joint IMDP row: a cell's mass Π p_d(k_d) lies in
   [Π lo_d, Π hi_d] (the builder's interval), and mass on cells the row does not list goes to its
   ``truncated`` lump (value 0 for p̌: the joint nature can only do worse for the controller). Hence
   the joint robust value V^σ ≤ V_od^σ, and the run's certified p̌ ≤ V^σ ≤ V_od^σ.
3. T_od^σ is monotone, so v_0 = p̌ ≤ V_od^σ gives T_od^k(v_0) ≤ V_od^σ for every k. (``--from-trivial``
   starts from 0 and 1 instead, and needs only 1 and monotonicity.)

A measurement, not yet a certified engine: the sums of the recursive min are not rounded outward (errors of
a few ulp), and step 2 leans on the builder's intervals being products of these very factors.

Only for grid partitions (the initial round); the strategy is the run's (NO_ACTION states keep 0 / 1).

    .venv/bin/python benchmarks/decoupled_bounds.py runs/demo --sweeps 300
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

import dkl2prism
from dkl2prism.bounds.artifact import PosteriorBounds
from dkl2prism.bounds.transitions import _interval_bounds_from_sigma
from dkl2prism.io.rundir import RunDir

WINDOW_FLOOR = 1e-12  # grid intervals whose 1-D upper bound is below this join the slots beyond the window
ROW_CHUNK = 2048  # source states per vectorised Bellman evaluation


def marginal_boxes(P: Any, b: PosteriorBounds, noise: np.ndarray, action: np.ndarray, cells: np.ndarray
                   ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per dimension d: (k0 (R,), lo (R, w_d), hi (R, w_d)) of rows (cells[r], action[r]); slots: 0 below X,
    1 X left of the window, 2.. the window's grid intervals k0.., w_d−2 X right of it, w_d−1 above X."""
    out = []
    for d in range(P.dim):
        K = int(P.grid_shape[d])
        edges = P.state_space.lower[d] + P.grid_step[d] * np.arange(K + 1)
        edges[-1] = P.state_space.upper[d]
        m_lo, m_hi = b.mean_lo[action, cells, d][:, None], b.mean_hi[action, cells, d][:, None]
        s_lo = np.sqrt(b.var_lo[action, cells, d] + noise[d])[:, None]
        s_hi = np.sqrt(b.var_hi[action, cells, d] + noise[d])[:, None]
        lo_all, hi_all = _interval_bounds_from_sigma(edges[None, :-1], edges[None, 1:], m_lo, m_hi, s_lo, s_hi,
                                                     floor=0.0)
        big = hi_all >= WINDOW_FLOOR
        k0 = np.where(big.any(1), np.argmax(big, axis=1), 0)
        k1 = np.where(big.any(1), K - 1 - np.argmax(big[:, ::-1], axis=1), 0)
        w = int((k1 - k0).max()) + 1 + 4
        R = cells.size
        lo, hi = np.zeros((R, w)), np.zeros((R, w))
        j = np.arange(w - 4)[None, :]
        inside = k0[:, None] + j <= k1[:, None]
        kk = np.minimum(k0[:, None] + j, K - 1)
        lo[:, 2:-2] = np.where(inside, np.take_along_axis(lo_all, kk, 1), 0.0)
        hi[:, 2:-2] = np.where(inside, np.take_along_axis(hi_all, kk, 1), 0.0)
        inf = np.full((R, 1), np.inf)
        x_lo, x_hi = np.full((R, 1), edges[0]), np.full((R, 1), edges[-1])
        for slot, (a, c) in {0: (-inf, x_lo), w - 1: (x_hi, inf)}.items():
            lo[:, slot:slot + 1], hi[:, slot:slot + 1] = _interval_bounds_from_sigma(a, c, m_lo, m_hi, s_lo, s_hi,
                                                                                       floor=0.0)
        left, right = edges[k0][:, None], edges[k1 + 1][:, None]
        has_l, has_r = k0 > 0, k1 < K - 1
        lo_l, hi_l = _interval_bounds_from_sigma(x_lo, np.maximum(left, x_lo + 1e-300), m_lo, m_hi, s_lo, s_hi,
                                                 floor=0.0)
        lo_r, hi_r = _interval_bounds_from_sigma(np.minimum(right, x_hi - 1e-300), x_hi, m_lo, m_hi, s_lo, s_hi,
                                                 floor=0.0)
        lo[:, 1], hi[:, 1] = np.where(has_l, lo_l[:, 0], 0.0), np.where(has_l, hi_l[:, 0], 0.0)
        # the right slot sits after the window's last used position, at w − 2 (padding between is [0, 0])
        lo[:, w - 2], hi[:, w - 2] = np.where(has_r, lo_r[:, 0], 0.0), np.where(has_r, hi_r[:, 0], 0.0)
        out.append((k0, lo, hi))
    return out


def o_min(values: np.ndarray, lo: np.ndarray, hi: np.ndarray, maximise: bool) -> np.ndarray:
    """min (max) over p with lo ≤ p ≤ hi, Σ p = 1 of Σ p·values along the last axis (lo, hi broadcast)."""
    order = np.argsort(-values if maximise else values, axis=-1, kind="stable")
    v = np.take_along_axis(values, order, -1)
    lo_b, hi_b = np.broadcast_to(lo, values.shape), np.broadcast_to(hi, values.shape)
    l_s, h_s = np.take_along_axis(lo_b, order, -1), np.take_along_axis(hi_b, order, -1)
    room = 1.0 - l_s.sum(-1, keepdims=True)
    gap = h_s - l_s
    before = np.cumsum(gap, -1) - gap
    extra = np.clip(room - before, 0.0, gap)
    return np.sum((l_s + extra) * v, -1)


def bellman(P: Any, tables: Any, boxes: list[Any], states: np.ndarray, value: np.ndarray, upper: bool) -> np.ndarray:
    """T_od^σ(value) at product states ``states`` (pairs c·n_dfa + q) with the boxes of their rows."""
    n_dfa = tables.dfa_delta.shape[0]
    q = states % n_dfa
    shape = P.grid_shape.astype(np.int64)
    n = P.dim
    R = states.size
    widths = [bx[1].shape[1] for bx in boxes]
    # slot → grid index per dimension (−1: outside X, −2: beyond the window)
    idx = []
    for d, (k0, _lo, _hi) in enumerate(boxes):
        w = widths[d]
        g = np.full((R, w), -2, dtype=np.int64)
        g[:, 0] = g[:, w - 1] = -1
        g[:, 2:w - 2] = k0[:, None] + np.arange(w - 4)[None, :]
        g = np.where(g >= shape[d], -2, g)
        idx.append(g)
    # W(r, s_1, ..., s_n)
    gi = [idx[d][(slice(None),) + (None,) * d + (slice(None),) + (None,) * (n - d - 1)] for d in range(n)]
    gi_b = np.broadcast_arrays(*gi)
    outside = np.zeros(gi_b[0].shape, dtype=bool)
    beyond = np.zeros_like(outside)
    for g in gi_b:
        outside |= g == -1
        beyond |= g == -2
    ok = ~outside & ~beyond
    flat = np.zeros(gi_b[0].shape, dtype=np.int64)
    for d in range(n):
        flat = flat * shape[d] + np.where(ok, gi_b[d], 0)
    letter = tables.cell_letter[flat]
    q_next = tables.dfa_delta[q.reshape((R,) + (1,) * n), letter]
    W = value[flat * n_dfa + q_next]
    W = np.where(outside, 0.0, np.where(beyond, 1.0 if upper else 0.0, W))
    for d in reversed(range(n)):  # innermost dimension first
        lo = boxes[d][1].reshape((R,) + (1,) * d + (widths[d],))
        hi = boxes[d][2].reshape((R,) + (1,) * d + (widths[d],))
        W = o_min(W, lo, hi, maximise=upper)
    return W


def run(run_dir: Path, sweeps: int, tol: float, from_trivial: bool = False) -> dict[str, Any]:
    t0 = time.perf_counter()
    r = dkl2prism.load_run(run_dir)
    tables, task = r.tables, r.task
    P = tables.partition
    if P.n_cells != int(np.prod(P.grid_shape)) or np.any(P.grid_cell != np.arange(P.n_cells)):
        raise SystemExit(f"{run_dir}: only grid partitions (an initial round) are handled")
    manifest = json.loads((run_dir / "manifest.json").read_text())
    key = [s["key"] for s in manifest["stages"] if s["name"] in ("posterior_bounds", "posterior")][-1]
    name = [s["name"] for s in manifest["stages"] if s["name"] in ("posterior_bounds", "posterior")][-1]
    arrays, _ = RunDir.open(run_dir).load_stage(name, key)
    b = PosteriorBounds.from_arrays(arrays)
    noise = np.asarray(task.system.noise_var, dtype=np.float64)
    n_dfa = tables.dfa_delta.shape[0]
    acc, rej = tables.dfa_accepting, tables.dfa_rejecting
    live_q = np.flatnonzero(~(acc | rej))
    pairs = (np.arange(P.n_cells)[:, None] * n_dfa + live_q[None, :]).reshape(-1)
    act = tables.strategy.reshape(-1)[pairs]
    states = pairs[act >= 0]
    a = act[act >= 0]
    results = {}
    for upper in (False, True):
        start = tables.p_hi if upper else tables.p_lo
        if from_trivial:  # 0 (1 for p̂): every iterate is then a bound by monotonicity alone (step 3 not needed)
            start = np.full_like(start, np.nan)
        v = np.where(np.isnan(start), 1.0 if upper else 0.0, start).reshape(-1).copy()
        v.reshape(P.n_cells, n_dfa)[:, acc] = 1.0
        v.reshape(P.n_cells, n_dfa)[:, rej] = 0.0
        chunks = [(s0, min(s0 + ROW_CHUNK, states.size)) for s0 in range(0, states.size, ROW_CHUNK)]
        box_of = [marginal_boxes(P, b, noise, a[s0:s1], states[s0:s1] // n_dfa) for s0, s1 in chunks]
        change, done = np.inf, 0
        while done < sweeps:
            done += 1
            new = v.copy()
            for (s0, s1), bx in zip(chunks, box_of):
                t = bellman(P, tables, bx, states[s0:s1], v, upper)
                # monotone from a bound: keep the better of the two (both are bounds; the max/min of bounds is one)
                new[states[s0:s1]] = np.minimum(v[states[s0:s1]], t) if upper else np.maximum(v[states[s0:s1]], t)
            change = float(np.max(np.abs(new - v)))
            v = new
            if change < tol:
                break
        results["p_hi" if upper else "p_lo"] = (v.reshape(P.n_cells, n_dfa), done, change)
    cells = np.arange(P.n_cells)
    s0 = tables.initial_dfa_state(cells)
    thr = task.synthesis.threshold
    vol, total = P.volumes, float(task.system.state_space.volume)
    old_lo, old_hi = tables.cell_bounds()
    new_lo, new_hi = results["p_lo"][0][cells, s0], results["p_hi"][0][cells, s0]

    def shares(lo: np.ndarray, hi: np.ndarray) -> dict[str, float]:
        yes, no = lo >= thr, hi < thr
        return {"q_yes": float(vol[yes].sum() / total), "q_no": float(vol[no].sum() / total),
                "q_maybe": float(vol[~yes & ~no].sum() / total)}

    return {"run": str(run_dir), "cells": int(P.n_cells), "from_trivial": from_trivial, "joint": shares(old_lo, old_hi),
            "decoupled": shares(new_lo, new_hi),
            "sweeps_lo": results["p_lo"][1], "last_change_lo": results["p_lo"][2],
            "sweeps_hi": results["p_hi"][1], "last_change_hi": results["p_hi"][2],
            "mean_gain_lo": float(np.nanmean(new_lo - old_lo)), "mean_drop_hi": float(np.nanmean(old_hi - new_hi)),
            "never_worse": bool(np.all(new_lo >= np.nan_to_num(old_lo) - 1e-15)
                                and np.all(new_hi <= np.nan_to_num(old_hi, nan=1.0) + 1e-15)),
            "seconds": time.perf_counter() - t0}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dirs", type=Path, nargs="+")
    ap.add_argument("--sweeps", type=int, default=300)
    ap.add_argument("--tol", type=float, default=1e-9)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--from-trivial", action="store_true", help="iterate from 0 (p̌) and 1 (p̂), not the run's bounds")
    args = ap.parse_args(argv)
    out = []
    for d in args.run_dirs:
        r = run(d, args.sweeps, args.tol, args.from_trivial)
        j, o = r["joint"], r["decoupled"]
        print(f"{d}: {r['cells']} cells; joint IMDP Q^yes/Q^no/Q^? {100 * j['q_yes']:.2f} / {100 * j['q_no']:.2f} / "
              f"{100 * j['q_maybe']:.2f} %; decoupled {100 * o['q_yes']:.2f} / {100 * o['q_no']:.2f} / "
              f"{100 * o['q_maybe']:.2f} % ({r['sweeps_lo']} / {r['sweeps_hi']} sweeps, last change "
              f"{r['last_change_lo']:.1e} / {r['last_change_hi']:.1e}; {r['seconds']:.1f} s)")
        out.append(r)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
