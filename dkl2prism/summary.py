"""summary.json: the figures of every round of a run, and the table the CLI prints from it.

Schema (``schema_version`` 2)::

    schema_version, version           this layout; the dkl2prism version that wrote it
    task, task_file                   the task's name; its file relative to the run ("task.toml")
    formula, system, model, network, seed, threshold
    calibration                       numbers: calibrated, ok, coverage_required, n_holdout and the held-out
                                      2σ coverage (calibrated and raw) and mean squared z per (action, dim)
    rounds                            one record per round, the initial round first (ROUND_FIELDS)
    final                             cells, states, q_yes, q_no, q_maybe of the last round, and its index
    timings_s                         learn, total (each round has its own)
    plots                             the plot files written (when plots are on)

A round record holds ``index``, the partition's ``cells``, ``states`` (cells, with each terminal region
merged into one state), ``imdp_states``, ``actions``, ``transitions``, ``product_states``, the shares of
X's volume ``q_yes`` (p̌ ≥ threshold), ``q_no`` (p̂ < threshold), ``q_maybe`` and
``q_maybe_no_guarantee`` (the part of Q^? where p̌ ≤ the precision), the ``synthesis`` record
(synthesis/storm.py: SynthesisResult.record) and ``timings_s`` per stage.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dkl2prism import __version__
from dkl2prism.config import Task
from dkl2prism.imdp import IMDP
from dkl2prism.partition import Partition
from dkl2prism.strategy import StrategyTables

SCHEMA_VERSION = 2
FINAL_FIELDS = ("cells", "states", "q_yes", "q_no", "q_maybe")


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
                  dfa: Any, timings: dict[str, float], synthesis: dict[str, Any] | None = None,
                  index: int = 0) -> dict[str, Any]:
    """The record of one round (module docstring)."""
    terminal = terminal_propositions(dfa)
    term_idx = [partition.propositions.index(p) for p in terminal if p in partition.propositions]
    in_terminal = np.isin(partition.label, term_idx)
    merged = int((~in_terminal).sum()) + len({int(v) for v in partition.label[in_terminal]})
    s: dict[str, Any] = {
        "index": index,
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


def run_summary(task: Task, model: Any, rounds: list[dict[str, Any]], learn_s: float, total_s: float) -> dict[str, Any]:
    """summary.json of a run from its round records (module docstring)."""
    last = rounds[-1]
    return {
        "schema_version": SCHEMA_VERSION,
        "version": __version__,
        "task": task.name,
        "task_file": "task.toml",
        "formula": task.formula,
        "system": task.system.name,
        "model": task.model.kind,
        "network": network_record(task, model),
        "seed": task.seed,
        "threshold": task.synthesis.threshold,
        "calibration": calibration_record(model),
        "rounds": rounds,
        "final": {"round": last["index"], **{k: last[k] for k in FINAL_FIELDS}},
        "timings_s": {"learn": round(learn_s, 3), "total": round(total_s, 3)},
    }


def calibration_record(model: Any) -> dict[str, Any] | None:
    """The model's held-out calibration as numbers (None for a model without a calibration record)."""
    cal = getattr(model, "calibration", None)
    if cal is None:
        return None
    def table(a: np.ndarray | None) -> list[list[float]] | None:  # noqa: E306
        return None if a is None else np.asarray(a, dtype=float).tolist()
    return {
        "calibrated": bool(cal.calibrated),
        "ok": bool(getattr(model, "calibrated_ok", True)),
        "coverage_required": float(cal.coverage_required),
        "n_holdout": np.asarray(cal.n_holdout).tolist(),
        "holdout_coverage_min": float(np.min(cal.holdout_coverage)),
        "holdout_coverage": table(cal.holdout_coverage),
        "holdout_coverage_raw": table(cal.holdout_coverage_raw),
        "holdout_msr": table(cal.holdout_msr),
    }


def network_record(task: Task, model: Any) -> dict[str, Any] | None:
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


STAGE_TIMINGS = ("relaxation", "posterior_bounds", "transitions", "product", "synthesis")


def summary_table(summary: dict[str, Any]) -> str:
    """The table the CLI prints at the end of a run: one line per round."""
    rounds = summary["rounds"]
    head = (f"{'round':<14}{'cells':>8}{'states':>8}{'product':>9}{'Q^yes %':>9}{'Q^no %':>9}{'Q^? %':>9}"
            f"{'(p̌≈0)':>8}{'gap max':>10}{'time s':>9}")
    lines = [f"task {summary.get('task')}  model {summary.get('model')}  formula {summary.get('formula')}", head,
             "-" * len(head)]
    for r in rounds:
        name = "initial" if r["index"] == 0 else f"refinement {r['index']}"
        t = sum(v for k, v in r.get("timings_s", {}).items() if k in STAGE_TIMINGS)
        syn = r.get("synthesis") or {}
        gap = f"{syn['optimality_gap_max']:.1e}" if syn.get("certified") else "NOT CERT"
        lines.append(f"{name:<14}{r['cells']:>8}{r['states']:>8}{r['product_states']:>9}{100 * r['q_yes']:>9.2f}"
                     f"{100 * r['q_no']:>9.2f}{100 * r['q_maybe']:>9.2f}{100 * r['q_maybe_no_guarantee']:>8.2f}"
                     f"{gap:>10}{t:>9.1f}")
    tt = summary.get("timings_s", {})
    lines.append(f"learning {tt.get('learn', 0):.1f} s, total {tt.get('total', 0):.1f} s; (p̌≈0): the part of Q^? "
                 "where no action guarantees anything; gap max: the largest p* - p̌ over the cells, p* a certified "
                 "upper bound of what any strategy can guarantee")
    return "\n".join(lines)
