"""The one protocol every stage of the pipeline implements, and the cache logic they share.

A stage turns typed inputs into one typed artifact::

    learn        Task                                   → the learned model      (learning/stage.py)
    relaxation   model, round plan, previous round      → NetworkRelaxations     (bounds/stage.py)
    posterior    model, plan, relaxations, previous     → PosteriorBounds        (bounds/stage.py)
    transitions  plan, posterior bounds, previous round → IMDP                   (abstraction/stage.py)
    synthesis    IMDP, DFA, synthesis settings          → RoundStrategy          (synthesis/stage.py)

Each stage says what its result depends on (:meth:`Stage.key`: a digest of its typed inputs, of the
*contents* of the files they name, and of the source code that computes it), computes it
(:meth:`Stage.run`) and stores and restores it in the run directory (:meth:`Stage.store`,
:meth:`Stage.restore`; array artifacts own their conversion, ``to_arrays``/``from_arrays``).
:func:`run_stage` is the only place that decides between the cache and a computation, so the terminal
lines, the timings and the cache behave the same for every stage and every round.

Why a key covers contents: a stage reused under a key that misses one of its inputs silently pairs old
results with new inputs (an edited system file with the bounds of the old dynamics, say), and
``validate`` would then check a guarantee computed for another system.
"""

from __future__ import annotations

import functools
import hashlib
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, TypeVar

from dkl2prism.io.rundir import RunDir, stage_key
from dkl2prism.report import ProgressCallback, Reporter

__all__ = ["Stage", "StageContext", "code_digest", "file_digest", "run_stage", "stage_key", "tree_digest"]

I = TypeVar("I", contravariant=True)  # noqa: E741 - the stage's inputs
A = TypeVar("A")  # the stage's artifact


class Stage(Protocol[I, A]):
    """One stage of the pipeline (see the module docstring).

    ``name`` names its cache folder (``stages/<name>/``) and its terminal lines and timing; ``title`` says
    what it is in a few words (the terminal line of a cached result), ``describe`` what it computes for
    these inputs (the line of a computation)."""

    name: str
    title: str

    def key(self, inputs: I) -> str:
        """Digest of everything the artifact depends on (stage_key over inputs, file contents, code)."""
        ...

    def describe(self, inputs: I) -> str: ...

    def run(self, inputs: I, progress: ProgressCallback) -> A: ...

    def store(self, run_dir: RunDir, key: str, artifact: A) -> None: ...

    def restore(self, run_dir: RunDir, key: str, inputs: I) -> A | None:
        """The artifact cached under ``key``, or None when there is none (or it does not load)."""
        ...


class ArrayStage:
    """Store/restore for stages whose artifact converts itself to arrays and metadata
    (``artifact.to_arrays() -> (arrays, meta)`` and ``artifact_type.from_arrays(arrays, meta)``)."""

    name: str
    title: str
    artifact_type: Any

    def store(self, run_dir: RunDir, key: str, artifact: Any) -> None:
        arrays, meta = artifact.to_arrays()
        run_dir.save_stage(self.name, key, arrays, meta)

    def restore(self, run_dir: RunDir, key: str, inputs: Any) -> Any:
        if not run_dir.has_stage(self.name, key):
            return None
        arrays, meta = run_dir.load_stage(self.name, key)
        return self.artifact_type.from_arrays(arrays, meta)


@dataclass
class StageContext:
    """Where stages run: the run directory (the cache), the reporter, and a tag for the terminal lines
    (" (round k)" in refinement rounds). ``seconds`` collects each stage's computing time."""

    run_dir: RunDir
    reporter: Reporter
    tag: str = ""
    seconds: dict[str, float] = field(default_factory=dict)


def run_stage(stage: Stage[Any, A], inputs: Any, ctx: StageContext, key: str | None = None) -> A:
    """The stage's artifact: from the cache if its key is there, else computed and stored. ``key``: the
    stage's key of these inputs when the caller has it already (it is computed otherwise).

    A cached stage counts 0 s; a computed one its wall time (in ``ctx.seconds[stage.name]``)."""
    key = stage.key(inputs) if key is None else key
    rep = ctx.reporter
    if (cached := stage.restore(ctx.run_dir, key, inputs)) is not None:
        with rep.stage(stage.name, stage.title + ctx.tag, cached=True):
            pass
        ctx.seconds.setdefault(stage.name, 0.0)
        return cached
    t0 = time.perf_counter()
    with rep.stage(stage.name, stage.describe(inputs) + ctx.tag):
        artifact = stage.run(inputs, rep.progress(stage.name))
    ctx.seconds[stage.name] = ctx.seconds.get(stage.name, 0.0) + time.perf_counter() - t0
    stage.store(ctx.run_dir, key, artifact)
    return artifact


# ---------------------------------------------------------------------------------------------------
# Digests of what a stage depends on besides its typed inputs


@functools.cache
def code_digest(*parts: str) -> str:
    """Digest of the package's source files under ``parts`` (files or folders of dkl2prism/).

    Part of each stage's key, next to its inputs: a run directory made by other code (an older version,
    say, with looser or unsound bounds) recomputes the stages that code computed instead of silently
    reusing results the current code would not give. Any edit of those files counts, comments included."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for part in parts:
        path = root / part
        if not path.exists():
            raise ValueError(f"code_digest: dkl2prism/{part} does not exist")
        for f in sorted(path.rglob("*.py")) if path.is_dir() else [path]:
            h.update(f.relative_to(root).as_posix().encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def file_digest(path: Path | None) -> str | None:
    """SHA-256 of a file's bytes; None for no file or one that cannot be read (the caller reports that)."""
    if path is None:
        return None
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def tree_digest(root: Path | None) -> str | None:
    """SHA-256 over the relative names and contents of every file under ``root`` (sorted), or None."""
    if root is None or not root.is_dir():
        return None
    h = hashlib.sha256()
    for f in sorted(q for q in root.rglob("*") if q.is_file()):
        h.update(f.relative_to(root).as_posix().encode() + b"\0")
        h.update(hashlib.sha256(f.read_bytes()).digest())
    return h.hexdigest()
