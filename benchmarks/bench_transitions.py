"""Benchmark: the IMDP abstraction of the Dubins grid (25,600 cells × 7 actions).

Stand-in for the learned model's bounds: the mean box of each (cell, action) is the box of the TRUE
Dubins dynamics over the cell's 8 corners, widened by ±0.01, and the posterior-variance box is
[1e-5, 4e-4] in every dimension (noise 1e-4 is added by the builder). Reports time, peak memory and
transition counts.

    .venv/bin/python benchmarks/bench_transitions.py [--task specs/dubins_phi1.toml] [--truncation 1e-9]
"""

from __future__ import annotations

import argparse
import itertools
import resource
import time
import tracemalloc

import numpy as np

from dkl2prism.abstraction import build_abstraction
from dkl2prism.bounds import PosteriorBounds
from dkl2prism.config import load_task
from dkl2prism.partition import grid_partition


def corner_boxes(task_path: str, widen: float, var_lo: float, var_hi: float):  # type: ignore[no-untyped-def]
    task = load_task(task_path)
    system = task.system
    if system.dynamics is None:
        raise SystemExit(f"{task_path}: the benchmark needs a system with known dynamics")
    part = grid_partition(system.state_space, task.grid_step, task.regions)
    n, N, A = part.dim, part.n_cells, len(system.action_names)
    mean_lo = np.full((A, N, n), np.inf)
    mean_hi = np.full((A, N, n), -np.inf)
    for corner in itertools.product((0, 1), repeat=n):  # 2^n corners, vectorised over cells
        x = np.where(np.array(corner, dtype=bool), part.upper, part.lower)
        for a in range(A):
            f = system.dynamics(x, a)
            mean_lo[a] = np.minimum(mean_lo[a], f)
            mean_hi[a] = np.maximum(mean_hi[a], f)
    mean_lo -= widen
    mean_hi += widen
    vlo = np.full((A, N, n), var_lo)
    vhi = np.full((A, N, n), var_hi)
    return task, part, mean_lo, mean_hi, vlo, vhi


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="specs/dubins_phi1.toml")
    ap.add_argument("--truncation", type=float, default=1e-9)
    ap.add_argument("--widen", type=float, default=0.01)
    ap.add_argument("--var", type=float, nargs=2, default=(1e-5, 4e-4))
    ap.add_argument("--tracemalloc", action="store_true", help="also measure Python-heap peak (slower)")
    args = ap.parse_args()
    task, part, mlo, mhi, vlo, vhi = corner_boxes(args.task, args.widen, args.var[0], args.var[1])
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if args.tracemalloc:
        tracemalloc.start()
    t0 = time.perf_counter()
    bounds = PosteriorBounds(mlo, mhi, vlo, vhi)
    ab = build_abstraction(part, bounds, task.system.noise_var, task.system.action_names, truncation=args.truncation)
    wall = time.perf_counter() - t0
    peak_heap = tracemalloc.get_traced_memory()[1] / 2**20 if args.tracemalloc else float("nan")
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rep, imdp = ab.report, ab.imdp
    per_row = np.diff(imdp.row_ptr)[: rep.n_rows]
    n_actions = len(task.system.action_names)
    print(f"task {task.name}: {part.n_cells} cells x {n_actions} actions = {rep.n_rows} rows")
    print(f"time: {wall:.2f} s (rows {ab.rows.seconds:.2f} s, rest = IMDP assembly + validation)")
    print(f"peak RSS: {rss1:.0f} MiB (before build {rss0:.0f} MiB); peak numpy heap: {peak_heap:.0f} MiB")
    print(
        f"transitions: {rep.n_transitions} ({per_row.mean():.1f} per row, max {per_row.max()}); "
        f"candidates evaluated {rep.n_candidates}, dropped into the lump {rep.n_dropped}"
    )
    print(f"rows with a lump: {rep.rows_with_lump}; largest lump upper bound {rep.max_lump_upper:.3g}")
    print(
        f"min lower bound {imdp.lo.min():.3g}; lower bounds at the normal-double floor: "
        f"{int(np.count_nonzero(imdp.lo == np.finfo(float).tiny))}"
    )


if __name__ == "__main__":
    main()
