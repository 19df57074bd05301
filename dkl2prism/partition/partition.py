"""A region-respecting partition of X into axis-aligned boxes.

Cells start as a regular grid and may be split in half by refinement. Each cell remembers the grid
cell it came from, so point location is one floor division plus a containment test among the
(few) descendants of that grid cell, vectorised over points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dkl2prism.errors import ConfigError, Dkl2PrismError
from dkl2prism.systems import Box


@dataclass(frozen=True)
class Partition:
    state_space: Box
    grid_step: np.ndarray  # (n,)
    grid_shape: np.ndarray  # (n,) cells per dimension of the base grid
    lower: np.ndarray  # (N, n) float64
    upper: np.ndarray  # (N, n) float64
    grid_cell: np.ndarray  # (N,) flat index of the base grid cell containing each cell
    label: np.ndarray  # (N,) int: index into ``propositions``, -1 for no proposition
    propositions: tuple[str, ...]

    def __post_init__(self) -> None:
        n = self.state_space.dim
        N = self.lower.shape[0]
        if self.lower.shape != (N, n) or self.upper.shape != (N, n):
            raise ValueError(f"partition boxes must have shape (N, {n})")
        if self.grid_cell.shape != (N,) or self.label.shape != (N,):
            raise ValueError("partition grid_cell and label must have shape (N,)")
        if np.any(self.upper <= self.lower):
            raise ValueError("partition has an empty cell")

    @property
    def n_cells(self) -> int:
        return int(self.lower.shape[0])

    @property
    def dim(self) -> int:
        return self.state_space.dim

    @property
    def volumes(self) -> np.ndarray:
        return np.prod(self.upper - self.lower, axis=1)

    @property
    def centers(self) -> np.ndarray:
        return 0.5 * (self.lower + self.upper)

    def locate(self, x: np.ndarray) -> np.ndarray:
        """Index of the cell containing each point of x (N, n); raises for points outside X."""
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        if x.shape[1] != self.dim:
            raise Dkl2PrismError(f"points must have {self.dim} coordinates, got shape {x.shape}")
        inside = self.state_space.contains(x)
        if not inside.all():
            i = int(np.argmax(~inside))
            raise Dkl2PrismError(f"point {x[i].tolist()} lies outside X; the controller is defined on X only")
        g = self.grid_index(x)
        order, starts, counts = self._grid_lookup()
        out = np.full(x.shape[0], -1, dtype=np.int64)
        for j in range(int(counts.max())):  # loop over at most the descendants of one grid cell
            pending = out < 0
            if not pending.any():
                break
            gp = g[pending]
            has = counts[gp] > j
            cand = np.full(gp.shape, -1, dtype=np.int64)
            cand[has] = order[starts[gp[has]] + j]
            ok = has.copy()
            xp = x[pending]
            ok[has] = np.all((xp[has] >= self.lower[cand[has]]) & (xp[has] <= self.upper[cand[has]]), axis=1)
            idx = np.flatnonzero(pending)
            out[idx[ok]] = cand[ok]
        if np.any(out < 0):  # floating-point edge: fall back to the nearest cell of the grid cell
            raise Dkl2PrismError("internal error: point location failed (please report)")
        return out

    def grid_index(self, x: np.ndarray) -> np.ndarray:
        k = np.floor((x - self.state_space.lower) / self.grid_step).astype(np.int64)
        k = np.clip(k, 0, self.grid_shape - 1)
        return np.ravel_multi_index(tuple(k.T), tuple(self.grid_shape))

    def _grid_lookup(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cached = self.__dict__.get("_lookup")
        if cached is None:
            order = np.argsort(self.grid_cell, kind="stable")
            n_grid = int(np.prod(self.grid_shape))
            counts = np.bincount(self.grid_cell, minlength=n_grid)
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
            cached = (order, starts, counts)
            object.__setattr__(self, "_lookup", cached)
        return cached

    def split(self, cells: np.ndarray, dims: np.ndarray) -> tuple[Partition, np.ndarray]:
        """Split each cell in ``cells`` in half along ``dims``; returns the new partition and, for each
        new cell, the index of its parent in this partition (children replace their parents)."""
        cells = np.asarray(cells, dtype=np.int64)
        dims = np.asarray(dims, dtype=np.int64)
        keep = np.ones(self.n_cells, dtype=bool)
        keep[cells] = False
        mid = 0.5 * (self.lower[cells, dims] + self.upper[cells, dims])
        lo1, hi1 = self.lower[cells].copy(), self.upper[cells].copy()
        lo2, hi2 = self.lower[cells].copy(), self.upper[cells].copy()
        hi1[np.arange(len(cells)), dims] = mid
        lo2[np.arange(len(cells)), dims] = mid
        kept = np.flatnonzero(keep)
        parent = np.concatenate([kept, cells, cells])
        new = Partition(
            state_space=self.state_space,
            grid_step=self.grid_step,
            grid_shape=self.grid_shape,
            lower=np.concatenate([self.lower[kept], lo1, lo2]),
            upper=np.concatenate([self.upper[kept], hi1, hi2]),
            grid_cell=self.grid_cell[parent],
            label=self.label[parent],
            propositions=self.propositions,
        )
        return new, parent


def grid_partition(state_space: Box, step: np.ndarray, regions: dict[str, tuple[Box, ...]]) -> Partition:
    """The regular grid of X with the given step; each cell labelled by the region containing it."""
    step = np.asarray(step, dtype=np.float64)
    shape = np.round((state_space.upper - state_space.lower) / step).astype(np.int64)
    axes = [state_space.lower[d] + step[d] * np.arange(shape[d] + 1) for d in range(state_space.dim)]
    axes = [np.concatenate([a[:-1], [state_space.upper[d]]]) for d, a in enumerate(axes)]  # exact top edge
    idx = np.indices(tuple(shape)).reshape(state_space.dim, -1).T  # C order, matches ravel_multi_index
    lower = np.stack([axes[d][idx[:, d]] for d in range(state_space.dim)], axis=1)
    upper = np.stack([axes[d][idx[:, d] + 1] for d in range(state_space.dim)], axis=1)
    props = tuple(regions)
    label = np.full(lower.shape[0], -1, dtype=np.int64)
    centers = 0.5 * (lower + upper)
    for r, name in enumerate(props):
        for box in regions[name]:
            inside = box.contains(centers)
            # region boxes are aligned with the grid (checked in config), so a centre inside means the
            # whole cell is inside; check it anyway, the guarantee depends on it.
            full = np.all((lower >= box.lower - 1e-12) & (upper <= box.upper + 1e-12), axis=1)
            if np.any(inside & ~full):
                raise ConfigError(f"region '{name}' is not aligned with the grid: a cell straddles its boundary")
            label[inside] = r
    return Partition(
        state_space=state_space,
        grid_step=step,
        grid_shape=shape,
        lower=lower,
        upper=upper,
        grid_cell=np.arange(lower.shape[0], dtype=np.int64),
        label=label,
        propositions=props,
    )
