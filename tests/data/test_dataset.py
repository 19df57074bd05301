"""Data files and arrays: good ones load, bad ones get a DataError naming file, row and column."""

from pathlib import Path

import numpy as np
import pytest

from dkl2prism.data import Dataset, load_data_file, simulate, split_for_task
from dkl2prism.errors import DataError
from dkl2prism.systems import load_system
from tests.paths import ROOT

SYS2D = load_system(ROOT / "models" / "sys2d.py")


def test_simulate_deterministic_and_in_X():
    a = simulate(SYS2D, 50, seed=3)
    b = simulate(SYS2D, 50, seed=3)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.y, b.y)
    assert a.x.shape == (200, 2) and np.bincount(a.u).tolist() == [50] * 4
    assert SYS2D.state_space.contains(a.x).all()
    # y - f(x) is the noise: variance 1e-4
    res = a.y[a.u == 0] - SYS2D.mean_step(a.x[a.u == 0], 0)
    assert 0.3e-4 < res.var() < 3e-4


def test_split_sizes():
    d = simulate(SYS2D, 300, seed=0)
    d_a, d_pred, d_hold = split_for_task(d, 200, 50, 100, seed=0)
    assert np.bincount(d_a.u).tolist() == [200] * 4
    assert np.bincount(d_pred.u).tolist() == [50] * 4
    assert np.bincount(d_hold.u).tolist() == [100] * 4
    # D_pred ⊂ D_a, held-out disjoint from D_a
    rows_a = {tuple(r) for r in d_a.x}
    assert all(tuple(r) in rows_a for r in d_pred.x)
    assert not any(tuple(r) in rows_a for r in d_hold.x)


def _csv(tmp_path: Path, rows: list[str], header: bool = True) -> Path:
    p = tmp_path / "data.csv"
    p.write_text(("x1,x2,u,y1,y2\n" if header else "") + "\n".join(rows) + "\n")
    return p


def test_csv_roundtrip(tmp_path):
    d = simulate(SYS2D, 30, seed=1)
    rows = [",".join(map(repr, map(float, [*x, int(u), *y]))) for x, u, y in zip(d.x, d.u, d.y)]
    got = load_data_file(_csv(tmp_path, rows), 2)
    np.testing.assert_array_equal(got.x, d.x)
    np.testing.assert_array_equal(got.u, d.u)
    got.check_against(SYS2D, 30)


def test_npz(tmp_path):
    d = simulate(SYS2D, 30, seed=1)
    p = tmp_path / "d.npz"
    np.savez(p, x=d.x, u=d.u, x_next=d.y)
    got = load_data_file(p, 2)
    np.testing.assert_array_equal(got.y, d.y)


BAD_CSV = [
    ("nan", ["0.1,0.2,0,0.3,0.1", "0.1,0.2,0,0.3,nan"], "row 3 (line 3 of the file, header included), column 5 is NaN"),
    ("inf", ["0.1,inf,0,0.3,0.2"], "row 2 (line 2 of the file, header included), column 2 is NaN or infinite"),
    ("columns", ["0.1,0.2,0,0.3"], "row 2 has 4 columns, expected 5"),
    ("not a number", ["0.1,abc,0,0.3,0.2"], "row 2, column 2 is not a number"),
    ("fractional action", ["0.1,0.2,0.5,0.3,0.2"], "action id at row 0"),
]


@pytest.mark.parametrize("case,rows,message", BAD_CSV, ids=[b[0] for b in BAD_CSV])
def test_bad_csv(tmp_path, case, rows, message):
    with pytest.raises(DataError) as e:
        load_data_file(_csv(tmp_path, rows), 2)
    assert message in str(e.value), str(e.value)
    assert "data.csv" in str(e.value)


def test_missing_file(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        load_data_file(tmp_path / "none.csv", 2)


def test_unreadable_format(tmp_path):
    p = tmp_path / "d.xlsx"
    p.write_bytes(b"\x00\x01")
    with pytest.raises(DataError, match="unreadable format"):
        load_data_file(p, 2)


def test_corrupt_npz(tmp_path):
    p = tmp_path / "d.npz"
    p.write_bytes(b"not a zip")
    with pytest.raises(DataError, match="cannot read as NPZ"):
        load_data_file(p, 2)


def test_npz_missing_arrays(tmp_path):
    p = tmp_path / "d.npz"
    np.savez(p, x=np.zeros((3, 2)))
    with pytest.raises(DataError, match="needs arrays 'x', 'u' and 'x_next'"):
        load_data_file(p, 2)


def test_unknown_action(tmp_path):
    d = Dataset(np.zeros((5, 2)), np.array([0, 1, 2, 3, 7]), np.zeros((5, 2)), source="f.csv")
    with pytest.raises(DataError, match="unknown action id 7 at row 4"):
        d.check_against(SYS2D, 1)


def test_too_few_points():
    d = simulate(SYS2D, 10, seed=0)
    with pytest.raises(DataError, match="fewer than data.n_pred = 20"):
        d.check_against(SYS2D, 20)


def test_all_outside():
    d = Dataset(np.full((8, 2), 5.0), np.arange(8) % 4, np.zeros((8, 2)), source="f.csv")
    with pytest.raises(DataError, match="all 8 points lie outside X"):
        d.check_against(SYS2D, 1)


def test_some_outside_warns():
    d = simulate(SYS2D, 10, seed=0)
    x = d.x.copy()
    x[:3] = 9.0
    with pytest.warns(UserWarning, match="3 of 40 points lie outside X"):
        Dataset(x, d.u, d.y, source="f.csv").check_against(SYS2D, 5)


def test_shape_errors():
    with pytest.raises(DataError, match="must both have shape"):
        Dataset(np.zeros((5, 2)), np.zeros(5, int), np.zeros((5, 3)))
    with pytest.raises(DataError, match="u must have shape"):
        Dataset(np.zeros((5, 2)), np.zeros(4, int), np.zeros((5, 2)))
