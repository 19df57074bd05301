"""Sound bounds of the posterior mean and variance of a DimPosterior over boxes of states.

For one output dimension the GP part is, in standardised units (posterior.py),

    mu(z)  = sum_i alpha_i k(z, z_i),           k(z, z') = s2 exp(-gamma |z - z'|^2),  gamma = 1 / (2 l^2)
    var(z) = s2 - |L^{-1} k(Z, z)|^2,           L L^T = K + noise I,

and the state-space posterior is mean = m0 + out_shift + out_scale * mu, variance = var_scale * var.
Each cell is first mapped to a box of kernel inputs z (the cell itself, the network's output box, or one
output's interval, from the CROWN relaxation). On a box with centre c and half-widths h we intersect
several sound enclosures (docs/soundness.md §4):

mean
  * per-term intervals: k(z, z_i) lies between its values at the box point nearest to and farthest
    from z_i;
  * linear relaxation + separable quadratic: with t_i = gamma |z - z_i|^2 in [tmin_i, tmax_i], exp(-t)
    is convex, so it lies below its chord on [tmin_i, tmax_i] and above any tangent. For the upper bound,
    terms with alpha_i > 0 take the chord and terms with alpha_i < 0 a tangent, giving
    mu(z) <= const + sum_i beta_i t_i(z), which in w = z - c is gamma (B |w|^2 - 2 v.w) + const with
    B = sum beta_i, v = sum beta_i (z_i - c): separable in the coordinates of w, so maximised exactly over
    [-h, h] one coordinate at a time. The tangent points are at the centre;
  * RKHS: |mu(z) - mu(c)| <= |mu|_H d_k(z, c) with |mu|_H^2 = alpha^T K alpha and
    d_k(z, c)^2 = 2 s2 (1 - exp(-gamma |z - c|^2)), largest at a corner: |z - c|^2 <= |h|^2;
  * RKHS around the Taylor line: |mu(z) - mu(c) - grad mu(c).w| <= |mu|_H |k_z - k_c - w.grad k_c|_H,
    and that distance is sqrt(2 s2 f(gamma |w|^2)), f(x) = 1 - e^-x + x - 2x e^-x ~ 1.5 x^2: second order
    in the box size, so it dominates on small boxes and makes branch and bound converge fast.
variance
  * first-order Taylor of the posterior feature map (see _bound_subboxes), second order in the box size;
  * the posterior standard deviation is 1-Lipschitz in d_k (it is the norm of the posterior-covariance
    feature map, and k - k_post is a PSD kernel, so d_post <= d_k): sigma(c) - D <= sigma(z) <= sigma(c) + D
    with D = max over the box of d_k(z, c);
  * optionally (BranchAndBound.interval_cholesky) interval arithmetic: k(Z, z) in [k_lo, k_hi] gives
    L^{-1} k in [L^{-1} k_mid -/+ |L^{-1}| k_rad], hence bounds on |L^{-1} k|^2 (rarely tighter, 2x cost);
  * 0 <= var <= s2.

Branch and bound: while the gap between a box's bound and the best value attained at sampled points of
the box exceeds a tolerance, its sub-boxes are halved along their widest side. A sub-box is dropped only
if every one of its four bounds is beaten (with margin) by a value attained in the same box, which cannot
remove the sub-box holding a true extreme; the box's bound is the extreme over ALL remaining sub-boxes.
All arithmetic is float64 and every result is widened by a margin that covers rounding (see _Prepared).

Implementation: _bound_subboxes works on one (S, m) array per input coordinate (no (S, m, p) temporaries),
shares the chord/tangent lines of the upper and lower quadratic bounds, gets L^{-1} k(Z, c) and the p
columns of L^{-1} dk(Z, c)/dc from one triangular BLAS product (trmm), and skips the attained-value
evaluations in the last branch-and-bound round, where nothing is steered by them. _bound_subboxes_dense is
the (S, m, p) reference form (the tests check that both agree to rounding) and serves interval_cholesky.
Speed (measured on the Dubins benchmark grid, m = 400, see BENCHMARKS.md): the element-wise work runs on
slices of 128 sub-boxes, whose temporaries stay in cache, and the trmm on slices of 512; BLAS is held to
one thread (its own threads spin between the small products); chunks of boxes can run on a thread pool
(BranchAndBound.threads, off by default: it did not pay on two cores);
in branch and bound the halves of a sub-box recompute only the enclosures that can still tighten them
(see _bnb_chunk). Together 3-3.6x less CPU time than computing every enclosure on 2048-row slices, with
the same bounds on that benchmark.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import solve_triangular
from scipy.linalg.blas import dtrmm
from threadpoolctl import threadpool_limits

from dkl2prism.bounds.crown import LinearRelaxation, relax_network
from dkl2prism.errors import DataError
from dkl2prism.learning.posterior import ActionPosterior, DimPosterior
from dkl2prism.tuning import keep_freed_memory_for_reuse

_EPS = float(np.finfo(np.float64).eps)


@dataclass(frozen=True)
class BranchAndBound:
    """How hard to tighten: split while a gap exceeds rel_tol * (attained range) + abs_tol * sqrt(s2) for the
    mean, or rel_tol * (attained range) + var_abs_tol * s2 for the variance (standardised units), for at
    most max_rounds halvings, with at most max_subboxes sub-boxes alive per chunk of chunk_boxes boxes."""

    max_rounds: int = 2
    rel_tol: float = 0.05
    abs_tol: float = 1e-3
    # the variance's absolute tolerance (times s2); its own, as the posterior variance is often far
    # below s2 (near the data it is of the order of the noise)
    var_abs_tol: float = 1e-4
    max_subboxes: int = 200_000
    chunk_boxes: int = 512
    # Sub-boxes bounded per vectorised call: (slice, m) temporaries of ~128 x 400 doubles stay in the CPU's
    # L2 cache; 2048-row slices spill to memory and run at half the speed (measured, m = 400).
    slice_subboxes: int = 128
    # The variance's triangular product runs at twice the speed on 512 sub-boxes at a time (BLAS blocks),
    # so it is computed on its own, larger slices.
    var_slice_subboxes: int = 512
    # Chunks of boxes are bounded on this many threads (numpy releases the GIL inside its loops); 0: one per
    # available core. One by default: on the 2-core development machine, quiet, two threads took 152 s of
    # wall and 195 s of CPU for the GP benchmark (bench_bounds.py), one thread 155 s / 157 s (the loops are
    # memory-bound: two threads contend for cache and memory bandwidth).
    threads: int = 1
    # Also intersect with interval arithmetic through L^{-1} (two more m x m products per sub-box). In the
    # measurements the Taylor/Lipschitz variance bounds were tighter nearly everywhere, so it is off by default.
    interval_cholesky: bool = False
    # One-dimensional kernel inputs are bounded on a shared grid of this many intervals per lengthscale
    # (0: bound every box directly with branch and bound).
    grid_per_lengthscale: int = 256

    def __post_init__(self) -> None:
        sizes = (self.max_subboxes, self.chunk_boxes, self.slice_subboxes, self.var_slice_subboxes)
        if self.max_rounds < 0 or min(sizes) < 1:
            raise DataError(
                "BranchAndBound: max_rounds must be >= 0; max_subboxes, chunk_boxes and the slice sizes >= 1"
            )
        if self.threads < 0:
            raise DataError("BranchAndBound: threads must be >= 0 (0: one per available core)")
        if not (self.rel_tol >= 0 and self.abs_tol >= 0):
            raise DataError("BranchAndBound: rel_tol and abs_tol must be >= 0")


NO_SPLITTING = BranchAndBound(max_rounds=0)


@dataclass(frozen=True)
class PosteriorBoxBounds:
    """For every box i and output dimension j and every state x in box i:
    mean_lo[i, j] <= E[f_j(x)] <= mean_hi[i, j] and var_lo[i, j] <= Var[f_j(x)] <= var_hi[i, j]."""

    mean_lo: np.ndarray  # (N, n)
    mean_hi: np.ndarray
    var_lo: np.ndarray
    var_hi: np.ndarray


@dataclass(frozen=True)
class _Prepared:
    """Per-DimPosterior constants, recomputed in float64 from the contract's arrays.

    Margins: every quantity below is a short sum of products of numbers bounded by the scales used, so its
    float64 rounding error is below a few * (m + gamma * |z|^2) * eps times that scale; the margins are
    taken ~100x larger than that estimate (still negligible against any bound's width).
    """

    z_train: np.ndarray  # (m, p)
    alpha: np.ndarray  # (m,)
    gamma: float
    s2: float
    linv: np.ndarray  # (m, m) L^{-1}
    linv_f: np.ndarray  # the same, Fortran order (for BLAS trmm, which reads only its lower triangle)
    linv_abs: np.ndarray  # |L^{-1}|
    rkhs_norm: float  # upper bound of |mu|_H
    alpha_l1: float
    mean_margin_per_z2: float  # mean margin = base + per_z2 * max|z|^2 (with the box's |z|)
    mean_margin_base: float
    var_margin: float


def _prepare(dp: DimPosterior) -> _Prepared:
    Z = np.asarray(dp.z_train, dtype=np.float64)
    alpha = np.asarray(dp.alpha, dtype=np.float64)
    L = np.asarray(dp.chol, dtype=np.float64)
    m = Z.shape[0]
    s2 = float(dp.outputscale)
    gamma = 1.0 / (2.0 * float(dp.lengthscale) ** 2)
    noise = float(dp.noise)
    if not (np.all(np.isfinite(Z)) and np.all(np.isfinite(alpha)) and np.all(np.isfinite(L))):
        raise DataError(f"posterior of dim {dp.dim}: z_train, alpha and chol must be finite")
    K = dp.kernel(Z)
    # The variance bounds need L L^T >= K (then the posterior covariance is a PSD kernel and the
    # Lipschitz argument holds). With E = L L^T - K - noise I, L L^T - K = noise I + E >= 0 if
    # |E|_2 <= m max|E_ij| < noise. Check it rather than trust it.
    E = L @ L.T - K - noise * np.eye(m)
    err = float(np.max(np.abs(E))) if m else 0.0
    if not np.all(np.triu(L, 1) == 0) or m * err >= 0.5 * noise:
        raise DataError(
            f"posterior of dim {dp.dim}: chol is not the lower Cholesky factor of K + noise I "
            f"(max deviation {err:.3g}, noise {noise:.3g}); recompute it in float64 from z_train and the "
            "hyper-parameters"
        )
    linv = solve_triangular(L, np.eye(m), lower=True)
    a_l1 = float(np.sum(np.abs(alpha)))
    norm2 = float(alpha @ K @ alpha)
    rkhs = float(np.sqrt(max(norm2, 0.0) + 1e-12 * s2 * a_l1**2)) * (1.0 + 1e-12)
    rel = max(1e-12, 64.0 * m * _EPS)
    z2_train = float(np.max(np.sum(Z * Z, axis=1))) if m else 0.0
    # kappa(L) <= sqrt(lambda_max / lambda_min) <= sqrt(m (s2 + noise) / noise): bounds the error of L^{-1}.
    kappa = float(np.sqrt(max(m, 1) * (s2 + noise) / noise))
    return _Prepared(
        z_train=Z,
        alpha=alpha,
        gamma=gamma,
        s2=s2,
        linv=linv,
        linv_f=np.asfortranarray(linv),
        linv_abs=np.abs(linv),
        rkhs_norm=rkhs,
        alpha_l1=a_l1,
        mean_margin_per_z2=rel * s2 * a_l1 * 4.0 * gamma,
        mean_margin_base=rel * s2 * a_l1 * (1.0 + 4.0 * gamma * z2_train) + 1e-300,
        var_margin=s2 * (64.0 * m * kappa * _EPS + 1e-12),
    )


def _mean_upper_quadratic(
    pre: _Prepared,
    alpha: np.ndarray,
    y: np.ndarray,
    tmin: np.ndarray,
    tmax: np.ndarray,
    emin: np.ndarray,
    h: np.ndarray,
    t0: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Upper bound (S,) of sum_i alpha_i exp(-t_i(z)) over each box (without s2) by chord/tangent lines
    and the separable quadratic; tangents of the alpha_i < 0 terms at t0 (S, m). Also the maximiser w (S, p).

    Lines:  exp(-t) <= emin + sc (t - tmin) on [tmin, tmax], sc = emin * expm1(-(tmax - tmin)) / (tmax - tmin)
            exp(-t) >= e0 (1 - (t - t0)) everywhere, e0 = exp(-t0).
    """
    dt = tmax - tmin
    small = dt < 1e-12
    safe_dt = np.where(small, 1.0, dt)
    # expm1(-dt)/dt -> -1 as dt -> 0; the limit is the tangent at tmin, still a valid upper line up to O(dt).
    sc = emin * np.where(small, -1.0 + 0.5 * dt, np.expm1(-dt) / safe_dt)
    e0 = np.exp(-t0)
    pos = alpha > 0
    beta = np.where(pos, alpha * sc, -alpha * e0)  # (S, m) coefficient of t_i
    const = np.where(pos, alpha * (emin - sc * tmin), alpha * e0 * (1.0 + t0))  # (S, m)
    # sum_i beta_i t_i(w) = gamma (B |w|^2 - 2 v.w + sum beta_i |y_i|^2), y_i = z_i - c.
    B = np.sum(beta, axis=1)  # (S,)
    v = np.einsum("sm,smp->sp", beta, y)  # (S, p)
    base = np.sum(const, axis=1) + pre.gamma * np.einsum("sm,smp->s", beta, y * y)
    g = pre.gamma
    # per coordinate: q(w) = gamma (B w^2 - 2 v w) on [-h, h]; a concave q peaks at w = v / B.
    q_plus = g * (B[:, None] * h * h - 2.0 * v * h)
    q_minus = g * (B[:, None] * h * h + 2.0 * v * h)
    concave = B < 0
    safe_B = np.where(concave, B, -1.0)
    w_star = np.clip(v / safe_B[:, None], -h, h)
    q_star = np.where(concave[:, None], g * (B[:, None] * w_star * w_star - 2.0 * v * w_star), -np.inf)
    q = np.stack([q_minus, q_plus, q_star])  # (3, S, p)
    pick = np.argmax(q, axis=0)
    w = np.where(pick == 0, -h, np.where(pick == 1, h, w_star))
    return base + np.max(q, axis=0).sum(axis=1), w


def _taylor_f(x: np.ndarray) -> np.ndarray:
    """An upper bound of f(x) = 1 - e^-x + x - 2x e^-x (x >= 0): the alternating series
    1.5 x^2 - 5/6 x^3 + 7/24 x^4 (terms decreasing, ending on a positive one) below x = 0.01, where the
    closed form cancels, the closed form above; widened by a relative 1e-9 for rounding."""
    series = x * x * (1.5 - x * (5.0 / 6.0 - x * (7.0 / 24.0)))
    closed = -np.expm1(-x) + x - 2.0 * x * np.exp(-x)
    return np.where(x < 0.01, series, closed) * (1.0 + 1e-9) + 1e-300


def _box_terms(pre: _Prepared, c: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, ...]:
    y = pre.z_train[None, :, :] - c[:, None, :]  # (S, m, p)
    ay = np.abs(y)
    g = pre.gamma
    tmin = g * np.sum(np.maximum(ay - h[:, None, :], 0.0) ** 2, axis=2)  # nearest point of the box
    tmax = g * np.sum((ay + h[:, None, :]) ** 2, axis=2)  # farthest corner
    t0 = g * np.sum(y * y, axis=2)  # the centre
    return y, tmin, tmax, t0


def _mean_at(pre: _Prepared, z: np.ndarray) -> np.ndarray:
    d = pre.z_train[None, :, :] - z[:, None, :]
    return pre.s2 * (np.exp(-pre.gamma * np.sum(d * d, axis=2)) @ pre.alpha)


@dataclass(frozen=True)
class _SubBounds:
    mean_lo: np.ndarray
    mean_hi: np.ndarray
    var_lo: np.ndarray
    var_hi: np.ndarray
    # values attained at points of the sub-box (float evaluations; used only to steer and prune)
    mean_seen_lo: np.ndarray
    mean_seen_hi: np.ndarray
    var_seen: np.ndarray
    # where a term-by-term mean enclosure was the tightest on either side (steers _bnb_chunk)
    termwise_won: np.ndarray

    @staticmethod
    def with_points(mean_lo: np.ndarray, mean_hi: np.ndarray, var_lo: np.ndarray, var_hi: np.ndarray,
                    mu_points: tuple[np.ndarray, ...], var_seen: np.ndarray, termwise_won: np.ndarray) -> _SubBounds:
        """The bounds, with the attained mean range taken over the posterior means at a few points of each
        sub-box (``mu_points``: arrays (S,), e.g. at the centre and at the quadratic bounds' extremisers)."""
        return _SubBounds(
            mean_lo=mean_lo, mean_hi=mean_hi, var_lo=var_lo, var_hi=var_hi,
            mean_seen_lo=np.minimum.reduce(mu_points), mean_seen_hi=np.maximum.reduce(mu_points),
            var_seen=var_seen, termwise_won=termwise_won,
        )


def _bound_subboxes_dense(
    pre: _Prepared, c: np.ndarray, h: np.ndarray, interval_cholesky: bool = False
) -> _SubBounds:
    """Sound bounds (standardised units, margins included) over the boxes [c - h, c + h] (S, p), written
    on (S, m, p) arrays. The reference form of the maths; _bound_subboxes computes the same bounds faster
    and this one is used only for the interval-Cholesky option (and in the tests, as the reference)."""
    s2 = pre.s2
    y, tmin, tmax, t0 = _box_terms(pre, c, h)
    emin, emax = np.exp(-tmin), np.exp(-tmax)
    e0 = np.exp(-t0)
    a = pre.alpha[None, :]
    ap, an = np.maximum(a, 0.0), np.minimum(a, 0.0)
    # per-term intervals
    hi_int = s2 * np.sum(ap * emin + an * emax, axis=1)
    lo_int = s2 * np.sum(ap * emax + an * emin, axis=1)
    # chord/tangent + separable quadratic, tangents at the centre
    a_b = np.broadcast_to(a, tmin.shape)
    hi1, w_hi = _mean_upper_quadratic(pre, a_b, y, tmin, tmax, emin, h, t0)
    nlo1, w_lo = _mean_upper_quadratic(pre, -a_b, y, tmin, tmax, emin, h, t0)
    hi_lin = s2 * hi1
    lo_lin = -s2 * nlo1
    # RKHS around the centre
    mu_c = s2 * (e0 @ pre.alpha)
    r2 = np.sum(h * h, axis=1)
    dk = np.sqrt(2.0 * s2 * -np.expm1(-pre.gamma * r2)) * (1.0 + 1e-12)
    hi_rk = mu_c + pre.rkhs_norm * dk
    lo_rk = mu_c - pre.rkhs_norm * dk
    # RKHS around the first-order Taylor expansion at the centre (second-order accurate):
    # |mu(z) - mu(c) - grad mu(c).w| <= |mu|_H |k_z - k_c - w.grad k_c|_H, and for this kernel
    # |k_z - k_c - w.grad k_c|_H^2 = 2 s2 f(gamma |w|^2), f(x) = 1 - e^-x + x - 2x e^-x, increasing.
    grad = 2.0 * pre.gamma * s2 * np.einsum("sm,smp->sp", a * e0, y)
    taylor = pre.rkhs_norm * np.sqrt(2.0 * s2 * _taylor_f(pre.gamma * r2))
    lin = np.sum(np.abs(grad) * h, axis=1)
    hi_rk = np.minimum(hi_rk, mu_c + lin + taylor)
    lo_rk = np.maximum(lo_rk, mu_c - lin - taylor)
    zmax2 = np.sum((np.abs(c) + h) ** 2, axis=1)
    # the gradient term adds rounding ~ eps * |alpha|_1 s2 * 2 gamma |y| |h|; |y| |h| <= zmax2 + |z_i|^2
    mm = pre.mean_margin_base + pre.mean_margin_per_z2 * zmax2 * 2.0
    mean_hi = np.minimum(np.minimum(hi_int, hi_lin), hi_rk) + mm
    mean_lo = np.maximum(np.maximum(lo_int, lo_lin), lo_rk) - mm
    # variance: Lipschitz standard deviation around the centre
    v_c = (s2 * e0) @ pre.linv.T
    var_c = s2 - np.sum(v_c * v_c, axis=1)
    vm = pre.var_margin
    sd_hi = np.sqrt(np.maximum(var_c + vm, 0.0))
    sd_lo = np.sqrt(np.maximum(var_c - vm, 0.0))
    var_hi_lip = (sd_hi + dk) ** 2
    var_lo_lip = np.maximum(sd_lo - dk, 0.0) ** 2
    # variance: interval arithmetic through L^{-1}
    if interval_cholesky:
        k_mid = 0.5 * s2 * (emin + emax)
        k_rad = 0.5 * s2 * (emin - emax)
        v_mid = np.abs(k_mid @ pre.linv.T)
        v_rad = k_rad @ pre.linv_abs.T
        var_hi_int = s2 - np.sum(np.maximum(v_mid - v_rad, 0.0) ** 2, axis=1)
        var_lo_int = s2 - np.sum((v_mid + v_rad) ** 2, axis=1)
    else:
        var_hi_int = np.full(c.shape[0], s2)
        var_lo_int = np.zeros(c.shape[0])
    # variance: first-order Taylor of the posterior feature map psi (sigma(z) = |psi_z| in the posterior
    # RKHS). psi_z = psi_c + w.grad psi_c + R, and |R| <= sqrt(E) with E the prior Taylor remainder above
    # (psi = T^(1/2) phi with 0 <= T <= I). |psi_c + w.grad psi_c|^2 = var_c + 2 w.g + w^T H w with
    # g = -v_c^T V_J, H = 2 gamma s2 I - V_J^T V_J (V_J = L^{-1} dk(Z, c)/dc, (S, m, p)); H is a Gram
    # matrix (PSD), so 0 <= w^T H w <= |h|^T |H| |h|.
    J = (2.0 * pre.gamma * s2) * (e0[:, :, None] * y)  # dk(z_i, c)/dc (S, m, p)
    S_, m_, p_ = J.shape
    VJ = (pre.linv @ J.transpose(1, 0, 2).reshape(m_, S_ * p_)).reshape(m_, S_, p_).transpose(1, 0, 2)
    gvec = -np.einsum("sm,smp->sp", v_c, VJ)
    H = -np.einsum("smp,smq->spq", VJ, VJ)
    H[:, np.arange(p_), np.arange(p_)] += 2.0 * pre.gamma * s2
    quad_hi = np.einsum("sp,spq,sq->s", h, np.abs(H), h)
    lin_v = 2.0 * np.sum(np.abs(gvec) * h, axis=1)
    qm = 4.0 * vm * (1.0 + 2.0 * pre.gamma * np.sum(h, axis=1) ** 2)
    sqrt_e = np.sqrt(2.0 * s2 * _taylor_f(pre.gamma * r2))
    q_hi = np.sqrt(np.maximum(var_c + lin_v + quad_hi + qm, 0.0))
    q_lo = np.sqrt(np.maximum(var_c - lin_v - qm, 0.0))
    var_hi_tay = (q_hi + sqrt_e) ** 2
    var_lo_tay = np.maximum(q_lo - sqrt_e, 0.0) ** 2
    var_hi_lip = np.minimum(var_hi_lip, var_hi_tay)
    var_lo_lip = np.maximum(var_lo_lip, var_lo_tay)
    var_hi = np.minimum(np.minimum(var_hi_lip, var_hi_int + vm), s2 + vm) + vm
    var_lo = np.maximum(np.maximum(var_lo_lip, var_lo_int - vm), 0.0)
    var_lo = np.maximum(var_lo - vm, 0.0)
    # attained values: the centre and the maximiser/minimiser of the quadratic bounds
    mu_hi_pt = _mean_at(pre, c + w_hi)
    mu_lo_pt = _mean_at(pre, c + w_lo)
    return _SubBounds.with_points(
        mean_lo, mean_hi, var_lo, var_hi, (mu_c, mu_lo_pt, mu_hi_pt), var_seen=np.clip(var_c, 0.0, s2),
        termwise_won=(np.minimum(hi_int, hi_lin) < hi_rk) | (np.maximum(lo_int, lo_lin) > lo_rk),
    )


def _upper_lines(
    alpha: np.ndarray, tmin: np.ndarray, emin: np.ndarray, sc: np.ndarray, t0: np.ndarray, e0: np.ndarray
) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Coefficients (beta, const), each (S, m), of the upper lines of sum_i alpha_i exp(-t_i) and of
    sum_i -alpha_i exp(-t_i): the chord for a positive coefficient, the tangent at t0 for a negative one
    (see _mean_upper_quadratic). With a = |alpha_i|, chord: beta = a sc, const = a (emin - sc tmin);
    tangent: beta = a e0, const = -a e0 (1 + t0) (a zero coefficient gives 0 either way)."""
    mag = np.abs(alpha)[None, :]
    chord_b = mag * sc
    chord_c = mag * (emin - sc * tmin)
    tan_b = mag * e0
    tan_c = -tan_b * (1.0 + t0)
    pos, neg = (alpha > 0)[None, :], (alpha < 0)[None, :]
    upper = (np.where(pos, chord_b, tan_b), np.where(pos, chord_c, tan_c))
    lower = (np.where(neg, chord_b, tan_b), np.where(neg, chord_c, tan_c))
    return upper, lower


def _separable_max(
    pre: _Prepared,
    beta: np.ndarray,
    const: np.ndarray,
    ys: list[np.ndarray],
    t0: np.ndarray,
    h: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """max over w in [-h, h] of sum_i (const_i + beta_i t_i(w)), t_i(w) = gamma |y_i - w|^2, and the
    maximiser (the same maths as _mean_upper_quadratic; ys holds y's coordinates as (S, m) arrays and
    t0 = gamma sum_d y_d^2)."""
    g = pre.gamma
    B = np.sum(beta, axis=1)
    v = np.stack([np.einsum("sm,sm->s", beta, yd) for yd in ys], axis=1)  # (S, p)
    # gamma sum_i beta_i |y_i|^2 = sum_i beta_i t0_i
    base = np.sum(const, axis=1) + np.einsum("sm,sm->s", beta, t0)
    q_plus = g * (B[:, None] * h * h - 2.0 * v * h)
    q_minus = g * (B[:, None] * h * h + 2.0 * v * h)
    concave = B < 0
    safe_B = np.where(concave, B, -1.0)
    w_star = np.clip(v / safe_B[:, None], -h, h)
    q_star = np.where(concave[:, None], g * (B[:, None] * w_star * w_star - 2.0 * v * w_star), -np.inf)
    q = np.stack([q_minus, q_plus, q_star])
    pick = np.argmax(q, axis=0)
    w = np.where(pick == 0, -h, np.where(pick == 1, h, w_star))
    return base + np.max(q, axis=0).sum(axis=1), w


def _mean_at_fast(pre: _Prepared, z: np.ndarray) -> np.ndarray:
    """mu at the points z (S, p) with |z - z_i|^2 = |z|^2 + |z_i|^2 - 2 z.z_i (one BLAS product).

    Only for attained values (steering and pruning): the expansion's rounding error in t_i is below
    ~8 eps gamma (|z|^2 + |z_i|^2), so the error in mu is below 8 eps s2 |alpha|_1 gamma (|z|^2 + max|z_i|^2),
    far inside the margin 2 * (mean_margin_base + 2 mean_margin_per_z2 |z|^2) that pruning allows them."""
    zt = pre.z_train
    t = z @ (-2.0 * zt.T)
    t += np.sum(z * z, axis=1)[:, None]
    t += np.sum(zt * zt, axis=1)[None, :]
    t *= -pre.gamma
    np.exp(t, out=t)
    return pre.s2 * (t @ pre.alpha)


def _bound_subboxes(
    pre: _Prepared,
    c: np.ndarray,
    h: np.ndarray,
    interval_cholesky: bool = False,
    want_seen: bool = True,
    termwise: bool = True,
    variance: bool = True,
) -> _SubBounds:
    """Sound bounds (standardised units, margins included) over the boxes [c - h, c + h] (S, p).

    The same enclosures, in the same order of operations per term, as _bound_subboxes_dense, but every
    per-training-point quantity is an (S, m) array per coordinate (no (S, m, p) temporaries and no
    reductions over a length-p trailing axis), the two quadratic bounds share their lines, and the
    Jacobian products go through one BLAS product. With want_seen False the attained mean values are only
    those at the centres (the caller does not steer on them).

    termwise False leaves out the two term-by-term mean enclosures (per-term intervals and chord/tangent
    lines) and keeps the RKHS ones; variance False leaves out the variance (its fields are NaN, the caller
    supplies bounds valid on a box containing this one). Leaving out enclosures of an intersection keeps it
    sound, only (possibly) wider; _bnb_chunk does it where the parent box showed they would not help."""
    s2, g = pre.s2, pre.gamma
    S_, p_ = c.shape
    m_ = pre.z_train.shape[0]
    ys = [pre.z_train[None, :, d] - c[:, d : d + 1] for d in range(p_)]  # y_d = z_{i,d} - c_d (S, m)
    t0 = np.zeros((S_, m_))
    for yd in ys:
        t0 += yd * yd
    t0 *= g
    e0 = np.exp(-t0)
    a = pre.alpha[None, :]
    mu_c = s2 * (e0 @ pre.alpha)
    if termwise:
        tmin = np.zeros((S_, m_))
        tmax = np.zeros((S_, m_))
        for d, yd in enumerate(ys):
            ay = np.abs(yd)
            hd = h[:, d : d + 1]
            near = np.maximum(ay - hd, 0.0)
            tmin += near * near
            far = ay + hd
            tmax += far * far
        tmin *= g
        tmax *= g
        emin, emax = np.exp(-tmin), np.exp(-tmax)
        ap, an = np.maximum(a, 0.0), np.minimum(a, 0.0)
        hi_int = s2 * np.sum(ap * emin + an * emax, axis=1)
        lo_int = s2 * np.sum(ap * emax + an * emin, axis=1)
        dt = tmax - tmin
        small = dt < 1e-12
        safe_dt = np.where(small, 1.0, dt)
        sc = emin * np.where(small, -1.0 + 0.5 * dt, np.expm1(-dt) / safe_dt)
        (b_hi, c_hi), (b_lo, c_lo) = _upper_lines(pre.alpha, tmin, emin, sc, t0, e0)
        del sc, dt, safe_dt, small, tmin, tmax, emin, emax
        hi1, w_hi = _separable_max(pre, b_hi, c_hi, ys, t0, h)
        nlo1, w_lo = _separable_max(pre, b_lo, c_lo, ys, t0, h)
        del b_hi, c_hi, b_lo, c_lo
        hi_tw = np.minimum(hi_int, s2 * hi1)
        lo_tw = np.maximum(lo_int, -s2 * nlo1)
    r2 = np.sum(h * h, axis=1)
    dk = np.sqrt(2.0 * s2 * -np.expm1(-g * r2)) * (1.0 + 1e-12)
    hi_rk = mu_c + pre.rkhs_norm * dk
    lo_rk = mu_c - pre.rkhs_norm * dk
    ae0 = a * e0
    grad = 2.0 * g * s2 * np.stack([np.einsum("sm,sm->s", ae0, yd) for yd in ys], axis=1)
    taylor = pre.rkhs_norm * np.sqrt(2.0 * s2 * _taylor_f(g * r2))
    lin = np.sum(np.abs(grad) * h, axis=1)
    hi_rk = np.minimum(hi_rk, mu_c + lin + taylor)
    lo_rk = np.maximum(lo_rk, mu_c - lin - taylor)
    zmax2 = np.sum((np.abs(c) + h) ** 2, axis=1)
    mm = pre.mean_margin_base + pre.mean_margin_per_z2 * zmax2 * 2.0
    if termwise:
        mean_hi = np.minimum(hi_tw, hi_rk) + mm
        mean_lo = np.maximum(lo_tw, lo_rk) - mm
        termwise_won = (hi_tw < hi_rk) | (lo_tw > lo_rk)
    else:
        mean_hi = hi_rk + mm
        mean_lo = lo_rk - mm
        termwise_won = np.zeros(S_, dtype=bool)
        # attained-value candidates: the corners that maximise / minimise the linear Taylor term
        w_hi = np.sign(grad) * h
        w_lo = -w_hi
    if variance:
        var_lo, var_hi, var_seen = _variance_taylor(pre, ys, e0, h, r2, dk)
    else:
        var_lo, var_hi, var_seen = (np.full(S_, np.nan) for _ in range(3))  # three arrays: filled in place
    if want_seen:
        mu_pts = _mean_at_fast(pre, np.concatenate([c + w_hi, c + w_lo]))
        mu_hi_pt, mu_lo_pt = mu_pts[:S_], mu_pts[S_:]
    else:
        mu_hi_pt = mu_lo_pt = mu_c
    return _SubBounds.with_points(mean_lo, mean_hi, var_lo, var_hi, (mu_c, mu_lo_pt, mu_hi_pt), var_seen,
                                  termwise_won)


def _variance_taylor(
    pre: _Prepared, ys: list[np.ndarray], e0: np.ndarray, h: np.ndarray, r2: np.ndarray, dk: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(var_lo, var_hi, var at the centres) from the Lipschitz and first-order Taylor bounds
    (see _bound_subboxes_dense for the maths)."""
    s2, g = pre.s2, pre.gamma
    S_, m_ = e0.shape
    p_ = len(ys)
    # variance: one BLAS product for L^{-1} k(Z, c) and the p columns of L^{-1} dk(Z, c)/dc
    k_and_J = np.empty((p_ + 1, S_, m_))
    k_and_J[0] = s2 * e0
    for d, yd in enumerate(ys):
        np.multiply(yd, (2.0 * g * s2) * e0, out=k_and_J[d + 1])
    # rows @ L^{-1}^T as the triangular product L^{-1} @ rows^T (BLAS trmm: the same sums of products as
    # the dense product over the nonzero lower triangle, at half the work; rows^T is a Fortran view).
    rows = k_and_J.reshape((p_ + 1) * S_, m_)
    prod = dtrmm(1.0, pre.linv_f, rows.T, lower=1, overwrite_b=1).T.reshape(p_ + 1, S_, m_)
    v_c = prod[0]
    VJ = prod[1:]  # (p, S, m)
    var_c = s2 - np.einsum("sm,sm->s", v_c, v_c)
    vm = pre.var_margin
    sd_hi = np.sqrt(np.maximum(var_c + vm, 0.0))
    sd_lo = np.sqrt(np.maximum(var_c - vm, 0.0))
    var_hi_lip = (sd_hi + dk) ** 2
    var_lo_lip = np.maximum(sd_lo - dk, 0.0) ** 2
    gvec = -np.stack([np.einsum("sm,sm->s", v_c, VJ[d]) for d in range(p_)], axis=1)
    H = np.empty((S_, p_, p_))
    for d in range(p_):
        for e in range(d, p_):
            H[:, d, e] = -np.einsum("sm,sm->s", VJ[d], VJ[e])
            H[:, e, d] = H[:, d, e]
    H[:, np.arange(p_), np.arange(p_)] += 2.0 * g * s2
    quad_hi = np.einsum("sp,spq,sq->s", h, np.abs(H), h)
    lin_v = 2.0 * np.sum(np.abs(gvec) * h, axis=1)
    qm = 4.0 * vm * (1.0 + 2.0 * g * np.sum(h, axis=1) ** 2)
    sqrt_e = np.sqrt(2.0 * s2 * _taylor_f(g * r2))
    q_hi = np.sqrt(np.maximum(var_c + lin_v + quad_hi + qm, 0.0))
    q_lo = np.sqrt(np.maximum(var_c - lin_v - qm, 0.0))
    var_hi_tay = (q_hi + sqrt_e) ** 2
    var_lo_tay = np.maximum(q_lo - sqrt_e, 0.0) ** 2
    var_hi_lip = np.minimum(var_hi_lip, var_hi_tay)
    var_lo_lip = np.maximum(var_lo_lip, var_lo_tay)
    var_hi = np.minimum(var_hi_lip, s2 + vm) + vm
    var_lo = np.maximum(var_lo_lip, 0.0)
    var_lo = np.maximum(var_lo - vm, 0.0)
    return var_lo, var_hi, np.clip(var_c, 0.0, s2)


def _bound_in_slices(
    pre: _Prepared,
    c: np.ndarray,
    h: np.ndarray,
    bnb: BranchAndBound,
    want_seen: bool = True,
    termwise: bool = True,
    variance: bool = True,
) -> _SubBounds:
    """_bound_subboxes on slices of at most ``bnb.slice_subboxes`` sub-boxes (bounds the temporaries),
    the variance on slices of ``bnb.var_slice_subboxes``."""
    if bnb.interval_cholesky:
        size = bnb.slice_subboxes
        parts = [_bound_subboxes_dense(pre, c[s : s + size], h[s : s + size], True) for s in range(0, len(c), size)]
        return _concat_subbounds(parts)
    size = bnb.slice_subboxes
    parts = [
        _bound_subboxes(pre, c[s : s + size], h[s : s + size], False, want_seen, termwise, False)
        for s in range(0, c.shape[0], size)
    ]
    sb = _concat_subbounds(parts)
    if variance:
        vsize = bnb.var_slice_subboxes
        for s in range(0, c.shape[0], vsize):
            e = min(c.shape[0], s + vsize)
            sb.var_lo[s:e], sb.var_hi[s:e], sb.var_seen[s:e] = _variance_bounds(pre, c[s:e], h[s:e])
    return sb


def _concat_subbounds(parts: list[_SubBounds]) -> _SubBounds:
    if len(parts) == 1:
        return parts[0]
    return _SubBounds(
        *(np.concatenate([getattr(p, f) for p in parts]) for f in _SubBounds.__dataclass_fields__)
    )


def _variance_bounds(pre: _Prepared, c: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The variance part of _bound_subboxes on its own (the same operations in the same order)."""
    g = pre.gamma
    ys = [pre.z_train[None, :, d] - c[:, d : d + 1] for d in range(c.shape[1])]
    t0 = np.zeros((c.shape[0], pre.z_train.shape[0]))
    for yd in ys:
        t0 += yd * yd
    t0 *= g
    e0 = np.exp(-t0)
    r2 = np.sum(h * h, axis=1)
    dk = np.sqrt(2.0 * pre.s2 * -np.expm1(-g * r2)) * (1.0 + 1e-12)
    return _variance_taylor(pre, ys, e0, h, r2, dk)


def _bounds_1d_grid(
    pre: _Prepared, zlo: np.ndarray, zhi: np.ndarray, bnb: BranchAndBound
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """One-dimensional kernel inputs (S-DKL): bound once on a fine grid of intervals covering all boxes,
    then each box's bound is the extreme over the grid intervals that cover it (a range-max query on a
    sparse table). Sound because the covering intervals' union contains the box; the over-reach is at
    most one grid step at each end. The step is lengthscale / grid_per_lengthscale, or a 32nd of the
    narrow boxes' width (their 10 % quantile) where that is finer: with a fixed step a refined cell's
    interval (on Dubins 0.02 wide against a step of 0.02) would be bounded over up to three times its width.
    None (bound each box directly) if the grid it needs would be too big."""
    a, b = float(np.min(zlo)), float(np.max(zhi))
    length = 1.0 / np.sqrt(2.0 * pre.gamma)
    coarse = length / bnb.grid_per_lengthscale
    step = coarse
    widths = zhi - zlo
    narrow = float(np.quantile(widths, 0.1)) / 32.0
    if narrow > 0.0:
        step = min(step, narrow)
    G_max = min(2**20, max(4 * zlo.shape[0], 4096))
    if (b - a) / step > G_max:
        wanted = step
        step = (b - a) / G_max  # as fine as the size limit allows
        if step > coarse or step > 4.0 * wanted:
            return None  # too coarse for these boxes: bound each box directly
    G = max(1, int(np.ceil((b - a) / step)))
    edges = a + step * np.arange(G + 1)
    edges[-1] = max(b, edges[-1])
    c = (0.5 * (edges[:-1] + edges[1:]))[:, None]
    h = (0.5 * (edges[1:] - edges[:-1]))[:, None]
    sb = _bound_in_slices(pre, c, h, bnb, want_seen=False)
    # covering index range [i0, i1]: edges[i0] <= zlo and edges[i1 + 1] >= zhi (fixed up after rounding)
    i0 = np.clip(np.floor((zlo - a) / step).astype(np.int64), 0, G - 1)
    i1 = np.clip(np.floor((zhi - a) / step).astype(np.int64), 0, G - 1)
    for _ in range(2):
        i0 = np.where(edges[i0] > zlo, np.maximum(i0 - 1, 0), i0)
        i1 = np.where(edges[i1 + 1] < zhi, np.minimum(i1 + 1, G - 1), i1)
    if not (np.all(edges[i0] <= zlo) and np.all(edges[i1 + 1] >= zhi)):
        return None  # cannot happen for finite input; fall back to the direct bounds rather than guess
    return (
        _range_reduce(sb.mean_lo, i0, i1, np.minimum),
        _range_reduce(sb.mean_hi, i0, i1, np.maximum),
        np.maximum(_range_reduce(sb.var_lo, i0, i1, np.minimum), 0.0),
        _range_reduce(sb.var_hi, i0, i1, np.maximum),
    )


def _range_reduce(values: np.ndarray, i0: np.ndarray, i1: np.ndarray, op: Any) -> np.ndarray:
    """op over values[i0[k] : i1[k] + 1] for every k, via a sparse table (levels of 2^j-wide extremes)."""
    table = [values]
    width = 1
    while 2 * width <= values.shape[0]:
        prev = table[-1]
        table.append(op(prev[:-width], prev[width:]))
        width *= 2
    span = i1 - i0 + 1
    level = np.floor(np.log2(span)).astype(np.int64)
    # guard the float log2 at exact powers of two
    level = np.where((1 << (level + 1)) <= span, level + 1, level)
    level = np.where((1 << level) > span, level - 1, level)
    out = np.empty(i0.shape[0])
    for j in np.unique(level):
        sel = level == j
        t = table[int(j)]
        out[sel] = op(t[i0[sel]], t[i1[sel] - (1 << int(j)) + 1])
    return out


def _gp_box_bounds(
    pre: _Prepared, zlo: np.ndarray, zhi: np.ndarray, bnb: BranchAndBound
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Standardised (mu_lo, mu_hi, var_lo, var_hi) over the kernel-input boxes [zlo, zhi] (N, p)."""
    keep_freed_memory_for_reuse()  # the temporaries below are reused millions of times (tuning.py)
    # BLAS stays on one thread: its products here are small (slice x m x m), and OpenBLAS's own threads
    # spin-wait between them, which measured 1.5-2.5x more CPU time than one thread.
    with threadpool_limits(limits=1, user_api="blas"):
        return _gp_box_bounds_unlimited(pre, zlo, zhi, bnb)


def _gp_box_bounds_unlimited(
    pre: _Prepared, zlo: np.ndarray, zhi: np.ndarray, bnb: BranchAndBound
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    N = zlo.shape[0]
    if zlo.shape[1] == 1 and N >= 64 and bnb.grid_per_lengthscale > 0:
        grid = _bounds_1d_grid(pre, zlo[:, 0], zhi[:, 0], bnb)
        if grid is not None:
            return grid
    out = [np.empty(N) for _ in range(4)]
    threads = _thread_count(bnb)
    # The chunks do not depend on the thread count, so neither do the results (float results of BLAS
    # products can depend on how rows are grouped).
    size = bnb.chunk_boxes
    starts = range(0, N, size)

    def run(s: int) -> None:
        e = min(N, s + size)
        res = _bnb_chunk(pre, zlo[s:e], zhi[s:e], bnb)
        for o, r in zip(out, res):
            o[s:e] = r

    if threads <= 1 or len(starts) == 1:
        for s in starts:
            run(s)
    else:
        # Chunks are independent and write disjoint slices of out; map re-raises any worker's error.
        with ThreadPoolExecutor(max_workers=threads) as pool:
            list(pool.map(run, starts))
    return out[0], out[1], out[2], out[3]


def _thread_count(bnb: BranchAndBound) -> int:
    if bnb.threads:
        return bnb.threads
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _bnb_chunk(
    pre: _Prepared, zlo: np.ndarray, zhi: np.ndarray, bnb: BranchAndBound
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Branch and bound over the boxes of one chunk.

    Each round bounds the *alive* sub-boxes. Afterwards every alive sub-box is either
      - dropped: each of its four bounds is beaten, with margin, by a value attained in its box, so no
        extreme of the box lies in it;
      - frozen: its bounds are within tolerance of the attained values; they stay in the box's
        accumulators (``frz_*``) and it is not bounded again;
      - split in two along its widest side; the halves are alive next round.
    A box's bound in a round is the extreme over its frozen and alive sub-boxes, i.e. over all sub-boxes
    that can hold an extreme; the result is the tightest bound of any round (each is sound).

    Work saved on the halves (both keep every bound sound, since a bound valid on a box is valid on its
    sub-boxes and an intersection of fewer enclosures still encloses):
      - the variance is recomputed only where the parent's variance gap exceeded the tolerance; other
        halves carry the parent's variance bounds and its attained variance (attained in the same box);
      - the term-by-term mean enclosures (the costliest part) only where one of them was the parent's
        tightest mean bound; elsewhere the RKHS/Taylor bounds were tighter and stay so as boxes shrink
        (their slack is second order in the box size).
    """
    n_box = zlo.shape[0]
    inf = np.inf
    m_lo, m_hi = np.full(n_box, -inf), np.full(n_box, inf)
    v_lo, v_hi = np.full(n_box, -inf), np.full(n_box, inf)
    frz_m_lo, frz_m_hi = np.full(n_box, inf), np.full(n_box, -inf)
    frz_v_lo, frz_v_hi = np.full(n_box, inf), np.full(n_box, -inf)
    seen_m_lo, seen_m_hi = np.full(n_box, inf), np.full(n_box, -inf)
    seen_v_lo, seen_v_hi = np.full(n_box, inf), np.full(n_box, -inf)
    owner = np.arange(n_box)
    c = 0.5 * (zlo + zhi)
    h = 0.5 * (zhi - zlo)
    termwise = np.ones(n_box, dtype=bool)  # bound with the term-by-term mean enclosures
    with_var = np.ones(n_box, dtype=bool)  # recompute the variance (else: inherited)
    inh_v_lo = np.full(n_box, np.nan)
    inh_v_hi = np.full(n_box, np.nan)
    inh_v_seen = np.full(n_box, np.nan)
    m_scale = np.sqrt(pre.s2)
    for rnd in range(bnb.max_rounds + 1):
        # the attained values of the last round steer nothing, so they are not evaluated there
        sb = _bound_grouped(pre, c, h, bnb, rnd < bnb.max_rounds, termwise, with_var)
        if not np.all(with_var):
            keep = ~with_var
            sb.var_lo[keep] = inh_v_lo[keep]
            sb.var_hi[keep] = inh_v_hi[keep]
            sb.var_seen[keep] = inh_v_seen[keep]
        active = np.zeros(n_box, dtype=bool)
        active[owner] = True
        r_m_hi, r_m_lo = frz_m_hi.copy(), frz_m_lo.copy()
        r_v_hi, r_v_lo = frz_v_hi.copy(), frz_v_lo.copy()
        np.maximum.at(r_m_hi, owner, sb.mean_hi)
        np.minimum.at(r_m_lo, owner, sb.mean_lo)
        np.maximum.at(r_v_hi, owner, sb.var_hi)
        np.minimum.at(r_v_lo, owner, sb.var_lo)
        m_hi[active] = np.minimum(m_hi[active], r_m_hi[active])
        m_lo[active] = np.maximum(m_lo[active], r_m_lo[active])
        v_hi[active] = np.minimum(v_hi[active], r_v_hi[active])
        v_lo[active] = np.maximum(v_lo[active], r_v_lo[active])
        np.minimum.at(seen_m_lo, owner, sb.mean_seen_lo)
        np.maximum.at(seen_m_hi, owner, sb.mean_seen_hi)
        np.minimum.at(seen_v_lo, owner, sb.var_seen)
        np.maximum.at(seen_v_hi, owner, sb.var_seen)
        if rnd == bnb.max_rounds:
            break
        o = owner
        tol_m = (bnb.rel_tol * (seen_m_hi - seen_m_lo) + bnb.abs_tol * m_scale)[o]
        tol_v = (bnb.rel_tol * (seen_v_hi - seen_v_lo) + bnb.var_abs_tol * pre.s2)[o]
        # Attained values carry float error: beat them by the margins before dropping a sub-box.
        mm = 2.0 * (pre.mean_margin_base + pre.mean_margin_per_z2 * np.sum((np.abs(c) + h) ** 2, axis=1))
        vm = 2.0 * pre.var_margin
        gap_m_hi = sb.mean_hi - seen_m_hi[o]
        gap_m_lo = seen_m_lo[o] - sb.mean_lo
        gap_v_hi = sb.var_hi - seen_v_hi[o]
        gap_v_lo = seen_v_lo[o] - sb.var_lo
        useful = (gap_m_hi > -mm) | (gap_m_lo > -mm) | (gap_v_hi > -vm) | (gap_v_lo > -vm)
        var_split = with_var & ((gap_v_hi > tol_v) | (gap_v_lo > tol_v))
        split = (gap_m_hi > tol_m) | (gap_m_lo > tol_m) | var_split
        n_split = int(np.count_nonzero(split))
        if n_split == 0 or 2 * n_split > bnb.max_subboxes:
            break
        frz = useful & ~split
        np.maximum.at(frz_m_hi, o[frz], sb.mean_hi[frz])
        np.minimum.at(frz_m_lo, o[frz], sb.mean_lo[frz])
        np.maximum.at(frz_v_hi, o[frz], sb.var_hi[frz])
        np.minimum.at(frz_v_lo, o[frz], sb.var_lo[frz])
        c, h, owner = c[split], h[split], owner[split]
        termwise = np.tile((termwise & sb.termwise_won)[split], 2)
        with_var = np.tile(var_split[split], 2)
        inh_v_lo = np.tile(sb.var_lo[split], 2)
        inh_v_hi = np.tile(sb.var_hi[split], 2)
        inh_v_seen = np.tile(sb.var_seen[split], 2)
        # halve every split sub-box along its widest side (one lengthscale for all sides)
        d = np.argmax(h, axis=1)
        rows = np.arange(c.shape[0])
        h = h.copy()
        h[rows, d] *= 0.5
        step = np.zeros_like(c)
        step[rows, d] = h[rows, d]
        c = np.concatenate([c - step, c + step])
        h = np.concatenate([h, h])
        owner = np.concatenate([owner, owner])
    return m_lo, m_hi, np.maximum(v_lo, 0.0), np.minimum(v_hi, pre.s2 + 2.0 * pre.var_margin)


def _bound_grouped(
    pre: _Prepared,
    c: np.ndarray,
    h: np.ndarray,
    bnb: BranchAndBound,
    want_seen: bool,
    termwise: np.ndarray,
    with_var: np.ndarray,
) -> _SubBounds:
    """_bound_in_slices with the enclosures chosen per sub-box: one call per (termwise, with_var) group,
    results put back in the sub-boxes' order (variance fields NaN where with_var is False)."""
    if np.all(termwise) and np.all(with_var):
        return _bound_in_slices(pre, c, h, bnb, want_seen)
    n = c.shape[0]
    fields = _SubBounds.__dataclass_fields__
    out = {f: np.empty(n, dtype=bool if f == "termwise_won" else np.float64) for f in fields}
    for tw in (True, False):
        for va in (True, False):
            idx = np.flatnonzero((termwise == tw) & (with_var == va))
            if idx.size == 0:
                continue
            part = _bound_in_slices(pre, c[idx], h[idx], bnb, want_seen, tw, va)
            for f in fields:
                out[f][idx] = getattr(part, f)
    return _SubBounds(**out)


def _check_state_boxes(lower: Any, upper: Any, n: int, where: str) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(lower, dtype=np.float64)
    hi = np.asarray(upper, dtype=np.float64)
    if lo.ndim != 2 or lo.shape != hi.shape or lo.shape[1] != n:
        raise DataError(
            f"{where}: lower and upper must both have shape (N, {n}); got {lo.shape} and {hi.shape}"
        )
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise DataError(f"{where}: box bounds must be finite numbers")
    if np.any(lo > hi):
        bad = int(np.flatnonzero(np.any(lo > hi, axis=1))[0])
        raise DataError(f"{where}: box {bad} has lower > upper ({lo[bad]} > {hi[bad]})")
    return lo, hi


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
) -> PosteriorBoxBounds:
    """Mean and variance bounds of every output dimension of ``ap`` over the state boxes [lower, upper]
    (N, n). The network is relaxed once for all dimensions unless ``relaxation`` (of these boxes, or of
    boxes containing them) is given."""
    bnb = bnb or BranchAndBound()
    n = _state_dim(ap)
    lo, hi = _check_state_boxes(lower, upper, n, "action_posterior_bounds")
    dims = tuple(range(len(ap.dims)))
    relax = _relaxation_for(ap, lo, hi, relaxation) if _needs_network(ap, dims) else None
    cols = [_dim_bounds(ap, j, lo, hi, relax, bnb) for j in dims]
    return PosteriorBoxBounds(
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
    lo, hi = _check_state_boxes(lower, upper, n, "posterior_bounds")
    relax = _relaxation_for(ap, lo, hi, relaxation) if _needs_network(ap, (int(dim),)) else None
    return _dim_bounds(ap, int(dim), lo, hi, relax, bnb)
