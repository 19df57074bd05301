"""Benchmark (issue 15): the transitions stage on a REFINED partition, the rows of every cell of a finished
run's last round computed again by ``build_rows`` (what a refined round does when no row is reused; Dubins
reuses none).

Reads the last round's partition and posterior bounds from a run directory, times ``build_rows`` over all
cells (best of ``--repeat``), and prints a digest of the rows (sha256 of row_ptr, col, lo, hi, lump_hi), so
that two versions of the code can be compared in one command on the same inputs::

    git worktree add /tmp/oldtree <commit>
    for tree in /tmp/oldtree .; do PYTHONPATH=$tree .venv/bin/python benchmarks/refined_transitions.py RUN_DIR \\
        --json /tmp/rt_$(basename $tree).json; done
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--json", help="write the result here")
    args = ap.parse_args()

    import numpy as np

    import dkl2prism
    from dkl2prism.abstraction.builder import build_rows
    from dkl2prism.bounds.artifact import PosteriorBounds
    from dkl2prism.explain import _last_stage_key
    from dkl2prism.io.rundir import RunDir
    from dkl2prism.runner import load_run

    d = Path(args.run_dir)
    run = load_run(d)
    rd = RunDir.open(d)
    manifest = json.loads((d / "manifest.json").read_text())
    arrays, _ = rd.load_stage("posterior_bounds", _last_stage_key(manifest, "posterior_bounds", d))
    bounds = PosteriorBounds.from_arrays(arrays)
    partition = run.tables.partition
    noise = np.asarray(run.task.system.noise_var, dtype=np.float64)
    truncation = float(run.task.abstraction.truncation)
    times = []
    block = None
    for _ in range(max(1, args.repeat)):
        t0 = time.perf_counter()
        block = build_rows(partition, None, bounds, noise, truncation)
        times.append(time.perf_counter() - t0)
    assert block is not None
    h = hashlib.sha256()
    for name in ("row_ptr", "col", "lo", "hi", "lump_hi"):
        h.update(np.ascontiguousarray(getattr(block, name)).tobytes())
    tree = Path(dkl2prism.__file__).resolve().parents[1]
    commit = subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    result = {"run_dir": str(d), "code": str(tree), "commit": commit, "cells": int(partition.n_cells),
              "rows": int(block.n_rows), "transitions": int(block.n_transitions),
              "candidates": int(block.n_candidates), "seconds": times, "best_s": min(times),
              "sha256": h.hexdigest()}
    print(json.dumps(result, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
