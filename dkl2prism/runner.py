"""Driving a task end to end in a run directory, and reading a finished run back.

Run directory layout (all written atomically; ``manifest.json`` last; docs/systems-and-runs.md)::

    task.toml          the task                   environment.json  versions, machine, seed
    model/, model.key  the learned model          stages/           cached stage outputs (npz + json)
    imdp.drn, imdp.tra, imdp.sta, imdp.lab        the (last round's) IMDP
    controller.npz     partition, DFA, strategy, p̌, p̂ (what Controller needs)
    summary.json       figures of every round (summary.py)          *.png  plots

The driver: learn (learning/stage.py), the grid, then rounds (rounds.py): the initial round, and each
refinement round from the plan the previous round's refinement gives (refinement/). Every stage runs
through :func:`dkl2prism.stage.run_stage`, so a re-run recomputes only the stages whose inputs changed.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dkl2prism.config import Task, load_task
from dkl2prism.errors import DataError
from dkl2prism.report import Reporter
from dkl2prism.strategy import Controller, StrategyTables

RUN_FILES = ("summary.json", "controller.npz", "imdp.drn", "imdp.tra", "imdp.sta", "imdp.lab", "imdp.cells.csv")


@dataclass(frozen=True)
class Run:
    """A finished run: its directory, summary and strategy tables."""

    directory: Path
    summary: dict[str, Any]
    tables: StrategyTables

    def controller(self) -> Controller:
        return Controller(self.tables)

    def bounds(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(p̌, p̂) of the cells containing ``points`` (shape (N, n)), from the initial DFA state: two float64
        arrays of shape (N,)."""
        x = np.asarray(points, dtype=np.float64)
        if x.ndim != 2:
            raise DataError(f"bounds takes points of shape (N, {self.tables.partition.dim}), got {x.shape}; "
                            "for one point use bound(x)")
        cells = self.tables.partition.locate(x)
        s = self.tables.initial_dfa_state(cells)
        return self.tables.p_lo[cells, s], self.tables.p_hi[cells, s]

    def bound(self, x: np.ndarray) -> tuple[float, float]:
        """(p̌, p̂) of the cell containing the one point ``x`` (shape (n,)), from the initial DFA state."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 1:
            raise DataError(f"bound takes one point of shape ({self.tables.partition.dim},), got {x.shape}; "
                            "for many use bounds(points)")
        lo, hi = self.bounds(x[None, :])
        return float(lo[0]), float(hi[0])

    @functools.cached_property
    def task(self) -> Task:
        """The run's task, read from its task.toml once."""
        return load_task(self.directory / "task.toml")


def load_run(directory: str | Path) -> Run:
    from dkl2prism.io.rundir import RunDir, load_summary

    d = Path(directory)
    RunDir.open(d)  # raises RunDirError: not a run dir / incomplete / incompatible version
    summary = load_summary(d / "summary.json")
    return Run(d, summary, StrategyTables.load(d / "controller.npz"))


def run_task(task: Task, out: str | Path, rep: Reporter | None = None, plots: bool = True) -> Run:
    """Run the task in ``out`` (created or resumed) and return the finished run. The run holds the directory's
    lock from start to end: a second run, or an export into it, stops at once with RunDirError."""
    from dkl2prism.bounds.device import check_device
    from dkl2prism.compute import open_executor
    from dkl2prism.io.rundir import unlock_run_dir

    check_device(task.compute.device)  # "cuda" without a visible GPU: a ConfigError naming both, nothing written
    try:
        # the executor of [compute] lives for the whole run: a local cluster starts once and the model is
        # shipped to its workers once; opened before anything is written, so that an unreachable scheduler
        # stops the run at once, and closed at the end, also on error
        with open_executor(task.compute) as executor:
            return _run_in(task, Path(out), rep or Reporter(), plots, executor)
    finally:
        unlock_run_dir(Path(out))


def _run_in(task: Task, out: Path, rep: Reporter, plots: bool, executor: Any) -> Run:
    from dkl2prism.export.background import BackgroundExport
    from dkl2prism.io.atomic import atomic_write_text, write_json
    from dkl2prism.io.rundir import RunDir
    from dkl2prism.learning.stage import LearnStage
    from dkl2prism.partition import grid_partition
    from dkl2prism.stage import StageContext, run_stage
    from dkl2prism.summary import run_summary
    from dkl2prism.synthesis.stage import make_dfa
    from dkl2prism.tuning import keep_freed_memory_for_reuse

    t_start = time.perf_counter()
    keep_freed_memory_for_reuse()  # every stage allocates and frees large temporaries in loops (tuning.py)
    dfa = make_dfa(task)  # cheap, and fails early on a bad formula
    rd = RunDir.create(out, _task_text(task), {"task": task.name})
    rd.record_environment()
    if task.system.source:  # keep the system definition with the run, so that it can be validated later
        atomic_write_text(out / Path(task.system.source).name, Path(task.system.source).read_text())
    rep.info(f"dkl2prism: task '{task.name}' ({task.system.name}, {task.model.kind}, formula {task.formula}) → {out}")

    ctx = StageContext(rd, rep)
    learn = LearnStage()
    learn_key = learn.key(task)
    model = run_stage(learn, task, ctx, learn_key)
    learn_s = ctx.seconds.get("learn", 0.0)
    _calibration_warning(task, model, rep)

    partition = grid_partition(task.system.state_space, task.grid_step, task.regions)
    rep.info(f"  partition: {partition.n_cells} cells, grid {partition.grid_shape.tolist()}")
    export = BackgroundExport(out, rep)
    try:
        rounds = _all_rounds(task, ctx, model, learn_key, dfa, partition, export, executor)
    except BaseException:
        export.stop()  # an interrupted run must not go on writing files after we exit
        raise

    last = rounds[-1]
    with rep.stage("export", "writing IMDP (DRN, PRISM), strategy and summary"):
        try:
            if export.imdp is not last.imdp:  # refinement stopped early: nothing was started for this round
                export.start(last.imdp, background=False)
            export.join()
        except BaseException:
            export.stop()
            raise
        last.tables.save(out / "controller.npz")
    summary = run_summary(task, model, [r.summary for r in rounds], learn_s, time.perf_counter() - t_start)
    if plots:
        with rep.stage("plots", "plots"):
            from dkl2prism.plots import plot_run

            summary["plots"] = plot_run(task, last.tables, out)
    write_json(out / "summary.json", summary)
    rd.write_manifest(list(RUN_FILES))
    return Run(out, summary, last.tables)


def _all_rounds(task: Task, ctx: Any, model: Any, learn_key: str, dfa: Any, partition: Any,
                export: Any, executor: Any = None) -> list[Any]:
    """The initial round, then each refinement round from the plan the previous round's refinement gives;
    the last round's IMDP files are written in the background while its synthesis runs."""
    from dkl2prism.refinement import ChildModel, refine_partition
    from dkl2prism.rounds import Round, RoundPlan, solve_round

    cfg = task.refine
    look_ahead = ChildModel(model, task.system.noise_var, task.abstraction.truncation) if cfg.look_ahead else None
    rounds: list[Round] = []
    plan = RoundPlan.initial(partition)
    for k in range(cfg.rounds + 1):
        if k > 0:
            with ctx.reporter.stage("refine", f"refinement {k}/{cfg.rounds}: choosing {cfg.count} cells"
                                    + (" (look-ahead)" if look_ahead else "")):
                plan = refine_partition(rounds[-1], cfg.count, threshold=task.synthesis.threshold,
                                        child_model=look_ahead)
            if plan.n_new == 0:
                ctx.reporter.info("  no undecided cell left to refine: stopping refinement early")
                break
        on_imdp = export.start if k == cfg.rounds else None
        rounds.append(solve_round(task, ctx, model, learn_key, dfa, plan, rounds[-1] if rounds else None, k, on_imdp,
                                  executor))
    return rounds


def _calibration_warning(task: Task, model: Any, rep: Reporter) -> None:
    ok = getattr(model, "calibrated_ok", True)
    if not ok:
        rep.warn("!" * 78)
        rep.warn(f"the learned model is NOT calibrated: held-out 2-sigma coverage below "
                 f"{task.model.coverage_required}. Its guarantees rest on over-confident uncertainty.")
        rep.warn(str(getattr(model, "calibration_summary", lambda: "")()).removeprefix("WARNING: "))
        rep.warn("!" * 78)


def _task_text(task: Task) -> str:
    """The run's task.toml: the task file as given when the task is the file's, else (a task built in Python,
    or a file's with CLI overrides such as --refine-rounds) ``task.to_toml()``, so that the run's task.toml
    is always the task that was run."""
    if task.source:
        text = Path(task.source).read_text()
        if load_task(task.source) == task:
            return text
    return task.to_toml()

