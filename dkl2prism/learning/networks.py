"""The per-action ReLU networks g_a: pretrained as predictors of the next state, then frozen.

All actions are trained at once as one *batched* MLP: layer l holds weights W_l of shape
(A, d_in, d_out) and biases b_l of shape (A, 1, d_out), and a forward pass is a chain of
``torch.baddbmm`` calls. The loss is the sum over actions of each action's mean squared error on its
own mini-batch, so the gradient with respect to action a's weights is exactly that of action a's own
loss; Adam's update is element-wise, so this is the same optimisation as A separate networks with A
separate optimisers (same batch size, epochs and learning rate), only without the per-network Python
overhead.

Training runs on standardised data, x_s = (x - m_x) / s_x and y_s = (y - m_y) / s_y (per action, per
dimension). Afterwards the standardisation is folded into the first and last layers,

    W_1' = W_1 diag(1/s_x),   b_1' = b_1 - W_1' m_x          (first layer sees raw x)
    W_L' = diag(s_y) W_L,     b_L' = s_y * b_L + m_y           (last layer emits raw x+)

so the stored ``nn.Sequential`` maps raw x to raw predicted x+ and the bounds stage relaxes exactly
the function used for prediction.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import nn

from dkl2prism.learning.threads import single_threaded


def _init_batched_layers(sizes: Sequence[int], n_nets: int, gen: torch.Generator
                         ) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """PyTorch's default Linear initialisation (uniform ±1/sqrt(d_in)), one set per network."""
    layers = []
    for d_in, d_out in zip(sizes[:-1], sizes[1:]):
        bound = 1.0 / np.sqrt(d_in)
        w = (torch.rand(n_nets, d_in, d_out, generator=gen, dtype=torch.float32) * 2 - 1) * bound
        b = (torch.rand(n_nets, 1, d_out, generator=gen, dtype=torch.float32) * 2 - 1) * bound
        layers.append((w.requires_grad_(True), b.requires_grad_(True)))
    return layers


def _batched_forward(layers: list[tuple[torch.Tensor, torch.Tensor]], x: torch.Tensor) -> torch.Tensor:
    """x (A, B, d_in) -> (A, B, d_out); ReLU between layers, none after the last."""
    h = x
    for i, (w, b) in enumerate(layers):
        h = torch.baddbmm(b, h, w)
        if i < len(layers) - 1:
            h = torch.relu(h)
    return h


def _epoch_batches(n_points: np.ndarray, batch_size: int, epochs: int, rng: np.random.Generator
                   ) -> tuple[np.ndarray, int]:
    """Mini-batch indices (steps, A, B) into each action's data.

    One epoch has ceil(max_a N_a / B) steps; each action walks through fresh random permutations of
    its own points (an action with fewer points starts a new permutation when it runs out), so every
    step draws a batch without repetition for every action.
    """
    n_max = int(n_points.max())
    b = int(min(batch_size, int(n_points.min())))
    steps_per_epoch = int(np.ceil(n_max / b))
    steps = steps_per_epoch * epochs
    need = steps * b
    idx = np.empty((len(n_points), need), dtype=np.int64)
    for a, n_a in enumerate(n_points):  # a loop over actions only
        reps = int(np.ceil(need / n_a))
        idx[a] = np.concatenate([rng.permutation(int(n_a)) for _ in range(reps)])[:need]
    return idx.reshape(len(n_points), steps, b).transpose(1, 0, 2), b


def train_networks(xs: Sequence[np.ndarray], ys: Sequence[np.ndarray], hidden: Sequence[int], epochs: int,
                   batch_size: int, lr: float, seed: int,
                   progress: Callable[[str], None] | None = None) -> tuple[list[nn.Sequential], np.ndarray]:
    """Train one MLP n -> hidden -> n per action on (xs[a], ys[a]); return frozen float64 networks
    mapping raw x to raw predicted x+, and each action's final training MSE per dimension (A, n)."""
    n_nets = len(xs)
    n = xs[0].shape[1]
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    # Standardisation per action and dimension (a constant dimension keeps scale 1).
    mx = np.stack([x.mean(axis=0) for x in xs])
    sx = np.stack([np.where(x.std(axis=0) > 1e-12, x.std(axis=0), 1.0) for x in xs])
    my = np.stack([y.mean(axis=0) for y in ys])
    sy = np.stack([np.where(y.std(axis=0) > 1e-12, y.std(axis=0), 1.0) for y in ys])
    n_points = np.array([len(x) for x in xs])
    n_max = int(n_points.max())
    # Pad to (A, N_max, n); the batch indices never reach the padding.
    xs_t = torch.zeros(n_nets, n_max, n)
    ys_t = torch.zeros(n_nets, n_max, n)
    for a in range(n_nets):
        xs_t[a, : n_points[a]] = torch.as_tensor((xs[a] - mx[a]) / sx[a], dtype=torch.float32)
        ys_t[a, : n_points[a]] = torch.as_tensor((ys[a] - my[a]) / sy[a], dtype=torch.float32)

    sizes = [n, *hidden, n]
    layers = _init_batched_layers(sizes, n_nets, gen)
    params = [p for wb in layers for p in wb]
    opt = torch.optim.Adam(params, lr=lr, fused=True)
    batches, b = _epoch_batches(n_points, batch_size, epochs, rng)
    batches_t = torch.as_tensor(batches)
    steps = batches_t.shape[0]
    report_every = max(1, steps // 5)
    with single_threaded():  # tiny batched matmuls: see threads.py
        _run_steps(layers, opt, xs_t, ys_t, batches_t, lr, n_nets, report_every, progress)

    nets = [_fold_into_sequential(layers, a, mx[a], sx[a], my[a], sy[a]) for a in range(n_nets)]
    mse = np.stack([
        np.mean((_forward_np(nets[a], xs[a]) - ys[a]) ** 2, axis=0) for a in range(n_nets)
    ])
    return nets, mse


def _run_steps(layers: list[tuple[torch.Tensor, torch.Tensor]], opt: torch.optim.Optimizer,
               xs_t: torch.Tensor, ys_t: torch.Tensor, batches_t: torch.Tensor, lr: float, n_nets: int,
               report_every: int, progress: Callable[[str], None] | None) -> None:
    arange_a = torch.arange(n_nets)[:, None]
    steps = batches_t.shape[0]
    for step in range(steps):
        idx = batches_t[step]  # (A, B)
        xb = xs_t[arange_a, idx]
        yb = ys_t[arange_a, idx]
        pred = _batched_forward(layers, xb)
        # Sum over actions of per-action MSE: independent gradients per action (module docstring).
        loss = ((pred - yb) ** 2).mean(dim=(1, 2)).sum()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        # Cosine decay of the step size from lr to lr/100: the late small steps settle the network
        # near the noise-level MSE instead of rattling around it.
        for group in opt.param_groups:
            group["lr"] = lr * (0.01 + 0.99 * 0.5 * (1.0 + np.cos(np.pi * step / steps)))
        opt.step()
        if progress is not None and (step + 1) % report_every == 0:
            progress(f"network pretraining: step {step + 1}/{steps}, mean loss {loss.item() / n_nets:.3g}")


def _fold_into_sequential(layers: list[tuple[torch.Tensor, torch.Tensor]], a: int, mx: np.ndarray,
                          sx: np.ndarray, my: np.ndarray, sy: np.ndarray) -> nn.Sequential:
    """Network a as a float64 nn.Sequential on raw x with the standardisation folded in."""
    mods: list[nn.Module] = []
    last = len(layers) - 1
    with torch.no_grad():
        for i, (w, b) in enumerate(layers):
            wt = w[a].detach().double().T.clone()  # (d_out, d_in): nn.Linear's layout
            bt = b[a, 0].detach().double().clone()
            if i == 0:
                # W x_s = W diag(1/s_x) (x - m_x)
                wt = wt / torch.as_tensor(sx)[None, :]
                bt = bt - wt @ torch.as_tensor(mx)
            if i == last:
                # y = s_y * y_s + m_y
                s = torch.as_tensor(sy)
                wt = s[:, None] * wt
                bt = s * bt + torch.as_tensor(my)
            lin = nn.Linear(wt.shape[1], wt.shape[0], dtype=torch.float64)
            lin.weight.copy_(wt)
            lin.bias.copy_(bt)
            lin.weight.requires_grad_(False)
            lin.bias.requires_grad_(False)
            mods.append(lin)
            if i < last:
                mods.append(nn.ReLU())
    net = nn.Sequential(*mods)
    net.eval()
    return net


def _forward_np(net: nn.Sequential, x: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return net(torch.as_tensor(np.asarray(x, dtype=np.float64))).numpy()


def layer_sizes(net: nn.Sequential) -> list[int]:
    """[d_0, d_1, ..., d_L] of a Linear/ReLU Sequential (checked)."""
    sizes: list[int] = []
    for m in net:
        if isinstance(m, nn.Linear):
            if not sizes:
                sizes.append(m.in_features)
            sizes.append(m.out_features)
        elif not isinstance(m, nn.ReLU):
            raise ValueError(f"network layers must be Linear or ReLU, found {type(m).__name__}")
    return sizes


def build_sequential(sizes: Sequence[int]) -> nn.Sequential:
    """An untrained float64 Linear/ReLU Sequential with the given layer sizes (for loading)."""
    mods: list[nn.Module] = []
    for i, (d_in, d_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        mods.append(nn.Linear(d_in, d_out, dtype=torch.float64))
        if i < len(sizes) - 2:
            mods.append(nn.ReLU())
    net = nn.Sequential(*mods)
    for p in net.parameters():
        p.requires_grad_(False)
    net.eval()
    return net
