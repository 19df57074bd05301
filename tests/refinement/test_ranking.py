"""The split-dimension rule of refinement: split across the direction in which the neighbours' values change."""

from types import SimpleNamespace

import numpy as np

from dkl2prism.partition import grid_partition
from dkl2prism.refinement import choose_split_dims, value_change
from dkl2prism.systems import Box


class _Tables:
    def __init__(self, p_lo: np.ndarray, p_hi: np.ndarray) -> None:
        self.p_lo, self.p_hi = p_lo, p_hi

    def cell_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.p_lo, self.p_hi


def _round(values_of_centre, step=(1.0, 1.0, 1.0)):  # noqa: ANN001, ANN202
    P = grid_partition(Box(np.zeros(3), np.array([4.0, 4.0, 4.0])), np.asarray(step), {})
    v = values_of_centre(P.centers)
    return SimpleNamespace(partition=P, tables=_Tables(v, v.copy()), relaxations=None)


def test_value_change_hand_checked() -> None:
    # v = p̌ + p̂ = 2·(0.1·x1 + 0.2·x2): neighbours one cell away differ by 0.2 in x1, 0.4 in x2, 0 in x3
    r = _round(lambda c: 0.1 * c[:, 0] + 0.2 * c[:, 1])
    P = r.partition
    cells = np.arange(P.n_cells)
    g = value_change(r, cells)
    np.testing.assert_allclose(g[:, 0], 0.2, atol=1e-12)  # border cells: their one inner side
    np.testing.assert_allclose(g[:, 1], 0.4, atol=1e-12)
    np.testing.assert_allclose(g[:, 2], 0.0, atol=1e-12)
    assert np.all(choose_split_dims(r, cells) == 1)


def test_split_dim_follows_the_boundary() -> None:
    # a satisfaction boundary at x3 = 2: cells next to it are split in x3; the rest in x1 (fallback: widest
    # side relative to the grid step, all equal → the first dimension)
    r = _round(lambda c: (c[:, 2] > 2.0).astype(float))
    P = r.partition
    cells = np.arange(P.n_cells)
    dims = choose_split_dims(r, cells)
    near = np.abs(P.centers[:, 2] - 2.0) < 1.0
    assert np.all(dims[near] == 2)
    assert np.all(dims[~near] == 0)
    assert choose_split_dims(r, np.zeros(0, np.int64)).shape == (0,)


def test_nan_values_and_refined_neighbours() -> None:
    r = _round(lambda c: np.where(c[:, 0] < 1.0, np.nan, c[:, 1] / 4.0))
    P = r.partition
    new, parent = P.split(np.array([5]), np.array([1]))  # a refined neighbour is located all the same
    r2 = SimpleNamespace(partition=new, tables=_Tables(r.tables.p_lo[parent], r.tables.p_hi[parent]),
                         relaxations=None)
    g = value_change(r2, np.arange(new.n_cells))
    assert np.all(np.isfinite(g)) and np.all(g >= 0)


def _imdp(rows: list[tuple[int, list[tuple[int, float, float]]]], n_cells: int) -> SimpleNamespace:
    """A hand-made IMDP: rows (state, [(successor, P̌, P̂), ...]); state n_cells is the outside sink."""
    row_ptr = np.cumsum([0] + [len(r[1]) for r in rows])
    return SimpleNamespace(
        n_cells=n_cells, n_states=n_cells + 1, n_rows=len(rows), row_ptr=row_ptr,
        row_state=np.array([r[0] for r in rows]), col=np.array([e[0] for r in rows for e in r[1]]),
        lo=np.array([e[1] for r in rows for e in r[1]]), hi=np.array([e[2] for r in rows for e in r[1]]),
    )


def test_locally_decidable_hand_checked() -> None:
    from dkl2prism.refinement import beta_scores, locally_decidable

    # cell 0 yes, cell 1 no, cells 2..4 undecided; threshold 0.9
    p_lo = np.array([0.95, 0.0, 0.3, 0.3, 0.3])
    p_hi = np.array([1.0, 0.5, 1.0, 1.0, 1.0])
    rows = [
        (0, [(0, 1.0, 1.0)]), (1, [(1, 1.0, 1.0)]),
        # cell 2: one action may send up to 0.95 into yes cell 0 (1 − 0.05 into cell 3) → can turn yes
        (2, [(0, 0.2, 0.97), (3, 0.05, 0.8)]), (2, [(3, 0.5, 1.0)]),
        # cell 3: at most 0.85 into yes (1 − P̌ elsewhere = 0.85) → not yes; at least 0.5 into not-no → not no
        (3, [(0, 0.1, 0.9), (4, 0.15, 0.9)]),
        # cell 4: into not-no cells (2 and the sink 5) at least max(0.1 + 0.1, 1 − 0.8) = 0.2 < 0.9 → can
        # turn no
        (4, [(1, 0.7, 0.8), (2, 0.1, 0.2), (5, 0.1, 0.2)]),
        (5, [(5, 1.0, 1.0)]),
    ]
    r = SimpleNamespace(imdp=_imdp(rows, 5), tables=_Tables(p_lo, p_hi))
    assert locally_decidable(r, 0.9).tolist() == [True, True, True, False, True]
    beta = beta_scores(SimpleNamespace(imdp=r.imdp, tables=r.tables), 0.9)
    assert beta[0] == 0.0 and beta[1] == 0.0  # decided
    assert beta[2] > beta[3] and beta[4] > beta[3] > 0.0  # decidable first
