"""Synthesis engines on the same products, in one process: Storm's robust value iteration at 1e-6 (the engine
before issue 12) against the certified engine (Storm at 1e-3, strategy improvement, certified p̌, p̂, p*).

    .venv/bin/python benchmarks/synthesis_engines.py [--only demo,dubins-0,...] [--json FILE]
    .venv/bin/python benchmarks/synthesis_engines.py --prune 0,1e-5,1e-4,1e-3 [--only ...] [--json FILE]

Each case is a round of a finished run directory (its IMDP stage) and the task's DFA; the product is built
once and given to both engines. Make the run directories first (commands in BENCHMARKS.md, "Synthesis
engines"); a case whose run directory is missing is skipped with a note.

Per case: wall time of each engine (and its parts), the cost of one Bellman sweep in ns per transition
(ours: nature's greedy response and the row values over every row of the product; Storm's: the difference
of robust F<=11 and F<=1, over 10 sweeps), p̌ agreement at the cells' initial product states, Q^yes (p̌ ≥
0.95) of both, and the certified optimality gap p* − p̌. Written to benchmarks/results/synthesis_engines.json.

``--prune``: instead, the certified engine alone at each ``synthesis.storm_prune`` listed (0 first: Storm sees
the full product), on the same product in the same process: total time and parts, the size of Storm's model,
p̌ at the cells against the first setting (min / max difference), Q^yes cells, gap max, strategy iterations.
Written to benchmarks/results/storm_prune.json unless --json says otherwise.
"""

from __future__ import annotations

import argparse
import glob
import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from dkl2prism.config import load_task
from dkl2prism.imdp import IMDP
from dkl2prism.spec import build_product, ltlf_to_dfa
from dkl2prism.spec.product import Product
from dkl2prism.synthesis import storm
from dkl2prism.synthesis.bellman import Rows, greedy, row_values
from dkl2prism.synthesis.reference import certified_min_reachability

ROOT = Path(__file__).resolve().parents[1]
# name: (run directory, task file, round: index into the run's IMDPs sorted by size)
CASES = {
    "demo": ("runs/demo", "specs/sys2d_phi2.toml", 0),
    "sys2d-refined": ("runs/ref2", "specs/sys2d_phi2.toml", -1),
    "dubins-0": ("runs/dubins9200", "specs/dubins_phi1.toml", 0),
    "dubins-2": ("runs/dubins9200", "specs/dubins_phi1.toml", -1),
    "sys5d-0": ("runs/sys5d", "specs/sys5d_phi1.toml", 0),
    "sys5d-1": ("runs/sys5d", "specs/sys5d_phi1.toml", 1),
    "sys5d-2": ("runs/sys5d", "specs/sys5d_phi1.toml", 2),
}
THRESHOLD = 0.95
OLD_CERTIFY_MAX_STATES, OLD_CERTIFY_MAX_TRANSITIONS = 20_000, 2_000_000  # the old engine's certified path


IMDP_STAGE_DIRS = ("transitions", "imdp")  # the transitions stage's folder; "imdp" in runs made before it


def has_imdp_stages(run: Path) -> bool:
    return any((run / "stages" / d).is_dir() for d in IMDP_STAGE_DIRS)


def imdps_of_run(run: Path) -> list[IMDP]:
    """Every IMDP stage of a run directory, smallest first (the rounds, as refinement only adds cells)."""
    out = []
    for d in IMDP_STAGE_DIRS:
        for npz in glob.glob(str(run / "stages" / d / "*.npz")):
            meta = json.loads(Path(npz[:-4] + ".json").read_text())["meta"]
            with np.load(npz) as z:
                out.append(IMDP.from_arrays({k: z[k] for k in z.files}, meta))
    return sorted(out, key=lambda m: m.n_cells)


def todays_engine(product: Product, precision: float = 1e-6) -> dict[str, Any]:
    """The engine before issue 12: Storm's robust VI at ``precision`` for the strategy (memory builder), then
    p̌ and p̂ by certified policy iteration (sparse direct solves) up to 20,000 states and 2 M induced
    transitions, Storm's early-stopped value iteration (no error bound) above."""
    t0 = time.perf_counter()
    product, _ = storm.lump_zero_lower_bounds(product)
    labels = storm.product_labels(product)
    model = storm.build_storm_model(product.row_group, product.row_ptr, product.col, product.lo, product.hi,
                                    labels, "memory")
    t1 = time.perf_counter()
    rows, _values, result = storm._storm_strategy(model, product, precision)
    t2 = time.perf_counter()
    counts = product.row_ptr[rows + 1] - product.row_ptr[rows]
    certified = product.n_states <= OLD_CERTIFY_MAX_STATES and int(counts.sum()) <= OLD_CERTIFY_MAX_TRANSITIONS
    if certified:
        offsets = np.cumsum(counts) - counts
        entries = np.repeat(product.row_ptr[rows] - offsets, counts) + np.arange(int(counts.sum()))
        chain = IMDP(n_states=product.n_states, action_names=product.action_names,
                     row_group=np.arange(product.n_states + 1), row_action=product.row_action[rows],
                     row_ptr=np.concatenate([[0], np.cumsum(counts)]), col=product.col[entries],
                     lo=product.lo[entries], hi=product.hi[entries], propositions=(), labels=(), n_cells=0,
                     check=False)
        lower = certified_min_reachability(chain, np.array([product.accept]))
        fail = certified_min_reachability(chain, np.sort(product.fail_states))
        certified = lower.certified and fail.certified
        p_lo, p_hi = lower.values, 1.0 - fail.values
    if not certified:
        p_lo, p_hi = storm._uncertified_bounds(model, product, rows, result, False, labels, "memory", precision)
    t3 = time.perf_counter()
    return {"p_lo": p_lo, "p_hi": p_hi, "certified": bool(certified), "build_s": t1 - t0, "storm_s": t2 - t1,
            "bounds_s": t3 - t2, "total_s": t3 - t0}


def our_sweep_ns(product: Product, repeats: int = 3) -> float:
    """ns per transition of one Bellman sweep of ours: nature's greedy response over every row + row values."""
    full = Rows.of(product)
    values = np.random.default_rng(0).random(product.n_states)
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        g = greedy(full, values)
        np.maximum.reduceat(row_values(full, g.p, values), product.row_group[:-1])
        best = min(best, time.perf_counter() - t)
    return 1e9 * best / product.n_transitions


def storm_sweep_ns(product: Product) -> float:
    """ns per transition of one robust sweep of Storm (F<=11 minus F<=1, over 10 sweeps)."""
    import stormpy

    product, _ = storm.lump_zero_lower_bounds(product)
    model = storm.build_storm_model(product.row_group, product.row_ptr, product.col, product.lo, product.hi,
                                    storm.product_labels(product), "auto")
    times = []
    for k in (1, 11):
        prop = stormpy.parse_properties(f'Pmax=? [F<={k} "accept"]')[0]
        t = time.perf_counter()
        stormpy.model_checking(model, prop, uncertainty_resolution_mode=stormpy.UncertaintyResolutionMode.ROBUST)
        times.append(time.perf_counter() - t)
    return 1e9 * max(times[1] - times[0], 0.0) / 10 / product.n_transitions


def certified_only(name: str) -> None:
    """The certified engine alone on a case, one line: for an A/B of two versions of the engine on the same
    products, e.g. ``PYTHONPATH=/tmp/old .venv/bin/python benchmarks/synthesis_engines.py --certified-only``
    with /tmp/old a ``git worktree`` of the older commit (PYTHONPATH comes before the installed package)."""
    import dkl2prism

    run, spec, which = CASES[name]
    if not has_imdp_stages(ROOT / run):
        print(f"{name}: {run} has no IMDP stages; skipped (make the run first)")
        return
    task = load_task(ROOT / spec)
    product = build_product(imdps_of_run(ROOT / run)[which], ltlf_to_dfa(task.formula, tuple(task.regions)))
    t0 = time.perf_counter()
    res = storm.synthesize(product)
    total = time.perf_counter() - t0
    init, tm = product.initial_state_of_cell, res.timings
    q_yes = int(np.sum(res.p_lo[init] >= THRESHOLD))
    print(f"{name} ({Path(dkl2prism.__file__).parent}): total {total:.1f} s (build {tm.build_s:.1f} / Storm "
          f"{tm.storm_s:.1f} / improve {tm.improve_s:.1f} / certify {tm.certify_s:.1f} / p* {tm.optimum_s:.1f}); "
          f"gap max {np.max(res.p_star[init] - res.p_lo[init]):.1e}; Q^yes cells {q_yes}; "
          f"mean p_lo {float(res.p_lo[init].mean()):.9f}", flush=True)


def run_case(name: str) -> dict[str, Any] | None:
    run, spec, which = CASES[name]
    run_dir = ROOT / run
    if not has_imdp_stages(run_dir):
        print(f"{name}: {run} has no IMDP stages; skipped (make the run first)")
        return None
    task = load_task(ROOT / spec)
    imdps = imdps_of_run(run_dir)
    dfa = ltlf_to_dfa(task.formula, tuple(task.regions))
    product = build_product(imdps[which], dfa)
    print(f"{name}: product {product.n_states:,} states, {product.n_rows:,} choices, "
          f"{product.n_transitions:,} transitions", flush=True)
    old = todays_engine(product)
    t = time.perf_counter()
    new = storm.synthesize(product)
    new_s = time.perf_counter() - t
    init = product.initial_state_of_cell
    diff = new.p_lo[init] - np.asarray(old["p_lo"])[init]
    record = new.record()
    out = {
        "product_states": product.n_states, "choices": product.n_rows, "transitions": product.n_transitions,
        "todays_engine": {k: (round(v, 3) if isinstance(v, float) else v) for k, v in old.items()
                          if k not in ("p_lo", "p_hi")},
        "certified_engine": {"total_s": round(new_s, 3),
                             **{k: round(getattr(new.timings, k), 3) for k in ("build_s", "storm_s", "improve_s",
                                                                               "certify_s", "optimum_s")},
                             **record},
        "speed_up": round(old["total_s"] / new_s, 2),
        "p_lo_new_minus_old_min": float(diff.min()), "p_lo_new_minus_old_max": float(diff.max()),
        "q_yes_cells_old": int(np.sum(np.asarray(old["p_lo"])[init] >= THRESHOLD)),
        "q_yes_cells_new": int(np.sum(new.p_lo[init] >= THRESHOLD)),
        "sweep_ns_per_transition_ours": round(our_sweep_ns(product), 1),
        "sweep_ns_per_transition_storm": round(storm_sweep_ns(product), 1),
    }
    print(json.dumps(out, indent=1), flush=True)
    return out


def prune_case(name: str, taus: list[float]) -> dict[str, Any] | None:
    """The certified engine at each pruning threshold in ``taus`` on one product (module docstring)."""
    run, spec, which = CASES[name]
    if not has_imdp_stages(ROOT / run):
        print(f"{name}: {run} has no IMDP stages; skipped (make the run first)")
        return None
    task = load_task(ROOT / spec)
    product = build_product(imdps_of_run(ROOT / run)[which], ltlf_to_dfa(task.formula, tuple(task.regions)))
    init = product.initial_state_of_cell
    out: dict[str, Any] = {"product_states": product.n_states, "choices": product.n_rows,
                           "transitions": product.n_transitions, "settings": {}}
    reference = None
    for tau in taus:
        t0 = time.perf_counter()
        res = storm.synthesize(product, storm_prune=tau)
        total = time.perf_counter() - t0
        tm, rec = res.timings, res.record()
        p_lo = res.p_lo[init]
        if reference is None:
            reference = p_lo
        diff = p_lo - reference
        row = {"total_s": round(total, 3),
               **{k: round(getattr(tm, k), 3) for k in ("build_s", "storm_s", "improve_s", "certify_s", "optimum_s")},
               "storm_model": rec["storm_model"], "certified": rec["certified"],
               "strategy_iterations": rec["strategy_iterations"],
               "p_lo_minus_first_min": float(diff.min()), "p_lo_minus_first_max": float(diff.max()),
               "q_yes_cells": int(np.sum(p_lo >= THRESHOLD)),
               "gap_max": float(np.max(res.p_star[init] - p_lo)), "mean_p_lo": float(p_lo.mean())}
        out["settings"][f"{tau:g}"] = row
        sm = row["storm_model"]
        print(f"{name} storm_prune {tau:g}: total {total:.1f} s (build {tm.build_s:.1f} / Storm {tm.storm_s:.1f} / "
              f"improve {tm.improve_s:.1f} / certify {tm.certify_s:.1f} / p* {tm.optimum_s:.1f}); Storm model "
              f"{sm['transitions']:,} transitions; {rec['strategy_iterations']} strategy iterations; p̌ − first "
              f"{diff.min():.1e} / {diff.max():.1e}; Q^yes cells {row['q_yes_cells']}; gap max {row['gap_max']:.1e}; "
              f"certified {rec['certified']}", flush=True)
        del res
    return out


def peak_memory(name: str) -> dict[str, float]:
    """Peak resident memory (GB) of each engine alone on the case, each in a fresh process (product
    building included: the same in both)."""
    import subprocess
    import sys

    out = {}
    for engine in ("todays", "certified"):
        res = subprocess.run([sys.executable, __file__, "--one", name, engine], cwd=ROOT, capture_output=True,
                             text=True, check=True)
        out[engine] = round(int(res.stdout.strip().splitlines()[-1]) / 1e6, 2)  # KiB → GB
    return out


def one_engine(name: str, engine: str) -> None:
    run, spec, which = CASES[name]
    task = load_task(ROOT / spec)
    product = build_product(imdps_of_run(ROOT / run)[which], ltlf_to_dfa(task.formula, tuple(task.regions)))
    if engine == "todays":
        todays_engine(product)
    else:
        storm.synthesize(product)
    import resource

    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", help="comma-separated case names: " + ", ".join(CASES))
    ap.add_argument("--json", help="where to write the results (default benchmarks/results/synthesis_engines.json, "
                                   "with --prune storm_prune.json)")
    ap.add_argument("--memory", action="store_true", help="also the peak memory of each engine alone (slower)")
    ap.add_argument("--certified-only", action="store_true",
                    help="only the certified engine, one line per case, nothing written (A/B of engine versions)")
    ap.add_argument("--prune", help="comma-separated storm_prune thresholds (0 first): the certified engine at each")
    ap.add_argument("--one", nargs=2, metavar=("CASE", "ENGINE"), help=argparse.SUPPRESS)  # --memory's child
    args = ap.parse_args()
    if args.one:
        one_engine(*args.one)
        return
    names = args.only.split(",") if args.only else list(CASES)
    if args.certified_only:
        for name in names:
            certified_only(name)
        return
    results: dict[str, Any] = {"machine": f"{platform.machine()}, {__import__('os').cpu_count()} cores, "
                                          f"Python {platform.python_version()}",
                               "date": time.strftime("%Y-%m-%d %H:%M"), "cases": {}}
    results_dir = ROOT / "benchmarks" / "results"
    path = Path(args.json or results_dir / ("storm_prune.json" if args.prune else "synthesis_engines.json"))
    if path.is_file():
        results["cases"] = json.loads(path.read_text()).get("cases", {})
    for name in names:
        out = prune_case(name, [float(t) for t in args.prune.split(",")]) if args.prune else run_case(name)
        if out is not None and args.prune:
            out["command"] = f".venv/bin/python benchmarks/synthesis_engines.py --prune {args.prune} --only {name}"
            out["date"] = time.strftime("%Y-%m-%d %H:%M")
        if out is not None:
            if args.memory and not args.prune:
                out["peak_memory_gb"] = peak_memory(name)
                print(name, "peak memory (GB):", out["peak_memory_gb"], flush=True)
            results["cases"][name] = out
            path.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
