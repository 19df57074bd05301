"""Paper Table II (learning accuracy), raw and calibrated, for the 2D, Dubins (3D) and 5D benchmarks.

    .venv/bin/python benchmarks/accuracy.py                 # all three systems, all seven models
    .venv/bin/python benchmarks/accuracy.py --systems sys2d --n-test 100000
    .venv/bin/python benchmarks/accuracy.py --systems sys5d --epochs 50

Writes benchmarks/results/accuracy_<system>.json (figures per model kind, plus the settings used) and
prints the table. Data: the task's |D_a|, |D_pred|, n_holdout, simulated with the task's seed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time
from pathlib import Path

from dkl2prism.config import MODEL_KINDS, load_task
from dkl2prism.learning import format_accuracy_table, run_accuracy

ROOT = Path(__file__).resolve().parents[1]

SPECS = {"sys2d": "sys2d_phi2.toml", "dubins": "dubins_phi1.toml", "sys5d": "sys5d_phi1.toml"}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--systems", nargs="+", default=list(SPECS), choices=list(SPECS))
    ap.add_argument("--models", nargs="+", default=list(MODEL_KINDS), choices=list(MODEL_KINDS))
    ap.add_argument("--n-test", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=1, help="seed of the test points")
    ap.add_argument("--action", type=int, default=0)
    ap.add_argument("--epochs", type=int, default=None, help="override model.epochs")
    ap.add_argument("--gp-steps", type=int, default=None, help="override model.gp_steps")
    ap.add_argument("--gp-lr", type=float, default=None, help="override model.gp_lr")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.systems:
        task = load_task(ROOT / "specs" / SPECS[name])
        overrides = {k: v for k, v in (("epochs", args.epochs), ("gp_steps", args.gp_steps),
                                       ("gp_lr", args.gp_lr)) if v is not None}
        task = dataclasses.replace(task, method=dataclasses.replace(task.method,
                                                                  model=dataclasses.replace(task.model, **overrides)))
        print(f"== {name}: |D_a| {task.data.n_per_action}, |D_pred| {task.data.n_pred}, "
              f"hold-out {task.data.n_holdout}, hidden {task.model.hidden}, epochs {task.model.epochs}, "
              f"gp {task.model.gp_steps} steps lr {task.model.gp_lr}", flush=True)
        t0 = time.perf_counter()
        results = run_accuracy(task, args.models, args.n_test, args.seed, action=args.action,
                               progress=lambda msg, *_: print("  " + msg, flush=True))
        table = format_accuracy_table(results)
        print(table, flush=True)
        doc = {
            "system": name,
            "spec": SPECS[name],
            "action": args.action,
            "n_test": args.n_test,
            "settings": {
                "n_per_action": task.data.n_per_action, "n_pred": task.data.n_pred,
                "n_holdout": task.data.n_holdout, "hidden": list(task.model.hidden),
                "epochs": task.model.epochs, "batch_size": task.model.batch_size, "lr": task.model.lr,
                "gp_steps": task.model.gp_steps, "gp_lr": task.model.gp_lr, "seed": task.seed,
            },
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
            "wall_s": time.perf_counter() - t0,
            "results": results,
            "table": table,
        }
        path = args.out / f"accuracy_{name}.json"
        path.write_text(json.dumps(doc, indent=1))
        print(f"wrote {path}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
