"""The Stage protocol (dkl2prism/stage.py), checked the same way for every stage: LearnStage, RelaxationStage,
PosteriorStage, TransitionsStage and SynthesisStage on the initial round of tests/fixtures/pinned.toml (the
shipped S-DKL model, loaded without training, so that the relaxation stage has networks to relax).

For each stage: its key is a deterministic hex digest; it changes when one input that matters changes;
``store`` then ``restore`` in a fresh run directory gives back an equal artifact (arrays compared exactly);
``restore`` under an unknown key gives None; and ``run_stage`` reports a cached stage as
``[name] <title>: cached``. Also: ``code_digest`` follows the source, and the learning key covers the
contents of the system file and of a pretrained model.

The inputs of the later stages are those :func:`dkl2prism.rounds.solve_round` builds (it runs the round once
per module and the tests rebuild each stage's inputs from the round, checking the keys match)."""

from __future__ import annotations

import io
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dkl2prism.abstraction.stage import TransitionsInputs, TransitionsStage
from dkl2prism.bounds.stage import (
    NetworkRelaxations,
    PosteriorInputs,
    PosteriorStage,
    RelaxationInputs,
    RelaxationStage,
)
from dkl2prism.config import Task, load_task
from dkl2prism.io.rundir import RunDir
from dkl2prism.learning.stage import LearnStage
from dkl2prism.partition import grid_partition
from dkl2prism.report import Reporter
from dkl2prism.rounds import Round, RoundPlan, solve_round
from dkl2prism.stage import StageContext, code_digest, run_stage
from dkl2prism.synthesis.stage import SynthesisInputs, SynthesisStage, make_dfa
from tests.paths import PINNED, ROOT

STAGES = ("learn", "relaxation", "posterior_bounds", "transitions", "synthesis")

pytestmark = pytest.mark.skipif(shutil.which("mona") is None, reason="mona is not installed (the DFA)")


@dataclass(frozen=True)
class Pipeline:
    """The initial round of the pinned task: each stage, its inputs and the artifact it cached."""

    task: Task
    stages: dict[str, Any]
    inputs: dict[str, Any]
    artifacts: dict[str, Any]
    round: Round


def other_method(task: Task, section: str, **changes: Any) -> Task:
    """``task`` with one [section] setting changed (section "" for the method's own fields: the seed)."""
    if not section:
        return replace(task, method=replace(task.method, **changes))
    return replace(task, method=replace(task.method, **{section: replace(getattr(task.method, section), **changes)}))


def other_noise(task: Task) -> Task:
    system = replace(task.system, noise_var=task.system.noise_var * 2)
    return replace(task, problem=replace(task.problem, system=system))


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory: pytest.TempPathFactory) -> Pipeline:
    task = load_task(PINNED)
    rd = RunDir.create(tmp_path_factory.mktemp("round") / "run", "", {})
    ctx = StageContext(rd, Reporter(stream=io.StringIO()))
    learn = LearnStage()
    model = run_stage(learn, task, ctx)
    learn_key = learn.key(task)
    dfa = make_dfa(task)
    plan = RoundPlan.initial(grid_partition(task.system.state_space, task.grid_step, task.regions))
    rnd = solve_round(task, ctx, model, learn_key, dfa, plan, None, 0)
    relaxations = NetworkRelaxations(rnd.relaxations)
    stages = {"learn": learn, "relaxation": RelaxationStage(), "posterior_bounds": PosteriorStage(),
              "transitions": TransitionsStage(), "synthesis": SynthesisStage()}
    inputs = {
        "learn": task,
        "relaxation": RelaxationInputs(model, learn_key, plan, None, task.abstraction.relax_pieces(plan.partition.dim)),
        "posterior_bounds": PosteriorInputs(model, plan, relaxations, rnd.keys["relaxation"], None),
        "transitions": TransitionsInputs(task, plan, rnd.cell_bounds, None),
        "synthesis": SynthesisInputs(task, rnd.imdp, rnd.keys["transitions"], dfa),
    }
    artifacts = {"learn": model}
    for name in STAGES[1:]:
        assert stages[name].key(inputs[name]) == rnd.keys[name], f"{name}: the inputs are not solve_round's"
        artifacts[name] = stages[name].restore(rd, rnd.keys[name], inputs[name])
        assert artifacts[name] is not None, name
    assert artifacts["relaxation"].per_action is not None, "the pinned task's model has networks to relax"
    return Pipeline(task, stages, inputs, artifacts, rnd)


def arrays_of(name: str, artifact: Any) -> tuple[dict[str, np.ndarray], Any]:
    """What an artifact is, as arrays and metadata (the model: its predictions and calibration)."""
    if name == "learn":
        x = np.random.default_rng(0).uniform(-2.0, 2.0, (64, 2))  # points of sys2d's X
        arrays = {}
        for a in range(len(artifact.action_names)):
            arrays[f"mu{a}"], arrays[f"var{a}"] = artifact.predict(x, a)
        return arrays, (artifact.kind, tuple(artifact.action_names), artifact.calibration_summary())
    out = artifact.to_arrays()
    return out if isinstance(out, tuple) else (out, None)


def assert_equal_artifacts(name: str, a: Any, b: Any) -> None:
    assert type(a) is type(b)
    (arr_a, meta_a), (arr_b, meta_b) = arrays_of(name, a), arrays_of(name, b)
    assert sorted(arr_a) == sorted(arr_b)
    for k in arr_a:
        assert arr_a[k].dtype == arr_b[k].dtype and np.array_equal(arr_a[k], arr_b[k], equal_nan=True), (name, k)
    assert meta_a == meta_b


def changes(p: Pipeline) -> dict[str, list[tuple[str, Callable[[Any], Any]]]]:
    """Per stage: inputs that differ in one thing the artifact depends on."""
    task = p.task

    def finer(i: RelaxationInputs) -> RelaxationInputs:  # half the step: the regions stay on the grid
        return replace(i, plan=RoundPlan.initial(grid_partition(task.system.state_space, task.grid_step / 2,
                                                                task.regions)))

    bounds = p.inputs["transitions"].bounds
    wider = type(bounds)(bounds.mean_lo, bounds.mean_hi + 1e-9, bounds.var_lo, bounds.var_hi)
    return {
        "learn": [
            ("noise", other_noise),
            ("seed", lambda t: other_method(t, "", seed=t.seed + 1)),
            ("model kind", lambda t: other_method(t, "model", kind="f-dkl")),
            ("data", lambda t: other_method(t, "data", n_per_action=t.data.n_per_action + 1)),
        ],
        "relaxation": [
            ("partition", finer),
            ("learned model", lambda i: replace(i, learn_key="0" * 64)),
            ("relax_split", lambda i: replace(i, pieces=(2, 2))),
        ],
        "posterior_bounds": [
            ("relaxation", lambda i: replace(i, relaxation_key="0" * 64)),
        ],
        "transitions": [
            ("noise", lambda i: replace(i, task=other_noise(i.task))),
            ("truncation", lambda i: replace(i, task=other_method(i.task, "abstraction",
                                                                  truncation=i.task.abstraction.truncation / 10))),
            ("bounds", lambda i: replace(i, bounds=wider)),
        ],
        "synthesis": [
            ("formula", lambda i: replace(i, task=replace(i.task, problem=replace(i.task.problem,
                                                                                   formula="G(!b) & F(a)")))),
            ("precision", lambda i: replace(i, task=other_method(i.task, "synthesis", precision=1e-5))),
            ("engine", lambda i: replace(i, task=other_method(i.task, "synthesis", engine="storm"))),
            ("IMDP", lambda i: replace(i, imdp_key="0" * 64)),
        ],
    }


CHANGES = [("learn", "noise"), ("learn", "seed"), ("learn", "model kind"), ("learn", "data"),
           ("relaxation", "partition"), ("relaxation", "learned model"), ("relaxation", "relax_split"),
           ("posterior_bounds", "relaxation"),
           ("transitions", "noise"), ("transitions", "truncation"), ("transitions", "bounds"),
           ("synthesis", "formula"), ("synthesis", "precision"), ("synthesis", "engine"), ("synthesis", "IMDP")]


@pytest.mark.parametrize("name", STAGES)
def test_the_key_is_a_deterministic_hex_digest(pipeline: Pipeline, name: str) -> None:
    stage, inputs = pipeline.stages[name], pipeline.inputs[name]
    key = stage.key(inputs)
    assert re.fullmatch(r"[0-9a-f]{16,}", key), key
    assert stage.key(inputs) == key
    assert type(stage)().key(inputs) == key  # a fresh stage object: nothing kept between calls
    if name != "learn":
        assert key == pipeline.round.keys[name]  # what solve_round computed


@pytest.mark.parametrize("name,what", CHANGES)
def test_the_key_changes_with_an_input_that_matters(pipeline: Pipeline, name: str, what: str) -> None:
    stage, inputs = pipeline.stages[name], pipeline.inputs[name]
    change = dict(changes(pipeline)[name])[what]
    other = change(inputs)
    assert stage.key(other) != stage.key(inputs), f"{name}: the key misses the {what}"


@pytest.mark.parametrize("name", STAGES)
def test_store_then_restore_in_a_fresh_run_gives_an_equal_artifact(pipeline: Pipeline, name: str,
                                                                    tmp_path: Path) -> None:
    stage, inputs, artifact = pipeline.stages[name], pipeline.inputs[name], pipeline.artifacts[name]
    key = stage.key(inputs)
    rd = RunDir.create(tmp_path / "run", "", {})
    stage.store(rd, key, artifact)
    again = stage.restore(RunDir.create(tmp_path / "run", "", {}), key, inputs)  # resumed: a new RunDir object
    assert again is not None
    assert_equal_artifacts(name, artifact, again)


@pytest.mark.parametrize("name", STAGES)
def test_restore_under_an_unknown_key_is_none(pipeline: Pipeline, name: str, tmp_path: Path) -> None:
    stage, inputs, artifact = pipeline.stages[name], pipeline.inputs[name], pipeline.artifacts[name]
    rd = RunDir.create(tmp_path / "run", "", {})
    assert stage.restore(rd, stage.key(inputs), inputs) is None  # nothing stored yet
    stage.store(rd, stage.key(inputs), artifact)
    assert stage.restore(rd, "0123456789abcdef" * 4, inputs) is None  # another key


@pytest.mark.parametrize("name", STAGES)
def test_run_stage_reports_a_cached_stage(pipeline: Pipeline, name: str, tmp_path: Path) -> None:
    stage, inputs, artifact = pipeline.stages[name], pipeline.inputs[name], pipeline.artifacts[name]
    rd = RunDir.create(tmp_path / "run", "", {})
    stage.store(rd, stage.key(inputs), artifact)
    out = io.StringIO()
    with Reporter(stream=out) as rep:
        ctx = StageContext(rd, rep)
        got = run_stage(stage, inputs, ctx)
    assert out.getvalue() == f"[{name}] {stage.title}: cached\n"
    assert ctx.seconds == {name: 0.0}
    assert_equal_artifacts(name, artifact, got)


# ---------------------------------------------------------------------------------------------------
# What a key covers besides its typed inputs
# ---------------------------------------------------------------------------------------------------


def test_code_digest_follows_the_source() -> None:
    a = code_digest("bounds/stage.py")
    assert a == code_digest("bounds/stage.py") and len(a) == 16
    assert a != code_digest("bounds/crown.py")
    assert code_digest("synthesis") != code_digest("spec")  # folders: every .py file in them
    with pytest.raises(ValueError, match="does not exist"):
        code_digest("bounds/no_such_module.py")  # a renamed module must not silently drop out of a key


def test_the_learn_key_covers_the_system_file_and_a_pretrained_model(tmp_path: Path) -> None:
    """Stage keys hash contents, not names: editing models/<system>.py, or re-training the pretrained model
    at the same path, gives a new learning key (so the model and every bound downstream are recomputed)."""
    _learn_key = LearnStage().key

    (tmp_path / "models").mkdir()
    (tmp_path / "specs").mkdir()
    system = tmp_path / "models" / "sys2d.py"
    shutil.copy(ROOT / "models" / "sys2d.py", system)
    shutil.copytree(ROOT / "models" / "sys2d_s-dkl", tmp_path / "models" / "sys2d_s-dkl")
    text = (ROOT / "specs" / "sys2d_phi2_pretrained.toml").read_text()
    spec = tmp_path / "specs" / "t.toml"
    spec.write_text(text)
    task = load_task(spec)
    assert task.model.pretrained, "the pretrained spec must name a model directory"
    key0 = _learn_key(task)
    assert _learn_key(load_task(spec)) == key0  # deterministic
    system.write_text(system.read_text() + "\n# edited\n")
    key1 = _learn_key(load_task(spec))
    assert key1 != key0
    pre = Path(task.model.pretrained)
    pre = pre if pre.is_absolute() else spec.parent / pre
    victim = next(f for f in sorted(pre.rglob("*")) if f.is_file())
    victim.write_bytes(victim.read_bytes() + b" ")
    assert _learn_key(load_task(spec)) != key1
