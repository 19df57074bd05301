"""[synthesis] no_guarantee_action: which action the strategy takes where no action guarantees anything."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from test_synthesis import _reference_bounds, imdp_from_rows, random_imdp

from dkl2prism.config import SynthesisConfig, load_task
from dkl2prism.errors import ConfigError
from dkl2prism.spec import build_product, ltlf_to_dfa
from dkl2prism.synthesis import synthesize
from dkl2prism.synthesis.reference import reachability
from dkl2prism.synthesis.storm import lowest_rows_where_hopeless

needs_mona = pytest.mark.skipif(shutil.which("mona") is None, reason="mona is not installed")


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
