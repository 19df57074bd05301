"""Partitions: grid labels, point location on grids and refined partitions, controller tables."""


import numpy as np

from dkl2prism.config import load_task
from dkl2prism.partition import grid_partition
from tests.paths import ROOT


def _part():
    t = load_task(ROOT / "specs" / "sys2d_phi2.toml")
    return t, grid_partition(t.system.state_space, t.grid_step, t.regions)


def test_grid_labels_match_regions():
    t, P = _part()
    assert P.n_cells == 1024
    c = P.centers
    for r, name in enumerate(P.propositions):
        inside = np.zeros(P.n_cells, bool)
        for b in t.regions[name]:
            inside |= b.contains(c)
        np.testing.assert_array_equal(P.label == r, inside)


def test_locate_grid_and_refined():
    _, P = _part()
    rng = np.random.default_rng(0)
    x = rng.uniform(-2, 2, size=(200_000, 2))
    x[:4] = [[-2, -2], [2, 2], [2, -2], [0.0, 0.0]]  # corners and boundaries
    for part in (P, P.split(np.arange(0, P.n_cells, 2), np.arange(P.n_cells // 2) % 2)[0]):
        c = part.locate(x)
        assert np.all(part.lower[c] <= x) and np.all(part.upper[c] >= x)
    P2, parent = P.split(np.array([5, 9]), np.array([0, 1]))
    assert P2.n_cells == P.n_cells + 2
    np.testing.assert_array_equal(P2.label, P.label[parent])
    assert np.isclose(P2.volumes.sum(), 16.0)


def test_locate_outside_raises():
    import pytest

    from dkl2prism.errors import Dkl2PrismError

    _, P = _part()
    with pytest.raises(Dkl2PrismError, match="outside X"):
        P.locate(np.array([[3.0, 0.0]]))
