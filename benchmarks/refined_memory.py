"""Benchmark (issue 16, item 2): the driver's memory in the transitions stage of a REFINED round.

Runs a task through the runner (every stage from the run directory's cache where its key matches) up to the
transitions stage of refinement round ``--round`` and measures that stage alone: the peak of the memory
allocated during it (``tracemalloc``, started at the stage's start: numpy reports its buffers to it, so this
is the stage's own peak above what existed before, the previous round's IMDP excluded), the peak RSS increase
over the stage's start (sampled every 5 ms), its wall time, and the size of the new IMDP's CSR (row_ptr, col,
lo, hi). The run stops right after that stage (nothing after it is computed or stored). The ratio
peak / CSR is the figure of the issue's "the CSR plus one chunk".

To compare two versions of the code in one command, run it once per source tree on copies of the same run
directory (the stage's key includes the code, so each version computes it once)::

    git worktree add /tmp/oldtree <commit>
    for tree in /tmp/oldtree .; do rm -rf /tmp/rm && mkdir /tmp/rm && \\
        cp -r runs/bench/dubins-s-dkl/{model,model.key,stages,dubins.py} /tmp/rm/ && \\
        PYTHONPATH=$tree .venv/bin/python benchmarks/refined_memory.py --task specs/dubins_phi1.toml \\
        --out /tmp/rm --refine-count 1000 --round 1 --json /tmp/rm_$(basename $tree).json; done

(5D: runs/s5d4x, specs/sys5d_phi1.toml, --refine-count 5350; the copies there left out stages/transitions.)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import threading
import time
import tracemalloc
from pathlib import Path

PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE


def _digest(imdp) -> str:
    import hashlib

    h = hashlib.sha256()
    for name in ("row_group", "row_ptr", "col", "lo", "hi"):
        h.update(getattr(imdp, name).tobytes())
    return h.hexdigest()[:16]


class _Stop(Exception):
    """Raised after the measured stage: the run goes no further."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", required=True)
    ap.add_argument("--out", required=True, help="run directory (a copy: the measured stage is stored nowhere)")
    ap.add_argument("--refine-count", type=int, required=True)
    ap.add_argument("--round", type=int, default=1, help="the refinement round whose transitions stage is measured")
    ap.add_argument("--json")
    args = ap.parse_args()

    import dkl2prism
    from dkl2prism.abstraction import stage as abstraction_stage
    from dkl2prism.config import load_task
    from dkl2prism.report import Reporter

    task = load_task(args.task).with_refinement(args.round, args.refine_count)
    # the joint bounds only: the decoupled step is not what is measured, and it is slow on refined rounds
    task = dataclasses.replace(task, method=dataclasses.replace(
        task.method, synthesis=dataclasses.replace(task.synthesis, decoupled=False)))
    result: dict = {"task": args.task, "round": args.round, "refine_count": args.refine_count,
                    "code": str(Path(abstraction_stage.__file__).resolve().parents[2])}
    original = abstraction_stage.abstract_refined
    seen = {"round": 0}

    def measured(task, plan, cb, previous, progress=None, executor=abstraction_stage.SERIAL):
        seen["round"] += 1
        if seen["round"] < args.round:
            return original(task, plan, cb, previous, progress, executor)
        prev = previous.imdp
        peak = {"rss": 0}
        done = threading.Event()

        def sample() -> None:
            while not done.is_set():
                peak["rss"] = max(peak["rss"], rss_bytes())
                time.sleep(0.005)

        import dkl2prism.abstraction as abstraction

        assemble = abstraction.assemble_imdp
        rows_peak = {}

        def timed_assemble(*a, **kw):  # the rows' peak, then the assembly's (the IMDP check included)
            rows_peak["mb"] = tracemalloc.get_traced_memory()[1] / 2**20
            tracemalloc.reset_peak()
            return assemble(*a, **kw)

        abstraction.assemble_imdp = timed_assemble
        lines = []

        def seen_progress(line, *rest):
            lines.append(line)
            if progress is not None:
                progress(line, *rest)

        rss0 = rss_bytes()
        thread = threading.Thread(target=sample, daemon=True)
        tracemalloc.start()
        thread.start()
        t0 = time.perf_counter()
        imdp = original(task, plan, cb, previous, seen_progress, executor)
        wall = time.perf_counter() - t0
        _, traced_peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        done.set()
        thread.join()
        csr = imdp.row_ptr.nbytes + imdp.col.nbytes + imdp.lo.nbytes + imdp.hi.nbytes
        prev_csr = prev.row_ptr.nbytes + prev.col.nbytes + prev.lo.nbytes + prev.hi.nbytes
        result.update({
            "previous": {"cells": prev.n_cells, "transitions": int(prev.n_transitions), "csr_mb": prev_csr / 2**20},
            "new": {"cells": imdp.n_cells, "transitions": int(imdp.n_transitions), "csr_mb": csr / 2**20},
            "stage_s": wall,
            "imdp_sha256": _digest(imdp),
            "reuse": next((ln for ln in lines if "keep their rows" in ln), None),
            "traced_peak_rows_mb": rows_peak.get("mb"),
            "traced_peak_assemble_mb": traced_peak / 2**20,
            "traced_peak_mb": max(rows_peak.get("mb", 0.0), traced_peak / 2**20),
            "rss_increase_mb": (peak["rss"] - rss0) / 2**20,
            "traced_peak_over_csr": max(rows_peak.get("mb", 0.0) * 2**20, traced_peak) / csr,
        })
        raise _Stop

    abstraction_stage.abstract_refined = measured
    restore = abstraction_stage.TransitionsStage.restore

    def restore_initial_only(self, run_dir, key, inputs):  # a refined round's IMDP is always computed here
        return None if inputs.previous is not None else restore(self, run_dir, key, inputs)

    abstraction_stage.TransitionsStage.restore = restore_initial_only
    try:
        dkl2prism.run_task(task, args.out, Reporter(stream=sys.stderr), plots=False)
    except _Stop:
        pass
    else:
        sys.exit(f"the run ended before refinement round {args.round} (no undecided cell left to refine?)")
    print(json.dumps(result, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
