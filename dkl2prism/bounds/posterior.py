"""Sound bounds of the posterior mean and variance of an ActionPosterior over boxes of states.

The state-space posterior of output dimension j is mean = out_shift + out_scale * mu (+ the network's
output j where the mean has a network part) and variance = var_scale * var + var_floor, with mu and var the
GP's standardised posterior (learning/posterior.py). Each cell is first mapped to a box of kernel inputs z
(the cell itself, the network's output box, or one output's interval, from the CROWN relaxation); the GP is
bounded over those boxes by branch and bound (bounds/branch_bound.py) on the enclosures of
bounds/enclosures.py, or from a shared grid where the kernel input is one-dimensional (bounds/grid1d.py);
the result is mapped back to state-space units and rounded outward. All arithmetic is float64.
"""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from dkl2prism.bounds.artifact import PosteriorBounds
from dkl2prism.bounds.branch_bound import BranchAndBound, _branch_and_bound_boxes
from dkl2prism.bounds.crown import LinearRelaxation, check_boxes, relax_network
from dkl2prism.bounds.enclosures import _EPS, _prepare, _Prepared
from dkl2prism.bounds.grid1d import _bounds_1d_grid
from dkl2prism.errors import DataError
from dkl2prism.learning.posterior import ActionPosterior
from dkl2prism.tuning import keep_freed_memory_for_reuse


def _gp_box_bounds(
    pre: _Prepared, zlo: np.ndarray, zhi: np.ndarray, bnb: BranchAndBound
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Standardised (mu_lo, mu_hi, var_lo, var_hi) over the kernel-input boxes [zlo, zhi] (N, p)."""
    keep_freed_memory_for_reuse()  # the temporaries below are reused millions of times (tuning.py)
    # BLAS stays on one thread: its products here are small (slice x m x m), and OpenBLAS's own threads
    # spin-wait between them, which measured 1.5-2.5x more CPU time than one thread.
    with threadpool_limits(limits=1, user_api="blas"), _torch_threads(bnb):
        if zlo.shape[1] == 1 and zlo.shape[0] >= 64 and bnb.grid_per_lengthscale > 0:
            grid = _bounds_1d_grid(pre, zlo[:, 0], zhi[:, 0], bnb)
            if grid is not None:
                return grid
        return _branch_and_bound_boxes(pre, zlo, zhi, bnb)


def _torch_threads(bnb: BranchAndBound) -> AbstractContextManager[None]:
    """One torch thread while the enclosures run in torch on the CPU (as BLAS above); nothing otherwise."""
    if bnb.torch_device is None:
        return nullcontext()
    from dkl2prism.bounds.device import cpu_threads, torch_device

    return cpu_threads(torch_device(bnb.torch_device))


def _state_dim(ap: ActionPosterior) -> int:
    if ap.network is not None:
        from dkl2prism.bounds.crown import affine_chain

        return int(affine_chain(ap.network)[0][0].shape[1])
    return int(ap.dims[0].z_train.shape[1])


def _needs_network(ap: ActionPosterior, dims: tuple[int, ...]) -> bool:
    return any(ap.dims[j].kernel_input != "state" or ap.dims[j].mean_net for j in dims)


def _dim_bounds(
    ap: ActionPosterior,
    j: int,
    lo: np.ndarray,
    hi: np.ndarray,
    relax: LinearRelaxation | None,
    bnb: BranchAndBound,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    dp = ap.dims[j]
    if dp.kernel_input == "state":
        zlo, zhi = lo, hi
    else:
        assert relax is not None
        if dp.kernel_input == "net_all":
            zlo, zhi = relax.out_lo, relax.out_hi
        else:
            zlo, zhi = relax.out_lo[:, j : j + 1], relax.out_hi[:, j : j + 1]
    if zlo.shape[1] != dp.z_train.shape[1]:
        raise DataError(
            f"dim {j} ({dp.kernel_input}): kernel inputs have {zlo.shape[1]} coordinates but z_train has "
            f"{dp.z_train.shape[1]}"
        )
    pre = _prepare(dp)
    mu_lo, mu_hi, var_lo, var_hi = _gp_box_bounds(pre, zlo, zhi, bnb)
    sc = float(dp.out_scale)
    # mean = out_shift + out_scale * mu (+ g_j): a negative scale swaps the ends.
    a, b = sc * mu_lo, sc * mu_hi
    mean_lo = float(dp.out_shift) + np.minimum(a, b)
    mean_hi = float(dp.out_shift) + np.maximum(a, b)
    if dp.mean_net:
        assert relax is not None
        mean_lo = mean_lo + relax.out_lo[:, j]
        mean_hi = mean_hi + relax.out_hi[:, j]
    vs = float(dp.var_scale)
    # var(x) = var_scale * (GP variance) + var_floor (posterior.py): a positive scale and a constant
    # shift keep the order, so the bounds map end to end.
    var_lo = vs * var_lo + float(dp.var_floor)
    var_hi = vs * var_hi + float(dp.var_floor)
    # outward rounding of the final arithmetic (a relative hair, then one ulp)
    pad_m = 4.0 * _EPS * (np.abs(mean_lo) + np.abs(mean_hi))
    mean_lo = np.nextafter(mean_lo - pad_m, -np.inf)
    mean_hi = np.nextafter(mean_hi + pad_m, np.inf)
    var_lo = np.maximum(np.nextafter(var_lo * (1.0 - 4.0 * _EPS), -np.inf), 0.0)
    var_hi = np.nextafter(var_hi * (1.0 + 4.0 * _EPS), np.inf)
    return mean_lo, mean_hi, var_lo, var_hi


def _relaxation_for(
    ap: ActionPosterior, lo: np.ndarray, hi: np.ndarray, relaxation: LinearRelaxation | None
) -> LinearRelaxation:
    if ap.network is None:
        raise DataError("this posterior's kernel inputs need a network, but ActionPosterior.network is None")
    if relaxation is None:
        return relax_network(ap.network, lo, hi)
    if relaxation.n_boxes != lo.shape[0] or relaxation.lower.shape[1] != lo.shape[1]:
        raise DataError(
            f"the given relaxation has {relaxation.n_boxes} boxes of dimension {relaxation.lower.shape[1]}, "
            f"but {lo.shape[0]} boxes of dimension {lo.shape[1]} are bounded; pass the relaxation of these boxes"
        )
    if not np.all((lo >= relaxation.lower) & (hi <= relaxation.upper)):
        raise DataError(
            "the given relaxation was computed on other boxes (some box is not inside the relaxation's box); "
            "use LinearRelaxation.on_boxes to restrict a parent's relaxation to its children"
        )
    return relaxation


def action_posterior_bounds(
    ap: ActionPosterior,
    lower: np.ndarray,
    upper: np.ndarray,
    relaxation: LinearRelaxation | None = None,
    bnb: BranchAndBound | None = None,
) -> PosteriorBounds:
    """Mean and variance bounds of every output dimension of ``ap`` over the state boxes [lower, upper]
    (N, n), as PosteriorBounds of arrays (N, n_dims). The network is relaxed once for all dimensions unless
    ``relaxation`` (of these boxes, or of boxes containing them) is given."""
    bnb = bnb or BranchAndBound()
    n = _state_dim(ap)
    lo, hi = check_boxes(lower, upper, n, "action_posterior_bounds")
    dims = tuple(range(len(ap.dims)))
    relax = _relaxation_for(ap, lo, hi, relaxation) if _needs_network(ap, dims) else None
    cols = [_dim_bounds(ap, j, lo, hi, relax, bnb) for j in dims]
    return PosteriorBounds(
        mean_lo=np.stack([c[0] for c in cols], axis=1),
        mean_hi=np.stack([c[1] for c in cols], axis=1),
        var_lo=np.stack([c[2] for c in cols], axis=1),
        var_hi=np.stack([c[3] for c in cols], axis=1),
    )


def posterior_bounds(
    model: Any,
    action: int,
    dim: int,
    lower: np.ndarray,
    upper: np.ndarray,
    relaxation: LinearRelaxation | None = None,
    bnb: BranchAndBound | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(mean_lo, mean_hi, var_lo, var_hi), each (N,), of output ``dim`` under ``action`` over the boxes.

    ``model`` is a learned model with ``.actions`` (a sequence of ActionPosterior) or an ActionPosterior.
    """
    if isinstance(model, ActionPosterior):
        ap = model
    else:
        actions = getattr(model, "actions", None)
        if actions is None:
            raise DataError(
                f"posterior_bounds needs a model with .actions or an ActionPosterior, got {type(model).__name__}"
            )
        if not (0 <= int(action) < len(actions)):
            raise DataError(f"action {action} is out of range: the model has actions 0..{len(actions) - 1}")
        ap = actions[int(action)]
    if not (0 <= int(dim) < len(ap.dims)):
        raise DataError(f"dim {dim} is out of range: the model has output dimensions 0..{len(ap.dims) - 1}")
    bnb = bnb or BranchAndBound()
    n = _state_dim(ap)
    lo, hi = check_boxes(lower, upper, n, "posterior_bounds")
    relax = _relaxation_for(ap, lo, hi, relaxation) if _needs_network(ap, (int(dim),)) else None
    return _dim_bounds(ap, int(dim), lo, hi, relax, bnb)
