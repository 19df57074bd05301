"""The GP hyper-parameter fit (learning/gp.py) against gpytorch, the reference it reproduces: the same loss,
the same gradient, and the same Adam trajectory, only computed with the closed-form gradient."""

from __future__ import annotations

import gpytorch
import numpy as np
import pytest
import torch

from dkl2prism.learning.gp import _constrained, _fit, _loss_and_grad, _safe_cholesky, make_batch_gp, train_batch_gp


def _problem(seed: int, b: int = 3, m: int = 40, p: int = 2):
    rng = np.random.default_rng(seed)
    z = rng.uniform(-1, 1, size=(b, m, p))
    t = np.sin(3 * z[..., 0]) + 0.1 * rng.normal(size=(b, m))
    t = (t - t.mean(axis=1, keepdims=True)) / t.std(axis=1, keepdims=True)
    return z, t, rng.uniform(0.005, 0.2, size=b)


def _gpytorch_fit(z, t, noise_init, steps, lr):
    """The former implementation: gpytorch's ExactMarginalLogLikelihood, differentiated by autograd."""
    model, likelihood = make_batch_gp(z, t, noise_init)
    model.train()
    likelihood.train()
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, model)
    zt, tt = model.train_inputs[0], model.train_targets
    with gpytorch.settings.max_cholesky_size(100_000), gpytorch.settings.cholesky_max_tries(6):
        for _ in range(steps):
            opt.zero_grad(set_to_none=True)
            loss = -mll(model(zt), tt).sum()
            loss.backward()
            opt.step()
    return (model.covar_module.base_kernel.lengthscale.detach().reshape(-1).numpy(),
            model.covar_module.outputscale.detach().reshape(-1).numpy(),
            likelihood.noise.detach().reshape(-1).numpy())


def test_loss_and_gradient_equal_gpytorch():
    z, t, noise = _problem(0)
    raw = torch.tensor([[0.3, -0.2, -3.0], [-0.5, 0.4, -2.0], [1.0, 0.0, -4.0]], dtype=torch.float64)
    ls, s2, sn = _constrained(raw)
    zt, tt = torch.as_tensor(z), torch.as_tensor(t)
    d2 = ((zt[:, :, None, :] - zt[:, None, :, :]) ** 2).sum(-1)
    ours, g = _loss_and_grad(d2, tt, ls, s2, sn, 40 * np.log(2 * np.pi))
    g_ours = g * torch.sigmoid(raw)  # with respect to the raw (softplus) parameters, as gpytorch's

    model, likelihood = make_batch_gp(z, t, noise)
    with torch.no_grad():
        model.covar_module.base_kernel.raw_lengthscale.copy_(raw[:, 0].detach().reshape(3, 1, 1))
        model.covar_module.raw_outputscale.copy_(raw[:, 1].detach())
        likelihood.noise_covar.raw_noise.copy_(raw[:, 2].detach().reshape(3, 1))
    model.train()
    likelihood.train()
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, model)
    with gpytorch.settings.max_cholesky_size(100_000):
        ref = -mll(model(model.train_inputs[0]), model.train_targets)
    ref.sum().backward()
    g_ref = torch.stack([model.covar_module.base_kernel.raw_lengthscale.grad.reshape(-1),
                         model.covar_module.raw_outputscale.grad.reshape(-1),
                         likelihood.noise_covar.raw_noise.grad.reshape(-1)], dim=1)
    np.testing.assert_allclose(ours.numpy(), ref.detach().numpy(), rtol=1e-10)
    np.testing.assert_allclose(g_ours.numpy(), g_ref.numpy(), rtol=1e-7, atol=1e-12)


@pytest.mark.parametrize("seed", [1, 2])
def test_training_follows_gpytorch_trajectory(seed):
    z, t, noise = _problem(seed)
    ours = train_batch_gp(z, t, noise, steps=60, lr=0.1)
    ls, s2, sn = _gpytorch_fit(z, t, noise, steps=60, lr=0.1)
    np.testing.assert_allclose([h.lengthscale for h in ours], ls, rtol=1e-6)
    np.testing.assert_allclose([h.outputscale for h in ours], s2, rtol=1e-6)
    np.testing.assert_allclose([h.noise for h in ours], sn, rtol=1e-6)


def test_fit_reports_decreasing_loss_and_is_deterministic():
    z, t, noise = _problem(3)
    raw1, losses = _fit(z, t, noise, 80, 0.1)
    raw2, _ = _fit(z, t, noise, 80, 0.1)
    assert torch.equal(raw1, raw2)
    assert len(losses) == 80 and np.all(losses[-1] < losses[0])


def test_safe_cholesky_jitters_only_the_failing_matrix():
    good = torch.eye(3, dtype=torch.float64)[None] * 2.0
    v = torch.tensor([1.0, 1.0, 1.0], dtype=torch.float64)
    singular = (v[:, None] * v[None, :])[None]  # rank 1: needs jitter
    chol = _safe_cholesky(torch.cat([good, singular]))
    torch.testing.assert_close(chol[0], torch.linalg.cholesky(good[0]))  # untouched
    rebuilt = chol[1] @ chol[1].T
    assert torch.all(torch.isfinite(chol)) and (rebuilt - singular[0]).abs().max() < 1e-3
    with pytest.raises(np.linalg.LinAlgError, match="not positive definite"):
        _safe_cholesky(-torch.eye(2, dtype=torch.float64)[None])
