"""Command line: arguments → configuration → pipeline. Thin by design.

Exit codes: 0 success, 2 bad input (one-line message, no traceback), 1 internal error (a bug: one line
asking to report it; the traceback goes to the log), 130 interrupted by SIGINT (Ctrl-C) and 143 by SIGTERM
(both: finished stages are kept; re-run to resume).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import traceback
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TextIO

from dkl2prism.errors import Dkl2PrismError
from dkl2prism.io.atomic import atomic_write_text
from dkl2prism.report import Reporter, attach_handler, detach_handler

EXIT_BAD_INPUT = 2
EXIT_INTERNAL = 1
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143  # 128 + SIGTERM, as a shell reports a process ended by it


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread by the handler :func:`main` installs. A KeyboardInterrupt, so
    every path that cleans up after Ctrl-C (the background export, worker threads, atomic writes) does the
    same after a `kill` or a job scheduler's stop."""


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated()


@contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """While the command runs, SIGTERM raises :class:`Terminated` (only the main thread can set handlers;
    elsewhere, e.g. main() called from a worker thread, the signal keeps its disposition)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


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
    from dkl2prism import __version__

    p.add_argument("--version", action="version", version=f"dkl2prism {__version__}")

    def global_options(parser: argparse.ArgumentParser, default: object) -> None:
        parser.add_argument("--quiet", action="store_true", default=default,
                            help="print only warnings, errors and the final table")
        parser.add_argument("--verbose", action="store_true", default=default, help="print details of every stage")
        parser.add_argument("--log", metavar="FILE", default=default,
                            help="also write a log (with tracebacks of internal errors) to FILE")

    global_options(p, None)
    p.set_defaults(quiet=False, verbose=False, log=None)
    # the same options after the command (`dkl2prism export RUN --quiet`); SUPPRESS keeps what was given before it
    common = argparse.ArgumentParser(add_help=False)
    global_options(common, argparse.SUPPRESS)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser("run", parents=[common],
                       help="run a task end to end (learn, abstract, synthesise, refine, summarise)",
                       description="Run a task file end to end. Finished stages are cached in the output "
                                   "directory; re-running resumes from the last finished stage.")
    r.add_argument("spec", help="task file (TOML), e.g. specs/sys2d_phi2.toml")
    r.add_argument("--out", metavar="DIR", help="run directory (default: runs/<task name>)")
    r.add_argument("--model", metavar="KIND", help="override the model kind: gp, nngp, nngp-l, f-dkl, f-dkl-l, "
                                                    "s-dkl, s-dkl-l")
    r.add_argument("--refinements", type=int, metavar="N", help="refinement rounds (overrides the task file)")
    r.add_argument("--refine-count", type=int, metavar="K", help="cells split per refinement round")
    r.add_argument("--no-plots", action="store_true", help="skip the PNG plots")

    a = sub.add_parser("accuracy", parents=[common],
                       help="learning accuracy and calibration (the paper's Table II)",
                       description="Train models on the task's data and report max err_mu, max err_sigma, "
                                   "2-sigma coverage and z quantiles over test points, raw and calibrated.")
    a.add_argument("spec", help="task file (TOML)")
    a.add_argument("--models", default="all", help="comma-separated kinds or 'all' (default)")
    a.add_argument("--n-test", type=int, default=100_000, help="test points (default 100000)")
    a.add_argument("--json", metavar="FILE", help="write the results as JSON to FILE")

    e = sub.add_parser("export", parents=[common],
                       help="write a run's IMDP, product, strategy and properties for Storm and PRISM",
                       description="Export a finished run (its last refinement round) for Storm and PRISM: the "
                                   "IMDP (imdp.*), the product IMDP x DFA (product.*), the interval DTMC the "
                                   "strategy induces on it (induced.*), the strategy with its certified bounds "
                                   "(strategy.csv; strategy.sched in Storm's scheduler format) and PRISM properties "
                                   "(product.props, induced.props): Pmin=? [F \"accept\"] on induced.* gives p_lo, "
                                   "1 - Pmin=? [F \"fail\"] gives p_hi.")
    e.add_argument("run_dir", help="a run directory written by 'dkl2prism run'")
    e.add_argument("--format", choices=["drn", "prism", "all", "imdp"], default="all",
                   help="drn: the Storm DRN files (.drn) and the strategy; prism: the PRISM files (.tra/.lab/.sta, "
                        ".props) and the strategy; all (default): both; imdp: the IMDP alone, in both formats")
    e.add_argument("--to", metavar="DIR", help="output directory (default: the run directory)")
    e.add_argument("--pad-choices", action="store_true",
                   help="give every state of product.* as many choices as the state with the most (copies of "
                        "its last choice; values unchanged), for readers that need it, e.g. IntervalMDP.jl")

    c = sub.add_parser("check", parents=[common],
                       help="run the robust LTLf query with Storm on an existing IMDP file",
                       description="Read an IMDP (DRN with double-interval values, or a PRISM .tra with .lab and .sta "
                                   "beside it) whose state labels carry the formula's propositions; report the "
                                   "certified robust lower/upper satisfaction probabilities and the optimality gap. "
                                   "Given a product.drn written by 'dkl2prism export' (no --formula needed), "
                                   "check that p_lo and p_hi of the strategy.csv beside it are sound bounds for it "
                                   "(certificate check) and report how close they are to the strategy's values.")
    c.add_argument("file", help="IMDP file: .drn, or .tra (with .lab and .sta beside it); or an exported product.drn")
    c.add_argument("--formula", help="LTLf formula over the file's state labels, e.g. 'G(!b) & F(a)' (required "
                                     "unless the file is an exported product)")
    c.add_argument("--precision", type=float, default=1e-6,
                   help="below this a state counts as having no guarantee (default 1e-6); the bounds are certified")
    c.add_argument("--json", metavar="FILE", help="write per-state results as JSON")

    v = sub.add_parser("validate", parents=[common],
                       help="simulate the true system under the controller and compare with [p_lo, p_hi]",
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
    args = parser.parse_args(argv)  # usage errors: argparse prints them and exits with 2
    if args.quiet and args.verbose:
        print("error: --quiet and --verbose contradict each other; give at most one", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        log_stream = open(args.log, "a", encoding="utf-8") if args.log else None  # noqa: SIM115 - closed below
    except OSError as e:
        print(f"error: cannot open the log file {args.log} ({e.strerror}); give a writable path to --log",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    log = _setup_log(log_stream)
    rep = Reporter(quiet=args.quiet, verbose=args.verbose, stream=sys.stderr)  # the one handler on stderr
    log.info("dkl2prism %s", " ".join(sys.argv[1:] if argv is None else argv))
    old_showwarning = warnings.showwarning
    try:
        with warnings.catch_warnings():  # restored on return: main() may be called many times (tests, API)
            warnings.simplefilter("default")
            # Deprecation notices of the libraries underneath (torch, gpytorch) are not the user's business.
            warnings.filterwarnings("ignore", category=DeprecationWarning)
            warnings.filterwarnings("default", category=DeprecationWarning, module=r"dkl2prism")
            _route_warnings(rep)
            with _sigterm_as_interrupt():
                rc = _main_guarded(args, rep, log)
    finally:
        warnings.showwarning = old_showwarning
        rep.close()
        _close_log(log)
        if log_stream is not None:
            log_stream.close()
    if rc in (EXIT_INTERRUPTED, EXIT_TERMINATED) and argv is None:
        # Run as the program: leave now. CPython 3.11 remembers a KeyboardInterrupt that passed through
        # C-level evaluation (torch) even when we caught it, and would then end the process by SIGINT
        # (status -2) instead of 130. Everything worth keeping is flushed and atomically written already.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    return rc


def _main_guarded(args: argparse.Namespace, rep: Reporter, log: logging.Logger) -> int:
    try:
        return _dispatch(args, rep)
    except Dkl2PrismError as e:
        print(f"error: {e}", file=sys.stderr)
        log.error("bad input: %s", e)
        return e.exit_code
    except KeyboardInterrupt as e:
        how = "terminated" if isinstance(e, Terminated) else "interrupted"
        msg = f"{how}: finished stages are kept; run the same command again to resume"
        print(msg, file=sys.stderr)
        log.error(msg)
        return EXIT_TERMINATED if isinstance(e, Terminated) else EXIT_INTERRUPTED
    except Exception as e:  # noqa: BLE001 - the one place that catches bugs
        tb = traceback.format_exc()
        log.error("internal error\n%s", tb)
        where = _crash_log(tb, args)
        print(f"internal error ({type(e).__name__}: {e}). This is a bug in dkl2prism; please report it "
              f"with the traceback in {where}", file=sys.stderr)
        return EXIT_INTERNAL


def _dispatch(args: argparse.Namespace, rep: Reporter) -> int:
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
        args.out = str(out)  # where an internal error's traceback goes (crash.log in the run directory)
        _preflight(task)
        run = run_task(task, out, rep, plots=not args.no_plots)
        _emit(rep, print_summary_table(run.summary))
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
        _emit(rep, format_accuracy_table(results))
        if args.json:
            from dkl2prism.pipeline import write_json

            write_json(Path(args.json), results)
        return 0
    if args.command == "export":
        from dkl2prism.runner import export_run

        for f in export_run(Path(args.run_dir), args.format, Path(args.to) if args.to else None,
                            pad_choices=args.pad_choices):
            rep.info(f"wrote {f}")
        return 0
    if args.command == "check":
        from dkl2prism.runner import check_file

        _emit(rep, check_file(Path(args.file), args.formula, args.precision, Path(args.json) if args.json else None))
        return 0
    if args.command == "validate":
        from dkl2prism.validate import format_validation, validate_run

        for name, val in (("--cells", args.cells), ("--runs", args.runs), ("--horizon", args.horizon)):
            if val <= 0:
                raise Dkl2PrismError(f"{name} must be positive, got {val}")
        report = validate_run(Path(args.run_dir), cells=args.cells, runs=args.runs, horizon=args.horizon,
                              seed=args.seed, rep=rep)
        _emit(rep, format_validation(report))
        return 0
    raise Dkl2PrismError(f"unknown command {args.command}")


def _emit(rep: Reporter, text: str) -> None:
    """A command's result: on stdout (even with --quiet) and in the log."""
    print(text)
    logging.getLogger(SESSION_LOG).info(text)


def _preflight(task) -> None:  # noqa: ANN001
    """Read and check the task's data file before anything is written: bad data must leave no run directory."""
    if task.data.file is None:
        return
    from dkl2prism import pipeline as pl

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the run itself reads the data again and warns then
        pl.load_data(task)


SESSION_LOG = "dkl2prism.cli"  # the command line, and the errors and results the CLI prints itself


def _setup_log(stream: TextIO | None) -> logging.Logger:
    """The --log file gets every record of the package at debug level (whatever --quiet says) and the CLI's
    session lines, which go nowhere else: the CLI prints those itself (results on stdout, errors with their
    own wording), so they must not reach the terminal handler too (propagate off)."""
    log = logging.getLogger(SESSION_LOG)
    log.setLevel(logging.INFO)
    log.propagate = False
    _close_log(log)
    if stream is not None:
        h: logging.Handler = logging.StreamHandler(stream)
        h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        h.setLevel(logging.DEBUG)
        attach_handler(h)
    else:
        h = logging.NullHandler()  # else Python's last-resort handler would print the error records again
    log.addHandler(h)
    return log


def _close_log(log: logging.Logger) -> None:
    for h in list(log.handlers):
        detach_handler(h)
        log.removeHandler(h)
        h.close()


def _crash_log(tb: str, args: argparse.Namespace) -> str:
    """Keep the traceback: in the run directory when there is one, else in the --log file or the cwd."""
    places = []
    if getattr(args, "log", None):
        places.append(str(args.log))  # written by the logger already
    run_dir = getattr(args, "out", None) or getattr(args, "run_dir", None)
    if run_dir and Path(run_dir).is_dir():
        target: Path | None = Path(run_dir) / "crash.log"
    elif not places:
        target = Path("dkl2prism-crash.log")
    else:
        target = None
    if target is not None:
        try:
            atomic_write_text(target, tb)
            places.insert(0, str(target))
        except OSError:
            places.append(f"(could not write {target})")
    return " and ".join(places) if places else "(could not write a crash log)"


def _route_warnings(rep: Reporter) -> None:
    def show(message, category, filename, lineno, file=None, line=None):  # noqa: ANN001, ANN202
        rep.warn(str(message))

    warnings.showwarning = show


if __name__ == "__main__":
    raise SystemExit(main())
