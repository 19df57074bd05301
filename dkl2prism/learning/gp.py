"""Exact GPs: hyper-parameters by marginal likelihood (gpytorch), posterior arrays in float64 (numpy).

Every (action, output dimension) pair is one independent GP with zero mean and the scaled
squared-exponential kernel k(z, z') = s2 exp(-|z - z'|^2 / (2 l^2)), one isotropic lengthscale l, on
kernel inputs z (raw states or network outputs, see posterior.py). Targets are standardised per GP,
t = (y - out_shift) / out_scale. All GPs that share a training-set size are trained together as one
gpytorch *batch* GP (batch_shape = number of GPs); the batch loss is the sum of the independent negative
marginal log-likelihoods

    -log p(t | Z) = 1/2 t^T (K + s_n I)^{-1} t + 1/2 log det(K + s_n I) + m/2 log 2 pi,

so each GP's gradient is its own. The likelihood noise s_n starts at the known noise variance in
standardised units, noise_var / out_scale^2 (docs/calibration.md: initialising it there is what keeps the
fit from explaining the data as noise).

After training, alpha = (K + s_n I)^{-1} t and L = chol(K + s_n I) are recomputed here in float64 from
the trained (l, s2, s_n), so the stored posterior does not depend on gpytorch's internals.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gpytorch
import numpy as np
import torch
from scipy.linalg import cho_solve, cholesky

from dkl2prism.learning.threads import single_threaded

NOISE_FLOOR = 1e-8  # smallest standardised likelihood noise gpytorch may reach (numerical floor only)


@dataclass(frozen=True)
class GPHyper:
    """Trained hyper-parameters of one GP (standardised-target units)."""

    lengthscale: float
    outputscale: float
    noise: float


class _BatchExactGP(gpytorch.models.ExactGP):
    def __init__(self, z: torch.Tensor, t: torch.Tensor, likelihood: gpytorch.likelihoods.GaussianLikelihood):
        super().__init__(z, t, likelihood)
        batch = torch.Size([z.shape[0]])
        self.mean_module = gpytorch.means.ZeroMean(batch_shape=batch)
        self.covar_module = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.RBFKernel(batch_shape=batch), batch_shape=batch
        )

    def forward(self, z: torch.Tensor) -> gpytorch.distributions.MultivariateNormal:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(z), self.covar_module(z))


def make_batch_gp(z: np.ndarray, t: np.ndarray, noise_init: np.ndarray
                  ) -> tuple[_BatchExactGP, gpytorch.likelihoods.GaussianLikelihood]:
    """A float64 batch GP on kernel inputs z (B, m, p) and standardised targets t (B, m)."""
    zt = torch.as_tensor(z, dtype=torch.float64)
    tt = torch.as_tensor(t, dtype=torch.float64)
    batch = torch.Size([z.shape[0]])
    likelihood = gpytorch.likelihoods.GaussianLikelihood(
        batch_shape=batch, noise_constraint=gpytorch.constraints.GreaterThan(NOISE_FLOOR)
    ).double()
    model = _BatchExactGP(zt, tt, likelihood).double()
    likelihood.noise = torch.as_tensor(np.maximum(noise_init, 10 * NOISE_FLOOR), dtype=torch.float64)[:, None]
    return model, likelihood


def train_batch_gp(z: np.ndarray, t: np.ndarray, noise_init: np.ndarray, steps: int, lr: float
                   ) -> list[GPHyper]:
    """Maximise each GP's exact marginal likelihood with Adam; return the trained hyper-parameters."""
    with single_threaded():  # small Cholesky factors: see threads.py
        return _train(z, t, noise_init, steps, lr)


def _train(z: np.ndarray, t: np.ndarray, noise_init: np.ndarray, steps: int, lr: float) -> list[GPHyper]:
    model, likelihood = make_batch_gp(z, t, noise_init)
    model.train()
    likelihood.train()
    opt = torch.optim.Adam(model.parameters(), lr=lr)  # includes the likelihood's noise
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, model)
    zt, tt = model.train_inputs[0], model.train_targets
    with gpytorch.settings.max_cholesky_size(100_000), gpytorch.settings.cholesky_max_tries(6):
        for _ in range(steps):
            opt.zero_grad(set_to_none=True)
            loss = -mll(model(zt), tt).sum()
            loss.backward()
            opt.step()
    return hypers_of(model, likelihood)


def hypers_of(model: _BatchExactGP, likelihood: gpytorch.likelihoods.GaussianLikelihood) -> list[GPHyper]:
    ls = model.covar_module.base_kernel.lengthscale.detach().reshape(-1).numpy()
    s2 = model.covar_module.outputscale.detach().reshape(-1).numpy()
    noise = likelihood.noise.detach().reshape(-1).numpy()
    return [GPHyper(float(a), float(b), float(c)) for a, b, c in zip(ls, s2, noise)]


def se_kernel(z1: np.ndarray, z2: np.ndarray, lengthscale: float, outputscale: float) -> np.ndarray:
    """s2 exp(-|z1 - z2|^2 / (2 l^2)) for z1 (N, p), z2 (M, p), float64."""
    d2 = np.sum(z1 * z1, axis=1)[:, None] + np.sum(z2 * z2, axis=1)[None, :] - 2.0 * z1 @ z2.T
    return outputscale * np.exp(-np.maximum(d2, 0.0) / (2.0 * lengthscale**2))


def posterior_arrays(z: np.ndarray, t: np.ndarray, hyper: GPHyper) -> tuple[np.ndarray, np.ndarray]:
    """(alpha, L): alpha = (K + s_n I)^{-1} t, L lower Cholesky of K + s_n I, in float64."""
    k = se_kernel(z, z, hyper.lengthscale, hyper.outputscale)
    k[np.diag_indices_from(k)] += hyper.noise
    chol = cholesky(k, lower=True)
    alpha = cho_solve((chol, True), t)
    return alpha, chol


def stable_hyper(z: np.ndarray, hyper: GPHyper) -> GPHyper:
    """``hyper`` with the noise raised (by factors of 10 from 1e-10 s2) until K + s_n I factors in float64.

    Raising the likelihood noise only widens the posterior variance, so the fallback is conservative; the
    returned noise is the one the stored posterior uses."""
    noise = hyper.noise
    for _ in range(8):
        k = se_kernel(z, z, hyper.lengthscale, hyper.outputscale)
        k[np.diag_indices_from(k)] += noise
        try:
            cholesky(k, lower=True)
            return GPHyper(hyper.lengthscale, hyper.outputscale, noise)
        except np.linalg.LinAlgError:
            noise = max(noise * 10.0, 1e-10 * hyper.outputscale)
    raise np.linalg.LinAlgError("kernel matrix is not positive definite even with added noise")


def group_by_size(sizes: Sequence[int]) -> dict[int, list[int]]:
    """Indices of the GPs grouped by training-set size (each group is one batch GP)."""
    groups: dict[int, list[int]] = {}
    for i, m in enumerate(sizes):
        groups.setdefault(int(m), []).append(i)
    return groups
