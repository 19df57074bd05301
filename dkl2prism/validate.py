"""Validation by simulation: run the TRUE system under the controller and test the guarantee.

For K cells sampled stratified over Q^yes / Q^no / Q^?, M initial states uniform in each cell, we
simulate x+ = f(x, a) + v with the benchmark's dynamics and noise until the DFA accepts (success),
rejects or the state leaves X (failure), or H steps pass (counted as failure: P(accept within H) ≤
P(accept), so a run cut short can only make the empirical rate look lower). The empirical success rate
is compared with [p̌, p̂] through a Wilson score interval at confidence 1 − α: a *violation* is a cell
whose interval lies entirely below p̌ or entirely above p̂.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import norm

from dkl2prism.errors import Dkl2PrismError


def wilson_interval(successes: np.ndarray, n: int, alpha: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    z = norm.ppf(1 - alpha / 2)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return np.clip(centre - half, 0, 1), np.clip(centre + half, 0, 1)


def simulate_controller(system: Any, ctrl: Any, x0: np.ndarray, horizon: int, rng: np.random.Generator,
                        keep: np.ndarray | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
    """Vectorised closed-loop simulation of many runs; returns success flags and a few trajectories."""
    t = ctrl.tables
    X = t.partition.state_space
    n_runs = x0.shape[0]
    x = x0.copy()
    dfa = np.full(n_runs, t.dfa_initial, dtype=np.int64)
    active = np.ones(n_runs, dtype=bool)
    success = np.zeros(n_runs, dtype=bool)
    keep = np.arange(min(n_runs, 20)) if keep is None else keep
    traj = [x0[keep].copy()]
    for _ in range(horizon + 1):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        actions, dfa[idx] = ctrl.act_batch(x[idx], dfa[idx])
        acc = t.dfa_accepting[dfa[idx]]
        rej = t.dfa_rejecting[dfa[idx]]
        success[idx[acc]] = True
        active[idx[acc | rej]] = False
        go = ~(acc | rej)
        idx, actions = idx[go], actions[go]
        if idx.size == 0:
            break
        if np.any(actions < 0):
            raise Dkl2PrismError("the controller has no action in a live product state (please report)")
        x[idx] = system.step(x[idx], actions, rng)
        out = ~X.contains(x[idx])
        active[idx[out]] = False
        traj.append(np.where(active[keep, None], x[keep], np.nan))
    return success, [np.array(traj)[:, i] for i in range(len(keep))]


def validate_run(run_dir: Path, cells: int, runs: int, horizon: int, seed: int, rep: Any) -> dict[str, Any]:
    """Simulate the run's controller on the true system and compare with its bounds (module docstring);
    writes validation.json and the plots into the run directory, holding its lock (a run or export
    writing it at the same time is refused, and this is refused while one does)."""
    from dkl2prism.io.rundir import run_dir_lock
    from dkl2prism.runner import load_run

    run = load_run(run_dir)
    with run_dir_lock(Path(run_dir)):
        return _validate(run, Path(run_dir), cells, runs, horizon, seed, rep)


def _validate(run: Any, run_dir: Path, cells: int, runs: int, horizon: int, seed: int, rep: Any) -> dict[str, Any]:
    from dkl2prism.io.atomic import write_json

    task = run.task  # the task the run was made with (task.toml and the system file kept in the run)
    if not task.system.has_simulator:
        raise Dkl2PrismError("validation needs a simulator (a benchmark system with known dynamics); this run was "
                             "built from a data file, so there is nothing to simulate")
    rng = np.random.default_rng(seed)
    tables = run.tables
    P = tables.partition
    p_lo, p_hi = tables.cell_bounds()
    thr = task.synthesis.threshold
    cls = np.where(p_lo >= thr, "yes", np.where(p_hi < thr, "no", "maybe"))
    live = ~(tables.dfa_accepting[tables.initial_dfa_state(np.arange(P.n_cells))]
             | tables.dfa_rejecting[tables.initial_dfa_state(np.arange(P.n_cells))])
    chosen = []
    pools = [np.flatnonzero((cls == g) & live) for g in ("yes", "no", "maybe")]
    pools = sorted((p for p in pools if p.size), key=lambda p: p.size)
    remaining = cells
    for i, pool in enumerate(pools):  # smallest stratum first; what it cannot take goes to the others
        k = min(pool.size, remaining // (len(pools) - i))
        chosen.append(rng.choice(pool, size=k, replace=False))
        remaining -= k
    sel = np.concatenate(chosen) if chosen else np.zeros(0, np.int64)
    ctrl = run.controller()
    x0 = rng.uniform(np.repeat(P.lower[sel], runs, 0), np.repeat(P.upper[sel], runs, 0))
    rep.info(f"[validate] simulating {len(sel)} cells × {runs} runs, horizon {horizon} ...")
    success, trajs = simulate_controller(task.system, ctrl, x0, horizon, rng,
                                         keep=np.arange(0, len(x0), runs)[:: max(1, len(sel) // 20)])
    succ = success.reshape(len(sel), runs).sum(axis=1)
    w_lo, w_hi = wilson_interval(succ, runs)
    viol_low = w_hi < p_lo[sel]
    viol_high = w_lo > p_hi[sel]
    rows = [
        {"cell": int(c), "class": str(cls[c]), "box_lower": P.lower[c].tolist(), "box_upper": P.upper[c].tolist(),
         "p_lo": float(p_lo[c]), "p_hi": float(p_hi[c]), "empirical": float(s / runs),
         "wilson_lo": float(a), "wilson_hi": float(b), "violation_low": bool(vl), "violation_high": bool(vh)}
        for c, s, a, b, vl, vh in zip(sel, succ, w_lo, w_hi, viol_low, viol_high)
    ]
    report = {
        "cells": len(sel), "runs": runs, "horizon": horizon, "confidence": 0.99,
        "violations_low": int(viol_low.sum()), "violations_high": int(viol_high.sum()),
        "model_coverage_2sigma": run.summary.get("calibration", {}), "rows": rows,
    }
    write_json(run_dir / "validation.json", report)
    try:
        _plot_validation(run_dir, p_lo[sel], p_hi[sel], succ / runs, w_lo, w_hi)
        if P.dim == 2:
            from dkl2prism.plots import plot_run

            plot_run(task, tables, run_dir, trajectories=trajs, at=None)
    except Exception as e:  # noqa: BLE001 - a plot must not hide the result
        rep.warn(f"could not draw the validation plot: {e}")
    return report


def _plot_validation(run_dir: Path, lo: np.ndarray, hi: np.ndarray, emp: np.ndarray, wl: np.ndarray,
                     wh: np.ndarray) -> None:
    from dkl2prism.io.atomic import atomic_path
    from dkl2prism.plots import _mpl

    plt = _mpl()
    order = np.argsort(lo)
    fig, ax = plt.subplots(figsize=(8, 4))
    xs = np.arange(len(order))
    ax.fill_between(xs, lo[order], hi[order], color="#90caf9", alpha=0.6, step="mid", label="[p̌, p̂]")
    yerr = [np.maximum(emp[order] - wl[order], 0), np.maximum(wh[order] - emp[order], 0)]
    ax.errorbar(xs, emp[order], yerr=yerr, fmt="o", ms=3, color="black", label="empirical (99 % Wilson)")
    ax.set_xlabel("sampled cell (sorted by p̌)")
    ax.set_ylabel("P(φ)")
    ax.legend(fontsize=8)
    with atomic_path(run_dir / "validation.png") as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)


def format_validation(report: dict[str, Any]) -> str:
    lines = [f"validation: {report['cells']} cells × {report['runs']} runs (horizon {report['horizon']})",
             f"  violations below p̌: {report['violations_low']}   above p̂: {report['violations_high']}"]
    for r in report["rows"]:
        if r["violation_low"] or r["violation_high"]:
            lines.append(f"  cell {r['cell']} ({r['class']}): empirical {r['empirical']:.3f} "
                         f"[{r['wilson_lo']:.3f}, {r['wilson_hi']:.3f}] vs bounds [{r['p_lo']:.3f}, {r['p_hi']:.3f}]")
    return "\n".join(lines)
