"""The smaller model Storm gets (synthesis/prune.py, ``synthesis.storm_prune``): a valid IMDP whose rows
contain the image of the full rows, Storm's values on it below those on the full product, the same
certified p̌ either way where the improvement converges, and clear errors for bad settings."""

from __future__ import annotations

import dataclasses
import inspect
import shutil
from fractions import Fraction

import numpy as np
import pytest

from dkl2prism.config import SynthesisConfig, load_task
from dkl2prism.errors import ConfigError, ImdpError
from dkl2prism.spec import build_product, ltlf_to_dfa
from dkl2prism.spec.product import N_SINKS, Product
from dkl2prism.synthesis import storm, synthesize
from dkl2prism.synthesis.bellman import Rows
from dkl2prism.synthesis.prune import check_prune_threshold, prune_small_entries
from tests.synthesis.test_certified import product_from_rows
from tests.synthesis.test_storm import random_imdp

needs_mona = pytest.mark.skipif(shutil.which("mona") is None, reason="mona is not installed")
ACCEPT, REJECT, OUTSIDE, TRUNCATED = 0, 1, 2, 3


def tailed_product(seed: int, n_live: int = 8, n_actions: int = 3, tau: float = 1e-3) -> Product:
    """Rows with a few large entries and a tail of entries with hi around ``tau`` (some below, some above),
    lower bounds down to 1e-300, "truncated" in some rows and not in others, and sinks as successors."""
    rng = np.random.default_rng(seed)
    live = np.arange(N_SINKS, N_SINKS + n_live)
    rows = []
    for _ in range(n_live):
        state_rows = []
        for _ in range(n_actions):
            big = rng.choice(live, size=int(rng.integers(1, 3)), replace=False)
            tail = rng.choice(np.setdiff1d(live, big), size=int(rng.integers(0, n_live - 2)), replace=False)
            sinks = rng.choice([ACCEPT, REJECT, OUTSIDE, TRUNCATED], size=int(rng.integers(1, 4)), replace=False)
            row: dict[int, tuple[float, float]] = {}
            for t in tail:  # tiny successors, a few of them above τ
                hi = float(tau * 10.0 ** rng.uniform(-3, 0.5))
                row[int(t)] = (float(hi * 10.0 ** -rng.integers(0, 300)), hi)
            for t in sinks:  # sinks: never dropped, whatever their bound
                hi = float(10.0 ** rng.uniform(-6, -1))
                row[int(t)] = (hi / 2, hi)
            used_lo = sum(v[0] for v in row.values())
            p = rng.dirichlet(np.ones(big.size)) * (1.0 - used_lo)
            for t, q in zip(big, p):
                row[int(t)] = (float(q * rng.uniform(0.5, 1.0)), float(min(1.0, q * 1.5 + 0.05)))
            state_rows.append(row)
        rows.append(state_rows)
    return product_from_rows(rows)


def row_dicts(product: Product, r: int) -> dict[int, tuple[float, float]]:
    a, b = int(product.row_ptr[r]), int(product.row_ptr[r + 1])
    return {int(c): (float(x), float(y)) for c, x, y in zip(product.col[a:b], product.lo[a:b], product.hi[a:b])}


def vertex(lo: list[Fraction], hi: list[Fraction], order: np.ndarray) -> list[Fraction]:
    """The distribution of the box {lo ≤ p ≤ hi, Σ p = 1} that fills the entries in ``order`` greedily."""
    p = list(lo)
    room = 1 - sum(lo, Fraction(0))
    for i in order:
        add = min(hi[i] - lo[i], room)
        p[i] += add
        room -= add
    assert room == 0
    return p


@pytest.mark.parametrize("seed", range(6))
def test_the_pruned_rows_are_valid_and_contain_the_image_of_the_full_rows(seed):
    tau = 1e-3
    full = tailed_product(seed, tau=tau)
    pruned, dropped = prune_small_entries(full, tau)
    small = (full.hi < tau) & (full.col >= N_SINKS)
    assert dropped == int(small.sum()) > 0
    # same states, rows and actions: a strategy of one is a strategy of the other, row for row
    for f in ("n_states", "row_group", "row_action", "pair_cell", "initial_state_of_cell"):
        assert np.array_equal(np.asarray(getattr(pruned, f)), np.asarray(getattr(full, f)))
    assert pruned.n_transitions < full.n_transitions
    Rows.of(pruned)  # every row finite, positive lower bounds, Σ lo ≤ 1 ≤ Σ hi
    assert float(pruned.lo.min()) > 0.0
    assert not np.any((pruned.hi < tau) & (pruned.col >= N_SINKS))
    rng = np.random.default_rng(seed)
    for r in range(full.n_rows):
        old, new = row_dicts(full, r), row_dicts(pruned, r)
        cols = list(pruned.col[pruned.row_ptr[r]:pruned.row_ptr[r + 1]])
        assert cols == sorted(set(cols))  # strictly ascending
        gone = [c for c, (_, h) in old.items() if h < tau and c >= N_SINKS]
        assert set(new) == (set(old) - set(gone)) | ({TRUNCATED} if gone else set())
        assert all(new[c] == old[c] for c in new if c != TRUNCATED)  # kept entries keep their bits
        if not gone:
            assert new.get(TRUNCATED) == old.get(TRUNCATED)
            continue
        lumped = gone + ([TRUNCATED] if TRUNCATED in old else [])
        exact_lo = sum((Fraction(old[c][0]) for c in lumped), Fraction(0))
        exact_hi = sum((Fraction(old[c][1]) for c in lumped), Fraction(0))
        low, up = new[TRUNCATED]
        assert 0 < Fraction(low) <= exact_lo and Fraction(up) >= min(Fraction(1), exact_hi)
        # every vertex of the full row (and so every distribution) moved to "truncated" lies in the new box
        keys = sorted(old)
        lo_f, hi_f = [Fraction(old[c][0]) for c in keys], [Fraction(old[c][1]) for c in keys]
        for _ in range(6):
            p = dict(zip(keys, vertex(lo_f, hi_f, rng.permutation(len(keys)))))
            image = {c: p[c] for c in new if c != TRUNCATED}
            image[TRUNCATED] = sum((p[c] for c in lumped), Fraction(0))
            assert all(Fraction(new[c][0]) <= image[c] <= Fraction(new[c][1]) for c in new)


def test_the_lump_is_rounded_outward_and_keeps_a_positive_lower_bound():
    # lower bounds at the smallest subnormal: L stays positive; upper bounds whose float sum rounds below the
    # exact sum: U must still be above it
    third = float.fromhex("0x1.5555555555555p-2")  # the double nearest 1/3, below it
    row = {4: (0.5, 1.0), 5: (5e-324, 1e-4), 6: (5e-324, 1e-4), 7: (5e-324, 1e-4), TRUNCATED: (5e-324, third * 1e-4)}
    product = product_from_rows([[row], [{4: (1.0, 1.0)}], [{5: (1.0, 1.0)}], [{6: (1.0, 1.0)}]])
    pruned, dropped = prune_small_entries(product, 1e-3)
    assert dropped == 3
    low, up = row_dicts(pruned, N_SINKS)[TRUNCATED]
    assert low > 0.0
    exact_hi = 3 * Fraction(1e-4) + Fraction(third * 1e-4)
    assert Fraction(up) >= exact_hi and up <= 1.0


def test_nothing_to_drop_or_tau_zero_gives_the_product_itself():
    full = tailed_product(0)
    assert prune_small_entries(full, 0.0) == (full, 0)
    assert prune_small_entries(full, 1e-30) == (full, 0)


@pytest.mark.parametrize("seed", range(5))
def test_storm_on_the_pruned_model_is_below_storm_on_the_full_one(seed):
    full = tailed_product(seed, n_live=10)
    labels = storm.product_labels(full)
    values = {}
    for tau in (0.0, 1e-3, 1e-2):
        model_of = prune_small_entries(full, tau)[0]
        model = storm.build_storm_model(model_of.row_group, model_of.row_ptr, model_of.col, model_of.lo, model_of.hi,
                                        labels, "memory")
        values[tau] = storm.check_reachability(model, "accept", "ROBUST", precision=1e-12)[0]
    # Storm's value iteration approaches each value from below: 1e-9 covers where it stopped
    assert np.all(values[1e-3] <= values[0.0] + 1e-9) and np.all(values[1e-2] <= values[1e-3] + 1e-9)
    assert np.any(values[1e-2] < values[0.0] - 1e-6)  # and pruning is not a no-op here


@needs_mona
@pytest.mark.parametrize("seed", range(3))
def test_the_certified_p_lo_is_the_same_with_and_without_pruning(seed):
    imdp = random_imdp(60, 3, 8, seed, width=0.6)
    product = build_product(imdp, ltlf_to_dfa("G(!b) & F(a)", imdp.propositions))
    whole = synthesize(product, storm_prune=0.0)
    tau = float(np.quantile(product.hi[product.col >= N_SINKS], 0.4))  # drops 40 % of the entries
    pruned = synthesize(product, storm_prune=tau)
    rec = pruned.record()
    assert rec["certified"] and rec["storm_model"]["pruned_below"] == tau
    assert rec["storm_model"]["transitions"] < product.n_transitions == whole.record()["storm_model"]["transitions"]
    assert rec["storm_model"]["states"] == product.n_states and rec["storm_model"]["entries_pruned"] > 0
    assert np.max(np.abs(pruned.p_lo - whole.p_lo)) <= 1e-9
    assert np.max(np.abs(pruned.cell_p_lo - whole.cell_p_lo)) <= 1e-9
    assert np.all(pruned.p_star >= pruned.p_lo) and np.all(pruned.p_hi >= pruned.p_lo)


def test_pruning_is_off_by_default_and_the_record_says_what_storm_got():
    full = tailed_product(1)
    default = inspect.signature(synthesize).parameters["storm_prune"].default
    assert default == SynthesisConfig().storm_prune == 0.0  # measured: it does not pay (BENCHMARKS)
    rec = synthesize(full).record()["storm_model"]
    assert rec == {"states": full.n_states, "choices": full.n_rows, "transitions": full.n_transitions,
                   "pruned_below": 0.0, "entries_pruned": 0}
    assert synthesize(full, engine="storm", storm_prune=1e-3).record()["storm_model"]["entries_pruned"] > 0


@pytest.mark.parametrize("bad", [-1e-3, 1.0, 2, float("nan"), True, "1e-4", None])
def test_bad_thresholds_are_refused(bad):
    if bad is not None:
        with pytest.raises(ConfigError, match="must be a number in"):
            check_prune_threshold(bad)
        with pytest.raises(ConfigError, match="must be a number in"):
            synthesize(tailed_product(0), storm_prune=bad)


def test_zero_lower_bounds_are_refused():
    full = tailed_product(0)
    lo = full.lo.copy()
    lo[int(np.argmin(full.hi))] = 0.0
    with pytest.raises(ImdpError, match="lower bound > 0"):
        prune_small_entries(dataclasses.replace(full, lo=lo), 1e-3)


def test_the_config_key_is_read_checked_and_part_of_the_stage_key(tmp_path):
    base = 'name = "t"\nsystem = "sys2d"\nformula = "F(a)"\n[regions]\na = [[[-0.5, 0.5], [-0.5, 0.5]]]\n'
    spec = tmp_path / "t.toml"
    spec.write_text(base + "[synthesis]\nstorm_prune = 1e-5\n")
    assert load_task(spec).synthesis.storm_prune == 1e-5
    spec.write_text(base + "[synthesis]\nstorm_prune = 0\n")
    assert load_task(spec).synthesis.storm_prune == 0.0
    for bad, match in (("storm_prune = -1e-4", "synthesis.storm_prune must be in"),
                       ("storm_prune = 1", "synthesis.storm_prune must be in"),
                       ('storm_prune = "off"', "synthesis.storm_prune")):
        spec.write_text(base + f"[synthesis]\n{bad}\n")
        with pytest.raises(ConfigError, match=match):
            load_task(spec)
    # the synthesis stage's cache key covers every [synthesis] field (dataclasses.asdict), this one included
    assert "storm_prune" in dataclasses.asdict(SynthesisConfig())


@needs_mona
@pytest.mark.parametrize("engine", ["certified", "storm"])
def test_the_synthesis_stage_hands_the_setting_to_storm_and_records_it(tmp_path, engine):
    from dkl2prism.synthesis.stage import make_dfa, synthesize_round

    spec = tmp_path / "t.toml"
    spec.write_text('name = "t"\nsystem = "sys2d"\nformula = "G(!b) & F(a)"\n[regions]\n'
                    'a = [[[-0.5, 0.5], [-0.5, 0.5]]]\nb = [[[1.0, 1.5], [1.0, 1.5]]]\n'
                    f'[synthesis]\nengine = "{engine}"\nstorm_prune = 1e-2\n')
    task = load_task(spec)
    imdp = random_imdp(40, 2, 8, 0, width=0.6, props=("a", "b"))
    record = synthesize_round(task, imdp, make_dfa(task)).record
    # the "storm" engine keeps Storm's strategy unimproved, so it never prunes
    expect = 1e-2 if engine == "certified" else 0.0
    assert record["storm_model"]["pruned_below"] == expect
    assert (record["storm_model"]["entries_pruned"] > 0) == (engine == "certified")
    assert record["certified"]
