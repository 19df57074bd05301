"""Task files: the benchmark specs load, and every malformed task gets a clear ConfigError."""

from pathlib import Path

import numpy as np
import pytest

from dkl2prism.config import load_task
from dkl2prism.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]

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
