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
from typing import TYPE_CHECKING, TextIO

from dkl2prism.errors import Dkl2PrismError
from dkl2prism.io.atomic import atomic_write_text
from dkl2prism.report import Reporter, attach_handler, detach_handler

if TYPE_CHECKING:
    from dkl2prism.config import Task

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


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows each option's default, except where there is none to show (flags, and options whose absence
    means "as the task file says")."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


def _global_options(parser: argparse.ArgumentParser, default: object) -> None:
    """--quiet/--verbose/--log, on the main parser (default None) and again on every command (default
    SUPPRESS, so that what was given before the command is kept unless given again after it)."""
    group = parser.add_argument_group("global options (before or after the command)")
    loudness = group.add_mutually_exclusive_group()
    loudness.add_argument("--quiet", action="store_true", default=default,
                          help="print only warnings, errors and the final table")
    loudness.add_argument("--verbose", action="store_true", default=default, help="print details of every stage")
    group.add_argument("--log", metavar="FILE", default=default,
                       help="also write a log (with tracebacks of internal errors) to FILE")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dkl2prism",
        description=(
            "Turn data from an unknown stochastic system into a controller with formal guarantees: learn the "
            "dynamics with deep kernel learning, abstract to an interval MDP with sound bounds, synthesise a "
            "robust strategy for an LTLf task with Storm, refine, and validate by simulation."
        ),
        epilog="Example: dkl2prism run specs/sys2d_phi2.toml --out runs/sys2d",
        formatter_class=_HelpFormatter,
    )
    from dkl2prism import __version__

    p.add_argument("--version", action="version", version=f"dkl2prism {__version__}")
    _global_options(p, None)
    p.set_defaults(quiet=False, verbose=False, log=None)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser("run", formatter_class=_HelpFormatter,
                       help="run a task end to end (learn, abstract, synthesise, refine, summarise)",
                       description="Run a task file end to end. Finished stages are cached in the output "
                                   "directory; re-running resumes from the last finished stage.")
    r.add_argument("spec", help="task file (TOML), e.g. specs/sys2d_phi2.toml")
    overrides = r.add_argument_group(
        "task overrides", "each replaces the task file's key of the same name (default: the task file's value) "
                          "and is checked as that key is")
    overrides.add_argument("--model-kind", "--model", dest="model_kind", metavar="KIND",
                           help="model.kind: gp, nngp, nngp-l, f-dkl, f-dkl-l, s-dkl, s-dkl-l")
    overrides.add_argument("--refine-rounds", "--refinements", dest="refine_rounds", type=int, metavar="N",
                           help="refine.rounds: refinement rounds")
    overrides.add_argument("--refine-count", type=int, metavar="K", help="refine.count: cells split per round")
    compute = r.add_argument_group("compute (where the bounding stages run; the same numbers either way)")
    compute.add_argument("--dask", metavar="ADDRESS",
                         help="compute.scheduler: 'local' (a Dask LocalCluster here) or a Dask scheduler's address")
    compute.add_argument("--workers", type=int, metavar="N", help="compute.workers: processes of a local cluster "
                         "(alone: a local cluster of N)")
    compute.add_argument("--device", metavar="DEVICE", help="compute.device: cpu or cuda (CROWN and kernel bounds)")
    output = r.add_argument_group("output")
    output.add_argument("--out", metavar="DIR", help="run directory (default: runs/<task name>)")
    output.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    output.add_argument("--explain", action="store_true",
                        help="afterwards, decompose Q^? by cause (as 'dkl2prism explain' does)")

    x = sub.add_parser("explain", formatter_class=_HelpFormatter,
                       help="why cells are undecided: a finished run's Q^? decomposed by cause",
                       description="For the last round of a finished run, test every undecided cell for: no action "
                                   "guarantees anything, successors may leave X, successors straddle a region "
                                   "boundary, nature's freedom (the same strategy on the learned model's point chain "
                                   "reaches the threshold: an estimate, not a bound), a mean box wider than the cell, "
                                   "posterior variance above the noise. Prints the table; writes explain.json (and "
                                   "explain.png) into the run directory.")
    x.add_argument("run_dir", help="a run directory written by 'dkl2prism run'")
    output = x.add_argument_group("output")
    output.add_argument("--json", metavar="FILE", help="also write the result as JSON to FILE")
    output.add_argument("--no-plots", action="store_true", help="skip explain.png")

    a = sub.add_parser("accuracy", formatter_class=_HelpFormatter,
                       help="learning accuracy and calibration (the paper's Table II)",
                       description="Train models on the task's data and report max err_mu, max err_sigma, "
                                   "2-sigma coverage and z quantiles over test points, raw and calibrated.")
    a.add_argument("spec", help="task file (TOML)")
    models = a.add_argument_group("models")
    models.add_argument("--models", default="all", metavar="KINDS", help="comma-separated model kinds, or 'all'")
    models.add_argument("--n-test", type=int, default=100_000, metavar="N", help="test points")
    output = a.add_argument_group("output")
    output.add_argument("--json", metavar="FILE", help="write the results as JSON to FILE")

    e = sub.add_parser("export", formatter_class=_HelpFormatter,
                       help="write a run's IMDP, product, strategy and properties for Storm and PRISM",
                       description="Export a finished run (its last refinement round) for Storm and PRISM: the "
                                   "IMDP (imdp.*), the product IMDP x DFA (product.*), the interval DTMC the "
                                   "strategy induces on it (induced.*), the strategy with its certified bounds "
                                   "(strategy.csv; strategy.sched in Storm's scheduler format) and PRISM properties "
                                   "(product.props, induced.props): Pmin=? [F \"accept\"] on induced.* gives p_lo, "
                                   "1 - Pmin=? [F \"fail\"] gives p_hi.")
    e.add_argument("run_dir", help="a run directory written by 'dkl2prism run'")
    output = e.add_argument_group("output")
    output.add_argument("--format", choices=["drn", "prism", "all", "imdp"], default="all",
                        help="drn: the Storm DRN files (.drn) and the strategy; prism: the PRISM files (.tra/.lab/"
                             ".sta, .props) and the strategy; all: both; imdp: the IMDP alone, in both formats")
    output.add_argument("--to", metavar="DIR", help="output directory (default: the run directory)")
    output.add_argument("--pad-choices", action="store_true",
                        help="give every state of product.* as many choices as the state with the most (copies "
                             "of its last choice; values unchanged), for readers that need it, e.g. IntervalMDP.jl")

    c = sub.add_parser("check", formatter_class=_HelpFormatter,
                       help="run the robust LTLf query with Storm on an existing IMDP file",
                       description="Read an IMDP (DRN with double-interval values, or a PRISM .tra with .lab and .sta "
                                   "beside it) whose state labels carry the formula's propositions; report the "
                                   "certified robust lower/upper satisfaction probabilities and the optimality gap. "
                                   "Given a product.drn written by 'dkl2prism export' (no --formula needed), "
                                   "check that p_lo and p_hi of the strategy.csv beside it are sound bounds for it "
                                   "(certificate check) and report how close they are to the strategy's values.")
    c.add_argument("file", help="IMDP file: .drn, or .tra (with .lab and .sta beside it); or an exported product.drn")
    synthesis = c.add_argument_group("synthesis")
    synthesis.add_argument("--formula", help="LTLf formula over the file's state labels, e.g. 'G(!b) & F(a)' "
                                             "(required unless the file is an exported product)")
    synthesis.add_argument("--precision", type=float, default=1e-6,
                           help="below this a state counts as having no guarantee; the bounds are certified")
    output = c.add_argument_group("output")
    output.add_argument("--json", metavar="FILE", help="write per-state results as JSON")

    v = sub.add_parser("validate", formatter_class=_HelpFormatter,
                       help="simulate the true system under the controller and compare with [p_lo, p_hi]",
                       description="Needs a simulator (a benchmark system): samples cells stratified over "
                                   "Q^yes/Q^no/Q^?, runs the controller from uniform initial states and tests the "
                                   "empirical success rate against the guaranteed bounds (Wilson interval).")
    v.add_argument("run_dir", help="a run directory written by 'dkl2prism run'")
    simulation = v.add_argument_group("simulation")
    simulation.add_argument("--cells", type=int, default=60, help="cells to sample")
    simulation.add_argument("--runs", type=int, default=200, help="runs per cell")
    simulation.add_argument("--horizon", type=int, default=200, help="maximum steps per run")
    simulation.add_argument("--seed", type=int, default=0, help="seed of the sampled cells, initial states and noise")

    for command in (r, a, e, c, v):
        _global_options(command, argparse.SUPPRESS)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)  # usage errors: argparse prints them and exits with 2
    if args.quiet and args.verbose:  # one before the command and one after it: argparse sees two parsers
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
        from dkl2prism.runner import run_task
        from dkl2prism.summary import summary_table

        task = _with_overrides(load_task(args.spec), args)
        out = Path(args.out) if args.out else Path("runs") / task.name
        args.out = str(out)  # where an internal error's traceback goes (crash.log in the run directory)
        _preflight(task)
        run = run_task(task, out, rep, plots=not args.no_plots)
        _emit(rep, summary_table(run.summary))
        if args.explain:
            _explain(out, rep, None, plots=not args.no_plots)
        return 0
    if args.command == "explain":
        _explain(Path(args.run_dir), rep, Path(args.json) if args.json else None, plots=not args.no_plots)
        return 0
    if args.command == "accuracy":
        from dkl2prism.config import MODEL_KINDS, load_task
        from dkl2prism.learning import format_accuracy_table, run_accuracy

        task = load_task(args.spec)
        kinds = list(MODEL_KINDS) if args.models == "all" else [k.strip() for k in args.models.split(",") if k.strip()]
        for k in kinds:  # each kind checked by the constructors before any model is trained
            with _blaming("--models"):
                task.with_model_kind(k)
        if args.n_test <= 0:
            raise Dkl2PrismError("--n-test must be positive")
        if task.data.file is not None:
            raise Dkl2PrismError(
                "accuracy needs a simulator (the true f) to measure errors; this task uses a data file"
            )
        results = run_accuracy(task, kinds, n_test=args.n_test, seed=task.seed)
        _emit(rep, format_accuracy_table(results))
        if args.json:
            from dkl2prism.io.atomic import write_json

            write_json(Path(args.json), results)
        return 0
    if args.command == "export":
        from dkl2prism.export.run import export_run

        for f in export_run(Path(args.run_dir), args.format, Path(args.to) if args.to else None,
                            pad_choices=args.pad_choices):
            rep.info(f"wrote {f}")
        return 0
    if args.command == "check":
        from dkl2prism.export.check import check_file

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


def _explain(run_dir: Path, rep: Reporter, json_path: Path | None, plots: bool) -> None:
    """`dkl2prism explain`: the decomposition of the run's Q^?, printed and written beside the run (under its lock)."""
    from dkl2prism.explain import explain_run, render
    from dkl2prism.io.atomic import write_json
    from dkl2prism.io.rundir import run_dir_lock
    from dkl2prism.runner import load_run

    run = load_run(run_dir)  # a directory that is no finished run: its error before anything is printed or locked
    with run_dir_lock(run_dir), rep.stage("explain", "decomposing Q^? by cause"):
        x = explain_run(run_dir, rep.progress("explain"), run)
        record = x.to_json()
        write_json(run_dir / "explain.json", record)
        if json_path is not None:
            write_json(json_path, record)
        if plots:
            from dkl2prism.plots import plot_causes

            plot_causes(run.task, run.tables, x, run_dir)
    _emit(rep, render(x))


def _with_overrides(task: Task, args: argparse.Namespace) -> Task:
    """The task with the values given by `run`'s task overrides (checked by the task's constructors)."""
    if args.model_kind is not None:
        with _blaming("--model-kind"):
            task = task.with_model_kind(args.model_kind)
    if args.refine_rounds is not None:
        with _blaming("--refine-rounds"):
            task = task.with_refinement(args.refine_rounds, None)
    if args.refine_count is not None:
        with _blaming("--refine-count"):
            task = task.with_refinement(None, args.refine_count)
    if args.dask is not None:
        with _blaming("--dask"):
            task = task.with_compute(scheduler=args.dask)
    if args.workers is not None:
        with _blaming("--workers"):
            task = task.with_compute(workers=args.workers)
    if args.device is not None:
        with _blaming("--device"):
            task = task.with_compute(device=args.device)
    return task


@contextmanager
def _blaming(flag: str) -> Iterator[None]:
    """A ConfigError raised inside (a constructor's message about the value) also names the flag that gave it."""
    from dkl2prism.errors import ConfigError

    try:
        yield
    except ConfigError as e:
        raise ConfigError(f"{flag}: {e}") from None


def _emit(rep: Reporter, text: str) -> None:
    """A command's result: on stdout (even with --quiet) and in the log."""
    print(text)
    logging.getLogger(SESSION_LOG).info(text)


def _preflight(task) -> None:  # noqa: ANN001
    """Read and check the task's data file before anything is written: bad data must leave no run directory."""
    if task.data.file is None:
        return
    from dkl2prism.learning.stage import load_data

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the run itself reads the data again and warns then
        load_data(task)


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
