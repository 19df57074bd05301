"""Save the GP inputs (z, t, noise_init) of a task's learning to an .npz, then stop (for gp_fit.py).

    PYTHONPATH=. .venv/bin/python benchmarks/learning_speed/dump_gp_inputs.py specs/dubins_phi1.toml /tmp/gp.npz
"""

import sys
from pathlib import Path

import numpy as np

from dkl2prism.config import load_task
from dkl2prism.learning import model, stage


def spy(z, t, noise_init, steps, lr):  # noqa: ANN001, ANN201 - stands in for train_batch_gp
    np.savez(sys.argv[2], z=z, t=t, noise_init=noise_init, steps=steps, lr=lr)
    raise SystemExit(0)


model.train_batch_gp = spy  # type: ignore[assignment]
stage.learn(load_task(Path(sys.argv[1])))
