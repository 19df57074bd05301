"""Dubins car (paper experiment 1), exactly as in docs/benchmarks.md."""

import numpy as np

from dkl2prism.systems import Box, System

TS, SPEED, OMEGA = 0.1, 10.0, 5.0
HEADINGS = (-0.3, -0.15, 0.0, 0.3, 0.15, 0.45, -0.45)


def dynamics(x: np.ndarray, a: int) -> np.ndarray:
    phi = HEADINGS[a]
    x1, x2, x3 = x[:, 0], x[:, 1], x[:, 2]
    return np.stack(
        [x1 + TS * SPEED * np.cos(x3), x2 + TS * SPEED * np.sin(x3), x3 + (phi - x3) * TS * OMEGA], axis=1
    )


def make_system() -> System:
    return System(
        name="dubins",
        state_space=Box(np.array([0.0, 0.0, -0.5]), np.array([10.0, 2.0, 0.5])),
        action_names=tuple(f"phi={p:+.2f}" for p in HEADINGS),
        noise_var=np.array([1e-4, 1e-4, 1e-4]),
        dynamics=dynamics,
        default_grid_step=(0.125, 0.125, 0.05),
    )
