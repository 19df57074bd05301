"""Where the bounding arithmetic runs: ``[compute] device`` ("cpu" or "cuda"), and the array backend of the
kernel enclosures.

What runs where
  * CROWN (bounds/crown.py) is torch already: with device "cuda" its batched backward products run on the
    GPU, in float64; the outward widening (``_widened``: magnitudes, margins, concretisation) stays on the
    CPU in numpy, on the results brought back.
  * The kernel enclosures (bounds/enclosures.py: ``_bound_subboxes`` with its term-by-term, RKHS and
    Taylor mean bounds and the attained values, ``_variance_bounds``/``_variance_taylor`` with the
    triangular product by L^{-1}) are written once over an array namespace ``xp``: :data:`NUMPY` (the numpy
    module itself plus scipy's trmm: today's path, bit for bit) or :class:`TorchOps` on a torch device.
    These per-sub-box (S, m) products are where the posterior stage spends its time (profiled on the 2D and
    Dubins posterior stages, BENCHMARKS.md).
  * On the CPU in numpy whatever the device: ``_prepare`` (the float64 Cholesky check, L^{-1}, margins;
    once per output dimension), branch and bound's bookkeeping (``_bnb_chunk``: O(S) maxima, splitting,
    pruning), the 1-D grid's range queries (grid1d.py), the map back to state units with its outward
    rounding (posterior.py), the interval-Cholesky reference form (reference.py; refused with a device:
    :class:`~dkl2prism.bounds.branch_bound.BranchAndBound`), the transition intervals and everything after.

Soundness on any device (docs/soundness.md §3–4). Every rounding allowance in CROWN and in the enclosures
is an a-priori bound: a computed sum of n products obeys |fl(Σ x_i y_i) − Σ x_i y_i| ≤ γ_n Σ |x_i y_i|
(γ_n = n u / (1 − n u), u = 2^-53) whatever the order of the summation and whether products are fused
with the additions (an FMA rounds once where a multiply-add rounds twice, so it only tightens the bound);
element-wise functions are within a few ulp (CUDA documents ≤ 1 ulp for double exp and expm1 and correct
rounding for sqrt and division; glibc's are below 1 ulp), and the margins are ~100× the resulting
estimates. No bound relies on one summation order, on a particular blocking of a product, or on the GPU
reproducing the CPU's bits: the same margins make the CPU and the GPU results sound, and the two differ
only far inside them (tested: tests/bounds/test_device.py). Only float64 is used; TF32 (which would round
float32 products to 10 mantissa bits) is switched off explicitly although it never applies to float64.

The device changes the bits of the bounds, not their soundness, so it is part of the relaxation and
posterior-bounds cache keys when it is not "cpu" (bounds/stage.py).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from scipy.linalg.blas import dtrmm

from dkl2prism.errors import ConfigError

DEVICES = ("cpu", "cuda")
logger = logging.getLogger("dkl2prism")

# Sub-boxes per kernel call on a GPU: a (slice, m) float64 temporary is 52 MB at m = 400, and the calls
# must be few (each launches some 100 kernels); on the CPU the cache-sized slices of BranchAndBound stay.
_DEVICE_SLICE_SUBBOXES = 16384


def check_device(device: str) -> None:
    """ConfigError unless ``device`` ("cpu" or "cuda") can run here: "cuda" needs torch built with CUDA and
    a visible GPU. Called by the runner before anything is written."""
    if device not in DEVICES:
        raise ConfigError(f"compute.device must be one of 'cpu', 'cuda', got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        built = torch.version.cuda
        why = (f"torch {torch.__version__} is built with CUDA {built} but sees no GPU"
               if built else f"torch {torch.__version__} is built without CUDA")
        raise ConfigError(
            f"compute.device = 'cuda' was asked, but torch.cuda.is_available() is False here ({why}); "
            "use device = 'cpu' (the default), or run on a machine with a CUDA GPU"
        )


def torch_device(device: str | torch.device) -> torch.device:
    """The torch device for ``device``, with TF32 off (float64 never uses it; switched off so that no
    float32 product of the bounds could either)."""
    dev = torch.device(device)
    if dev.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
    return dev


def placement(device: str) -> str:
    """One line for the run log: which parts of the bounding stages run where."""
    if device == "cpu":
        return "bounds on the CPU: CROWN in torch, kernel enclosures in numpy (float64)"
    return (f"bounds on {device}: CROWN's products and the kernel enclosures (sub-box mean and variance "
            "bounds) in torch float64, TF32 off; on the CPU: each dimension's float64 set-up (L^{-1}, margins), "
            "branch-and-bound bookkeeping, the 1-D grid's range queries, the outward rounding, the transitions")


def log_placement(stage: str, device: str) -> None:
    """Say in the run log where ``stage`` runs (info with a device, debug on the CPU)."""
    (logger.debug if device == "cpu" else logger.info)(f"  {stage}: {placement(device)}")


@contextmanager
def cpu_threads(device: torch.device, n: int = 1) -> Iterator[None]:
    """Hold torch to ``n`` intra-op threads while computing on the CPU (its OpenMP threads spin between the
    small products, as in crown.py); nothing on another device."""
    if device.type != "cpu":
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class _NumpyOps:
    """The numpy backend: the numpy module's own functions (``NUMPY.exp is np.exp``), so code written over
    ``xp`` computes exactly what it computed when it was written over ``np``; plus the three operations
    the namespaces do not share."""

    name = "numpy"

    def __getattr__(self, attr: str) -> Any:
        return getattr(np, attr)

    def asarray(self, x: np.ndarray) -> np.ndarray:
        return x

    def to_numpy(self, x: Any) -> np.ndarray:
        return np.asarray(x)

    def constants(self, pre: Any) -> Any:
        return pre  # z_train, alpha, linv_f are numpy arrays already

    def rows_times_linv_t(self, consts: Any, rows: np.ndarray) -> np.ndarray:
        """rows (n, m) @ L^{-T} as the triangular product L^{-1} @ rows^T (BLAS trmm: the same sums of
        products as the dense product over the nonzero lower triangle, at half the work; rows^T is a
        Fortran view, overwritten)."""
        return dtrmm(1.0, consts.linv_f, rows.T, lower=1, overwrite_b=1).T

    def slice_size(self, cpu_size: int) -> int:
        return cpu_size


NUMPY: Any = _NumpyOps()


@dataclass(frozen=True)
class _DeviceConstants:
    """A _Prepared's arrays on a torch device (its scalars are read from the _Prepared itself)."""

    z_train: torch.Tensor  # (m, p)
    alpha: torch.Tensor  # (m,)
    linv: torch.Tensor  # (m, m) L^{-1}, lower triangular (its upper triangle holds exact zeros)


class TorchOps:
    """The numpy functions the kernel enclosures use, on torch float64 tensors of one device.

    Each method has numpy's meaning (axis → dim; a Python number as the other argument of maximum/minimum
    is a clamp). Results come back with :meth:`to_numpy`."""

    name = "torch"
    inf = float("inf")
    nan = float("nan")

    def __init__(self, device: str | torch.device) -> None:
        self.device = torch_device(device)
        self._constants: dict[int, tuple[Any, _DeviceConstants]] = {}

    # conversion
    def asarray(self, x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x, dtype=np.float64), device=self.device)

    def to_numpy(self, x: Any) -> np.ndarray:
        if isinstance(x, torch.Tensor):
            return x.detach().cpu().numpy()
        return np.asarray(x)

    def constants(self, pre: Any) -> _DeviceConstants:
        """pre's arrays on the device, copied once per _Prepared. The last few are kept (with the _Prepared,
        so that its id is not reused): each is used right after it is made, by one output dimension, and
        holds three m x m float64 arrays on the CPU."""
        hit = self._constants.get(id(pre))
        if hit is not None and hit[0] is pre:
            return hit[1]
        if len(self._constants) >= 4:
            self._constants.clear()
        consts = _DeviceConstants(self.asarray(pre.z_train), self.asarray(pre.alpha), self.asarray(pre.linv))
        self._constants[id(pre)] = (pre, consts)
        return consts

    def rows_times_linv_t(self, consts: _DeviceConstants, rows: torch.Tensor) -> torch.Tensor:
        """rows (n, m) @ L^{-T}: a dense product whose upper-triangle terms are exact zeros, so every entry
        is the same sum of nonzero products as the CPU's trmm, in an order of the device's choosing (the
        margins hold for any order: module docstring)."""
        return rows @ consts.linv.T

    def slice_size(self, cpu_size: int) -> int:
        return cpu_size if self.device.type == "cpu" else max(cpu_size, _DEVICE_SLICE_SUBBOXES)

    # creation
    def zeros(self, shape: Any) -> torch.Tensor:
        return torch.zeros(shape, dtype=torch.float64, device=self.device)

    def empty(self, shape: Any) -> torch.Tensor:
        return torch.empty(shape, dtype=torch.float64, device=self.device)

    def arange(self, n: int) -> torch.Tensor:
        return torch.arange(n, device=self.device)

    # element-wise
    def exp(self, x: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        return torch.exp(x, out=out) if out is not None else torch.exp(x)

    def multiply(self, a: torch.Tensor, b: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        return torch.mul(a, b, out=out) if out is not None else torch.mul(a, b)

    @staticmethod
    def expm1(x: torch.Tensor) -> torch.Tensor:
        return torch.expm1(x)

    @staticmethod
    def sqrt(x: torch.Tensor) -> torch.Tensor:
        return torch.sqrt(x)

    @staticmethod
    def abs(x: torch.Tensor) -> torch.Tensor:
        return torch.abs(x)

    @staticmethod
    def sign(x: torch.Tensor) -> torch.Tensor:
        return torch.sign(x)

    @staticmethod
    def maximum(a: torch.Tensor, b: torch.Tensor | float) -> torch.Tensor:
        return torch.clamp(a, min=b) if isinstance(b, float | int) else torch.maximum(a, b)

    @staticmethod
    def minimum(a: torch.Tensor, b: torch.Tensor | float) -> torch.Tensor:
        return torch.clamp(a, max=b) if isinstance(b, float | int) else torch.minimum(a, b)

    @staticmethod
    def clip(x: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        return torch.clamp(x, min=lo, max=hi)

    @staticmethod
    def where(cond: torch.Tensor, a: Any, b: Any) -> torch.Tensor:
        return torch.where(cond, a, b)

    # reductions and shapes
    @staticmethod
    def sum(x: torch.Tensor, axis: int | None = None) -> torch.Tensor:
        return torch.sum(x) if axis is None else torch.sum(x, dim=axis)

    @staticmethod
    def max(x: torch.Tensor, axis: int) -> torch.Tensor:
        return torch.amax(x, dim=axis)

    @staticmethod
    def argmax(x: torch.Tensor, axis: int) -> torch.Tensor:
        return torch.argmax(x, dim=axis)

    @staticmethod
    def einsum(spec: str, *ops: torch.Tensor) -> torch.Tensor:
        return torch.einsum(spec, *ops)

    @staticmethod
    def stack(xs: Sequence[torch.Tensor], axis: int = 0) -> torch.Tensor:
        return torch.stack(list(xs), dim=axis)

    @staticmethod
    def concatenate(xs: Sequence[torch.Tensor], axis: int = 0) -> torch.Tensor:
        return torch.cat(list(xs), dim=axis)


_TORCH_OPS: dict[str, TorchOps] = {}


def kernel_ops(torch_dev: str | None) -> Any:
    """The array namespace of the kernel enclosures: :data:`NUMPY` for None (the default), else the
    :class:`TorchOps` of that torch device (one per device, so its copies of the constants are reused)."""
    if torch_dev is None:
        return NUMPY
    key = str(torch.device(torch_dev))
    if key not in _TORCH_OPS:
        _TORCH_OPS[key] = TorchOps(key)
    return _TORCH_OPS[key]
