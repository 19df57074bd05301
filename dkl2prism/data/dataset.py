"""Datasets of transitions (x, u, x+), checked on construction."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dkl2prism.errors import DataError
from dkl2prism.systems import System


@dataclass(frozen=True)
class Dataset:
    """Transitions: x (N, n) float64, u (N,) int action indices, y = x+ (N, n) float64."""

    x: np.ndarray
    u: np.ndarray
    y: np.ndarray
    source: str = "arrays"

    def __post_init__(self) -> None:
        x = np.asarray(self.x, dtype=np.float64)
        y = np.asarray(self.y, dtype=np.float64)
        u = np.asarray(self.u)
        if x.ndim != 2 or y.shape != x.shape:
            raise DataError(f"{self.source}: x and x+ must both have shape (N, n); got {x.shape} and {y.shape}")
        if u.shape != (x.shape[0],):
            raise DataError(f"{self.source}: u must have shape ({x.shape[0]},), got {u.shape}")
        for name, arr in (("x", x), ("x+", y)):
            bad = ~np.all(np.isfinite(arr), axis=1)
            if bad.any():
                row = int(np.argmax(bad))
                col = int(np.argmax(~np.isfinite(arr[row])))
                raise DataError(
                    f"{self.source}: {name} has a NaN or infinite value at row {row}, column {col} "
                    f"({bad.sum()} bad rows in all); remove or repair those rows"
                )
        if not np.issubdtype(u.dtype, np.integer):
            if not np.all(np.isfinite(u.astype(float))) or np.any(u != np.round(u)):
                row = int(np.argmax(~np.isfinite(u.astype(float)) | (u != np.round(u))))
                raise DataError(f"{self.source}: action id at row {row} is {u[row]!r}, not an integer")
            u = u.astype(np.int64)
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "y", y)
        object.__setattr__(self, "u", u.astype(np.int64))

    @property
    def dim(self) -> int:
        return int(self.x.shape[1])

    def for_action(self, a: int) -> tuple[np.ndarray, np.ndarray]:
        sel = self.u == a
        return self.x[sel], self.y[sel]

    def check_against(self, system: System, n_pred: int) -> None:
        """Actions known, enough points per action, points inside X (warn with a count)."""
        if self.dim != system.dim:
            raise DataError(f"{self.source}: data has {self.dim} state columns, the system has dimension {system.dim}")
        bad = (self.u < 0) | (self.u >= system.n_actions)
        if bad.any():
            row = int(np.argmax(bad))
            raise DataError(
                f"{self.source}: unknown action id {self.u[row]} at row {row}; "
                f"action ids are 0..{system.n_actions - 1} "
                f"for actions {list(system.action_names)}"
            )
        inside = system.state_space.contains(self.x)
        if not inside.any():
            raise DataError(f"{self.source}: all {len(self.x)} points lie outside X; check the state bounds and units")
        if not inside.all():
            warnings.warn(
                f"{self.source}: {int((~inside).sum())} of {len(self.x)} points lie outside X (kept for learning)",
                stacklevel=2,
            )
        counts = np.bincount(self.u, minlength=system.n_actions)
        for a, c in enumerate(counts):
            if c < n_pred:
                raise DataError(
                    f"{self.source}: action {system.action_names[a]} (id {a}) has {c} points, fewer than "
                    f"data.n_pred = {n_pred}; give more data or lower n_pred"
                )


def simulate(system: System, n_per_action: int, seed: int) -> Dataset:
    """x uniform over X per dimension, y = f_a(x) + v (docs/benchmarks.md), n_per_action points per action."""
    rng = np.random.default_rng(seed)
    X = system.state_space
    xs, us, ys = [], [], []
    for a in range(system.n_actions):
        x = rng.uniform(X.lower, X.upper, size=(n_per_action, system.dim))
        y = system.mean_step(x, a) + rng.normal(size=x.shape) * np.sqrt(system.noise_var)
        xs.append(x)
        ys.append(y)
        us.append(np.full(n_per_action, a, dtype=np.int64))
    return Dataset(np.concatenate(xs), np.concatenate(us), np.concatenate(ys), source=f"simulated {system.name}")


def split_for_task(data: Dataset, n_per_action: int, n_pred: int, n_holdout: int, seed: int
                   ) -> tuple[Dataset, Dataset, Dataset]:
    """Split into D_a (network), D_pred ⊂ D_a (GP) and a held-out set (calibration), per action."""
    rng = np.random.default_rng(seed + 7919)
    idx_a, idx_pred, idx_hold = [], [], []
    for a in np.unique(data.u):
        idx = np.flatnonzero(data.u == a)
        idx = idx[rng.permutation(len(idx))]
        n_hold = min(n_holdout, max(0, len(idx) - n_pred))
        hold, rest = idx[:n_hold], idx[n_hold:]
        if n_hold < n_holdout:
            hold, rest = idx[: len(idx) // 5], idx[len(idx) // 5:]  # user data: keep 20 % for calibration
        rest = rest[:n_per_action]
        idx_a.append(rest)
        idx_pred.append(rest[:n_pred])
        idx_hold.append(hold)

    def take(parts: list[np.ndarray], what: str) -> Dataset:
        i = np.sort(np.concatenate(parts))
        return Dataset(data.x[i], data.u[i], data.y[i], source=f"{data.source} ({what})")

    return take(idx_a, "D_a"), take(idx_pred, "D_pred"), take(idx_hold, "held-out")


def load_data_file(path: str | Path, state_dim: int) -> Dataset:
    """Read a CSV (columns x_1..x_n, u, x+_1..x+_n; optional header) or an NPZ with arrays x, u, x_next."""
    p = Path(path)
    if not p.is_file():
        raise DataError(f"data file {p} does not exist")
    if p.suffix.lower() == ".npz":
        try:
            with np.load(p, allow_pickle=False) as z:
                keys = set(z.files)
                ykey = next((k for k in ("x_next", "xplus", "y") if k in keys), None)
                if "x" not in keys or "u" not in keys or ykey is None:
                    raise DataError(f"{p}: an NPZ data file needs arrays 'x', 'u' and 'x_next'; it has {sorted(keys)}")
                x, u, y = z["x"], z["u"], z[ykey]
        except DataError:
            raise
        except Exception as e:  # noqa: BLE001 - any unreadable archive
            raise DataError(f"{p}: cannot read as NPZ ({e})") from None
        x = np.atleast_2d(np.asarray(x, dtype=np.float64)) if np.asarray(x).ndim == 1 else np.asarray(x)
        return Dataset(x, u, y, source=str(p))
    if p.suffix.lower() not in (".csv", ".txt"):
        raise DataError(f"{p}: unreadable format '{p.suffix}'; give a .csv or .npz file")
    try:
        text = p.read_text()
    except UnicodeDecodeError:
        raise DataError(f"{p}: not a text CSV file") from None
    numbered = [(k, ln) for k, ln in enumerate(text.splitlines(), start=1)
                if ln.strip() and not ln.lstrip().startswith("#")]
    lines = [ln for _, ln in numbered]
    if not lines:
        raise DataError(f"{p}: the file is empty")
    first = lines[0].split(",")
    try:
        [float(v) for v in first]
        start = 0
    except ValueError:
        start = 1  # a header row
    n_cols = 2 * state_dim + 1
    rows, line_no = [], []
    for i, ln in numbered[start:]:
        parts = ln.split(",")
        if len(parts) != n_cols:
            raise DataError(
                f"{p}: row {i} has {len(parts)} columns, expected {n_cols} "
                f"(x_1..x_{state_dim}, u, x+_1..x+_{state_dim})"
            )
        try:
            rows.append([float(v) for v in parts])
            line_no.append(i)
        except ValueError:
            bad = next(j for j, v in enumerate(parts) if not _is_float(v))
            raise DataError(f"{p}: row {i}, column {bad + 1} is not a number: {parts[bad].strip()!r}") from None
    if not rows:
        raise DataError(f"{p}: no data rows")
    arr = np.array(rows)
    finite = np.isfinite(arr)
    if not finite.all():
        r = int(np.argmax(~finite.all(axis=1)))
        c = int(np.argmax(~finite[r]))
        raise DataError(
            f"{p}: row {line_no[r]} (line {line_no[r]} of the file, header included), column {c + 1} "
            "is NaN or infinite "
            f"({int((~finite.all(axis=1)).sum())} such rows); remove or repair them"
        )
    return Dataset(arr[:, :state_dim], arr[:, state_dim], arr[:, state_dim + 1:], source=str(p))


def _is_float(v: str) -> bool:
    try:
        float(v)
        return True
    except ValueError:
        return False
