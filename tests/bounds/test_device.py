"""The bounds on a torch device (bounds/device.py): the torch path run on torch's CPU device in CI (sampled
soundness, agreement with numpy, the device in the stage keys, the placement checks), and on a GPU where
one is visible (cuda against cpu)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dkl2prism.bounds import BranchAndBound, action_posterior_bounds
from dkl2prism.bounds.crown import relax_network, relax_network_split
from dkl2prism.bounds.device import NUMPY, TorchOps, check_device, kernel_ops, placement
from dkl2prism.errors import ConfigError, DataError
from tests.bounds.test_posterior import boxes, count_outside, make_action, make_net

BOUNDS = ("mean_lo", "mean_hi", "var_lo", "var_hi")
TORCH_CPU = BranchAndBound(torch_device="cpu")
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA GPU visible to torch here")


@pytest.mark.parametrize("kind", ["gp", "nngp", "f-dkl", "s-dkl"])
def test_torch_backend_is_sound_and_agrees_with_numpy(kind: str) -> None:
    """Torch float64 on the CPU: the bounds contain the posterior mean and variance at 1.1e5 sampled points
    per bound kind (boxes, thin boxes and points), and equal the numpy bounds to within 1e-9 (the two may
    differ in the last bits of a product, or where a rounding flips a branch-and-bound decision)."""
    ap = make_action(kind, seed=1)
    lo, hi = boxes(2, 120)
    ref = action_posterior_bounds(ap, lo, hi)
    tb = action_posterior_bounds(ap, lo, hi, bnb=TORCH_CPU)
    assert count_outside(ap, lo, hi, tb, S=300, seed=3) == (0, 0, 0, 0)
    for f in BOUNDS:
        np.testing.assert_allclose(getattr(tb, f), getattr(ref, f), rtol=0, atol=1e-9)


@pytest.mark.parametrize("kind", ["gp", "f-dkl"])
def test_torch_backend_deep_splitting_and_reduced_enclosures_are_sound(kind: str) -> None:
    """More halvings (the reduced enclosures on most halves, inherited variance) and no splitting at all."""
    ap = make_action(kind, seed=11, m=80)
    lo, hi = boxes(12, 60)
    deep = action_posterior_bounds(ap, lo, hi, bnb=BranchAndBound(max_rounds=5, torch_device="cpu"))
    flat = action_posterior_bounds(ap, lo, hi, bnb=BranchAndBound(max_rounds=0, torch_device="cpu"))
    assert count_outside(ap, lo, hi, deep, S=200, seed=13) == (0, 0, 0, 0)
    assert count_outside(ap, lo, hi, flat, S=200, seed=14) == (0, 0, 0, 0)
    assert np.all(deep.mean_hi - deep.mean_lo <= flat.mean_hi - flat.mean_lo + 1e-9)


def test_torch_sub_box_kernels_match_numpy_to_rounding() -> None:
    """The enclosures' kernels themselves (every field, the attained values and which enclosure won), on
    tensors: equal to the numpy kernels up to rounding far inside the margins."""
    from dkl2prism.bounds.enclosures import _bound_subboxes, _prepare, _variance_bounds

    ap = make_action("f-dkl", seed=21, m=150)
    xp = kernel_ops("cpu")
    rng = np.random.default_rng(22)
    for dp in ap.dims:
        pre = _prepare(dp)
        zt = pre.z_train
        c = rng.uniform(zt.min(0), zt.max(0), (300, 3))
        h = rng.uniform(0.0, 0.3, (300, 3)) * (zt.max(0) - zt.min(0)) / 4
        h[:30] = 0.0
        for tw in (True, False):
            ref = _bound_subboxes(pre, c, h, termwise=tw)
            got = _bound_subboxes(pre, xp.asarray(c), xp.asarray(h), termwise=tw, xp=xp)
            for f in ("mean_lo", "mean_hi", "mean_seen_lo", "mean_seen_hi"):
                np.testing.assert_allclose(getattr(got, f), getattr(ref, f), rtol=0, atol=0.01 * pre.mean_margin_base)
            for f in ("var_lo", "var_hi", "var_seen"):
                np.testing.assert_allclose(getattr(got, f), getattr(ref, f), rtol=0, atol=0.01 * pre.var_margin)
            assert isinstance(got.mean_lo, np.ndarray) and got.mean_lo.dtype == np.float64
        v_ref = _variance_bounds(pre, c, h)
        v_got = _variance_bounds(pre, xp.asarray(c), xp.asarray(h), xp)
        for a, b in zip(v_got, v_ref):
            np.testing.assert_allclose(a, b, rtol=0, atol=0.01 * pre.var_margin)


def test_numpy_namespace_is_numpy_itself() -> None:
    """The default backend hands out numpy's own functions, so the CPU path computes what it computed before
    the port (tests/test_pinned.py pins the resulting IMDP)."""
    assert kernel_ops(None) is NUMPY
    assert NUMPY.exp is np.exp and NUMPY.einsum is np.einsum and NUMPY.maximum is np.maximum
    assert isinstance(kernel_ops("cpu"), TorchOps) and kernel_ops("cpu") is kernel_ops("cpu")
    assert kernel_ops("cpu").asarray(np.ones(2)).dtype == torch.float64


def test_crown_on_a_torch_device_object_equals_the_default() -> None:
    """relax_network's device path (maps and boxes moved with .to, results back with .cpu) on the CPU device:
    bit for bit the default, also through relax_network_split."""
    net = make_net(3)
    lo, hi = boxes(4, 90)
    a = relax_network(net, lo, hi)
    b = relax_network(net, lo, hi, device=torch.device("cpu"))
    s_a = relax_network_split(net, lo, hi, (2, 1, 2))
    s_b = relax_network_split(net, lo, hi, (2, 1, 2), device="cpu")
    for f in ("A_lo", "b_lo", "A_hi", "b_hi", "out_lo", "out_hi"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
        np.testing.assert_array_equal(getattr(s_a, f), getattr(s_b, f))


def test_device_checks_and_the_run_log_line() -> None:
    check_device("cpu")
    with pytest.raises(ConfigError, match="compute.device must be one of 'cpu', 'cuda', got 'gpu'"):
        check_device("gpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match=r"compute\.device = 'cuda' was asked, but torch\.cuda\.is_available"):
            check_device("cuda")
    with pytest.raises(DataError, match="interval_cholesky has only the numpy form"):
        BranchAndBound(torch_device="cuda", interval_cholesky=True)
    line = placement("cuda")
    assert "on cuda" in line and "on the CPU" in line and "TF32 off" in line
    assert "numpy" in placement("cpu")


def test_the_device_is_in_the_bounding_keys_only_off_the_cpu() -> None:
    """Keys on "cpu" are those of inputs built without a device (so existing caches stay valid); "cuda"
    gives other keys for both bounding stages."""
    from dkl2prism.bounds.stage import PosteriorInputs, PosteriorStage, RelaxationInputs, RelaxationStage
    from dkl2prism.partition.partition import grid_partition
    from dkl2prism.rounds import RoundPlan
    from dkl2prism.systems import Box

    part = grid_partition(Box(np.zeros(2), np.ones(2)), np.array([0.5, 0.5]), {})
    plan = RoundPlan.initial(part)
    rel = RelaxationStage()
    post = PosteriorStage()

    def keys(*device: str) -> tuple[str, str]:
        on = {"device": device[0]} if device else {}
        r = RelaxationInputs(None, "learn", plan, None, (1, 1), **on)
        p = PosteriorInputs(None, plan, None, "relax", None, **on)  # type: ignore[arg-type]
        return rel.key(r), post.key(p)

    assert keys("cpu") == keys()
    cuda = keys("cuda")
    assert cuda[0] != keys()[0] and cuda[1] != keys()[1]


@needs_cuda
def test_cuda_bounds_match_the_cpu_and_are_sound() -> None:
    """On a GPU: CROWN and the posterior bounds of a small task on cuda contain the sampled values and equal
    the CPU's up to rounding."""
    from dkl2prism.bounds.stage import posterior_on_boxes

    ap = make_action("s-dkl", seed=7)
    lo, hi = boxes(8, 150)
    r_cpu = relax_network(ap.network, lo, hi)
    r_gpu = relax_network(ap.network, lo, hi, device="cuda")
    for f in ("A_lo", "b_lo", "A_hi", "b_hi", "out_lo", "out_hi"):
        np.testing.assert_allclose(getattr(r_gpu, f), getattr(r_cpu, f), rtol=0, atol=1e-9)
    for kind in ("gp", "f-dkl", "s-dkl"):
        ap = make_action(kind, seed=7)
        model = type("Model", (), {"actions": (ap,)})()
        rel = None if ap.network is None else (relax_network(ap.network, lo, hi, device="cuda"),)
        gpu = posterior_on_boxes(model, lo, hi, rel, device="cuda")
        cpu = posterior_on_boxes(model, lo, hi, rel)
        assert count_outside(ap, lo, hi, gpu.action(0), S=300, seed=9) == (0, 0, 0, 0)
        for f in BOUNDS:
            np.testing.assert_allclose(getattr(gpu, f), getattr(cpu, f), rtol=0, atol=1e-9)
    assert torch.backends.cuda.matmul.allow_tf32 is False and torch.backends.cudnn.allow_tf32 is False
