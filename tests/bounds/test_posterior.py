"""Posterior mean/variance bounds over boxes: sampled soundness per kernel input, exact small cases."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from torch import nn

from dkl2prism.bounds import (
    NO_SPLITTING,
    BranchAndBound,
    PosteriorBounds,
    action_posterior_bounds,
    posterior_bounds,
)
from dkl2prism.bounds.crown import relax_network
from dkl2prism.errors import DataError
from dkl2prism.learning.posterior import ActionPosterior, DimPosterior, network_forward


def make_dim(
    z: np.ndarray,
    y: np.ndarray,
    kind: str,
    j: int,
    lengthscale: float,
    s2: float = 1.3,
    noise: float = 0.01,
    out_shift: float = 0.3,
    out_scale: float = 1.7,
    var_scale: float = 3.1,
    mean_net: bool = False,
) -> DimPosterior:
    """Posterior with alpha and the Cholesky factor computed in float64 from the given hyper-parameters."""
    d2 = np.sum((z[:, None, :] - z[None, :, :]) ** 2, axis=2)
    K = s2 * np.exp(-d2 / (2 * lengthscale**2)) + noise * np.eye(z.shape[0])
    L = np.linalg.cholesky(K)
    alpha = np.linalg.solve(K, (y - out_shift) / out_scale)
    return DimPosterior(
        kind, j, z, alpha, L, lengthscale, s2, noise, out_shift, out_scale, var_scale, mean_net
    )


def make_net(seed: int) -> nn.Sequential:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(3, 32), nn.ReLU(), nn.Linear(32, 32), nn.ReLU(), nn.Linear(32, 3))


def make_action(kind: str, seed: int, m: int = 120) -> ActionPosterior:
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (m, 3))
    net = make_net(seed) if kind != "gp" else None
    G = network_forward(net, X) if net is not None else None
    dims = []
    for j in range(3):
        y = np.sin(3 * X[:, j]) + X[:, (j + 1) % 3] ** 2 + 0.05 * rng.standard_normal(m)
        scale = -1.4 if j == 1 else 1.2  # a negative output scale swaps the mean's ends
        if kind in ("gp", "nngp"):
            resid = y - G[:, j] if (kind == "nngp" and G is not None) else y
            dims.append(make_dim(X, resid, "state", j, 0.5, out_scale=scale, mean_net=kind == "nngp"))
        elif kind == "f-dkl":
            assert G is not None
            dims.append(make_dim(G, y, "net_all", j, 0.3, out_scale=scale))
        else:
            assert G is not None
            dims.append(make_dim(G[:, j : j + 1], y, "net_j", j, 0.1, out_scale=scale))
    return ActionPosterior(net, tuple(dims))


def boxes(seed: int, N: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    lo = rng.uniform(-1.1, 0.9, (N, 3))
    w = rng.uniform(0.0, 0.25, (N, 3))
    w[: N // 10] = 0.0  # points
    w[N // 10 : N // 5, 1] = 1e-10  # thin
    return lo, lo + w


def count_outside(
    ap: ActionPosterior, lo: np.ndarray, hi: np.ndarray, pb, S: int, seed: int
) -> tuple[int, ...]:
    rng = np.random.default_rng(seed)
    N, n = lo.shape
    x = lo[:, None, :] + (hi - lo)[:, None, :] * rng.uniform(size=(N, S, n))
    x[:, 0], x[:, 1] = lo, hi
    mu, var = ap.predict(x.reshape(-1, n))
    mu, var = mu.reshape(N, S, n), var.reshape(N, S, n)
    return (
        int(np.sum(mu < pb.mean_lo[:, None])),
        int(np.sum(mu > pb.mean_hi[:, None])),
        int(np.sum(var < pb.var_lo[:, None])),
        int(np.sum(var > pb.var_hi[:, None])),
    )


@pytest.mark.parametrize("kind", ["gp", "nngp", "f-dkl", "s-dkl"])
def test_sampled_posterior_inside_bounds(kind: str) -> None:
    ap = make_action(kind, seed=1)
    lo, hi = boxes(2, 120)
    pb = action_posterior_bounds(ap, lo, hi)
    assert pb.mean_lo.shape == (120, 3)
    assert np.all(pb.mean_lo <= pb.mean_hi) and np.all(0 <= pb.var_lo) and np.all(pb.var_lo <= pb.var_hi)
    # 120 boxes x 300 points x 3 dims ~ 1.1e5 values per bound kind
    assert count_outside(ap, lo, hi, pb, S=300, seed=3) == (0, 0, 0, 0)
    # without splitting the bounds are looser but still sound
    pb0 = action_posterior_bounds(ap, lo, hi, bnb=NO_SPLITTING)
    assert count_outside(ap, lo, hi, pb0, S=100, seed=4) == (0, 0, 0, 0)
    assert np.all(pb.mean_hi - pb.mean_lo <= pb0.mean_hi - pb0.mean_lo + 1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["gp", "f-dkl", "s-dkl"])
def test_sampled_posterior_inside_bounds_many(kind: str) -> None:
    ap = make_action(kind, seed=5, m=200)
    lo, hi = boxes(6, 400)
    pb = action_posterior_bounds(ap, lo, hi)
    assert count_outside(ap, lo, hi, pb, S=900, seed=7) == (0, 0, 0, 0)  # ~1.1e6 values per bound kind


def test_tightness_against_sampled_range() -> None:
    """Not soundness but a regression guard: on small boxes the bounds are close to the sampled range."""
    ap = make_action("gp", seed=1)
    rng = np.random.default_rng(8)
    lo = rng.uniform(-0.8, 0.7, (60, 3))
    hi = lo + 0.05
    pb = action_posterior_bounds(ap, lo, hi)
    x = lo[:, None, :] + (hi - lo)[:, None, :] * rng.uniform(size=(60, 400, 3))
    mu, var = ap.predict(x.reshape(-1, 3))
    mu, var = mu.reshape(60, 400, 3), var.reshape(60, 400, 3)
    seen = (mu.max(1) - mu.min(1)).mean()
    assert (pb.mean_hi - pb.mean_lo).mean() < 1.5 * seen + 1e-3
    assert (pb.var_hi - pb.var_lo).mean() < 2.0 * (var.max(1) - var.min(1)).mean() + 1e-3


# the kernel enclosures' backends: numpy (the default) and torch on the CPU (the path a GPU runs; device.py)
BACKENDS = [pytest.param(None, id="numpy"), pytest.param("cpu", id="torch-cpu")]


@pytest.mark.parametrize("torch_device", BACKENDS)
def test_one_training_point_exact(torch_device: str | None) -> None:
    # mu(z) = a s2 exp(-(z - 0)^2 / (2 l^2)), a = y / (s2 + noise); on [-0.5, 1] the max is at 0 and the min
    # at 1; var(z) = s2 - k(z)^2 / (s2 + noise): min at 0, max at 1.
    s2, noise, l, y = 2.0, 0.5, 0.7, 1.5
    dp = DimPosterior(
        "state",
        0,
        np.zeros((1, 1)),
        np.array([y / (s2 + noise)]),
        np.array([[np.sqrt(s2 + noise)]]),
        l,
        s2,
        noise,
        0.0,
        1.0,
        1.0,
    )
    ap = ActionPosterior(None, (dp,))
    deep = BranchAndBound(max_rounds=12, rel_tol=0.0, abs_tol=1e-4, torch_device=torch_device)
    mlo, mhi, vlo, vhi = posterior_bounds(ap, 0, 0, np.array([[-0.5]]), np.array([[1.0]]), bnb=deep)
    a = y / (s2 + noise)
    k1 = s2 * np.exp(-1.0 / (2 * l * l))
    exact = (a * k1, a * s2, s2 - s2 * s2 / (s2 + noise), s2 - k1 * k1 / (s2 + noise))
    assert mlo[0] <= exact[0] <= mlo[0] + 0.02 and mhi[0] - 0.02 <= exact[1] <= mhi[0]
    assert vlo[0] <= exact[2] <= vlo[0] + 0.02 and vhi[0] - 0.02 <= exact[3] <= vhi[0]
    # a point box: bounds collapse onto the value (up to the float margins)
    mlo, mhi, vlo, vhi = posterior_bounds(ap, 0, 0, np.array([[0.0]]), np.array([[0.0]]),
                                          bnb=BranchAndBound(torch_device=torch_device))
    assert mlo[0] <= a * s2 <= mhi[0] and mhi[0] - mlo[0] < 1e-8
    assert vlo[0] <= exact[2] <= vhi[0] and vhi[0] - vlo[0] < 1e-7


def test_scale_shift_and_sign() -> None:
    ap = make_action("gp", seed=2)
    lo, hi = boxes(9, 30)
    pb = action_posterior_bounds(ap, lo, hi)
    flipped = tuple(dataclasses.replace(d, out_scale=-d.out_scale, alpha=-d.alpha) for d in ap.dims)
    pf = action_posterior_bounds(ActionPosterior(None, flipped), lo, hi)
    # out_scale * mu is unchanged by flipping both signs
    np.testing.assert_allclose(pf.mean_lo, pb.mean_lo, atol=1e-9)
    np.testing.assert_allclose(pf.mean_hi, pb.mean_hi, atol=1e-9)
    np.testing.assert_allclose(pf.var_hi, pb.var_hi, atol=1e-12)


def test_model_with_actions_and_single_dim_api() -> None:
    ap = make_action("s-dkl", seed=3)

    @dataclasses.dataclass(frozen=True)
    class Model:
        actions: tuple[ActionPosterior, ...]

    lo, hi = boxes(10, 20)
    full = action_posterior_bounds(ap, lo, hi)
    one = posterior_bounds(Model((ap, ap)), 1, 2, lo, hi)
    np.testing.assert_allclose(one[0], full.mean_lo[:, 2])
    np.testing.assert_allclose(one[3], full.var_hi[:, 2])
    with pytest.raises(DataError, match="action 5 is out of range"):
        posterior_bounds(Model((ap,)), 5, 0, lo, hi)
    with pytest.raises(DataError, match="dim 3 is out of range"):
        posterior_bounds(ap, 0, 3, lo, hi)


def test_child_relaxation_reuse_is_sound() -> None:
    ap = make_action("f-dkl", seed=4)
    lo, hi = boxes(11, 40)
    assert ap.network is not None
    R = relax_network(ap.network, lo, hi)
    mid = 0.5 * (lo + hi)
    c_lo, c_hi = lo.copy(), hi.copy()
    c_hi[:, 2] = mid[:, 2]
    child = R.on_boxes(np.arange(40), c_lo, c_hi)
    pb = action_posterior_bounds(ap, c_lo, c_hi, relaxation=child)
    assert count_outside(ap, c_lo, c_hi, pb, S=200, seed=12) == (0, 0, 0, 0)
    with pytest.raises(DataError, match="other boxes"):
        action_posterior_bounds(ap, lo - 1.0, hi, relaxation=R)


def test_bad_posterior_and_boxes_raise() -> None:
    ap = make_action("gp", seed=5)
    lo, hi = boxes(12, 5)
    bad = dataclasses.replace(ap.dims[0], chol=ap.dims[0].chol * 1.01)
    with pytest.raises(DataError, match="not the lower Cholesky factor"):
        action_posterior_bounds(ActionPosterior(None, (bad,) + ap.dims[1:]), lo, hi)
    with pytest.raises(DataError, match="shape"):
        action_posterior_bounds(ap, lo[:, :2], hi[:, :2])
    with pytest.raises(DataError, match="lower > upper"):
        action_posterior_bounds(ap, hi + 1.0, hi)
    with pytest.raises(DataError, match="max_rounds"):
        BranchAndBound(max_rounds=-1)


@pytest.mark.parametrize("kind", ["gp", "s-dkl"])
def test_interval_cholesky_and_deep_splitting_are_sound(kind: str) -> None:
    ap = make_action(kind, seed=13)
    lo, hi = boxes(14, 80)
    for bnb in (
        BranchAndBound(interval_cholesky=True),
        BranchAndBound(max_rounds=6, rel_tol=0.0, abs_tol=0.0),
    ):
        pb = action_posterior_bounds(ap, lo, hi, bnb=bnb)
        assert count_outside(ap, lo, hi, pb, S=300, seed=15) == (0, 0, 0, 0)


def test_branch_and_bound_takes_extreme_over_all_sub_boxes() -> None:
    # Two bumps of nearly equal height at either end of one box: the bound must cover the higher one even
    # though the other one is found first (the centre is nearer to it).
    z = np.array([[-1.0], [1.0]])
    dp = make_dim(z, np.array([1.0, 1.02]), "state", 0, 0.2, s2=1.0, noise=1e-4, out_shift=0.0, out_scale=1.0)
    ap = ActionPosterior(None, (dp,))
    lo, hi = np.array([[-1.1]]), np.array([[1.05]])
    mlo, mhi, _, _ = posterior_bounds(ap, 0, 0, lo, hi, bnb=BranchAndBound(max_rounds=8))
    xs = np.linspace(-1.1, 1.05, 20001)[:, None]
    mu, _ = ap.predict(xs)
    assert mhi[0] >= mu.max() and mlo[0] <= mu.min()
    assert mhi[0] - mu.max() < 0.01


def test_one_dimensional_grid_path_is_sound_and_tight() -> None:
    # S-DKL with many cells: the shared 1-D grid path (many boxes, few grid intervals)
    ap = make_action("s-dkl", seed=16)
    rng = np.random.default_rng(17)
    lo = rng.uniform(-1.0, 0.9, (3000, 3))
    hi = lo + rng.uniform(0.0, 0.1, (3000, 3))
    hi[:100] = lo[:100]  # points
    direct = BranchAndBound(grid_per_lengthscale=0)
    grid = BranchAndBound()
    pg = action_posterior_bounds(ap, lo, hi, bnb=grid)
    assert count_outside(ap, lo, hi, pg, S=40, seed=18) == (0, 0, 0, 0)  # 3.6e5 values per bound kind
    # on proper boxes the grid costs little tightness against per-box branch and bound (point boxes get
    # the width of one grid step instead)
    pd = action_posterior_bounds(ap, lo[100:300], hi[100:300], bnb=direct)
    w_grid = np.mean(pg.mean_hi[100:300] - pg.mean_lo[100:300])
    assert w_grid <= 1.2 * np.mean(pd.mean_hi - pd.mean_lo) + 1e-6
    # refined cells: kernel-input intervals far narrower than lengthscale / 256 still get a grid this fine
    # (the step follows the boxes), so the grid bound stays close to the direct one
    lo_n = lo + 0.5 * (hi - lo)
    hi_n = lo_n + 1e-3 * (hi - lo)
    pn = action_posterior_bounds(ap, lo_n, hi_n, bnb=grid)
    pdn = action_posterior_bounds(ap, lo_n[:300], hi_n[:300], bnb=direct)
    assert count_outside(ap, lo_n, hi_n, pn, S=20, seed=19) == (0, 0, 0, 0)
    assert np.mean(pn.mean_hi[:300] - pn.mean_lo[:300]) <= 1.3 * np.mean(pdn.mean_hi - pdn.mean_lo) + 1e-9


def test_range_reduce_matches_brute_force() -> None:
    # the 1-D grid path's range reduction, private to bounds/grid1d.py: checked against brute force on purpose
    from dkl2prism.bounds.grid1d import _range_reduce

    rng = np.random.default_rng(19)
    values = rng.standard_normal(1000)
    i0 = rng.integers(0, 1000, 5000)
    i1 = np.minimum(i0 + rng.integers(0, 1000, 5000), 999)
    got = _range_reduce(values, i0, i1, np.maximum)
    want = np.array([values[a : b + 1].max() for a, b in zip(i0, i1)])
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("kind", ["gp", "s-dkl"])
def test_calibration_floor_is_in_the_bounds(kind: str) -> None:
    """The additive calibration floor (DimPosterior.var_floor) shifts both variance bounds: sampled
    variances of the calibrated model stay inside, and the bounds move by exactly the floor."""
    import dataclasses

    ap = make_action(kind, seed=11)
    floored = ActionPosterior(ap.network, tuple(dataclasses.replace(dp, var_floor=3e-4 * (dp.dim + 1))
                                                for dp in ap.dims))
    lo, hi = boxes(12, 100)
    pb = action_posterior_bounds(floored, lo, hi)
    pb0 = action_posterior_bounds(ap, lo, hi)
    assert count_outside(floored, lo, hi, pb, S=300, seed=13) == (0, 0, 0, 0)
    floors = np.array([3e-4, 6e-4, 9e-4])
    np.testing.assert_allclose(pb.var_lo, np.maximum(pb0.var_lo + floors, 0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(pb.var_hi, pb0.var_hi + floors, rtol=1e-9, atol=1e-12)
    assert np.all(pb.var_lo >= floors * (1 - 1e-12))


@pytest.mark.parametrize("torch_device", BACKENDS)
@pytest.mark.parametrize("kind", ["gp", "f-dkl"])
def test_fast_sub_box_bounds_match_dense_reference_and_are_sound(kind: str, torch_device: str | None) -> None:
    """The (S, m)-per-coordinate sub-box bounds (the default path; numpy, and torch on the CPU) equal the
    (S, m, p) reference form up to rounding far inside the margins, and contain the standardised mean and
    variance at 1.2e5 sampled points of random sub-boxes (both with and without the attained-value
    evaluation)."""
    # the fast sub-box path and its dense reference, private to bounds/: compared with each other on purpose
    from dkl2prism.bounds.device import kernel_ops
    from dkl2prism.bounds.enclosures import _bound_subboxes as _bound_subboxes_xp
    from dkl2prism.bounds.enclosures import _prepare
    from dkl2prism.bounds.reference import _bound_subboxes_dense, _mean_at

    xp = kernel_ops(torch_device)

    def _bound_subboxes(pre, c, h, want_seen=True):  # the backend's form, numpy in and out
        return _bound_subboxes_xp(pre, xp.asarray(c), xp.asarray(h), want_seen=want_seen, xp=xp)

    ap = make_action(kind, seed=21, m=200)
    rng = np.random.default_rng(22)
    for dp in ap.dims:
        pre = _prepare(dp)
        zt = pre.z_train
        S = 800
        c = rng.uniform(zt.min(0), zt.max(0), (S, 3))
        h = rng.uniform(0.0, 0.3, (S, 3)) * (zt.max(0) - zt.min(0)) / 4
        h[:80] = 0.0
        ref = _bound_subboxes_dense(pre, c, h)
        fast = _bound_subboxes(pre, c, h)
        no_seen = _bound_subboxes(pre, c, h, want_seen=False)
        tol = 0.01 * pre.mean_margin_base
        for f in ("mean_lo", "mean_hi", "mean_seen_lo", "mean_seen_hi"):
            np.testing.assert_allclose(getattr(fast, f), getattr(ref, f), rtol=0, atol=tol)
        for f in ("var_lo", "var_hi", "var_seen"):
            np.testing.assert_allclose(getattr(fast, f), getattr(ref, f), rtol=0, atol=0.01 * pre.var_margin)
        for f in ("mean_lo", "mean_hi", "var_lo", "var_hi"):
            np.testing.assert_array_equal(getattr(no_seen, f), getattr(fast, f))
        P = 50
        z = c[:, None, :] + h[:, None, :] * rng.uniform(-1.0, 1.0, (S, P, 3))
        z[:, 0], z[:, 1] = c - h, c + h
        zf = z.reshape(-1, 3)
        mu = _mean_at(pre, zf).reshape(S, P)
        v = dp.kernel(zf) @ pre.linv.T
        var = (pre.s2 - np.sum(v * v, axis=1)).reshape(S, P)
        assert np.all(mu >= fast.mean_lo[:, None]) and np.all(mu <= fast.mean_hi[:, None])
        assert np.all(var >= fast.var_lo[:, None]) and np.all(var <= fast.var_hi[:, None])
        assert np.all(fast.mean_seen_lo >= fast.mean_lo) and np.all(fast.mean_seen_hi <= fast.mean_hi)


@pytest.mark.parametrize("kind", ["gp", "f-dkl"])
def test_reduced_enclosures_are_sound_and_contain_the_full_bounds(kind: str) -> None:
    """Branch and bound leaves out the term-by-term mean enclosures and the variance on some halves. Each
    reduced form still contains the mean at 4e4 sampled points, is never tighter than the full form (it is
    an intersection of fewer enclosures), and the full form reports which enclosure won as the reference."""
    # the fast sub-box path and its dense reference, private to bounds/: compared with each other on purpose
    from dkl2prism.bounds.enclosures import _bound_subboxes, _prepare
    from dkl2prism.bounds.reference import _bound_subboxes_dense, _mean_at

    ap = make_action(kind, seed=31, m=150)
    rng = np.random.default_rng(32)
    for dp in ap.dims:
        pre = _prepare(dp)
        zt = pre.z_train
        S, P = 400, 100
        c = rng.uniform(zt.min(0), zt.max(0), (S, 3))
        h = rng.uniform(0.0, 0.4, (S, 3)) * (zt.max(0) - zt.min(0)) / 4
        full = _bound_subboxes(pre, c, h)
        ref = _bound_subboxes_dense(pre, c, h)
        np.testing.assert_array_equal(full.termwise_won, ref.termwise_won)
        rkhs_only = _bound_subboxes(pre, c, h, termwise=False, variance=False)
        assert np.all(rkhs_only.mean_hi >= full.mean_hi) and np.all(rkhs_only.mean_lo <= full.mean_lo)
        assert not rkhs_only.termwise_won.any()
        assert np.all(np.isnan(rkhs_only.var_lo) & np.isnan(rkhs_only.var_hi) & np.isnan(rkhs_only.var_seen))
        # where the term-by-term enclosures did not win, leaving them out changes nothing
        lost = ~full.termwise_won
        np.testing.assert_array_equal(rkhs_only.mean_hi[lost], full.mean_hi[lost])
        z = c[:, None, :] + h[:, None, :] * rng.uniform(-1.0, 1.0, (S, P, 3))
        z[:, 0], z[:, 1] = c - h, c + h
        mu = _mean_at(pre, z.reshape(-1, 3)).reshape(S, P)
        assert np.all(mu >= rkhs_only.mean_lo[:, None]) and np.all(mu <= rkhs_only.mean_hi[:, None])
        assert np.all(rkhs_only.mean_seen_lo >= rkhs_only.mean_lo)
        assert np.all(rkhs_only.mean_seen_hi <= rkhs_only.mean_hi)


def test_threads_and_slice_sizes_do_not_change_the_bounds() -> None:
    ap = make_action("f-dkl", seed=41)
    lo, hi = boxes(42, 300)
    one = action_posterior_bounds(ap, lo, hi, bnb=BranchAndBound(threads=1))
    two = action_posterior_bounds(ap, lo, hi, bnb=BranchAndBound(threads=2))
    small = action_posterior_bounds(
        ap, lo, hi, bnb=BranchAndBound(threads=2, chunk_boxes=7, slice_subboxes=5, var_slice_subboxes=11)
    )
    for f in ("mean_lo", "mean_hi", "var_lo", "var_hi"):
        np.testing.assert_array_equal(getattr(one, f), getattr(two, f))
        np.testing.assert_allclose(getattr(one, f), getattr(small, f), rtol=0, atol=1e-9)  # BLAS blocking
    with pytest.raises(DataError, match="threads"):
        BranchAndBound(threads=-1)
    with pytest.raises(DataError, match="slice"):
        BranchAndBound(var_slice_subboxes=0)


def test_allocator_tuning_is_idempotent_and_harmless() -> None:
    from dkl2prism.tuning import keep_freed_memory_for_reuse

    first = keep_freed_memory_for_reuse()
    assert keep_freed_memory_for_reuse() == first  # set once per process
    ap = make_action("gp", seed=51, m=60)
    lo, hi = boxes(52, 40)
    pb = action_posterior_bounds(ap, lo, hi)
    assert count_outside(ap, lo, hi, pb, S=50, seed=53) == (0, 0, 0, 0)


def valid_bounds(seed: int, shape: tuple[int, ...]) -> PosteriorBounds:
    rng = np.random.default_rng(seed)
    mean_lo = rng.standard_normal(shape)
    var_lo = rng.uniform(0.0, 1e-2, shape)
    mean_hi = mean_lo + rng.uniform(0.0, 0.1, shape)
    return PosteriorBounds(mean_lo, mean_hi, var_lo, var_lo + rng.uniform(0, 1e-2, shape))


def with_entry(b: PosteriorBounds, name: str, index: tuple[int, ...], value: float) -> dict[str, np.ndarray]:
    arrays = {k: v.copy() for k, v in b.to_arrays().items()}
    arrays[name][index] = value
    return arrays


@pytest.mark.parametrize(
    "name, value, words",
    [
        ("mean_lo", np.nan, r"mean_lo has a non-finite entry \(nan\) at index \[1, 4, 2\]"),
        ("var_hi", np.nan, r"var_hi has a non-finite entry \(nan\) at index \[1, 4, 2\]"),
        ("var_lo", np.nan, r"var_lo has a non-finite entry"),
        ("mean_hi", np.inf, r"mean_hi has a non-finite entry \(inf\)"),
        ("mean_lo", 99.0, r"mean_lo > mean_hi at index \[1, 4, 2\]"),
        ("var_lo", -1e-9, r"0 <= var_lo <= var_hi; violated at index \[1, 4, 2\]"),
        ("var_lo", 1.0, r"0 <= var_lo <= var_hi; violated at index \[1, 4, 2\]"),
    ],
)
def test_posterior_bounds_bad_values_are_clear_errors(name: str, value: float, words: str) -> None:
    good = valid_bounds(1, (2, 6, 3))
    with pytest.raises(DataError, match=words):
        PosteriorBounds.from_arrays(with_entry(good, name, (1, 4, 2), value))


def test_posterior_bounds_bad_shapes_and_types_are_clear_errors() -> None:
    b = valid_bounds(2, (2, 6, 3))
    with pytest.raises(DataError, match="one shape"):
        PosteriorBounds(b.mean_lo, b.mean_hi[:, :5], b.var_lo, b.var_hi)
    with pytest.raises(DataError, match=r"one shape \(\.\.\., n_cells, n\)"):
        PosteriorBounds(*(a[0, 0] for a in b.to_arrays().values()))  # 1-D
    with pytest.raises(DataError, match="float64 numpy array, got an array of dtype float32"):
        PosteriorBounds(b.mean_lo.astype(np.float32), b.mean_hi, b.var_lo, b.var_hi)
    with pytest.raises(DataError, match="var_hi must be a float64 numpy array, got list"):
        PosteriorBounds(b.mean_lo, b.mean_hi, b.var_lo, b.var_hi.tolist())  # type: ignore[arg-type]
    with pytest.raises(DataError, match="exactly the arrays mean_lo, mean_hi, var_lo, var_hi"):
        PosteriorBounds.from_arrays({k: v for k, v in b.to_arrays().items() if k != "var_hi"})
    with pytest.raises(DataError, match="at least one part"):
        PosteriorBounds.concat([])
    with pytest.raises(DataError, match="do not fit together"):
        PosteriorBounds.concat([b, b.action(0)])
    with pytest.raises(DataError, match="do not fit together"):
        PosteriorBounds.stack([b.action(0), b.action(1).take(slice(0, 4))])
    with pytest.raises(DataError, match="out of range"):
        b.action(2)
    with pytest.raises(DataError, match="leading action axis"):
        b.action(0).action(0)
    with pytest.raises(DataError, match="one-dimensional array of cell indices"):
        b.take(np.array([[0, 1]]))
    with pytest.raises(DataError, match=r"in 0\.\.5"):
        b.take(np.array([0, 6]))
    with pytest.raises(dataclasses.FrozenInstanceError):
        b.mean_lo = b.mean_hi  # type: ignore[misc]


def test_posterior_bounds_take_concat_stack_and_arrays_round_trip() -> None:
    per_action = [valid_bounds(10 + a, (7, 3)) for a in range(3)]
    b = PosteriorBounds.stack(per_action)
    assert b.shape == (3, 7, 3) and b.n_cells == 7
    for a, part in enumerate(per_action):
        for name, arr in b.action(a).to_arrays().items():
            np.testing.assert_array_equal(arr, part.to_arrays()[name])
    cells = np.array([5, 0, 0, 3])
    picked = b.take(cells)
    assert picked.shape == (3, 4, 3)
    for name, arr in picked.to_arrays().items():
        np.testing.assert_array_equal(arr, b.to_arrays()[name][:, cells])
    mask = np.arange(7) % 2 == 0
    np.testing.assert_array_equal(b.take(mask).var_hi, b.var_hi[:, mask])
    np.testing.assert_array_equal(per_action[0].take(cells).mean_lo, per_action[0].mean_lo[cells])  # no action axis
    back = PosteriorBounds.concat([b.take(slice(0, 2)), b.take(np.arange(2, 5)), b.take(slice(5, None))])
    again = PosteriorBounds.from_arrays(back.to_arrays())
    assert list(again.to_arrays()) == ["mean_lo", "mean_hi", "var_lo", "var_hi"]  # the run directory's names
    for name, arr in again.to_arrays().items():
        np.testing.assert_array_equal(arr, b.to_arrays()[name])
    empty = b.take(np.zeros(0, dtype=np.int64))  # e.g. a refinement round that adds no cell
    assert empty.n_cells == 0 and PosteriorBounds.concat([empty, b]).n_cells == 7


def test_action_posterior_bounds_are_a_posterior_bounds() -> None:
    ap = make_action("gp", seed=61, m=40)
    lo, hi = boxes(62, 10)
    pb = action_posterior_bounds(ap, lo, hi)
    assert isinstance(pb, PosteriorBounds) and pb.shape == (10, 3)
    stacked = PosteriorBounds.stack([pb, pb])
    assert stacked.shape == (2, 10, 3) and stacked.action(1).n_cells == 10
