"""`dkl2prism explain` / `run --explain`: Q^? decomposed by cause (dkl2prism/explain.py).

The point chain's masses against scipy's normal CDF on hand-picked entries; the point IMDP's rows are
distributions; on a finished tiny run (one refinement round) the strategy's point-chain value lies in
[p̌, p̂] at every cell (the point distribution is one that nature may pick: the mean and variance at the
centre lie in the cell's bounds, and the intervals contain every such mass), each undecided cell has exactly
one first cause, and the first-cause shares add up to Q^?. Bad input: a clear error, nothing written.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import norm

from dkl2prism.cli import EXIT_BAD_INPUT, main
from tests.paths import TINY


@pytest.fixture(scope="module")
def refined_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("explain") / "tiny"
    assert main(["--quiet", "run", str(TINY), "--out", str(out), "--no-plots", "--refine-rounds", "1",
                 "--refine-count", "6", "--explain"]) == 0
    return out


def test_run_explain_writes_the_decomposition(refined_run: Path) -> None:
    from dkl2prism.explain import CAUSES

    r = json.loads((refined_run / "explain.json").read_text())
    summary = json.loads((refined_run / "summary.json").read_text())
    assert r["cells"] == summary["final"]["cells"]
    assert r["q_maybe"] == pytest.approx(summary["final"]["q_maybe"], abs=1e-12)
    assert set(r["causes"]) == set(CAUSES) and r["order"] == list(CAUSES)
    assert sum(c["first_cells"] for c in r["causes"].values()) == r["undecided_cells"]
    assert sum(c["first_share"] for c in r["causes"].values()) == pytest.approx(r["q_maybe"], abs=1e-12)
    for c in r["causes"].values():
        assert c["first_cells"] <= c["any_cells"] <= r["undecided_cells"]
    assert r["point_value_within_bounds"] == 1.0


def test_the_point_value_lies_between_the_bounds(refined_run: Path) -> None:
    from dkl2prism.explain import explain_run

    x = explain_run(refined_run)
    assert x.undecided.sum() == json.loads((refined_run / "explain.json").read_text())["undecided_cells"]
    assert np.all(x.point_value >= x.p_lo - 1e-6) and np.all(x.point_value <= x.p_hi + 1e-6)
    assert np.all((x.first >= 0) == x.undecided)


def test_explain_command_prints_the_table_and_a_plot(refined_run: Path, capsys: pytest.CaptureFixture[str],
                                                     tmp_path: Path) -> None:
    assert main(["explain", str(refined_run), "--json", str(tmp_path / "x.json")]) == 0
    out = capsys.readouterr().out
    assert "cells are undecided" in out and "nature's freedom" in out and "an estimate, not a bound" in out
    assert (refined_run / "explain.png").stat().st_size > 0
    assert json.loads((tmp_path / "x.json").read_text()) == json.loads((refined_run / "explain.json").read_text())


def test_point_masses_are_products_of_normal_masses() -> None:
    """Two cells in 2D, one action: the masses of row (cell 0, a) against scipy.stats.norm by hand."""
    from dkl2prism.explain import point_imdp, point_masses
    from dkl2prism.imdp import IMDP

    lower = np.array([[0.0, 0.0], [1.0, 0.0]])
    upper = np.array([[1.0, 1.0], [2.0, 1.0]])
    # rows: cell 0 → {0, 1, outside}; cell 1 → {0, 1} (no special entry: renormalised); outside absorbing
    imdp = IMDP(3, ("a",), np.array([0, 1, 2, 3]), np.array([0, 0, -1]), np.array([0, 3, 5, 6]),
                np.array([0, 1, 2, 0, 1, 2]), np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
                np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0]), (), (), 2, {"outside": 2}, lower, upper)

    class Model:
        def predict(self, x: np.ndarray, a: int) -> tuple[np.ndarray, np.ndarray]:
            return np.array([[0.8, 0.5], [1.5, 0.4]]), np.array([[0.01, 0.02], [0.03, 0.0]])

    noise = np.array([0.04, 0.01])
    mass = point_masses(imdp, Model(), noise, 0.5 * (lower + upper))
    s0 = np.sqrt(np.array([0.05, 0.03]))
    m0 = np.array([0.8, 0.5])

    def cell_mass(lo: np.ndarray, hi: np.ndarray, m: np.ndarray, s: np.ndarray) -> float:
        return float(np.prod(norm.cdf((hi - m) / s) - norm.cdf((lo - m) / s)))

    assert mass[0] == pytest.approx(cell_mass(lower[0], upper[0], m0, s0), rel=1e-12)
    assert mass[1] == pytest.approx(cell_mass(lower[1], upper[1], m0, s0), rel=1e-12)
    assert mass[2] == 0.0 and mass[5] == 0.0  # special states and sink rows carry no point mass
    s1 = np.sqrt(np.array([0.07, 0.01]))
    assert mass[4] == pytest.approx(cell_mass(lower[1], upper[1], np.array([1.5, 0.4]), s1), rel=1e-12)
    point = point_imdp(imdp, mass)  # its constructor checks that every row admits a distribution
    assert point.lo[2] == 0.0 and point.hi[2] == 1.0  # the mass left over goes to outside
    assert point.lo[3] + point.lo[4] <= 1.0 <= point.hi[3] + point.hi[4]  # renormalised row
    assert point.hi[3] / point.hi[4] == pytest.approx(mass[3] / mass[4], rel=1e-12)


def test_explain_of_a_directory_that_is_no_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "notes.txt").write_text("x")
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main(["explain", str(tmp_path)]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == before
