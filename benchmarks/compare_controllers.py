"""Simulated success of the controllers of several run directories from the same initial states.

    .venv/bin/python benchmarks/compare_controllers.py RUN_DIR [RUN_DIR ...] [--starts N] [--horizon H]

Draws N initial states uniformly over X, simulates the true system (the benchmark's dynamics and noise)
under each run's controller, and prints the success rate overall and where the run's own p̌ ≤ 1e-6 (no
guarantee), next to its Q^? share over the same starts. Used for the no_guarantee_action comparison in
BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from dkl2prism.runner import load_run
from dkl2prism.validate import simulate_controller


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--starts", type=int, default=40_000)
    ap.add_argument("--horizon", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    runs = [load_run(d) for d in args.runs]
    task = runs[0].task
    if not task.system.has_simulator:
        sys.exit("the comparison needs a benchmark system with a simulator")
    X = runs[0].tables.partition.state_space
    x0 = np.random.default_rng(args.seed).uniform(X.lower, X.upper, size=(args.starts, len(X.lower)))
    thr = task.synthesis.threshold
    print(f"{'run':50s} {'success':>8s} {'no-guarantee share':>19s} {'success there':>14s} {'Q^? share':>10s}")
    for name, run in zip(args.runs, runs):
        lo, hi = run.bounds(x0)
        success, _ = simulate_controller(task.system, run.controller(), x0, args.horizon,
                                         np.random.default_rng(args.seed + 1))
        none = lo <= 1e-6
        there = success[none].mean() if none.any() else float("nan")
        print(f"{name:50s} {success.mean():8.4f} {none.mean():19.4f} {there:14.4f} "
              f"{((lo < thr) & (hi >= thr)).mean():10.4f}")


if __name__ == "__main__":
    main()
