"""PRISM reads every IMDP file we export: integer ``.sta`` grid indices (or a ``cell`` index off the grid),
the exact boxes in the ``.cells.csv`` sidecar, and PRISM's values agree with Storm's on the same IMDP.

The PRISM tests skip (with the reason) where PRISM or Java is absent (tests/prism_cli.py)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from dkl2prism.abstraction import build_abstraction
from dkl2prism.bounds import PosteriorBounds
from dkl2prism.errors import ImdpError
from dkl2prism.imdp import IMDP
from dkl2prism.imdp.drn import write_drn
from dkl2prism.imdp.prism import GRID_TOLERANCE, box_grid, cells_path, grid_indices, read_prism, write_prism
from dkl2prism.partition import Partition, grid_partition
from dkl2prism.systems import Box
from tests.imdp.test_drn import assert_same_imdp, random_imdp
from tests.prism_cli import read_vector, results, run_prism

try:
    import stormpy
    import stormpy.io

    HAVE_STORM = True
except ImportError:  # pragma: no cover - stormpy is a dependency, but say why the test is skipped
    HAVE_STORM = False
needs_storm = pytest.mark.skipif(not HAVE_STORM, reason="stormpy is not installed")

# PRISM's value iteration for interval models needs an absolute stopping test to agree to 1e-8
PRECISE = ["-absolute", "-epsilon", "1e-10", "-maxiters", "10000000"]


def small_partition() -> Partition:
    """32 cells of 0.25 x 0.25 on X = [0, 1] x [0, 2]; 'goal' top right, 'bad' bottom left."""
    X = Box(np.array([0.0, 0.0]), np.array([1.0, 2.0]))
    regions: dict[str, tuple[Box, ...]] = {
        "goal": (Box(np.array([0.5, 1.0]), np.array([1.0, 2.0])),),
        "bad": (Box(np.array([0.0, 0.0]), np.array([0.25, 0.5])),),
    }
    return grid_partition(X, np.array([0.25, 0.25]), regions)


def refine(part: Partition, rng: np.random.Generator, rounds: int, per_round: int) -> Partition:
    """Halve random cells along random dimensions, ``rounds`` times: cells of several sizes."""
    for _ in range(rounds):
        cells = rng.choice(part.n_cells, size=min(per_round, part.n_cells), replace=False)
        part, _ = part.split(cells, rng.integers(0, part.dim, size=len(cells)))
    return part


def made_up_imdp(part: Partition, seed: int = 0, noise: float = 1e-2) -> IMDP:
    """The abstraction of a smooth made-up map with two actions (mean and variance boxes around it)."""
    rng = np.random.default_rng(seed)
    c = part.centers
    mean_lo = np.stack([c + 0.2 * np.cos(np.arange(part.dim) + a) - rng.uniform(0, 0.05, c.shape) for a in range(2)])
    mean_hi = mean_lo + rng.uniform(0, 0.05, mean_lo.shape)
    var_lo = noise * rng.uniform(0.0, 1.0, mean_lo.shape)
    var_hi = var_lo + noise * rng.uniform(0.0, 1.0, mean_lo.shape)
    bounds = PosteriorBounds(mean_lo, mean_hi, var_lo, var_hi)
    return build_abstraction(part, bounds, np.full(part.dim, noise), ["a", "b"], truncation=1e-6).imdp


def sta_table(path: Path) -> tuple[list[str], np.ndarray]:
    """(variable names, (S, 1 + m) int array of state index and values) of a .sta file."""
    lines = [line for line in path.read_text().splitlines() if line and not line.startswith("#")]
    names = lines[0].strip("()").split(",")
    rows = [line.replace(":", ",").replace("(", "").replace(")", "").split(",") for line in lines[1:]]
    return names, np.array(rows, dtype=np.int64)


# ---------------------------------------------------------------------------------------------------
# The grid indices (no PRISM needed)
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(6))
def test_refined_partitions_get_exact_grid_indices(tmp_path: Path, seed: int) -> None:
    # awkward base steps and origins (not exact in binary), then several rounds of halving
    rng = np.random.default_rng(seed)
    dim = 1 + seed % 3
    lower = rng.uniform(-3, 3, dim)
    step = rng.choice([0.1, 0.3, np.pi / 7, 0.125, 1 / 3], dim)
    shape = rng.integers(2, 6, dim)
    X = Box(lower, lower + step * shape)
    part = refine(grid_partition(X, step, {}), rng, rounds=4, per_round=5)
    origin_unit = box_grid(part.lower, part.upper)
    assert origin_unit is not None
    origin, unit = origin_unit
    depth = np.rint(np.log2(step / unit))
    assert np.allclose(unit * 2**depth, step, rtol=1e-12) and np.all(depth >= 0)  # unit = base step / 2^k
    assert np.array_equal(origin, X.lower)
    edges = grid_indices(part.lower, part.upper, origin, unit)
    assert edges is not None
    k_lo, k_hi = edges
    # exact: the integer boxes tile the integer grid of X (volumes add up, no box leaves it) ...
    span = np.rint((X.upper - X.lower) / unit).astype(np.int64)
    assert k_lo.min() == 0 and np.all(k_hi <= span) and int(np.prod(k_hi - k_lo, axis=1).sum()) == int(np.prod(span))
    # ... and every index maps back onto its edge
    assert np.all(np.abs(origin + k_lo * unit - part.lower) <= GRID_TOLERANCE * unit)
    assert np.all(np.abs(origin + k_hi * unit - part.upper) <= GRID_TOLERANCE * unit)
    # the file: these indices, and the sidecar gives the boxes back bit for bit
    m = made_up_imdp(part, seed) if dim < 3 else dataclasses.replace(
        random_imdp(n_cells=part.n_cells, dim=dim, seed=seed), cell_lower=part.lower, cell_upper=part.upper)
    write_prism(m, tmp_path / "m")
    names, table = sta_table(tmp_path / "m.sta")
    assert names == ["special"] + [f"x{d + 1}_{s}" for d in range(dim) for s in ("lo", "hi")]
    assert np.array_equal(table[: m.n_cells, 2::2], k_lo) and np.array_equal(table[: m.n_cells, 3::2], k_hi)
    assert_same_imdp(m, read_prism(tmp_path / "m"))


def test_grid_of_a_plain_grid_is_its_step() -> None:
    X = Box(np.array([-1.0, 0.0]), np.array([1.0, 0.7]))
    part = grid_partition(X, np.array([0.1, 0.1]), {})
    origin, unit = box_grid(part.lower, part.upper)  # type: ignore[misc]
    assert np.array_equal(origin, X.lower) and np.allclose(unit, 0.1, rtol=1e-15)


@pytest.mark.parametrize(
    "lower, upper",
    [
        ([[0.0], [1.0]], [[1.0], [1.3]]),  # widths 1 and 0.3: the edge 1.0 is not a multiple of 0.3
        ([[0.0], [1e-10]], [[1e-10], [1.0]]),  # 1e10 units: more than PRISM's 32-bit integers
        ([[0.0], [0.5]], [[0.5], [np.inf]]),
    ],
)
def test_boxes_off_a_common_grid_get_the_cell_variable(tmp_path: Path, lower: list, upper: list) -> None:
    lo, hi = np.array(lower), np.array(upper)
    assert box_grid(lo, hi) is None
    if np.isfinite(hi).all():
        m = dataclasses.replace(random_imdp(n_cells=2, n_actions=1, k=2, dim=1), cell_lower=lo, cell_upper=hi)
        write_prism(m, tmp_path / "m")
        assert (tmp_path / "m.sta").read_text() == "(special,cell)\n0:(0,0)\n1:(0,1)\n2:(1,0)\n3:(2,0)\n"
        assert (tmp_path / "m.cells.csv").read_text().splitlines()[1:3] == ["# origin none", "# unit none"]
        assert_same_imdp(m, read_prism(tmp_path / "m"))


def test_without_the_sidecar_boxes_come_from_the_grid_if_given(tmp_path: Path) -> None:
    part = refine(small_partition(), np.random.default_rng(3), rounds=2, per_round=4)
    m = made_up_imdp(part)
    write_prism(m, tmp_path / "m")
    origin, unit = box_grid(part.lower, part.upper)  # type: ignore[misc]
    cells_path(tmp_path / "m").unlink()
    assert read_prism(tmp_path / "m").cell_lower is None
    back = read_prism(tmp_path / "m", grid=(origin, unit))
    # dyadic edges of a binary-exact grid: origin + index * unit is exact here
    assert_same_imdp(m, back)
    with pytest.raises(ImdpError, match="grid=\\(origin, unit\\) needs 2 numbers each"):
        read_prism(tmp_path / "m", grid=(origin[:1], unit))


def test_export_without_boxes_removes_a_stale_sidecar(tmp_path: Path) -> None:
    m = made_up_imdp(small_partition())
    write_prism(m, tmp_path / "m")
    assert cells_path(tmp_path / "m").exists()
    bare = dataclasses.replace(m, cell_lower=None, cell_upper=None)
    assert len(write_prism(bare, tmp_path / "m")) == 3
    assert not cells_path(tmp_path / "m").exists()
    assert (tmp_path / "m.sta").read_text().startswith("(special,cell)\n")
    assert_same_imdp(bare, read_prism(tmp_path / "m"))


def test_a_sidecar_from_another_export_is_refused(tmp_path: Path) -> None:
    m = made_up_imdp(small_partition())
    write_prism(m, tmp_path / "m")
    shifted = dataclasses.replace(m, cell_lower=m.cell_lower[::-1].copy(), cell_upper=m.cell_upper[::-1].copy())
    write_prism(shifted, tmp_path / "other")
    cells_path(tmp_path / "other").replace(cells_path(tmp_path / "m"))
    with pytest.raises(ImdpError, match=r"m\.cells\.csv: line 5: the box of cell 0 is not at the grid indices"):
        read_prism(tmp_path / "m")
    off_grid = dataclasses.replace(m, cell_lower=m.cell_lower * 1.01, cell_upper=m.cell_upper * 1.01 + 0.001)
    write_prism(off_grid, tmp_path / "other")
    cells_path(tmp_path / "other").replace(cells_path(tmp_path / "m"))
    with pytest.raises(ImdpError, match="does not belong to .*the sidecar no grid"):
        read_prism(tmp_path / "m")
    write_prism(m, tmp_path / "m")
    lines = cells_path(tmp_path / "m").read_text().splitlines()
    cells_path(tmp_path / "m").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(ImdpError, match="31 box lines, but the .sta file has 32 cells"):
        read_prism(tmp_path / "m")


def test_sta_cell_variable_must_be_the_state_index(tmp_path: Path) -> None:
    write_prism(random_imdp(n_cells=4), tmp_path / "m")
    path = tmp_path / "m.sta"
    lines = path.read_text().splitlines()
    lines[2] = "1:(0,7)"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ImdpError, match=r"m\.sta: line 3: 'cell' must be the state index"):
        read_prism(tmp_path / "m")


# ---------------------------------------------------------------------------------------------------
# PRISM imports the files and agrees with Storm
# ---------------------------------------------------------------------------------------------------


def storm_values(imdp: IMDP, path: Path, prop: str, mode: str) -> np.ndarray:
    """Storm's per-state values of ``prop`` on the DRN of ``imdp``, nature resolving by ``mode``."""
    from dkl2prism.synthesis.storm import storm_environment

    model = stormpy.build_model_from_drn[stormpy.Interval](str(write_drn(imdp, path)),
                                                           options=stormpy.io.DirectEncodingParserOptions())
    res = stormpy.model_checking(model, stormpy.parse_properties(prop)[0], environment=storm_environment(1e-10),
                                 uncertainty_resolution_mode=getattr(stormpy.UncertaintyResolutionMode, mode))
    return np.array([res.get_value(s) for s in range(imdp.n_states)])


def prism_check(base: Path, prop: str, tmp_path: Path) -> tuple[np.ndarray, str]:
    """PRISM's per-state values of ``prop`` on ``base.tra,lab,sta`` (and the states it read, in a file)."""
    out = run_prism(["-importmodel", f"{base}.tra,lab,sta", "-pf", prop, *PRECISE,
                     "-exportvector", str(tmp_path / "values.txt"), "-exportstates", str(tmp_path / "states.txt")],
                    timeout=120)
    assert "Type:        IMDP" in out and results(out)
    return read_vector(tmp_path / "values.txt"), out


@needs_storm
@pytest.mark.parametrize(
    "refined, prism_prop, storm_prop, mode",
    [
        (False, 'Pmaxmax=? [ F "goal" ]', 'Pmax=? [ F "goal" ]', "MAXIMIZE"),
        (True, 'Pminmin=? [ !"bad" U "goal" ]', 'Pmin=? [ !"bad" U "goal" ]', "MINIMIZE"),
    ],
)
def test_prism_imports_our_files_and_agrees_with_storm(tmp_path: Path, refined: bool, prism_prop: str,
                                                        storm_prop: str, mode: str) -> None:
    part = small_partition()
    if refined:
        part = refine(part, np.random.default_rng(1), rounds=3, per_round=6)
        assert len(np.unique(np.round(part.volumes, 12))) >= 3  # cells of different sizes
    m = made_up_imdp(part, seed=int(refined))
    assert m.lo.min() > 0  # PRISM refuses lower bounds of 0
    write_prism(m, tmp_path / "m")
    values, _ = prism_check(tmp_path / "m", prism_prop, tmp_path)
    assert values.shape == (m.n_states,)
    storm = storm_values(m, tmp_path / "m.drn", storm_prop, mode)
    assert np.max(np.abs(values - storm)) <= 1e-8
    assert 0 < values[: m.n_cells].max() and values[m.n_cells :].tolist() == [0.0, 0.0]  # outside, truncated
    # the states PRISM read are our .sta, and they are the boxes on the grid
    names, exported = sta_table(tmp_path / "states.txt")
    names_ours, ours = sta_table(tmp_path / "m.sta")
    assert names == names_ours and np.array_equal(exported, ours)
    origin, unit = box_grid(m.cell_lower, m.cell_upper)  # type: ignore[arg-type, misc]
    lo, hi = origin + exported[: m.n_cells, 2::2] * unit, origin + exported[: m.n_cells, 3::2] * unit
    assert np.allclose(lo, m.cell_lower, atol=1e-12) and np.allclose(hi, m.cell_upper, atol=1e-12)


@needs_storm
def test_prism_robust_value_agrees_with_storm(tmp_path: Path) -> None:
    m = made_up_imdp(small_partition(), seed=2)
    assert m.n_states <= 50 and m.lo.min() > 0
    write_prism(m, tmp_path / "m")
    values, _ = prism_check(tmp_path / "m", 'Pmaxmin=? [ !"bad" U "goal" ]', tmp_path)
    storm = storm_values(m, tmp_path / "m.drn", 'Pmax=? [ !"bad" U "goal" ]', "ROBUST")
    assert np.max(np.abs(values - storm)) <= 1e-8
    assert 0.01 < values[: m.n_cells].max()  # a non-trivial robust value
