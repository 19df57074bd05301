"""The posterior-bounds stage's artifact: bounds of the posterior mean and variance over every cell.

One :class:`PosteriorBounds` travels from the bounds stage (``action_posterior_bounds``, one per action,
arrays (n_cells, n); :meth:`PosteriorBounds.stack` of them, (n_actions, n_cells, n)) through refinement
(:meth:`~PosteriorBounds.take`, :meth:`~PosteriorBounds.concat`) and the run directory's cache
(:meth:`~PosteriorBounds.to_arrays`, :meth:`~PosteriorBounds.from_arrays`) into the abstraction builder.
It checks itself when made, so every consumer may rely on the checks below.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dkl2prism.errors import DataError

ARRAY_NAMES = ("mean_lo", "mean_hi", "var_lo", "var_hi")  # also the run directory's cache names


@dataclass(frozen=True)
class PosteriorBounds:
    """For every cell i, output dimension j (and leading index, e.g. action a) and every state x in cell i:
    mean_lo[..., i, j] <= E[f_j(x)] <= mean_hi[..., i, j] and var_lo[..., i, j] <= Var[f_j(x)] <= var_hi[..., i, j]
    (the posterior variance, without the system noise).

    The four arrays are float64 numpy arrays of one shape (..., n_cells, n). Checked when made: finite (no NaN,
    no infinity), mean_lo <= mean_hi and 0 <= var_lo <= var_hi (a :class:`~dkl2prism.errors.DataError` names the
    first entry that is not). The arrays are kept, not copied: do not write into them afterwards.
    """

    mean_lo: np.ndarray
    mean_hi: np.ndarray
    var_lo: np.ndarray
    var_hi: np.ndarray

    def __post_init__(self) -> None:
        _check(self.mean_lo, self.mean_hi, self.var_lo, self.var_hi)

    @property
    def shape(self) -> tuple[int, ...]:
        """The arrays' shape (..., n_cells, n)."""
        return tuple(self.mean_lo.shape)

    @property
    def n_cells(self) -> int:
        return int(self.mean_lo.shape[-2])

    def take(self, cells: Any) -> PosteriorBounds:
        """The bounds of ``cells`` (indices, a boolean mask or a slice along the cell axis), in that order."""
        if not isinstance(cells, slice):
            cells = np.asarray(cells)
            if cells.ndim != 1 or not (cells.dtype == bool or np.issubdtype(cells.dtype, np.integer)):
                raise DataError(
                    "PosteriorBounds.take needs a one-dimensional array of cell indices, a boolean mask or a "
                    f"slice; got an array of shape {cells.shape} and dtype {cells.dtype}"
                )
            if cells.dtype != bool and cells.size and not (-self.n_cells <= cells.min() and cells.max() < self.n_cells):
                raise DataError(f"PosteriorBounds.take: cell indices must be in 0..{self.n_cells - 1}")
        return PosteriorBounds(*(a[..., cells, :] for a in self._arrays()))

    @staticmethod
    def concat(parts: Sequence[PosteriorBounds]) -> PosteriorBounds:
        """The cells of ``parts`` one after the other (the same leading axes and dimension in every part)."""
        _check_parts(parts, "concat", lambda s: s[:-2] + s[-1:])
        return PosteriorBounds(*(np.concatenate(arrs, axis=-2) for arrs in zip(*(p._arrays() for p in parts))))

    @staticmethod
    def stack(parts: Sequence[PosteriorBounds]) -> PosteriorBounds:
        """A new leading axis over ``parts`` (e.g. one part per action, in action order; one shape in all)."""
        _check_parts(parts, "stack", lambda s: s)
        return PosteriorBounds(*(np.stack(arrs) for arrs in zip(*(p._arrays() for p in parts))))

    def action(self, a: int) -> PosteriorBounds:
        """The bounds of action ``a``: the first axis of bounds of shape (n_actions, n_cells, n) fixed to a."""
        if self.mean_lo.ndim < 3:
            raise DataError(f"PosteriorBounds.action needs a leading action axis; these bounds have shape {self.shape}")
        if not (0 <= int(a) < self.shape[0]):
            raise DataError(f"action {a} is out of range: the bounds have actions 0..{self.shape[0] - 1}")
        return PosteriorBounds(*(x[int(a)] for x in self._arrays()))

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The four arrays by name (mean_lo, mean_hi, var_lo, var_hi), e.g. for the run directory's cache."""
        return dict(zip(ARRAY_NAMES, self._arrays()))

    @staticmethod
    def from_arrays(arrays: Mapping[str, np.ndarray]) -> PosteriorBounds:
        """The inverse of :meth:`to_arrays` (checked like any other PosteriorBounds)."""
        if set(arrays) != set(ARRAY_NAMES):
            raise DataError(
                f"posterior bounds need exactly the arrays {', '.join(ARRAY_NAMES)}; got {sorted(arrays)}"
            )
        return PosteriorBounds(*(arrays[name] for name in ARRAY_NAMES))

    def _arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return self.mean_lo, self.mean_hi, self.var_lo, self.var_hi


def _check(mean_lo: Any, mean_hi: Any, var_lo: Any, var_hi: Any) -> None:
    """The checks of PosteriorBounds. Bounds hold millions of entries, so the common (valid) case costs a few
    vectorised passes; only a failure searches for the entry to name."""
    arrays = (mean_lo, mean_hi, var_lo, var_hi)
    for name, arr in zip(ARRAY_NAMES, arrays):
        if not isinstance(arr, np.ndarray) or arr.dtype != np.float64:
            got = f"an array of dtype {arr.dtype}" if isinstance(arr, np.ndarray) else type(arr).__name__
            raise DataError(
                f"PosteriorBounds.{name} must be a float64 numpy array, got {got}; "
                "convert it with np.asarray(..., dtype=np.float64)"
            )
    shapes = [a.shape for a in arrays]
    if mean_lo.ndim < 2 or any(s != shapes[0] for s in shapes):
        raise DataError(
            "PosteriorBounds: mean_lo, mean_hi, var_lo and var_hi must have one shape (..., n_cells, n); got "
            + ", ".join(f"{n} {s}" for n, s in zip(ARRAY_NAMES, shapes))
        )
    # A NaN fails every comparison, so these three also catch NaNs; var_lo is finite when 0 <= var_lo <= var_hi is.
    ordered = bool(np.all(mean_lo <= mean_hi)) and bool(np.all(var_lo <= var_hi)) and bool(np.all(var_lo >= 0.0))
    if ordered and all(bool(np.isfinite(a).all()) for a in (mean_lo, mean_hi, var_hi)):
        return
    for name, arr in zip(ARRAY_NAMES, arrays):
        bad = ~np.isfinite(arr)
        if bad.any():
            raise DataError(
                f"PosteriorBounds.{name} has a non-finite entry ({arr[tuple(np.argwhere(bad)[0])]}) at index "
                f"{_first(bad)}; the bounds stage must give finite bounds"
            )
    if not np.all(mean_lo <= mean_hi):
        raise DataError(f"PosteriorBounds: mean_lo > mean_hi at index {_first(~(mean_lo <= mean_hi))}")
    raise DataError(
        "PosteriorBounds: the posterior variance bounds need 0 <= var_lo <= var_hi; violated at index "
        f"{_first((var_lo < 0.0) | (var_lo > var_hi))}"
    )


def _first(mask: np.ndarray) -> list[int]:
    """The index of the first True entry of ``mask`` (leading axes, cell, dimension)."""
    return [int(i) for i in np.argwhere(mask)[0]]


def _check_parts(parts: Sequence[PosteriorBounds], what: str, key: Any) -> None:
    if not parts:
        raise DataError(f"PosteriorBounds.{what} needs at least one part")
    for p in parts:
        if not isinstance(p, PosteriorBounds):
            raise DataError(f"PosteriorBounds.{what} joins PosteriorBounds, got {type(p).__name__}")
    keys = {key(p.shape) for p in parts}
    if len(keys) != 1:
        raise DataError(
            f"PosteriorBounds.{what}: the parts' shapes do not fit together: {[p.shape for p in parts]}"
        )
