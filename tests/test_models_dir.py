"""The small trained model shipped in models/ loads, is calibrated, and predicts sensibly."""

from pathlib import Path

import numpy as np

from dkl2prism.config import load_task
from dkl2prism.learning import load_model

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_sys2d_model_loads_and_predicts():
    task = load_task(ROOT / "specs" / "sys2d_phi2_pretrained.toml")
    m = load_model(ROOT / "models" / "sys2d_s-dkl")
    assert m.kind == "s-dkl" and m.action_names == task.system.action_names
    assert m.calibrated_ok
    x = np.random.default_rng(0).uniform(-2, 2, (2000, 2))
    for a in range(4):
        mu, var = m.predict(x, a)
        err = np.abs(mu - task.system.mean_step(x, a))
        assert err.max() < 0.2 and np.all(var > 0)
        assert np.mean(err <= 2 * np.sqrt(var)) > 0.9  # calibrated against the true f
