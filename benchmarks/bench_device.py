"""The bounding stages on each backend: numpy (the CPU default), torch on the CPU, torch on cuda if visible.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_device.py [--dubins-cells 2000] [--repeat 2]

Cases: (1) the 2D demo's posterior stage (specs/sys2d_phi2_pretrained.toml: the shipped S-DKL model, 1,024
cells, 4 actions; CROWN relaxations computed once, on the CPU); (2) the Dubins GP stress case of
benchmarks/bench_bounds.py (one action, 3 dimensions, m = 400, the first --dubins-cells cells); (3) with a
GPU only, CROWN on that Dubins grid with bench_bounds' random 3-128-128-3 network. Prints the best of
--repeat wall times per backend and the largest difference to the numpy bounds.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_bounds import dim_posterior, random_network  # noqa: E402

from dkl2prism.bounds.crown import relax_network  # noqa: E402
from dkl2prism.bounds.stage import posterior_on_boxes, relax_boxes  # noqa: E402
from dkl2prism.config import load_task  # noqa: E402
from dkl2prism.learning import load_model  # noqa: E402
from dkl2prism.learning.posterior import ActionPosterior  # noqa: E402
from dkl2prism.learning.stage import pretrained_dir  # noqa: E402
from dkl2prism.partition.partition import grid_partition  # noqa: E402

FIELDS = ("mean_lo", "mean_hi", "var_lo", "var_hi")


def best_of(repeat: int, f: Callable[[], Any]) -> tuple[float, Any]:
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = f()
        best = min(best, time.perf_counter() - t0)
    return best, out


def compare(name: str, repeat: int, run: Callable[[str], Any], devices: list[str]) -> None:
    t_np, ref = best_of(repeat, lambda: run("numpy"))
    print(f"{name}\n  numpy       {t_np:7.2f} s")
    for dev in devices:
        t, pb = best_of(repeat, lambda dev=dev: run(dev))  # type: ignore[misc]
        diff = max(float(np.max(np.abs(getattr(pb, f) - getattr(ref, f)))) for f in FIELDS)
        print(f"  torch {dev:5s} {t:7.2f} s  ({t / t_np:.2f}x numpy; largest difference {diff:.2e})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dubins-cells", type=int, default=2000)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    print(f"torch {torch.__version__}; devices: {devices}; cuda available: {torch.cuda.is_available()}")

    task = load_task(ROOT / "specs" / "sys2d_phi2_pretrained.toml")
    model = load_model(pretrained_dir(task))
    part = grid_partition(task.system.state_space, task.grid_step, task.regions)
    rel = relax_boxes(model, part.lower, part.upper, task.abstraction.relax_pieces(part.dim))

    def run_2d(dev: str) -> Any:  # "numpy": the CPU default (posterior_on_boxes' device "cpu")
        if dev == "cpu":
            return _torch_cpu(model, part.lower, part.upper, rel)
        return posterior_on_boxes(model, part.lower, part.upper, rel, device="cpu" if dev == "numpy" else dev)

    compare(f"2D demo posterior stage ({part.n_cells} cells x {len(model.actions)} actions, S-DKL)", args.repeat,
            run_2d, devices)

    dub = load_task(ROOT / "specs" / "dubins_phi1.toml")
    dpart = grid_partition(dub.system.state_space, dub.grid_step, dub.regions)
    lo, hi = dpart.lower[: args.dubins_cells], dpart.upper[: args.dubins_cells]
    X = dub.system.state_space
    rng = np.random.default_rng(0)
    x_train = rng.uniform(X.lower, X.upper, (400, 3))
    y_train = dub.system.mean_step(x_train, 0)
    gp = type("Model", (), {"actions": (ActionPosterior(None, tuple(
        dim_posterior(x_train, y_train[:, j], "state", j, 1.0) for j in range(3))),)})()

    def run_gp(dev: str) -> Any:
        if dev == "cpu":
            return _torch_cpu(gp, lo, hi, None)
        return posterior_on_boxes(gp, lo, hi, None, device="cpu" if dev == "numpy" else dev)

    compare(f"Dubins GP posterior bounds ({lo.shape[0]} cells x 1 action x 3 dims, m = 400)", args.repeat,
            run_gp, devices)

    if torch.cuda.is_available():
        net = random_network(100, X.lower, X.upper)
        t_c, r_c = best_of(args.repeat, lambda: relax_network(net, dpart.lower, dpart.upper))
        t_g, r_g = best_of(args.repeat, lambda: relax_network(net, dpart.lower, dpart.upper, device="cuda"))
        diff = float(np.max(np.abs(r_g.out_hi - r_c.out_hi)))
        print(f"Dubins CROWN ({dpart.n_cells} cells, 3-128-128-3): cpu {t_c:.2f} s, cuda {t_g:.2f} s "
              f"(largest output-box difference {diff:.2e})")


def _torch_cpu(model: Any, lo: np.ndarray, hi: np.ndarray, rel: Any) -> Any:
    """posterior_on_boxes with the enclosures in torch on the CPU (the stage only does that for a GPU)."""
    from dkl2prism.bounds import BranchAndBound, PosteriorBounds, action_posterior_bounds

    bnb = BranchAndBound(torch_device="cpu")
    return PosteriorBounds.stack([action_posterior_bounds(a, lo, hi, None if rel is None else rel[i], bnb)
                                  for i, a in enumerate(model.actions)])


if __name__ == "__main__":
    main()
