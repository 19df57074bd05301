"""Solve the stored IMDPs of a run directory again under another [synthesis] no_guarantee_action.

    .venv/bin/python benchmarks/resolve_with_rule.py RUN_DIR [--rule lowest] [--cells N ...]

For each IMDP stage in RUN_DIR/stages/transitions (or those with the given cell counts): the product with the
task's DFA, Storm's robust strategy with the rule, and Q^yes / Q^no / Q^? by volume. Used in BENCHMARKS.md
to put the paper's accounting next to ours on the same abstractions (a full run with the rule would also
refine differently).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from dkl2prism.config import load_task
from dkl2prism.imdp import IMDP
from dkl2prism.spec import build_product
from dkl2prism.synthesis import synthesize
from dkl2prism.synthesis.stage import make_dfa


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--rule", default="lowest")
    ap.add_argument("--cells", type=int, nargs="*")
    args = ap.parse_args()
    task = load_task(args.run_dir / "task.toml")
    dfa = make_dfa(task)
    thr = task.synthesis.threshold
    stages = sorted(args.run_dir.glob("stages/transitions/*.json"),
                    key=lambda f: json.loads(f.read_text())["meta"]["n_cells"])
    for f in stages:
        meta = json.loads(f.read_text())["meta"]
        if args.cells and meta["n_cells"] not in args.cells:
            continue
        with np.load(f.with_suffix(".npz")) as z:
            imdp = IMDP.from_arrays({k: z[k] for k in z.files}, meta)
        t0 = time.perf_counter()
        res = synthesize(build_product(imdp, dfa), precision=task.synthesis.precision,
                         no_guarantee_action=args.rule)
        vol = np.prod(imdp.cell_upper - imdp.cell_lower, axis=1)
        vol = vol / vol.sum()
        lo, hi = res.cell_p_lo, res.cell_p_hi
        print(f"{f.stem}: {meta['n_cells']} cells, rule {args.rule}: Q^yes {100 * vol[lo >= thr].sum():.2f} %, "
              f"Q^no {100 * vol[hi < thr].sum():.2f} %, Q^? {100 * vol[(lo < thr) & (hi >= thr)].sum():.2f} % "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
