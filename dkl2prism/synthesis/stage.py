"""The synthesis stage: a round's IMDP and the task's DFA → the product, Storm's robust strategy
(improved and certified, synthesis/certified.py), and per (cell, DFA state) the strategy and its bounds
[p̌, p̂]: a :class:`RoundStrategy`.

Pairs whose DFA state has already decided the run are merged into the product's accept/reject sinks;
their values are exact (1 once accepted, 0 once rejected) and their action is ``NO_ACTION`` (the
controller reads them off the DFA).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from dkl2prism.config import Task
from dkl2prism.imdp import IMDP
from dkl2prism.partition import Partition
from dkl2prism.report import ProgressCallback, Reporter
from dkl2prism.stage import ArrayStage, code_digest, stage_key
from dkl2prism.strategy import NO_ACTION, StrategyTables


@dataclass(frozen=True)
class RoundStrategy:
    """The strategy and its bounds per (cell, DFA state), the product's size and the synthesis record of
    summary.json (method, certified, optimality gap, ...); ``product_s`` the product's build time."""

    strategy: np.ndarray  # (n_cells, n_dfa_states) int64, NO_ACTION where none is needed or possible
    p_lo: np.ndarray  # (n_cells, n_dfa_states) float64
    p_hi: np.ndarray
    product_states: int
    record: dict[str, Any]
    product_s: float = 0.0

    def to_arrays(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        return ({"strategy": self.strategy, "p_lo": self.p_lo, "p_hi": self.p_hi},
                {"product_states": self.product_states, "synthesis": self.record})

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> RoundStrategy:
        return cls(arrays["strategy"], arrays["p_lo"], arrays["p_hi"], int(meta["product_states"]), meta["synthesis"])


def make_dfa(task: Task) -> Any:
    """The task formula's DFA over its regions' propositions (ltlf2dfa + MONA)."""
    from dkl2prism.spec import ltlf_to_dfa

    return ltlf_to_dfa(task.formula, tuple(task.regions))


def synthesize_round(task: Task, imdp: IMDP, dfa: Any, progress: ProgressCallback | None = None,
                     bounds: Any = None, partition: Partition | None = None) -> RoundStrategy:
    """Product with the DFA, Storm's robust strategy (improved and certified), p̌ and p̂ per (cell, DFA state).

    With ``synthesis.decoupled`` the bounds of that strategy are then tightened by the decoupled operator
    (synthesis/decoupled.py), which needs the round's posterior ``bounds`` (PosteriorBounds (n_actions,
    n_cells, n)) and ``partition``; the strategy is unchanged."""
    from dkl2prism.spec import build_product
    from dkl2prism.synthesis import synthesize

    cfg = task.synthesis
    t0 = time.perf_counter()
    product = build_product(imdp, dfa)
    product_s = time.perf_counter() - t0
    if progress is not None:
        progress(f"product: {product.n_states} states, built in {product_s:.2f} s")
    result = synthesize(product, precision=cfg.precision, progress=progress,
                        no_guarantee_action=cfg.no_guarantee_action, engine=cfg.engine,
                        storm_precision=cfg.storm_precision if cfg.engine == "certified" else None,
                        storm_prune=cfg.storm_prune if cfg.engine == "certified" else 0.0)
    strategy, p_lo, p_hi = result.dense_tables(product, imdp.n_cells, dfa.n_states)
    acc = np.asarray(dfa.accepting, dtype=bool)
    rej = np.asarray(dfa.rejecting, dtype=bool)
    p_lo, p_hi = p_lo.copy(), p_hi.copy()
    p_lo[:, acc], p_hi[:, acc] = 1.0, 1.0
    p_lo[:, rej], p_hi[:, rej] = 0.0, 0.0
    strategy = np.where(np.isnan(p_lo), NO_ACTION, strategy).astype(np.int64)
    record = result.record()
    if cfg.decoupled:
        if bounds is None or partition is None:
            raise ValueError("synthesis.decoupled needs the round's posterior bounds and partition")
        p_lo, p_hi, record["decoupled"] = _decoupled(task, partition, dfa, bounds, strategy, p_lo, p_hi,
                                                     bool(record["certified"]), progress)
    return RoundStrategy(strategy, p_lo, p_hi, int(product.n_states), record, product_s)


def _decoupled(task: Task, partition: Partition, dfa: Any, bounds: Any, strategy: np.ndarray, p_lo: np.ndarray,
               p_hi: np.ndarray, certified: bool, progress: ProgressCallback | None
               ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """The strategy's p̌ / p̂ tightened by the decoupled operator, and its record (with the joint IMDP's
    Q^yes / Q^no / Q^? for comparison)."""
    from dkl2prism.synthesis.decoupled import decoupled_bounds

    tables = strategy_tables(task, partition, dfa, RoundStrategy(strategy, p_lo, p_hi, 0, {}))
    noise = np.asarray(task.system.noise_var, dtype=np.float64)
    cfg = task.synthesis
    new_lo, new_hi, rec = decoupled_bounds(partition, bounds, noise, tables, sweeps=cfg.decoupled_sweeps,
                                           tol=cfg.decoupled_tolerance, certified=certified,
                                           independent=cfg.decoupled_check)
    cells = np.arange(partition.n_cells)
    s0 = tables.initial_dfa_state(cells)
    thr, vol = task.synthesis.threshold, partition.volumes
    total = float(vol.sum())
    yes, no = p_lo[cells, s0] >= thr, p_hi[cells, s0] < thr
    rec["joint"] = {"q_yes": float(vol[yes].sum() / total), "q_no": float(vol[no].sum() / total),
                    "q_maybe": float(vol[~yes & ~no].sum() / total)}
    if progress is not None:
        ind = rec.get("independent", {})
        progress(f"decoupled bounds: {rec['states_raised']} product states tightened in {rec['seconds']:.1f} s "
                 f"({_sweeps_text(rec)}); independent certificate: "
                 + (f"lower {ind.get('lower')}, upper {ind.get('upper')}" if ind else "not run"))
    return new_lo, new_hi, rec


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
    dec = record.get("decoupled")
    if dec is not None:
        ind = dec.get("independent")
        also = ""
        if ind is not None:
            ok = ind["lower"]["passed"] and ind["upper"]["passed"]
            also = (f"; the strict certificate {'also holds' if ok else 'does NOT hold'} without the run's bounds "
                    f"({ind['lower']['lowered'] + ind['upper']['lowered']} states lowered by its repair)")
        rep.info(f"  decoupled bounds: {dec['states_raised']} product states tightened in {dec['seconds']:.1f} s "
                 f"({_sweeps_text(dec)}; joint IMDP: Q^yes {100 * dec['joint']['q_yes']:.2f} %, "
                 f"Q^? {100 * dec['joint']['q_maybe']:.2f} %)" + also)


def _sweeps_text(dec: dict[str, Any]) -> str:
    """How the decoupled step's two iterations ended, e.g. "sweeps 10 / 7, the lower one stopped by the cap of 10"."""
    if "sweeps" not in dec:  # skipped (too many elementary boxes)
        return "skipped"
    lo, hi = dec["sweeps"]
    capped = [name for name, c in zip(("lower", "upper"), dec.get("capped", (False, False))) if c]
    tail = f", {' and '.join(capped)} stopped by the cap of {dec['max_sweeps']}" if capped else ""
    return f"sweeps {lo} / {hi}{tail}"


def strategy_tables(task: Task, partition: Partition, dfa: Any, result: RoundStrategy) -> StrategyTables:
    """What the controller needs: the partition, the DFA and the per-(cell, DFA state) strategy and bounds."""
    return StrategyTables(
        partition=partition, action_names=task.system.action_names, dfa_delta=np.asarray(dfa.delta),
        dfa_initial=int(dfa.initial), dfa_accepting=np.asarray(dfa.accepting, dtype=bool),
        dfa_rejecting=np.asarray(dfa.rejecting, dtype=bool), cell_letter=cell_letters(partition, dfa),
        strategy=result.strategy, p_lo=result.p_lo, p_hi=result.p_hi,
    )


def cell_letters(partition: Partition, dfa: Any) -> np.ndarray:
    """Letter (bitmask over the DFA's propositions) of each cell; regions the formula ignores read as ∅."""
    bit = np.zeros(len(partition.propositions) + 1, dtype=np.int64)  # index label+1; label -1 → 0
    for i, p in enumerate(partition.propositions):
        if p in dfa.propositions:
            bit[i + 1] = 1 << dfa.propositions.index(p)
    return bit[partition.label + 1]


@dataclass(frozen=True)
class SynthesisInputs:
    task: Task
    imdp: IMDP
    imdp_key: str
    dfa: Any
    bounds: Any = None  # the round's PosteriorBounds: only synthesis.decoupled reads them (its key: imdp_key)
    partition: Partition | None = None


class SynthesisStage(ArrayStage):
    """IMDP, DFA, synthesis settings → RoundStrategy."""

    name = "synthesis"
    title = "product and Storm synthesis"
    artifact_type = RoundStrategy

    def key(self, i: SynthesisInputs) -> str:
        return stage_key(self.name, i.imdp_key, i.task.formula, dataclasses.asdict(i.task.synthesis),
                         code_digest("synthesis", "spec"))

    def describe(self, i: SynthesisInputs) -> str:
        cfg = i.task.synthesis
        if cfg.engine == "certified":
            return "Storm robust synthesis, improved and certified"  # on the product IMDP × DFA, built first
        return f"Storm robust synthesis (precision {cfg.precision:g}), certified evaluation"

    def run(self, i: SynthesisInputs, progress: ProgressCallback) -> RoundStrategy:
        return synthesize_round(i.task, i.imdp, i.dfa, progress, i.bounds, i.partition)
