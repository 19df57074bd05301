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

Two layouts change what that Sequential contains, not what it is (still Linear/ReLU only, so prediction,
saving and CROWN are unchanged): ``linear_part`` (:func:`with_linear_part`: the least-squares linear map
plus an MLP of its residual, carried on pass-through neurons) and one network per output
(:func:`train_networks_per_output`, joined by :func:`block_diagonal`). Both exist because CROWN's slack
grows with the ReLUs that are unstable over a cell, and both cut that number (BENCHMARKS.md, 5D).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from dkl2prism.learning.threads import single_threaded
from dkl2prism.report import ProgressCallback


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
                   progress: ProgressCallback | None = None,
                   linear_part: bool = False, val_fraction: float = 0.0, patience: int = 10
                   ) -> tuple[list[nn.Sequential], np.ndarray]:
    """Train one MLP n -> hidden -> n_y per action on (xs[a], ys[a]) (n_y = ys[a].shape[1]); return frozen
    float64 networks mapping raw x to raw predicted targets, and each final training MSE per target (A, n_y).

    ``linear_part``: each network is y ≈ C x + d + N(x), with C, d the least-squares linear fit of the data
    and the MLP N trained on the residual y - (C x + d); see :func:`with_linear_part` for why and how.

    ``val_fraction`` > 0: early stopping. That share of each network's points (a seeded random split) is
    held out, the network trains on the rest, and after every epoch its validation MSE is measured; each
    network keeps the weights of its best validation epoch. Once no network has improved for ``patience``
    epochs, every network goes back to its best weights and the step size is annealed (cosine, from the
    current one to lr/100) over ``patience`` more epochs, still keeping each network's best validation
    weights; ``epochs`` is then only the limit. Why: with plenty of noisy data the networks reach their
    best held-out error long before the schedule ends (Dubins: best epochs 9-30 of 150) and the rest of
    the epochs mostly fit noise, while the final small steps are what keeps the maximum error low, hence the
    short annealing phase (BENCHMARKS.md, learning speed). The returned MSE is still on all points.
    ``val_fraction`` = 0: all points, the full schedule of ``epochs`` epochs (as before early stopping).
    """
    if linear_part:
        fits = [_linear_fit(x, y) for x, y in zip(xs, ys)]
        resid = [y - (x @ C.T + d) for (x, y), (C, d) in zip(zip(xs, ys), fits)]
        mlps, _ = train_networks(xs, resid, hidden, epochs, batch_size, lr, seed, progress,
                                 val_fraction=val_fraction, patience=patience)
        nets = [with_linear_part(m, C, d, x.min(axis=0), x.max(axis=0)) for m, (C, d), x in zip(mlps, fits, xs)]
        mse = np.stack([np.mean((_forward_np(net, x) - y) ** 2, axis=0) for net, x, y in zip(nets, xs, ys)])
        return nets, mse
    n_nets = len(xs)
    n = xs[0].shape[1]
    n_y = ys[0].shape[1]
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    # Standardisation per action and dimension (a constant dimension keeps scale 1).
    mx = np.stack([x.mean(axis=0) for x in xs])
    sx = np.stack([np.where(x.std(axis=0) > 1e-12, x.std(axis=0), 1.0) for x in xs])
    my = np.stack([y.mean(axis=0) for y in ys])
    sy = np.stack([np.where(y.std(axis=0) > 1e-12, y.std(axis=0), 1.0) for y in ys])
    train_idx, val_idx = _validation_split([len(x) for x in xs], val_fraction, seed)
    if val_fraction > 0 and not val_idx and progress is not None:
        progress(f"network pretraining: too few points to hold out {val_fraction:.0%} for early stopping; "
                 f"training on all points for {epochs} epochs")
    xs_t, ys_t, n_points = _padded(xs, ys, mx, sx, my, sy, train_idx)

    sizes = [n, *hidden, n_y]
    layers = _init_batched_layers(sizes, n_nets, gen)
    params = [p for wb in layers for p in wb]
    opt = torch.optim.Adam(params, lr=lr, fused=True)
    batches, b = _epoch_batches(n_points, batch_size, epochs, rng)
    batches_t = torch.as_tensor(batches)
    val_t = None
    if val_idx:
        xv, yv, n_val = _padded(xs, ys, mx, sx, my, sy, val_idx)
        # mask (A, N_val_max, 1) of the real points, and 1 / (points * outputs) per network for the mean
        mask = (torch.arange(xv.shape[1])[None, :] < torch.as_tensor(n_val)[:, None]).unsqueeze(-1)
        val_t = (xv, yv, mask.to(torch.float32), torch.as_tensor(1.0 / (n_val * n_y), dtype=torch.float32))
    with single_threaded():  # tiny batched matmuls: see threads.py
        _run_steps(layers, opt, xs_t, ys_t, batches_t, lr, n_nets, epochs, progress, val_t, patience)

    nets = [_fold_into_sequential(layers, a, mx[a], sx[a], my[a], sy[a]) for a in range(n_nets)]
    mse = np.stack([
        np.mean((_forward_np(nets[a], xs[a]) - ys[a]) ** 2, axis=0) for a in range(n_nets)
    ])
    return nets, mse


def _validation_split(n_points: Sequence[int], val_fraction: float, seed: int
                      ) -> tuple[list[np.ndarray] | None, list[np.ndarray]]:
    """(training indices, validation indices) per network: floor(val_fraction N_a) random points held out.
    ``(None, [])`` (all points train, no validation) when val_fraction is 0 or some network would have no
    validation point. Its own generator (seed, 1), so the mini-batch draws do not depend on the split."""
    n_val = [int(np.floor(val_fraction * n_a)) for n_a in n_points]
    if val_fraction <= 0 or min(n_val) < 1 or any(n_a - v < 1 for n_a, v in zip(n_points, n_val)):
        return None, []
    rng = np.random.default_rng([seed, 1])
    perms = [rng.permutation(n_a) for n_a in n_points]
    return [p[v:] for p, v in zip(perms, n_val)], [p[:v] for p, v in zip(perms, n_val)]


def _padded(xs: Sequence[np.ndarray], ys: Sequence[np.ndarray], mx: np.ndarray, sx: np.ndarray, my: np.ndarray,
            sy: np.ndarray, idx: Sequence[np.ndarray] | None) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """Standardised points idx[a] of every network, zero-padded to (A, N_max, ·) float32, and the counts."""
    parts = list(zip(xs, ys)) if idx is None else [(x[i], y[i]) for x, y, i in zip(xs, ys, idx)]
    n_points = np.array([len(x) for x, _ in parts])
    n_max = int(n_points.max())
    xs_t = torch.zeros(len(parts), n_max, xs[0].shape[1])
    ys_t = torch.zeros(len(parts), n_max, ys[0].shape[1])
    for a, (x, y) in enumerate(parts):  # the batch indices never reach the padding
        xs_t[a, : n_points[a]] = torch.as_tensor((x - mx[a]) / sx[a], dtype=torch.float32)
        ys_t[a, : n_points[a]] = torch.as_tensor((y - my[a]) / sy[a], dtype=torch.float32)
    return xs_t, ys_t, n_points


def _run_steps(layers: list[tuple[torch.Tensor, torch.Tensor]], opt: torch.optim.Optimizer,
               xs_t: torch.Tensor, ys_t: torch.Tensor, batches_t: torch.Tensor, lr: float, n_nets: int,
               epochs: int, progress: ProgressCallback | None,
               val: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None, patience: int) -> None:
    """The Adam steps, epoch by epoch; with ``val`` (inputs, targets, mask, 1/count) early stopping and
    annealing as in :func:`train_networks`, leaving each network's best-validation weights in ``layers``."""
    arange_a = torch.arange(n_nets)[:, None]
    steps = batches_t.shape[0]
    per_epoch = steps // epochs
    report_every = max(1, epochs // 5)
    best_loss = torch.full((n_nets,), float("inf"))
    best = [(w.detach().clone(), b.detach().clone()) for w, b in layers]
    since_best = torch.zeros(n_nets, dtype=torch.int64)
    best_epoch = torch.zeros(n_nets, dtype=torch.int64)
    anneal_from = None  # (first epoch, step size then) of the final annealing phase, once it has begun
    end = epochs
    epoch = 0
    while epoch < end:
        for step in range(epoch * per_epoch, (epoch + 1) * per_epoch):
            idx = batches_t[step]  # (A, B)
            xb = xs_t[arange_a, idx]
            yb = ys_t[arange_a, idx]
            pred = _batched_forward(layers, xb)
            # Sum over actions of per-action MSE: independent gradients per action (module docstring).
            loss = ((pred - yb) ** 2).mean(dim=(1, 2)).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            # Cosine decay of the step size from lr to lr/100: the late small steps settle the network
            # near the noise-level MSE instead of rattling around it. After early stopping the same
            # decay is compressed into the annealing phase: from the step size reached to lr/100.
            if anneal_from is None:
                rate = lr * (0.01 + 0.99 * 0.5 * (1.0 + np.cos(np.pi * step / steps)))
            else:
                e0, lr0 = anneal_from
                frac = (step - e0 * per_epoch) / (patience * per_epoch)
                rate = 0.01 * lr + (lr0 - 0.01 * lr) * 0.5 * (1.0 + np.cos(np.pi * frac))
            for group in opt.param_groups:
                group["lr"] = rate
            opt.step()
        stop = False
        if val is not None:
            xv, yv, mask, inv_count = val
            with torch.no_grad():
                v = (((_batched_forward(layers, xv) - yv) ** 2) * mask).sum(dim=(1, 2)) * inv_count
                better = v < best_loss
                best_loss = torch.where(better, v, best_loss)
                since_best = torch.where(better, 0, since_best + 1)
                best_epoch = torch.where(better, epoch + 1, best_epoch)
                for (w, b), (bw, bb) in zip(layers, best):
                    bw[better] = w[better]
                    bb[better] = b[better]
            stop = anneal_from is None and bool(torch.all(since_best >= patience))
        if progress is not None and ((epoch + 1) % report_every == 0 or stop or epoch + 1 == end):
            msg = f"network pretraining: epoch {epoch + 1}/{epochs}, mean loss {loss.item() / n_nets:.3g}"
            if val is not None:
                msg += f", validation {best_loss.mean().item():.3g} (best)"
            progress(msg, epoch + 1, epochs)
        epoch += 1
        if stop and epoch + patience < epochs:
            # No network improves at this step size: anneal. Back to each network's best weights, then
            # `patience` more epochs with the step size decaying (cosine) from the current one to lr/100,
            # which is what the full schedule's last epochs do (they smooth the fit where the data are
            # sparse: the maximum error, not the mean, is what stopping without them costs).
            with torch.no_grad():
                for (w, b), (bw, bb) in zip(layers, best):
                    w.copy_(bw)
                    b.copy_(bb)
            anneal_from = (epoch, float(opt.param_groups[0]["lr"]))
            end = epoch + patience
            if progress is not None:
                progress(f"network pretraining: no network improved its validation loss for {patience} epochs "
                         f"after epoch {epoch}/{epochs} (best epochs {int(best_epoch.min())}-"
                         f"{int(best_epoch.max())}); annealing the step size over {patience} more", epoch, epochs)
    if val is not None:
        with torch.no_grad():
            for (w, b), (bw, bb) in zip(layers, best):
                w.copy_(bw)
                b.copy_(bb)


def _frozen_sequential(affine: Sequence[tuple[torch.Tensor, torch.Tensor]]) -> nn.Sequential:
    """Affine maps (W_k (d_out, d_in), b_k) as a frozen float64 Linear/ReLU/.../Linear ``nn.Sequential``."""
    mods: list[nn.Module] = []
    with torch.no_grad():
        for i, (w, b) in enumerate(affine):
            lin = nn.Linear(w.shape[1], w.shape[0], dtype=torch.float64)
            lin.weight.copy_(w)
            lin.bias.copy_(b)
            lin.weight.requires_grad_(False)
            lin.bias.requires_grad_(False)
            mods.append(lin)
            if i < len(affine) - 1:
                mods.append(nn.ReLU())
    net = nn.Sequential(*mods)
    net.eval()
    return net


def _fold_into_sequential(layers: list[tuple[torch.Tensor, torch.Tensor]], a: int, mx: np.ndarray,
                          sx: np.ndarray, my: np.ndarray, sy: np.ndarray) -> nn.Sequential:
    """Network a as a float64 nn.Sequential on raw x with the standardisation folded in."""
    affine: list[tuple[torch.Tensor, torch.Tensor]] = []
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
            affine.append((wt, bt))
    return _frozen_sequential(affine)


def _linear_fit(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares C (n_y, n), d (n_y) minimising |y - (x C^T + d)|^2 (float64)."""
    X1 = np.hstack([np.asarray(x, dtype=np.float64), np.ones((len(x), 1))])
    coef, *_ = np.linalg.lstsq(X1, np.asarray(y, dtype=np.float64), rcond=None)
    return coef[:-1].T.copy(), coef[-1].copy()


def with_linear_part(mlp: nn.Sequential, C: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray
                     ) -> nn.Sequential:
    """The network x -> C x + d + mlp(x), written as a plain Linear/ReLU ``nn.Sequential``.

    Why: most of a next-state map is often linear (x1+ ≈ x1 + 0.35 on sys5d). A plain MLP must carry that
    linear part through its ReLUs, so its weights are large and, over a cell, many ReLUs are unstable;
    CROWN pays slack for each. With the linear part outside the MLP, the MLP only models the small
    residual, its weights are small, and CROWN's slack shrinks with them (sys5d, one box per cell: median
    width of x1 0.15 against a sampled range 0.13, and 0.29 without the linear part; BENCHMARKS.md).

    How, keeping one Sequential (so prediction, saving, the block-diagonal join and CROWN need nothing
    new): each output j gets one pass-through neuron per layer carrying p_j = C_j x + d_j + K_j. The
    first layer computes it, each hidden layer copies it with weight 1, and the last layer adds it with
    weight 1 and bias -K_j. K_j = 1 - min over D of (C_j x + d_j), D = [lo - w, hi + w] with
    w = (hi - lo) + |lo| + |hi| + 1 (the data's box [lo, hi] widened on every side by more than its own
    width and its distance from 0), so p_j ≥ 1 > 0 on D: every ReLU it passes is
    the identity there, the network equals C x + d + mlp(x) on D, and CROWN, whose pre-activation bounds
    of p_j over any box inside D are ≥ 0, treats these neurons as active, i.e. exactly (their upper and
    lower lines are both a = z). Outside D the pass-through may clip; prediction and bounds still use
    this same network, so nothing becomes unsound, the model only extrapolates differently.
    """
    C = np.atleast_2d(np.asarray(C, dtype=np.float64))
    d = np.asarray(d, dtype=np.float64).reshape(-1)
    lins = [m for m in mlp if isinstance(m, nn.Linear)]
    n_y, n = C.shape
    if lins[0].in_features != n or lins[-1].out_features != n_y or d.shape != (n_y,):
        raise ValueError(f"with_linear_part: C is {C.shape}, d {d.shape}, but the MLP maps "
                         f"{lins[0].in_features} -> {lins[-1].out_features}")
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    w = (hi - lo) + np.abs(lo) + np.abs(hi) + 1.0  # generous even where the data are constant in a dim
    d_lo, d_hi = lo - w, hi + w
    K = 1.0 - (np.minimum(C * d_lo[None, :], C * d_hi[None, :]).sum(axis=1) + d)
    Ct, dt, Kt = (torch.as_tensor(v, dtype=torch.float64) for v in (C, d, K))
    eye = torch.eye(n_y, dtype=torch.float64)
    affine = []
    last = len(lins) - 1
    for i, lin in enumerate(lins):
        W, b = lin.weight.detach().double(), lin.bias.detach().double()
        if i == 0 and i == last:  # no hidden layer: the MLP is affine, so is the whole map
            affine.append((W + Ct, b + dt))
        elif i == 0:
            affine.append((torch.cat([W, Ct]), torch.cat([b, dt + Kt])))
        elif i == last:
            affine.append((torch.cat([W, eye], dim=1), b - Kt))
        else:
            affine.append((torch.block_diag(W, eye), torch.cat([b, torch.zeros(n_y, dtype=torch.float64)])))
    return _frozen_sequential(affine)


def train_networks_per_output(xs: Sequence[np.ndarray], ys: Sequence[np.ndarray], hidden: Sequence[int],
                              epochs: int, batch_size: int, lr: float, seed: int,
                              progress: ProgressCallback | None = None,
                              linear_part: bool = False, val_fraction: float = 0.0, patience: int = 10
                              ) -> tuple[list[nn.Sequential], np.ndarray]:
    """One MLP n -> hidden -> 1 per action *and output* j (all A·n trained at once, as in train_networks),
    each action's n networks then joined into one block-diagonal network n -> n·hidden -> n.

    Why: a shared network n -> hidden -> n mixes every input into every hidden neuron, so over a cell
    the ReLUs that the outputs x3..x5 need are unstable, and CROWN's box for output x1 pays for them even
    where x1+ does not depend on x3..x5. A network of its own for x1+ learns small weights on inputs it
    does not need. Measured on sys5d (400 cells, action a1, BENCHMARKS.md): median CROWN width of x1 on a
    whole cell 0.29 (per output, hidden 32-32) against 1.13 (shared 64-64-64), sampled range 0.13.

    The joined network computes what the n separate ones do (the off-block weights are exact zeros; only
    BLAS's order of summation differs, a rounding-level change), and CROWN on it gives each output the
    bound CROWN gives that output's own network: a backward pass from output j never leaves block j,
    since every product with a zero block is zero (bounds/crown.py). Everything downstream (prediction,
    GP features, bounds) uses the joined network itself, so the bounds are of the function that predicts,
    and nothing needs to know the networks were trained apart.
    """
    n_act = len(xs)
    n_y = ys[0].shape[1]
    nets, mse = train_networks([x for x in xs for _ in range(n_y)],
                               [y[:, [j]] for y in ys for j in range(n_y)],
                               hidden, epochs, batch_size, lr, seed, progress, linear_part, val_fraction, patience)
    joined = [block_diagonal(nets[a * n_y : (a + 1) * n_y]) for a in range(n_act)]
    return joined, mse.reshape(n_act, n_y)


def block_diagonal(nets: Sequence[nn.Sequential]) -> nn.Sequential:
    """Networks n -> h_1 -> ... -> h_L -> 1 (same sizes) as one network n -> k·h_1 -> ... -> k·h_L -> k whose
    output j is network j's: the first layer stacks the networks' rows, later layers are block-diagonal."""
    sizes = layer_sizes(nets[0])
    if any(layer_sizes(m) != sizes for m in nets) or sizes[-1] != 1:
        raise ValueError("block_diagonal: the networks must have equal layer sizes and one output each")
    lins = [[m for m in net if isinstance(m, nn.Linear)] for net in nets]
    affine = []
    for i in range(len(sizes) - 1):
        ws = [ls[i].weight.detach() for ls in lins]
        w = torch.cat(ws, dim=0) if i == 0 else torch.block_diag(*ws)
        affine.append((w, torch.cat([ls[i].bias.detach() for ls in lins])))
    return _frozen_sequential(affine)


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
