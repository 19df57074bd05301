"""Benchmark (issue 16): the bounding stages of the initial round in one process and on local Dask clusters.

For each configuration (scheduler "none", then a LocalCluster of each --workers count) a fresh process
restores the learned model from the benchmark's cache (learned once, in a process of its own, before any
measurement), then runs the relaxation, posterior-bounds and transitions stages of the initial round on the
task's grid with its step scaled by --step-scale (directly, not through the cache). Reported per
configuration: each stage's wall time (Dask: after a warm-up, timed apart, in which the workers import the
bound code and receive the model, as a run does once), the driver's peak RSS during each stage (sampled
every 10 ms) and over its life, each worker's peak RSS (ru_maxrss in the worker), the IMDP's CSR size, and a
digest of every stage's arrays; then the speed-up of the bounding stages, (time with the fewest workers) /
(time with the most), and whether every configuration gave the same bits.

    .venv/bin/python benchmarks/dask_scaling.py --task specs/dubins_phi1.toml --step-scale 0.5 0.5 1 \\
        --workers 1 2 --out runs/dask_scaling --json benchmarks/results/dask_scaling.json

Small check (no training: the shipped 2D model; 4,096 cells, chunks of 512 so that there are several):
    .venv/bin/python benchmarks/dask_scaling.py --task tests/fixtures/pinned.toml --step-scale 0.5 0.5 \\
        --chunk-cells 512 --out /tmp/dask_scaling_small
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from dkl2prism.config import Task, load_task

PAGE = os.sysconf("SC_PAGE_SIZE")


def scaled_task(path: str, scale: list[float], scheduler: str = "none", workers: int = 1) -> Task:
    task = load_task(path)
    step = tuple(s * f for s, f in zip(task.grid_step, scale + [1.0] * (len(task.grid_step) - len(scale))))
    method = dataclasses.replace(task.method, abstraction=dataclasses.replace(task.abstraction, grid_step=step))
    return dataclasses.replace(task, method=method).with_compute(scheduler=scheduler, workers=workers)


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE / 2**20


def peak_rss_mb() -> float:
    """This process's peak RSS (ru_maxrss; KiB on Linux). Run in the workers too (client.run)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def warm_up() -> None:
    import dkl2prism.abstraction.builder  # noqa: F401 - imports torch, scipy and the bound code
    import dkl2prism.bounds.stage  # noqa: F401


class Sampler:
    """The highest RSS of this process while a block runs (sampled: the peak between samples is missed,
    ru_maxrss bounds it)."""

    def __enter__(self) -> Sampler:
        self.peak, self._stop = rss_mb(), threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(0.01):
            self.peak = max(self.peak, rss_mb())

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, rss_mb())


def digest(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for k in sorted(arrays):
        h.update(k.encode() + np.ascontiguousarray(arrays[k]).tobytes())
    return h.hexdigest()[:16]


def one(args: argparse.Namespace) -> dict[str, Any]:
    """One configuration, in this (fresh) process: the model from the cache, the three stages timed."""
    from dkl2prism.abstraction.stage import TransitionsInputs, TransitionsStage
    from dkl2prism.bounds.stage import (
        NetworkRelaxations,
        PosteriorInputs,
        PosteriorStage,
        RelaxationInputs,
        RelaxationStage,
    )
    from dkl2prism.compute import executor as compute_executor
    from dkl2prism.compute import open_executor
    from dkl2prism.io.rundir import RunDir, unlock_run_dir
    from dkl2prism.learning.stage import LearnStage
    from dkl2prism.partition import grid_partition
    from dkl2prism.report import Reporter
    from dkl2prism.rounds import RoundPlan
    from dkl2prism.stage import StageContext, run_stage
    from dkl2prism.tuning import keep_freed_memory_for_reuse

    if args.chunk_cells:
        compute_executor.CHUNK_CELLS = args.chunk_cells
    keep_freed_memory_for_reuse()  # as the runner does
    task = scaled_task(args.task, args.step_scale, args.scheduler, args.n_workers)
    cache = Path(args.out) / "cache"
    rd = RunDir.create(cache, task.to_toml(), {"task": task.name})
    try:
        learn = LearnStage()
        key = learn.key(task)
        model = run_stage(learn, task, StageContext(rd, Reporter(quiet=True)), key)
    finally:
        unlock_run_dir(cache)
    result: dict[str, Any] = {"scheduler": args.scheduler, "workers": args.n_workers}
    if args.learn_only:
        return result
    partition = grid_partition(task.system.state_space, task.grid_step, task.regions)
    plan = RoundPlan.initial(partition)
    result["cells"] = partition.n_cells
    result["rss_before_mb"] = round(rss_mb(), 1)
    t_start = time.perf_counter()
    with open_executor(task.compute) as ex:
        result["cluster_start_s"] = round(time.perf_counter() - t_start, 2)
        if hasattr(ex, "client"):  # what a run pays once: the workers import the bound code, the model goes out
            t0 = time.perf_counter()
            ex.client.run(warm_up)
            ex.share(model)
            result["warm_up_s"] = round(time.perf_counter() - t0, 2)

        def timed(name: str, fn: Any) -> Any:
            with Sampler() as s:
                t0 = time.perf_counter()
                out = fn()
                result[f"{name}_s"] = round(time.perf_counter() - t0, 3)
            result[f"{name}_driver_peak_mb"] = round(s.peak, 1)
            return out

        def noop(*_: Any) -> None:
            return None

        pieces = task.abstraction.relax_pieces(partition.dim)
        if all(ap.network is None for ap in model.actions):
            relax = NetworkRelaxations(None)
            result["relaxation_s"] = 0.0
        else:
            relax = timed("relaxation", lambda: RelaxationStage().run(
                RelaxationInputs(model, key, plan, None, pieces, ex), noop))
        bounds = timed("posterior_bounds", lambda: PosteriorStage().run(
            PosteriorInputs(model, plan, relax, "", None, ex), noop))
        result["rss_before_transitions_mb"] = round(rss_mb(), 1)
        imdp = timed("transitions", lambda: TransitionsStage().run(TransitionsInputs(task, plan, bounds, None, ex),
                                                                   noop))
        result["bounding_s"] = round(sum(result[f"{s}_s"] for s in ("relaxation", "posterior_bounds",
                                                                     "transitions")), 3)
        if hasattr(ex, "client"):
            peaks = ex.client.run(peak_rss_mb)
            result["worker_peak_mb"] = [round(v, 1) for v in peaks.values()]
    result["driver_peak_mb"] = round(peak_rss_mb(), 1)
    result["transitions"] = imdp.n_transitions
    result["csr_mb"] = round(sum(a.nbytes for a in (imdp.row_ptr, imdp.col, imdp.lo, imdp.hi)) / 2**20, 1)
    result["digest"] = {"relaxation": digest(relax.to_arrays()[0]), "posterior_bounds": digest(bounds.to_arrays()),
                        "transitions": digest(imdp.to_arrays()[0])}
    return result


def child(args: argparse.Namespace, scheduler: str, workers: int, learn_only: bool = False) -> dict[str, Any]:
    cmd = [sys.executable, __file__, "--task", args.task, "--out", args.out, "--one", scheduler, str(workers),
           "--step-scale", *map(str, args.step_scale)]
    if args.chunk_cells:
        cmd += ["--chunk-cells", str(args.chunk_cells)]
    if learn_only:
        cmd.append("--learn-only")
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stderr}")
    return dict(json.loads(proc.stdout.strip().splitlines()[-1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="specs/dubins_phi1.toml")
    ap.add_argument("--step-scale", type=float, nargs="+", default=[0.5, 0.5],
                    help="factors of the grid step per dimension (missing ones: 1)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--chunk-cells", type=int, default=0, help="cells per chunk (default: the package's)")
    ap.add_argument("--out", default="runs/dask_scaling")
    ap.add_argument("--json", default="", help="write the results here too")
    ap.add_argument("--one", nargs=2, metavar=("SCHEDULER", "WORKERS"), help=argparse.SUPPRESS)
    ap.add_argument("--learn-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        args.scheduler, args.n_workers = args.one[0], int(args.one[1])
        print(json.dumps(one(args)))
        return
    t0 = time.perf_counter()
    child(args, "none", 1, learn_only=True)  # learn (or restore) once, outside every measurement
    print(f"model ready ({time.perf_counter() - t0:.0f} s)", flush=True)
    results = [child(args, "none", 1)] + [child(args, "local", w) for w in args.workers]
    cols = ("relaxation_s", "posterior_bounds_s", "transitions_s", "bounding_s", "transitions_driver_peak_mb",
            "driver_peak_mb", "csr_mb")
    print(f"{results[0]['cells']} cells, {results[0]['transitions']:,} transitions")
    print(f"{'config':<12}" + "".join(f"{c:>28}" for c in cols) + "   worker peaks MB")
    for r in results:
        name = "none" if r["scheduler"] == "none" else f"local×{r['workers']}"
        print(f"{name:<12}" + "".join(f"{r[c]:>28}" for c in cols) + f"   {r.get('worker_peak_mb', '-')}")
    local = [r for r in results if r["scheduler"] == "local"]
    summary: dict[str, Any] = {"task": args.task, "step_scale": args.step_scale, "results": results,
                               "identical": all(r["digest"] == results[0]["digest"] for r in results)}
    if len(local) >= 2:
        lo, hi = min(local, key=lambda r: r["workers"]), max(local, key=lambda r: r["workers"])
        summary["speedup"] = {s: round(lo[f"{s}_s"] / max(hi[f"{s}_s"], 1e-9), 2)
                              for s in ("relaxation", "posterior_bounds", "transitions", "bounding")}
        print(f"speed-up {hi['workers']} vs {lo['workers']} workers: {summary['speedup']}")
    print(f"bit-identical across configurations: {summary['identical']}")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1) + "\n")


if __name__ == "__main__":
    main()
