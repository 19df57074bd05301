"""Sound linear relaxation of a ReLU network over boxes: batched backward CROWN in float64.

For g = L_K ∘ relu ∘ L_{K-1} ∘ ... ∘ relu ∘ L_1 with affine L_k(a) = W_k a + b_k and a box
B = [lower, upper] of inputs, CROWN (Zhang et al., 2018) finds per box matrices and offsets with

    A_lo x + b_lo  <=  g(x)  <=  A_hi x + b_hi      for every x in B.

Each ReLU a = relu(z) with pre-activation bounds z in [l, u] is enclosed by two lines:

    inactive (u <= 0):   a = 0
    active   (l >= 0):   a = z
    unstable (l < 0 < u): s_lo z <= a <= s_up (z - l),   s_up = u / (u - l),  s_lo in [0, 1]

(the upper line is the chord of relu over [l, u]; any lower slope in [0, 1] is valid). An upper bound of
Λ z_k (Λ a row vector) is found backwards: Λ z_k = Λ W_k a_{k-1} + Λ b_k; with M = Λ W_k, positive entries
of M take the upper line of a_{k-1}, negative entries the lower line, giving a linear function of z_{k-1},
and so on down to x. Pre-activation bounds [l_k, u_k] of the hidden layers are found the same way (each
hidden layer is itself the output of a shorter network), intersected with interval arithmetic (IBP).

Boxes are a batch axis (chunked to bound memory). Everything is float64; the exact-arithmetic bounds are
then widened by a margin that covers float64 rounding (docs/soundness.md §3): with mag_k the magnitude bound
mag_0 = max(|lower|, |upper|), mag_k = |W_k| mag_{k-1} + |b_k|, every rounding error in evaluating g or the
bounds is far below 1e-10 * (1 + mag_K) for any realistic depth and width (it is ~ depth * width * 2^-53).

On a device (``relax_network(..., device="cuda")``, [compute] device): the backward products run there in
float64 and come back as numpy float64; the margin, the magnitudes and the concretisation stay on the CPU.
The margin needs no change: each rounding step of the pass is a float64 sum of products (a matrix product,
an einsum, an affine map) or an exactly rounded element-wise operation (clamp, a product, a quotient of
the chord slope), whose error obeys the a-priori bound |fl(Σ x_i y_i) − Σ x_i y_i| ≤ γ_n Σ |x_i y_i|,
γ_n = n 2^-53 / (1 − n 2^-53), for ANY summation order and with or without fused multiply-adds (an FMA
rounds once). Summed over the layers these stay below depth · width · 2^-53 · (1 + mag_K) up to a small
factor, far inside 1e-10 (1 + mag_K); none of it assumes the CPU's order or bits. The ReLU lines are taken
from whatever l, u the device computed: the relaxation of relu over [l, u] is exact arithmetic on those
numbers, and an l or u off by a rounding error moves the bound by no more than that error times |W|, which
is the same a-priori term (docs/soundness.md §3).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from dkl2prism.bounds.device import cpu_threads, torch_device
from dkl2prism.errors import ConfigError, DataError, ToolError

# Relative float margin (see module docstring) and the bound on elements of the largest intermediate array
# per chunk (2**24 float64 = 128 MiB).
_MARGIN_REL = 1e-10
_CHUNK_ELEMENTS = 2**24

RELU_LOWER_SLOPES = ("adaptive", "parallel")


@dataclass(frozen=True)
class LinearRelaxation:
    """Linear bounds of a network g on N input boxes.

    For box i and every x with lower[i] <= x <= upper[i]:
        A_lo[i] @ x + b_lo[i] <= g(x) <= A_hi[i] @ x + b_hi[i]   and   out_lo[i] <= g(x) <= out_hi[i].
    """

    lower: np.ndarray  # (N, d_in) the input boxes these bounds hold on
    upper: np.ndarray  # (N, d_in)
    A_lo: np.ndarray  # (N, d_out, d_in)
    b_lo: np.ndarray  # (N, d_out)
    A_hi: np.ndarray  # (N, d_out, d_in)
    b_hi: np.ndarray  # (N, d_out)
    out_lo: np.ndarray  # (N, d_out)
    out_hi: np.ndarray  # (N, d_out)

    @property
    def n_boxes(self) -> int:
        return int(self.lower.shape[0])

    @property
    def d_out(self) -> int:
        return int(self.b_lo.shape[1])

    def on_boxes(self, parent: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> LinearRelaxation:
        """The bounds of box ``parent[c]`` restricted to child box c, without re-running CROWN.

        A parent's linear bounds hold on every sub-box, so only the output box is recomputed (by
        concretising the parent's lines over the child, intersected with the parent's output box).
        """
        parent = np.asarray(parent)
        if parent.ndim != 1 or not np.issubdtype(parent.dtype, np.integer):
            raise DataError("on_boxes: 'parent' must be a 1-D integer array of parent box indices")
        if parent.size and (parent.min() < 0 or parent.max() >= self.n_boxes):
            raise DataError(f"on_boxes: parent indices must lie in 0..{self.n_boxes - 1}")
        lo, hi = check_boxes(lower, upper, self.lower.shape[1], "on_boxes")
        if lo.shape[0] != parent.shape[0]:
            raise DataError(
                f"on_boxes: got {lo.shape[0]} child boxes but {parent.shape[0]} parent indices; "
                "give one parent per child"
            )
        inside = np.all((lo >= self.lower[parent]) & (hi <= self.upper[parent]), axis=1)
        if not np.all(inside):
            bad = int(np.flatnonzero(~inside)[0])
            raise DataError(
                f"on_boxes: child box {bad} is not inside its parent box {int(parent[bad])}; the parent's linear "
                "bounds only hold inside the parent"
            )
        A_lo, b_lo, A_hi, b_hi = self.A_lo[parent], self.b_lo[parent], self.A_hi[parent], self.b_hi[parent]
        c_lo, c_hi = concretize(A_lo, b_lo, A_hi, b_hi, lo, hi)
        # Concretisation rounds like any float computation; widen it by the same relative margin.
        slack = _MARGIN_REL * (1.0 + np.abs(c_lo) + np.abs(c_hi))
        out_lo = np.maximum(c_lo - slack, self.out_lo[parent])
        out_hi = np.minimum(c_hi + slack, self.out_hi[parent])
        return LinearRelaxation(lo, hi, A_lo, b_lo, A_hi, b_hi, out_lo, out_hi)

    def tightened_with(self, other: LinearRelaxation) -> LinearRelaxation:
        """``other``'s linear bounds (of the same boxes) with the output box both imply: each holds on
        every box, so their intersection does. Refinement uses it with a fresh CROWN pass on a child,
        whose lines are far tighter than the parent's when the child is small (its ReLUs are stable)."""
        if not (np.array_equal(self.lower, other.lower) and np.array_equal(self.upper, other.upper)):
            raise DataError("tightened_with: both relaxations must be of the same boxes")
        out_lo = np.maximum(self.out_lo, other.out_lo)
        out_hi = np.minimum(self.out_hi, other.out_hi)
        return LinearRelaxation(other.lower, other.upper, other.A_lo, other.b_lo, other.A_hi, other.b_hi,
                                out_lo, out_hi)

    def rows(self, idx: np.ndarray) -> LinearRelaxation:
        """The bounds of boxes ``idx`` only."""
        return LinearRelaxation(*(getattr(self, f.name)[idx] for f in dataclasses.fields(self)))

    @staticmethod
    def concat(parts: Sequence[LinearRelaxation]) -> LinearRelaxation:
        return LinearRelaxation(*(np.concatenate([getattr(p, f.name) for p in parts])
                                  for f in dataclasses.fields(LinearRelaxation)))


def concretize(
    A_lo: np.ndarray,
    b_lo: np.ndarray,
    A_hi: np.ndarray,
    b_hi: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact range of the lower line's minimum and the upper line's maximum over each box:
    min_x A x + b = A c - |A| r + b and max_x A x + b = A c + |A| r + b (c centre, r half-width)."""
    c = 0.5 * (lower + upper)
    r = 0.5 * (upper - lower)
    lo = np.einsum("noi,ni->no", A_lo, c) - np.einsum("noi,ni->no", np.abs(A_lo), r) + b_lo
    hi = np.einsum("noi,ni->no", A_hi, c) + np.einsum("noi,ni->no", np.abs(A_hi), r) + b_hi
    return lo, hi


def affine_chain(net: nn.Module) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """The network as float64 affine maps [(W_1, b_1), ..., (W_K, b_K)] with a ReLU between consecutive ones.

    Consecutive Linear layers are composed, Identity layers skipped, a repeated ReLU dropped (relu is
    idempotent); a leading or trailing ReLU gets an identity affine map on its other side.
    """
    if not isinstance(net, nn.Sequential):
        raise ConfigError(
            f"the network must be an nn.Sequential of Linear and ReLU layers, got {type(net).__name__}"
        )
    maps: list[tuple[torch.Tensor, torch.Tensor]] = []
    pending: tuple[torch.Tensor, torch.Tensor] | None = None  # affine map since the last ReLU
    relu_open = False  # a ReLU is waiting for the next affine map
    for layer in net:
        if isinstance(layer, nn.Linear):
            W = layer.weight.detach().to(torch.float64).clone()
            b = (
                layer.bias.detach().to(torch.float64).clone()
                if layer.bias is not None
                else torch.zeros(W.shape[0], dtype=torch.float64)
            )
            if pending is None:
                pending = (W, b)
            else:  # compose W (W_p a + b_p) + b
                pending = (W @ pending[0], W @ pending[1] + b)
            relu_open = False
        elif isinstance(layer, nn.ReLU):
            if relu_open:
                continue
            if pending is None:
                if maps:  # ReLU right after a ReLU was handled above; here: leading ReLU
                    continue
                d = _first_in_features(net)
                pending = (torch.eye(d, dtype=torch.float64), torch.zeros(d, dtype=torch.float64))
            maps.append(pending)
            pending = None
            relu_open = True
        elif isinstance(layer, nn.Identity):
            continue
        else:
            raise ConfigError(
                f"the network may only contain Linear, ReLU and Identity layers, got {type(layer).__name__}; "
                "fold normalisations into the Linear layers"
            )
    if pending is None:
        if not maps:
            raise ConfigError("the network has no Linear layer")
        d = maps[-1][0].shape[0]
        pending = (torch.eye(d, dtype=torch.float64), torch.zeros(d, dtype=torch.float64))
    maps.append(pending)
    for k in range(1, len(maps)):
        if maps[k][0].shape[1] != maps[k - 1][0].shape[0]:
            raise ConfigError("the network's Linear layers have mismatched sizes")
    return maps


def _first_in_features(net: nn.Sequential) -> int:
    for layer in net:
        if isinstance(layer, nn.Linear):
            return int(layer.in_features)
    raise ConfigError("the network has no Linear layer")


def check_boxes(lower: object, upper: object, d_in: int, where: str) -> tuple[np.ndarray, np.ndarray]:
    """Boxes [lower, upper] of shape (N, d_in) as float64 arrays (numpy or torch input), or a DataError naming
    ``where`` for a wrong shape, a non-finite bound or lower > upper."""
    lo = _as_array(lower)
    hi = _as_array(upper)
    if lo.ndim != 2 or lo.shape != hi.shape or lo.shape[1] != d_in:
        raise DataError(
            f"{where}: lower and upper must both have shape (N, {d_in}); got {lo.shape} and {hi.shape}"
        )
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise DataError(f"{where}: box bounds must be finite numbers")
    if np.any(lo > hi):
        bad = int(np.flatnonzero(np.any(lo > hi, axis=1))[0])
        raise DataError(
            f"{where}: box {bad} has lower > upper ({lo[bad]} > {hi[bad]}); swap or fix the bounds"
        )
    return lo, hi


def _as_array(x: object) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().to(torch.float64).numpy()
    return np.asarray(x, dtype=np.float64)


def _relu_lines(
    l: torch.Tensor, u: torch.Tensor, lower_slope: str
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(s_up, t_up, s_lo) with s_lo z <= relu(z) <= s_up z + t_up for z in [l, u], per neuron.

    With u+ = max(u, 0), l- = min(l, 0): the chord slope s_up = u+ / (u+ - l-) is 1 when active (l >= 0),
    0 when inactive (u <= 0) and u / (u - l) when unstable, and t_up = -l- s_up is zero unless unstable,
    so one formula covers all three regimes (written without branches: torch.where/ones_like are slow).
    The adaptive lower slope [u >= -l] is 1 when active and 0 when inactive (or l = u = 0, where either
    is exact).
    """
    up = u.clamp(min=0)
    ln = l.clamp(max=0)
    s_up = up / (up - ln).clamp(min=1e-300)
    t_up = -ln * s_up
    s_lo = (u >= -l).to(u.dtype) if lower_slope == "adaptive" else s_up
    return s_up, t_up, s_lo


def _backward(
    k: int,
    maps: list[tuple[torch.Tensor, torch.Tensor]],
    lines: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]],
    batch: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Lower and upper linear bounds (A_lo, c_lo, A_hi, c_hi), A (B, h_k, n), c (B, h_k), of z_k, the
    output of map k (0-based, k >= 1), over x; lines[i] relaxes relu(z_i) for i < k.

    Upper bound of Λ z_i+1 with M = Λ W_{i+1}: positive entries of M take the upper line of relu(z_i),
    negative ones the lower line:  Λ_U' = M⁺ diag(s_up) + M⁻ diag(s_lo),  bias += M⁺ t_up; the lower
    bound swaps the lines. The first step has the shared M = W_k; there
        M⁺ X + M⁻ Y = M (X + Y)/2 + |M| (X - Y)/2,
    so both bounds need only the two products with M and |M|.
    """
    W, b = maps[k]
    s_up, t_up, s_lo = lines[k - 1]
    Wp, Wn = W.clamp(min=0), W.clamp(max=0)
    Wi, bi = maps[k - 1]
    half_sum = 0.5 * (s_up + s_lo)  # (B, h)
    half_dif = 0.5 * (s_up - s_lo)
    c_hi = b + t_up @ Wp.T  # (B, r)
    c_lo = b + t_up @ Wn.T
    if k == 1:
        S = _shared_times_batched(W, half_sum[:, :, None] * Wi)
        D = _shared_times_batched(W.abs(), half_dif[:, :, None] * Wi)
        bs = (half_sum * bi) @ W.T
        bd = (half_dif * bi) @ W.abs().T
        return S - D, c_lo + bs - bd, S + D, c_hi + bs + bd
    lam_hi = Wp[None] * s_up[:, None, :] + Wn[None] * s_lo[:, None, :]  # (B, r, h)
    lam_lo = Wp[None] * s_lo[:, None, :] + Wn[None] * s_up[:, None, :]
    c_hi = c_hi + lam_hi @ bi
    c_lo = c_lo + lam_lo @ bi
    M_hi = lam_hi @ Wi
    M_lo = lam_lo @ Wi
    for i in range(k - 2, -1, -1):
        s_up, t_up, s_lo = lines[i]
        Wi, bi = maps[i]
        Mp, Mn = M_hi.clamp(min=0), M_hi.clamp(max=0)
        c_hi = c_hi + torch.einsum("brh,bh->br", Mp, t_up)
        lam_hi = Mp * s_up[:, None, :] + Mn * s_lo[:, None, :]
        Mp, Mn = M_lo.clamp(min=0), M_lo.clamp(max=0)
        c_lo = c_lo + torch.einsum("brh,bh->br", Mn, t_up)
        lam_lo = Mp * s_lo[:, None, :] + Mn * s_up[:, None, :]
        c_hi = c_hi + lam_hi @ bi
        c_lo = c_lo + lam_lo @ bi
        M_hi = lam_hi @ Wi
        M_lo = lam_lo @ Wi
    return M_lo, c_lo, M_hi, c_hi


def _shared_times_batched(M: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """M (r, h) @ X (B, h, n) -> (B, r, n) as one GEMM on a (h, B*n) matrix."""
    B, h, n = X.shape
    Y = M @ X.permute(1, 0, 2).reshape(h, B * n)
    return Y.reshape(M.shape[0], B, n).permute(1, 0, 2)


def _crown_chunk(
    maps: list[tuple[torch.Tensor, torch.Tensor]], lo: torch.Tensor, hi: torch.Tensor, lower_slope: str
) -> tuple[torch.Tensor, ...]:
    B = lo.shape[0]
    xc = 0.5 * (lo + hi)
    xr = 0.5 * (hi - lo)

    def conc(A: torch.Tensor, c: torch.Tensor, sign: float) -> torch.Tensor:
        return torch.einsum("bri,bi->br", A, xc) + sign * torch.einsum("bri,bi->br", A.abs(), xr) + c

    lines: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
    W1, b1 = maps[0]
    # Layer 1 is affine in x: its interval bounds are exact.
    l = xc @ W1.T + b1 - xr @ W1.abs().T
    u = xc @ W1.T + b1 + xr @ W1.abs().T
    for k in range(1, len(maps)):
        lines.append(_relu_lines(l, u, lower_slope))
        Wk, bk = maps[k]
        A_lo, c_lo, A_hi, c_hi = _backward(k, maps, lines, B)
        # IBP from the previous layer's bounds; intersecting two sound enclosures is sound.
        a_lo, a_hi = l.clamp(min=0), u.clamp(min=0)
        ac, ar = 0.5 * (a_lo + a_hi), 0.5 * (a_hi - a_lo)
        l = torch.maximum(conc(A_lo, c_lo, -1.0), ac @ Wk.T + bk - ar @ Wk.abs().T)
        u = torch.minimum(conc(A_hi, c_hi, 1.0), ac @ Wk.T + bk + ar @ Wk.abs().T)
        if k == len(maps) - 1:
            return A_lo, c_lo, A_hi, c_hi, l, u
    # single affine map: exact
    A = W1.expand(B, -1, -1).clone()
    c = b1.expand(B, -1).clone()
    return A, c, A.clone(), c.clone(), l, u


def relax_network(
    net: nn.Module,
    lower: np.ndarray | torch.Tensor,
    upper: np.ndarray | torch.Tensor,
    lower_slope: str = "adaptive",
    device: str | torch.device = "cpu",
) -> LinearRelaxation:
    """CROWN linear bounds of ``net`` (an nn.Sequential of Linear/ReLU) over the boxes [lower[i], upper[i]].

    ``lower_slope`` picks the lower line of unstable ReLUs: "adaptive" (slope 1 if u >= -l else 0, CROWN's
    default) or "parallel" (the upper line's slope). Both are sound. ``device``: the torch device of the
    backward pass (module docstring); the result is numpy float64 on the CPU either way.
    """
    if lower_slope not in RELU_LOWER_SLOPES:
        raise ConfigError(f"lower_slope must be one of {RELU_LOWER_SLOPES}, got {lower_slope!r}")
    maps = affine_chain(net)
    d_in = int(maps[0][0].shape[1])
    lo_np, hi_np = check_boxes(lower, upper, d_in, "relax_network")
    N = lo_np.shape[0]
    d_out = int(maps[-1][0].shape[0])
    widest = max(int(W.shape[0]) for W, _ in maps) * max(max(int(W.shape[1]) for W, _ in maps), d_in)
    chunk = max(1, _CHUNK_ELEMENTS // max(widest, 1))
    parts: list[tuple[np.ndarray, ...]] = []
    dev = torch_device(device)
    # the maps on the device (on the CPU: the same tensors; .to and .cpu return their argument there)
    maps_dev = [(W.to(dev), b.to(dev)) for W, b in maps]
    # One intra-op thread on the CPU: the products per chunk are small, and torch's OpenMP threads spin
    # between them; on the 2-core development machine under load, 2 threads took 8.3 s per Dubins action
    # against 0.86 s.
    with cpu_threads(dev), torch.no_grad():
        for s in range(0, N, chunk):
            lo = torch.from_numpy(lo_np[s : s + chunk]).to(dev)
            hi = torch.from_numpy(hi_np[s : s + chunk]).to(dev)
            parts.append(tuple(t.cpu().numpy() for t in _crown_chunk(maps_dev, lo, hi, lower_slope)))
        mag = _magnitude(maps, lo_np, hi_np)
    if N == 0:
        empty3 = np.zeros((0, d_out, d_in))
        empty2 = np.zeros((0, d_out))
        e2 = empty2.copy
        return LinearRelaxation(lo_np, hi_np, empty3, empty2, empty3.copy(), e2(), e2(), e2())
    A_lo, b_lo, A_hi, b_hi, o_lo, o_hi = (np.concatenate([p[i] for p in parts]) for i in range(6))
    return _widened(lo_np, hi_np, A_lo, b_lo, A_hi, b_hi, o_lo, o_hi, mag)


def _magnitude(maps: list[tuple[torch.Tensor, torch.Tensor]], lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """mag_K (N, d_out): |W_K| (... (|W_1| max(|lo|, |hi|) + |b_1|) ...) + |b_K|, a bound on every |partial
    sum| met when evaluating g on the box; float rounding errors scale with it."""
    mag = torch.from_numpy(np.maximum(np.abs(lo), np.abs(hi)))
    for W, b in maps:
        mag = mag @ W.abs().T + b.abs()
    return mag.numpy()


def _widened(
    lo: np.ndarray,
    hi: np.ndarray,
    A_lo: np.ndarray,
    b_lo: np.ndarray,
    A_hi: np.ndarray,
    b_hi: np.ndarray,
    o_lo: np.ndarray,
    o_hi: np.ndarray,
    mag: np.ndarray,
) -> LinearRelaxation:
    margin = _MARGIN_REL * (1.0 + mag)
    b_lo = b_lo - margin
    b_hi = b_hi + margin
    c_lo, c_hi = concretize(A_lo, b_lo, A_hi, b_hi, lo, hi)
    out_lo = np.maximum(c_lo, o_lo - margin) - margin
    out_hi = np.minimum(c_hi, o_hi + margin) + margin
    return LinearRelaxation(lo, hi, A_lo, b_lo, A_hi, b_hi, out_lo, out_hi)


def relax_network_autolirpa(
    net: nn.Module, lower: np.ndarray | torch.Tensor, upper: np.ndarray | torch.Tensor
) -> LinearRelaxation:
    """The same bounds computed by auto_LiRPA's CROWN, if auto_LiRPA imports; else ToolError.

    Only an adapter for cross-checking: the project's own :func:`relax_network` is the default.
    """
    try:
        from auto_LiRPA import BoundedModule, BoundedTensor  # type: ignore[import-not-found]
        from auto_LiRPA.perturbations import PerturbationLpNorm  # type: ignore[import-not-found]
    except Exception as exc:  # any import failure means the tool is unusable here
        raise ToolError(
            f"auto_LiRPA is unavailable ({type(exc).__name__}: {exc}); use relax_network (the built-in CROWN)"
        ) from exc
    maps = affine_chain(net)
    d_in = int(maps[0][0].shape[1])
    lo_np, hi_np = check_boxes(lower, upper, d_in, "relax_network_autolirpa")
    import copy

    net64 = copy.deepcopy(net).double().eval()
    lo_t, hi_t = torch.from_numpy(lo_np), torch.from_numpy(hi_np)
    try:
        model = BoundedModule(net64, torch.zeros(1, d_in, dtype=torch.float64))
        x = BoundedTensor(0.5 * (lo_t + hi_t), PerturbationLpNorm(norm=float("inf"), x_L=lo_t, x_U=hi_t))
        out_name, in_name = model.output_name[0], model.input_name[0]
        _, _, A_dict = model.compute_bounds(
            x=(x,), method="CROWN", return_A=True, needed_A_dict={out_name: [in_name]}
        )
        entry = A_dict[out_name][in_name]
        A_lo = entry["lA"].detach().double().numpy()
        A_hi = entry["uA"].detach().double().numpy()
        b_lo = entry["lbias"].detach().double().numpy()
        b_hi = entry["ubias"].detach().double().numpy()
    except Exception as exc:
        raise ToolError(f"auto_LiRPA failed to bound the network ({type(exc).__name__}: {exc})") from exc
    c_lo, c_hi = concretize(A_lo, b_lo, A_hi, b_hi, lo_np, hi_np)
    return _widened(lo_np, hi_np, A_lo, b_lo, A_hi, b_hi, c_lo, c_hi, _magnitude(maps, lo_np, hi_np))


# Boxes per call of relax_network in relax_network_split: sub-boxes, and whole boxes for the lines. Small
# batches keep CROWN's (B, 64, 64) intermediates in cache and below glibc's mmap threshold: on sys5d
# (1,500 cells, 1×1×2×2×2, one action, 2 cores) 2.0–2.2 s with 64 sub-boxes per call, 2.5 s with 256,
# 5.3 s with 65,536 (user 2.1 s, sys 3.0 s: fresh pages for every 134 MB intermediate of a 4,096-box chunk).
_SPLIT_CHUNK_SUBBOXES = 64
_SPLIT_CHUNK_BOXES = 256
# On a GPU every call launches some hundred kernels: batches as large as relax_network's own chunks.
_SPLIT_DEVICE_BATCH = 4096


def check_split_pieces(pieces: Sequence[int] | np.ndarray, d_in: int, where: str) -> np.ndarray:
    """``pieces`` as a (d_in,) int64 array of positive counts, or ConfigError naming ``where``."""
    # the elements as given (np.asarray would turn [True, 1] into integers)
    values = (list(pieces) if isinstance(pieces, list | tuple) else list(pieces.reshape(-1))
              if isinstance(pieces, np.ndarray) and pieces.ndim == 1 else None)
    if values is None or len(values) != d_in:
        raise ConfigError(
            f"{where}: give one number of sub-boxes per input dimension ({d_in} entries), got {pieces!r}"
        )
    if not all(isinstance(v, int | np.integer) and not isinstance(v, bool | np.bool_) for v in values):
        raise ConfigError(f"{where}: the numbers of sub-boxes must be integers, got {pieces!r}")
    arr = np.asarray(values, dtype=np.int64)
    if np.any(arr < 1):
        raise ConfigError(f"{where}: the numbers of sub-boxes must be ≥ 1, got {arr.tolist()}")
    return arr


def split_boxes(lower: np.ndarray, upper: np.ndarray, pieces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The grid of prod(pieces) sub-boxes of each box: arrays (N, P, d), sub-box p of box i in [lo[i, p], hi[i, p]].

    Along dimension d the cut points are t_j = lower + (upper − lower)·(j / k_d), j = 0..k_d, with t_0 = lower
    and t_k = upper set exactly and every t_j clipped to upper; sub-box j spans [t_j, t_{j+1}]. Neighbouring
    sub-boxes share the very same float t_{j+1} (one expression), and the t_j are non-decreasing (float
    multiplication and addition are monotone), so the sub-boxes cover the box with no gap, whatever the
    rounding."""
    N, d = lower.shape
    grids = np.meshgrid(*[np.arange(int(k)) for k in pieces], indexing="ij")
    idx = np.stack([g.reshape(-1) for g in grids], axis=1)  # (P, d) sub-box index per dimension
    k = pieces.astype(np.float64)
    width = (upper - lower)[:, None, :]

    def cut(j: np.ndarray) -> np.ndarray:  # t_j for every box: (N, P, d)
        t = np.minimum(lower[:, None, :] + width * (j / k)[None], upper[:, None, :])
        t = np.where((j == 0)[None], lower[:, None, :], t)
        return np.where((j == pieces)[None], upper[:, None, :], t)

    return cut(idx), cut(idx + 1)


def relax_network_split(
    net: nn.Module,
    lower: np.ndarray | torch.Tensor,
    upper: np.ndarray | torch.Tensor,
    pieces: Sequence[int] | np.ndarray,
    lower_slope: str = "adaptive",
    device: str | torch.device = "cpu",
) -> LinearRelaxation:
    """:func:`relax_network` over each box, with an output box tightened by relaxing sub-boxes.

    Each box is cut into pieces[d] equal parts along input dimension d (P = prod(pieces) sub-boxes,
    :func:`split_boxes`). The result's linear bounds are the whole box's CROWN lines (valid on the box, so
    refinement can restrict them to children with :meth:`LinearRelaxation.on_boxes`); its output box is

        out_lo = max(out_lo(box), min_p out_lo(sub-box p)),   out_hi = min(out_hi(box), max_p out_hi(sub-box p)).

    Sound: every x in the box lies in some sub-box p (the sub-boxes cover it), where
    out_lo(p) <= g(x) <= out_hi(p); so the hull over p holds on the box, and so does its intersection with
    the box's own output box. Tighter: a sub-box has fewer unstable ReLUs and narrower ones, and CROWN's
    slack grows with the box's width (sys5d, cells ≈ 1.15 data standard deviations wide in x3..x5: median
    output width in x1 1.12 for the cell, 0.51 with 2×2×2 sub-boxes in x3..x5, sampled range 0.16).
    Cost: P CROWN passes per box. ``pieces`` all 1 returns :func:`relax_network`'s result unchanged.
    ``device``: as for :func:`relax_network` (off the CPU in larger batches).
    """
    maps = affine_chain(net)
    d_in = int(maps[0][0].shape[1])
    lo_np, hi_np = check_boxes(lower, upper, d_in, "relax_network_split")
    k = check_split_pieces(pieces, d_in, "relax_network_split")
    P = int(np.prod(k))
    N = lo_np.shape[0]
    if P == 1 or N == 0:
        return relax_network(net, lo_np, hi_np, lower_slope, device)
    on_cpu = torch_device(device).type == "cpu"
    n_boxes = _SPLIT_CHUNK_BOXES if on_cpu else _SPLIT_DEVICE_BATCH
    n_sub = _SPLIT_CHUNK_SUBBOXES if on_cpu else _SPLIT_DEVICE_BATCH
    whole = LinearRelaxation.concat([relax_network(net, lo_np[s : s + n_boxes], hi_np[s : s + n_boxes],
                                                   lower_slope, device)
                                     for s in range(0, N, n_boxes)])
    hull_lo = np.empty_like(whole.out_lo)
    hull_hi = np.empty_like(whole.out_hi)
    per_call = max(1, n_sub // P)  # boxes per call: their sub-boxes are one batch
    for s in range(0, N, per_call):
        e = min(N, s + per_call)
        sub_lo, sub_hi = split_boxes(lo_np[s:e], hi_np[s:e], k)
        r = relax_network(net, sub_lo.reshape(-1, d_in), sub_hi.reshape(-1, d_in), lower_slope, device)
        hull_lo[s:e] = r.out_lo.reshape(e - s, P, -1).min(axis=1)
        hull_hi[s:e] = r.out_hi.reshape(e - s, P, -1).max(axis=1)
    out_lo = np.maximum(whole.out_lo, hull_lo)
    out_hi = np.minimum(whole.out_hi, hull_hi)
    return dataclasses.replace(whole, out_lo=out_lo, out_hi=out_hi)
