"""Command line: arguments → configuration → pipeline. Thin by design.

Exit codes: 0 success, 2 bad input (one-line message, no traceback), 1 internal error (a bug: one line
asking to report it; the traceback goes to the log), 130 interrupted (re-run to resume).
"""

from __future__ import annotations

import argparse
import logging
import sys
import traceback
import warnings
from pathlib import Path

from dkl2prism.errors import Dkl2PrismError

EXIT_BAD_INPUT = 2
EXIT_INTERNAL = 1
EXIT_INTERRUPTED = 130


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dkl2prism",
        description=(
            "Turn data from an unknown stochastic system into a controller with formal guarantees: learn the "
            "dynamics with deep kernel learning, abstract to an interval MDP with sound bounds, synthesise a "
            "robust strategy for an LTLf task with Storm, refine, and validate by simulation."
        ),
        epilog="Example: dkl2prism run specs/sys2d_phi2.toml --out runs/sys2d",
    )
    p.add_argument("--quiet", action="store_true", help="print only warnings, errors and the final table")
    p.add_argument("--verbose", action="store_true", help="print details of every stage")
    p.add_argument("--log", metavar="FILE", help="also write a log (with tracebacks of internal errors) to FILE")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser("run", help="run a task end to end (learn, abstract, synthesise, refine, summarise)",
                       description="Run a task file end to end. Finished stages are cached in the output "
                                   "directory; re-running resumes from the last finished stage.")
    r.add_argument("spec", help="task file (TOML), e.g. specs/sys2d_phi2.toml")
    r.add_argument("--out", metavar="DIR", help="run directory (default: runs/<task name>)")
    r.add_argument("--model", metavar="KIND", help="override the model kind: gp, nngp, nngp-l, f-dkl, f-dkl-l, "
                                                    "s-dkl, s-dkl-l")
    r.add_argument("--refinements", type=int, metavar="N", help="refinement rounds (overrides the task file)")
    r.add_argument("--refine-count", type=int, metavar="K", help="cells split per refinement round")
    r.add_argument("--no-plots", action="store_true", help="skip the PNG plots")

    a = sub.add_parser("accuracy", help="learning accuracy and calibration (the paper's Table II)",
                       description="Train models on the task's data and report max err_mu, max err_sigma, "
                                   "2-sigma coverage and z quantiles over test points, raw and calibrated.")
    a.add_argument("spec", help="task file (TOML)")
    a.add_argument("--models", default="all", help="comma-separated kinds or 'all' (default)")
    a.add_argument("--n-test", type=int, default=100_000, help="test points (default 100000)")
    a.add_argument("--json", metavar="FILE", help="write the results as JSON to FILE")

    e = sub.add_parser("export", help="write a run's IMDP as Storm DRN and/or PRISM explicit files",
                       description="Export the IMDP of a finished run (the last refinement round).")
    e.add_argument("run_dir", help="a run directory written by 'dkl2prism run'")
    e.add_argument("--format", choices=["drn", "prism", "all"], default="all", help="file format (default all)")
    e.add_argument("--to", metavar="DIR", help="output directory (default: the run directory)")

    c = sub.add_parser("check", help="run the robust LTLf query with Storm on an existing IMDP file",
                       description="Read an IMDP (DRN with double-interval values, or a PRISM .tra with .lab "
                                   "beside it) whose state labels carry the formula's propositions; report the "
                                   "robust lower/upper satisfaction probabilities.")
    c.add_argument("file", help="IMDP file: .drn, or .tra (with .lab and optional .sta)")
    c.add_argument("--formula", required=True, help="LTLf formula over the file's state labels, e.g. 'G(!b) & F(a)'")
    c.add_argument("--precision", type=float, default=1e-6, help="Storm value-iteration precision")
    c.add_argument("--json", metavar="FILE", help="write per-state results as JSON")

    v = sub.add_parser("validate", help="simulate the true system under the controller and compare with [p_lo, p_hi]",
                       description="Needs a simulator (a benchmark system): samples cells stratified over "
                                   "Q^yes/Q^no/Q^?, runs the controller from uniform initial states and tests the "
                                   "empirical success rate against the guaranteed bounds (Wilson interval).")
    v.add_argument("run_dir", help="a run directory written by 'dkl2prism run'")
    v.add_argument("--cells", type=int, default=60, help="cells to sample (default 60)")
    v.add_argument("--runs", type=int, default=200, help="runs per cell (default 200)")
    v.add_argument("--horizon", type=int, default=200, help="maximum steps per run (default 200)")
    v.add_argument("--seed", type=int, default=0)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    log = _setup_log(args.log)
    from dkl2prism.report import Reporter

    rep = Reporter(quiet=args.quiet, verbose=args.verbose)
    warnings.simplefilter("default")
    _route_warnings(rep)
    try:
        return _dispatch(args, rep)
    except Dkl2PrismError as e:
        print(f"error: {e}", file=sys.stderr)
        log.error("bad input: %s", e)
        return e.exit_code
    except KeyboardInterrupt:
        print("interrupted: finished stages are kept; run the same command again to resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as e:  # noqa: BLE001 - the one place that catches bugs
        tb = traceback.format_exc()
        log.error("internal error\n%s", tb)
        where = _crash_log(tb, args)
        print(f"internal error ({type(e).__name__}: {e}). This is a bug in dkl2prism; please report it "
              f"with the traceback in {where}", file=sys.stderr)
        return EXIT_INTERNAL


def _dispatch(args: argparse.Namespace, rep) -> int:  # noqa: ANN001
    if args.command == "run":
        from dkl2prism.config import load_task
        from dkl2prism.runner import print_summary_table, run_task

        task = load_task(args.spec)
        if args.model:
            task = task.with_model_kind(args.model)
        if args.refinements is not None or args.refine_count is not None:
            if (args.refinements is not None and args.refinements < 0) or (
                args.refine_count is not None and args.refine_count <= 0
            ):
                raise Dkl2PrismError("--refinements must be ≥ 0 and --refine-count > 0")
            task = task.with_refinement(args.refinements, args.refine_count)
        out = Path(args.out) if args.out else Path("runs") / task.name
        run = run_task(task, out, rep, plots=not args.no_plots)
        print(print_summary_table(run.summary))
        return 0
    if args.command == "accuracy":
        from dkl2prism.config import MODEL_KINDS, load_task
        from dkl2prism.learning import format_accuracy_table, run_accuracy

        task = load_task(args.spec)
        kinds = list(MODEL_KINDS) if args.models == "all" else [k.strip() for k in args.models.split(",") if k.strip()]
        for k in kinds:
            if k not in MODEL_KINDS:
                raise Dkl2PrismError(
                    f"--models: unknown model kind '{k}'; choose from {', '.join(MODEL_KINDS)} or 'all'"
                )
        if args.n_test <= 0:
            raise Dkl2PrismError("--n-test must be positive")
        if task.data.file is not None:
            raise Dkl2PrismError(
                "accuracy needs a simulator (the true f) to measure errors; this task uses a data file"
            )
        results = run_accuracy(task, kinds, n_test=args.n_test, seed=task.seed)
        print(format_accuracy_table(results))
        if args.json:
            from dkl2prism.pipeline import write_json

            write_json(Path(args.json), results)
        return 0
    if args.command == "export":
        from dkl2prism.runner import export_run

        for f in export_run(Path(args.run_dir), args.format, Path(args.to) if args.to else None):
            rep.info(f"wrote {f}")
        return 0
    if args.command == "check":
        from dkl2prism.runner import check_file

        print(check_file(Path(args.file), args.formula, args.precision, Path(args.json) if args.json else None))
        return 0
    if args.command == "validate":
        from dkl2prism.validate import format_validation, validate_run

        for name, val in (("--cells", args.cells), ("--runs", args.runs), ("--horizon", args.horizon)):
            if val <= 0:
                raise Dkl2PrismError(f"{name} must be positive, got {val}")
        report = validate_run(Path(args.run_dir), cells=args.cells, runs=args.runs, horizon=args.horizon,
                              seed=args.seed, rep=rep)
        print(format_validation(report))
        return 0
    raise Dkl2PrismError(f"unknown command {args.command}")


def _setup_log(path: str | None) -> logging.Logger:
    log = logging.getLogger("dkl2prism")
    log.setLevel(logging.INFO)
    log.propagate = False
    for h in list(log.handlers):
        log.removeHandler(h)
    if path:
        h = logging.FileHandler(path)
        h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        log.addHandler(h)
    else:
        log.addHandler(logging.NullHandler())
    return log


def _crash_log(tb: str, args: argparse.Namespace) -> str:
    if getattr(args, "log", None):
        return str(args.log)
    run_dir = getattr(args, "out", None) or getattr(args, "run_dir", None)
    target = Path(run_dir) / "crash.log" if run_dir and Path(run_dir).is_dir() else Path("dkl2prism-crash.log")
    try:
        target.write_text(tb)
    except OSError:
        return "(could not write a crash log)"
    return str(target)


def _route_warnings(rep) -> None:  # noqa: ANN001
    def show(message, category, filename, lineno, file=None, line=None):  # noqa: ANN001
        rep.warn(str(message))

    warnings.showwarning = show  # type: ignore[assignment]


if __name__ == "__main__":
    raise SystemExit(main())
