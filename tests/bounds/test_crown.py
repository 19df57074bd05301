"""CROWN relaxation (bounds/crown.py): soundness by sampling, exact small cases, cross-check with bound-propagation.

relax_network_split (a cell's CROWN lines with the output box tightened to the hull over sub-boxes):
soundness by sampling (sub-box cut points included), hand-checked cases, identity with relax_network for one
piece, tightness on wide boxes, the [abstraction] relax_split option and its cache key."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from dkl2prism.bounds import crown
from dkl2prism.bounds.crown import (
    LinearRelaxation,
    relax_network,
    relax_network_autolirpa,
    relax_network_split,
    split_boxes,
)
from dkl2prism.errors import ConfigError, DataError, Dkl2PrismError
from tests.paths import FIXTURES


def random_net(seed: int, widths: list[int]) -> nn.Sequential:
    torch.manual_seed(seed)
    layers: list[nn.Module] = []
    for a, b in zip(widths[:-1], widths[1:]):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers[:-1])


def random_boxes(rng: np.random.Generator, N: int, d: int) -> tuple[np.ndarray, np.ndarray]:
    lo = rng.uniform(-2.0, 2.0, (N, d))
    w = rng.uniform(0.0, 1.0, (N, d)) * rng.choice([1e-9, 1e-3, 0.1, 1.0], (N, 1))
    w[: N // 10] = 0.0  # degenerate boxes (points)
    w[N // 10 : N // 5, 0] = 1e-12  # thin in one direction
    return lo, lo + w


def check_sound(
    net: nn.Sequential, R: LinearRelaxation, lo: np.ndarray, hi: np.ndarray, S: int, seed: int
) -> int:
    """Number of sampled (point, output) pairs outside the linear bounds or the output box."""
    rng = np.random.default_rng(seed)
    N, d = lo.shape
    x = lo[:, None, :] + (hi - lo)[:, None, :] * rng.uniform(size=(N, S, d))
    x[:, 0], x[:, 1] = lo, hi  # corners
    with torch.no_grad():
        g = net.double()(torch.from_numpy(x)).numpy()  # float64 copy
    lin_lo = np.einsum("noi,nsi->nso", R.A_lo, x) + R.b_lo[:, None, :]
    lin_hi = np.einsum("noi,nsi->nso", R.A_hi, x) + R.b_hi[:, None, :]
    bad = (g < lin_lo) | (g > lin_hi) | (g < R.out_lo[:, None, :]) | (g > R.out_hi[:, None, :])
    return int(bad.sum())


@pytest.mark.parametrize("depth,width", [(1, 8), (2, 64), (3, 128), (2, 128)])
def test_sampled_points_inside_bounds(depth: int, width: int) -> None:
    rng = np.random.default_rng(depth * 1000 + width)
    d_in, d_out = 3, 2
    net = random_net(depth + width, [d_in] + [width] * depth + [d_out])
    lo, hi = random_boxes(rng, 250, d_in)
    R = relax_network(net, lo, hi)
    assert R.A_lo.shape == (250, d_out, d_in) and R.b_hi.shape == (250, d_out)
    assert np.all(R.out_lo <= R.out_hi)
    # 250 boxes x 200 points x 2 outputs = 1e5 checks per case
    assert check_sound(net, R, lo, hi, S=200, seed=depth) == 0
    # float32 evaluation of the original network also stays inside (docs/soundness.md §3: the margin)
    x = torch.from_numpy(0.5 * (lo + hi)).float()
    with torch.no_grad():
        g32 = random_net(depth + width, [d_in] + [width] * depth + [d_out])(x).double().numpy()
    assert np.all(g32 >= R.out_lo - 1e-5) and np.all(g32 <= R.out_hi + 1e-5)


@pytest.mark.slow
def test_sampled_points_inside_bounds_many() -> None:
    rng = np.random.default_rng(7)
    net = random_net(3, [3, 128, 128, 128, 3])
    lo, hi = random_boxes(rng, 1000, 3)
    R = relax_network(net, lo, hi, lower_slope="parallel")
    assert check_sound(net, R, lo, hi, S=400, seed=11) == 0  # 1.2e6 checks


def test_one_relu_exact() -> None:
    # g(x) = relu(x) on [-1, 3]: chord upper line 0.75 (x + 1); adaptive lower line x (since 3 >= 1).
    first, last = nn.Linear(1, 1), nn.Linear(1, 1)
    net = nn.Sequential(first, nn.ReLU(), last)
    with torch.no_grad():
        first.weight.fill_(1.0)
        first.bias.fill_(0.0)
        last.weight.fill_(1.0)
        last.bias.fill_(0.0)
    R = relax_network(net, np.array([[-1.0]]), np.array([[3.0]]))
    assert R.A_hi[0, 0, 0] == pytest.approx(0.75, abs=1e-12)
    assert R.b_hi[0, 0] == pytest.approx(0.75, abs=1e-8)
    assert R.A_lo[0, 0, 0] == pytest.approx(1.0, abs=1e-12)
    assert R.b_lo[0, 0] == pytest.approx(0.0, abs=1e-8)
    # output box: upper 3 from the chord at x = 3; lower from the line x at -1 is -1, but IBP gives 0
    assert R.out_hi[0, 0] == pytest.approx(3.0, abs=1e-8) and R.out_hi[0, 0] >= 3.0
    assert R.out_lo[0, 0] == pytest.approx(0.0, abs=1e-8) and R.out_lo[0, 0] <= 0.0
    # negative output weight: -relu(x) has upper line -x... and lower line -0.75 (x + 1)
    with torch.no_grad():
        last.weight.fill_(-1.0)
    R = relax_network(net, np.array([[-1.0]]), np.array([[3.0]]))
    assert R.A_lo[0, 0, 0] == pytest.approx(-0.75, abs=1e-12) and R.b_lo[0, 0] == pytest.approx(
        -0.75, abs=1e-8
    )
    assert R.out_lo[0, 0] == pytest.approx(-3.0, abs=1e-8) and R.out_hi[0, 0] == pytest.approx(0.0, abs=1e-8)


def test_linear_network_is_exact() -> None:
    first, second = nn.Linear(2, 3), nn.Linear(3, 2)
    net = nn.Sequential(first, second)
    lo, hi = np.array([[0.0, -1.0]]), np.array([[1.0, 2.0]])
    R = relax_network(net, lo, hi)
    W = (second.weight.double() @ first.weight.double()).detach().numpy()
    np.testing.assert_allclose(R.A_lo[0], W, atol=1e-12)
    np.testing.assert_allclose(R.A_hi[0], W, atol=1e-12)


def test_stable_relus_are_exact() -> None:
    # all pre-activations positive on the box: the relaxation is the affine map itself
    first = nn.Linear(2, 4)
    net = nn.Sequential(first, nn.ReLU(), nn.Linear(4, 1))
    with torch.no_grad():
        first.weight.copy_(torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [2.0, -1.0]]))
        first.bias.fill_(10.0)
    lo, hi = np.array([[0.0, 0.0]]), np.array([[1.0, 1.0]])
    R = relax_network(net, lo, hi)
    np.testing.assert_allclose(R.A_lo, R.A_hi, atol=1e-12)
    np.testing.assert_allclose(R.b_lo, R.b_hi, atol=1e-7)


def test_on_boxes_matches_parent_lines_and_stays_sound() -> None:
    rng = np.random.default_rng(3)
    net = random_net(5, [3, 32, 32, 2])
    lo, hi = random_boxes(rng, 40, 3)
    lo, hi = lo, lo + rng.uniform(0.1, 1.0, lo.shape)
    R = relax_network(net, lo, hi)
    parent = np.repeat(np.arange(40), 2)
    mid = 0.5 * (lo + hi)
    c_lo = np.repeat(lo, 2, axis=0)
    c_hi = np.repeat(hi, 2, axis=0)
    c_hi[0::2, 0] = mid[:, 0]  # left halves
    c_lo[1::2, 0] = mid[:, 0]  # right halves
    C = R.on_boxes(parent, c_lo, c_hi)
    np.testing.assert_array_equal(C.A_lo, R.A_lo[parent])
    assert np.all(C.out_lo >= R.out_lo[parent]) and np.all(C.out_hi <= R.out_hi[parent])
    assert check_sound(net, C, c_lo, c_hi, S=200, seed=5) == 0
    with pytest.raises(DataError, match="not inside its parent"):
        R.on_boxes(np.array([0]), lo[1:2] - 5.0, hi[1:2])


def test_crosscheck_bound_propagation() -> None:
    bp = pytest.importorskip("bound_propagation")
    rng = np.random.default_rng(9)
    for seed, widths in enumerate([[3, 16, 2], [3, 64, 64, 3], [2, 32, 32, 32, 2]]):
        net = random_net(seed, widths).double()
        lo_np, hi_np = random_boxes(rng, 60, widths[0])
        lo_np = lo_np[12:]  # bound-propagation treats near-zero-width boxes differently; compare proper ones
        hi_np = lo_np + rng.uniform(0.05, 0.8, lo_np.shape)
        lo, hi = torch.from_numpy(lo_np), torch.from_numpy(hi_np)
        for mode, adaptive in (("adaptive", True), ("parallel", False)):
            R = relax_network(net, lo, hi, lower_slope=mode)
            bnet = bp.BoundModelFactory(adaptive_relu=adaptive).build(net)
            with torch.no_grad():
                ref = bnet.crown(bp.HyperRectangle(lo, hi)).concretize()
            np.testing.assert_allclose(R.out_lo, ref.lower.detach().numpy(), atol=1e-6)
            np.testing.assert_allclose(R.out_hi, ref.upper.detach().numpy(), atol=1e-6)


def test_bad_input_raises_clear_errors() -> None:
    net = random_net(0, [3, 8, 2])
    with pytest.raises(DataError, match="shape"):
        relax_network(net, np.zeros((4, 2)), np.ones((4, 2)))
    with pytest.raises(DataError, match="lower > upper"):
        relax_network(net, np.ones((1, 3)), np.zeros((1, 3)))
    with pytest.raises(DataError, match="finite"):
        relax_network(net, np.full((1, 3), np.nan), np.ones((1, 3)))
    with pytest.raises(ConfigError, match="Linear, ReLU"):
        relax_network(nn.Sequential(nn.Linear(3, 2), nn.Tanh()), np.zeros((1, 3)), np.ones((1, 3)))
    with pytest.raises(ConfigError, match="lower_slope"):
        relax_network(net, np.zeros((1, 3)), np.ones((1, 3)), lower_slope="best")


def test_autolirpa_adapter_is_explicit_about_availability() -> None:
    net = random_net(0, [3, 8, 2])
    try:
        import auto_LiRPA  # noqa: F401
    except Exception:
        with pytest.raises(Dkl2PrismError, match="auto_LiRPA is unavailable"):
            relax_network_autolirpa(net, np.zeros((1, 3)), np.ones((1, 3)))
        return
    R = relax_network_autolirpa(net, np.zeros((2, 3)), np.ones((2, 3)))  # pragma: no cover
    assert check_sound(net, R, np.zeros((2, 3)), np.ones((2, 3)), S=100, seed=0) == 0  # pragma: no cover


def test_child_relaxation_fresh_crown_intersected_is_sound_and_tighter() -> None:
    """Refinement's child relaxation: a fresh CROWN pass on the child with the output box it and the
    parent's lines imply. Sound at sampled points (lines and box), never wider than either part, and on
    small children clearly tighter than the parent's lines alone (their unstable-ReLU slack stays)."""
    from dkl2prism.bounds.stage import child_relaxation

    rng = np.random.default_rng(11)
    net = random_net(12, [3, 64, 64, 3])
    lo = rng.uniform(-2.0, 1.0, (60, 3))
    hi = lo + 1.0
    R = relax_network(net, lo, hi)
    parent = np.repeat(np.arange(60), 4)
    w = 0.125
    c_lo = np.repeat(lo, 4, axis=0) + rng.uniform(0.0, 1.0 - w, (240, 3))
    c_hi = c_lo + w
    inherited = R.on_boxes(parent, c_lo, c_hi)
    C = child_relaxation(R, net, parent, c_lo, c_hi)
    assert check_sound(net, C, c_lo, c_hi, S=300, seed=13) == 0  # 240 x 300 x 3 pairs
    assert np.all(C.out_lo >= inherited.out_lo) and np.all(C.out_hi <= inherited.out_hi)
    fresh = relax_network(net, c_lo, c_hi)
    assert np.all(C.out_lo >= fresh.out_lo) and np.all(C.out_hi <= fresh.out_hi)
    assert np.mean(C.out_hi - C.out_lo) < 0.8 * np.mean(inherited.out_hi - inherited.out_lo)
    both = LinearRelaxation.concat([R.rows(np.array([0, 1])), R.rows(np.array([2]))])
    np.testing.assert_array_equal(both.A_hi, R.A_hi[:3])
    with pytest.raises(DataError, match="same boxes"):
        R.rows(np.array([0])).tightened_with(R.rows(np.array([1])))


# ---------------------------------------------------------------------------------------------------
# relax_network_split: the output box tightened to the hull over sub-boxes; the [abstraction] relax_split option
# ---------------------------------------------------------------------------------------------------


def sample_points(lo: np.ndarray, hi: np.ndarray, pieces: list[int], S: int, seed: int) -> np.ndarray:
    """(N, S', d): uniform points, the box's corners and points on the sub-boxes' cut planes."""
    rng = np.random.default_rng(seed)
    N, d = lo.shape
    x = lo[:, None, :] + (hi - lo)[:, None, :] * rng.uniform(size=(N, S, d))
    x[:, 0], x[:, 1] = lo, hi
    # snap a quarter of the points to a cut plane t_j = lo + (hi - lo) j / k in a random dimension
    k = np.asarray(pieces)
    for s in range(2, S // 4):
        dim = rng.integers(d, size=N)
        j = rng.integers(0, k[dim] + 1)
        x[np.arange(N), s, dim] = lo[np.arange(N), dim] + (hi - lo)[np.arange(N), dim] * (j / k[dim])
    return np.minimum(np.maximum(x, lo[:, None, :]), hi[:, None, :])


def outside(net: nn.Sequential, R: crown.LinearRelaxation, x: np.ndarray) -> int:
    with torch.no_grad():
        g = net.double()(torch.from_numpy(x)).numpy()
    lin_lo = np.einsum("noi,nsi->nso", R.A_lo, x) + R.b_lo[:, None, :]
    lin_hi = np.einsum("noi,nsi->nso", R.A_hi, x) + R.b_hi[:, None, :]
    bad = (g < lin_lo) | (g > lin_hi) | (g < R.out_lo[:, None, :]) | (g > R.out_hi[:, None, :])
    return int(bad.sum())


def wide_boxes(rng: np.random.Generator, N: int, d: int) -> tuple[np.ndarray, np.ndarray]:
    lo = rng.uniform(-2.0, 1.0, (N, d))
    w = rng.uniform(0.2, 1.5, (N, d))
    w[: N // 10, 0] = 0.0  # flat in one dimension: sub-boxes of zero width there
    return lo, lo + w


@pytest.mark.parametrize("widths,pieces", [([3, 32, 2], [2, 1, 3]), ([3, 64, 64, 3], [1, 2, 2]),
                                           ([2, 32, 32, 32, 2], [4, 3])])
def test_sampled_points_inside_output_box_and_lines(widths: list[int], pieces: list[int]) -> None:
    rng = np.random.default_rng(sum(widths))
    net = random_net(len(widths), widths)
    lo, hi = wide_boxes(rng, 200, widths[0])
    R = relax_network_split(net, lo, hi, pieces)
    assert np.all(R.out_lo <= R.out_hi)
    x = sample_points(lo, hi, pieces, S=200, seed=1)
    assert outside(net, R, x) == 0  # 200 boxes x 200 points x outputs


def test_one_piece_is_relax_network_exactly() -> None:
    rng = np.random.default_rng(2)
    net = random_net(3, [3, 64, 64, 2])
    lo, hi = wide_boxes(rng, 50, 3)
    a, b = relax_network(net, lo, hi), relax_network_split(net, lo, hi, [1, 1, 1])
    for f in ("lower", "upper", "A_lo", "b_lo", "A_hi", "b_hi", "out_lo", "out_hi"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))


def test_lines_are_the_cells_and_box_never_wider_and_tighter_on_average() -> None:
    rng = np.random.default_rng(4)
    net = random_net(5, [3, 64, 64, 64, 3])
    lo, hi = wide_boxes(rng, 60, 3)
    whole = relax_network(net, lo, hi)
    R = relax_network_split(net, lo, hi, [2, 2, 2])
    np.testing.assert_array_equal(R.A_lo, whole.A_lo)
    np.testing.assert_array_equal(R.b_hi, whole.b_hi)
    assert np.all(R.out_lo >= whole.out_lo) and np.all(R.out_hi <= whole.out_hi)
    assert np.mean(R.out_hi - R.out_lo) < 0.8 * np.mean(whole.out_hi - whole.out_lo)
    finer = relax_network_split(net, lo, hi, [4, 4, 4])
    assert np.mean(finer.out_hi - finer.out_lo) < np.mean(R.out_hi - R.out_lo)


def test_hand_checked_clamp() -> None:
    """g(x) = relu(x) - relu(x - 1) = clamp(x, 0, 1) on [-1, 3] (true range [0, 1]).

    One box: relu(x) has z in [-1, 3] (chord 0.75 (x + 1), lower slope 1 as 3 >= 1), relu(x - 1) has z in
    [-2, 2] (chord 0.5 (x + 1), lower slope 1 as 2 >= 2): g <= 0.75 (x + 1) - (x - 1), max 2 at x = -1;
    g >= x - 0.5 (x + 1), min -1 at x = -1; interval arithmetic gives [0 - 2, 3 - 0]: [-1, 2].
    Two pieces: on [-1, 1] relu(x - 1) is inactive, g in [-1, 1] by the lines and [0, 1] by intervals;
    on [1, 3] both are active and g = 1 exactly: hull [0, 1], exact. Four pieces: the same."""
    first, last = nn.Linear(1, 2), nn.Linear(2, 1)
    with torch.no_grad():
        first.weight.copy_(torch.tensor([[1.0], [1.0]]))
        first.bias.copy_(torch.tensor([0.0, -1.0]))
        last.weight.copy_(torch.tensor([[1.0, -1.0]]))
        last.bias.fill_(0.0)
    net = nn.Sequential(first, nn.ReLU(), last)
    lo, hi = np.array([[-1.0]]), np.array([[3.0]])
    for pieces, expect in (([1], (-1.0, 2.0)), ([2], (0.0, 1.0)), ([4], (0.0, 1.0))):
        R = relax_network_split(net, lo, hi, pieces)
        np.testing.assert_allclose([R.out_lo[0, 0], R.out_hi[0, 0]], expect, atol=1e-9)
        assert R.out_lo[0, 0] <= expect[0] and R.out_hi[0, 0] >= expect[1]  # widened by the float margin only


def test_split_boxes_cover_the_box_exactly() -> None:
    lo = np.array([[0.1, -0.3, 2.0], [1e-3, 5.0, 5.0]])
    hi = np.array([[0.7, 0.3, 2.0], [1e-3 + 1e-12, 7.0, 5.5]])
    k = np.array([3, 2, 5])
    sl, sh = split_boxes(lo, hi, k)
    assert sl.shape == sh.shape == (2, 30, 3)
    assert np.all(sl <= sh) and np.all(sl >= lo[:, None]) and np.all(sh <= hi[:, None])
    for d in range(3):  # along each dimension the cuts chain: t_0 = lo, ..., t_k = hi, shared end points
        for i in range(2):
            a, b = np.unique(sl[i, :, d]), np.unique(sh[i, :, d])
            assert a[0] == lo[i, d] and b[-1] == hi[i, d]
            np.testing.assert_array_equal(a[1:], b[:-1])  # no gap, no overlap beyond a shared end point
    np.testing.assert_allclose(np.unique(sl[0, :, 0]), [0.1, 0.3, 0.5], rtol=1e-15)


def test_chunking_does_not_change_the_result(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(6)
    net = random_net(7, [3, 32, 32, 2])
    lo, hi = wide_boxes(rng, 37, 3)
    ref = relax_network_split(net, lo, hi, [2, 3, 1])
    monkeypatch.setattr(crown, "_SPLIT_CHUNK_SUBBOXES", 13)  # 2 boxes per call, the last call partial
    monkeypatch.setattr(crown, "_SPLIT_CHUNK_BOXES", 5)
    got = relax_network_split(net, lo, hi, [2, 3, 1])
    # The same sums, but over other batch shapes: the matrix products may take other BLAS kernels and differ in
    # the last bit (seen: 1 ulp in 1 of 74 bounds, 2026-12-17), each still rounded outwards by CROWN itself.
    np.testing.assert_allclose(got.out_lo, ref.out_lo, rtol=4e-16, atol=1e-17)
    np.testing.assert_allclose(got.out_hi, ref.out_hi, rtol=4e-16, atol=1e-17)
    empty = relax_network_split(net, np.zeros((0, 3)), np.zeros((0, 3)), [2, 2, 2])
    assert empty.n_boxes == 0 and empty.out_lo.shape == (0, 2)


def test_bad_pieces_raise_config_errors() -> None:
    net = random_net(0, [3, 8, 2])
    lo, hi = np.zeros((1, 3)), np.ones((1, 3))
    with pytest.raises(ConfigError, match="one number of sub-boxes per input dimension"):
        relax_network_split(net, lo, hi, [2, 2])
    with pytest.raises(ConfigError, match="≥ 1"):
        relax_network_split(net, lo, hi, [2, 0, 1])
    with pytest.raises(ConfigError, match="integers"):
        relax_network_split(net, lo, hi, [2.0, 1, 1])  # type: ignore[list-item]
    with pytest.raises(ConfigError, match="integers"):
        relax_network_split(net, lo, hi, [True, 1, 1])
    with pytest.raises(DataError, match="lower > upper"):
        relax_network_split(net, hi, lo, [1, 1, 2])


def test_child_relaxation_with_pieces_is_sound_and_tighter() -> None:
    from dkl2prism.bounds.stage import child_relaxation

    rng = np.random.default_rng(8)
    net = random_net(9, [3, 64, 64, 3])
    lo, hi = wide_boxes(rng, 40, 3)
    R = relax_network_split(net, lo, hi, [1, 2, 2])
    parent = np.repeat(np.arange(40), 2)
    mid = 0.5 * (lo + hi)
    c_lo, c_hi = np.repeat(lo, 2, axis=0), np.repeat(hi, 2, axis=0)
    c_hi[0::2, 1], c_lo[1::2, 1] = mid[:, 1], mid[:, 1]  # halves along x2
    plain = child_relaxation(R, net, parent, c_lo, c_hi)
    split = child_relaxation(R, net, parent, c_lo, c_hi, (1, 2, 2))
    assert outside(net, split, sample_points(c_lo, c_hi, [1, 2, 2], S=200, seed=3)) == 0
    assert np.all(split.out_lo >= plain.out_lo) and np.all(split.out_hi <= plain.out_hi)
    assert np.mean(split.out_hi - split.out_lo) < np.mean(plain.out_hi - plain.out_lo)
    np.testing.assert_array_equal(split.A_lo, plain.A_lo)


# ---------------------------------------------------------------------------------------------------
# The option


def task_text(extra: str) -> str:
    text = (FIXTURES / "tiny.toml").read_text()
    return text.replace('kind = "gp"', 'kind = "s-dkl"\nhidden = [16]\nepochs = 3').replace(
        "grid_step = [0.5, 0.5]", "grid_step = [0.5, 0.5]\n" + extra)


def test_relax_split_option_is_typed_and_checked(tmp_path: Path) -> None:
    from dkl2prism.config import AbstractionConfig, load_task

    p = tmp_path / "t.toml"
    p.write_text(task_text("relax_split = [2, 3]"))
    task = load_task(p)
    assert task.abstraction.relax_split == (2, 3) and task.abstraction.relax_pieces(2) == (2, 3)
    assert AbstractionConfig().relax_pieces(3) == (1, 1, 1)
    for bad, msg in (("[2]", "2 entries|1 entries"), ("[2, 0]", "positive integers"),
                     ("[2, 1.5]", "integer"), ("[true, 1]", "integer"), ("3", "must be a list"),
                     ("[64, 128]", "at most")):
        p.write_text(task_text(f"relax_split = {bad}"))
        with pytest.raises(ConfigError, match=msg):
            load_task(p)


def test_changing_relax_split_recomputes_the_relaxation(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    from dkl2prism.cli import main

    out = tmp_path / "run"
    runs = {}
    for name, extra in (("one", ""), ("split", "relax_split = [2, 2]"), ("again", "relax_split = [2, 2]")):
        p = tmp_path / f"{name}.toml"
        p.write_text(task_text(extra))
        assert main(["run", str(p), "--out", str(out), "--no-plots"]) == 0
        runs[name] = capsys.readouterr().err
    assert "[learn] learning: cached" in runs["split"]
    assert "[relaxation] CROWN relaxation of 4 networks over 64 cells" in runs["split"]
    assert "cached" not in runs["split"].split("[relaxation]")[1].split("\n")[0]
    assert "[relaxation] CROWN relaxation: cached" in runs["again"]
    stages = sorted((out / "stages" / "relaxation").glob("*.npz"))
    assert len(stages) == 2
