"""Diagnostic, unsound by construction: how much of Q^? is the network relaxation's?

    .venv/bin/python benchmarks/relaxation_gap.py RUN_DIR [--points 200]

Takes the run's task and trained model, replaces each cell's CROWN output box by the network's *sampled*
range over the cell (the 2^n corners, at most 32, plus uniform points; an inner approximation, so the
result is NOT a guarantee), and runs posterior bounds, abstraction and synthesis of the initial round on
it. The Q^? it prints is roughly the best any sound relaxation could reach with this model and grid; the
gap to the run's own Q^? is what the relaxation costs. Nothing is written. Used in BENCHMARKS.md (5D).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from dkl2prism.abstraction.stage import abstract
from dkl2prism.bounds.crown import LinearRelaxation
from dkl2prism.bounds.stage import posterior_on_boxes
from dkl2prism.config import load_task
from dkl2prism.learning import load_model
from dkl2prism.partition import grid_partition
from dkl2prism.report import Reporter
from dkl2prism.summary import classify
from dkl2prism.synthesis.stage import make_dfa, strategy_tables, synthesize_round


def sampled_boxes(net: torch.nn.Module, lo: np.ndarray, hi: np.ndarray, points: int, seed: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    gen = torch.Generator().manual_seed(seed)
    d = lo.shape[1]
    corners = torch.tensor(np.array(np.meshgrid(*[[0.0, 1.0]] * d)).reshape(d, -1).T[:32])
    out_lo, out_hi = [], []
    with torch.no_grad():
        for s in range(0, lo.shape[0], 2048):
            l, h = torch.from_numpy(lo[s : s + 2048]), torch.from_numpy(hi[s : s + 2048])
            u = torch.rand(l.shape[0], points, d, generator=gen, dtype=torch.float64)
            u[:, : corners.shape[0]] = corners
            y = net((l[:, None] + u * (h - l)[:, None]).reshape(-1, d)).reshape(l.shape[0], points, -1).numpy()
            out_lo.append(y.min(1))
            out_hi.append(y.max(1))
    return np.concatenate(out_lo), np.concatenate(out_hi)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--points", type=int, default=200)
    args = ap.parse_args()
    task = load_task(args.run_dir / "task.toml")
    model = load_model(args.run_dir / "model")
    P = grid_partition(task.system.state_space, task.grid_step, task.regions)
    t0 = time.perf_counter()
    rels = []
    for a, ap_ in enumerate(model.actions):
        if ap_.network is None:
            sys.exit("the model has no network (plain GP): there is no relaxation to compare")
        olo, ohi = sampled_boxes(ap_.network, P.lower, P.upper, args.points, a)
        zeros = np.zeros((P.n_cells, olo.shape[1], P.dim))
        rels.append(LinearRelaxation(P.lower, P.upper, zeros, olo, zeros, ohi, olo, ohi))
    print(f"sampled boxes in {time.perf_counter() - t0:.1f} s; median width (action 0) "
          f"{np.array2string(np.median(rels[0].out_hi - rels[0].out_lo, 0), precision=3)}")
    rep = Reporter(stream=sys.stderr)
    cb = posterior_on_boxes(model, P.lower, P.upper, tuple(rels), rep.progress("posterior_bounds"))
    imdp = abstract(task, P, cb, rep.progress("transitions"))
    dfa = make_dfa(task)
    tables = strategy_tables(task, P, dfa, synthesize_round(task, imdp, dfa, rep.progress("synthesis")))
    q = classify(task, tables)
    print(f"with sampled (unsound) network boxes: {imdp.n_transitions:,} transitions, Q^yes {100 * q['q_yes']:.2f} %, "
          f"Q^no {100 * q['q_no']:.2f} %, Q^? {100 * q['q_maybe']:.2f} % ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
