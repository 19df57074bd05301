"""Benchmark of the network relaxation and posterior bounds on the Dubins grid (25,600 cells, 7 actions).

    PYTHONPATH=. .venv/bin/python benchmarks/bench_bounds.py [--kinds s-dkl f-dkl gp] [--actions 7]
        [--cells N] [--samples 64]

A random-weight 3-128-128-3 network (last layer scaled so each output has unit spread over X) and, per
action and output dimension, a posterior on m = 400 training states with realistic hyper-parameters
(lengthscale 0.5 in the network's output space, 1.0 in state space; outputscale 1; noise 1e-3 of the
standardised targets). Prints the time and peak memory of the relaxation and of the posterior bounds for
all actions x 3 dimensions, and tightness: the mean bound width against the range seen at sampled points
of each cell, and that no sampled point falls outside its bounds.
"""

from __future__ import annotations

import argparse
import resource
import time
import tracemalloc
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dkl2prism.bounds import BranchAndBound, action_posterior_bounds
from dkl2prism.bounds.crown import relax_network
from dkl2prism.config import load_task
from dkl2prism.learning.posterior import ActionPosterior, DimPosterior, network_forward
from dkl2prism.partition.partition import grid_partition

ROOT = Path(__file__).resolve().parents[1]
KIND_INPUT = {"s-dkl": "net_j", "f-dkl": "net_all", "gp": "state"}


def random_network(seed: int, lower: np.ndarray, upper: np.ndarray) -> nn.Sequential:
    torch.manual_seed(seed)
    net = nn.Sequential(
        nn.Linear(3, 128), nn.ReLU(), nn.Linear(128, 128), nn.ReLU(), nn.Linear(128, 3)
    ).double()
    x = torch.as_tensor(np.random.default_rng(seed).uniform(lower, upper, (4000, 3)))
    with torch.no_grad():
        g = net(x)
        last = net[-1]
        assert isinstance(last, nn.Linear)
        scale = 1.0 / g.std(dim=0)
        last.weight.mul_(scale[:, None])
        last.bias.mul_(scale)
        last.bias.sub_((g.mean(dim=0)) * scale)
    return net


def dim_posterior(z: np.ndarray, y: np.ndarray, kind: str, j: int, lengthscale: float) -> DimPosterior:
    shift, scale = float(y.mean()), float(y.std())
    ys = (y - shift) / scale
    s2, noise = 1.0, 1e-3
    d2 = np.sum((z[:, None, :] - z[None, :, :]) ** 2, axis=2)
    K = s2 * np.exp(-d2 / (2.0 * lengthscale**2)) + noise * np.eye(z.shape[0])
    L = np.linalg.cholesky(K)
    alpha = np.linalg.solve(K, ys)
    return DimPosterior(kind, j, z, alpha, L, lengthscale, s2, noise, shift, scale, 1.2 * scale**2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kinds", nargs="+", default=["s-dkl", "f-dkl", "gp"], choices=list(KIND_INPUT))
    ap.add_argument("--actions", type=int, default=7)
    ap.add_argument("--cells", type=int, default=0, help="use only the first N cells (0: all)")
    ap.add_argument("--samples", type=int, default=64, help="sampled states per cell for the tightness check")
    ap.add_argument("--rounds", type=int, default=BranchAndBound().max_rounds)
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    task = load_task(ROOT / "specs" / "dubins_phi1.toml")
    part = grid_partition(task.system.state_space, task.grid_step, task.regions)
    lower, upper = part.lower, part.upper
    if args.cells:
        lower, upper = lower[: args.cells], upper[: args.cells]
    N, n = lower.shape
    X = task.system.state_space
    rng = np.random.default_rng(0)
    bnb = BranchAndBound(max_rounds=args.rounds)
    print(
        f"Dubins grid: {N} cells, {args.actions} actions, m = 400, branch-and-bound rounds = {bnb.max_rounds}"
    )

    for kind in args.kinds:
        kin = KIND_INPUT[kind]
        t_relax = t_post = c_relax = c_post = 0.0
        tracemalloc.start()
        widths: dict[str, list[np.ndarray]] = {"mean": [], "var": []}
        seen: dict[str, list[np.ndarray]] = {"mean": [], "var": []}
        outside = 0
        for a in range(args.actions):
            net = random_network(100 + a, X.lower, X.upper) if kin != "state" else None
            x_train = rng.uniform(X.lower, X.upper, (400, n))
            y_train = task.system.mean_step(x_train, a)
            g_train = network_forward(net, x_train) if net is not None else None
            dims = []
            for j in range(n):
                if kin == "state":
                    z, ls = x_train, 1.0
                elif kin == "net_all":
                    assert g_train is not None
                    z, ls = g_train, 0.5
                else:
                    assert g_train is not None
                    z, ls = g_train[:, j : j + 1], 0.5
                dims.append(dim_posterior(z, y_train[:, j], kin, j, ls))
            post = ActionPosterior(net, tuple(dims))
            relax = None
            if net is not None:
                t0, c0 = time.perf_counter(), time.process_time()
                relax = relax_network(net, lower, upper)
                t_relax += time.perf_counter() - t0
                c_relax += time.process_time() - c0
            t0, c0 = time.perf_counter(), time.process_time()
            pb = action_posterior_bounds(post, lower, upper, relaxation=relax, bnb=bnb)
            t_post += time.perf_counter() - t0
            c_post += time.process_time() - c0
            # tightness and soundness on sampled states
            S = args.samples
            xs = lower[:, None, :] + (upper - lower)[:, None, :] * rng.uniform(size=(N, S, n))
            xs[:, 0, :] = lower  # a corner
            xs[:, 1, :] = upper  # the opposite corner
            mu, var = post.predict(xs.reshape(-1, n))
            mu, var = mu.reshape(N, S, n), var.reshape(N, S, n)
            outside += int(np.sum(mu < pb.mean_lo[:, None]) + np.sum(mu > pb.mean_hi[:, None]))
            outside += int(np.sum(var < pb.var_lo[:, None]) + np.sum(var > pb.var_hi[:, None]))
            widths["mean"].append(pb.mean_hi - pb.mean_lo)
            widths["var"].append(pb.var_hi - pb.var_lo)
            seen["mean"].append(mu.max(axis=1) - mu.min(axis=1))
            seen["var"].append(var.max(axis=1) - var.min(axis=1))
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        print(f"\n[{kind}] kernel input {kin}")
        if kin != "state":
            print(
                f"  relaxation ({args.actions} actions x {N} cells): {t_relax:6.2f} s wall, {c_relax:6.2f} s CPU"
            )
        print(
            f"  posterior bounds ({args.actions} actions x {n} dims): {t_post:6.2f} s wall, {c_post:6.2f} s CPU"
        )
        print(
            f"  peak traced memory {peak / 2**30:.2f} GiB; process max RSS "
            f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.2f} GiB"
        )
        for q in ("mean", "var"):
            w = np.concatenate(widths[q])
            s = np.concatenate(seen[q])
            print(
                f"  {q:4s}: mean bound width {w.mean():.4g}, mean sampled range {s.mean():.4g}, "
                f"mean slack {np.mean(w - s):.4g}  (per dim widths {w.mean(axis=0).round(5)})"
            )
        print(
            f"  sampled values outside their bounds: {outside} of {4 * args.actions * N * args.samples * n}"
        )


if __name__ == "__main__":
    main()
