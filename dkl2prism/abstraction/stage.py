"""The transitions stage: a round's partition and posterior bounds → the IMDP of transition intervals.

In a refined round the rows of an unsplit cell whose box is unchanged and none of whose successors was
split are the previous round's rows, renumbered (the same numbers a fresh build gives them,
:func:`~dkl2prism.abstraction.rebuild_after_split`); every other row is computed. Where too little is
reusable (below REUSE_MIN_SHARE of the transitions) every row is computed. Either way the rows are
written, in cell order, into arrays grown in place that become the IMDP's: the driver holds the new
transitions once, plus one chunk (and, in a refined round, the previous round's IMDP).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

from dkl2prism.compute import SERIAL, Executor
from dkl2prism.config import Task
from dkl2prism.errors import ImdpError
from dkl2prism.imdp import IMDP
from dkl2prism.report import ProgressCallback
from dkl2prism.stage import ArrayStage, code_digest, stage_key

if TYPE_CHECKING:
    from dkl2prism.bounds.artifact import PosteriorBounds
    from dkl2prism.partition import Partition
    from dkl2prism.rounds import Round, RoundPlan

REUSE_MIN_SHARE = 0.5  # reuse a refined round's rows only when they hold half the old transitions or more


def abstract(task: Task, partition: Partition, cb: PosteriorBounds,
             progress: ProgressCallback | None = None, executor: Executor = SERIAL) -> IMDP:
    """The IMDP of the partition from its cells' posterior bounds, every row computed (in chunks through
    ``executor``). The rows become the IMDP's arrays (assemble_imdp's consume): the transitions exist once."""
    from dkl2prism.abstraction import assemble_imdp, build_rows

    block = build_rows(partition, None, cb, task.system.noise_var, task.abstraction.truncation, progress, executor)
    return assemble_imdp(partition, block, task.system.action_names, consume=True)


def abstract_refined(task: Task, plan: RoundPlan, cb: PosteriorBounds, previous: Round,
                     progress: ProgressCallback | None = None, executor: Executor = SERIAL) -> IMDP:
    """The IMDP of a refined partition, reusing the previous round's rows where valid (module docstring)."""
    from dkl2prism.abstraction import assemble_imdp, rebuild_after_split, rows_of_imdp
    from dkl2prism.abstraction.builder import MAX_TRANSITIONS

    noise, truncation = task.system.noise_var, task.abstraction.truncation
    old = rows_of_imdp(previous.imdp, previous.cell_bounds, noise, truncation)
    block = rebuild_after_split(old, plan.partition, plan.parent, cb, noise, truncation, progress,
                                min_reuse_share=REUSE_MIN_SHARE, executor=executor)
    del old
    if block.n_transitions > MAX_TRANSITIONS:
        raise ImdpError(
            f"the refined abstraction has {block.n_transitions:,} transitions, more than {MAX_TRANSITIONS:,} "
            "(about 16 GB for the product and Storm); refine fewer cells per round (--refine-count)"
        )
    return assemble_imdp(plan.partition, block, task.system.action_names, consume=True)


@dataclass(frozen=True)
class TransitionsInputs:
    task: Task
    plan: RoundPlan
    bounds: PosteriorBounds
    previous: Round | None
    executor: Executor = SERIAL  # where the row chunks run; not part of the key (the results are identical)


class TransitionsStage(ArrayStage):
    """Task settings, plan, posterior bounds (and the previous round) → IMDP.

    Its key hashes the bounds' numbers rather than the posterior stage's key: bounds recomputed by other
    code to the same numbers (a refactored module, say) keep the IMDP cached."""

    name = "transitions"
    title = "transition intervals"
    artifact_type = IMDP

    def key(self, i: TransitionsInputs) -> str:
        P = i.plan.partition
        b = i.bounds
        return stage_key(self.name, b.mean_lo, b.mean_hi, b.var_lo, b.var_hi, P.lower, P.upper, P.label,
                         list(P.propositions),
                         dataclasses.asdict(i.task.abstraction), i.task.system.noise_var,
                         list(i.task.system.action_names),
                         None if i.previous is None else i.previous.keys[self.name],
                         code_digest("abstraction", "bounds/transitions.py", "partition", "imdp/model.py"))

    def describe(self, i: TransitionsInputs) -> str:
        return f"{self.title} ({len(i.task.system.action_names)} actions × {i.plan.partition.n_cells} cells)"

    def run(self, i: TransitionsInputs, progress: ProgressCallback) -> IMDP:
        if i.previous is None:
            return abstract(i.task, i.plan.partition, i.bounds, progress, i.executor)
        return abstract_refined(i.task, i.plan, i.bounds, i.previous, progress, i.executor)


__all__ = ["REUSE_MIN_SHARE", "TransitionsInputs", "TransitionsStage", "abstract", "abstract_refined"]
