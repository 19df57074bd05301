"""The certified synthesis engine (synthesis/bellman.py, synthesis/certified.py): row bounds against exact
arithmetic, the certificates against deliberately wrong vectors, and p̌ ≤ exact robust value ≤ p* against an
independent exact solver (fractions, every strategy and every vertex of nature's polytopes enumerated).

Also the certified lower bounds of min-over-nature reachability by policy iteration (synthesis/reference.py),
and both synthesis engines sound on random products."""

from __future__ import annotations

import dataclasses
import itertools
import shutil
from fractions import Fraction

import numpy as np
import pytest

from dkl2prism.errors import ImdpError
from dkl2prism.imdp import IMDP, SINK_ACTION
from dkl2prism.spec.product import N_SINKS, Product
from dkl2prism.synthesis import evaluate_strategy, synthesize
from dkl2prism.synthesis.bellman import Rows, greedy, min_lower, min_upper, one_minus_up
from dkl2prism.synthesis.certified import (
    certify_lower,
    check_lower_certificate,
    check_optimum_certificate,
    evaluate,
    induced_rows,
)
from dkl2prism.synthesis.reference import (
    certified_min_reachability,
    greedy_distribution,
    reachability,
    resolve_rows,
)


def product_from_rows(live_rows: list[list[dict[int, tuple[float, float]]]]) -> Product:
    """A Product by hand: sinks 0..3 (accept, reject, outside, truncated), then one live state per entry of
    ``live_rows``, each a list of rows {successor: (lo, hi)} (one per action)."""
    n_live = len(live_rows)
    n = N_SINKS + n_live
    row_group, row_action, row_ptr, col, lo, hi = [0], [], [0], [], [], []
    for s in range(N_SINKS):
        row_action.append(SINK_ACTION)
        col.append(s)
        lo.append(1.0)
        hi.append(1.0)
        row_ptr.append(len(col))
        row_group.append(len(row_action))
    n_actions = max(len(r) for r in live_rows)
    for rows in live_rows:
        for a, succ in enumerate(rows):
            row_action.append(a)
            for t in sorted(succ):
                col.append(t)
                lo.append(succ[t][0])
                hi.append(succ[t][1])
            row_ptr.append(len(col))
        row_group.append(len(row_action))
    return Product(
        n_states=n, action_names=tuple(f"u{a}" for a in range(n_actions)), row_group=np.array(row_group),
        row_action=np.array(row_action), row_ptr=np.array(row_ptr), col=np.array(col), lo=np.array(lo),
        hi=np.array(hi), pair_cell=np.concatenate([np.full(N_SINKS, -1), np.arange(n_live)]),
        pair_dfa=np.concatenate([np.full(N_SINKS, -1), np.zeros(n_live, dtype=np.int64)]),
        initial_state_of_cell=np.arange(N_SINKS, n), n_cells=n_live, n_dfa_states=1, dfa_propositions=(),
    )


def random_row(rng: np.random.Generator, succ: np.ndarray, tiny: bool) -> dict[int, tuple[float, float]]:
    p = rng.dirichlet(np.ones(succ.size))
    lo = p * rng.uniform(0.2, 1.0, succ.size)
    hi = np.minimum(1.0, p * rng.uniform(1.0, 2.0, succ.size) + 1e-3)
    if tiny:  # a leak with a lower bound down at 1e-300
        lo[-1] = 10.0 ** -rng.integers(20, 301)
    return {int(t): (float(a), float(b)) for t, a, b in zip(succ, lo, hi)}


def random_product(seed: int, n_live: int = 3, n_actions: int = 2) -> Product:
    """Tiny products with self-loops, cycles between live states (end components but for tiny leaks), states
    that cannot reach the target, and lower bounds down to 1e-300."""
    rng = np.random.default_rng(seed)
    live = np.arange(N_SINKS, N_SINKS + n_live)
    rows = []
    dead = int(rng.integers(0, n_live)) if seed % 3 == 0 else -1  # a live state that never reaches accept
    for i in range(n_live):
        state_rows = []
        for _ in range(n_actions):
            others = rng.choice(live, size=int(rng.integers(1, 3)), replace=False)
            exits = [0, 2] if i != dead else [1, 2]
            if i == dead:
                others = np.array([live[i]])
            succ = np.unique(np.concatenate([others, rng.choice(exits, size=1)]))
            state_rows.append(random_row(rng, succ, tiny=bool(rng.random() < 0.4)))
        rows.append(state_rows)
    return product_from_rows(rows)


def exact_vertices(lo: list[Fraction], hi: list[Fraction]) -> list[tuple[Fraction, ...]]:
    """Every vertex of {lo ≤ p ≤ hi, Σ p = 1}: the greedy fill for every order of the entries."""
    out = set()
    for order in itertools.permutations(range(len(lo))):
        p = list(lo)
        rest = 1 - sum(lo)
        for j in order:
            add = min(rest, hi[j] - lo[j])
            p[j] += add
            rest -= add
        out.add(tuple(p))
    return sorted(out)


def exact_reach(n: int, dist: dict[int, dict[int, Fraction]], target: int) -> list[Fraction]:
    """Exact P(F target) of a Markov chain (Fractions): 0 where the target is unreachable, else the solve."""
    reach = {target}
    changed = True
    while changed:
        changed = False
        for s, row in dist.items():
            if s not in reach and any(p > 0 and t in reach for t, p in row.items()):
                reach.add(s)
                changed = True
    unknown = [s for s in range(n) if s in reach and s != target and s in dist]
    index = {s: i for i, s in enumerate(unknown)}
    m = len(unknown)
    a = [[Fraction(0)] * m + [Fraction(0)] for _ in range(m)]
    for s in unknown:
        i = index[s]
        a[i][i] += 1
        for t, p in dist[s].items():
            if t == target:
                a[i][m] += p
            elif t in index:
                a[i][index[t]] -= p
    for c in range(m):  # Gauss–Jordan (the matrix is non-singular on the reaching states)
        piv = next(r for r in range(c, m) if a[r][c] != 0)
        a[c], a[piv] = a[piv], a[c]
        a[c] = [x / a[c][c] for x in a[c]]
        for r in range(m):
            if r != c and a[r][c] != 0:
                f = a[r][c]
                a[r] = [x - f * y for x, y in zip(a[r], a[c])]
    value = [Fraction(0)] * n
    value[target] = Fraction(1)
    for s in unknown:
        value[s] = a[index[s]][m]
    return value


def exact_robust(product: Product) -> tuple[list[Fraction], dict[tuple[int, ...], list[Fraction]]]:
    """max over memoryless strategies of min over nature's vertex policies of P(F accept), exactly, per
    state; and each strategy's own min (memoryless deterministic choices suffice for both players)."""
    live = list(range(N_SINKS, product.n_states))
    rows_of = {s: list(range(product.row_group[s], product.row_group[s + 1])) for s in live}
    verts = {}
    for r in range(product.n_rows):
        a, b = product.row_ptr[r], product.row_ptr[r + 1]
        lo = [Fraction(float(x)) for x in product.lo[a:b]]
        hi = [Fraction(float(x)) for x in product.hi[a:b]]
        verts[r] = [dict(zip(product.col[a:b].tolist(), v)) for v in exact_vertices(lo, hi)]
    per_strategy = {}
    best = [Fraction(0)] * product.n_states
    for choice in itertools.product(*(rows_of[s] for s in live)):
        worst = None
        for nature in itertools.product(*(verts[r] for r in choice)):
            dist = dict(zip(live, nature))
            v = exact_reach(product.n_states, dist, 0)
            worst = v if worst is None else [min(x, y) for x, y in zip(worst, v)]
        assert worst is not None
        per_strategy[choice] = worst
        best = [max(x, y) for x, y in zip(best, worst)]
    best[0] = Fraction(1)
    return best, per_strategy


# -- row bounds ----------------------------------------------------------------------------------------


def test_row_bounds_bracket_the_exact_minimum():
    rng = np.random.default_rng(0)
    for _ in range(200):
        k = int(rng.integers(1, 7))
        p = rng.dirichlet(np.ones(k))
        lo = p * rng.uniform(0.0, 1.0, k)
        hi = np.minimum(1.0, p * rng.uniform(1.0, 3.0, k) + rng.uniform(0, 1e-3))
        if rng.random() < 0.3:
            lo[0] = 1e-300
        values = rng.random(k) * (rng.random(k) < 0.8)
        rows = Rows.of(type("M", (), {"row_ptr": np.array([0, k]), "col": np.arange(k), "lo": lo, "hi": hi})())
        g = greedy(rows, values)
        lower = min_lower(rows, values, g.lam)[0]
        upper = min_upper(rows, values, g.p)[0]
        exact = min(sum(Fraction(float(x)) * Fraction(float(y)) for x, y in zip(v, values))
                    for v in exact_vertices([Fraction(float(x)) for x in lo], [Fraction(float(x)) for x in hi]))
        assert Fraction(float(lower)) <= exact <= Fraction(float(upper))
        assert upper - lower < 1e-13  # tight at the greedy's breakpoint
        # any λ gives a lower bound (weak duality), the greedy's the best
        for lam in rng.random(3):
            assert Fraction(float(min_lower(rows, values, np.array([lam]))[0])) <= exact


def test_one_minus_up_is_an_upper_bound():
    x = np.array([0.0, 1e-17, 0.1, 0.3, 0.5, 0.7, 1.0, 0.123456789])
    up = one_minus_up(x)
    assert all(Fraction(float(u)) >= 1 - Fraction(float(v)) for u, v in zip(up, x))
    assert up[-2] == 0.0 and up[0] == 1.0


def test_rows_that_admit_no_distribution_or_are_not_numbers_are_refused():
    bad_sum = product_from_rows([[{0: (0.6, 0.7), 1: (0.5, 0.6)}]])  # Σ lo = 1.1
    with pytest.raises(ImdpError, match="admits no distribution"):
        synthesize(bad_sum)
    short = product_from_rows([[{0: (0.1, 0.4), 1: (0.1, 0.5)}]])  # Σ hi = 0.9
    with pytest.raises(ImdpError, match="admits no distribution"):
        synthesize(short)
    nan = product_from_rows([[{0: (float("nan"), 0.7), 1: (0.3, 1.0)}]])
    with pytest.raises(ImdpError, match="not a number|sub-interval"):
        synthesize(nan)
    # decided exactly: Σ lo = 1 exactly in floating point but not in reals would be refused; 1 − 2^-53 passes
    fine = product_from_rows([[{0: (0.5, 0.5), 1: (0.5 - 2.0 ** -54, 0.5)}]])
    assert synthesize(fine).certified


# -- certificates --------------------------------------------------------------------------------------


def three_state_chain() -> Product:
    """One live state: self-loop 0.997, accept 0.001, outside 0.002 (point intervals): P(F accept) = 1/3.
    Value iteration from below creeps (Storm: 0.33300 at precision 1e-6, 0.001 at 1e-2)."""
    return product_from_rows([[{0: (0.001, 0.001), 2: (0.002, 0.002), 4: (0.997, 0.997)}]])


def test_the_creeping_chain_reads_one_third():
    result = synthesize(three_state_chain())
    third = Fraction(1, 3)
    value = Fraction(float(result.p_lo[4]))
    assert value <= third and third - value < Fraction(1, 10**9)
    assert Fraction(float(result.p_star[4])) >= third - Fraction(1, 10**15)  # float rows: 1/3 within rounding
    assert result.certified and result.record()["optimality_gap_max"] < 1e-9


def test_a_wrong_value_vector_fails_the_certificates():
    product = random_product(4, n_live=3)
    full = Rows.of(product)
    n = product.n_states
    result = synthesize(product)
    rows = product.row_group[:-1].copy()
    for s in range(N_SINKS, n):  # the strategy's rows
        group = np.arange(product.row_group[s], product.row_group[s + 1])
        rows[s] = group[product.row_action[group] == result.strategy[s]][0]
    chain = induced_rows(full, rows)
    assert check_lower_certificate(chain, n, np.array([0]), result.p_lo)
    assert check_optimum_certificate(full, product.row_group, n, np.array([0]), result.p_star)
    live = np.flatnonzero(result.p_lo > 1e-6)
    live = live[live >= N_SINKS]
    assert live.size
    for s in live:
        too_high = result.p_lo.copy()
        too_high[s] = min(1.0, result.p_star[s] + 1e-3)
        assert not check_lower_certificate(chain, n, np.array([0]), too_high)
        too_low = result.p_star.copy()
        too_low[s] = max(0.0, result.p_lo[s] - 1e-3)
        assert not check_optimum_certificate(full, product.row_group, n, np.array([0]), too_low)


@pytest.mark.parametrize("seed", range(12))
def test_bracket_against_an_independent_exact_solver(seed):
    """p̌ ≤ exact value of the returned strategy ≤ exact robust optimum ≤ p*, p̂ ≥ the strategy's optimistic
    value; the engine's strategy is optimal up to the gap."""
    product = random_product(seed)
    result = synthesize(product)
    optimum, per_strategy = exact_robust(product)
    live = list(range(N_SINKS, product.n_states))
    choice = []
    for s in live:
        group = range(product.row_group[s], product.row_group[s + 1])
        choice.append(next(r for r in group if product.row_action[r] == result.strategy[s]))
    value = per_strategy[tuple(choice)]
    for s in live:
        assert Fraction(float(result.p_lo[s])) <= value[s] <= optimum[s] <= Fraction(float(result.p_star[s]))
        assert optimum[s] - Fraction(float(result.p_lo[s])) < Fraction(1, 10**6)
    # p̂: 1 − min P(F fail) ≥ max P(F accept ∪ truncated), checked by a converged reference
    rows = np.array([product.row_group[s] for s in range(N_SINKS)] + choice)
    no_fail = 1 - reachability(product, product.fail_states, nature="min", strategy_rows=rows, tol=1e-15).values
    assert np.all(result.p_hi >= no_fail - 1e-12)


@pytest.mark.skipif(shutil.which("mona") is None, reason="mona is not installed")
def test_storm_at_tight_precision_agrees():
    from dkl2prism.spec import build_product, ltlf_to_dfa
    from dkl2prism.synthesis import storm
    from tests.synthesis.test_storm import random_imdp

    imdp = random_imdp(300, 3, 8, 2, width=0.9)
    product = build_product(imdp, ltlf_to_dfa("G(!b) & F(a) & F(c)", imdp.propositions))
    result = synthesize(product)
    model = storm.build_storm_model(product.row_group, product.row_ptr, product.col, product.lo, product.hi,
                                    storm.product_labels(product))
    storm_values, _ = storm.check_reachability(model, "accept", "ROBUST", 1e-10)
    assert np.all(result.p_star >= storm_values - 1e-12)  # Storm iterates from below: never above the optimum
    assert np.max(np.abs(result.p_lo - storm_values)) < 1e-6
    assert result.record()["optimality_gap_max"] < 1e-6


def test_evaluation_and_certificate_on_a_fixed_strategy_with_ties():
    """Two successors of equal value but different expected times: the shift must follow nature's
    preference among them, or the check fails on the tie (evaluate's shift direction)."""
    product = product_from_rows([
        [{0: (0.1, 0.2), 5: (0.3, 0.6), 6: (0.3, 0.6)}],
        [{0: (0.5, 0.5), 2: (0.5, 0.5)}],
        [{0: (0.05, 0.05), 2: (0.05, 0.05), 6: (0.9, 0.9)}],
    ])
    full = Rows.of(product)
    chain = induced_rows(full, product.row_group[:-1])
    ev, _ = evaluate(chain, product.n_states, np.array([0]))
    assert ev.values[5] == pytest.approx(0.5) and ev.values[6] == pytest.approx(0.5)
    cert = certify_lower(chain, product.n_states, np.array([0]), ev)
    assert cert.repaired == 0 and cert.values[4] == pytest.approx(0.1 + 0.9 * 0.5, abs=1e-9)


def slow_chain() -> Product:
    """One state that leaves itself with probability ~3e-8 per step (expected ~3e7 steps): to accept
    with [1e-8, 2e-8], to reject with [1e-8, 2e-8], the rest stays. Nature's worst case sends 1e-8 to
    accept and 2e-8 to reject, so min P(F accept) = a / (a + r) with a, r the float bounds (≈ 1/3)."""
    return product_from_rows([[{0: (1e-8, 2e-8), 1: (1e-8, 2e-8), 4: (1.0 - 4e-8, 1.0 - 2e-8)}]])


def test_a_slowly_absorbed_state_is_certified_tightly():
    """The certificate gives up η·w at a state with w expected steps: η must sit at the rounding level of
    the check (not a fixed 1e-13) and the estimate must be solved to it, or 3e7 steps cost ~1e-5."""
    product = slow_chain()
    exact = Fraction(1e-8) / (Fraction(1e-8) + Fraction(2e-8))
    result = synthesize(product)
    lo = Fraction(float(result.p_lo[4]))
    assert lo <= exact and exact - lo < Fraction(1, 10**6)
    assert Fraction(float(result.p_star[4])) >= exact
    p_lo, _ = evaluate_strategy(product, result.strategy)  # from scratch, no warm start: the same bound
    assert p_lo[4] == pytest.approx(float(result.p_lo[4]), abs=1e-9)


def test_the_lower_repair_accounts_for_self_loops():
    """A value 1e-6 too high at a state with a 0.9 self-loop: lowering it to its one-step value gains only
    10 % per round (the old repair ran out of rounds and set it to 0); dividing the deficit by 1 − 0.9
    repairs it in one round, to just below the exact value 1/2."""
    product = product_from_rows([[{0: (0.05, 0.05), 1: (0.05, 0.05), 4: (0.9, 0.9)}]])
    full = Rows.of(product)
    n = product.n_states
    chain = induced_rows(full, product.row_group[:-1])
    ev, _ = evaluate(chain, n, np.array([0]))
    assert ev.values[4] == pytest.approx(0.5, abs=1e-12)
    wrong = ev.values.copy()
    wrong[4] = 0.5 + 1e-6
    cert = certify_lower(chain, n, np.array([0]), dataclasses.replace(ev, values=wrong))
    assert cert.repaired == 1 and cert.reset == 0 and cert.rounds <= 3
    assert 0.5 - 1e-9 < cert.values[4] <= 0.5
    assert check_lower_certificate(chain, n, np.array([0]), cert.values)


def leaky_plateau(m: int = 20, eps: float = 1e-12) -> Product:
    """A plateau of m states P_1..P_m (4 + i) of nearly equal value in front of a bottleneck B (4: accept
    1/4, reject 3/4): "toward" (u0) moves to P_{i−1} (P_1 to B), "away" (u1) to P_{i+1} (P_m stays), both
    leaking [ε, 2ε] to outside, so the plateau is an end component of the away actions but for the leak and
    "away" loses only ≈ ε/2 against "toward". Apart from it, a slowly absorbed state G whose better action
    (u1: a self-loop [0.98, 0.99], accept just above reject) has a Bellman residual that sets the global
    margin η of the p* candidate far above that loss: the candidate fails along the plateau, where the
    tied away-actions lead to states with more expected steps (the pinned task's gap 0.996)."""
    rows: list[list[dict[int, tuple[float, float]]]] = [[{0: (0.25, 0.25), 1: (0.75, 0.75)}]]
    for i in range(m):
        s = 5 + i
        prev, nxt = (4 if i == 0 else s - 1), min(s + 1, 4 + m)
        rows.append([{prev: (1 - 2 * eps, 1 - eps), 2: (eps, 2 * eps)},
                     {nxt: (1 - 2 * eps, 1 - eps), 2: (eps, 2 * eps)}])
    g = 5 + m
    rows.append([{0: (0.5, 0.5), 1: (0.5, 0.5)},
                 {0: (0.0050000000005, 0.006), 1: (0.004, 0.0049999999995), g: (0.98, 0.99)}])
    return product_from_rows(rows)


def leaky_plateau_optimum(product: Product, m: int) -> list[Fraction]:
    """The exact robust optimum of :func:`leaky_plateau` at B, P_1..P_m and G (Fractions of the float
    bounds): "toward" is optimal on the plateau (away only delays, and every step leaks), so
    V(P_i) = 1/4 q^i with q nature's least mass on the predecessor; V(G) = the larger of 1/2 and
    min over the vertices of its self-looping row of p_accept / (1 − p_self)."""
    def vertices(r: int) -> list[dict[int, Fraction]]:
        a, b = product.row_ptr[r], product.row_ptr[r + 1]
        lo = [Fraction(float(x)) for x in product.lo[a:b]]
        hi = [Fraction(float(x)) for x in product.hi[a:b]]
        return [dict(zip(product.col[a:b].tolist(), v)) for v in exact_vertices(lo, hi)]

    q = min(v[4] for v in vertices(int(product.row_group[5])))  # P_1's toward row: mass on B
    values = [Fraction(1, 4) * q ** i for i in range(m + 1)]
    g = 5 + m
    slow = min(v[0] / (1 - v[g]) for v in vertices(int(product.row_group[g]) + 1))
    return [*values, max(Fraction(1, 2), slow)]


def test_a_leaky_plateau_keeps_a_tight_optimum_bound():
    """p* in a near end component of tied actions: the upper repair used to add η·h to every failing state
    each round, which failed its predecessors again by more than their slack, crept for 200 rounds and gave
    up at 1 (p* = 1 on the plateau, gap 0.75). Now p̌ ≤ exact ≤ p* with p* − p̌ < 1e-6 everywhere, no state
    set to 1, and Storm at a tight precision and the reference solver agree."""
    from dkl2prism.synthesis import storm

    m = 20
    product = leaky_plateau(m)
    result = synthesize(product)
    exact = leaky_plateau_optimum(product, m)
    live = list(range(N_SINKS, product.n_states))
    for s, value in zip(live, exact):
        assert Fraction(float(result.p_lo[s])) <= value <= Fraction(float(result.p_star[s]))
        assert float(result.p_star[s]) - float(result.p_lo[s]) < 1e-6
    record = result.record()
    assert record["certificate"]["states_set_to_one"] == 0 and record["optimality_gap_max"] < 1e-6
    assert check_optimum_certificate(Rows.of(product), product.row_group, product.n_states, np.array([0]),
                                     result.p_star)
    model = storm.build_storm_model(product.row_group, product.row_ptr, product.col, product.lo, product.hi,
                                    storm.product_labels(product))
    _rows, storm_values, _ = storm._storm_strategy(model, product, 1e-12)
    reference = reachability(product, [product.accept], tol=1e-15).values
    for other in (storm_values, reference):
        assert np.all(result.p_star[live] >= other[live] - 1e-12)
        assert np.max(np.abs(result.p_lo[live] - other[live])) < 1e-6


# ---------------------------------------------------------------------------------------------------
# Certified lower bounds of min-over-nature reachability by policy iteration (synthesis/reference.py)
# ---------------------------------------------------------------------------------------------------


def dtmc(rows: list[dict[int, tuple[float, float]]]) -> IMDP:
    """Interval DTMC from one {successor: (lo, hi)} per state; an empty dict is an absorbing self-loop."""
    n = len(rows)
    row_ptr, col, lo, hi = [0], [], [], []
    for s, succ in enumerate(rows):
        succ = succ or {s: (1.0, 1.0)}
        for t in sorted(succ):
            col.append(t)
            lo.append(succ[t][0])
            hi.append(succ[t][1])
        row_ptr.append(len(col))
    return IMDP(n_states=n, action_names=("u",), row_group=np.arange(n + 1), row_action=np.zeros(n, dtype=np.int64),
                row_ptr=np.array(row_ptr), col=np.array(col), lo=np.array(lo), hi=np.array(hi),
                propositions=(), labels=(), n_cells=n)


def random_dtmc(n: int, k: int, seed: int, exit_scale: float = 1.0) -> IMDP:
    """States 0 (goal) and 1 (fail) absorbing; every other state has k successors among all states, intervals
    around a random distribution whose mass on the two sinks is scaled by ``exit_scale``."""
    rng = np.random.default_rng(seed)
    rows: list[dict[int, tuple[float, float]]] = [{}, {}]
    for _ in range(2, n):
        succ = rng.choice(n, size=k, replace=False)
        p = rng.dirichlet(np.ones(k))
        p[succ < 2] *= exit_scale
        p /= p.sum()
        rows.append({int(t): (float(q * 0.7), float(min(1.0, q * 1.3 + 1e-3))) for t, q in zip(succ, p)})
    return dtmc(rows)


def test_storm_md_example_by_hand():
    """docs/model-checkers.md, the 3-state example:
    self-loop [0.9, 0.95], fail [0.02, 0.05], goal [0.03, 0.08]: min P(F goal) = 0.03 / 0.08."""
    m = dtmc([{0: (0.9, 0.95), 1: (0.02, 0.05), 2: (0.03, 0.08)}, {}, {}])
    r = certified_min_reachability(m, np.array([2]))
    assert r.certified
    assert 0.375 - 1e-7 <= r.values[0] <= 0.375
    assert r.values[1] == 0.0 and r.values[2] == 1.0


def test_slow_cycle_is_solved_exactly_where_value_iteration_crawls():
    """Exit mass ≈ 3e-5 per step: value iteration needs ~10⁵ steps, policy iteration two."""
    m = dtmc([{}, {}, {0: (1e-5, 2e-5), 1: (1e-5, 3e-5), 2: (0.4, 0.6), 3: (0.4, 0.6)},
              {0: (1e-5, 2e-5), 1: (1e-5, 3e-5), 2: (0.4, 0.6), 3: (0.4, 0.6)}])
    r = certified_min_reachability(m, np.array([0]))
    assert r.certified and r.iterations <= 5
    # nature: goal at its lower bound, fail at its upper bound in both states: 1e-5 / (1e-5 + 3e-5)
    assert 0.25 - 1e-3 <= r.values[2] <= 0.25 and r.values[3] <= 0.25
    assert r.max_expected_steps > 1e4  # the shift η·w is what the certificate costs here (≤ 1e-4)
    short = reachability(m, np.array([0]), strategy_rows=np.arange(4), tol=1e-6)
    assert short.values[2] < r.values[2] - 0.01  # value iteration from below stopped well below


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_dtmcs_below_a_converged_reference(seed):
    m = random_dtmc(300, 8, seed)
    target = np.array([0])
    r = certified_min_reachability(m, target)
    ref = reachability(m, target, strategy_rows=np.arange(m.n_states), tol=1e-15)
    assert r.certified
    # the reference converged from below to ~1e-14 of the value; the certified bound is below the value
    assert np.all(r.values <= ref.values + 1e-12)
    assert np.max(ref.values - r.values) < 1e-5  # the shift η·w


def test_a_wrong_solution_is_refused(monkeypatch):
    """If the linear solves return values above the fixed point, the check fails and only the trivial bound
    remains (the certificate, not the solver, carries soundness)."""
    import scipy.sparse.linalg as spla

    real = spla.spsolve
    monkeypatch.setattr(spla, "spsolve", lambda a, b: real(a, b) + 1e-3)
    m = random_dtmc(100, 6, 3)
    r = certified_min_reachability(m, np.array([0]))
    assert not r.certified
    np.testing.assert_array_equal(r.values, (np.arange(m.n_states) == 0).astype(float))


def test_greedy_distribution_matches_the_reference_operator():
    m = random_dtmc(200, 7, 5)
    rng = np.random.default_rng(0)
    v = rng.random(m.n_states)
    for nature in ("min", "max"):
        p = greedy_distribution(m, v, nature)
        assert np.all(p >= m.lo - 1e-15) and np.all(p <= m.hi + 1e-15)
        np.testing.assert_allclose(np.add.reduceat(p, m.row_ptr[:-1]), 1.0, atol=1e-12)
        row_value = np.add.reduceat(p * v[m.col], m.row_ptr[:-1])
        np.testing.assert_allclose(row_value, resolve_rows(m, v, nature), atol=1e-12)


def test_refuses_zero_lower_bounds_and_choices():
    with pytest.raises(ImdpError, match="lower bound > 0"):
        certified_min_reachability(dtmc([{0: (0.0, 0.5), 1: (0.5, 1.0)}, {}]), np.array([1]))
    two_rows = IMDP(n_states=2, action_names=("a", "b"), row_group=np.array([0, 2, 3]),
                    row_action=np.array([0, 1, SINK_ACTION]), row_ptr=np.array([0, 1, 2, 3]),
                    col=np.array([1, 1, 1]), lo=np.ones(3), hi=np.ones(3), propositions=(), labels=(), n_cells=1)
    with pytest.raises(ImdpError, match="one row per state"):
        certified_min_reachability(two_rows, np.array([1]))


@pytest.mark.skipif(__import__("shutil").which("mona") is None, reason="mona is not installed")
@pytest.mark.parametrize("seed", [0, 1])
def test_synthesis_certified_and_storm_engines_are_both_sound(seed):
    """Both engines (Storm's strategy improved, Storm's strategy kept): p̌ and p̂ on the right side of a
    converged reference, p* above the optimum; the improved strategy is at least as good and near-optimal."""
    from dkl2prism.spec import build_product, ltlf_to_dfa
    from dkl2prism.synthesis.storm import strategy_rows, synthesize

    rng = np.random.default_rng(seed)
    n_cells, n_actions = 120, 3
    outside, truncated = n_cells, n_cells + 1
    row_ptr, col, lo, hi = [0], [], [], []
    for c in range(n_cells):
        for _ in range(n_actions):
            succ = np.unique(np.clip(c + rng.integers(-6, 7, 6), 0, n_cells - 1))
            succ = np.append(succ, outside)
            p = rng.dirichlet(np.ones(succ.size))
            for t, q in zip(succ, p):
                col.append(int(t))
                lo.append(float(q * 0.6))
                hi.append(float(min(1.0, q * 1.4 + 1e-3)))
            row_ptr.append(len(col))
    for s in (outside, truncated):
        col.append(s)
        lo.append(1.0)
        hi.append(1.0)
        row_ptr.append(len(col))
    imdp = IMDP(
        n_states=n_cells + 2, action_names=("u0", "u1", "u2"),
        row_group=np.concatenate([np.arange(0, n_cells * n_actions + 1, n_actions),
                                  [n_cells * n_actions + 1, n_cells * n_actions + 2]]),
        row_action=np.concatenate([np.tile(np.arange(n_actions), n_cells), [SINK_ACTION, SINK_ACTION]]),
        row_ptr=np.array(row_ptr), col=np.array(col), lo=np.array(lo), hi=np.array(hi),
        propositions=("a", "b"), labels=(np.arange(100, 120), np.arange(40, 46)), n_cells=n_cells,
        special_states={"outside": outside, "truncated": truncated},
    )
    product = build_product(imdp, ltlf_to_dfa("G(!b) & F(a)", imdp.propositions))
    certified = synthesize(product, precision=1e-8)
    by_storm = synthesize(product, precision=1e-8, engine="storm")
    optimum = reachability(product, [product.accept], tol=1e-14).values
    for result in (certified, by_storm):
        rows = strategy_rows(product, result.strategy)
        ref_lo = reachability(product, [product.accept], nature="min", strategy_rows=rows, tol=1e-14).values
        ref_fail = reachability(product, product.fail_states, nature="min", strategy_rows=rows,
                                tol=1e-14).values
        assert result.certified
        assert np.all(result.p_lo <= ref_lo + 1e-9)
        assert np.all(result.p_hi >= 1 - ref_fail - 1e-9)
        assert np.all(result.p_star >= optimum - 1e-9)
        assert np.max(np.abs(result.p_lo - ref_lo)) < 1e-6
    # the improved strategy is at least as good as Storm's everywhere, and within 1e-6 of the optimum
    assert np.all(certified.p_lo >= by_storm.p_lo - 1e-8)
    assert np.max(optimum - certified.p_lo) < 1e-6


def test_a_slowly_absorbed_ring_keeps_a_tight_lower_bound():
    """p̌ where states are absorbed after ≈ 5·10⁵ steps and the candidate fails at a few of them by a
    rounding-sized deficit (here forced: the estimate raised by 1e-13 at three states). The lower repair used
    to subtract η·w (≈ 1e-8 there) from every failing state each round, which failed its predecessors by more
    than their slack, crept round the ring for 200 rounds and set it to 0 (the refined 2D task of 6 × 150
    splits: 938 states at 0, Q^yes 78.65 → 66.44 %). Now the result passes the check, lies below the exact
    value (rational arithmetic) and within 1e-8 of it, and no state is set to 0."""
    m, eps = 30, 1e-6
    rows: list[dict[int, tuple[float, float]]] = [{}, {}]  # 0: goal, 1: fail
    for i in range(m):
        nxt = 2 + (i + 1) % m
        goal = eps * (1 + i / m)  # uneven exits: the values differ round the ring
        rows.append({0: (goal, goal), 1: (eps, eps), nxt: (1 - goal - eps - 1e-9, 1 - goal - eps + 1e-9)})
    imdp = dtmc(rows)
    chain = Rows.of(imdp)
    n = imdp.n_states
    ev, _ = evaluate(chain, n, np.array([0]))
    assert np.max(ev.steps) > 1e5
    values = ev.values.copy()
    values[[2, 12, 22]] += 1e-13  # a few rounding-sized failures of the candidate
    cert = certify_lower(chain, n, np.array([0]), dataclasses.replace(ev, values=values))
    assert cert.reset == 0
    assert check_lower_certificate(chain, n, np.array([0]), cert.values)
    # Σ of each row's stored bounds brackets 1 only with the next state at exactly 1 − goal − ε, so the chain
    # is a point chain: x_i = g_i + r_i x_{i+1} round the ring, solved in exact rational arithmetic
    lo = imdp.lo
    g = [Fraction(float(lo[imdp.row_ptr[2 + i]])) for i in range(m)]
    r = [1 - g[i] - Fraction(eps) for i in range(m)]
    exact = []
    for i in range(m):
        num, prod = Fraction(0), Fraction(1)
        for k in range(m):
            j = (i + k) % m
            num += prod * g[j]
            prod *= r[j]
        exact.append(num / (1 - prod))
    for i in range(m):
        assert Fraction(float(cert.values[2 + i])) <= exact[i]
        # within the candidate's designed shift η·w (7e-15 × 4·10⁵ ≈ 3e-9 here) plus the repairs
        assert exact[i] - Fraction(float(cert.values[2 + i])) < Fraction(1, 10**8)
