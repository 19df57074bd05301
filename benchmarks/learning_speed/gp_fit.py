"""The GP hyper-parameter fit on saved GP inputs (dump_gp_inputs.py), 150 Adam steps: gpytorch (the former
implementation, tests/learning/test_gp.py::_gpytorch_fit) and learning/gp.py, one after the other.

    PYTHONPATH=. .venv/bin/python benchmarks/learning_speed/gp_fit.py /tmp/gp.npz
"""

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # for tests.learning.test_gp

from dkl2prism.learning.gp import train_batch_gp  # noqa: E402
from dkl2prism.learning.threads import single_threaded  # noqa: E402
from tests.learning.test_gp import _gpytorch_fit  # noqa: E402

d = np.load(sys.argv[1])
t0 = time.perf_counter()
with single_threaded():
    ls, s2, sn = _gpytorch_fit(d["z"], d["t"], d["noise_init"], 150, 0.1)
t1 = time.perf_counter()
h = train_batch_gp(d["z"], d["t"], d["noise_init"], 150, 0.1)
t2 = time.perf_counter()
rel = max(np.max(np.abs(np.array([getattr(x, k) for x in h]) / v - 1))
          for k, v in (("lengthscale", ls), ("outputscale", s2), ("noise", sn)))
print(f"gpytorch {t1 - t0:.1f} s, closed form {t2 - t1:.1f} s, "
      f"max relative difference of the hyper-parameters {rel:.1e}")
