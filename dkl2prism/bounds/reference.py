"""The dense (S, m, p) form of the sub-box enclosures of bounds/enclosures.py.

_bound_subboxes_dense writes the enclosures on (S, m, p) arrays, as the maths reads. It is the reference
the tests check the fast form (enclosures._bound_subboxes) against, and the only form that also intersects
the interval-Cholesky variance enclosure (BranchAndBound.interval_cholesky, used through
branch_bound._bound_in_slices).
"""

from __future__ import annotations

import numpy as np

from dkl2prism.bounds.enclosures import _Prepared, _SubBoxBounds, _taylor_f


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


def _bound_subboxes_dense(
    pre: _Prepared, c: np.ndarray, h: np.ndarray, interval_cholesky: bool = False
) -> _SubBoxBounds:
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
    return _SubBoxBounds.with_points(
        mean_lo, mean_hi, var_lo, var_hi, (mu_c, mu_lo_pt, mu_hi_pt), var_seen=np.clip(var_c, 0.0, s2),
        termwise_won=(np.minimum(hi_int, hi_lin) < hi_rk) | (np.maximum(lo_int, lo_lin) > lo_rk),
    )
