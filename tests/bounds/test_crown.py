"""CROWN relaxation: soundness by sampling, exact small cases, cross-check with bound-propagation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from dkl2prism.bounds.crown import LinearRelaxation, relax_network, relax_network_autolirpa
from dkl2prism.errors import ConfigError, DataError, Dkl2PrismError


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
