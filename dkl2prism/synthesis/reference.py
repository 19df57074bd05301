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
from dkl2prism.synthesis.bellman import IntervalRows


class SparseIntervalModel(IntervalRows, Protocol):
    """Read-only view of the CSR arrays (an IMDP, a Product, or any object with these attributes)."""

    @property
    def n_states(self) -> int: ...
    @property
    def row_group(self) -> np.ndarray: ...
    @property
    def row_action(self) -> np.ndarray: ...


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


# -- certified lower bounds by policy iteration ----------------------------------------------------------

CERTIFY_MAX_STATES = 200_000  # sparse direct solves: meant for the small products where value iteration crawls
_EPS = float(np.finfo(np.float64).eps)
_PAD_ELEMENTS = 1 << 22  # (rows × longest row) elements per chunk of the padded greedy


@dataclass(frozen=True)
class CertifiedResult:
    """A true lower bound of min over nature of P(F target) per state of an interval DTMC (see
    :func:`certified_min_reachability`); ``certified`` False means the check failed and ``values`` is the
    trivial bound (1 on the target, 0 elsewhere)."""

    values: np.ndarray  # (n_states,)
    certified: bool
    iterations: int  # policy-iteration rounds for the values
    max_expected_steps: float  # max of w, the shift's scale
    shift: float  # η


def greedy_distribution(model: SparseIntervalModel, values: np.ndarray, nature: Literal["min", "max"]) -> np.ndarray:
    """(nnz,) nature's best distribution per row (O-maximisation, module docstring), computed on a padded
    (rows × longest row) layout so that every sum runs inside one row: its rounding error is then bounded by
    the row's own length and slack (see :func:`_greedy_error`), not by the size of the model."""
    row_ptr = np.asarray(model.row_ptr, dtype=np.int64)
    lengths = np.diff(row_ptr)
    n_rows = lengths.size
    p = np.empty(model.col.shape[0], dtype=np.float64)
    width = int(lengths.max(initial=1))
    step = max(1, _PAD_ELEMENTS // width)
    for r0 in range(0, n_rows, step):  # loop over chunks of rows
        r1 = min(n_rows, r0 + step)
        e0, e1 = int(row_ptr[r0]), int(row_ptr[r1])
        rows = np.repeat(np.arange(r1 - r0), lengths[r0:r1])
        pos = np.arange(e0, e1) - np.repeat(row_ptr[r0:r1], lengths[r0:r1])
        key = np.full((r1 - r0, width), np.inf)  # padding sorts last and carries no mass
        v = values[model.col[e0:e1]]
        key[rows, pos] = v if nature == "min" else -v
        slack = np.zeros((r1 - r0, width))
        slack[rows, pos] = model.hi[e0:e1] - model.lo[e0:e1]
        lo = np.zeros((r1 - r0, width))
        lo[rows, pos] = model.lo[e0:e1]
        order = np.argsort(key, axis=1, kind="stable")  # ties keep column order
        s_sorted = np.take_along_axis(slack, order, axis=1)
        before = np.cumsum(s_sorted, axis=1) - s_sorted  # slack of the earlier successors of the same row
        remaining = 1.0 - lo.sum(axis=1, keepdims=True)
        p_sorted = np.take_along_axis(lo, order, axis=1) + np.clip(remaining - before, 0.0, s_sorted)
        out = np.empty_like(p_sorted)
        np.put_along_axis(out, order, p_sorted, axis=1)
        p[e0:e1] = out[rows, pos]
    return p


def _greedy_error(model: SparseIntervalModel, values: np.ndarray) -> np.ndarray:
    """(rows,) a bound on |computed Σ p v − exact min (or max) Σ p v| for values in [0, 1].

    With L entries, slack sum S and ε the machine epsilon: 1 − Σ lo carries ≤ L ε, each prefix sum of slacks
    ≤ L ε S, the clip is 1-Lipschitz, so each p_j is off by ≤ ε (L + 2 + L S); the dot product with v adds
    ≤ (L + 2) ε (1 + L (…)) max v. Four times (L + 2)(L + 2 + L S) ε max v covers both with room to spare."""
    row_ptr = np.asarray(model.row_ptr, dtype=np.int64)
    lengths = np.diff(row_ptr).astype(np.float64)
    starts = row_ptr[:-1]
    slack_sum = np.add.reduceat(model.hi - model.lo, starts)
    top = np.maximum.reduceat(values[model.col], starts)
    return 4.0 * _EPS * (lengths + 2) * (lengths + 2 + lengths * slack_sum) * top


def certified_min_reachability(
    model: SparseIntervalModel,
    target: np.ndarray,
    shift: float = 1e-9,
    max_iter: int = 100,
) -> CertifiedResult:
    """A certified lower bound of min over nature of P(F target) for an interval DTMC (one row per state,
    every lower bound > 0), computed by nature's policy iteration instead of value iteration.

    1. Q = states that can reach the target in the graph (the same graph for every resolution, as every
       lower bound is positive), minus the target. On Q the min-Bellman operator F (v = 1 on the target, 0
       off Q) has a unique fixed point, the value: from every state of Q every resolution leaves Q within
       |Q| steps with probability ≥ (smallest lower bound)^|Q| > 0, so F^|Q| is a sup-norm contraction.
    2. Policy iteration: v solves v = P v for nature's greedy P of the previous v, until P repeats.
    3. w = robust maximal expected number of steps in Q (w = 1 + max_P P w, policy iteration as well).
    4. v' = max(v − η w, 0) on Q. For any distribution P, P v' ≥ P v − η P w ≥ F(v) − η (w − 1), so
       F(v') ≥ v' + η − |F(v) − v|: it holds when η exceeds the solver's residual. It is CHECKED in float
       with the rounding bound of :func:`_greedy_error`; where it holds, v' ≤ F(v') and the monotonicity and
       uniqueness of step 1 give v' ≤ F^k(v') → value, i.e. v' is a true lower bound. Where v' = 0 there is
       nothing to check (F ≥ 0).
    If the check fails anywhere, the result is the trivial bound with ``certified`` False.
    """
    n = int(model.row_group.shape[0] - 1)
    if not np.array_equal(np.asarray(model.row_group), np.arange(n + 1)):
        raise ImdpError("certified_min_reachability needs an interval DTMC (exactly one row per state)")
    if np.any(np.asarray(model.lo) <= 0):
        raise ImdpError("certified_min_reachability needs every lower bound > 0 (a graph-preserving model)")
    if n > CERTIFY_MAX_STATES:
        raise ImdpError(f"certified_min_reachability: {n} states is more than the direct solver is meant for "
                        f"({CERTIFY_MAX_STATES}); use Storm's value iteration")
    import warnings

    import scipy.sparse as sp
    from scipy.sparse.linalg import MatrixRankWarning, spsolve

    is_target = np.zeros(n, dtype=bool)
    is_target[np.asarray(target, dtype=np.int64)] = True
    entry_row = np.repeat(np.arange(n, dtype=np.int64), np.diff(model.row_ptr))
    edges = sp.csr_matrix((np.ones(entry_row.size), (entry_row, model.col)), shape=(n, n))
    reach = is_target.copy()
    frontier = is_target.copy()
    while frontier.any():  # backward breadth-first search, one frontier at a time
        pred = (edges @ frontier.astype(np.float64)) > 0
        frontier = pred & ~reach
        reach |= pred
    in_q = reach & ~is_target
    q = np.flatnonzero(in_q)
    base = is_target.astype(np.float64)
    if q.size == 0:
        return CertifiedResult(base, True, 0, 0.0, float(shift))

    def solve(p: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        m = sp.csr_matrix((p, (entry_row, model.col)), shape=(n, n))[q][:, q]
        # A numerically singular system (lower bounds near underflow) gives NaN or garbage here; either way
        # the certificate below refuses what it cannot verify, so the solver's warning is not the user's news.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", MatrixRankWarning)
            x = spsolve((sp.identity(q.size, format="csc") - m).tocsc(), rhs)
        return np.asarray(x, dtype=np.float64)

    def policy_iteration(values: np.ndarray, nature: Literal["min", "max"], reward: str) -> tuple[np.ndarray, int]:
        previous = None
        for it in range(1, max_iter + 1):
            p = greedy_distribution(model, values, nature)
            if previous is not None and np.array_equal(p, previous):
                return values, it
            rhs: np.ndarray = (
                np.bincount(entry_row, weights=p * is_target[model.col], minlength=n)[q]
                if reward == "target" else np.ones(q.size)
            )
            new = base.copy() if reward == "target" else np.zeros(n)
            new[q] = solve(p, rhs)
            values, previous = new, p
        return values, max_iter

    v, iterations = policy_iteration(base.copy(), "min", "target")
    w, _ = policy_iteration(np.zeros(n), "max", "steps")
    w = np.maximum(w, 0.0)
    candidate = base.copy()
    candidate[q] = np.clip(v[q] - shift * w[q], 0.0, 1.0)
    p = greedy_distribution(model, candidate, "min")
    image = np.bincount(entry_row, weights=p * candidate[model.col], minlength=n)
    ok = (candidate == 0) | (image - _greedy_error(model, candidate) >= candidate)
    if not ok[q].all():
        return CertifiedResult(base, False, iterations, float(w.max()), float(shift))
    return CertifiedResult(candidate, True, iterations, float(w.max()), float(shift))
