"""Reference robust value iteration for interval MDPs (numpy; an independent check of Storm in the tests).

For one row with successor values v and intervals [lo, hi], the adversary's best distribution is found by
"O-maximisation": give every successor its lower bound, then pour the remaining mass 1 − Σ lo into the
successors in order of increasing value (nature minimises) or decreasing value (nature maximises), each
capped by hi − lo. In sorted order, with c_j = Σ_{i<j} (hi_i − lo_i) the slack before successor j,
    p_j = lo_j + clip(1 − Σ lo − c_j, 0, hi_j − lo_j).
That is done for all rows at once (one sort of all entries by (row, ±value)). The controller then takes the
best (or worst) row of each state, or the row its fixed strategy names.

Iteration starts from v = 1 on the target and 0 elsewhere; the Bellman operator is monotone, so the iterates
increase to the least fixed point, which is the reachability value. Zero lower bounds are allowed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from dkl2prism.errors import ImdpError


class SparseIntervalModel(Protocol):
    n_states: int
    row_group: np.ndarray
    row_action: np.ndarray
    row_ptr: np.ndarray
    col: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


@dataclass(frozen=True)
class ReferenceResult:
    values: np.ndarray  # (n_states,) reachability probability
    rows: np.ndarray  # (n_states,) row chosen in each state (global row index)
    iterations: int


def resolve_rows(model: SparseIntervalModel, values: np.ndarray, nature: Literal["min", "max"]) -> np.ndarray:
    """(R,) value of each row when nature picks the worst (min) or best (max) distribution in its intervals."""
    n_rows = int(model.row_action.shape[0])
    entry_row = np.repeat(np.arange(n_rows, dtype=np.int64), np.diff(model.row_ptr))
    succ = values[model.col]
    order = np.lexsort((succ if nature == "min" else -succ, entry_row))
    lo, hi, v = model.lo[order], model.hi[order], succ[order]
    slack = hi - lo
    remaining = 1.0 - np.bincount(entry_row, weights=model.lo, minlength=n_rows)
    csum = np.cumsum(slack)
    row_start = model.row_ptr[:-1]
    before_row = np.where(row_start > 0, csum[np.maximum(row_start - 1, 0)], 0.0)
    slack_before = csum - slack - before_row[entry_row]  # Σ slack of the earlier successors in the same row
    p = lo + np.clip(remaining[entry_row] - slack_before, 0.0, slack)
    return np.bincount(entry_row, weights=p * v, minlength=n_rows)


def reachability(
    model: SparseIntervalModel,
    target: np.ndarray,
    controller: Literal["max", "min"] = "max",
    nature: Literal["min", "max"] = "min",
    strategy_rows: np.ndarray | None = None,
    tol: float = 1e-10,
    max_iter: int = 1_000_000,
) -> ReferenceResult:
    """Robust P(F target): the controller optimises (or follows ``strategy_rows``), nature resolves the
    intervals. Iterates until no value changes by more than ``tol``.

    The returned ``rows`` are the first rows attaining each state's value: fine for reading values, but in
    an end component such a row need not be an optimal *strategy* (it may keep circling); use Storm's."""
    is_target = np.zeros(model.n_states, dtype=bool)
    is_target[np.asarray(target)] = True
    starts = model.row_group[:-1]
    values = is_target.astype(np.float64)
    iterations = 0
    for iterations in range(1, max_iter + 1):  # noqa: B007 (the count is returned)
        row_values = resolve_rows(model, values, nature)
        if strategy_rows is not None:
            new = row_values[strategy_rows]
        elif controller == "max":
            new = np.maximum.reduceat(row_values, starts)
        else:
            new = np.minimum.reduceat(row_values, starts)
        new[is_target] = 1.0
        change = float(np.max(np.abs(new - values))) if values.size else 0.0
        values = new
        if change < tol:
            break
    else:
        raise ImdpError(f"reference value iteration did not converge to {tol} in {max_iter} iterations")
    row_values = resolve_rows(model, values, nature)
    if strategy_rows is not None:
        rows = np.asarray(strategy_rows, dtype=np.int64)
    else:
        # best row per state: the first row attaining the state's value (within tolerance)
        row_state = np.repeat(np.arange(model.n_states), np.diff(model.row_group))
        good = np.abs(row_values - values[row_state]) <= 10 * tol
        rows = np.full(model.n_states, -1, dtype=np.int64)
        hit = np.flatnonzero(good)[::-1]
        rows[row_state[hit]] = hit
    return ReferenceResult(values=values, rows=rows, iterations=iterations)
