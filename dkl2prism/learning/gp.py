"""Exact GPs: hyper-parameters by marginal likelihood, posterior arrays in float64 (numpy).

Every (action, output dimension) pair is one independent GP with zero mean and the scaled
squared-exponential kernel k(z, z') = s2 exp(-|z - z'|^2 / (2 l^2)), one isotropic lengthscale l, on
kernel inputs z (raw states or network outputs, see posterior.py). Targets are standardised per GP,
t = (y - out_shift) / out_scale. All GPs that share a training-set size are trained together as one
*batch* (B GPs); the batch loss is the sum of the independent negative marginal log-likelihoods

    -log p(t | Z) = 1/2 t^T (K + s_n I)^{-1} t + 1/2 log det(K + s_n I) + m/2 log 2 pi,

so each GP's gradient is its own. The likelihood noise s_n starts at the known noise variance in
standardised units, noise_var / out_scale^2 (docs/calibration.md: initialising it there is what keeps the
fit from explaining the data as noise).

The fit is the one a gpytorch batch ExactGP with ExactMarginalLogLikelihood and Adam performs
(:func:`make_batch_gp` builds that model; tests/learning/test_gp.py checks loss, gradient and the whole
trajectory against it), computed with the closed-form gradient instead of autograd through the Cholesky
factorisation: the Dubins fit (21 GPs of 400 points, 150 steps) took 22.5 s against gpytorch's 65.6 s, one
after the other under load 3.5 (BENCHMARKS.md, learning speed). After training, alpha = (K + s_n I)^{-1} t
and L = chol(K + s_n I) are recomputed here in float64 from the trained (l, s2, s_n), so the stored
posterior does not depend on the fit's internals.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import gpytorch
import numpy as np
import torch
from scipy.linalg import cho_solve, cholesky

from dkl2prism.learning.threads import single_threaded

NOISE_FLOOR = 1e-8  # smallest standardised likelihood noise the fit may reach (numerical floor only)
JITTER_TRIES = 6  # Cholesky retries with growing jitter during the fit (as gpytorch's cholesky_max_tries(6))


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
    """Maximise each GP's exact marginal likelihood with Adam; return the trained hyper-parameters.

    The optimisation is gpytorch's (same parameters, transforms, initial values, loss and Adam steps as
    :func:`make_batch_gp` with ``ExactMarginalLogLikelihood``; tests/learning/test_gp.py compares the two),
    but the loss and its gradient are computed here in closed form (:func:`_loss_and_grad`), in well under
    half the time: gpytorch differentiates through the Cholesky factorisation and the kernel."""
    z = np.asarray(z, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    with single_threaded():  # small Cholesky factors: see threads.py
        raw, _ = _fit(z, t, np.asarray(noise_init, dtype=np.float64), steps, lr)
    ls, s2, noise = _constrained(raw)
    return [GPHyper(float(a), float(b), float(c)) for a, b, c in zip(ls.numpy(), s2.numpy(), noise.numpy())]


def _constrained(raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(lengthscale, outputscale, noise) from the unconstrained columns of ``raw`` (B, 3), with gpytorch's
    transforms: l = softplus(r_0), s2 = softplus(r_1) (``Positive``), s_n = softplus(r_2) + NOISE_FLOOR
    (``GreaterThan(NOISE_FLOOR)``)."""
    sp = torch.nn.functional.softplus
    return sp(raw[:, 0]), sp(raw[:, 1]), sp(raw[:, 2]) + NOISE_FLOOR


def _fit(z: np.ndarray, t: np.ndarray, noise_init: np.ndarray, steps: int, lr: float
         ) -> tuple[torch.Tensor, list[np.ndarray]]:
    """Adam on the unconstrained hyper-parameters of B GPs at once; returns them (B, 3) and the loss of
    every GP at every step (each (B,), the per-point negative log marginal likelihood before that step).

    Initial values are gpytorch's: raw lengthscale and outputscale 0 (l = s2 = log 2) and the noise at
    ``noise_init`` (floored at 10 NOISE_FLOOR, as :func:`make_batch_gp` sets it)."""
    zt = torch.as_tensor(z, dtype=torch.float64)
    tt = torch.as_tensor(t, dtype=torch.float64)
    # Squared distances |z_i - z_k|^2 (B, m, m) do not depend on the hyper-parameters: computed once, as a
    # sum of exact coordinate differences (no cancellation in |z_i|^2 + |z_k|^2 - 2 z_i.z_k).
    d2 = sum(((zt[:, :, None, c] - zt[:, None, :, c]) ** 2 for c in range(zt.shape[2])),
             start=torch.zeros(zt.shape[0], zt.shape[1], zt.shape[1], dtype=torch.float64))
    n0 = np.maximum(noise_init, 10 * NOISE_FLOOR) - NOISE_FLOOR
    raw = torch.zeros(zt.shape[0], 3, dtype=torch.float64)
    raw[:, 2] = torch.as_tensor(n0 + np.log(-np.expm1(-n0)))  # softplus^{-1}(n0) = n0 + log(1 - e^{-n0})
    raw.requires_grad_(True)
    opt = torch.optim.Adam([raw], lr=lr)
    m = zt.shape[1]
    log2pi = m * math.log(2.0 * math.pi)
    losses = []
    for _ in range(steps):
        with torch.no_grad():
            ls, s2, noise = _constrained(raw)
            loss, grad = _loss_and_grad(d2, tt, ls, s2, noise, log2pi)
        # Chain rule through the softplus transforms: d softplus(r)/dr = sigmoid(r).
        raw.grad = grad * torch.sigmoid(raw)
        opt.step()
        losses.append(loss.numpy().copy())
    return raw.detach(), losses


def _loss_and_grad(d2: torch.Tensor, t: torch.Tensor, ls: torch.Tensor, s2: torch.Tensor, noise: torch.Tensor,
                   log2pi: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per GP b, the negative log marginal likelihood per training point of targets t under N(0, A),

        l = (1/(2m)) [t^T A^{-1} t + log det A + m log 2 pi],   A = s2 K0 + s_n I,
        K0 = exp(-D2 / (2 l^2)),  D2 the squared distances,

    (what ``-ExactMarginalLogLikelihood`` returns: it divides by m too), and its gradient (B, 3) with respect
    to (l, s2, s_n). With alpha = A^{-1} t and dl/dtheta = (1/(2m)) tr((A^{-1} - alpha alpha^T) dA/dtheta)
    (from d(t^T A^{-1} t) = -alpha^T dA alpha and d log det A = tr(A^{-1} dA)):

        dA/ds_n = I                  -> (tr A^{-1} - |alpha|^2) / (2m)
        dA/ds2  = K0 = (A - s_n I)/s2  -> (m - s_n tr A^{-1} - t.alpha + s_n |alpha|^2) / (2m s2)
        dA/dl   = s2 K0 o D2 / l^3   -> s2 (tr(A^{-1} M) - alpha^T M alpha) / (2m l^3),  M = K0 o D2

    (o the element-wise product). One Cholesky factor L gives log det A = 2 sum log L_ii and, through
    ``cholesky_inverse``, A^{-1} (and from it alpha): about three factorisations' cost in all, where
    differentiating through the factorisation and the kernel (gpytorch) costs several more."""
    m = t.shape[-1]
    k0 = torch.exp(d2 * (-0.5 / (ls**2)[:, None, None]))
    a = k0 * s2[:, None, None]
    a.diagonal(dim1=-2, dim2=-1).add_(noise[:, None])
    chol = _safe_cholesky(a)
    # A^{-1} is symmetric; torch returns it in column-major layout, so its transpose is the same matrix
    # stored contiguously (the flat dot product below would otherwise copy it).
    ainv = torch.cholesky_inverse(chol).mT
    # alpha = A^{-1} t from the inverse needed anyway: a product of m^2 operations per GP, where a
    # triangular solve per GP costs more in call overhead (measured, 21 GPs of m = 400 points).
    alpha = torch.bmm(ainv, t.unsqueeze(-1))  # (B, m, 1)
    t_alpha = (t.unsqueeze(-1) * alpha).sum(dim=(1, 2))
    a2 = (alpha * alpha).sum(dim=(1, 2))
    logdet = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    loss = 0.5 * (t_alpha + logdet + log2pi) / m
    tr_inv = torch.diagonal(ainv, dim1=-2, dim2=-1).sum(-1)
    k0.mul_(d2)  # M = K0 o D2, in place (K0 itself is no longer needed)
    b_, m2 = k0.shape[0], m * m
    # tr(A^{-1} M) = sum_ik (A^{-1})_ik M_ik (both symmetric) as one dot product per GP, no temporary
    tr_m = torch.bmm(ainv.reshape(b_, 1, m2), k0.reshape(b_, m2, 1)).reshape(b_)
    a_m_a = (alpha * torch.bmm(k0, alpha)).sum(dim=(1, 2))
    g_noise = (tr_inv - a2) / (2 * m)
    g_s2 = (m - noise * tr_inv - t_alpha + noise * a2) / (2 * m * s2)
    g_ls = s2 * (tr_m - a_m_a) / (2 * m * ls**3)
    return loss, torch.stack([g_ls, g_s2, g_noise], dim=1)


def _safe_cholesky(a: torch.Tensor) -> torch.Tensor:
    """Lower Cholesky factors of the batch ``a``; where one fails, jitter 1e-8, 1e-7, ... (up to 6 tries,
    gpytorch's float64 rule under ``cholesky_max_tries(6)``) is added to that matrix's diagonal only."""
    chol, info = torch.linalg.cholesky_ex(a)
    if not torch.any(info):
        return chol
    if torch.isnan(a).any():
        raise np.linalg.LinAlgError("GP hyper-parameter fit: the kernel matrix has NaN entries")
    a = a.clone()
    added = 0.0
    for i in range(JITTER_TRIES):
        jitter = 1e-8 * 10**i
        a.diagonal(dim1=-2, dim2=-1).add_(((info > 0) * (jitter - added)).to(a.dtype)[:, None])
        added = jitter
        chol, info = torch.linalg.cholesky_ex(a)
        if not torch.any(info):
            return chol
    raise np.linalg.LinAlgError(f"GP hyper-parameter fit: kernel matrix not positive definite even with "
                                f"jitter {added:.1e} on the diagonal")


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
