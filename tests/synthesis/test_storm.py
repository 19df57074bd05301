"""Storm synthesis (synthesis/storm.py): strategy, p̌, p̂, the zero-lower-bound transformation and the
reference value iteration; the in-memory Storm builder fed in chunks (the same model as one call or the
UMB import, whatever the chunking; the product merged in chunks); and [synthesis] no_guarantee_action
(which action the strategy takes where no action guarantees anything)."""

from __future__ import annotations

import shutil
import time
import warnings

import numpy as np
import pytest

from dkl2prism.config import SynthesisConfig, load_task
from dkl2prism.errors import ConfigError, ImdpError, ToolError
from dkl2prism.imdp import IMDP, SINK_ACTION
from dkl2prism.spec import build_product, ltlf_to_dfa

# the index ranges of the product's merge, private to spec/product.py: counts the entries before merging
from dkl2prism.spec.product import Product, _ranges
from dkl2prism.synthesis import check_imdp, evaluate_strategy, lump_zero_lower_bounds, storm, synthesize
from dkl2prism.synthesis.reference import reachability, resolve_rows

# the state ranges of the chunked build, private to synthesis/storm.py: their cover and budget are tested on purpose
from dkl2prism.synthesis.storm import (
    _state_chunks,
    build_storm_model,
    check_reachability,
    lowest_rows_where_hopeless,
    product_labels,
    strategy_rows,
)
from tests.hand_built import imdp_from_rows

needs_mona = pytest.mark.skipif(shutil.which("mona") is None, reason="mona is not installed")


def random_imdp(n_cells, n_actions, n_succ, seed, zero_frac=0.0, width=0.5, props=("a", "b", "c")):
    """Vectorised random IMDP: each row has n_succ successors near its cell plus "outside"; intervals
    bracket a random distribution p: lo = p(1 − w·U), hi = min(1, p(1 + w·U) + 1e-3); a share of the
    lower bounds can be set to 0."""
    rng = np.random.default_rng(seed)
    outside, truncated = n_cells, n_cells + 1
    n_rows = n_cells * n_actions
    base = np.repeat(np.arange(n_cells), n_actions)
    near = np.clip(base[:, None] + rng.integers(-3 * n_succ, 3 * n_succ, size=(n_rows, n_succ - 1)), 0, n_cells - 1)
    succ = np.sort(np.concatenate([near, np.full((n_rows, 1), outside)], axis=1), axis=1)
    dup = np.zeros(succ.shape, dtype=bool)
    dup[:, 1:] = succ[:, 1:] == succ[:, :-1]
    p = rng.dirichlet(np.ones(n_succ), size=n_rows)
    p[dup] = 0.0
    p /= p.sum(axis=1, keepdims=True)
    lo = p * (1 - width * rng.random(p.shape))
    hi = np.minimum(1.0, p * (1 + width * rng.random(p.shape)) + 1e-3)
    if zero_frac:
        lo[rng.random(p.shape) < zero_frac] = 0.0
    keep = ~dup
    row_ptr = np.concatenate([[0], np.cumsum(keep.sum(axis=1))])
    row_ptr = np.concatenate([row_ptr, row_ptr[-1] + np.array([1, 2])])
    labels = tuple(np.sort(rng.choice(n_cells, size=max(1, n_cells // 12), replace=False)) for _ in props)
    return IMDP(
        n_states=n_cells + 2, action_names=tuple(f"u{i}" for i in range(n_actions)),
        row_group=np.concatenate([np.arange(0, n_rows + 1, n_actions), [n_rows + 1, n_rows + 2]]),
        row_action=np.concatenate([np.tile(np.arange(n_actions), n_cells), [SINK_ACTION, SINK_ACTION]]),
        row_ptr=row_ptr, col=np.concatenate([succ[keep], [outside, truncated]]),
        lo=np.concatenate([lo[keep], [1.0, 1.0]]), hi=np.concatenate([hi[keep], [1.0, 1.0]]),
        propositions=props, labels=labels, n_cells=n_cells,
        special_states={"outside": outside, "truncated": truncated},
    )


def storm_md_example():
    """docs/model-checkers.md, the 3-state example:
    from cell 0, self-loop [0.9, 0.95], fail (cell 1, b) [0.02, 0.05], goal (cell 2, a) [0.03, 0.08].
    P(F goal) = g / (g + f): max 0.08 / 0.10 = 0.8, min 0.03 / 0.08 = 0.375."""
    rows = {0: {"go": {0: (0.9, 0.95), 1: (0.02, 0.05), 2: (0.03, 0.08)}}}
    return imdp_from_rows(rows, 3, {"a": [2], "b": [1]})


def line_world():
    """Cells 0 (c) – 1 – 2 (a), "outside" = 3, "truncated" = 4 (as in test_spec)."""
    rows = {
        0: {"left": {3: (0.5, 0.6), 0: (0.4, 0.5)}, "right": {1: (0.7, 0.8), 0: (0.1, 0.2), 4: (0.05, 0.1)}},
        1: {"left": {0: (0.6, 0.9), 1: (0.1, 0.4)}, "right": {2: (0.6, 0.85), 1: (0.1, 0.4), 3: (0.05, 0.1)}},
        2: {"left": {1: (1.0, 1.0)}, "right": {3: (0.3, 0.3), 2: (0.7, 0.7)}},
    }
    return imdp_from_rows(rows, 3, {"a": [2], "c": [0]}, {"outside": 3, "truncated": 4})


# -- reference value iteration ----------------------------------------------------------------------------


def test_o_maximisation_one_row_by_hand():
    one = Product(
        n_states=3, action_names=("u",), row_group=np.array([0, 1, 2, 3]), row_action=np.array([0, -1, -1]),
        row_ptr=np.array([0, 3, 4, 5]), col=np.array([0, 1, 2, 1, 2]), lo=np.array([0.1, 0.2, 0.3, 1, 1]),
        hi=np.array([0.5, 0.5, 0.5, 1, 1]), pair_cell=np.zeros(3, int), pair_dfa=np.zeros(3, int),
        initial_state_of_cell=np.array([0]), n_cells=1, n_dfa_states=1, dfa_propositions=(),
    )
    v = np.array([0.0, 0.5, 1.0])
    # min: the remaining 0.4 goes to the value-0 successor (cap 0.4): 0.5·0 + 0.2·0.5 + 0.3·1 = 0.4
    assert resolve_rows(one, v, "min")[0] == pytest.approx(0.4)
    # max: 0.2 to the value-1 successor (its cap), 0.2 to the value-0.5 one: 0.1·0 + 0.4·0.5 + 0.5·1 = 0.7
    assert resolve_rows(one, v, "max")[0] == pytest.approx(0.7)


def test_reference_on_storm_md_example():
    imdp = storm_md_example()
    assert reachability(imdp, [2], nature="max").values[0] == pytest.approx(0.8, abs=1e-8)
    assert reachability(imdp, [2], nature="min").values[0] == pytest.approx(0.375, abs=1e-8)


# -- Storm: hand-checked values ---------------------------------------------------------------------------


@needs_mona
@pytest.mark.parametrize("precision", [1e-6, 1e-2])
def test_storm_md_example_bounds_are_sound_at_any_precision(precision):
    imdp = storm_md_example()
    result = check_imdp(imdp, "G(!b) & F(a)", precision=precision)
    lo, hi = result.cell_p_lo[0], result.cell_p_hi[0]
    # p̌ approaches 0.375 from below, p̂ = 1 − min P(F fail) approaches 0.8 from above: sound when stopped early
    assert lo <= 0.375 + 1e-12 and hi >= 0.8 - 1e-12
    if precision == 1e-6:
        assert lo == pytest.approx(0.375, abs=2e-5) and hi == pytest.approx(0.8, abs=2e-5)
    assert result.cell_p_lo[1] == 0 and result.cell_p_hi[1] == 0  # starts in b
    assert result.cell_p_lo[2] == 1 and result.cell_p_hi[2] == 1  # starts in a
    assert result.cell_action.tolist() == [0, -1, -1]


def test_storm_maximize_is_below_the_truth_and_refuses_zero_lower_bounds():
    imdp = storm_md_example()
    labels = {"goal": np.array([2]), "fail": np.array([1])}
    model = build_storm_model(imdp.row_group, imdp.row_ptr, imdp.col, imdp.lo, imdp.hi, labels)
    v, _ = check_reachability(model, "goal", "MAXIMIZE", precision=1e-2)
    assert v[0] < 0.8  # Storm's MAXIMIZE P(F goal) under-approximates (docs/model-checkers.md)
    lo = imdp.lo.copy()
    lo[1] = 0.0
    zero = build_storm_model(imdp.row_group, imdp.row_ptr, imdp.col, lo, imdp.hi, labels)
    with pytest.raises(ToolError, match="graph-preservation"):
        check_reachability(zero, "goal", "ROBUST")


@needs_mona
def test_line_world_values_by_hand():
    result = check_imdp(line_world(), "F(a) & F(c)")
    right, left = 1, 0  # actions sorted: left, right
    assert result.cell_action.tolist() == [right, right, left]
    # p̌: cell 0 → 0.7·(6/7)/0.8 = 0.75; cell 1 → 0.6/(0.6+0.1) = 6/7; cell 2 → 1
    np.testing.assert_allclose(result.cell_p_lo, [0.75, 6 / 7, 1.0], atol=2e-5)
    # p̂: cell 0 → (0.1 + 0.7·17/18)/0.8 = 137/144 (truncated counts as success); cell 1 → 0.85/0.9 = 17/18
    np.testing.assert_allclose(result.cell_p_hi, [137 / 144, 17 / 18, 1.0], atol=2e-5)
    assert np.all(result.cell_p_lo <= np.array([0.75, 6 / 7, 1.0]) + 1e-12)
    assert np.all(result.cell_p_hi >= np.array([137 / 144, 17 / 18, 1.0]) - 1e-12)
    table = result.strategy_table()
    assert table.shape == (3, result.n_dfa_states)
    assert (table >= 0).sum() == 5  # the five reachable pairs
    for s in np.flatnonzero(result.pair_cell >= 0):
        assert table[result.pair_cell[s], result.pair_dfa[s]] == result.strategy[s]
    assert result.strategy[:4].tolist() == [-1, -1, -1, -1]
    assert result.timings.total_s >= result.timings.storm_s >= 0
    assert result.certified and np.all(result.cell_p_star >= result.cell_p_lo)


# -- Storm against the reference on random models --------------------------------------------------------


def _reference_bounds(product, strategy):
    """Reference p̌ (nature min, P(F accept)) and p̂ (nature max, P(F accept or truncated)) of a strategy on
    the product as given (zero lower bounds allowed), plus 1 − min P(F fail)."""
    rows = strategy_rows(product, strategy)
    p_lo = reachability(product, [product.accept], nature="min", strategy_rows=rows).values
    p_hi = reachability(product, [product.accept, product.truncated], nature="max", strategy_rows=rows).values
    no_fail = 1 - reachability(product, product.fail_states, nature="min", strategy_rows=rows).values
    return p_lo, p_hi, no_fail


@needs_mona
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_storm_agrees_with_reference_on_random_products(seed):
    imdp = random_imdp(150, 3, 8, seed)
    product = build_product(imdp, ltlf_to_dfa("G(!b) & F(a) & F(c)", imdp.propositions))
    result = synthesize(product, precision=1e-8)
    opt = reachability(product, [product.accept])  # robust max-min optimum
    ref_lo, ref_hi, ref_no_fail = _reference_bounds(product, result.strategy)
    # Storm's strategy is optimal (to precision) and its p̌ is a lower bound that matches the reference
    np.testing.assert_allclose(result.p_lo, opt.values, atol=1e-5)
    np.testing.assert_allclose(result.p_lo, ref_lo, atol=1e-5)
    assert np.all(result.p_lo <= ref_lo + 1e-9)
    # p̂ = 1 − min P(F fail) ≥ max P(F accept ∪ truncated), and matches its reference
    np.testing.assert_allclose(result.p_hi, ref_no_fail, atol=1e-5)
    assert np.all(result.p_hi >= ref_hi - 1e-9)
    assert np.all(result.p_lo <= result.p_hi)
    ev_lo, ev_hi = evaluate_strategy(product, result.strategy, precision=1e-8)
    np.testing.assert_allclose(ev_lo, result.p_lo, atol=1e-9)
    np.testing.assert_allclose(ev_hi, result.p_hi, atol=1e-9)


@needs_mona
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_zero_lower_bounds_refused_then_lumped_and_bracket_the_reference(seed):
    imdp = random_imdp(120, 3, 8, seed, zero_frac=0.3)
    product = build_product(imdp, ltlf_to_dfa("G(!b) & F(a)", imdp.propositions))
    assert np.any(product.lo == 0)
    labels = {"accept": np.array([product.accept])}
    raw = build_storm_model(product.row_group, product.row_ptr, product.col, product.lo, product.hi, labels)
    with pytest.raises(ToolError, match="graph-preservation"):
        check_reachability(raw, "accept", "ROBUST")
    lumped, n_rows = lump_zero_lower_bounds(product)
    assert n_rows > 0 and np.all(lumped.lo > 0)
    lumped.as_imdp().validate()
    model = build_storm_model(lumped.row_group, lumped.row_ptr, lumped.col, lumped.lo, lumped.hi, labels)
    storm_opt, _ = check_reachability(model, "accept", "ROBUST")
    ref_opt = reachability(product, [product.accept]).values
    assert np.all(storm_opt <= ref_opt + 1e-9)  # the transformation only takes value away from p̌
    with pytest.warns(UserWarning, match="zero lower bounds"):
        result = synthesize(product)
    assert result.n_lumped_rows == n_rows
    ref_lo, ref_hi, _ = _reference_bounds(product, result.strategy)  # on the UNtransformed model
    assert np.all(result.p_lo <= ref_lo + 1e-9)
    assert np.all(result.p_hi >= ref_hi - 1e-9)
    # the cost of lumping is small here: δ = 1e-12 per step, and lumped mass ≤ Σ u of the zero entries
    assert np.mean(ref_lo - result.p_lo) < 0.2


def test_lumping_one_row_by_hand():
    # row: [0, 0.3] to 4, [0.5, 0.9] to 5, [0, 0.2] to 6 → kept [0.5, 0.9] to 5, [1e-12, 0.5] to truncated
    product = Product(
        n_states=7, action_names=("u",), row_group=np.arange(8), row_action=np.array([-1] * 4 + [0, -1, -1]),
        row_ptr=np.array([0, 1, 2, 3, 4, 7, 8, 9]), col=np.array([0, 1, 2, 3, 4, 5, 6, 5, 6]),
        lo=np.array([1, 1, 1, 1, 0.0, 0.5, 0.0, 1, 1]), hi=np.array([1, 1, 1, 1, 0.3, 0.9, 0.2, 1, 1]),
        pair_cell=np.array([-1] * 4 + [0, 1, 2]), pair_dfa=np.array([-1] * 4 + [0, 0, 0]),
        initial_state_of_cell=np.array([4, 5, 6]), n_cells=3, n_dfa_states=1, dfa_propositions=(),
    )
    lumped, n = lump_zero_lower_bounds(product)
    assert n == 1
    r = 4
    es = slice(lumped.row_ptr[r], lumped.row_ptr[r + 1])
    assert lumped.col[es].tolist() == [product.truncated, 5]
    np.testing.assert_allclose(lumped.lo[es], [1e-12, 0.5])
    np.testing.assert_allclose(lumped.hi[es], [0.5, 0.9])
    same, n0 = lump_zero_lower_bounds(lumped)
    assert n0 == 0 and same is lumped


def test_lumping_drops_zero_entries_when_lower_bounds_already_sum_to_one():
    product = Product(
        n_states=6, action_names=("u",), row_group=np.arange(7), row_action=np.array([-1] * 4 + [0, -1]),
        row_ptr=np.array([0, 1, 2, 3, 4, 6, 7]), col=np.array([0, 1, 2, 3, 0, 5, 5]),
        lo=np.array([1, 1, 1, 1, 1.0, 0.0, 1]), hi=np.array([1, 1, 1, 1, 1.0, 0.4, 1]),
        pair_cell=np.array([-1] * 4 + [0, 1]), pair_dfa=np.array([-1] * 4 + [0, 0]),
        initial_state_of_cell=np.array([4, 5]), n_cells=2, n_dfa_states=1, dfa_propositions=(),
    )
    lumped, n = lump_zero_lower_bounds(product)
    assert n == 1
    assert lumped.col[lumped.row_ptr[4]:lumped.row_ptr[5]].tolist() == [0]


@needs_mona
def test_no_warning_without_zero_lower_bounds_and_precision_checked():
    imdp = random_imdp(40, 2, 5, 7)
    product = build_product(imdp, ltlf_to_dfa("G(!b) & F(a)", imdp.propositions))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = synthesize(product, progress=lambda msg: None)
    assert result.n_lumped_rows == 0
    for bad in (0, 1.5, -1e-6, "1e-6"):
        with pytest.raises(ConfigError, match="precision"):
            synthesize(product, precision=bad)


@pytest.mark.slow
@needs_mona
def test_dubins_sized_synthesis_timing(capsys):
    """≈ the Dubins abstraction: 20,000 cells × 7 actions × 30 successors, φ1 and φ2 (printed timings)."""
    imdp = random_imdp(20_000, 7, 30, 1)
    for formula in ("G(!b) & F(a)", "G(!b) & F(a) & F(c)"):
        t = time.perf_counter()
        product = build_product(imdp, ltlf_to_dfa(formula, imdp.propositions))
        t_product = time.perf_counter() - t
        result = synthesize(product, precision=1e-6, builder="umb")
        assert np.all(result.p_lo <= result.p_hi)
        with capsys.disabled():
            print(f"\n{formula}: product {product.n_states} states, {product.n_transitions} transitions, "
                  f"{t_product:.1f} s; synthesis {result.timings}")


@needs_mona
def test_umb_builder_gives_the_same_model_and_results():
    imdp = random_imdp(100, 3, 8, 11)
    product = build_product(imdp, ltlf_to_dfa("G(!b) & F(a) & F(c)", imdp.propositions))
    mem = synthesize(product, builder="memory")
    umb = synthesize(product, builder="umb")
    np.testing.assert_array_equal(mem.strategy, umb.strategy)
    np.testing.assert_array_equal(mem.p_lo, umb.p_lo)
    np.testing.assert_array_equal(mem.p_hi, umb.p_hi)
    with pytest.raises(ConfigError, match="builder"):
        synthesize(product, builder="drn")  # type: ignore[arg-type]


@needs_mona
@pytest.mark.parametrize("builder", ["memory", "umb"])
def test_uncertified_fallback_is_sound_in_direction_and_marked(builder, monkeypatch):
    """Where the certified engine cannot run (memory), Storm's early-stopped value iteration gives the bounds:
    sound in direction (both approach from below) but loose, and the result says it is not certified."""
    from dkl2prism.synthesis import certified as engine

    def out_of_memory(*_args, **_kwargs):
        raise MemoryError

    imdp = random_imdp(150, 3, 8, 5, width=0.8)
    product = build_product(imdp, ltlf_to_dfa("G(!b) & F(a) & F(c)", imdp.propositions))
    monkeypatch.setattr(engine, "certified_synthesis", out_of_memory)
    with pytest.warns(UserWarning, match="NOT certified|no error bound"):
        coarse = synthesize(product, precision=1e-2, builder=builder)
    assert not coarse.certified and "NOT certified" in coarse.method
    assert coarse.record()["certified"] is False and coarse.record()["optimality_gap_max"] is None
    assert np.all(np.isnan(coarse.p_star))
    ref_lo, _, ref_no_fail = _reference_bounds(product, coarse.strategy)
    assert np.all(coarse.p_lo <= ref_lo + 1e-9)
    assert np.all(coarse.p_hi >= ref_no_fail - 1e-9)
    assert np.mean(ref_lo - coarse.p_lo) + np.mean(coarse.p_hi - ref_no_fail) > 0  # it did stop early


@needs_mona
def test_dense_tables_for_the_controller():
    imdp = line_world()
    dfa = ltlf_to_dfa("F(a) & F(c)", imdp.propositions)
    product = build_product(imdp, dfa)
    result = synthesize(product)
    strategy, p_lo, p_hi = result.dense_tables(product, imdp.n_cells, dfa.n_states)
    assert strategy.shape == p_lo.shape == p_hi.shape == (3, dfa.n_states)
    built = strategy >= 0
    assert built.sum() == 5 and np.all(np.isnan(p_lo[~built])) and np.all(np.isnan(p_hi[~built]))
    s_c = dfa.step(dfa.initial, {"c"})
    s_a = dfa.step(dfa.initial, {"a"})
    assert p_lo[0, s_c] == pytest.approx(0.75, abs=2e-5)
    # the strategy has memory through the DFA: in cell 1 go right (to a) once c was seen, left (to c) after a
    left, right = imdp.action_names.index("left"), imdp.action_names.index("right")
    assert strategy[1, s_c] == right and strategy[1, s_a] == left
    assert p_lo[1, s_a] == pytest.approx(1.0, abs=1e-5)
    assert np.all(p_lo[built] <= p_hi[built])
    with pytest.raises(Exception, match="cells"):
        result.dense_tables(product, 4, dfa.n_states)


def test_low_level_argument_errors():
    imdp = storm_md_example()
    model = build_storm_model(imdp.row_group, imdp.row_ptr, imdp.col, imdp.lo, imdp.hi, {"goal": np.array([2])})
    with pytest.raises(ConfigError, match="resolution mode"):
        check_reachability(model, "goal", "WORST")
    with pytest.raises(ConfigError, match="builder"):
        build_storm_model(imdp.row_group, imdp.row_ptr, imdp.col, imdp.lo, imdp.hi, {}, "file")  # type: ignore[arg-type]


@needs_mona
def test_evaluate_strategy_checks_its_strategy():
    imdp = line_world()
    product = build_product(imdp, ltlf_to_dfa("F(a) & F(c)", imdp.propositions))
    with pytest.raises(ImdpError, match="one action per product state"):
        evaluate_strategy(product, np.zeros(3, dtype=int))
    bad = np.full(product.n_states, -1)
    bad[4] = 7
    with pytest.raises(ImdpError, match="no row for action 7"):
        evaluate_strategy(product, bad)
    # "always left" from every pair: cell 0 then only leaves X or loops, p̌ = p̂ = 0 there
    left = np.where(product.pair_cell >= 0, 0, -1)
    p_lo, p_hi = evaluate_strategy(product, left)
    s0 = product.initial_state_of_cell[0]
    assert p_lo[s0] == 0 and p_hi[s0] == pytest.approx(0, abs=1e-6)


def test_lumped_interval_never_empty_when_the_zero_entries_are_tiny():
    product = Product(
        n_states=6, action_names=("u",), row_group=np.arange(7), row_action=np.array([-1] * 4 + [0, -1]),
        row_ptr=np.array([0, 1, 2, 3, 4, 6, 7]), col=np.array([0, 1, 2, 3, 0, 5, 5]),
        lo=np.array([1, 1, 1, 1, 0.5, 0.0, 1]), hi=np.array([1, 1, 1, 1, 1.0, 1e-15, 1]),
        pair_cell=np.array([-1] * 4 + [0, 1]), pair_dfa=np.array([-1] * 4 + [0, 0]),
        initial_state_of_cell=np.array([4, 5]), n_cells=2, n_dfa_states=1, dfa_propositions=(),
    )
    lumped, _ = lump_zero_lower_bounds(product)
    es = slice(lumped.row_ptr[4], lumped.row_ptr[5])
    assert lumped.col[es].tolist() == [0, product.truncated]
    assert np.all(lumped.lo[es] > 0) and np.all(lumped.lo[es] <= lumped.hi[es])
    assert lumped.lo[es][1] == lumped.hi[es][1] == 1e-15


def _fixed_distribution(imdp):
    """One distribution per row inside its intervals: p = lo + (1 − Σ lo) (hi − lo) / Σ (hi − lo)."""
    entry_row = np.repeat(np.arange(imdp.n_rows), np.diff(imdp.row_ptr))
    slack = imdp.hi - imdp.lo
    free = 1 - np.bincount(entry_row, weights=imdp.lo, minlength=imdp.n_rows)
    total = np.bincount(entry_row, weights=slack, minlength=imdp.n_rows)
    p = imdp.lo + free[entry_row] * slack / np.where(total > 0, total, 1)[entry_row]
    assert np.all(p >= imdp.lo - 1e-12) and np.all(p <= imdp.hi + 1e-12)
    return p


@needs_mona
@pytest.mark.parametrize("seed", [0, 1])
def test_monte_carlo_on_the_imdp_with_the_dfa_lies_within_the_bounds(seed):
    """Simulate the IMDP itself (one fixed distribution per row) with the DFA run alongside and the
    synthesised strategy table as controller: the frequency of acceptance lies in [p̌, p̂] from each cell.
    This checks product semantics, Storm's strategy and the bounds together, independently of the product."""
    imdp = random_imdp(60, 3, 6, seed, width=0.6)
    dfa = ltlf_to_dfa("G(!b) & F(a) & F(c)", imdp.propositions)
    result = synthesize(build_product(imdp, dfa))
    table = result.strategy_table()
    from dkl2prism.spec import state_letters

    letters = state_letters(imdp, dfa)
    p = _fixed_distribution(imdp)
    cum = np.cumsum(p)
    rng = np.random.default_rng(100 + seed)
    n_runs, horizon = 4000, 400
    outside, truncated = imdp.special_states["outside"], imdp.special_states["truncated"]
    rejecting = dfa.rejecting
    for cell in rng.choice(imdp.n_cells, size=8, replace=False):
        q = np.full(n_runs, cell)
        s = np.full(n_runs, dfa.delta[dfa.initial, letters[cell]])
        accepted = np.zeros(n_runs, dtype=bool)
        trunc = np.zeros(n_runs, dtype=bool)
        live = np.ones(n_runs, dtype=bool)
        for _ in range(horizon):
            accepted |= live & dfa.accepting[s]
            trunc |= live & (q == truncated)
            live &= ~(dfa.accepting[s] | rejecting[s] | (q == outside) | (q == truncated))
            if not live.any():
                break
            idx = np.flatnonzero(live)
            action = table[q[idx], s[idx]]
            assert np.all(action >= 0), "the controller met a pair the product did not build"
            row = imdp.row_group[q[idx]] + action  # rows of a cell are its actions in order here
            assert np.all(imdp.row_action[row] == action)
            start = imdp.row_ptr[row]
            base = np.where(start > 0, cum[np.maximum(start - 1, 0)], 0.0)
            u = base + rng.random(idx.size) * (cum[imdp.row_ptr[row + 1] - 1] - base)
            e = np.minimum(np.searchsorted(cum, u, side="right"), imdp.row_ptr[row + 1] - 1)
            q[idx] = imdp.col[e]
            s[idx] = dfa.delta[s[idx], letters[q[idx]]]
        lo, hi = result.cell_p_lo[cell], result.cell_p_hi[cell]
        freq_lo = accepted.mean()
        freq_hi = (accepted | trunc | live).mean()  # unfinished runs may still succeed
        sigma = 0.5 / np.sqrt(n_runs)
        assert freq_lo >= lo - 4 * sigma - 1e-6, (cell, freq_lo, lo)
        assert freq_hi <= hi + 4 * sigma + 1e-6, (cell, freq_hi, hi)


# ---------------------------------------------------------------------------------------------------
# The in-memory Storm builder fed in chunks: the same model as one call or the UMB import
# ---------------------------------------------------------------------------------------------------


def random_csr(n_states: int, seed: int) -> tuple[np.ndarray, ...]:
    """Random row-grouped CSR arrays: 1–3 rows per state, 1–6 ascending successors per row, [lo, lo + 0.5]."""
    rng = np.random.default_rng(seed)
    row_group = np.concatenate([[0], np.cumsum(rng.integers(1, 4, n_states))]).astype(np.int64)
    counts = rng.integers(1, 7, int(row_group[-1]))
    row_ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    col = np.concatenate([np.sort(rng.choice(n_states, c, replace=False)) for c in counts]).astype(np.int64)
    lo = rng.random(col.size) * 0.1
    return row_group, row_ptr, col, lo, lo + 0.5


def model_rows(model) -> list:
    m = model.transition_matrix
    groups = [(m.get_row_group_start(s), m.get_row_group_end(s)) for s in range(model.nr_states)]
    rows = [[(e.column, e.value.lower(), e.value.upper()) for e in m.get_row(r)] for r in range(m.nr_rows)]
    return [groups, rows]


def test_state_chunks_cover_all_states_within_the_budget():
    row_group, row_ptr, *_ = random_csr(200, 0)
    entries_of_state = np.diff(row_ptr[row_group])
    for budget in (1, 5, 17, 100, 10**9):
        chunks = _state_chunks(row_group, row_ptr, budget)
        assert chunks[0][0] == 0 and chunks[-1][1] == 200
        assert all(a[1] == b[0] for a, b in zip(chunks[:-1], chunks[1:]))
        for s0, s1 in chunks:
            assert s1 > s0
            assert entries_of_state[s0:s1].sum() <= budget or s1 == s0 + 1
    assert len(_state_chunks(row_group, row_ptr, 10**9)) == 1
    assert _state_chunks(np.array([0]), np.array([0]), 5) == []


@pytest.mark.parametrize("chunk", [1, 4, 13, 1 << 20])
def test_chunked_memory_build_equals_the_umb_import(monkeypatch, chunk):
    """Chunks smaller than one state's entries (1, 4), a few states (13) and everything at once."""
    row_group, row_ptr, col, lo, hi = random_csr(60, 1)
    labels = {"init": np.array([0, 3]), "accept": np.array([5]), "fail": np.array([6, 7])}
    monkeypatch.setattr(storm, "BUILD_CHUNK_ENTRIES", chunk)
    mem = build_storm_model(row_group, row_ptr, col, lo, hi, labels, "memory")
    umb = build_storm_model(row_group, row_ptr, col, lo, hi, labels, "umb")
    assert mem.nr_states == 60 and mem.nr_transitions == col.size
    assert model_rows(mem) == model_rows(umb)
    for name in ("accept", "fail"):
        assert sorted(mem.labeling.get_states(name)) == sorted(labels[name].tolist())
    assert sorted(mem.initial_states) == [0, 3]


def _imdp_for_synthesis() -> IMDP:
    rng = np.random.default_rng(4)
    n_cells, n_actions, n_succ = 80, 3, 6
    outside, truncated = n_cells, n_cells + 1
    n_rows = n_cells * n_actions
    succ = np.sort(rng.choice(n_cells, size=(n_rows, n_succ), replace=True), axis=1)
    succ[:, -1] = outside
    dup = np.zeros(succ.shape, dtype=bool)
    dup[:, 1:] = succ[:, 1:] == succ[:, :-1]
    p = rng.dirichlet(np.ones(n_succ), size=n_rows)
    p[dup] = 0.0
    p /= p.sum(axis=1, keepdims=True)
    keep = ~dup
    lo, hi = p * 0.7, np.minimum(1.0, p * 1.3 + 1e-3)
    row_ptr = np.concatenate([[0], np.cumsum(keep.sum(axis=1))])
    row_ptr = np.concatenate([row_ptr, row_ptr[-1] + np.array([1, 2])])
    imdp = IMDP(
        n_states=n_cells + 2, action_names=tuple(f"u{i}" for i in range(n_actions)),
        row_group=np.concatenate([np.arange(0, n_rows + 1, n_actions), [n_rows + 1, n_rows + 2]]),
        row_action=np.concatenate([np.tile(np.arange(n_actions), n_cells), [SINK_ACTION, SINK_ACTION]]),
        row_ptr=row_ptr, col=np.concatenate([succ[keep], [outside, truncated]]),
        lo=np.concatenate([lo[keep], [1.0, 1.0]]), hi=np.concatenate([hi[keep], [1.0, 1.0]]),
        propositions=("a", "b"), labels=(np.arange(0, 80, 9), np.arange(4, 80, 13)), n_cells=n_cells,
        special_states={"outside": outside, "truncated": truncated},
    )
    return imdp


def _product_for_synthesis() -> object:
    imdp = _imdp_for_synthesis()
    return build_product(imdp, ltlf_to_dfa("G(!b) & F(a)", imdp.propositions))


@needs_mona
def test_synthesis_does_not_depend_on_the_chunking(monkeypatch):
    product = _product_for_synthesis()
    whole = synthesize(product)  # type: ignore[arg-type]
    monkeypatch.setattr(storm, "BUILD_CHUNK_ENTRIES", 7)
    chunked = synthesize(product)  # type: ignore[arg-type]
    np.testing.assert_array_equal(whole.strategy, chunked.strategy)
    np.testing.assert_array_equal(whole.p_lo, chunked.p_lo)
    np.testing.assert_array_equal(whole.p_hi, chunked.p_hi)
    labels = product_labels(product)  # type: ignore[arg-type]
    assert set(labels) == {"accept", "fail", "init"}


@needs_mona
@pytest.mark.parametrize("chunk", [1, 5, 64])
def test_product_merge_in_chunks_equals_one_chunk(monkeypatch, chunk):
    """The product's rows sorted and merged a few entries at a time: identical arrays."""
    from dkl2prism.spec import product as product_module

    whole = _product_for_synthesis()
    monkeypatch.setattr(product_module, "MERGE_CHUNK_ENTRIES", chunk)
    chunked = _product_for_synthesis()
    for name in ("row_group", "row_action", "row_ptr", "col", "lo", "hi", "pair_cell", "pair_dfa",
                 "initial_state_of_cell"):
        np.testing.assert_array_equal(getattr(whole, name), getattr(chunked, name), err_msg=name)
    # the merged rows are a valid IMDP (strictly ascending columns, Σ lo ≤ 1 ≤ Σ hi) and some entries were merged
    imdp = whole.as_imdp()
    IMDP(**{f: getattr(imdp, f) for f in ("n_states", "action_names", "row_group", "row_action", "row_ptr", "col",
                                         "lo", "hi", "propositions", "labels", "n_cells")})
    source = _imdp_for_synthesis()
    q = whole.pair_cell[4:]
    unmerged = 4 + int(np.diff(source.row_ptr)[_ranges(source.row_group[q], np.diff(source.row_group)[q])].sum())
    assert whole.n_transitions < unmerged


# ---------------------------------------------------------------------------------------------------
# [synthesis] no_guarantee_action: the action taken where no action guarantees anything
# ---------------------------------------------------------------------------------------------------


def hopeless_world():
    """Actions sort as ("down", "up"): "down" has the lowest index. Cell 0: "down" reaches the goal (cell 2,
    a) w.p. ≥ 0.3, else the obstacle (cell 1, b); "up" leaves X. Cell 3 has no guarantee: "up" reaches a
    w.p. in [1e-12, 0.4], else b (p̌ = 1e-12, p̂ = 0.4); "down" stays or reaches b (p̌ = p̂ = 0). Cell 4:
    "down" reaches a surely."""
    outside = 5
    rows = {
        0: {"up": {outside: (1.0, 1.0)}, "down": {2: (0.3, 0.9), 1: (0.1, 0.7)}},
        3: {"up": {1: (0.6, 1.0), 2: (1e-12, 0.4)}, "down": {1: (0.6, 1.0), 3: (1e-3, 0.4)}},
        4: {"up": {outside: (1.0, 1.0)}, "down": {2: (1.0, 1.0)}},
    }
    return imdp_from_rows(rows, 5, {"a": [2], "b": [1], "c": [3]}, {"outside": outside, "truncated": 6})


@needs_mona
@pytest.mark.parametrize("engine", ["certified", "storm"])
def test_lowest_index_only_where_hopeless_by_hand(engine):
    product = build_product(hopeless_world(), ltlf_to_dfa("G(!b) & F(a)", ("a", "b", "c")))
    storm = synthesize(product, precision=1e-9, engine=engine)
    lowest = synthesize(product, precision=1e-9, no_guarantee_action="lowest", engine=engine)
    cell = product.initial_state_of_cell
    down = product.action_names.index("down")
    # cells 0 and 4 have a guarantee (0.3 and 1): both rules keep the action that gives it
    for c, expect in ((0, 0.3), (4, 1.0)):
        assert storm.strategy[cell[c]] == lowest.strategy[cell[c]] == down
        assert storm.p_lo[cell[c]] == pytest.approx(expect, abs=1e-8)
        assert lowest.p_lo[cell[c]] == pytest.approx(expect, abs=1e-8)
    # cell 3: no action guarantees more than 1e-12; "lowest" takes "down": p̌ = p̂ = 0 by hand
    c3 = cell[3]
    assert lowest.strategy[c3] == down
    assert lowest.p_lo[c3] == pytest.approx(0.0, abs=1e-9)
    assert lowest.p_hi[c3] == pytest.approx(0.0, abs=1e-8)
    assert storm.p_lo[c3] == pytest.approx(0.0, abs=1e-9)
    if storm.strategy[c3] != down:  # Storm's pick among the tied actions: "up" has p̂ = 0.4
        assert storm.p_hi[c3] == pytest.approx(0.4, abs=1e-7)
    ref_lo, _ref_hi, ref_no_fail = _reference_bounds(product, lowest.strategy)
    np.testing.assert_allclose(lowest.p_lo, ref_lo, atol=1e-7)
    np.testing.assert_allclose(lowest.p_hi, ref_no_fail, atol=1e-7)


def test_rows_changed_only_at_flagged_states():
    imdp = random_imdp(40, 4, 5, seed=3)
    product = build_product(imdp, ltlf_to_dfa("G(!b) & F(a)", imdp.propositions)) if shutil.which("mona") else None
    if product is None:
        pytest.skip("mona is not installed")
    rng = np.random.default_rng(0)
    rows = np.array([rng.integers(product.row_group[s], product.row_group[s + 1]) for s in range(product.n_states)])
    flags = rng.random(product.n_states) < 0.5
    new = lowest_rows_where_hopeless(product, rows, flags)
    np.testing.assert_array_equal(new[~flags], rows[~flags])
    for s in np.flatnonzero(flags):
        group = np.arange(product.row_group[s], product.row_group[s + 1])
        assert new[s] == group[np.argmin(product.row_action[group])]
    with pytest.raises(Exception, match="one row and one flag"):
        lowest_rows_where_hopeless(product, rows[:-1], flags)


@needs_mona
@pytest.mark.parametrize("seed,engine", [(0, "certified"), (1, "certified"), (2, "storm")])
def test_lowest_rule_keeps_p_lo_and_its_bounds_are_sound(seed, engine):
    """p̌ of the new strategy is within the precision of the kept strategy's everywhere (the proof in
    lowest_rows_where_hopeless), and its p̌/p̂ bracket the reference values of that strategy."""
    imdp = random_imdp(200, 4, 6, seed, width=0.9)
    product = build_product(imdp, ltlf_to_dfa("G(!b) & F(a) & F(c)", imdp.propositions))
    storm = synthesize(product, precision=1e-9, engine=engine)
    lowest = synthesize(product, precision=1e-9, no_guarantee_action="lowest", engine=engine)
    opt = reachability(product, [product.accept]).values
    assert np.all(lowest.p_lo >= storm.p_lo - 2e-8)
    hopeless = opt <= 1e-9
    assert hopeless.sum() > 0
    ref_lo, _ref_hi, ref_no_fail = _reference_bounds(product, lowest.strategy)
    assert np.all(lowest.p_lo <= ref_lo + 1e-9)
    assert np.all(lowest.p_hi >= ref_no_fail - 1e-9)


def test_config_engine_keys(tmp_path):
    assert SynthesisConfig().engine == "certified" and SynthesisConfig().storm_precision == 1e-3
    base = 'name = "t"\nsystem = "sys2d"\nformula = "F(a)"\n[regions]\na = [[[-0.5, 0.5], [-0.5, 0.5]]]\n'
    spec = tmp_path / "t.toml"
    spec.write_text(base + '[synthesis]\nengine = "storm"\nstorm_precision = 1e-4\n')
    task = load_task(spec)
    assert task.synthesis.engine == "storm" and task.synthesis.storm_precision == 1e-4
    for bad, match in (('engine = "vi"', "synthesis.engine must be one of 'certified', 'storm'"),
                       ("storm_precision = 0", "synthesis.storm_precision must be in"),
                       ("storm_precision = 1.5", "synthesis.storm_precision must be in")):
        spec.write_text(base + f"[synthesis]\n{bad}\n")
        with pytest.raises(ConfigError, match=match):
            load_task(spec)
    with pytest.raises(ConfigError, match="engine"):
        synthesize(None, engine="vi")  # type: ignore[arg-type]


def test_config_rejects_an_unknown_rule(tmp_path):
    assert SynthesisConfig().no_guarantee_action == "storm"
    spec = tmp_path / "t.toml"
    spec.write_text('name = "t"\nsystem = "sys2d"\nformula = "F(a)"\n[regions]\na = [[[-0.5, 0.5], [-0.5, 0.5]]]\n'
                    '[synthesis]\nno_guarantee_action = "random"\n')
    with pytest.raises(ConfigError, match="no_guarantee_action must be one of 'storm', 'lowest'"):
        load_task(spec)
    with pytest.raises(ConfigError, match="no_guarantee_action"):
        synthesize(None, no_guarantee_action="random")  # type: ignore[arg-type]
