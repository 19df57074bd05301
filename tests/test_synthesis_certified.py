"""Certified lower bounds of min-over-nature reachability by policy iteration (synthesis/reference.py)."""

from __future__ import annotations

import numpy as np
import pytest

from dkl2prism.errors import ImdpError
from dkl2prism.imdp import IMDP, SINK_ACTION
from dkl2prism.synthesis.reference import (
    certified_min_reachability,
    greedy_distribution,
    reachability,
    resolve_rows,
)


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
