"""The synthesised strategy mapped back to continuous states (paper eq. (optimal str)).

A :class:`Controller` holds the partition (for point location), the DFA and the memoryless strategy
over product states (cell, DFA state). It tracks the DFA state along a trajectory: the DFA reads the
label of every state the system visits (the first one included), and the action applied at x is the
strategy's action at (cell(x), DFA state after reading x).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dkl2prism.errors import Dkl2PrismError, RunDirError
from dkl2prism.partition import Partition
from dkl2prism.systems import Box

NO_ACTION = -1


@dataclass(frozen=True)
class StrategyTables:
    """Everything the controller needs, as arrays (saved as ``controller.npz`` in a run directory)."""

    partition: Partition
    action_names: tuple[str, ...]
    dfa_delta: np.ndarray  # (n_dfa, n_letters) int
    dfa_initial: int
    dfa_accepting: np.ndarray  # (n_dfa,) bool
    dfa_rejecting: np.ndarray  # (n_dfa,) bool: non-accepting sinks
    cell_letter: np.ndarray  # (n_cells,) letter (bitmask over the formula's propositions) of each cell
    strategy: np.ndarray  # (n_cells, n_dfa) action index, NO_ACTION where undefined
    p_lo: np.ndarray  # (n_cells, n_dfa) lower bound of P(φ) from the product state, NaN where unreachable
    p_hi: np.ndarray  # (n_cells, n_dfa)

    def __post_init__(self) -> None:
        n, q = self.partition.n_cells, self.dfa_delta.shape[0]
        for name in ("strategy", "p_lo", "p_hi"):
            if getattr(self, name).shape != (n, q):
                raise ValueError(f"{name} must have shape ({n}, {q})")
        if self.cell_letter.shape != (n,):
            raise ValueError("cell_letter must have one letter per cell")

    def initial_dfa_state(self, cells: np.ndarray) -> np.ndarray:
        """δ(s₀, L(q)): the product state a run starting in cell q begins in."""
        return self.dfa_delta[self.dfa_initial, self.cell_letter[cells]]

    def cell_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(p̌, p̂) of every cell from its initial product state."""
        cells = np.arange(self.partition.n_cells)
        s = self.initial_dfa_state(cells)
        return self.p_lo[cells, s], self.p_hi[cells, s]

    def save(self, path: Path) -> None:
        from dkl2prism.io.atomic import atomic_path

        P = self.partition
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.savez_compressed(
                fh,
                x_lower=P.state_space.lower, x_upper=P.state_space.upper, grid_step=P.grid_step,
                grid_shape=P.grid_shape, cell_lower=P.lower, cell_upper=P.upper, grid_cell=P.grid_cell,
                label=P.label, propositions=np.array(P.propositions, dtype=str),
                action_names=np.array(self.action_names, dtype=str), dfa_delta=self.dfa_delta,
                dfa_initial=np.array(self.dfa_initial), dfa_accepting=self.dfa_accepting,
                dfa_rejecting=self.dfa_rejecting, cell_letter=self.cell_letter, strategy=self.strategy,
                p_lo=self.p_lo, p_hi=self.p_hi,
            )

    @staticmethod
    def load(path: Path) -> StrategyTables:
        try:
            with np.load(path, allow_pickle=False) as z:
                P = Partition(
                    state_space=Box(z["x_lower"], z["x_upper"]), grid_step=z["grid_step"],
                    grid_shape=z["grid_shape"], lower=z["cell_lower"], upper=z["cell_upper"],
                    grid_cell=z["grid_cell"], label=z["label"],
                    propositions=tuple(str(p) for p in z["propositions"]),
                )
                return StrategyTables(
                    partition=P, action_names=tuple(str(a) for a in z["action_names"]),
                    dfa_delta=z["dfa_delta"], dfa_initial=int(z["dfa_initial"]),
                    dfa_accepting=z["dfa_accepting"], dfa_rejecting=z["dfa_rejecting"],
                    cell_letter=z["cell_letter"], strategy=z["strategy"], p_lo=z["p_lo"], p_hi=z["p_hi"],
                )
        except (OSError, KeyError, ValueError) as e:
            raise RunDirError(f"{path} is missing or corrupted ({e}); re-run the task to recreate it") from None


class Controller:
    """Strategy lookup at continuous states, tracking the DFA state.

    >>> ctrl = run.controller(); ctrl.reset(x0)
    >>> while not ctrl.done: x = step(x, ctrl.act(x))
    """

    def __init__(self, tables: StrategyTables) -> None:
        self.tables = tables
        self._dfa_state: int | None = None

    @property
    def action_names(self) -> tuple[str, ...]:
        return self.tables.action_names

    def reset(self, x0: np.ndarray) -> None:
        """Start a new run at x0 (the DFA reads x0's label at the first ``act``)."""
        self.tables.partition.locate(np.asarray(x0, dtype=np.float64).reshape(1, -1))  # raises outside X
        self._dfa_state = self.tables.dfa_initial

    @property
    def dfa_state(self) -> int:
        if self._dfa_state is None:
            raise Dkl2PrismError("call Controller.reset(x0) before act(x)")
        return self._dfa_state

    @property
    def accepted(self) -> bool:
        return bool(self.tables.dfa_accepting[self.dfa_state])

    @property
    def rejected(self) -> bool:
        return bool(self.tables.dfa_rejecting[self.dfa_state])

    @property
    def done(self) -> bool:
        return self.accepted or self.rejected

    def act(self, x: np.ndarray) -> int:
        """Advance the DFA with the label of x and return the action (index into ``action_names``).

        Returns ``NO_ACTION`` (-1) once the run has been decided (accepted or rejected): the task is
        over and any action will do."""
        actions, states = self.act_batch(np.asarray(x).reshape(1, -1), np.array([self.dfa_state]))
        self._dfa_state = int(states[0])
        return int(actions[0])

    def act_batch(self, x: np.ndarray, dfa_states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised ``act`` for many runs: returns (actions, new DFA states)."""
        t = self.tables
        cells = t.partition.locate(x)
        s = np.asarray(dfa_states)
        # Prefix semantics: once accepted (or rejected) a run is decided and the DFA stays put.
        decided = t.dfa_accepting[s] | t.dfa_rejecting[s]
        new = np.where(decided, s, t.dfa_delta[s, t.cell_letter[cells]])
        actions = t.strategy[cells, new]
        return actions, new
