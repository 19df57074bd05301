"""Certified robust synthesis: Storm's strategy improved until no action improves it, with certified p̌, p̂ and
a certified upper bound p* on the robust optimum, at every size.

Objects. The product is an interval MDP whose rows all have positive lower bounds (graph-preserving; the
caller lumps zero lower bounds first). For a strategy σ (one row per state) the *chain* is the interval
DTMC of σ's rows. For a target set T, F_σ(v)(s) = min_{p ∈ P_σ(s)} p·v (v = 1 on T) is nature's Bellman
operator, and its least fixed point V_σ is min over nature of P_σ(F T). The robust optimum is the least
fixed point V* of B(v)(s) = max_a min_{p ∈ P(s,a)} p·v.

Why not value iteration. Storm's robust value iteration approaches V from below and creeps where the
adversary circulates mass in strongly connected sets: ≈ 10⁴ sweeps on the demo product at precision 1e-6,
and no error bound when it stops. Here each strategy is evaluated by *nature's policy iteration*: nature's
greedy response P to v, then one sparse LU solve of (I − P_QQ) v_Q = P_QT 1; a few rounds reach nature's
optimal response exactly (up to the solve's rounding). Then the strategy is improved (Howard): a state
switches to an action whose nature-resolved value exceeds its own by more than ``SWITCH_TOLERANCE``.
With exact values that never lowers any state's value (proof in :func:`improve`), and it stops after
finitely many rounds at a strategy none of whose states has an action better by more than the tolerance.

Certificates (the numbers reported are these, never the solver's estimates):

**Lower bound p̌ (and 1 − p̂).** :func:`certify_lower`. Let Q be the states that reach T in the chain's
graph. If v' ∈ [0, 1]ⁿ, v' = 1 on T, v' = 0 off Q ∪ T, and F_σ(v')(s) ≥ v'(s) at every s ∈ Q with
v'(s) > 0 (checked with the float-sound lower bound of :func:`~dkl2prism.synthesis.bellman.min_lower`),
then v' ≤ V_σ. Proof: let p*_s attain F_σ(V_σ)(s) = V_σ(s) and x = v' − V_σ. Where v'(s) > 0, s ∉ T:
x(s) ≤ F_σ(v')(s) − F_σ(V_σ)(s) ≤ p*_s·v' − p*_s·V_σ = p*_s·x. Where v'(s) = 0 or s ∈ T, x(s) ≤ 0.
If m = max x > 0, the set A where x = m lies in Q and every successor of a state of A is in A (p*_s puts
mass ≥ lo > 0 on each of them and p*_s·x ≤ m), so A is closed and cannot reach T: a contradiction with
A ⊆ Q. The candidate v' is the solve's v shifted down by η w, w the expected number of steps in Q under
nature's response to the candidate (:func:`_shift_direction`): P v' = P v − η P w = v − η (w − 1) up to
the solves' residuals, so the check has a margin η per state, and η (16 × v's Bellman residual, at least
twice the check's own rounding allowance) costs η w(s) at s; where that is large (slowly absorbed states)
v is first solved again more accurately. Where the check still fails the state is lowered (by its
deficit divided by one minus its self-loop mass, plus a margin relative to it, for ``REPAIR_ROUNDS`` rounds, then to
0): lowering keeps every hypothesis, so whatever the loop ends with is certified.

**Upper bound p* of the robust optimum.** :func:`certify_optimum_upper`. If u ∈ [0, 1]ⁿ, u = 1 on the
target and B(u) ≤ u at every state, then u ≥ V* (Knaster–Tarski: the least fixed point of a monotone map
on the complete lattice [0, 1]ⁿ is the meet of its pre-fixed points). This needs no graph condition and no
uniqueness. B(u)(s) ≤ u(s) is checked with the float-sound upper bound of
:func:`~dkl2prism.synthesis.bellman.min_upper`, for every action, from nature's greedy response to the
final values (any distribution of the box bounds a minimum from above). The candidate is the final
strategy's value plus η h, h its expected steps (same margin argument); states that fail are raised to
their certified one-step value (plus a margin relative to the excess, see :func:`certify_optimum_upper`)
for ``UPPER_REPAIR_ROUNDS`` rounds, then to 1. Where that leaves states at 1, a second candidate along
the expected steps of tied actions is certified the same way, and the minimum of the two is returned
(B(min(u, u')) ≤ min(B u, B u'): still a pre-fixed point).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from dkl2prism.errors import ImdpError
from dkl2prism.synthesis.bellman import (
    UNIT_ROUNDOFF,
    Greedy,
    Rows,
    greedy,
    lower_allowance,
    min_lower,
    min_upper,
    one_minus_up,
    row_values,
)

SWITCH_TOLERANCE = 1e-10  # a state switches only to an action better by more than this (no cycling on ties)
MAX_STRATEGY_ITERATIONS = 50
MAX_NATURE_ITERATIONS = 50
LU_MAX_ROW = 64  # a sparse LU only for systems with at most this many entries per row on average
LONG_RESTART, LONG_RESTARTS = 100, 10  # GMRES(100), at most 10 restarts, for the systems an LU cannot take
STEP_ROUNDS = 4  # at most this many greedy-then-solve rounds for the shift direction w (evaluate)
STEP_FAILS_LEFT = 0.01  # the rounds stop once the candidate fails at no more than this share of its live states
STEP_TOLERANCE = 1e-3  # residual of w's solve: w is only the direction of the shift (the check decides)
NATURE_TOLERANCE = 1e-13  # nature's policy iteration stops when a round moves no value by more than this
NOISE_FLOOR = 1e-9  # ... or when, below this, the residual stops halving (rounding noise, not progress)
REPAIR_ROUNDS = 200  # lower repair rounds before failing states are set to 0 (each checks only what changed)
# The upper check's repair raises a failing state to its certified one-step value plus η h: in a set of
# tied actions this spreads like value iteration, so it gets more (cheap: only rows that see a raised
# state are checked again) rounds before the rest is set to 1.
UPPER_REPAIR_ROUNDS = 200
REPAIR_MARGIN = 1e-6  # a repair moves a failing state by (1 + this) × its excess or deficit (plus 4 ulp)
POLISH_LOSS = 1e-8  # above this largest shift η·w (100 × below the default precision), v is solved again (evaluate)
MIN_SHIFT = 1e-13  # η of an evaluation with nothing to certify (no state reaches the target)

Progress = Callable[[str], None]


@dataclass(frozen=True)
class Evaluation:
    """Nature's policy iteration on one chain: the estimate ``values`` (not a bound), nature's final
    greedy distribution ``p`` (chain entries), the expected steps ``steps`` in Q under it, Q itself."""

    values: np.ndarray
    p: np.ndarray
    steps: np.ndarray
    in_q: np.ndarray
    residual: float
    iterations: int
    shift: float = MIN_SHIFT  # η of the certificate


@dataclass(frozen=True)
class Certificate:
    values: np.ndarray  # certified bound per state
    shift: float  # η
    repaired: int  # states the check moved (lowered, or raised for an upper bound)
    reset: int  # of those, states set to the trivial bound (0, or 1 for an upper bound)
    rounds: int


def induced_rows(full: Rows, rows: np.ndarray) -> Rows:
    """The chain of a strategy: row ``rows[s]`` of ``full`` for each state s, as one row per state."""
    return full.subset(rows)[0]


def reaches(chain: Rows, n: int, target: np.ndarray) -> np.ndarray:
    """(n,) bool: the states from which the chain's graph reaches ``target`` (target included). Every
    listed successor has a positive lower bound, so this graph is the same for every resolution."""
    import scipy.sparse as sp

    edges = sp.csr_matrix((np.ones(chain.col.size), (chain.entry_row, chain.col)), shape=(n, n))
    reach = np.zeros(n, dtype=bool)
    reach[target] = True
    frontier = reach.copy()
    while frontier.any():  # backward breadth-first search, one frontier at a time
        pred = (edges @ frontier.astype(np.float64)) > 0
        frontier = pred & ~reach
        reach |= pred
    return reach


class _LinearSolver:
    """Solves (I − P_QQ) x = b for a sequence of nature distributions P on one chain and one set Q.

    A sparse LU is the expensive step (≈ 0.3 s for 20 k states); successive systems differ in few rows, so
    each new one is first tried by GMRES preconditioned with the last LU (two restarts of 30), and factored
    anew only where that does not reach the accuracy of a direct solve. Where the rows are too long for an
    LU, long-restart GMRES. ``converged`` says whether the last solve reached its tolerance (a solve that
    did not still returns its best estimate). Only the estimate depends on this:
    every reported number is checked afterwards (module docstring)."""

    def __init__(self, chain: Rows, n: int, in_q: np.ndarray) -> None:
        self.n = n
        self.q = np.flatnonzero(in_q)
        self.lu: Any = None
        self.a: Any = None
        self.factorisations = 0
        self.converged = True  # whether the last solve reached its tolerance
        self._lu_of: Any = None
        self.retarget(chain)

    def retarget(self, chain: Rows) -> None:
        """Use this solver (and its last factorisation, as a preconditioner) for another chain on the same
        Q, e.g. the next strategy's. The sparsity pattern of I − P_QQ is laid out once here; each
        :meth:`set` only fills in the values."""
        import scipy.sparse as sp

        self.chain = chain
        m = self.q.size
        q_index = np.full(self.n, -1, dtype=np.int64)
        q_index[self.q] = np.arange(m)
        r, c = q_index[chain.entry_row], q_index[chain.col]
        inside = (r >= 0) & (c >= 0)
        self.off = np.flatnonzero(inside & (r != c))  # entries off the diagonal
        self.loop = np.flatnonzero(inside & (r == c))  # self-loops, folded into the diagonal
        self.loop_row = r[self.loop]
        ri = np.concatenate([r[self.off], np.arange(m)])
        ci = np.concatenate([c[self.off], np.arange(m)])
        pattern = sp.csc_matrix((np.arange(1, ri.size + 1, dtype=np.float64), (ri, ci)), shape=(m, m))
        self.slot = pattern.data.astype(np.int64) - 1  # CSC position → index into [off entries, diagonal]
        self.pattern = pattern

    def set(self, p: np.ndarray) -> None:
        diagonal = np.ones(self.q.size)
        np.subtract.at(diagonal, self.loop_row, p[self.loop])
        a = self.pattern.copy()
        a.data = np.concatenate([-p[self.off], diagonal])[self.slot]
        self.a = a
        self.a_csr = a.tocsr()  # row-major for the products (the LU takes the column-major original)

    def _factor(self) -> None:
        import scipy.sparse as sp
        from scipy.sparse.linalg import MatrixRankWarning, splu

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", MatrixRankWarning)
            try:
                self.lu = splu(self.a)
            except RuntimeError:  # singular in floating point (leaks below rounding): factor a nearby system
                self.lu = splu((self.a + 1e-13 * sp.identity(self.q.size, format="csc")).tocsc())
        self._lu_of = self.a  # the system this LU factors
        self.factorisations += 1

    def solve(self, rhs: np.ndarray, tol: float = 1e-12, x0: np.ndarray | None = None) -> np.ndarray:
        """x with |(I − P_QQ) x − rhs| ≤ tol · max(1, |rhs|) in every component where it can be had.

        In order: GMRES preconditioned with the last LU (when there is one); plain GMRES from the last
        solution (enough where the chain is absorbed in few steps, e.g. 5D: 0.02 s for 21 k states and
        178 entries per row, where an LU fills in hopelessly); a fresh LU where the rows are short enough
        for one (≤ LU_MAX_ROW entries on average); else plain GMRES with a larger budget, best effort. The
        estimate is all that depends on it: the certificates check whatever comes out."""

        with warnings.catch_warnings(), np.errstate(all="ignore"):
            # a breakdown of GMRES (nearly singular systems) shows as NaN and fails the test below: no news
            warnings.simplefilter("ignore", RuntimeWarning)
            x = self._solve(rhs, tol, x0)
            a = self.a_csr
            scale = max(1.0, float(np.max(np.abs(rhs), initial=0.0)))
            self.converged = bool(np.all(np.isfinite(x)) and float(np.max(np.abs(a @ x - rhs), initial=0.0))
                                  <= tol * scale)
            return x

    def polish(self, rhs: np.ndarray, x: np.ndarray) -> np.ndarray:
        """x improved towards the exact solution of the current system: a fresh complete LU where the rows
        allow one, with two steps of iterative refinement, else long-restart GMRES from x asked for the
        rounding level. An estimate like every solve."""
        from scipy.sparse.linalg import gmres

        a = self.a_csr
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)
            if self.a.nnz <= LU_MAX_ROW * max(1, a.shape[0]):
                if not (self.lu is not None and self._lu_of is self.a):
                    self._factor()
                for _ in range(2):
                    x = x + self.lu.solve(rhs - a @ x)
                return np.asarray(x)
            y, _ = gmres(a, rhs, x0=x, restart=LONG_RESTART, maxiter=LONG_RESTARTS, rtol=1e-16, atol=1e-17)
            return np.asarray(y)

    def _solve(self, rhs: np.ndarray, tol: float, x0: np.ndarray | None) -> np.ndarray:
        from scipy.sparse.linalg import LinearOperator, gmres

        a = self.a_csr
        scale = max(1.0, float(np.max(np.abs(rhs), initial=0.0)))
        # GMRES stops on a 2-norm test; ask it for a little more than the ∞-norm test below needs
        stop = {"rtol": tol * 1e-2, "atol": tol * 1e-2 * scale}

        def good(x: np.ndarray) -> bool:
            return bool(np.all(np.isfinite(x)) and float(np.max(np.abs(a @ x - rhs), initial=0.0)) <= tol * scale)

        if self.lu is not None:  # an LU of a nearby system: a few preconditioned iterations
            m = LinearOperator(a.shape, matvec=self.lu.solve, dtype=np.float64)
            x, _ = gmres(a, rhs, x0=self.lu.solve(rhs), M=m, restart=30, maxiter=2, **stop)
            if good(x):
                return np.asarray(x)
        if x0 is not None and good(x0):
            return np.asarray(x0)
        x, _ = gmres(a, rhs, x0=x0, restart=30, maxiter=2, **stop)
        if good(x):
            return np.asarray(x)
        if self.a.nnz <= LU_MAX_ROW * max(1, a.shape[0]):
            self._factor()
            x = self.lu.solve(rhs)
            return np.asarray(x + self.lu.solve(rhs - a @ x))  # one step of iterative refinement
        # long rows and slow absorption (refined 5D: 31 k states, 200 entries per row, 10⁴ expected steps):
        # an LU fills in hopelessly and an incomplete one is a poor preconditioner here (GMRES with it did
        # not converge in 240 iterations, 3 s a solve), while unpreconditioned GMRES with a long restart
        # does (≈ 300 iterations, 1.4 s): the Krylov space needs room for the slow modes
        x, _ = gmres(a, rhs, x0=x, restart=LONG_RESTART, maxiter=LONG_RESTARTS, **stop)
        return np.asarray(x)


def evaluate(chain: Rows, n: int, target: np.ndarray, guess: np.ndarray | None = None,
             solver: _LinearSolver | None = None) -> tuple[Evaluation, _LinearSolver]:
    """Nature's policy iteration for min over nature of P(F target) on a chain (estimates, not bounds).
    Stops when nature's greedy response to the current values moves none of them by more than
    NATURE_TOLERANCE (one Bellman step from a fixed point; tighter where states are absorbed slowly, see
    below), or after MAX_NATURE_ITERATIONS solves. ``solver``: the previous
    call's, reused (its factorisation as a preconditioner) when it is for the same chain and Q."""
    is_target = np.zeros(n, dtype=bool)
    is_target[target] = True
    in_q = reaches(chain, n, target) & ~is_target
    base = is_target.astype(np.float64)
    v = base.copy()
    if guess is not None:
        v[in_q] = np.clip(np.nan_to_num(np.asarray(guess, dtype=np.float64)[in_q]), 0.0, 1.0)
    if solver is None or not np.array_equal(solver.q, np.flatnonzero(in_q)):
        solver = _LinearSolver(chain, n, in_q)
    elif solver.chain is not chain:
        solver.retarget(chain)
    if not in_q.any():
        return Evaluation(base, greedy(chain, base).p, np.zeros(n), in_q, 0.0, 0, MIN_SHIFT), solver
    v, p, residual, iterations, response = _nature_iteration(chain, solver, v, base, is_target, in_q,
                                                             NATURE_TOLERANCE)
    floor = _rounding_floor(chain, v, in_q, response.lam)
    shift = _shift(residual, floor)
    steps = _shift_direction(chain, solver, v, p, shift, is_target, in_q)
    slowest = float(np.max(steps[solver.q], initial=0.0))
    if shift * slowest > POLISH_LOSS:
        # The candidate gives up η w(s) = 16 · residual · w(s) at s, so where states are absorbed slowly
        # (w up to 10⁸ on refined 2D products) a residual of 1e-13 costs 1e-4 of p̌. Then nature's
        # iteration goes on with polished solves (a fresh LU and iterative refinement where the rows allow
        # one) until its residual is that much smaller or rounding stops it; kept only if it is smaller.
        tight = max(POLISH_LOSS / (16.0 * slowest), 0.0)
        v2, p2, r2, more, _ = _nature_iteration(chain, solver, v, base, is_target, in_q, tight, polish=True)
        iterations += more
        if r2 < residual:
            v, p, residual, shift = v2, p2, r2, _shift(r2, floor)
            steps = _shift_direction(chain, solver, v, p, shift, is_target, in_q)
    return Evaluation(v, p, steps, in_q, residual, iterations, shift), solver


def _nature_iteration(chain: Rows, solver: _LinearSolver, v: np.ndarray, base: np.ndarray, is_target: np.ndarray,
                      in_q: np.ndarray, tolerance: float,
                      polish: bool = False) -> tuple[np.ndarray, np.ndarray, float, int, Greedy]:
    """Nature's policy iteration from ``v``: greedy response, solve, until the response moves no value by
    more than ``tolerance``, repeats, or stalls at the rounding level. Returns the values, the response p
    they solve, the Bellman residual max |F(v) − v| on Q (what the certificate must absorb), the rounds,
    and nature's greedy response to the values returned."""
    n = v.shape[0]
    q = solver.q
    history: list[float] = []
    p = greedy(chain, v).p
    iterations = 0
    for iterations in range(1, MAX_NATURE_ITERATIONS + 1):  # noqa: B007 (the count is returned)
        solver.set(p)
        rhs = np.bincount(chain.entry_row, weights=p * is_target[chain.col], minlength=n)[q]
        warm = v[q].copy()
        x = solver.solve(rhs, x0=warm)
        if polish:
            x = solver.polish(rhs, x)
        v = base.copy()
        v[q] = np.clip(np.nan_to_num(x, nan=0.0), 0.0, 1.0)
        response = greedy(chain, v)
        p_next = response.p
        moved = float(np.max(np.abs(row_values(chain, p_next, v) - v)[in_q]))
        history.append(moved)
        # Exactly, nature's policy iteration lowers the values in every round and stops when its greedy
        # response repeats. In floating point the solve is accurate only to about (condition number) × u,
        # so once the Bellman residual stops halving the rounds are trading rounding noise, not progress
        # (or, however large, after 8 rounds in which the last three did not halve it while the solver
        # missed its tolerance: its accuracy is the floor then, e.g. GMRES on a slowly absorbed long-row chain).
        stalled = (len(history) >= 3 and moved <= NOISE_FLOOR and moved >= 0.5 * min(history[:-1])) or (
            len(history) >= 8 and moved >= 0.5 * min(history[:-3]) and not solver.converged)
        if moved <= tolerance or stalled or np.array_equal(p_next, p):
            break
        p = p_next
    residual = max(history[-1], float(np.max(np.abs(row_values(chain, p, v) - v)[in_q])))
    return v, p, residual, iterations, response


def _shift_direction(chain: Rows, solver: _LinearSolver, v: np.ndarray, p: np.ndarray, shift: float,
                     is_target: np.ndarray, in_q: np.ndarray) -> np.ndarray:
    """The shift direction w of the lower candidate v' = v − η w: expected steps in Q under nature's
    response to the candidate.

    Against v alone, nature is indifferent between successors of (numerically) equal value; against v'
    it prefers those with the larger w, and where that raises ν·w above w − 1 the check can fail. So: solve
    w under nature's response to v (accurate to STEP_TOLERANCE: a residual r in w costs only η r of the
    margin, w being a direction), check the candidate, and only where some state fails re-solve w under
    nature's response to the candidate (the systems differ in the tied rows), up to STEP_ROUNDS times.
    The direction kept is the one whose candidate fails at the fewest states; a solve that does not reach
    its tolerance (nearly closed sets of tied successors) ends the rounds, and so does a candidate that
    fails at no more than STEP_FAILS_LEFT of its live states (each round costs a solve and a check; the
    repair of a few states costs little)."""
    n = v.shape[0]
    q = solver.q
    steps = np.zeros(n)
    best_steps, best_fails = steps, -1
    p_w = p
    for _ in range(STEP_ROUNDS):
        solver.set(p_w)
        warm_steps = steps[q] if best_fails >= 0 else None
        x = solver.solve(np.ones(q.size), tol=STEP_TOLERANCE, x0=warm_steps)
        if not solver.converged:
            break
        steps = np.zeros(n)
        steps[q] = np.maximum(x, 1.0)
        candidate = _shifted(v, steps, shift, is_target, in_q)
        response = greedy(chain, candidate)
        fails = int(np.count_nonzero(_lower_check_fails(chain, candidate, in_q, response)))
        if best_fails < 0 or fails < best_fails:
            best_steps, best_fails = steps, fails
        if fails <= STEP_FAILS_LEFT * np.count_nonzero(in_q & (candidate > 0)):
            break  # the repair of certify_lower mends a few states cheaply (it re-checks only what changed)
        p_next = response.p
        if np.array_equal(p_next, p_w):
            break
        p_w = p_next
    if best_fails < 0:  # not even the first solve converged: unit steps (the check and its repair decide)
        return np.where(in_q, 1.0, 0.0)
    return best_steps


def _rounding_floor(chain: Rows, values: np.ndarray, in_q: np.ndarray, lam: np.ndarray) -> float:
    """The least useful η: twice the largest rounding allowance of :func:`~dkl2prism.synthesis.bellman.min_lower`
    at the estimate (with nature's breakpoints ``lam`` there) over the rows of Q, plus a few units of
    rounding for forming v − η w. A margin below it cannot pass the check; one much above it costs η w(s)
    of p̌ for nothing where w is large (slowly absorbed states)."""
    if not in_q.any():
        return MIN_SHIFT
    allowance = lower_allowance(chain, values, lam)
    return float(2.0 * np.max(allowance[in_q]) + 8 * UNIT_ROUNDOFF)


def _shift(residual: float, floor: float) -> float:
    """η: 16 × the Bellman residual (the margin η − residual must stay positive with room), at least ``floor``."""
    return max(floor, 16.0 * residual)


def _shifted(values: np.ndarray, steps: np.ndarray, eta: float, is_target: np.ndarray,
             in_q: np.ndarray) -> np.ndarray:
    """The lower candidate: 1 on the target, clip(v − η w, 0, 1) on Q, 0 elsewhere."""
    out = np.where(is_target, 1.0, 0.0)
    out[in_q] = np.clip(values[in_q] - eta * steps[in_q], 0.0, 1.0)
    return out


def _lower_check_fails(chain: Rows, v: np.ndarray, in_q: np.ndarray, response: Greedy) -> np.ndarray:
    """(n,) bool: the states of Q with v > 0 where the float-sound F_σ(v) ≥ v does not hold (``response``:
    nature's greedy response to v, whose breakpoints make the dual bound tight)."""
    live = in_q & (v > 0)
    return live & (min_lower(chain, v, response.lam) < v)


def certify_lower(chain: Rows, n: int, target: np.ndarray, ev: Evaluation) -> Certificate:
    """A certified lower bound of min over nature of P(F target) under the chain (module docstring).

    The repair: a failing state s (F(v)(s) < v(s)) is lowered to v(s) − (1 + REPAIR_MARGIN)(v(s) − F(v)(s)) /
    (1 − μ_s) − 4 ulp, μ_s the mass nature's response puts on s itself (lowering v(s) by δ lowers F(v)(s) by
    μ_s δ, so this is the value that passes after its own change: Gauss–Seidel on the self-loop), with a
    margin relative to the deficit. Only
    the rows that see a lowered state are checked again (no other row's check can change); after
    REPAIR_ROUNDS rounds the failing states are set to 0, after twice that every live state. A last check
    over every row confirms the result (the bound reported is only ever one that passed it whole)."""
    is_target = np.zeros(n, dtype=bool)
    is_target[target] = True
    eta = ev.shift
    finite = np.isfinite(ev.steps)  # (a state never absorbed gets no candidate: 0)
    v = _shifted(ev.values, ev.steps, eta, is_target, ev.in_q & finite)
    self_entry = chain.col == chain.entry_row  # one row per state: row s is state s
    moved = np.zeros(n, dtype=bool)
    reset = np.zeros(n, dtype=bool)
    rounds = 0
    check = np.arange(n, dtype=np.int64)  # the states (= rows) to check: all, then those that see a change
    while True:
        rounds += 1
        # (a full check reads the chain itself: no copy of every row)
        sub, entries = (chain, np.arange(chain.col.size)) if check.size == n else chain.subset(check)
        g = greedy(sub, v)
        bound = min_lower(sub, v, g.lam)
        failing = (ev.in_q[check] & (v[check] > 0)) & (bound < v[check])
        fail = check[failing]
        if fail.size == 0:
            if check.size == n:
                break
            check = np.arange(n, dtype=np.int64)  # the confirming check over every row
            continue
        moved[fail] = True
        if rounds <= REPAIR_ROUNDS:
            mu = np.bincount(sub.entry_row, weights=np.where(self_entry[entries], g.p, 0.0), minlength=check.size)
            mu = np.minimum(mu[failing], 1.0 - 1e-12)
            deficit = (v[fail] - bound[failing]) / (1.0 - mu)
            # The margin is relative to the deficit (plus a few units of rounding), never η w: where states
            # are absorbed slowly (w up to 7e5 on a refined 2D product) a fixed η w lowers every failing state
            # by 1e-8 more than it needs each round, which fails its predecessors by more than their slack
            # (η ≈ 1e-14 per step) and creeps through the whole slow set to the give-up (938 states set to 0,
            # gap 1.0); a margin that shrinks with the deficit lets the lowering die out. Any rule is sound:
            # only the final check decides.
            v[fail] = np.clip(v[fail] - deficit * (1 + REPAIR_MARGIN) - 4 * np.spacing(v[fail]), 0.0, 1.0)
        elif rounds <= 2 * REPAIR_ROUNDS:
            v[fail] = 0.0
        else:  # give up on what is left: 0 is always a lower bound
            fail = np.flatnonzero(ev.in_q & (v > 0))
            v[fail] = 0.0
        reset[fail[v[fail] == 0.0]] = True
        changed = np.zeros(n, dtype=bool)
        changed[fail] = True
        sees = changed.copy()
        sees[chain.entry_row[changed[chain.col]]] = True
        check = np.flatnonzero(sees)
    return Certificate(v, eta, int(moved.sum()), int(reset.sum()), rounds)


def certify_strategy(chain: Rows, n: int, target: np.ndarray, fail: np.ndarray,
                     ev: Evaluation) -> tuple[Certificate, Certificate, np.ndarray]:
    """p̌ and p̂ of a strategy's chain: the certificate of P(F target) from its evaluation ``ev``, that of
    P(F fail) (evaluated here), and p̂ = 1 − the latter rounded up."""
    lower = certify_lower(chain, n, target, ev)
    # warm start: nature's order for P(F fail) is close to the reverse of its order for P(F target)
    ev_fail, _ = evaluate(chain, n, fail, 1.0 - lower.values)
    upper_fail = certify_lower(chain, n, fail, ev_fail)
    return lower, upper_fail, one_minus_up(upper_fail.values)


def check_lower_certificate(model_rows: Rows, n: int, target: np.ndarray, values: np.ndarray) -> bool:
    """Whether ``values`` passes the lower-bound certificate on a chain (one row per state): the check
    of :func:`certify_lower` without any repair. A vector above the true value anywhere must fail."""
    is_target = np.zeros(n, dtype=bool)
    is_target[target] = True
    in_q = reaches(model_rows, n, target) & ~is_target
    v = np.asarray(values, dtype=np.float64)
    if v.shape != (n,) or not np.all(np.isfinite(v)) or np.any((v < 0) | (v > 1)):
        return False
    if np.any(v[is_target] != 1.0) or np.any(v[~in_q & ~is_target] != 0.0):
        return False
    live = in_q & (v > 0)
    bound = min_lower(model_rows, v, greedy(model_rows, v).lam)
    return bool(np.all(bound[live] >= v[live]))


def check_optimum_certificate(full: Rows, row_group: np.ndarray, n: int, target: np.ndarray, values: np.ndarray,
                              p: np.ndarray | None = None) -> bool:
    """Whether ``values`` passes the upper-bound certificate of the robust optimum (a pre-fixed point of B,
    checked with the float-sound upper bound from the distributions ``p``, by default nature's greedy
    response to ``values``), without any repair. A vector below the optimum anywhere must fail."""
    u = np.asarray(values, dtype=np.float64)
    if u.shape != (n,) or not np.all(np.isfinite(u)) or np.any((u < 0) | (u > 1)) or np.any(u[target] != 1.0):
        return False
    if p is None:
        p = greedy(full, u).p
    top = np.maximum.reduceat(min_upper(full, u, p), row_group[:-1])
    is_target = np.zeros(n, dtype=bool)
    is_target[target] = True
    # absorbing states (every row a single self-loop): B(u) = u there exactly
    row_state = np.repeat(np.arange(n, dtype=np.int64), np.diff(row_group))
    self_loop = (full.length == 1) & (full.col[full.row_ptr[:-1]] == row_state)
    absorbing = np.bincount(row_state, weights=~self_loop, minlength=n) == 0
    return bool(np.all(is_target | absorbing | (u >= 1.0) | (top <= u)))


def tied_max_steps(full: Rows, row_group: np.ndarray, n: int, rows: np.ndarray, p: np.ndarray,
                   estimate: np.ndarray, fixed: np.ndarray, theta: float) -> np.ndarray:
    """H = the largest expected number of steps before a fixed state when, in every state, the controller
    may take any action *tied* with the best (one-step value within ``theta`` of ``estimate``), nature
    playing ``p``: H = 1 + max_{a tied} P_a H, by policy iteration from ``rows``. Infinite where the tied
    actions can avoid the fixed states forever (then no finite shift along H exists).

    Why: a pre-fixed point u = v + η h must satisfy p_a·u ≤ u(s) for *every* action, and a tied action
    (p_a·v ≈ v(s)) passes only if p_a·h ≤ h(s) − (rounding)/η. The strategy's own expected time h fails
    that wherever a tied action leads into slower states (plateaus of equal value); H passes it by
    construction (P_a H ≤ H − 1 for every tied a)."""
    row_state = np.repeat(np.arange(n, dtype=np.int64), np.diff(row_group))
    q = row_values(full, p, estimate)
    tied = q >= estimate[row_state] - theta
    tied[rows] = True
    current = np.asarray(rows, dtype=np.int64).copy()
    live = ~fixed
    h = np.zeros(n)
    solver: _LinearSolver | None = None
    for _ in range(MAX_STRATEGY_ITERATIONS):
        chain, entries = full.subset(current)
        exits = reaches(chain, n, np.flatnonzero(fixed)) & live
        if solver is None or not np.array_equal(solver.q, np.flatnonzero(exits)):
            solver = _LinearSolver(chain, n, exits)
        else:
            solver.retarget(chain)
        solver.set(p[entries])
        h = np.zeros(n)
        h[exits] = np.maximum(solver.solve(np.ones(int(exits.sum())), tol=1e-8), 1.0)
        h[live & ~exits] = np.inf
        huge = np.where(np.isfinite(h), h, 1e300)
        val = np.where(tied, row_values(full, p, huge), -np.inf)
        best = np.maximum.reduceat(val, row_group[:-1])
        is_best = val >= best[row_state]
        first_best = np.full(n, -1, dtype=np.int64)
        hit = np.flatnonzero(is_best)[::-1]
        first_best[row_state[hit]] = hit
        switch = live & np.isfinite(h) & (best > val[current] * (1 + 1e-9) + 1e-9)
        if not switch.any():
            break
        current = np.where(switch, first_best, current)
    return h


def certify_optimum_upper(full: Rows, row_group: np.ndarray, n: int, target: np.ndarray, zero: np.ndarray,
                          estimate: np.ndarray, steps: np.ndarray, p: np.ndarray, eta: float,
                          rows: np.ndarray | None = None) -> Certificate:
    """A certified upper bound u ≥ V* of the robust optimum max_σ min_ν P(F target) (module docstring).
    ``p``: a distribution in the box of every row of ``full`` (nature's greedy response to ``estimate``);
    ``zero``: absorbing states that never reach the target (u = 0 is a pre-fixed point there); ``steps``:
    the strategy ``rows``'s expected steps. The candidate v + η·steps first; where its repair leaves states
    at 1 (tied actions into slower states), also v + η·H with H of :func:`tied_max_steps`, and the minimum."""
    is_target = np.zeros(n, dtype=bool)
    is_target[target] = True
    fixed = is_target.copy()
    fixed[zero] = True
    row_state = np.repeat(np.arange(n, dtype=np.int64), np.diff(row_group))
    # nature's mass on each row's own state: raising u(s) by δ raises that row's value by (self mass)·δ, so a
    # repair that is to hold after it must raise by (excess)/(1 − self mass) (Gauss–Seidel on the self-loop)
    loop = full.col == row_state[full.entry_row]
    self_mass = np.minimum(np.bincount(full.entry_row, weights=np.where(loop, p, 0.0), minlength=full.n_rows),
                           1.0 - 1e-12)

    def attempt(direction: np.ndarray) -> tuple[np.ndarray, int, int]:
        """The candidate v + η·direction, repaired until it passes (at worst by setting states to 1)."""
        finite = np.where(np.isfinite(direction), direction, 0.0)
        u = np.clip(estimate + eta * np.maximum(finite, 1.0), 0.0, 1.0)
        u[~np.isfinite(direction)] = 1.0
        u[is_target], u[zero] = 1.0, 0.0
        moved = np.zeros(n, dtype=bool)
        rounds = 0
        check = np.arange(full.n_rows, dtype=np.int64)  # rows to check: all, then those that see a raised state
        while check.size:
            rounds += 1
            sub, entries = full.subset(check)
            row_top = min_upper(sub, u, p[entries])
            top = np.full(n, -np.inf)
            np.maximum.at(top, row_state[check], row_top)
            fail = ~fixed & (u < 1.0) & (top > u)
            if not fail.any():
                break
            moved |= fail
            if rounds <= UPPER_REPAIR_ROUNDS:  # to the certified one-step value, the self-loop's share included
                worst = row_top >= top[row_state[check]]
                stay = np.zeros(n)
                np.maximum.at(stay, row_state[check][worst], self_mass[check][worst])
                raise_by = (top[fail] - u[fail]) / (1.0 - stay[fail])
                # The margin is relative to the excess (and a few units of rounding), never η h: in a near
                # end component of tied actions (e.g. a plateau of equal values that leaks 1e-10 a step) a
                # fixed margin raises every failing state by as much again each round, which fails its
                # predecessors by that much more than their slack (v(s) − p_a·v ≈ 1e-13 there) and creeps
                # to the give-up (the pinned task: 308 states at 1, gap 0.996); a margin that shrinks with
                # the excess lets the raises die out (gap 7e-8 there). Any rule is sound: the check decides.
                u[fail] = np.minimum(1.0, u[fail] + raise_by * (1 + REPAIR_MARGIN) + 4 * np.spacing(u[fail]))
            else:  # give up on what is left: 1 is always an upper bound
                u[fail] = 1.0
            # a row's check can change only if one of its successors (or its own state) was raised
            sees = np.zeros(full.n_rows, dtype=bool)
            sees[full.entry_row[fail[full.col]]] = True
            sees |= fail[row_state]
            check = np.flatnonzero(sees)
        return u, int(moved.sum()), rounds

    u, moved, rounds = attempt(steps)
    if rows is not None and np.any(~fixed & (u >= 1.0) & (estimate < 1.0 - 1e-9)):
        # The minimum of two pre-fixed points is one (B is monotone: B(min(u, u')) ≤ min(B u, B u')).
        tied_steps = tied_max_steps(full, row_group, n, rows, p, estimate, fixed, theta=max(10.0 * eta, 1e-12))
        other, moved_other, more = attempt(np.maximum(tied_steps, np.where(np.isfinite(steps), steps, np.inf)))
        u, moved, rounds = np.minimum(u, other), max(moved, moved_other), rounds + more
    return Certificate(u, eta, moved, int(np.sum(~fixed & (u >= 1.0) & (estimate < 1.0 - 1e-9))), rounds)


def improve(full: Rows, row_group: np.ndarray, rows: np.ndarray, values: np.ndarray,
            previous_p: np.ndarray | None = None,
            tolerance: float = SWITCH_TOLERANCE) -> tuple[np.ndarray, int, np.ndarray, float]:
    """One round of strategy improvement: each state takes its best row under nature's greedy response to
    ``values`` where that row beats the current one by more than ``tolerance``. Returns the new rows, the
    number of states switched, for every row a distribution in its box that is nature's greedy response to
    ``values`` wherever the row could compete (reused by the p* check), and the largest one-step gain
    max_s (max_a Q_a(v)(s) − v(s)) (how far v is from a fixed point of B; the p* candidate's margin).

    ``previous_p``: distributions in the boxes from an earlier round. As min_p p·v ≤ p̃·v for any p̃ of the
    box, a row with p̃·v ≤ v(s) + tolerance cannot be a switch, and only the other rows are resolved anew
    (a heuristic saving: the decision is the same as resolving all rows, up to rounding).

    Monotone (exact values V_σ of the current σ, σ' the new strategy): V_σ ≤ F_σ'(V_σ), with strict
    inequality exactly at the switched states. Outside Q' (states that cannot reach the target under σ')
    V_σ = 0: otherwise its maximum m > 0 over that closed set is attained at a state whose successors all
    have value m (F_σ'(V_σ) ≥ V_σ and every successor carries mass), so a closed set with value m exists on
    which no state switched (a switched state would have F_σ'(V_σ) > m), i.e. closed under σ with V_σ = m
    > 0 and no path to the target: impossible. So F_σ'^k(V_σ) increases to a fixed point of F_σ', which is
    unique on Q' (the argument of :func:`certify_lower`), i.e. V_σ ≤ V_σ'."""
    n = row_group.shape[0] - 1
    row_state = np.repeat(np.arange(n, dtype=np.int64), np.diff(row_group))
    if previous_p is None:
        p = greedy(full, values).p
        q = row_values(full, p, values)
    else:
        p = previous_p.copy()
        q = row_values(full, p, values)
        candidate = q > values[row_state] + tolerance
        candidate[rows] = True  # the current rows: their value is the reference
        pick = np.flatnonzero(candidate)
        sub, entries = full.subset(pick)
        g = greedy(sub, values)
        p[entries] = g.p
        q[pick] = row_values(sub, g.p, values)
    best = np.maximum.reduceat(q, row_group[:-1])
    # the first row attaining the best value of its state
    is_best = q >= best[row_state]
    first_best = np.full(n, -1, dtype=np.int64)
    hit = np.flatnonzero(is_best)[::-1]
    first_best[row_state[hit]] = hit
    switch = best > q[rows] + tolerance
    new_rows = np.where(switch, first_best, rows)
    return new_rows, int(switch.sum()), p, float(np.max(best - values, initial=0.0))


@dataclass(frozen=True)
class EngineResult:
    rows: np.ndarray  # the final strategy (one row per state)
    p_lo: np.ndarray  # certified lower bound of min over nature of P(F target)
    p_hi: np.ndarray  # certified upper bound of max over nature of P(F target ∪ optimistic states)
    p_star: np.ndarray  # certified upper bound of the robust optimum
    strategy_iterations: int
    switched: int  # states that changed action, all rounds together
    lower: Certificate
    upper: Certificate
    optimum: Certificate
    timings: dict[str, float]


def certified_synthesis(full: Rows, row_group: np.ndarray, n: int, start_rows: np.ndarray, target: np.ndarray,
                        fail: np.ndarray, zero: np.ndarray, guess: np.ndarray | None = None,
                        say: Progress | None = None, fix_rows: Callable[[np.ndarray, np.ndarray], np.ndarray] | None
                        = None, improve_strategy: bool = True) -> EngineResult:
    """Improve ``start_rows`` (Storm's strategy) to a strategy no action improves by more than
    SWITCH_TOLERANCE (or, with ``improve_strategy`` False, keep it), then certify p̌ (target),
    p̂ = 1 − (lower bound of P(F fail)) and p* ≥ V*.

    ``zero``: absorbing states of value 0 for the target (the failures of p̌); ``fail``: the failures of
    p̂ (the states counted as success for p̂, e.g. "truncated", are the others). ``fix_rows(rows, p_star)``,
    if given, may change the final strategy where the optimum is known to be small (the "lowest" rule);
    the changed strategy is evaluated and certified again."""
    say = say or (lambda _msg: None)
    if full.lo.size and float(full.lo.min()) <= 0.0:
        raise ImdpError("certified synthesis needs every lower bound > 0 (lump zero lower bounds first)")
    t = {"improve": 0.0, "certify": 0.0, "optimum": 0.0}
    rows = np.asarray(start_rows, dtype=np.int64)
    values = guess
    solver = None
    p_all: np.ndarray | None = None
    switched = 0
    iterations = 0
    t0 = time.perf_counter()
    while True:
        iterations += 1
        chain = induced_rows(full, rows)
        ev, solver = evaluate(chain, n, target, values, solver)
        new_rows, k, p_all, gain = improve(full, row_group, rows, ev.values, p_all)
        if not improve_strategy:  # Storm's strategy as it is (the round above only measured the gain)
            break
        say(f"strategy iteration {iterations}: {ev.iterations} nature rounds, {k} states improved")
        values = ev.values
        if k == 0 or iterations >= MAX_STRATEGY_ITERATIONS:
            break
        switched += k
        rows = new_rows
    t1 = time.perf_counter()
    t["improve"] = t1 - t0
    # u = v + η h must absorb the residual of v and the one-step gain left to the other actions
    eta = ev.shift + 2.0 * max(gain, 0.0)
    optimum = certify_optimum_upper(full, row_group, n, target, zero, ev.values, ev.steps, p_all, eta, rows)
    t2 = time.perf_counter()
    t["optimum"] = t2 - t1
    if fix_rows is not None:
        fixed = fix_rows(rows, optimum.values)
        if np.any(fixed != rows):
            rows = fixed
            chain = induced_rows(full, rows)
            ev, solver = evaluate(chain, n, target, ev.values, solver)
    lower, upper_fail, p_hi = certify_strategy(chain, n, target, fail, ev)
    say(f"p_lo, p_hi certified (shift {lower.shift:.1e}, {lower.repaired} states lowered by the check); "
        f"p* certified ({optimum.repaired} states raised by the check)")
    t["certify"] = time.perf_counter() - t2
    return EngineResult(rows, lower.values, p_hi, optimum.values, iterations, switched, lower, upper_fail, optimum, t)
