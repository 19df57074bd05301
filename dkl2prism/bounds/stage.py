"""The two bounding stages of a round: network relaxations (CROWN), then posterior mean/variance bounds.

Both take the round's plan (:class:`~dkl2prism.rounds.RoundPlan`): cells ``[0, n_kept)`` are cells of the
previous round's partition, unchanged, and keep what was computed for them (restricted to themselves);
cells ``[n_kept, n)`` are new and are bounded here. The initial round is the plan with no previous round
and every cell new, so the initial and the refined rounds run the same code.

A new cell inside a cell of the previous round (a child) gets a fresh CROWN pass intersected with its
parent's linear relaxation evaluated on the child's box (:func:`relax_boxes`): a linear bound valid on a
box is valid on every sub-box, so the intersection of two valid enclosures is one; the parent's lines
alone would keep the slack of the parent's unstable ReLUs, which does not shrink with the child (Dubins
S-DKL, x1 output on an eighth of a cell: 0.055 wide from the parent's lines, 0.020 fresh, 0.017 sampled).

Both stages bound the new cells in fixed chunks (compute/executor.py: chunk_ranges) through the round's
executor, in this process or on Dask workers: the same function on the same chunk, so the same bits. A
chunk carries its boxes and, in a refined round, its children's parents' relaxation rows (renumbered
0..c−1), so that a worker needs nothing but the model (shipped once) and its chunk.

``device`` ([compute] device, bounds/device.py): where CROWN's products and the kernel enclosures run. It
changes the bits of the results, not their soundness, so both keys include it when it is not "cpu" (and
are unchanged on the CPU).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dkl2prism.bounds.artifact import PosteriorBounds
from dkl2prism.bounds.crown import LinearRelaxation
from dkl2prism.bounds.device import log_placement
from dkl2prism.compute import SERIAL, Executor, chunk_ranges
from dkl2prism.report import ProgressCallback
from dkl2prism.stage import ArrayStage, code_digest, stage_key

if TYPE_CHECKING:
    from dkl2prism.io.rundir import RunDir
    from dkl2prism.rounds import Round, RoundPlan

RELAXATION_FIELDS = tuple(f.name for f in dataclasses.fields(LinearRelaxation))  # the cache's array names


@dataclass(frozen=True)
class NetworkRelaxations:
    """One CROWN :class:`LinearRelaxation` per action over every cell of a partition; ``per_action`` is
    None for a model without networks (the plain GP)."""

    per_action: tuple[LinearRelaxation, ...] | None

    def to_arrays(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        if self.per_action is None:
            return {}, {"n": 0}
        arrays = {f"{a}_{f}": getattr(r, f) for a, r in enumerate(self.per_action) for f in RELAXATION_FIELDS}
        return arrays, {"n": len(self.per_action)}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> NetworkRelaxations:
        n = int(meta["n"])
        if n == 0:
            return cls(None)
        return cls(tuple(LinearRelaxation(**{f: arrays[f"{a}_{f}"] for f in RELAXATION_FIELDS}) for a in range(n)))


def relax_boxes(model: Any, lo: np.ndarray, hi: np.ndarray, pieces: tuple[int, ...] | None = None,
                parents: tuple[LinearRelaxation, ...] | None = None, parent: np.ndarray | None = None,
                progress: ProgressCallback | None = None, device: str = "cpu") -> tuple[LinearRelaxation, ...] | None:
    """CROWN relaxation of each action's network over the boxes [lo, hi] (None for the plain GP).

    ``pieces`` (the task's abstraction.relax_split; None = one box): each box's output box is also bounded
    on pieces[d] equal sub-boxes per dimension d and tightened to their hull (bounds/crown.py:
    relax_network_split); the linear bounds stay the whole box's. With ``parents`` (one relaxation per
    action over the previous partition) each box lies inside cell ``parent[i]`` of it, and the fresh pass
    is intersected with the parent's lines evaluated on the box (module docstring)."""
    from dkl2prism.bounds.crown import relax_network_split

    if all(ap.network is None for ap in model.actions):
        return None
    split = (1,) * lo.shape[1] if pieces is None else tuple(pieces)
    out = []
    for a, ap in enumerate(model.actions):
        if parents is None:
            out.append(relax_network_split(ap.network, lo, hi, split, device=device))
        else:
            assert parent is not None
            out.append(child_relaxation(parents[a], ap.network, parent, lo, hi, pieces, device))
        if progress is not None:
            progress(f"{a + 1}/{len(model.actions)} actions", a + 1, len(model.actions))
    return tuple(out)


def child_relaxation(parent_relax: LinearRelaxation, network: Any, parent: np.ndarray, lo: np.ndarray,
                     hi: np.ndarray, pieces: tuple[int, ...] | None = None, device: str = "cpu") -> LinearRelaxation:
    """The relaxation of ``network`` on the child boxes [lo, hi] inside cells ``parent``: a fresh CROWN pass
    on the children (on ``pieces`` sub-boxes per dimension, as for a whole cell), its output box intersected
    with the parent's lines over the child (both hold: module docstring). CROWN on 18,400 children takes
    about a second per action. Measured on sys5d (400 cells relaxed with 2×2×2 sub-boxes in x3..x5, halved
    along x3; median x1 output width): inherited 0.505, fresh one box 0.504, fresh 1×1×1×2×2 0.459, fresh
    1×1×2×2×2 0.419 (sampled ≈ 0.15); halved along x1: 0.505 / 0.505 / – / 0.427. Fewer sub-boxes for a
    smaller child lose most of the gain."""
    from dkl2prism.bounds.crown import relax_network_split

    split = (1,) * lo.shape[1] if pieces is None else tuple(pieces)
    fresh = relax_network_split(network, lo, hi, split, device=device)
    return parent_relax.on_boxes(parent, lo, hi).tightened_with(fresh)


def posterior_on_boxes(model: Any, lo: np.ndarray, hi: np.ndarray,
                       relaxations: tuple[LinearRelaxation, ...] | None,
                       progress: ProgressCallback | None = None, device: str = "cpu") -> PosteriorBounds:
    """Posterior mean and variance bounds of every action over the boxes [lo, hi], using each action's
    relaxation of these boxes (or relaxing the network once itself where none is given); the kernel
    enclosures in numpy on "cpu", in torch on another ``device``."""
    from dkl2prism.bounds.branch_bound import BranchAndBound
    from dkl2prism.bounds.posterior import action_posterior_bounds

    # On a device: 8x the boxes per branch-and-bound chunk, and 8x the sub-boxes allowed per chunk (the same
    # allowance per box), so that each round is one large kernel call rather than many small ones.
    bnb = BranchAndBound() if device == "cpu" else BranchAndBound(chunk_boxes=8 * BranchAndBound.chunk_boxes,
                                                                  max_subboxes=8 * BranchAndBound.max_subboxes,
                                                                  torch_device=device)
    parts = []
    for a, ap in enumerate(model.actions):
        r = None if relaxations is None else relaxations[a]
        parts.append(action_posterior_bounds(ap, lo, hi, relaxation=r, bnb=bnb))
        if progress is not None:
            progress(f"{a + 1}/{len(model.actions)} actions", a + 1, len(model.actions))
    return PosteriorBounds.stack(parts)


def _new_cells(plan: RoundPlan) -> np.ndarray:
    return np.arange(plan.n_kept, plan.partition.n_cells)


def _relax_chunk(model: Any, chunk: tuple[Any, ...]) -> tuple[LinearRelaxation, ...] | None:
    """The relaxation of one chunk of boxes (the executor's task; ``parents`` rows are the chunk's own)."""
    lo, hi, pieces, parents, device = chunk
    return relax_boxes(model, lo, hi, pieces, parents=parents,
                       parent=None if parents is None else np.arange(lo.shape[0]), device=device)


def _posterior_chunk(model: Any, chunk: tuple[Any, ...]) -> PosteriorBounds:
    lo, hi, relaxations, device = chunk
    return posterior_on_boxes(model, lo, hi, relaxations, device=device)


def _device_part(device: str) -> tuple[Any, ...]:
    """The device's part of a stage key: nothing on the CPU (keys as before), else ("device", name)."""
    return () if device == "cpu" else (("device", device),)


def _chunk_progress(progress: ProgressCallback, done: int, total: int) -> None:
    progress(f"cells {done}/{total} ({100.0 * done / max(total, 1):.0f} %)", done, total)


@dataclass(frozen=True)
class RelaxationInputs:
    model: Any
    learn_key: str
    plan: RoundPlan
    previous: Round | None
    pieces: tuple[int, ...]
    executor: Executor = SERIAL  # where the chunks run; not part of the key (the results are identical)
    device: str = "cpu"  # [compute] device (part of the key off the CPU)


class RelaxationStage(ArrayStage):
    """Model, round plan, previous round → NetworkRelaxations of every cell of the plan's partition."""

    name = "relaxation"
    title = "CROWN relaxation"
    artifact_type = NetworkRelaxations

    def key(self, i: RelaxationInputs) -> str:
        P = i.plan.partition
        return stage_key(self.name, i.learn_key, P.lower, P.upper, i.plan.parent, i.plan.n_kept, list(i.pieces),
                         None if i.previous is None else i.previous.keys[self.name],
                         code_digest("bounds/crown.py", "bounds/device.py", "bounds/stage.py"), *_device_part(i.device))

    def describe(self, i: RelaxationInputs) -> str:
        new = "" if i.plan.n_kept == 0 else " new"
        return f"{self.title} of {len(i.model.actions)} networks over {i.plan.n_new}{new} cells"

    def run(self, i: RelaxationInputs, progress: ProgressCallback) -> NetworkRelaxations:
        P, new = i.plan.partition, _new_cells(i.plan)
        prev = None if i.previous is None else i.previous.relaxations
        if all(ap.network is None for ap in i.model.actions):
            return NetworkRelaxations(None)
        log_placement(self.name, i.device)

        def chunks() -> Any:  # built as they are sent (a refined round's parent rows stay one chunk's)
            for s, e in chunk_ranges(new.size):
                c = new[s:e]
                parents = None if prev is None else tuple(r.rows(i.plan.parent[c]) for r in prev)
                yield P.lower[c], P.upper[c], i.pieces, parents, i.device

        parts = []
        for part in i.executor.map(_relax_chunk, chunks(), i.model):
            parts.append(part)
            _chunk_progress(progress, sum(p[0].n_boxes for p in parts), new.size)
        fresh = tuple(LinearRelaxation.concat(per_action) for per_action in zip(*parts))
        del parts
        if i.plan.n_kept == 0:
            return NetworkRelaxations(fresh)
        assert prev is not None
        # kept cells are their own parents: their relaxation is the parent's, restricted to itself
        kept = np.arange(i.plan.n_kept)
        kept_relax = tuple(r.on_boxes(i.plan.parent[kept], P.lower[kept], P.upper[kept]) for r in prev)
        return NetworkRelaxations(tuple(LinearRelaxation.concat([k, f]) for k, f in zip(kept_relax, fresh)))


@dataclass(frozen=True)
class PosteriorInputs:
    model: Any
    plan: RoundPlan
    relaxations: NetworkRelaxations
    relaxation_key: str
    previous: Round | None
    executor: Executor = SERIAL  # not part of the key (the results are identical)
    device: str = "cpu"  # [compute] device (part of the key off the CPU)


class PosteriorStage(ArrayStage):
    """Model, plan, this round's relaxations, previous round → posterior bounds of every cell."""

    name = "posterior_bounds"
    title = "posterior mean/variance bounds"
    artifact_type = PosteriorBounds

    def key(self, i: PosteriorInputs) -> str:
        return stage_key(self.name, i.relaxation_key, None if i.previous is None else i.previous.keys[self.name],
                         code_digest("bounds", "learning/posterior.py"), *_device_part(i.device))

    def describe(self, i: PosteriorInputs) -> str:
        if i.plan.n_kept == 0:
            return self.title
        return f"{self.title} of {i.plan.n_new} new cells"

    def store(self, run_dir: RunDir, key: str, artifact: PosteriorBounds) -> None:
        run_dir.save_stage(self.name, key, artifact.to_arrays(), {})

    def restore(self, run_dir: RunDir, key: str, inputs: PosteriorInputs) -> PosteriorBounds | None:
        if not run_dir.has_stage(self.name, key):
            return None
        arrays, _ = run_dir.load_stage(self.name, key)
        return PosteriorBounds.from_arrays(arrays)

    def run(self, i: PosteriorInputs, progress: ProgressCallback) -> PosteriorBounds:
        P, new = i.plan.partition, _new_cells(i.plan)
        rel = i.relaxations.per_action  # each chunk takes its new cells' rows of them
        log_placement(self.name, i.device)

        def chunks() -> Any:
            for s, e in chunk_ranges(new.size):
                c = new[s:e]
                yield P.lower[c], P.upper[c], None if rel is None else tuple(r.rows(c) for r in rel), i.device

        parts: list[PosteriorBounds] = []
        for part in i.executor.map(_posterior_chunk, chunks(), i.model):
            parts.append(part)
            _chunk_progress(progress, sum(p.n_cells for p in parts), new.size)
        fresh = PosteriorBounds.concat(parts) if len(parts) > 1 else parts[0]
        del parts
        if i.plan.n_kept == 0:
            return fresh
        assert i.previous is not None
        return PosteriorBounds.concat([i.previous.cell_bounds.take(i.plan.parent[:i.plan.n_kept]), fresh])
