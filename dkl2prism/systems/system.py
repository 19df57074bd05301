"""A stochastic system x+ = f(x, a) + v, v ~ N(0, diag(noise_var)), with a finite set of actions.

`f` is only needed to simulate data and to validate a controller; a task built from a user's data
file has ``dynamics=None``.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dkl2prism.errors import ConfigError

# f(x, a): x of shape (N, n), a an action index -> next-state means of shape (N, n).
Dynamics = Callable[[np.ndarray, int], np.ndarray]


@dataclass(frozen=True)
class Box:
    """An axis-aligned box [lower, upper] in R^n."""

    lower: np.ndarray
    upper: np.ndarray

    def __post_init__(self) -> None:
        lo = np.asarray(self.lower, dtype=np.float64).reshape(-1)
        hi = np.asarray(self.upper, dtype=np.float64).reshape(-1)
        if lo.shape != hi.shape:
            raise ConfigError(f"box bounds have different lengths: {lo.tolist()} and {hi.tolist()}")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ConfigError(f"box bounds must be finite numbers, got {lo.tolist()} .. {hi.tolist()}")
        if np.any(lo >= hi):
            raise ConfigError(f"box lower bounds must be below upper bounds, got {lo.tolist()} .. {hi.tolist()}")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)

    @property
    def dim(self) -> int:
        return int(self.lower.shape[0])

    @property
    def volume(self) -> float:
        return float(np.prod(self.upper - self.lower))

    def contains(self, x: np.ndarray) -> np.ndarray:
        """Boolean mask of points (N, n) inside the closed box."""
        x = np.asarray(x, dtype=np.float64)
        return np.all((x >= self.lower) & (x <= self.upper), axis=-1)


@dataclass(frozen=True)
class System:
    """The problem: state space X, actions, additive Gaussian noise and (optionally) the true f."""

    name: str
    state_space: Box
    action_names: tuple[str, ...]
    noise_var: np.ndarray  # (n,) variances, not standard deviations
    dynamics: Dynamics | None = field(default=None, compare=False)
    default_grid_step: tuple[float, ...] | None = None
    source: str = field(default="", compare=False)  # the system file it was loaded from, if any

    def __post_init__(self) -> None:
        nv = np.asarray(self.noise_var, dtype=np.float64).reshape(-1)
        if nv.shape[0] != self.state_space.dim:
            raise ConfigError(
                f"system '{self.name}': noise_var has {nv.shape[0]} entries but X has dimension "
                f"{self.state_space.dim}; give one variance per dimension"
            )
        if not np.all(np.isfinite(nv)) or np.any(nv <= 0):
            raise ConfigError(
                f"system '{self.name}': noise variances must be positive, got {nv.tolist()} "
                "(they are variances, not standard deviations)"
            )
        if len(self.action_names) == 0:
            raise ConfigError(f"system '{self.name}' has no actions")
        if len(set(self.action_names)) != len(self.action_names):
            raise ConfigError(f"system '{self.name}': action names must be distinct, got {self.action_names}")
        object.__setattr__(self, "noise_var", nv)
        object.__setattr__(self, "action_names", tuple(self.action_names))

    @property
    def dim(self) -> int:
        return self.state_space.dim

    @property
    def n_actions(self) -> int:
        return len(self.action_names)

    @property
    def has_simulator(self) -> bool:
        return self.dynamics is not None

    def mean_step(self, x: np.ndarray, action: int) -> np.ndarray:
        """f(x, a) for a batch x of shape (N, n)."""
        if self.dynamics is None:
            raise ConfigError(f"system '{self.name}' has no simulator (it was built from a data file)")
        x = np.asarray(x, dtype=np.float64)
        return np.asarray(self.dynamics(x, int(action)), dtype=np.float64)

    def step(self, x: np.ndarray, action: int | np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One noisy step; ``action`` may be one index or an (N,) array of indices."""
        x = np.asarray(x, dtype=np.float64)
        acts = np.broadcast_to(np.asarray(action), (x.shape[0],))
        out = np.empty_like(x)
        for a in np.unique(acts):  # loop over the few actions, not over points
            sel = acts == a
            out[sel] = self.mean_step(x[sel], int(a))
        return out + rng.normal(size=x.shape) * np.sqrt(self.noise_var)


def load_system(path: str | Path) -> System:
    """Load a system definition file: a Python file defining ``make_system() -> System``."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"system file {p} does not exist; name one of the files in models/ or give a path")
    spec = importlib.util.spec_from_file_location(f"dkl2prism_system_{p.stem}", p)
    if spec is None or spec.loader is None:
        raise ConfigError(f"cannot load system file {p}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    make = getattr(module, "make_system", None)
    if make is None:
        raise ConfigError(f"system file {p} must define a function make_system() returning a System")
    system = make()
    if not isinstance(system, System):
        raise ConfigError(f"make_system() in {p} returned {type(system).__name__}, not a System")
    import dataclasses

    return dataclasses.replace(system, source=str(p.resolve()))
