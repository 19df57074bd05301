"""How tightly CROWN bounds the networks of each layout: shared or per-output, with or without a linear part.

    .venv/bin/python benchmarks/network_layouts.py [--spec specs/sys5d_phi1.toml] [--action 0]
        [--cells 400] [--splits 11111,11222] [--layouts shared:64,64,64,per_output:32,32]

For one action of the spec's system: trains the networks of every (layout, linear part) pair on the spec's
D_a (same data split, seed and epochs as a run), and reports per output dimension the held-out MSE, the
network's sampled range over random cells (300 uniform points each) and the median width of the CROWN
output box for each sub-box split (bounds/crown.py: relax_network_split), with its time. Every CROWN box
is checked against the sampled points. Used for the network-layout table in BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from dkl2prism.bounds.crown import relax_network_split
from dkl2prism.config import load_task
from dkl2prism.data import split_for_task
from dkl2prism.learning.networks import train_networks, train_networks_per_output
from dkl2prism.learning.stage import load_data
from dkl2prism.partition import grid_partition


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--spec", default="specs/sys5d_phi1.toml")
    ap.add_argument("--action", type=int, default=0)
    ap.add_argument("--cells", type=int, default=400)
    ap.add_argument("--splits", default="11111,11222", help="comma-separated digit strings, one digit per dim")
    ap.add_argument("--layouts", default="shared:64,64,64,per_output:32,32",
                    help="layout:hidden pairs, e.g. shared:64,64,64,per_output:32,32")
    args = ap.parse_args()
    task = load_task(args.spec)
    data = load_data(task)
    d_a, _d_pred, d_hold = split_for_task(data, task.data.n_per_action, task.data.n_pred, task.data.n_holdout,
                                          task.seed)
    x, y = d_a.for_action(args.action)
    xh, yh = d_hold.for_action(args.action)
    P = grid_partition(task.system.state_space, task.grid_step, task.regions)
    rng = np.random.default_rng(0)
    idx = np.sort(rng.choice(P.n_cells, min(args.cells, P.n_cells), replace=False))
    lo, hi = P.lower[idx], P.upper[idx]
    pts = lo[:, None, :] + (hi - lo)[:, None, :] * rng.uniform(size=(len(idx), 300, lo.shape[1]))
    splits = [[int(c) for c in s] for s in args.splits.split(",")]
    layouts = []
    for item in args.layouts.split(","):
        if ":" in item:
            name, h = item.split(":")
            layouts.append((name, [int(h)]))
        else:
            layouts[-1][1].append(int(item))
    print(f"{task.name}, action {task.system.action_names[args.action]}, {len(idx)} random cells; "
          f"median widths per output dimension")
    for name, hidden in layouts:
        for linear in (False, True):
            trainer = train_networks_per_output if name == "per_output" else train_networks
            t0 = time.perf_counter()
            nets, _ = trainer([x], [y], hidden, task.model.epochs, task.model.batch_size, task.model.lr, task.seed,
                              None, linear)
            net = nets[0]
            t_train = time.perf_counter() - t0
            with torch.no_grad():
                mse = np.mean((net(torch.from_numpy(xh)).numpy() - yh) ** 2, axis=0)
                g = net(torch.from_numpy(pts)).numpy()
            print(f"\n{name} {'-'.join(map(str, hidden))}, linear part {'on' if linear else 'off'}: "
                  f"trained in {t_train:.1f} s, held-out MSE {np.array2string(mse, precision=6)}")
            print(f"  sampled range        {np.array2string(np.median(g.max(1) - g.min(1), 0), precision=3)}")
            for k in splits:
                t0 = time.perf_counter()
                r = relax_network_split(net, lo, hi, k)
                dt = time.perf_counter() - t0
                if not (np.all(g >= r.out_lo[:, None]) and np.all(g <= r.out_hi[:, None])):
                    sys.exit("a sampled output lies outside its CROWN box: a bound is wrong")
                w = np.median(r.out_hi - r.out_lo, 0)
                print(f"  CROWN {''.join(map(str, k)):<14} {np.array2string(w, precision=3)}  ({dt:.2f} s)")


if __name__ == "__main__":
    main()
