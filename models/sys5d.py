"""Generic 5D system (paper's "2nd-order car"), exactly as in docs/benchmarks.md."""

import numpy as np

from dkl2prism.systems import Box, System


def dynamics(x: np.ndarray, a: int) -> np.ndarray:
    x1, x2, x3, x4, x5 = (x[:, i] for i in range(5))
    z = [0.3 * x3 + 0.4 * x4, 0.4 * x4 + 0.05 * x5, 0.5 * x5]
    if a == 0:
        head = [x1 + 0.35 + 0.1 * np.sin(x2), x2 + 0.15 * np.cos(x1) + 0.05 * x3]
    elif a == 1:
        head = [x1 - 0.35 + 0.1 * np.sin(x2), x2 + 0.15 * np.cos(x1) + 0.05 * x3]
    elif a == 2:
        head = [x1 + 0.15 * np.cos(x2), x2 + 0.35 + 0.1 * np.sin(x1) + 0.05 * x3]
    else:
        raise ValueError(f"sys5d has actions 0..2, got {a}")
    return np.stack(head + z, axis=1)


def make_system() -> System:
    return System(
        name="sys5d",
        state_space=Box(np.array([-2.0, -2.0, -0.3, -0.3, -0.3]), np.array([2.0, 2.0, 0.3, 0.3, 0.3])),
        action_names=("a1", "a2", "a3"),
        noise_var=np.array([0.0025, 0.0025, 1e-4, 1e-4, 1e-4]),
        dynamics=dynamics,
        default_grid_step=(0.125, 0.125, 0.2, 0.2, 0.2),
    )
