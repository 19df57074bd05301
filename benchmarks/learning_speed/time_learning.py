"""The learning stage of a task file alone, timed per phase from its progress messages.

    PYTHONPATH=. .venv/bin/python benchmarks/learning_speed/time_learning.py specs/dubins_phi1.toml
"""

import sys
import time
from pathlib import Path

import numpy as np

from dkl2prism.config import load_task
from dkl2prism.learning.stage import learn, load_data

task = load_task(Path(sys.argv[1]))
t0 = time.perf_counter()
data = load_data(task)
print(f"simulate {time.perf_counter() - t0:.2f} s", flush=True)
last = [time.perf_counter()]


def prog(msg: str, *_: object) -> None:
    now = time.perf_counter()
    print(f"  +{now - last[0]:6.2f} s  {msg}", flush=True)
    last[0] = now


t1 = time.perf_counter()
m = learn(task, data, progress=prog)
mse = np.array2string(m.network_mse.mean(axis=0), precision=5)
print(f"learn {time.perf_counter() - t1:.2f} s (train_s {m.train_s:.2f}); network mse {mse}; "
      f"held-out coverage min {m.calibration.holdout_coverage.min():.4f}", flush=True)
