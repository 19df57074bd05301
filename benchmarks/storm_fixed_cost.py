"""Where Storm's time goes on a large product: its robust check at several precisions, without the scheduler,
COOPERATIVE, and a one-step bounded query, on one model built once; then the whole certified engine at
several Storm precisions. Shows whether a lower ``synthesis.storm_precision`` can pay (it does when Storm's
time is value-iteration sweeps, not when it is a fixed cost of its checker).

    .venv/bin/python benchmarks/storm_fixed_cost.py --case dubins-2

Cases and run directories as in benchmarks/synthesis_engines.py (make the run first).
"""

from __future__ import annotations

import argparse
import importlib.util
import time
from pathlib import Path

import numpy as np

from dkl2prism.config import load_task
from dkl2prism.spec import build_product, ltlf_to_dfa
from dkl2prism.synthesis import storm

HERE = Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("synthesis_engines", HERE / "synthesis_engines.py")
assert _spec is not None and _spec.loader is not None
engines = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(engines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="dubins-2", choices=sorted(engines.CASES))
    args = ap.parse_args()
    run, spec, which = engines.CASES[args.case]
    if not engines.has_imdp_stages(engines.ROOT / run):
        raise SystemExit(f"{args.case}: {run} has no IMDP stages (make the run first)")
    task = load_task(engines.ROOT / spec)
    product = build_product(engines.imdps_of_run(engines.ROOT / run)[which],
                            ltlf_to_dfa(task.formula, tuple(task.regions)))
    print(f"{args.case}: {product.n_states} product states, {product.n_transitions} transitions", flush=True)
    t0 = time.perf_counter()
    model = storm.build_storm_model(product.row_group, product.row_ptr, product.col, product.lo, product.hi,
                                    storm.product_labels(product), "umb")
    print(f"  UMB build {time.perf_counter() - t0:.2f} s", flush=True)
    queries = [('Pmax=? [F "accept"]', "ROBUST", p, True) for p in (0.5, 1e-3, 1e-6)]
    queries += [('Pmax=? [F "accept"]', "ROBUST", 1e-3, False), ('Pmax=? [F "accept"]', "COOPERATIVE", 0.5, False),
                ('Pmax=? [F<=1 "accept"]', "ROBUST", 0.5, False)]
    for prop, mode, precision, scheduler in queries:
        t0 = time.perf_counter()
        storm._check(model, prop, mode, storm.storm_environment(precision), scheduler=scheduler)  # the raw query
        print(f"  {prop} {mode} precision {precision:g} scheduler {scheduler}: {time.perf_counter() - t0:.2f} s",
              flush=True)
    init = product.initial_state_of_cell
    for sp in (1e-3, 1e-2, 5e-2):
        t0 = time.perf_counter()
        res = storm.synthesize(product, storm_precision=sp)
        tm = res.timings
        print(f"  engine, storm_precision {sp:g}: {time.perf_counter() - t0:.1f} s (build {tm.build_s:.1f} / Storm "
              f"{tm.storm_s:.1f} / improve {tm.improve_s:.1f} / certify {tm.certify_s:.1f} / p* {tm.optimum_s:.1f});"
              f" mean p_lo {res.p_lo[init].mean():.9f}, gap max {np.max(res.p_star[init] - res.p_lo[init]):.1e}",
              flush=True)


if __name__ == "__main__":
    main()
