"""Sound enclosures of a GP's posterior mean and variance over sub-boxes of kernel inputs.

For one output dimension the GP part is, in standardised units (learning/posterior.py),

    mu(z)  = sum_i alpha_i k(z, z_i),           k(z, z') = s2 exp(-gamma |z - z'|^2),  gamma = 1 / (2 l^2)
    var(z) = s2 - |L^{-1} k(Z, z)|^2,           L L^T = K + noise I.

On a box with centre c and half-widths h we intersect several sound enclosures (docs/soundness.md §4):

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
  * first-order Taylor of the posterior feature map (see _variance_taylor), second order in the box size;
  * the posterior standard deviation is 1-Lipschitz in d_k (it is the norm of the posterior-covariance
    feature map, and k - k_post is a PSD kernel, so d_post <= d_k): sigma(c) - D <= sigma(z) <= sigma(c) + D
    with D = max over the box of d_k(z, c);
  * optionally (BranchAndBound.interval_cholesky) interval arithmetic: k(Z, z) in [k_lo, k_hi] gives
    L^{-1} k in [L^{-1} k_mid -/+ |L^{-1}| k_rad], hence bounds on |L^{-1} k|^2 (rarely tighter, 2x cost;
    only in the dense form, bounds/reference.py);
  * 0 <= var <= s2.

All arithmetic is float64 and every result is widened by a margin that covers rounding (see _Prepared).

Implementation: _bound_subboxes works on one (S, m) array per input coordinate (no (S, m, p) temporaries),
shares the chord/tangent lines of the upper and lower quadratic bounds, gets L^{-1} k(Z, c) and the p
columns of L^{-1} dk(Z, c)/dc from one triangular BLAS product (trmm), and can skip the attained-value
evaluations (the last branch-and-bound round steers nothing with them). bounds/reference.py holds the
(S, m, p) reference form of the same maths (the tests check that both agree to rounding), which also serves
interval_cholesky.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import solve_triangular

from dkl2prism.bounds.device import NUMPY
from dkl2prism.errors import DataError
from dkl2prism.learning.posterior import DimPosterior

_EPS = float(np.finfo(np.float64).eps)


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


def _taylor_f(x: Any, xp: Any = NUMPY) -> Any:
    """An upper bound of f(x) = 1 - e^-x + x - 2x e^-x (x >= 0): the alternating series
    1.5 x^2 - 5/6 x^3 + 7/24 x^4 (terms decreasing, ending on a positive one) below x = 0.01, where the
    closed form cancels, the closed form above; widened by a relative 1e-9 for rounding."""
    series = x * x * (1.5 - x * (5.0 / 6.0 - x * (7.0 / 24.0)))
    closed = -xp.expm1(-x) + x - 2.0 * x * xp.exp(-x)
    return xp.where(x < 0.01, series, closed) * (1.0 + 1e-9) + 1e-300


@dataclass(frozen=True)
class _SubBoxBounds:
    """Branch and bound's working record of S sub-boxes: sound bounds in standardised units (arrays (S,)),
    values attained in each sub-box, and which enclosure won. Not a PosteriorBounds: the variance fields are
    NaN placeholders where the caller fills in inherited bounds (in place), and it is checked by nobody."""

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
                    mu_points: tuple[np.ndarray, ...], var_seen: np.ndarray, termwise_won: np.ndarray) -> _SubBoxBounds:
        """The bounds, with the attained mean range taken over the posterior means at a few points of each
        sub-box (``mu_points``: arrays (S,), e.g. at the centre and at the quadratic bounds' extremisers)."""
        return _SubBoxBounds(
            mean_lo=mean_lo, mean_hi=mean_hi, var_lo=var_lo, var_hi=var_hi,
            mean_seen_lo=np.minimum.reduce(mu_points), mean_seen_hi=np.maximum.reduce(mu_points),
            var_seen=var_seen, termwise_won=termwise_won,
        )


def _upper_lines(
    alpha: Any, tmin: Any, emin: Any, sc: Any, t0: Any, e0: Any, xp: Any = NUMPY
) -> tuple[tuple[Any, Any], tuple[Any, Any]]:
    """Coefficients (beta, const), each (S, m), of the upper lines of sum_i alpha_i exp(-t_i) and of
    sum_i -alpha_i exp(-t_i): the chord for a positive coefficient, the tangent at t0 for a negative one
    (see _mean_upper_quadratic). With a = |alpha_i|, chord: beta = a sc, const = a (emin - sc tmin);
    tangent: beta = a e0, const = -a e0 (1 + t0) (a zero coefficient gives 0 either way)."""
    mag = xp.abs(alpha)[None, :]
    chord_b = mag * sc
    chord_c = mag * (emin - sc * tmin)
    tan_b = mag * e0
    tan_c = -tan_b * (1.0 + t0)
    pos, neg = (alpha > 0)[None, :], (alpha < 0)[None, :]
    upper = (xp.where(pos, chord_b, tan_b), xp.where(pos, chord_c, tan_c))
    lower = (xp.where(neg, chord_b, tan_b), xp.where(neg, chord_c, tan_c))
    return upper, lower


def _separable_max(
    pre: _Prepared,
    beta: Any,
    const: Any,
    ys: list[Any],
    t0: Any,
    h: Any,
    xp: Any = NUMPY,
) -> tuple[Any, Any]:
    """max over w in [-h, h] of sum_i (const_i + beta_i t_i(w)), t_i(w) = gamma |y_i - w|^2, and the
    maximiser (the same maths as _mean_upper_quadratic; ys holds y's coordinates as (S, m) arrays and
    t0 = gamma sum_d y_d^2)."""
    g = pre.gamma
    B = xp.sum(beta, axis=1)
    v = xp.stack([xp.einsum("sm,sm->s", beta, yd) for yd in ys], axis=1)  # (S, p)
    # gamma sum_i beta_i |y_i|^2 = sum_i beta_i t0_i
    base = xp.sum(const, axis=1) + xp.einsum("sm,sm->s", beta, t0)
    q_plus = g * (B[:, None] * h * h - 2.0 * v * h)
    q_minus = g * (B[:, None] * h * h + 2.0 * v * h)
    concave = B < 0
    safe_B = xp.where(concave, B, -1.0)
    w_star = xp.clip(v / safe_B[:, None], -h, h)
    q_star = xp.where(concave[:, None], g * (B[:, None] * w_star * w_star - 2.0 * v * w_star), -xp.inf)
    q = xp.stack([q_minus, q_plus, q_star])
    pick = xp.argmax(q, axis=0)
    w = xp.where(pick == 0, -h, xp.where(pick == 1, h, w_star))
    return base + xp.max(q, axis=0).sum(axis=1), w


def _mean_at_fast(pre: _Prepared, z: Any, xp: Any = NUMPY) -> Any:
    """mu at the points z (S, p) with |z - z_i|^2 = |z|^2 + |z_i|^2 - 2 z.z_i (one BLAS product).

    Only for attained values (steering and pruning): the expansion's rounding error in t_i is below
    ~8 eps gamma (|z|^2 + |z_i|^2), so the error in mu is below 8 eps s2 |alpha|_1 gamma (|z|^2 + max|z_i|^2),
    far inside the margin 2 * (mean_margin_base + 2 mean_margin_per_z2 |z|^2) that pruning allows them."""
    k = xp.constants(pre)
    zt = k.z_train
    t = z @ (-2.0 * zt.T)
    t += xp.sum(z * z, axis=1)[:, None]
    t += xp.sum(zt * zt, axis=1)[None, :]
    t *= -pre.gamma
    xp.exp(t, out=t)
    return pre.s2 * (t @ k.alpha)


def _bound_subboxes(
    pre: _Prepared,
    c: Any,
    h: Any,
    interval_cholesky: bool = False,
    want_seen: bool = True,
    termwise: bool = True,
    variance: bool = True,
    xp: Any = NUMPY,
) -> _SubBoxBounds:
    """Sound bounds (standardised units, margins included) over the boxes [c - h, c + h] (S, p).

    The same enclosures, in the same order of operations per term, as reference._bound_subboxes_dense, but every
    per-training-point quantity is an (S, m) array per coordinate (no (S, m, p) temporaries and no
    reductions over a length-p trailing axis), the two quadratic bounds share their lines, and the
    Jacobian products go through one BLAS product. With want_seen False the attained mean values are only
    those at the centres (the caller does not steer on them).

    termwise False leaves out the two term-by-term mean enclosures (per-term intervals and chord/tangent
    lines) and keeps the RKHS ones; variance False leaves out the variance (its fields are NaN, the caller
    supplies bounds valid on a box containing this one). Leaving out enclosures of an intersection keeps it
    sound, only (possibly) wider; branch_bound._bnb_chunk does it where the parent box showed they would not
    help.

    ``xp`` is the array namespace (bounds/device.py): numpy (c, h numpy arrays; the default) or torch on a
    device (c, h tensors there). The result is numpy either way."""
    s2, g = pre.s2, pre.gamma
    S_, p_ = c.shape
    k = xp.constants(pre)
    m_ = k.z_train.shape[0]
    ys = [k.z_train[None, :, d] - c[:, d : d + 1] for d in range(p_)]  # y_d = z_{i,d} - c_d (S, m)
    t0 = xp.zeros((S_, m_))
    for yd in ys:
        t0 += yd * yd
    t0 *= g
    e0 = xp.exp(-t0)
    a = k.alpha[None, :]
    mu_c = s2 * (e0 @ k.alpha)
    if termwise:
        tmin = xp.zeros((S_, m_))
        tmax = xp.zeros((S_, m_))
        for d, yd in enumerate(ys):
            ay = xp.abs(yd)
            hd = h[:, d : d + 1]
            near = xp.maximum(ay - hd, 0.0)
            tmin += near * near
            far = ay + hd
            tmax += far * far
        tmin *= g
        tmax *= g
        emin, emax = xp.exp(-tmin), xp.exp(-tmax)
        ap, an = xp.maximum(a, 0.0), xp.minimum(a, 0.0)
        hi_int = s2 * xp.sum(ap * emin + an * emax, axis=1)
        lo_int = s2 * xp.sum(ap * emax + an * emin, axis=1)
        dt = tmax - tmin
        small = dt < 1e-12
        safe_dt = xp.where(small, 1.0, dt)
        sc = emin * xp.where(small, -1.0 + 0.5 * dt, xp.expm1(-dt) / safe_dt)
        (b_hi, c_hi), (b_lo, c_lo) = _upper_lines(k.alpha, tmin, emin, sc, t0, e0, xp)
        del sc, dt, safe_dt, small, tmin, tmax, emin, emax
        hi1, w_hi = _separable_max(pre, b_hi, c_hi, ys, t0, h, xp)
        nlo1, w_lo = _separable_max(pre, b_lo, c_lo, ys, t0, h, xp)
        del b_hi, c_hi, b_lo, c_lo
        hi_tw = xp.minimum(hi_int, s2 * hi1)
        lo_tw = xp.maximum(lo_int, -s2 * nlo1)
    r2 = xp.sum(h * h, axis=1)
    dk = xp.sqrt(2.0 * s2 * -xp.expm1(-g * r2)) * (1.0 + 1e-12)
    hi_rk = mu_c + pre.rkhs_norm * dk
    lo_rk = mu_c - pre.rkhs_norm * dk
    ae0 = a * e0
    grad = 2.0 * g * s2 * xp.stack([xp.einsum("sm,sm->s", ae0, yd) for yd in ys], axis=1)
    taylor = pre.rkhs_norm * xp.sqrt(2.0 * s2 * _taylor_f(g * r2, xp))
    lin = xp.sum(xp.abs(grad) * h, axis=1)
    hi_rk = xp.minimum(hi_rk, mu_c + lin + taylor)
    lo_rk = xp.maximum(lo_rk, mu_c - lin - taylor)
    zmax2 = xp.sum((xp.abs(c) + h) ** 2, axis=1)
    mm = pre.mean_margin_base + pre.mean_margin_per_z2 * zmax2 * 2.0
    if termwise:
        mean_hi = xp.minimum(hi_tw, hi_rk) + mm
        mean_lo = xp.maximum(lo_tw, lo_rk) - mm
        termwise_won = (hi_tw < hi_rk) | (lo_tw > lo_rk)
    else:
        mean_hi = hi_rk + mm
        mean_lo = lo_rk - mm
        termwise_won = np.zeros(S_, dtype=bool)
        # attained-value candidates: the corners that maximise / minimise the linear Taylor term
        w_hi = xp.sign(grad) * h
        w_lo = -w_hi
    if variance:
        var_lo, var_hi, var_seen = _variance_taylor(pre, ys, e0, h, r2, dk, xp)
    else:
        var_lo, var_hi, var_seen = (np.full(S_, np.nan) for _ in range(3))  # three arrays: filled in place
    if want_seen:
        mu_pts = _mean_at_fast(pre, xp.concatenate([c + w_hi, c + w_lo]), xp)
        mu_hi_pt, mu_lo_pt = mu_pts[:S_], mu_pts[S_:]
    else:
        mu_hi_pt = mu_lo_pt = mu_c
    back = xp.to_numpy
    return _SubBoxBounds.with_points(back(mean_lo), back(mean_hi), back(var_lo), back(var_hi),
                                     (back(mu_c), back(mu_lo_pt), back(mu_hi_pt)), back(var_seen),
                                     back(termwise_won))


def _variance_taylor(
    pre: _Prepared, ys: list[Any], e0: Any, h: Any, r2: Any, dk: Any, xp: Any = NUMPY
) -> tuple[Any, Any, Any]:
    """(var_lo, var_hi, var at the centres) from the Lipschitz and first-order Taylor bounds.

    Lipschitz: sigma(c) - D <= sigma(z) <= sigma(c) + D with D = dk (module docstring), sigma(c) rounded
    outward by var_margin.
    Taylor: first order in the posterior feature map psi (sigma(z) = |psi_z| in the posterior RKHS).
    psi_z = psi_c + w.grad psi_c + R, and |R| <= sqrt(E) with E = 2 s2 f(gamma |w|^2) the prior Taylor
    remainder (module docstring; psi = T^(1/2) phi with 0 <= T <= I). |psi_c + w.grad psi_c|^2 =
    var_c + 2 w.g + w^T H w with g = -v_c^T V_J, H = 2 gamma s2 I - V_J^T V_J (V_J = L^{-1} dk(Z, c)/dc);
    H is a Gram matrix (PSD), so 0 <= w^T H w <= |h|^T |H| |h|. The same maths in (S, m, p) form:
    reference._bound_subboxes_dense. Arrays of ``xp`` (bounds/device.py), results too."""
    s2, g = pre.s2, pre.gamma
    S_, m_ = e0.shape
    p_ = len(ys)
    # variance: one triangular product for L^{-1} k(Z, c) and the p columns of L^{-1} dk(Z, c)/dc
    k_and_J = xp.empty((p_ + 1, S_, m_))
    k_and_J[0] = s2 * e0
    for d, yd in enumerate(ys):
        xp.multiply(yd, (2.0 * g * s2) * e0, out=k_and_J[d + 1])
    # rows @ L^{-1}^T (numpy: BLAS trmm on the lower triangle; bounds/device.py)
    rows = k_and_J.reshape((p_ + 1) * S_, m_)
    prod = xp.rows_times_linv_t(xp.constants(pre), rows).reshape(p_ + 1, S_, m_)
    v_c = prod[0]
    VJ = prod[1:]  # (p, S, m)
    var_c = s2 - xp.einsum("sm,sm->s", v_c, v_c)
    vm = pre.var_margin
    sd_hi = xp.sqrt(xp.maximum(var_c + vm, 0.0))
    sd_lo = xp.sqrt(xp.maximum(var_c - vm, 0.0))
    var_hi_lip = (sd_hi + dk) ** 2
    var_lo_lip = xp.maximum(sd_lo - dk, 0.0) ** 2
    gvec = -xp.stack([xp.einsum("sm,sm->s", v_c, VJ[d]) for d in range(p_)], axis=1)
    H = xp.empty((S_, p_, p_))
    for d in range(p_):
        for e in range(d, p_):
            H[:, d, e] = -xp.einsum("sm,sm->s", VJ[d], VJ[e])
            H[:, e, d] = H[:, d, e]
    H[:, xp.arange(p_), xp.arange(p_)] += 2.0 * g * s2
    quad_hi = xp.einsum("sp,spq,sq->s", h, xp.abs(H), h)
    lin_v = 2.0 * xp.sum(xp.abs(gvec) * h, axis=1)
    qm = 4.0 * vm * (1.0 + 2.0 * g * xp.sum(h, axis=1) ** 2)
    sqrt_e = xp.sqrt(2.0 * s2 * _taylor_f(g * r2, xp))
    q_hi = xp.sqrt(xp.maximum(var_c + lin_v + quad_hi + qm, 0.0))
    q_lo = xp.sqrt(xp.maximum(var_c - lin_v - qm, 0.0))
    var_hi_tay = (q_hi + sqrt_e) ** 2
    var_lo_tay = xp.maximum(q_lo - sqrt_e, 0.0) ** 2
    var_hi_lip = xp.minimum(var_hi_lip, var_hi_tay)
    var_lo_lip = xp.maximum(var_lo_lip, var_lo_tay)
    var_hi = xp.minimum(var_hi_lip, s2 + vm) + vm
    var_lo = xp.maximum(var_lo_lip, 0.0)
    var_lo = xp.maximum(var_lo - vm, 0.0)
    return var_lo, var_hi, xp.clip(var_c, 0.0, s2)


def _concat_subbox_bounds(parts: list[_SubBoxBounds]) -> _SubBoxBounds:
    if len(parts) == 1:
        return parts[0]
    return _SubBoxBounds(
        *(np.concatenate([getattr(p, f) for p in parts]) for f in _SubBoxBounds.__dataclass_fields__)
    )


def _variance_bounds(pre: _Prepared, c: Any, h: Any, xp: Any = NUMPY) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The variance part of _bound_subboxes on its own (the same operations in the same order), as numpy
    arrays; c, h and the arithmetic in ``xp`` (bounds/device.py)."""
    g = pre.gamma
    z_train = xp.constants(pre).z_train
    ys = [z_train[None, :, d] - c[:, d : d + 1] for d in range(c.shape[1])]
    t0 = xp.zeros((c.shape[0], z_train.shape[0]))
    for yd in ys:
        t0 += yd * yd
    t0 *= g
    e0 = xp.exp(-t0)
    r2 = xp.sum(h * h, axis=1)
    dk = xp.sqrt(2.0 * pre.s2 * -xp.expm1(-g * r2)) * (1.0 + 1e-12)
    lo, hi, seen = _variance_taylor(pre, ys, e0, h, r2, dk, xp)
    return xp.to_numpy(lo), xp.to_numpy(hi), xp.to_numpy(seen)
