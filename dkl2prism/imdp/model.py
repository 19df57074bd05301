"""The IMDP: states, actions, sparse interval rows, labels.

Layout (CSR, like Storm's row-grouped sparse matrix):
- states 0..n_cells-1 are the partition's cells (boxes in ``cell_lower``/``cell_upper``); the special
  states follow, named in ``special_states`` (e.g. "outside" = leaving X, "truncated" = the lump of
  successors dropped by truncation, docs/soundness.md §2). Special states are absorbing.
- the rows (choices) of state s are ``row_group[s] .. row_group[s+1]-1``; ``row_action[r]`` is an index
  into ``action_names`` or ``SINK_ACTION`` (-1) for the single self-loop of an absorbing state.
- the entries of row r are ``row_ptr[r] .. row_ptr[r+1]-1``: successor ``col``, interval [``lo``, ``hi``],
  columns strictly ascending within a row.
- ``labels[p]`` is the sorted array of states carrying proposition ``propositions[p]``.

The constructor checks 0 ≤ lo ≤ hi ≤ 1 and Σ lo ≤ 1 ≤ Σ hi per row (with a float tolerance) and names
the first failing (state, action); ``check=False`` skips it for trusted hot paths.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dkl2prism.errors import ImdpError

SINK_ACTION = -1
ROW_TOLERANCE = 1e-9  # float slack in the Σ lo ≤ 1 ≤ Σ hi test (rounding of sums only)


@dataclass(frozen=True)
class IMDP:
    n_states: int
    action_names: tuple[str, ...]
    row_group: np.ndarray  # (n_states+1,) int64
    row_action: np.ndarray  # (R,) int64
    row_ptr: np.ndarray  # (R+1,) int64
    col: np.ndarray  # (nnz,) int64
    lo: np.ndarray  # (nnz,) float64
    hi: np.ndarray  # (nnz,) float64
    propositions: tuple[str, ...]
    labels: tuple[np.ndarray, ...]  # one sorted state array per proposition
    n_cells: int
    special_states: dict[str, int] = field(default_factory=dict)
    cell_lower: np.ndarray | None = None  # (n_cells, n)
    cell_upper: np.ndarray | None = None
    check: bool = field(default=True, compare=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("row_group", "row_action", "row_ptr", "col"):
            object.__setattr__(self, name, np.ascontiguousarray(getattr(self, name), dtype=np.int64))
        for name in ("lo", "hi"):
            object.__setattr__(self, name, np.ascontiguousarray(getattr(self, name), dtype=np.float64))
        object.__setattr__(self, "labels", tuple(np.asarray(lab, dtype=np.int64) for lab in self.labels))
        if self.check:
            self.validate()

    # -- sizes ------------------------------------------------------------------------------------
    @property
    def n_rows(self) -> int:
        return int(self.row_action.shape[0])

    @property
    def n_transitions(self) -> int:
        return int(self.col.shape[0])

    @property
    def row_state(self) -> np.ndarray:
        """(R,) the state each row belongs to."""
        return np.repeat(np.arange(self.n_states, dtype=np.int64), np.diff(self.row_group))

    def action_name(self, a: int) -> str:
        return "sink" if a == SINK_ACTION else self.action_names[a]

    def state_propositions(self) -> list[list[str]]:
        out: list[list[str]] = [[] for _ in range(self.n_states)]
        for p, states in zip(self.propositions, self.labels):
            for s in states.tolist():
                out[s].append(p)
        return out

    # -- checks -----------------------------------------------------------------------------------
    def validate(self) -> None:
        S, R, E = self.n_states, self.n_rows, self.n_transitions
        if self.row_group.shape != (S + 1,) or self.row_group[0] != 0 or self.row_group[-1] != R:
            raise ImdpError(f"row_group must have {S + 1} entries from 0 to {R}")
        if np.any(np.diff(self.row_group) < 1):
            s = int(np.argmax(np.diff(self.row_group) < 1))
            raise ImdpError(f"state {s} has no action (every state needs at least one choice)")
        if self.row_ptr.shape != (R + 1,) or self.row_ptr[0] != 0 or self.row_ptr[-1] != E:
            raise ImdpError(f"row_ptr must have {R + 1} entries from 0 to {E}")
        if np.any(np.diff(self.row_ptr) < 1):
            r = int(np.argmax(np.diff(self.row_ptr) < 1))
            raise ImdpError(f"{self._row_name(r)} has no successor")
        if self.lo.shape != (E,) or self.hi.shape != (E,) or self.col.shape != (E,):
            raise ImdpError("col, lo and hi must have one entry per transition")
        if E and (self.col.min() < 0 or self.col.max() >= S):
            raise ImdpError(f"a successor index is outside 0..{S - 1}")
        bad = ~(np.isfinite(self.lo) & np.isfinite(self.hi)) | (self.lo < 0) | (self.hi > 1) | (self.lo > self.hi)
        if bad.any():
            e = int(np.argmax(bad))
            r = int(np.searchsorted(self.row_ptr, e, side="right") - 1)
            raise ImdpError(
                f"{self._row_name(r)}: interval [{self.lo[e]}, {self.hi[e]}] to state {self.col[e]} is not "
                "a sub-interval of [0, 1] with lower ≤ upper"
            )
        starts = self.row_ptr[:-1]
        if E:
            asc_ok = np.ones(E, dtype=bool)
            np.greater(self.col[1:], self.col[:-1], out=asc_ok[1:])  # no int64 diff: a bool per transition
            asc_ok[starts] = True
            if not asc_ok.all():
                e = int(np.argmax(~asc_ok))
                r = int(np.searchsorted(self.row_ptr, e, side="right") - 1)
                raise ImdpError(f"{self._row_name(r)}: successors are not strictly ascending (state {self.col[e]})")
        lo_sum = np.add.reduceat(self.lo, starts) if E else np.zeros(R)
        hi_sum = np.add.reduceat(self.hi, starts) if E else np.zeros(R)
        bad_row = (lo_sum > 1 + ROW_TOLERANCE) | (hi_sum < 1 - ROW_TOLERANCE)
        if bad_row.any():
            r = int(np.argmax(bad_row))
            raise ImdpError(
                f"{self._row_name(r)} admits no distribution: sum of lower bounds {lo_sum[r]:.12g}, sum of upper "
                f"bounds {hi_sum[r]:.12g} (need sum lower ≤ 1 ≤ sum upper)"
            )
        if len(self.labels) != len(self.propositions):
            raise ImdpError("one label array per proposition is needed")

    def _row_name(self, r: int) -> str:
        s = int(np.searchsorted(self.row_group, r, side="right") - 1)
        a = int(self.row_action[r]) if r < len(self.row_action) else SINK_ACTION
        name = self.action_name(a) if (a == SINK_ACTION or 0 <= a < len(self.action_names)) else str(a)
        return f"row (state {s}, action {name})"

    # -- the run directory's stage cache ----------------------------------------------------------
    ARRAY_FIELDS = ("row_group", "row_action", "row_ptr", "col", "lo", "hi")

    def to_arrays(self) -> tuple[dict[str, np.ndarray], dict[str, object]]:
        """The IMDP as named arrays plus JSON metadata (:meth:`from_arrays` reads them back)."""
        arrays = {name: getattr(self, name) for name in self.ARRAY_FIELDS}
        for i, lab in enumerate(self.labels):
            arrays[f"label_{i}"] = lab
        if self.cell_lower is not None and self.cell_upper is not None:
            arrays["cell_lower"], arrays["cell_upper"] = self.cell_lower, self.cell_upper
        meta = {"n_states": self.n_states, "action_names": list(self.action_names),
                "propositions": list(self.propositions), "n_cells": self.n_cells,
                "special_states": dict(self.special_states)}
        return arrays, meta

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], meta: dict) -> IMDP:  # type: ignore[type-arg]
        """The IMDP :meth:`to_arrays` wrote, checked again by the constructor."""
        props = tuple(meta["propositions"])
        return cls(
            n_states=int(meta["n_states"]), action_names=tuple(meta["action_names"]),
            row_group=arrays["row_group"], row_action=arrays["row_action"], row_ptr=arrays["row_ptr"],
            col=arrays["col"], lo=arrays["lo"], hi=arrays["hi"],
            propositions=props, labels=tuple(arrays[f"label_{i}"] for i in range(len(props))),
            n_cells=int(meta["n_cells"]), special_states={k: int(v) for k, v in meta["special_states"].items()},
            cell_lower=arrays.get("cell_lower"), cell_upper=arrays.get("cell_upper"),
        )
