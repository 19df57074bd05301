"""Driving a task end to end in a run directory, and reading a finished run back.

Run directory layout (all written atomically; ``manifest.json`` last):
    task.toml          the task as given          environment.json  versions, machine, seed
    model/             the learned model          stages/           cached stage outputs (npz + json)
    imdp.drn, imdp.tra, imdp.sta, imdp.lab        the (last round's) IMDP
    controller.npz     partition, DFA, strategy, p̌, p̂ (what Controller needs)
    summary.json       figures of every round     *.png             plots
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dkl2prism import pipeline as pl
from dkl2prism.config import Task, load_task
from dkl2prism.errors import Dkl2PrismError, RunDirError
from dkl2prism.partition import Partition, grid_partition
from dkl2prism.report import Reporter
from dkl2prism.strategy import Controller, StrategyTables


@dataclass(frozen=True)
class Run:
    """A finished run: its directory, summary and strategy tables."""

    directory: Path
    summary: dict[str, Any]
    tables: StrategyTables

    def controller(self) -> Controller:
        return Controller(self.tables)

    def bounds(self, x: np.ndarray) -> tuple[float, float] | tuple[np.ndarray, np.ndarray]:
        """(p̌, p̂) of the cell containing x, from the initial DFA state (arrays for a batch of points)."""
        x = np.asarray(x, dtype=np.float64)
        single = x.ndim == 1
        cells = self.tables.partition.locate(x.reshape(1, -1) if single else x)
        s = self.tables.initial_dfa_state(cells)
        lo, hi = self.tables.p_lo[cells, s], self.tables.p_hi[cells, s]
        return (float(lo[0]), float(hi[0])) if single else (lo, hi)

    def task(self) -> Task:
        return load_task(self.directory / "task.toml")


def load_run(directory: str | Path) -> Run:
    from dkl2prism.io.rundir import RunDir, load_summary

    d = Path(directory)
    RunDir.open(d)  # raises RunDirError: not a run dir / incomplete / incompatible version
    summary = load_summary(d / "summary.json")
    return Run(d, summary, StrategyTables.load(d / "controller.npz"))


# ---------------------------------------------------------------------------------------------------


def _hash(*parts: Any) -> str:
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, np.ndarray):
            h.update(np.ascontiguousarray(p).tobytes())
            h.update(str(p.shape).encode())
        else:
            h.update(json.dumps(p, sort_keys=True, default=str).encode())
        h.update(b"|")
    return h.hexdigest()[:20]


@functools.cache
def _code_digest(*parts: str) -> str:
    """Digest of the package's source files under ``parts`` (files or folders of dkl2prism/).

    Part of each stage's key, next to its inputs: a run directory made by other code (an older version,
    say, with looser or unsound bounds) recomputes the stages that code computed instead of silently
    reusing results the current code would not give. Any edit of those files counts, comments included."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for part in parts:
        path = root / part
        for f in sorted(path.rglob("*.py")) if path.is_dir() else [path]:
            h.update(f.relative_to(root).as_posix().encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def run_task(task: Task, out: str | Path, rep: Reporter | None = None, plots: bool = True) -> Run:
    """Run the task in ``out`` (created or resumed) and return the finished run. The run holds the directory's
    lock from start to end: a second run, or an export into it, stops at once with RunDirError."""
    from dkl2prism.io.rundir import unlock_run_dir

    try:
        return _run_in(task, Path(out), rep, plots)
    finally:
        unlock_run_dir(Path(out))


def _run_in(task: Task, out: Path, rep: Reporter | None, plots: bool) -> Run:
    from dkl2prism.io.rundir import RunDir

    rep = rep or Reporter()
    t_start = time.perf_counter()
    from dkl2prism.tuning import keep_freed_memory_for_reuse

    keep_freed_memory_for_reuse()  # every stage allocates and frees large temporaries in loops (tuning.py)
    pl.check_task_runs(task)
    dfa = pl.make_dfa(task)  # cheap, and fails early on a bad formula
    rd = RunDir.create(out, Path(task.source).read_text() if task.source else "", {"task": task.name})
    rd.record_environment()
    if task.system.source:  # keep the system definition with the run, so that it can be validated later
        from dkl2prism.io.atomic import atomic_write_text

        atomic_write_text(out / Path(task.system.source).name, Path(task.system.source).read_text())
    rep.info(f"dkl2prism: task '{task.name}' ({task.system.name}, {task.model.kind}, formula {task.formula}) → {out}")

    # -- data + learning ------------------------------------------------------------------------
    learn_key = _learn_key(task)
    model_dir = out / "model"
    key_file = out / "model.key"  # which learn key the model in model/ was trained under
    model = None
    if ((model_dir / "manifest.json").is_file() and key_file.is_file() and key_file.read_text() == learn_key
            and rd.has_stage("learn", learn_key)):
        from dkl2prism.learning import load_model

        with rep.stage("learn", "learning", cached=True):
            model = load_model(model_dir)
    if model is None:
        with rep.stage("data", "data"):
            data = pl.load_data(task)
        rep.debug(f"{len(data.x)} samples ({data.source})")
        with rep.stage("learn", f"training {task.model.kind} ({len(task.system.action_names)} actions)"):
            model = pl.learn(task, data, rep)
        from dkl2prism.io.atomic import atomic_write_text

        if key_file.exists():
            key_file.unlink()  # model/ is about to change: never leave a key naming another model
        model.save(model_dir)
        atomic_write_text(key_file, learn_key)
        rd.save_stage("learn", learn_key, {}, {"train_s": getattr(model, "train_s", None)})
    _calibration_warning(task, model, rep)

    partition = grid_partition(task.system.state_space, task.grid_step, task.regions)
    rep.info(f"  partition: {partition.n_cells} cells, grid {partition.grid_shape.tolist()}")
    export = _Export(out, rep)
    try:
        rounds = _all_rounds(task, rd, rep, model, partition, dfa, learn_key, export)
        round0 = rounds[0]
    except BaseException:
        export.stop()  # an interrupted run must not go on writing files after we exit
        raise

    last = rounds[-1]
    # -- outputs --------------------------------------------------------------------------------
    with rep.stage("export", "writing IMDP (DRN, PRISM), strategy and summary"):
        try:
            if export.imdp is not last.imdp:  # refinement stopped early: nothing was started for this round
                export.start(last.imdp, background=False)
            export.join()
        except BaseException:
            export.stop()
            raise
        last.tables.save(out / "controller.npz")
    summary = pl.summary_header(task, model)
    summary.update({k: v for k, v in round0.summary.items()})
    summary["timings_s"] = dict(round0.summary["timings_s"])
    summary["timings_s"]["learn"] = round(rep.timings.get("learn", 0.0), 3)
    summary["timings_s"]["total"] = round(time.perf_counter() - t_start, 3)
    summary["refinements"] = [r.summary for r in rounds[1:]]
    summary["final"] = {k: last.summary[k] for k in ("cells", "states", "q_yes", "q_no", "q_maybe")}
    if plots:
        with rep.stage("plots", "plots"):
            from dkl2prism.plots import plot_run

            summary["plots"] = plot_run(task, last.tables, out)
    pl.write_json(out / "summary.json", summary)
    rd.write_manifest(["summary.json", "controller.npz", "imdp.drn", "imdp.tra", "imdp.sta", "imdp.lab",
                       "imdp.cells.csv"])
    return Run(out, summary, last.tables)


def _all_rounds(task: Task, rd: Any, rep: Reporter, model: Any, partition: Partition, dfa: Any, learn_key: str,
                export: Any) -> list[pl.Round]:
    """The initial abstraction and synthesis, then each refinement round."""
    round0 = _abstract_and_solve(task, rd, rep, model, partition, dfa, learn_key, index=0, parent=None,
                                 export=export if task.refine.rounds == 0 else None)
    rounds = [round0]
    if task.refine.rounds > 0:
        from dkl2prism.refine import ChildModel, refine_partition

        look_ahead = (ChildModel(model, task.system.noise_var, task.abstraction.truncation)
                      if task.refine.look_ahead else None)
        for k in range(1, task.refine.rounds + 1):
            prev = rounds[-1]
            with rep.stage("refine", f"refinement {k}/{task.refine.rounds}: choosing {task.refine.count} cells"
                           + (" (look-ahead)" if look_ahead else "")):
                plan = refine_partition(prev, task.refine.count, threshold=task.synthesis.threshold,
                                        child_model=look_ahead)
            if plan.n_new == 0:
                rep.info("  no undecided cell left to refine: stopping refinement early")
                break
            r = _abstract_and_solve(task, rd, rep, model, plan.partition, dfa, learn_key, index=k,
                                    parent=(prev, plan), export=export if k == task.refine.rounds else None)
            rounds.append(r)
    return rounds


_EXPORT_SIGNALS = {signal.SIGINT, signal.SIGTERM}  # blocked across the background export's fork (_Export.start)


class _Export:
    """Writes the IMDP files (DRN, PRISM) of the final round.

    Formatting ~10⁷ floats as text is Python-bound, and Storm's value iteration is single-threaded, so
    on a multi-core machine the files are written by a forked child process while Storm runs."""

    def __init__(self, out: Path, rep: Reporter) -> None:
        self.out, self.rep = out, rep
        self.imdp: Any = None
        self.proc: Any = None

    def _write(self) -> None:
        from dkl2prism.imdp.drn import write_drn_and_prism

        write_drn_and_prism(self.imdp, self.out / "imdp.drn", self.out / "imdp")

    def _write_in_child(self) -> None:
        # Ctrl-C or SIGTERM reach the whole process group: the child just ends (no traceback of its own);
        # the parent handles the signal, stops it and removes what it left (stop). The signals were blocked
        # across the fork (start): a Python handler inherited from the parent must never run here, or its
        # exception would unwind the forked child into the parent's code (multiprocessing's bootstrap
        # does not catch what is raised before the target runs).
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, _EXPORT_SIGNALS)
        self._write()

    def start(self, imdp: Any, background: bool = True) -> None:
        import multiprocessing as mp
        import os

        self.imdp = imdp
        if background and (os.cpu_count() or 1) > 1 and "fork" in mp.get_all_start_methods():
            self.proc = mp.get_context("fork").Process(target=self._write_in_child, name="dkl2prism-export")
            blocked = signal.pthread_sigmask(signal.SIG_BLOCK, _EXPORT_SIGNALS)  # deferred here, not lost
            try:
                self.proc.start()
            finally:
                signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        else:
            self._write()

    def stop(self) -> None:
        if self.proc is not None and self.proc.is_alive():
            self.proc.terminate()  # its atomic writes leave at most a temporary file, removed below
            self.proc.join(5)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join()
        self.proc = None
        from dkl2prism.io.atomic import TMP_PREFIX

        for tmp in self.out.glob(f"{TMP_PREFIX}*"):
            tmp.unlink(missing_ok=True)

    def join(self) -> None:
        if self.proc is None:
            return
        self.proc.join()
        if self.proc.exitcode != 0:  # the child's error is on stderr; write again here to raise it
            self.rep.warn("background export failed; writing the IMDP files again in the main process")
            self.proc = None
            self._write()


def _abstract_and_solve(task: Task, rd: Any, rep: Reporter, model: Any, partition: Partition, dfa: Any,
                        learn_key: str, index: int, parent: tuple[Any, Any] | None,
                        export: _Export | None = None) -> pl.Round:
    timings: dict[str, float] = {}
    tag = "" if index == 0 else f" (round {index})"
    part_key = _hash(learn_key, partition.lower, partition.upper, partition.label, list(partition.propositions))

    def timed(name: str, what: str, fn):  # noqa: ANN001, ANN202
        t0 = time.perf_counter()
        with rep.stage(name, what + tag):
            res = fn()
        timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0
        return res

    # relaxation + posterior bounds: computed for new cells only in a refinement round
    if parent is None:
        pieces = task.abstraction.relax_pieces(partition.dim)
        relax_key = _hash("relax", part_key, list(pieces), _code_digest("bounds/crown.py"))
        if all(ap.network is None for ap in model.actions):  # the plain GP: no network to relax
            relaxations = None
            timings["relaxation"] = 0.0
        elif rd.has_stage("relaxation", relax_key):
            with rep.stage("relaxation", "CROWN relaxation", cached=True):
                arrays, meta = rd.load_stage("relaxation", relax_key)
                relaxations = _relaxations_from_arrays(arrays, meta)
            timings["relaxation"] = 0.0
        else:
            relaxations = timed("relaxation", f"CROWN relaxation of {len(model.actions)} networks over "
                                              f"{partition.n_cells} cells",
                                lambda: pl.relax(model, partition, rep.progress("relaxation"), pieces))
            rd.save_stage("relaxation", relax_key, *_relaxations_to_arrays(relaxations))
        cb_key = _hash("posterior", relax_key, _code_digest("bounds", "learning/posterior.py"))
        if rd.has_stage("posterior", cb_key):
            with rep.stage("posterior_bounds", "posterior mean/variance bounds", cached=True):
                from dkl2prism.bounds import PosteriorBounds

                arrays, _ = rd.load_stage("posterior", cb_key)
                cb = PosteriorBounds.from_arrays(arrays)
            timings["posterior_bounds"] = 0.0
        else:
            cb = timed("posterior_bounds", "posterior mean/variance bounds", lambda: pl.bound_posteriors(
                model, partition, relaxations, rep.progress("posterior bounds")))
            rd.save_stage("posterior", cb_key, cb.to_arrays(), {})
    else:
        from dkl2prism.refine import bounds_for_refined

        prev, plan = parent
        relaxations, cb = timed("posterior_bounds", f"bounds for {plan.n_new} new cells",
                                lambda: bounds_for_refined(model, prev, plan,
                                                           task.abstraction.relax_pieces(partition.dim)))
        timings.setdefault("relaxation", 0.0)
    imdp_key = _hash("imdp", part_key, cb.mean_lo, cb.mean_hi, cb.var_lo, cb.var_hi,
                     dataclasses.asdict(task.abstraction), task.system.noise_var,
                     *(["rebuilt from the previous round"] if parent is not None else []),
                     _code_digest("abstraction", "bounds/transitions.py", "partition"))
    if rd.has_stage("imdp", imdp_key):
        with rep.stage("transitions", "transition intervals" + tag, cached=True):
            arrays, meta = rd.load_stage("imdp", imdp_key)
            imdp = _imdp_from_arrays(arrays, meta)
        timings["transitions"] = 0.0
    else:
        what = f"transition intervals ({len(model.actions)} actions × {partition.n_cells} cells)"
        if parent is None:
            imdp = timed("transitions", what, lambda: pl.abstract(task, partition, cb, rep))
        else:  # reuse the previous round's rows where nothing they depend on changed
            imdp = timed("transitions", what, lambda: pl.abstract_refined(task, partition, cb, parent[0],
                                                                         parent[1].parent, rep))
        rd.save_stage("imdp", imdp_key, *_imdp_to_arrays(imdp))
    rep.debug(f"IMDP: {imdp.n_states} states, {imdp.n_rows} rows, {imdp.n_transitions} transitions")
    if export is not None:
        export.start(imdp)
    synth_key = _hash("synthesis", imdp_key, task.formula, dataclasses.asdict(task.synthesis),
                      _code_digest("synthesis", "spec"))
    before = dict(rep.timings)
    if rd.has_stage("synthesis", synth_key):
        with rep.stage("synthesis", "product and Storm synthesis" + tag, cached=True):
            arrays, meta = rd.load_stage("synthesis", synth_key)
        tables = pl.strategy_tables(task, partition, dfa, arrays["strategy"], arrays["p_lo"], arrays["p_hi"])
        n_product = int(meta["product_states"])
        record = meta.get("synthesis")
        if record is not None:
            pl.report_synthesis(record, rep)
    else:
        tables, n_product, record = pl.synthesize_round(task, partition, imdp, dfa, rep)
        rd.save_stage("synthesis", synth_key, {"strategy": tables.strategy, "p_lo": tables.p_lo,
                                               "p_hi": tables.p_hi}, {"product_states": n_product,
                                                                      "synthesis": record})
    timings["product"] = rep.timings.get("product", 0.0) - before.get("product", 0.0)
    timings["synthesis"] = rep.timings.get("synthesis", 0.0) - before.get("synthesis", 0.0)
    summary = pl.round_summary(task, partition, imdp, tables, n_product, dfa, timings, record)
    rep.info(f"  round {index}: {summary['states']} states, Q^yes {100 * summary['q_yes']:.2f} %, "
             f"Q^no {100 * summary['q_no']:.2f} %, Q^? {100 * summary['q_maybe']:.2f} %")
    return pl.Round(index, partition, cb, relaxations, imdp, tables, summary)


RELAXATION_FIELDS = ("lower", "upper", "A_lo", "b_lo", "A_hi", "b_hi", "out_lo", "out_hi")


def _relaxations_to_arrays(relaxations: tuple[Any, ...] | None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    if relaxations is None:
        return {}, {"n": 0}
    arrays = {f"{a}_{f}": getattr(r, f) for a, r in enumerate(relaxations) for f in RELAXATION_FIELDS}
    return arrays, {"n": len(relaxations)}


def _relaxations_from_arrays(arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> tuple[Any, ...] | None:
    from dkl2prism.bounds import LinearRelaxation

    if int(meta["n"]) == 0:
        return None
    return tuple(LinearRelaxation(**{f: arrays[f"{a}_{f}"] for f in RELAXATION_FIELDS}) for a in range(int(meta["n"])))


def _imdp_to_arrays(imdp: Any) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    arrays = {name: getattr(imdp, name) for name in ("row_group", "row_action", "row_ptr", "col", "lo", "hi")}
    for i, lab in enumerate(imdp.labels):
        arrays[f"label_{i}"] = lab
    if imdp.cell_lower is not None:
        arrays["cell_lower"], arrays["cell_upper"] = imdp.cell_lower, imdp.cell_upper
    meta = {"n_states": imdp.n_states, "action_names": list(imdp.action_names),
            "propositions": list(imdp.propositions), "n_cells": imdp.n_cells,
            "special_states": dict(imdp.special_states)}
    return arrays, meta


def _imdp_from_arrays(arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> Any:
    from dkl2prism.imdp import IMDP

    props = tuple(meta["propositions"])
    return IMDP(
        n_states=int(meta["n_states"]), action_names=tuple(meta["action_names"]), row_group=arrays["row_group"],
        row_action=arrays["row_action"], row_ptr=arrays["row_ptr"], col=arrays["col"], lo=arrays["lo"],
        hi=arrays["hi"], propositions=props, labels=tuple(arrays[f"label_{i}"] for i in range(len(props))),
        n_cells=int(meta["n_cells"]), special_states={k: int(v) for k, v in meta["special_states"].items()},
        cell_lower=arrays.get("cell_lower"), cell_upper=arrays.get("cell_upper"),
    )


def _calibration_warning(task: Task, model: Any, rep: Reporter) -> None:
    ok = getattr(model, "calibrated_ok", True)
    if not ok:
        rep.warn("!" * 78)
        rep.warn(f"the learned model is NOT calibrated: held-out 2-sigma coverage below "
                 f"{task.model.coverage_required}. Its guarantees rest on over-confident uncertainty.")
        rep.warn(str(getattr(model, "calibration_summary", lambda: "")()).removeprefix("WARNING: "))
        rep.warn("!" * 78)


def _learn_key(task: Task) -> str:
    """The learning stage's key: everything the learned model depends on. It hashes the *contents* of the
    system file and of a pretrained model directory, not their names: an edited models/sys2d.py (or a
    re-trained model at the same path) must not reuse the old model and its bounds."""
    raw = task.raw
    X = task.system.state_space
    return _hash("learn", task.system.name, raw.get("system"), X.lower, X.upper, task.system.noise_var,
                 list(task.system.action_names), raw.get("data", {}), dataclasses.asdict(task.model),
                 task.seed, _file_digest(task.data_path()), _code_digest("learning", "data", "systems"),
                 _file_digest(Path(task.system.source) if task.system.source else None),
                 _tree_digest(_pretrained_dir(task)))


def _pretrained_dir(task: Task) -> Path | None:
    """The pretrained model directory the task names (relative to the task file), or None."""
    if not task.model.pretrained:
        return None
    p = Path(task.model.pretrained)
    return p if p.is_absolute() or not task.source else Path(task.source).parent / p


def _tree_digest(root: Path | None) -> str | None:
    """SHA-256 over the relative names and contents of every file under ``root`` (sorted), or None."""
    if root is None or not root.is_dir():
        return None
    h = hashlib.sha256()
    for f in sorted(q for q in root.rglob("*") if q.is_file()):
        h.update(f.relative_to(root).as_posix().encode() + b"\0")
        h.update(hashlib.sha256(f.read_bytes()).digest())
    return h.hexdigest()


def _file_digest(path: Path | None) -> str | None:
    if path is None:
        return None
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def print_summary_table(summary: dict[str, Any]) -> str:
    rows = [("initial", summary)] + [(f"refinement {i + 1}", r) for i, r in enumerate(summary.get("refinements", []))]
    head = (f"{'round':<14}{'cells':>8}{'states':>8}{'product':>9}{'Q^yes %':>9}{'Q^no %':>9}{'Q^? %':>9}"
            f"{'(p̌≈0)':>8}{'gap max':>10}{'time s':>9}")
    lines = [f"task {summary.get('spec')}  model {summary.get('model')}  formula {summary.get('formula')}", head,
             "-" * len(head)]
    for name, r in rows:
        t = sum(v for k, v in r.get("timings_s", {}).items() if k not in ("total", "learn", "product_and_synthesis"))
        none = f"{100 * r['q_maybe_no_guarantee']:.2f}" if "q_maybe_no_guarantee" in r else "–"  # older runs
        syn = r.get("synthesis") or {}
        if not syn:
            gap = "–"  # older runs
        elif not syn.get("certified"):
            gap = "NOT CERT"
        else:
            gap = f"{syn['optimality_gap_max']:.1e}"
        lines.append(f"{name:<14}{r['cells']:>8}{r['states']:>8}{r['product_states']:>9}{100 * r['q_yes']:>9.2f}"
                     f"{100 * r['q_no']:>9.2f}{100 * r['q_maybe']:>9.2f}{none:>8}{gap:>10}{t:>9.1f}")
    tt = summary.get("timings_s", {})
    lines.append(f"learning {tt.get('learn', 0):.1f} s, total {tt.get('total', 0):.1f} s; (p̌≈0): the part of Q^? "
                 "where no action guarantees anything; gap max: the largest p* - p̌ over the cells, p* a certified "
                 "upper bound of what any strategy can guarantee")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------


def export_run(run_dir: Path, fmt: str, to: Path | None, pad_choices: bool = False) -> list[Path]:
    """Re-export a finished run's IMDP (from its DRN, which is complete) and, unless ``fmt`` is "imdp", its
    product, strategy and properties (:mod:`dkl2prism.export`): "drn" the DRN files, "prism" the PRISM
    files, "all" both. The product is checked before anything is written."""
    from dkl2prism.export import export_product, load_bundle
    from dkl2prism.imdp.drn import read_drn, write_drn
    from dkl2prism.imdp.prism import write_prism
    from dkl2prism.io.rundir import RunDir, run_dir_lock

    if fmt not in ("drn", "prism", "all", "imdp"):
        raise Dkl2PrismError(f"unknown export format {fmt!r}; choose drn, prism, all or imdp")
    RunDir.open(run_dir)
    src = run_dir / "imdp.drn"
    if not src.is_file():
        raise RunDirError(f"{run_dir} has no imdp.drn; re-run the task")
    dest = to or run_dir
    into_run = dest.resolve() == run_dir.resolve()
    # writing into the run directory: not while a run writes it
    with run_dir_lock(run_dir) if into_run else contextlib.nullcontext():
        imdp = read_drn(src)
        # the product is built and checked first: a missing or mismatching controller fails before any file
        # is written
        bundle = load_bundle(run_dir) if fmt != "imdp" else None
        dest.mkdir(parents=True, exist_ok=True)
        written = []
        if fmt in ("drn", "all", "imdp"):
            if not into_run:
                write_drn(imdp, dest / "imdp.drn")
            written.append(dest / "imdp.drn")
        if fmt in ("prism", "all", "imdp"):
            written += list(write_prism(imdp, dest / "imdp"))
        if bundle is not None:
            written += export_product(bundle, dest, drn=fmt in ("drn", "all"), prism=fmt in ("prism", "all"),
                                      pad_choices=pad_choices)
        return written


def check_file(path: Path, formula: str | None, precision: float, json_out: Path | None) -> str:
    """Robust LTLf query with Storm on someone else's IMDP file; on a product exported by ``dkl2prism export``
    (product.drn), the strategy's bounds re-certified against the strategy.csv beside it."""
    from dkl2prism.export.check import check_product, product_metadata
    from dkl2prism.synthesis import check_imdp

    if not path.is_file():
        raise Dkl2PrismError(f"{path} does not exist")
    meta = product_metadata(path) if path.suffix == ".drn" else None
    if meta is not None:
        return check_product(path, meta, formula, json_out)
    if formula is None:
        raise Dkl2PrismError(f"{path} is not a product exported by dkl2prism: give the formula with --formula")
    if path.suffix == ".drn":
        from dkl2prism.imdp.drn import read_drn

        imdp = read_drn(path)
    elif path.suffix in (".tra", ".lab", ".sta"):
        from dkl2prism.imdp.prism import read_prism

        imdp = read_prism(path.with_suffix(""))
    else:
        raise Dkl2PrismError(f"{path}: unknown IMDP file type '{path.suffix}'; give a .drn or .tra file")
    res = check_imdp(imdp, formula, precision=precision)
    lo, hi, star = np.asarray(res.cell_p_lo), np.asarray(res.cell_p_hi), np.asarray(res.cell_p_star)
    record = res.record()
    if record["certified"]:
        cert = (f"synthesis: {record['method']}; optimality gap p* - p_lo max {record['optimality_gap_max']:.2e}, "
                f"mean {record['optimality_gap_mean']:.2e}; {record['strategy_iterations']} strategy iteration(s), "
                f"Storm precision {record['storm_precision']:g}")
    else:
        cert = f"synthesis NOT certified: {record['method']}"
    lines = [f"{path}: {imdp.n_states} states, {imdp.n_rows} choices, {imdp.n_transitions} transitions",
             f"formula {formula}: over the {len(lo)} non-special states p_lo in [{np.nanmin(lo):.6f}, "
             f"{np.nanmax(lo):.6f}], p_hi in [{np.nanmin(hi):.6f}, {np.nanmax(hi):.6f}]", cert]
    if imdp.n_states <= 20:
        for s in range(len(lo)):
            lines.append(f"  state {s}: [{lo[s]:.6f}, {hi[s]:.6f}], p* {star[s]:.6f}")
    if json_out is not None:
        pl.write_json(json_out, {"p_lo": lo, "p_hi": hi, "p_star": star, "action": np.asarray(res.cell_action),
                                 "synthesis": record})
    return "\n".join(lines)
