"""The whole method of the paper, stage by stage: data → model → bounds → IMDP → DFA → product →
Storm → strategy → (refinement) → summary. Read top to bottom.

Each stage takes and returns artifacts (frozen dataclasses over arrays). Finished stages are cached in
the run directory, keyed by a hash of everything they depend on, so a re-run (after Ctrl-C, or with
one setting changed) recomputes only what changed.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dkl2prism import __version__
from dkl2prism.config import Task
from dkl2prism.data import Dataset, load_data_file, simulate, split_for_task
from dkl2prism.errors import ConfigError, ImdpError
from dkl2prism.imdp import IMDP
from dkl2prism.partition import Partition
from dkl2prism.report import Reporter
from dkl2prism.strategy import NO_ACTION, StrategyTables

SUMMARY_FIELDS = ("states", "actions", "transitions", "product_states", "q_yes", "q_no", "q_maybe")


# ---------------------------------------------------------------------------------------------------
# Artifacts of the abstraction stage


@dataclass(frozen=True)
class CellBounds:
    """Posterior mean/variance bounds of f(x, a) over every cell: arrays (n_actions, n_cells, n)."""

    mean_lo: np.ndarray
    mean_hi: np.ndarray
    var_lo: np.ndarray
    var_hi: np.ndarray

    def take(self, cells: np.ndarray) -> CellBounds:
        return CellBounds(*(getattr(self, f.name)[:, cells] for f in dataclasses.fields(self)))

    @staticmethod
    def concat(parts: list[CellBounds]) -> CellBounds:
        return CellBounds(
            *(np.concatenate([getattr(p, f.name) for p in parts], axis=1) for f in dataclasses.fields(CellBounds))
        )

    @staticmethod
    def of_actions(parts: list[Any]) -> CellBounds:
        """From one PosteriorBoxBounds (arrays (n_cells, n)) per action, in action order."""
        return CellBounds(*(np.stack([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(CellBounds)))


@dataclass(frozen=True)
class Round:
    """One abstraction + synthesis round (the initial one, then one per refinement)."""

    index: int
    partition: Partition
    cell_bounds: CellBounds
    relaxations: tuple[Any, ...] | None  # per action LinearRelaxation (None for the GP)
    imdp: IMDP
    tables: StrategyTables
    summary: dict[str, Any]


# ---------------------------------------------------------------------------------------------------


def load_data(task: Task) -> Dataset:
    path = task.data_path()
    if path is None:
        total = task.data.n_per_action + task.data.n_holdout
        return simulate(task.system, total, task.seed)
    data = load_data_file(path, task.system.dim)
    data.check_against(task.system, task.data.n_pred)
    return data


def learn(task: Task, data: Dataset, rep: Reporter) -> Any:
    """Train the task's model kind (or load the pretrained model the task names)."""
    from dkl2prism.learning import load_model, train_model

    if task.model.pretrained:
        p = Path(task.model.pretrained)
        p = p if p.is_absolute() else Path(task.source).parent / p
        rep.info(f"  loading pretrained model from {p}")
        return load_model(p)
    d_a, d_pred, d_hold = split_for_task(data, task.data.n_per_action, task.data.n_pred, task.data.n_holdout, task.seed)
    return train_model(task.model, task.system, d_a, d_pred, d_hold, task.seed, progress=rep.progress("learn"))


def relax(model: Any, partition: Partition, progress: Any = None,
          pieces: tuple[int, ...] | None = None) -> tuple[Any, ...] | None:
    """CROWN linear relaxation of each action's network over every cell (None for the plain GP).

    ``pieces`` (the task's abstraction.relax_split; None = one box per cell): the output box of each cell
    is also bounded on pieces[d] equal sub-boxes per dimension d and tightened to their hull
    (bounds/crown.py: relax_network_split); the linear bounds stay the whole cell's."""
    from dkl2prism.bounds.crown import relax_network_split

    if all(ap.network is None for ap in model.actions):
        return None
    split = (1,) * partition.dim if pieces is None else tuple(pieces)
    out = []
    for a, ap in enumerate(model.actions):
        out.append(relax_network_split(ap.network, partition.lower, partition.upper, split))
        if progress is not None:
            progress(f"{a + 1}/{len(model.actions)} actions", a + 1, len(model.actions))
    return tuple(out)


def bound_posteriors(model: Any, partition: Partition, relaxations: tuple[Any, ...] | None,
                     progress: Any = None) -> CellBounds:
    from dkl2prism.bounds.kernel import action_posterior_bounds

    parts = []
    for a, ap in enumerate(model.actions):
        r = None if relaxations is None else relaxations[a]
        parts.append(action_posterior_bounds(ap, partition.lower, partition.upper, relaxation=r))
        if progress is not None:
            progress(f"{a + 1}/{len(model.actions)} actions", a + 1, len(model.actions))
    return CellBounds.of_actions(parts)


def abstract(task: Task, partition: Partition, cb: CellBounds, rep: Reporter) -> IMDP:
    from dkl2prism.abstraction import build_imdp

    return build_imdp(
        partition, cb.mean_lo, cb.mean_hi, cb.var_lo, cb.var_hi, task.system.noise_var,
        task.system.action_names, truncation=task.abstraction.truncation, progress=rep.progress("transitions"),
    )


REUSE_MIN_SHARE = 0.5  # reuse a refined round's rows only when they hold half the old transitions or more


def abstract_refined(task: Task, partition: Partition, cb: CellBounds, prev: Round, parent: np.ndarray,
                     rep: Reporter) -> IMDP:
    """The IMDP of a refined partition from the previous round's: the rows of an unsplit cell whose box is
    unchanged and none of whose successors was split are the previous rows, renumbered (the same numbers a
    fresh build gives them, see abstraction.rebuild_after_split); every other row is recomputed. Where
    too little is reusable (below REUSE_MIN_SHARE of the transitions) every row is recomputed."""
    from dkl2prism.abstraction import assemble_imdp, rebuild_after_split, rows_of_imdp
    from dkl2prism.abstraction.builder import MAX_TRANSITIONS

    noise, truncation = task.system.noise_var, task.abstraction.truncation
    pb = prev.cell_bounds
    old = rows_of_imdp(prev.imdp, pb.mean_lo, pb.mean_hi, pb.var_lo, pb.var_hi, noise, truncation)
    block = rebuild_after_split(old, partition, parent, cb.mean_lo, cb.mean_hi, cb.var_lo, cb.var_hi, noise,
                                truncation, rep.progress("transitions"), min_reuse_share=REUSE_MIN_SHARE)
    del old
    if block.n_transitions > MAX_TRANSITIONS:
        raise ImdpError(
            f"the refined abstraction has {block.n_transitions:,} transitions, more than {MAX_TRANSITIONS:,} "
            "(about 16 GB for the product and Storm); refine fewer cells per round (--refine-count)"
        )
    return assemble_imdp(partition, block, task.system.action_names)


def make_dfa(task: Task) -> Any:
    from dkl2prism.spec import ltlf_to_dfa

    return ltlf_to_dfa(task.formula, tuple(task.regions))


def synthesize_round(
    task: Task, partition: Partition, imdp: IMDP, dfa: Any, rep: Reporter
) -> tuple[StrategyTables, int, dict[str, Any]]:
    """Product with the DFA, Storm's robust strategy (improved and certified), p̌ and p̂ per product state,
    and the synthesis record of summary.json (method, certified, optimality gap, ...)."""
    from dkl2prism.spec import build_product
    from dkl2prism.synthesis import synthesize

    cfg = task.synthesis
    with rep.stage("product", "product IMDP × DFA"):
        product = build_product(imdp, dfa)
    rep.debug(f"product: {product.n_states} states")
    what = ("Storm robust synthesis, improved and certified" if cfg.engine == "certified"
            else f"Storm robust synthesis (precision {cfg.precision:g}), certified evaluation")
    with rep.stage("synthesis", what):
        result = synthesize(product, precision=cfg.precision, progress=rep.progress("synthesis"),
                            no_guarantee_action=cfg.no_guarantee_action, engine=cfg.engine,
                            storm_precision=cfg.storm_precision if cfg.engine == "certified" else None)
    record = result.record()
    report_synthesis(record, rep)
    strategy, p_lo, p_hi = result.dense_tables(product, partition.n_cells, dfa.n_states)
    # Pairs whose DFA state has already decided the run are merged into the accept/reject sinks of
    # the product; their values are exact: 1 once accepted, 0 once rejected.
    acc = np.asarray(dfa.accepting, dtype=bool)
    rej = np.asarray(dfa.rejecting, dtype=bool)
    p_lo, p_hi = p_lo.copy(), p_hi.copy()
    p_lo[:, acc], p_hi[:, acc] = 1.0, 1.0
    p_lo[:, rej], p_hi[:, rej] = 0.0, 0.0
    strategy = np.where(np.isnan(p_lo), NO_ACTION, strategy).astype(np.int64)
    return strategy_tables(task, partition, dfa, strategy, p_lo, p_hi), int(product.n_states), record


def report_synthesis(record: dict[str, Any], rep: Reporter) -> None:
    """One line on what synthesis certified; a loud warning where it could not."""
    if record["certified"]:
        rep.info(f"  synthesis: certified; optimality gap p* - p_lo over the cells: max "
                 f"{record['optimality_gap_max']:.2e}, mean {record['optimality_gap_mean']:.2e}; "
                 f"{record['strategy_iterations']} strategy iteration(s) from Storm's strategy at precision "
                 f"{record['storm_precision']:g}")
    else:
        rep.warn("!" * 78)
        rep.warn(f"synthesis NOT certified: {record['method']}. p_lo and p_hi come from value iteration that "
                 "stopped early; they err on the safe side but have no error bound.")
        rep.warn("!" * 78)


def strategy_tables(task: Task, partition: Partition, dfa: Any, strategy: np.ndarray, p_lo: np.ndarray,
                    p_hi: np.ndarray) -> StrategyTables:
    """What the controller needs: the partition, the DFA and the per-(cell, DFA state) strategy and bounds."""
    return StrategyTables(
        partition=partition, action_names=task.system.action_names, dfa_delta=np.asarray(dfa.delta),
        dfa_initial=int(dfa.initial), dfa_accepting=np.asarray(dfa.accepting, dtype=bool),
        dfa_rejecting=np.asarray(dfa.rejecting, dtype=bool), cell_letter=cell_letters(partition, dfa),
        strategy=strategy, p_lo=p_lo, p_hi=p_hi,
    )


def cell_letters(partition: Partition, dfa: Any) -> np.ndarray:
    """Letter (bitmask over the DFA's propositions) of each cell; regions the formula ignores read as ∅."""
    bit = np.zeros(len(partition.propositions) + 1, dtype=np.int64)  # index label+1; label -1 → 0
    for i, p in enumerate(partition.propositions):
        if p in dfa.propositions:
            bit[i + 1] = 1 << dfa.propositions.index(p)
    return bit[partition.label + 1]


def terminal_propositions(dfa: Any) -> list[str]:
    """Propositions whose region ends every run (entering it decides the DFA from every live state)."""
    live = ~(np.asarray(dfa.accepting) | np.asarray(dfa.rejecting))
    out = []
    for i, p in enumerate(dfa.propositions):
        nxt = np.asarray(dfa.delta)[live, 1 << i]
        if live.any() and np.all(~live[nxt]):
            out.append(p)
    return out


def classify(task: Task, tables: StrategyTables) -> dict[str, float]:
    """Q^yes / Q^no / Q^? as shares of the volume of X, and the part of Q^? where the strategy guarantees
    nothing (p̌ ≤ the solver's precision): there the action only moves p̂ (BENCHMARKS.md, "Where no action
    guarantees anything")."""
    p_lo, p_hi = tables.cell_bounds()
    vol = tables.partition.volumes
    total = task.system.state_space.volume
    thr = task.synthesis.threshold
    yes = p_lo >= thr
    no = (p_hi < thr) & ~yes
    maybe = ~yes & ~no
    return {
        "q_yes": float(vol[yes].sum() / total),
        "q_no": float(vol[no].sum() / total),
        "q_maybe": float(vol[maybe].sum() / total),
        "q_maybe_no_guarantee": float(vol[maybe & (p_lo <= task.synthesis.precision)].sum() / total),
    }


def round_summary(task: Task, partition: Partition, imdp: IMDP, tables: StrategyTables, product_states: int,
                  dfa: Any, timings: dict[str, float], synthesis: dict[str, Any] | None = None) -> dict[str, Any]:
    terminal = terminal_propositions(dfa)
    term_idx = [partition.propositions.index(p) for p in terminal if p in partition.propositions]
    in_terminal = np.isin(partition.label, term_idx)
    merged = int((~in_terminal).sum()) + len({int(v) for v in partition.label[in_terminal]})
    s: dict[str, Any] = {
        "cells": partition.n_cells,
        "states": merged,
        "imdp_states": imdp.n_states,
        "actions": len(task.system.action_names),
        "transitions": imdp.n_transitions,
        "product_states": product_states,
    }
    s.update(classify(task, tables))
    if synthesis is not None:
        s["synthesis"] = dict(synthesis)
    s["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
    return s


def summary_header(task: Task, model: Any) -> dict[str, Any]:
    return {
        "version": __version__,
        "spec": task.name,
        "spec_file": task.source,
        "formula": task.formula,
        "system": task.system.name,
        "model": task.model.kind,
        "network": _network_record(task, model),
        "seed": task.seed,
        "threshold": task.synthesis.threshold,
        "calibration": getattr(model, "calibration_summary", lambda: {})(),
    }


def _network_record(task: Task, model: Any) -> dict[str, Any] | None:
    """Layer sizes of the (first action's) network as stored, and how it was built (None for a plain GP).
    A pretrained model's build settings are not known from the task, so only its sizes are recorded."""
    from dkl2prism.learning.networks import layer_sizes

    nets = [ap.network for ap in getattr(model, "actions", ()) if ap.network is not None]
    if not nets:
        return None
    rec: dict[str, Any] = {"sizes": layer_sizes(nets[0])}
    if not task.model.pretrained:
        rec.update(layout=task.model.networks, linear_part=task.model.linear_part, hidden=list(task.model.hidden))
    return rec


def write_json(path: Path, obj: Any) -> None:
    from dkl2prism.io.atomic import atomic_write_text

    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def check_task_runs(task: Task) -> None:
    if task.data.file is None and not task.system.has_simulator:
        raise ConfigError(f"task '{task.name}' has neither a simulator nor a data file")


def now() -> float:
    return time.perf_counter()
