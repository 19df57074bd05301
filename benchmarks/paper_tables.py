"""Reproduce the paper's synthesis experiments (Table III and the 2D / 5D results) and time every stage.

    .venv/bin/python benchmarks/paper_tables.py [--only dubins-s-dkl,...] [--validate] [--workers N] [--runs DIR]

--workers N runs the bounding stages on a local Dask cluster of N workers (the same bits, issue 16); --runs
puts the run directories under DIR (default runs/bench; an empty DIR measures a run from scratch).

Writes benchmarks/results/<experiment>.json: the run's summary.json fields plus `validation`.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import time
from dataclasses import replace
from pathlib import Path

from dkl2prism.config import load_task
from dkl2prism.errors import Dkl2PrismError
from dkl2prism.report import Reporter
from dkl2prism.runner import run_task
from dkl2prism.summary import summary_table

ROOT = Path(__file__).resolve().parents[1]

EXPERIMENTS = {
    # name: (spec, model kind, refinements, refine count[, overrides]); overrides: "no_guarantee_action"
    # (synthesis) and "grid_step" (abstraction)
    "sys2d-f-dkl": ("sys2d_phi2", "f-dkl", 2, 200),
    # issue 15: more, smaller rounds at about the same final size (1,673 states vs 1,123 after 2 × 200)
    "sys2d-s-dkl": ("sys2d_phi2", "s-dkl", 6, 150),
    "sys2d-s-dkl-2x200": ("sys2d_phi2", "s-dkl", 2, 200),
    "dubins-gp": ("dubins_phi1", "gp", 2, 10_000),
    "dubins-f-dkl": ("dubins_phi1", "f-dkl", 2, 10_000),
    # issue 15: five rounds of 3,680 splits reach the same final size as two of 9,200 with less Q^? (on the
    # spec's grid 4 of 4,600: 8.01 % against 7.92 %; on the paper's grid 8 of 2,300 did worse than 4 of
    # 4,600: BENCHMARKS.md)
    "dubins-s-dkl": ("dubins_phi1", "s-dkl", 5, 3_680),
    "dubins-s-dkl-4x4600": ("dubins_phi1", "s-dkl", 4, 4_600),
    # the paper's grid (0.125, 0.125, 0.05) instead of the spec's (0.25, 0.0625, 0.05): the same 25,600 cells
    "dubins-s-dkl-paper-grid": ("dubins_phi1", "s-dkl", 5, 3_680, {"grid_step": (0.125, 0.125, 0.05)}),
    "dubins-s-dkl-2x9200": ("dubins_phi1", "s-dkl", 2, 9_200),
    # the paper's tool's rule where no action guarantees anything (lowest action index): its accounting
    "dubins-s-dkl-lowest": ("dubins_phi1", "s-dkl", 2, 9_200, {"no_guarantee_action": "lowest"}),
    # issue 15: with decoupled bounds (the spec's [synthesis]) two rounds of 5,350 splits reach the target at
    # 31,870 states; rounds of 10,700 would make the decoupled step's slot tensors about 4× larger
    "sys5d-s-dkl": ("sys5d_phi1", "s-dkl", 2, 5_350),
    "sys5d-s-dkl-2x10700": ("sys5d_phi1", "s-dkl", 2, 10_700),
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", default=",".join(EXPERIMENTS))
    ap.add_argument("--validate", action="store_true")
    ap.add_argument("--refinements", type=int)
    ap.add_argument("--workers", type=int, help="bounding stages on a local Dask cluster of this many workers")
    ap.add_argument("--runs", default=str(ROOT / "runs" / "bench"), help="parent of the run directories")
    args = ap.parse_args()
    out_dir = ROOT / "benchmarks" / "results"
    out_dir.mkdir(parents=True, exist_ok=True)
    failed = []
    for name in args.only.split(","):
        if name not in EXPERIMENTS:
            sys.exit(f"unknown experiment {name!r}; known: {', '.join(EXPERIMENTS)}")
        spec, kind, n_ref, count, *extra = EXPERIMENTS[name]
        task = load_task(ROOT / "specs" / f"{spec}.toml").with_model_kind(kind)
        overrides = extra[0] if extra else {}
        if "no_guarantee_action" in overrides:
            task = replace(task, method=replace(task.method, synthesis=replace(
                task.synthesis, no_guarantee_action=overrides["no_guarantee_action"])))
        if "grid_step" in overrides:
            task = replace(task, method=replace(task.method, abstraction=replace(
                task.abstraction, grid_step=tuple(overrides["grid_step"]))))
        task = task.with_refinement(n_ref if args.refinements is None else args.refinements, count)
        if args.workers:
            task = task.with_compute(scheduler="local", workers=args.workers)
        run_dir = Path(args.runs) / name
        t0 = time.perf_counter()
        try:
            run = run_task(task, run_dir, Reporter(verbose=True, stream=sys.stderr))
        except Dkl2PrismError as exc:
            # record why the experiment could not finish (and keep going with the others)
            print(f"{name}: failed: {exc}", file=sys.stderr)
            failed.append(name)
            target = out_dir / f"{name}.json"
            if target.exists() and "error" not in json.loads(target.read_text()):
                target = out_dir / f"{name}.error.json"  # never overwrite a finished result with a failure
            target.write_text(json.dumps({
                "experiment": name, "error": f"{type(exc).__name__}: {exc}",
                "wall_s": time.perf_counter() - t0,
                "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6,
            }, indent=2) + "\n")
            continue
        wall = time.perf_counter() - t0
        print(summary_table(run.summary))
        result = dict(run.summary)
        result["wall_s"] = wall
        result["compute"] = {"scheduler": task.compute.scheduler, "workers": task.compute.workers}
        result["grid_step"] = task.grid_step.tolist()  # the initial grid (a method setting the summary omits)
        result["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
        result["machine"] = f"{platform.machine()}, {__import__('os').cpu_count()} cores, {platform.python_version()}"
        if args.validate:
            from dkl2prism.validate import validate_run

            rep = validate_run(run_dir, cells=60, runs=200, horizon=200, seed=0, rep=Reporter(stream=sys.stderr))
            result["validation"] = {k: v for k, v in rep.items() if k != "rows"}
        (out_dir / f"{name}.json").write_text(json.dumps(result, indent=2, default=float) + "\n")
    if failed:
        sys.exit(f"failed: {', '.join(failed)}")


if __name__ == "__main__":
    main()
