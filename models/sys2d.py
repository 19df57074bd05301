"""Non-linear 2D benchmark (paper experiment 2), exactly as in docs/benchmarks.md."""

import numpy as np

from dkl2prism.systems import Box, System


def dynamics(x: np.ndarray, a: int) -> np.ndarray:
    x1, x2 = x[:, 0], x[:, 1]
    if a == 0:
        return np.stack([x1 + 0.5 + 0.2 * np.sin(x2), x2 + 0.4 * np.cos(x1)], axis=1)
    if a == 1:
        return np.stack([x1 - 0.5 + 0.2 * np.sin(x2), x2 + 0.4 * np.cos(x1)], axis=1)
    if a == 2:
        return np.stack([x1 + 0.4 * np.cos(x2), x2 + 0.5 + 0.2 * np.sin(x1)], axis=1)
    if a == 3:
        return np.stack([x1 + 0.4 * np.cos(x2), x2 - 0.5 + 0.2 * np.sin(x1)], axis=1)
    raise ValueError(f"sys2d has actions 0..3, got {a}")


def make_system() -> System:
    return System(
        name="sys2d",
        state_space=Box(np.array([-2.0, -2.0]), np.array([2.0, 2.0])),
        action_names=("a1", "a2", "a3", "a4"),
        noise_var=np.array([1e-4, 1e-4]),
        dynamics=dynamics,
        default_grid_step=(0.125, 0.125),
    )
