"""One round of abstraction and synthesis, the same code for the initial round and every refinement.

A round starts from a :class:`RoundPlan`: a partition whose cells ``[0, n_kept)`` are cells of the
previous round's partition, unchanged, and whose cells ``[n_kept, n)`` are new, each inside cell
``parent[i]`` of the previous partition. The initial round is the plan of the grid with no previous
round: the identity parent map, nothing kept, every cell new (:meth:`RoundPlan.initial`). A refinement
(refinement/ranking.py: refine_partition) gives the plan of the next round. :func:`solve_round` runs the
four stages of a round on it, each through :func:`dkl2prism.stage.run_stage` (the cache)::

    plan ─ relaxation ─ posterior bounds ─ transitions (IMDP) ─ synthesis ─→ Round
           (bounds/stage.py)               (abstraction/stage.py) (synthesis/stage.py)

and returns the :class:`Round`: what the next refinement and the outputs need.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dkl2prism.config import Task
from dkl2prism.imdp import IMDP
from dkl2prism.partition import Partition
from dkl2prism.stage import StageContext, run_stage
from dkl2prism.strategy import StrategyTables


@dataclass(frozen=True)
class RoundPlan:
    """The partition of a round and how it derives from the previous round's (module docstring)."""

    partition: Partition  # kept cells first, then the new ones
    parent: np.ndarray  # (n_cells,) each cell's cell in the previous partition (the identity initially)
    n_kept: int  # cells [0, n_kept) are previous cells, unchanged, and keep what was computed for them
    split_cells: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # previous cells split
    split_dims: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    n_predicted: int = 0  # split cells whose look-ahead decides some of their volume (0 without a look-ahead)

    def __post_init__(self) -> None:
        n = self.partition.n_cells
        if self.parent.shape != (n,) or not 0 <= self.n_kept <= n:
            raise ValueError(f"RoundPlan: parent map of shape {self.parent.shape} and n_kept {self.n_kept} "
                             f"for a partition of {n} cells")

    @classmethod
    def initial(cls, partition: Partition) -> RoundPlan:
        """The initial round: the identity parent map, no cell kept (there is no previous round)."""
        return cls(partition, np.arange(partition.n_cells), 0)

    @property
    def n_new(self) -> int:
        return self.partition.n_cells - self.n_kept


@dataclass(frozen=True)
class Round:
    """One abstraction + synthesis round (the initial one, then one per refinement)."""

    index: int
    plan: RoundPlan
    cell_bounds: Any  # PosteriorBounds (n_actions, n_cells, n)
    relaxations: tuple[Any, ...] | None  # per action LinearRelaxation (None for the GP)
    imdp: IMDP
    tables: StrategyTables
    summary: dict[str, Any]
    keys: dict[str, str] = field(default_factory=dict)  # each stage's cache key: the next round's keys use them

    @property
    def partition(self) -> Partition:
        return self.plan.partition


def solve_round(task: Task, ctx: StageContext, model: Any, learn_key: str, dfa: Any, plan: RoundPlan,
                previous: Round | None, index: int, on_imdp: Any = None, executor: Any = None) -> Round:
    """Relaxation, posterior bounds, transitions and synthesis of the round ``plan`` (module docstring).
    ``on_imdp(imdp)``, if given, is called once the IMDP exists (the runner starts writing its files
    there, while synthesis runs). ``executor`` (compute/executor.py; this process if None) runs the three
    bounding stages' chunks; it enters no key, the results being bit-identical."""
    from dkl2prism.abstraction.stage import TransitionsInputs, TransitionsStage
    from dkl2prism.bounds.stage import (
        NetworkRelaxations,
        PosteriorInputs,
        PosteriorStage,
        RelaxationInputs,
        RelaxationStage,
    )
    from dkl2prism.summary import round_summary
    from dkl2prism.synthesis.stage import SynthesisInputs, SynthesisStage, report_synthesis, strategy_tables

    ctx = dataclasses.replace(ctx, tag="" if index == 0 else f" (round {index})", seconds={})  # this round's
    keys: dict[str, str] = {}

    def stage(st: Any, inputs: Any) -> Any:
        keys[st.name] = st.key(inputs)  # the next stage's (and round's) keys are built on it
        return run_stage(st, inputs, ctx, keys[st.name])

    from dkl2prism.compute import SERIAL

    ex = executor or SERIAL
    pieces = task.abstraction.relax_pieces(plan.partition.dim)
    device = task.compute.device
    relax_inputs = RelaxationInputs(model, learn_key, plan, previous, pieces, ex, device)
    if all(ap.network is None for ap in model.actions):  # the plain GP: no network to relax
        keys["relaxation"], relaxations = RelaxationStage().key(relax_inputs), NetworkRelaxations(None)
        ctx.seconds["relaxation"] = 0.0
    else:
        relaxations = stage(RelaxationStage(), relax_inputs)
    bounds = stage(PosteriorStage(), PosteriorInputs(model, plan, relaxations, keys["relaxation"], previous, ex,
                                                     device))
    imdp = stage(TransitionsStage(), TransitionsInputs(task, plan, bounds, previous, ex))
    ctx.reporter.debug(f"IMDP: {imdp.n_states} states, {imdp.n_rows} rows, {imdp.n_transitions} transitions")
    if on_imdp is not None:
        on_imdp(imdp)
    result = stage(SynthesisStage(), SynthesisInputs(task, imdp, keys["transitions"], dfa, bounds,
                                                     plan.partition))
    report_synthesis(result.record, ctx.reporter)
    tables = strategy_tables(task, plan.partition, dfa, result)
    seconds = dict(ctx.seconds)
    seconds["product"] = result.product_s if seconds.get("synthesis", 0.0) > 0 else 0.0
    seconds["synthesis"] = seconds.get("synthesis", 0.0) - seconds["product"]
    summary = round_summary(task, plan.partition, imdp, tables, result.product_states, dfa, seconds, result.record,
                            index)
    ctx.reporter.info(f"  round {index}: {summary['states']} states, Q^yes {100 * summary['q_yes']:.2f} %, "
                      f"Q^no {100 * summary['q_no']:.2f} %, Q^? {100 * summary['q_maybe']:.2f} %")
    return Round(index, plan, bounds, relaxations.per_action, imdp, tables, summary, keys)
