"""Why are the undecided cells undecided? A decomposition of Q^? by cause (issue 15, step 1: measure).

For a finished run directory, take the undecided cells (p̌ < threshold ≤ p̂ from each cell's initial DFA
state, as the run's Q^? counts them) and test each for these causes (a cell may have several):

1. ``no_guarantee``: p̌ ≤ the task's precision (no action guarantees anything from the cell);
2. ``leaves_x``: under the strategy's action at the cell's initial product state, the IMDP row's upper
   bound mass on "outside" plus "truncated" is ≥ 1 − threshold;
3. ``straddles``: that row's successors (entries with upper bound > 1e-6) include cells of different
   labels (the mean box straddles a region boundary);
4. ``adversary``: the *same strategy* reaches φ with probability ≥ threshold on a point Markov chain whose
   transition probabilities are fixed to the learned model's prediction at the cell's centre (successor
   masses under N(μ(c), σ²(c) + noise_var), diagonal, per dimension), evaluated on the product with the DFA
   by a sparse linear solve. The point chain is not the system: this is an ESTIMATE, not a bound. Where the
   strategy table says NO_ACTION (-1) the lowest action (0) is used for the estimate;
5. ``other``: none of the above.

It prints each cause's share of X's volume and cell count, once "any" (overlapping) and once by first match
in the order above, and writes the same as JSON with ``--json OUT``:

    PYTHONPATH=. .venv/bin/python benchmarks/explain_undecided.py runs/demo --json /tmp/demo.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.special import ndtr

import dkl2prism
from dkl2prism.imdp.drn import read_drn
from dkl2prism.learning import load_model

CAUSES = ("no_guarantee", "leaves_x", "straddles", "adversary", "other")
DESCRIPTION = {
    "no_guarantee": "no guarantee (p_lo <= precision)",
    "leaves_x": "leaves X / truncation (hi mass >= 1-thr)",
    "straddles": "straddles a region boundary",
    "adversary": "adversary's freedom (point chain >= thr)*",
    "other": "other",
}
MASS_FLOOR = 1e-12  # successor masses of the point chain below this are dropped (added to "outside")
SUCC_FLOOR = 1e-6  # IMDP entries with an upper bound above this count as successors (cause 3)
CHUNK_ROWS = 256  # (cell, action) rows per chunk of the point-chain construction


def point_chain(partition: Any, model: Any, noise_var: np.ndarray) -> tuple[list[sp.csr_matrix], np.ndarray]:
    """Per action a: the (n_cells, n_cells) matrix of successor masses of the point chain and the mass
    leaving X, (n_actions, n_cells). Per-dimension masses are ndtr differences at the cells' edges."""
    lower, upper = partition.lower, partition.upper
    n_cells, dim = lower.shape
    # per dimension: the distinct cell edges, and each cell's lower/upper edge index into them
    edges, il, iu = [], [], []
    for d in range(dim):
        e = np.unique(np.concatenate([lower[:, d], upper[:, d]]))
        edges.append(e)
        il.append(np.searchsorted(e, lower[:, d]))
        iu.append(np.searchsorted(e, upper[:, d]))
    centres = partition.centers
    mats, outside = [], np.zeros((model.n_actions, n_cells))
    for a in range(model.n_actions):
        mu, var = model.predict(centres, a)
        sd = np.sqrt(var + noise_var)
        rows, cols, vals = [], [], []
        for r0 in range(0, n_cells, CHUNK_ROWS):
            r1 = min(r0 + CHUNK_ROWS, n_cells)
            mass = np.ones((r1 - r0, n_cells))
            for d in range(dim):
                m, s = mu[r0:r1, d, None], sd[r0:r1, d, None]
                F = ndtr((edges[d][None, :] - m) / s)  # (R, E_d)
                mass *= F[:, iu[d]] - F[:, il[d]]
            r, c = np.nonzero(mass > MASS_FLOOR)
            v = mass[r, c]
            rows.append(r + r0)
            cols.append(c)
            vals.append(v)
            kept = np.bincount(r, weights=v, minlength=r1 - r0)
            outside[a, r0:r1] = np.clip(1.0 - kept, 0.0, 1.0)  # leaving X plus the dropped specks
        mats.append(sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                                  shape=(n_cells, n_cells)))
    return mats, outside


def point_chain_value(tables: Any, mats: list[sp.csr_matrix]) -> tuple[np.ndarray, int]:
    """P(φ) of every (cell, DFA state) under ``tables.strategy`` on the point chain × DFA (NO_ACTION → 0);
    returns the (n_cells, n_dfa) values and the number of live pairs that had NO_ACTION."""
    n_cells = tables.partition.n_cells
    delta, acc, rej, letter = tables.dfa_delta, tables.dfa_accepting, tables.dfa_rejecting, tables.cell_letter
    n_dfa = delta.shape[0]
    live_q = np.flatnonzero(~(acc | rej))
    strat = tables.strategy.copy()
    n_fallback = int((strat[:, live_q] < 0).sum())
    strat[strat < 0] = 0
    # pair index (c, q) → c * n_live + k for live q = live_q[k]
    k_of_q = np.full(n_dfa, -1)
    k_of_q[live_q] = np.arange(live_q.size)
    n_live = live_q.size
    rows, cols, vals = [], [], []
    b = np.zeros(n_cells * n_live)
    for k, q in enumerate(live_q):
        for a in range(len(mats)):
            cells = np.flatnonzero(strat[:, q] == a)
            if cells.size == 0:
                continue
            sub = mats[a][cells].tocoo()
            src = cells[sub.row]
            q_next = delta[q, letter[sub.col]]
            w = sub.data
            to_acc = acc[q_next]
            np.add.at(b, src[to_acc] * n_live + k, w[to_acc])
            mv = k_of_q[q_next] >= 0
            rows.append(src[mv] * n_live + k)
            cols.append(sub.col[mv] * n_live + k_of_q[q_next[mv]])
            vals.append(w[mv])
    n = n_cells * n_live
    P = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    # prob-0 states (cannot reach acceptance in the graph) get 0; the rest has a non-singular I - P
    can = b > 0
    while True:
        new = can | (P @ can.astype(np.float64) > 0)
        if new.sum() == can.sum():
            break
        can = new
    idx = np.flatnonzero(can)
    x = np.zeros(n)
    if idx.size:
        A = sp.identity(idx.size, format="csc") - P[idx][:, idx].tocsc()
        x[idx] = spla.spsolve(A, b[idx])
    value = np.zeros((n_cells, n_dfa))
    value[:, acc] = 1.0
    value[:, live_q] = np.clip(x.reshape(n_cells, n_live), 0.0, 1.0)
    return value, n_fallback


def explain(run_dir: Path) -> dict[str, Any]:
    t0 = time.perf_counter()
    run = dkl2prism.load_run(run_dir)
    tables, task = run.tables, run.task
    P = tables.partition
    thr, prec = task.synthesis.threshold, task.synthesis.precision
    imdp = read_drn(run_dir / "imdp.drn")
    if imdp.n_cells != P.n_cells:
        raise SystemExit(f"{run_dir}: IMDP has {imdp.n_cells} cell states, the partition {P.n_cells} cells")
    if tuple(imdp.action_names) != tuple(tables.action_names):
        raise SystemExit(f"{run_dir}: IMDP actions {imdp.action_names} differ from the strategy's "
                         f"{tables.action_names}")
    model = load_model(run_dir / "model")
    noise_var = np.asarray(task.system.noise_var, dtype=np.float64)
    t_load = time.perf_counter() - t0

    cells = np.arange(P.n_cells)
    s0 = tables.initial_dfa_state(cells)
    p_lo, p_hi = tables.cell_bounds()
    undecided = ~(p_lo >= thr) & ~(p_hi < thr)
    vol = P.volumes
    total = float(task.system.state_space.volume)

    # the IMDP row of the strategy's action at each cell's initial product state
    act = tables.strategy[cells, s0]
    no_action = act < 0
    act = np.where(no_action, 0, act)
    row_of = np.full((P.n_cells, len(tables.action_names)), -1)
    row_cells = np.repeat(np.arange(imdp.n_states), np.diff(imdp.row_group))
    in_cells = row_cells < P.n_cells
    row_of[row_cells[in_cells], imdp.row_action[np.flatnonzero(in_cells)]] = np.flatnonzero(in_cells)
    rows = row_of[cells, act]
    if np.any(rows < 0):
        raise SystemExit(f"{run_dir}: some cells have no IMDP row for the strategy's action")
    entry_row = np.repeat(np.arange(imdp.n_rows), np.diff(imdp.row_ptr))
    special = [imdp.special_states[k] for k in ("outside", "truncated") if k in imdp.special_states]
    sel = np.zeros(imdp.n_rows, dtype=bool)
    sel[rows] = True
    e_sel = sel[entry_row]
    e_row, e_col, e_hi = entry_row[e_sel], imdp.col[e_sel], imdp.hi[e_sel]
    leave_hi = np.bincount(e_row[np.isin(e_col, special)], weights=e_hi[np.isin(e_col, special)],
                           minlength=imdp.n_rows)[rows]
    succ = (e_hi > SUCC_FLOOR) & (e_col < P.n_cells)
    lab = P.label[e_col[succ]]
    lab_min = np.full(imdp.n_rows, np.iinfo(np.int64).max)
    lab_max = np.full(imdp.n_rows, np.iinfo(np.int64).min)
    np.minimum.at(lab_min, e_row[succ], lab)
    np.maximum.at(lab_max, e_row[succ], lab)
    straddles = lab_max[rows] > lab_min[rows]
    t_imdp = time.perf_counter() - t0 - t_load

    t1 = time.perf_counter()
    mats, _outside = point_chain(P, model, noise_var)
    value, n_fallback = point_chain_value(tables, mats)
    v0 = value[cells, s0]
    t_chain = time.perf_counter() - t1

    flags = {
        "no_guarantee": p_lo <= prec,
        "leaves_x": leave_hi >= 1.0 - thr,
        "straddles": straddles,
        "adversary": v0 >= thr,
    }
    first = np.full(P.n_cells, len(CAUSES) - 1)
    for i, name in reversed(list(enumerate(CAUSES[:-1]))):
        first[flags[name]] = i
    flags["other"] = undecided & ~np.any([flags[k] for k in CAUSES[:-1]], axis=0)
    u = undecided
    table = {}
    for i, name in enumerate(CAUSES):
        anyc, fm = u & flags[name], u & (first == i)
        table[name] = {
            "any_cells": int(anyc.sum()), "any_share": float(vol[anyc].sum() / total),
            "first_cells": int(fm.sum()), "first_share": float(vol[fm].sum() / total),
        }
    within = (v0 >= p_lo - 1e-9) & (v0 <= p_hi + 1e-9)
    return {
        "run": str(run_dir),
        "cells": int(P.n_cells),
        "threshold": thr,
        "precision": prec,
        "undecided_cells": int(u.sum()),
        "q_maybe": float(vol[u].sum() / total),
        "median_p_lo_undecided": float(np.median(p_lo[u])) if u.any() else None,
        "median_point_value_undecided": float(np.median(v0[u])) if u.any() else None,
        "undecided_with_no_action_at_initial_state": int((u & no_action).sum()),
        "live_pairs_with_no_action_fallback_0": n_fallback,
        "point_value_within_bounds_all_cells": float(within.mean()),
        "point_value_within_bounds_undecided": float(within[u].mean()) if u.any() else None,
        "causes": table,
        "note": "adversary = estimate (point chain at the cells' centres, NO_ACTION -> action 0), not a bound",
        "seconds": {"load": t_load, "imdp_rows": t_imdp, "point_chain": t_chain,
                    "total": time.perf_counter() - t0},
    }


def render(r: dict[str, Any]) -> str:
    lines = [
        f"{r['run']}: {r['cells']} cells, {r['undecided_cells']} undecided, Q^? = {100 * r['q_maybe']:.2f} % of X",
        f"  median among undecided: p_lo = {r['median_p_lo_undecided']:.4g}, "
        f"point-chain value = {r['median_point_value_undecided']:.4g}",
        f"  {'cause':<44}{'any %X':>9}{'cells':>7}{'first %X':>10}{'cells':>7}",
    ]
    for name in CAUSES:
        c = r["causes"][name]
        lines.append(f"  {DESCRIPTION[name]:<44}{100 * c['any_share']:>9.2f}{c['any_cells']:>7}"
                     f"{100 * c['first_share']:>10.2f}{c['first_cells']:>7}")
    lines += [
        "  * an ESTIMATE, not a bound: the same strategy on the point chain (model mean/variance at cell centres);",
        f"    NO_ACTION treated as action 0 ({r['undecided_with_no_action_at_initial_state']} undecided cells at their"
        f" initial state, {r['live_pairs_with_no_action_fallback_0']} live (cell, DFA) pairs in all);",
        f"    point value within [p_lo, p_hi]: {100 * r['point_value_within_bounds_all_cells']:.1f} % of cells, "
        f"{100 * (r['point_value_within_bounds_undecided'] or 0):.1f} % of undecided ones",
        f"  time: load {r['seconds']['load']:.1f} s, IMDP rows {r['seconds']['imdp_rows']:.1f} s, point chain "
        f"{r['seconds']['point_chain']:.1f} s, total {r['seconds']['total']:.1f} s",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--json", type=Path, default=None, help="write the result as JSON here")
    args = ap.parse_args(argv)
    r = explain(args.run_dir)
    print(render(r))
    if args.json is not None:
        args.json.write_text(json.dumps(r, indent=1) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
