"""The learned model as plain float64 arrays: the contract between learning and bounds.

For action a and output dimension j the model's posterior of f_j(x, a) is

    mean(x) = m0(x) + out_shift + out_scale * k(z(x), Z) @ alpha
    var(x)  = var_scale * (s2 - k(z(x), Z) @ (K + noise I)^{-1} @ k(Z, z(x))) + var_floor

with the scaled squared-exponential kernel k(z, z') = s2 * exp(-|z - z'|^2 / (2 l^2)) on kernel inputs
z(x), training kernel inputs Z (m, p), alpha = (K + noise I)^{-1} y_train (y_train standardised by
out_shift/out_scale), and L the lower Cholesky factor of K + noise I. Which z(x) and m0(x) is set by
``kernel_input``:

- "state":   z(x) = x (GP; NN-GP's residual GP), p = n
- "net_all": z(x) = g(x), all network outputs (F-DKL), p = n
- "net_j":   z(x) = g(x)_j, output j only (S-DKL), p = 1

and ``mean_net``: m0(x) = g(x)_j for NN-GP (the network predicts the mean; the GP the residual), else 0.
``var_scale`` = out_scale**2 * calibration inflation (>= out_scale**2 when calibrated) and ``var_floor`` ≥ 0
an additive calibration floor (see learning/calibration.py). ``network`` is a
plain ``nn.Sequential`` of Linear/ReLU on raw states x (any input/output normalisation folded into its
first and last Linear layers), so the bounds stage can relax it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

KERNEL_INPUTS = ("state", "net_all", "net_j")


@dataclass(frozen=True)
class DimPosterior:
    kernel_input: str  # one of KERNEL_INPUTS
    dim: int  # output dimension j
    z_train: np.ndarray  # (m, p) float64
    alpha: np.ndarray  # (m,) float64
    chol: np.ndarray  # (m, m) lower Cholesky of K + noise I, float64
    lengthscale: float
    outputscale: float  # s2
    noise: float  # learned likelihood noise variance (of the standardised targets)
    out_shift: float
    out_scale: float
    var_scale: float
    mean_net: bool = False  # NN-GP: add g(x)_j to the mean
    var_floor: float = 0.0  # additive calibration floor on the variance (raw units)

    def __post_init__(self) -> None:
        if self.kernel_input not in KERNEL_INPUTS:
            raise ValueError(f"kernel_input must be one of {KERNEL_INPUTS}, got {self.kernel_input!r}")
        m = self.z_train.shape[0]
        if self.alpha.shape != (m,) or self.chol.shape != (m, m):
            raise ValueError("alpha and chol must match z_train's number of rows")
        if not (self.lengthscale > 0 and self.outputscale > 0 and self.noise > 0 and self.var_scale > 0):
            raise ValueError("kernel hyper-parameters must be positive")
        if not (np.isfinite(self.var_floor) and self.var_floor >= 0):
            raise ValueError("var_floor must be a finite number >= 0")

    def kernel(self, z: np.ndarray) -> np.ndarray:
        """k(z, Z) of shape (N, m) for kernel inputs z of shape (N, p)."""
        d2 = (
            np.sum(z * z, axis=1)[:, None]
            + np.sum(self.z_train * self.z_train, axis=1)[None, :]
            - 2.0 * z @ self.z_train.T
        )
        return self.outputscale * np.exp(-np.maximum(d2, 0.0) / (2.0 * self.lengthscale**2))

    def predict_from_kernel_input(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(mean, var) of the GP part at kernel inputs z, without m0."""
        from scipy.linalg import solve_triangular

        kz = self.kernel(z)
        mean = self.out_shift + self.out_scale * (kz @ self.alpha)
        v = solve_triangular(self.chol, kz.T, lower=True)
        var = self.var_scale * np.maximum(self.outputscale - np.sum(v * v, axis=0), 0.0) + self.var_floor
        return mean, var


@dataclass(frozen=True)
class ActionPosterior:
    """All output dimensions of one action, sharing one network (or none for the GP)."""

    network: nn.Sequential | None
    dims: tuple[DimPosterior, ...]

    def kernel_inputs(self, x: np.ndarray, j: int, g: np.ndarray | None = None) -> np.ndarray:
        kind = self.dims[j].kernel_input
        if kind == "state":
            return x
        if g is None:
            g = network_forward(self.network, x)
        return g if kind == "net_all" else g[:, j : j + 1]

    def predict(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and variance (N, n) at states x (N, n), float64."""
        x = np.asarray(x, dtype=np.float64)
        g = network_forward(self.network, x) if self.network is not None else None
        means, vars_ = [], []
        for j, dp in enumerate(self.dims):
            mu, var = dp.predict_from_kernel_input(self.kernel_inputs(x, j, g))
            if dp.mean_net:
                assert g is not None
                mu = mu + g[:, j]
            means.append(mu)
            vars_.append(var)
        return np.stack(means, axis=1), np.stack(vars_, axis=1)


def network_forward(net: nn.Sequential | None, x: np.ndarray) -> np.ndarray:
    """g(x) in float64 (a float64 copy of the network, so bounds and predictions agree)."""
    if net is None:
        raise ValueError("this posterior has no network")
    net64 = _as_float64(net)
    with torch.no_grad():
        return net64(torch.as_tensor(np.asarray(x, dtype=np.float64))).numpy()


def _as_float64(net: nn.Sequential) -> nn.Sequential:
    p = next(net.parameters())
    if p.dtype == torch.float64:
        return net
    import copy

    return copy.deepcopy(net).double()
