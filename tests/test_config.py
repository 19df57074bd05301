"""Task files: the benchmark specs load, and every malformed task gets a clear ConfigError."""

from pathlib import Path

import numpy as np
import pytest

from dkl2prism.config import load_task
from dkl2prism.errors import ConfigError
from tests.paths import FIXTURES, ROOT

BASE = """
name = "t"
system = "sys2d"
formula = "G(!b) & F(a)"
seed = 0

[regions]
b = [[[-1.0, -0.5], [-1.0, -0.5]]]
a = [[[0.5, 1.0], [0.5, 1.0]]]

[data]
n_per_action = 200
n_pred = 50

[model]
kind = "gp"

[abstraction]
grid_step = [0.25, 0.25]
"""


def write(tmp_path: Path, text: str) -> Path:
    d = tmp_path / "specs"
    d.mkdir(exist_ok=True)
    p = d / "task.toml"
    p.write_text(text)
    # the system name resolves against ../models/ of the task file
    (tmp_path / "models").mkdir(exist_ok=True)
    for f in ("sys2d.py",):
        (tmp_path / "models" / f).write_text((ROOT / "models" / f).read_text())
    return p


@pytest.mark.parametrize("name", ["sys2d_phi2", "dubins_phi1", "sys5d_phi1"])
def test_benchmark_specs_load(name):
    t = load_task(ROOT / "specs" / f"{name}.toml")
    assert t.system.has_simulator
    assert t.grid_step.shape == (t.system.dim,)


def test_dubins_counts():
    from dkl2prism.partition import grid_partition

    t = load_task(ROOT / "specs" / "dubins_phi1.toml")
    P = grid_partition(t.system.state_space, t.grid_step, t.regions)
    assert P.n_cells == 25_600
    free = int((P.label < 0).sum())
    assert free + 2 == 20_482  # merged b and a: the paper's state count


def test_base_loads(tmp_path):
    t = load_task(write(tmp_path, BASE))
    assert t.model.kind == "gp" and t.data.n_pred == 50
    np.testing.assert_allclose(t.grid_step, [0.25, 0.25])


BAD = [
    ("toml syntax", BASE.replace('seed = 0', 'seed = = 0'), "TOML syntax error"),
    ("unknown top key", "formla = 'x'\n" + BASE, "did you mean 'formula'"),
    ("unknown model key", BASE.replace('kind = "gp"', 'kind = "gp"\nhiden = [3]'), "did you mean 'hidden'"),
    ("wrong type", BASE.replace("n_pred = 50", 'n_pred = "fifty"'), "'data.n_pred' must be an integer"),
    ("missing formula", BASE.replace('formula = "G(!b) & F(a)"\n', ""), "missing required key 'formula'"),
    ("missing regions", BASE.split("[regions]")[0] + "[model]\nkind='gp'\n", "missing required key 'regions'"),
    ("grid not dividing", BASE.replace("[0.25, 0.25]", "[0.3, 0.25]"), "does not divide X"),
    ("region outside X", BASE.replace("[[0.5, 1.0], [0.5, 1.0]]", "[[0.5, 3.0], [0.5, 1.0]]"), "not inside X"),
    ("overlap", BASE.replace("[[0.5, 1.0], [0.5, 1.0]]", "[[-0.75, 1.0], [-0.75, 1.0]]"), "overlap"),
    ("not aligned", BASE.replace("[[0.5, 1.0], [0.5, 1.0]]", "[[0.55, 1.0], [0.5, 1.0]]"), "not on the grid"),
    ("unknown system", BASE.replace('system = "sys2d"', 'system = "sys9d"'), "unknown system 'sys9d'"),
    ("unknown model kind", BASE.replace('kind = "gp"', 'kind = "sdkl"'), "unknown model kind 'sdkl'"),
    ("n_pred > n", BASE.replace("n_pred = 50", "n_pred = 500"), "exceeds data.n_per_action"),
    ("bad region shape", BASE.replace("[[[0.5, 1.0], [0.5, 1.0]]]", "[[[0.5, 1.0]]]"), "must be 2 intervals"),
    ("empty box", BASE.replace("[[0.5, 1.0], [0.5, 1.0]]", "[[1.0, 0.5], [0.5, 1.0]]"), "lower bounds must be below"),
    ("bad region name", BASE.replace("a = [[[0.5", "A = [[[0.5"), "lower-case identifier"),
    ("threshold", BASE + "\n[synthesis]\nthreshold = 1.5\n", "threshold must be in (0, 1]"),
    ("user system no data", BASE.replace('system = "sys2d"',
     'system = { lower = [-2.0, -2.0], upper = [2.0, 2.0], noise_var = [1e-4, 1e-4], actions = ["a"] }'),
     "needs data.file"),
    ("zero noise", BASE.replace('system = "sys2d"',
     'system = { lower = [-2.0, -2.0], upper = [2.0, 2.0], noise_var = [0.0, 1e-4], actions = ["a"] }')
     .replace("n_pred = 50", 'n_pred = 50\nfile = "d.csv"'), "noise variances must be positive"),
    ("negative noise", BASE.replace('system = "sys2d"',
     'system = { lower = [-2.0, -2.0], upper = [2.0, 2.0], noise_var = [-1e-4, 1e-4], actions = ["a"] }')
     .replace("n_pred = 50", 'n_pred = 50\nfile = "d.csv"'), "noise variances must be positive"),
    ("negative step", BASE.replace("[0.25, 0.25]", "[-0.25, 0.25]"), "grid_step must be positive"),
]


@pytest.mark.parametrize("case,text,message", BAD, ids=[b[0] for b in BAD])
def test_bad_task(tmp_path, case, text, message):
    with pytest.raises(ConfigError) as e:
        load_task(write(tmp_path, text))
    assert message in str(e.value), str(e.value)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_task(tmp_path / "nope.toml")


# ---------------------------------------------------------------------------------------------------
# Problem, Method and Task built in Python; the task file Task.to_toml writes


def sys2d_system():
    from dkl2prism.systems import load_system

    return load_system(ROOT / "models" / "sys2d.py")


def numbers_system(name="mine"):
    from dkl2prism.systems import Box, System

    return System(name=name, state_space=Box(np.array([-2.0, -2.0]), np.array([2.0, 2.0])),
                  action_names=("left", "right"), noise_var=np.array([1e-4, 2e-4]))


def box(lo, hi):
    from dkl2prism.systems import Box

    return Box(np.array(lo, dtype=float), np.array(hi, dtype=float))


def python_task(system=None, **method):
    from dkl2prism import Method, Problem, Task

    problem = Problem(system=system or sys2d_system(), formula="G(!b) & F(a)",
                      regions={"b": (box([-1.0, -1.0], [-0.5, -0.5]),),
                               "a": (box([0.5, 0.5], [1.0, 1.0]), box([-2.0, 1.5], [-1.5, 2.0]))})
    return Task(name="from_python", problem=problem, method=Method(**method))


def reloaded(task, tmp_path):
    """``task`` written by to_toml() into a folder of its own and read back."""
    d = tmp_path / "elsewhere"
    d.mkdir(exist_ok=True)
    (d / "task.toml").write_text(task.to_toml())
    return load_task(d / "task.toml")


def test_task_built_in_python_reads_back_equal(tmp_path):
    from dkl2prism.config import AbstractionConfig, DataConfig, ModelConfig, RefineConfig, SynthesisConfig

    task = python_task(seed=7, data=DataConfig(n_per_action=300, n_pred=40, n_holdout=50),
                       model=ModelConfig(kind="f-dkl", hidden=[16, 8], networks="per_output", lr=1),
                       abstraction=AbstractionConfig(grid_step=(0.25, 0.5), relax_split=(2, 1)),
                       synthesis=SynthesisConfig(threshold=0.9, engine="storm", no_guarantee_action="lowest"),
                       refine=RefineConfig(rounds=2, count=17, look_ahead=True))
    assert task.model.hidden == (16, 8) and task.model.lr == 1.0  # lists as tuples, integers as floats
    assert task.system is task.problem.system and task.seed == 7 and task.refine.count == 17
    back = reloaded(task, tmp_path)
    assert back == task and back.method == task.method and back.problem == task.problem
    assert back.source.endswith("task.toml") and task.source == ""
    assert back.to_toml() == task.to_toml()


def test_default_method_reads_back_equal(tmp_path):
    task = python_task()
    assert reloaded(task, tmp_path) == task
    assert "[refine]\nrounds = 0\ncount = 200" in task.to_toml()  # every setting is written, defaults too


def test_system_given_by_numbers_reads_back_equal(tmp_path):
    from dkl2prism.config import AbstractionConfig, DataConfig

    data = FIXTURES / "tiny_data.csv"
    system = numbers_system("mine, \"quoted\" ü")  # strings are escaped as TOML needs
    task = python_task(system, data=DataConfig(file=str(data), n_per_action=60, n_pred=30),
                       abstraction=AbstractionConfig(grid_step=(0.5, 0.5)))
    back = reloaded(task, tmp_path)
    assert back == task and back.system.name == system.name and not back.system.has_simulator
    assert back.data_path() == data


def test_relative_paths_are_written_absolute(tmp_path):
    """A task file's relative data file and pretrained model still name the same files from elsewhere."""
    original = load_task(FIXTURES / "tiny_data.toml")
    back = reloaded(original, tmp_path)
    assert Path(back.data.file).is_absolute() and back.data_path() == (FIXTURES / "tiny_data.csv").resolve()
    assert back.problem == original.problem and back.method.model == original.method.model
    pre = load_task(ROOT / "specs" / "sys2d_phi2_pretrained.toml")
    back = reloaded(pre, tmp_path)
    assert Path(back.model.pretrained) == (ROOT / "models" / "sys2d_s-dkl").resolve()
    assert back.problem == pre.problem


@pytest.mark.parametrize("name", ["sys2d_phi2", "dubins_phi1", "sys5d_phi1"])
def test_benchmark_specs_read_back_equal(tmp_path, name):
    t = load_task(ROOT / "specs" / f"{name}.toml")
    assert reloaded(t, tmp_path) == t


def test_simulator_without_system_file_is_written_by_its_numbers(tmp_path):
    import dataclasses

    system = dataclasses.replace(sys2d_system(), source="")  # as if built in Python
    text = python_task(system).to_toml()
    assert "not written here" in text and "[system]" in text
    with pytest.raises(ConfigError, match="needs data.file"):
        reloaded(python_task(system), tmp_path)


def test_problem_checks_itself():
    from dkl2prism import Problem

    s = sys2d_system()
    a = (box([0.5, 0.5], [1.0, 1.0]),)
    Problem(s, "F(a)", {"a": [box([0.5, 0.5], [1.0, 1.0])]})  # a list of boxes is fine
    for formula, regions, message in [
        ("", {"a": a}, "non-empty LTLf string"),
        (3, {"a": a}, "non-empty LTLf string"),
        ("F(a)", {}, "mapping each proposition"),
        ("F(A)", {"A": a}, "lower-case identifier"),
        ("F(a)", {"a": ()}, "non-empty list of boxes"),
        ("F(a)", {"a": ([[0.5, 1.0], [0.5, 1.0]],)}, r"regions.a\[0\] must be a Box"),
        ("F(a)", {"a": (box([0.5], [1.0]),)}, "has dimension 1, X has dimension 2"),
        ("F(a)", {"a": (box([0.5, 0.5], [3.0, 1.0]),)}, "not inside X"),
        ("F(a)", {"a": a, "b": (box([0.0, 0.0], [0.75, 0.75]),)}, "overlap"),
    ]:
        with pytest.raises(ConfigError, match=message):
            Problem(s, formula, regions)


def test_task_cross_checks_in_the_constructor():
    from dkl2prism.config import AbstractionConfig

    with pytest.raises(ConfigError, match="does not divide X"):
        python_task(abstraction=AbstractionConfig(grid_step=(0.3, 0.25)))
    with pytest.raises(ConfigError, match="not on the grid"):
        python_task(abstraction=AbstractionConfig(grid_step=(1.0, 1.0)))
    with pytest.raises(ConfigError, match="2 entries|1 entries"):
        python_task(abstraction=AbstractionConfig(relax_split=(2,)))
    with pytest.raises(ConfigError, match="needs data.file"):
        python_task(numbers_system(), abstraction=AbstractionConfig(grid_step=(0.5, 0.5)))
    with pytest.raises(ConfigError, match="'seed' must be an integer"):
        python_task(seed=True)
    with pytest.raises(ConfigError, match="Method.model must be a ModelConfig"):
        python_task(model={"kind": "gp"})
    import dataclasses

    with pytest.raises(ConfigError, match="'name' must be a non-empty string"):
        dataclasses.replace(python_task(), name="")


def test_invalid_values_raise_from_the_constructors():
    from dkl2prism.config import DataConfig, ModelConfig, RefineConfig, SynthesisConfig

    task = python_task()
    with pytest.raises(ConfigError, match=r"refine.rounds must be ≥ 0 and refine.count > 0, got rounds = -1"):
        task.with_refinement(-1, 0)
    assert task.with_refinement(3, None).refine == RefineConfig(rounds=3, count=200)
    with pytest.raises(ConfigError, match=r"synthesis.threshold must be in \(0, 1\], got 0"):
        SynthesisConfig(threshold=0)
    with pytest.raises(ConfigError, match=r"synthesis.engine must be one of 'certified', 'storm', got 'x'"):
        SynthesisConfig(engine="x")
    with pytest.raises(ConfigError, match=r"unknown model kind 's-dlk' \(did you mean 's-dkl'\?\); choose from gp,"):
        ModelConfig(kind="s-dlk")
    with pytest.raises(ConfigError, match=r"unknown model kind 's-dlk' \(did you mean 's-dkl'\?\)"):
        task.with_model_kind("s-dlk")
    assert task.with_model_kind("gp").model.kind == "gp"
    with pytest.raises(ConfigError, match="exceeds data.n_per_action"):
        DataConfig(n_per_action=10, n_pred=20)
    with pytest.raises(ConfigError, match="'data.n_pred' must be an integer, got str"):
        DataConfig(n_pred="5")
    with pytest.raises(ConfigError, match="synthesis.storm_precision must be in"):
        SynthesisConfig(storm_precision=1.0)


def test_compute_settings_are_checked_and_read_back(tmp_path):
    """[compute]: 'none' (default), 'local' or a scheduler address; workers ≥ 1; device cpu or cuda. A task
    file's [compute] reads back equal through Task.to_toml."""
    from dkl2prism.config import ComputeConfig

    assert not ComputeConfig().uses_dask and ComputeConfig().device == "cpu"
    for scheduler in ("local", "tcp://10.0.0.5:8786", "scheduler.example:8786", "tls://[::1]:8786"):
        assert ComputeConfig(scheduler=scheduler).uses_dask
    with pytest.raises(ConfigError, match=r"compute.scheduler must be 'none', 'local' or a Dask scheduler address"):
        ComputeConfig(scheduler="lokal")
    with pytest.raises(ConfigError, match=r"compute.workers must be ≥ 1, got 0"):
        ComputeConfig(workers=0)
    with pytest.raises(ConfigError, match=r"compute.device must be one of 'cpu', 'cuda', got 'gpu'"):
        ComputeConfig(device="gpu")
    task = python_task()
    assert task.with_compute(workers=3).compute == ComputeConfig(scheduler="local", workers=3)
    assert task.with_compute(scheduler="tcp://h:1", workers=3).compute.scheduler == "tcp://h:1"
    path = write(tmp_path, BASE + '\n[compute]\nscheduler = "local"\nworkers = 2\ndevice = "cuda"\n')
    loaded = load_task(path)
    assert loaded.compute == ComputeConfig(scheduler="local", workers=2, device="cuda")
    again = tmp_path / "again.toml"
    again.write_text(loaded.to_toml())
    assert load_task(again) == loaded
    with pytest.raises(ConfigError, match=r"unknown key 'worker' in \[compute\] \(did you mean 'workers'\?\)"):
        load_task(write(tmp_path, BASE + "\n[compute]\nworker = 2\n"))


LITERALS = [
    ("model", "networks", "separate", r"model.networks must be one of 'shared', 'per_output', got 'separate'"),
    ("synthesis", "engine", "certifed", r"one of 'certified', 'storm', got 'certifed' \(did you mean 'certified'\?\)"),
    ("synthesis", "no_guarantee_action", "highest", r"synthesis.no_guarantee_action must be one of 'storm', 'lowest'"),
    ("synthesis", "engine", 3, r"synthesis.engine must be one of 'certified', 'storm', got 3"),
    ("model", "kind", "s-dlk", r"model.kind: unknown model kind 's-dlk' \(did you mean 's-dkl'\?\); choose from gp, "
                               r"nngp, nngp-l, f-dkl, f-dkl-l, s-dkl, s-dkl-l"),
]


@pytest.mark.parametrize("section,key,value,message", LITERALS, ids=[f"{s}.{k}={v}" for s, k, v, _ in LITERALS])
def test_choice_fields_name_their_choices(tmp_path, section, key, value, message):
    """The Literal fields of a task file: a value outside the choices names them (and the closest one)."""
    setting = f"{key} = {value}" if isinstance(value, int) else f'{key} = "{value}"'
    text = BASE.replace('kind = "gp"', setting) if section == "model" else BASE + f"\n[{section}]\n{setting}\n"
    with pytest.raises(ConfigError, match=message):
        load_task(write(tmp_path, text))
