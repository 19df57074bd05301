"""The product IMDP × DFA (spec/product.py): a line world by hand, sinks and their merged entries, missing and
unused propositions, and the vectorised product against a naive breadth-first one on random IMDPs."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from dkl2prism.errors import SpecError
from dkl2prism.spec import DFA, build_product, ltlf_to_dfa, state_letters
from tests.hand_built import imdp_from_rows

needs_mona = pytest.mark.skipif(shutil.which("mona") is None, reason="mona is not installed")


# -- product --------------------------------------------------------------------------------------------


def line_world():
    """Cells 0 (c) – 1 – 2 (a) on a line, "outside" = 3, "truncated" = 4; actions left/right."""
    rows = {
        0: {"left": {3: (0.5, 0.6), 0: (0.4, 0.5)}, "right": {1: (0.7, 0.8), 0: (0.1, 0.2), 4: (0.05, 0.1)}},
        1: {"left": {0: (0.6, 0.9), 1: (0.1, 0.4)}, "right": {2: (0.6, 0.85), 1: (0.1, 0.4), 3: (0.05, 0.1)}},
        2: {"left": {1: (1.0, 1.0)}, "right": {3: (0.3, 0.3), 2: (0.7, 0.7)}},
    }
    return imdp_from_rows(rows, 3, {"a": [2], "c": [0], "unused": [1]}, {"outside": 3, "truncated": 4})


def product_edges(product):
    """{(pair or sink name, action): {successor pair or sink name: (lo, hi)}} for comparison by hand."""
    names = {product.accept: "accept", product.reject: "reject", product.outside: "outside",
             product.truncated: "truncated"}

    def name(s):
        return names.get(s, (int(product.pair_cell[s]), int(product.pair_dfa[s])))

    out = {}
    for s in range(product.n_states):
        for r in range(product.row_group[s], product.row_group[s + 1]):
            a = int(product.row_action[r])
            es = range(product.row_ptr[r], product.row_ptr[r + 1])
            cols = [int(product.col[e]) for e in es]
            assert cols == sorted(set(cols)), "columns strictly ascending within a row"
            out[(name(s), a)] = {name(int(product.col[e])): (float(product.lo[e]), float(product.hi[e])) for e in es}
    return out


@needs_mona
def test_line_world_product_by_hand():
    imdp = line_world()
    dfa = ltlf_to_dfa("F(a) & F(c)", imdp.propositions)
    product = build_product(imdp, dfa)
    s_none = dfa.step(dfa.initial, set())
    s_c = dfa.step(dfa.initial, {"c"})
    s_a = dfa.step(dfa.initial, {"a"})
    assert len({s_none, s_c, s_a}) == 3 and dfa.accepting[dfa.step(s_c, {"a"})]
    left, right = imdp.action_names.index("left"), imdp.action_names.index("right")
    expected = {
        ("accept", -1): {"accept": (1, 1)}, ("reject", -1): {"reject": (1, 1)},
        ("outside", -1): {"outside": (1, 1)}, ("truncated", -1): {"truncated": (1, 1)},
        # the DFA reads the label of the cell entered
        ((0, s_c), left): {"outside": (0.5, 0.6), (0, s_c): (0.4, 0.5)},
        ((0, s_c), right): {(1, s_c): (0.7, 0.8), (0, s_c): (0.1, 0.2), "truncated": (0.05, 0.1)},
        ((1, s_c), left): {(0, s_c): (0.6, 0.9), (1, s_c): (0.1, 0.4)},
        ((1, s_c), right): {"accept": (0.6, 0.85), (1, s_c): (0.1, 0.4), "outside": (0.05, 0.1)},
        ((1, s_none), left): {(0, s_c): (0.6, 0.9), (1, s_none): (0.1, 0.4)},
        ((1, s_none), right): {(2, s_a): (0.6, 0.85), (1, s_none): (0.1, 0.4), "outside": (0.05, 0.1)},
        ((2, s_a), left): {(1, s_a): (1.0, 1.0)},
        ((2, s_a), right): {"outside": (0.3, 0.3), (2, s_a): (0.7, 0.7)},
        ((1, s_a), left): {"accept": (0.6, 0.9), (1, s_a): (0.1, 0.4)},
        ((1, s_a), right): {(2, s_a): (0.6, 0.85), (1, s_a): (0.1, 0.4), "outside": (0.05, 0.1)},
    }
    got = product_edges(product)
    assert set(got) == set(expected)
    for key, succ in expected.items():
        assert set(got[key]) == set(succ), key
        for t, (lo, hi) in succ.items():
            assert got[key][t] == pytest.approx((lo, hi)), (key, t)
    assert product.n_states == 4 + 5
    init = product.initial_state_of_cell
    assert [(int(product.pair_cell[s]), int(product.pair_dfa[s])) for s in init] == [(0, s_c), (1, s_none), (2, s_a)]
    product.as_imdp().validate()  # the product's rows still admit distributions


@needs_mona
def test_initial_state_can_be_a_sink_and_sink_entries_merge():
    # cell 0 is in the goal: its run starts accepted. Cell 1 moves to two goal cells: one merged entry.
    rows = {
        0: {"go": {0: (1.0, 1.0)}},
        1: {"go": {0: (0.2, 0.5), 2: (0.3, 0.6), 1: (0.1, 0.3), 3: (0.05, 0.1)}},
        2: {"go": {2: (1.0, 1.0)}},
    }
    imdp = imdp_from_rows(rows, 3, {"a": [0, 2], "b": []}, {"outside": 3})
    product = build_product(imdp, ltlf_to_dfa("G(!b) & F(a)", imdp.propositions))
    assert product.initial_state_of_cell[0] == product.accept == product.initial_state_of_cell[2]
    got = product_edges(product)
    row = got[((1, int(product.pair_dfa[product.initial_state_of_cell[1]])), 0)]
    assert row["accept"] == pytest.approx((0.5, 1.0))  # [0.2 + 0.3, min(1, 0.5 + 0.6)]
    assert row["outside"] == pytest.approx((0.05, 0.1))


def test_missing_formula_proposition_in_imdp_is_spec_error():
    imdp = imdp_from_rows({}, 2, {"a": [0]})
    dfa = DFA("F(a) & F(c)", ("a", "c"), 2, 0, np.array([False, True]), np.array([[0, 0, 0, 1], [1, 1, 1, 1]]))
    with pytest.raises(SpecError, match="'c'.*labels are: a"):
        build_product(imdp, dfa)


def test_state_letters_ignores_unused_propositions():
    imdp = imdp_from_rows({}, 3, {"a": [0, 2], "x": [1, 2], "c": [2]})
    dfa = DFA("F(a) & F(c)", ("a", "c"), 1, 0, np.array([True]), np.zeros((1, 4), dtype=int))
    assert state_letters(imdp, dfa).tolist() == [1, 0, 3]


def random_imdp(n_cells, n_actions, n_succ, seed, props=("a", "b", "c"), zero_lower=False):
    rng = np.random.default_rng(seed)
    special = {"outside": n_cells, "truncated": n_cells + 1}
    rows = {}
    for q in range(n_cells):
        acts = {}
        for a in range(n_actions):
            succ = sorted(set(rng.integers(0, n_cells + 2, size=n_succ).tolist()) | {q})
            p = rng.dirichlet(np.ones(len(succ)))
            lo = p * rng.uniform(0.3, 1.0, len(succ))
            if zero_lower:
                lo[rng.random(len(succ)) < 0.3] = 0.0
            hi = np.minimum(1.0, p * rng.uniform(1.0, 1.5, len(succ)) + 0.01)
            acts[f"u{a}"] = {t: (float(lo[i]), float(hi[i])) for i, t in enumerate(succ)}
        rows[q] = acts
    labels = {p: sorted(rng.choice(n_cells, size=max(1, n_cells // 6), replace=False).tolist()) for p in props}
    return imdp_from_rows(rows, n_cells, labels, special)


def naive_product(imdp, dfa):
    """Per-state Python BFS with the same semantics, for comparison."""
    letters = state_letters(imdp, dfa)
    rej = dfa.rejecting
    out_s, trunc_s = imdp.special_states.get("outside", -1), imdp.special_states.get("truncated", -1)

    def node(q, s):
        if q == out_s:
            return "outside"
        if q == trunc_s:
            return "truncated"
        if dfa.accepting[s]:
            return "accept"
        if rej[s]:
            return "reject"
        return (q, s)

    init = [node(q, int(dfa.delta[dfa.initial, letters[q]])) for q in range(imdp.n_cells)]
    edges, todo, seen = {}, [n for n in init if isinstance(n, tuple)], set()
    while todo:
        q, s = todo.pop()
        if (q, s) in seen:
            continue
        seen.add((q, s))
        for r in range(imdp.row_group[q], imdp.row_group[q + 1]):
            succ = {}
            for e in range(imdp.row_ptr[r], imdp.row_ptr[r + 1]):
                t = int(imdp.col[e])
                n = node(t, int(dfa.delta[s, letters[t]]))
                lo, hi = succ.get(n, (0.0, 0.0))
                succ[n] = (lo + imdp.lo[e], min(1.0, hi + imdp.hi[e]))
                if isinstance(n, tuple):
                    todo.append(n)
            edges[((q, s), int(imdp.row_action[r]))] = succ
    return init, edges


@needs_mona
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("formula", ["G(!b) & F(a) & F(c)", "(a U b) | X(c)"])
def test_vectorised_product_matches_naive_bfs(seed, formula):
    imdp = random_imdp(30, 3, 6, seed)
    dfa = ltlf_to_dfa(formula, imdp.propositions)
    product = build_product(imdp, dfa)
    init, edges = naive_product(imdp, dfa)
    got = product_edges(product)
    sinks = {"accept", "reject", "outside", "truncated"}
    got_pairs = {k: v for k, v in got.items() if k[0] not in sinks}
    assert set(got_pairs) == set(edges)
    for key, succ in edges.items():
        assert set(got_pairs[key]) == set(succ)
        for t, (lo, hi) in succ.items():
            assert got_pairs[key][t] == pytest.approx((lo, hi), abs=1e-12)
    names = {0: "accept", 1: "reject", 2: "outside", 3: "truncated"}
    got_init = [names.get(int(s), (int(product.pair_cell[s]), int(product.pair_dfa[s])))
                for s in product.initial_state_of_cell]
    assert got_init == init
    product.as_imdp().validate()
