"""LTLf → DFA through MONA (spec/dfa.py): the benchmark formulas' automata, brute-force semantics, the warnings
of unsatisfiable and valid formulas, syntax and tool errors, and the DFA constructor's checks."""

from __future__ import annotations

import itertools
import shutil
import warnings

import numpy as np
import pytest

from dkl2prism.errors import ConfigError, SpecError, ToolError
from dkl2prism.spec import DFA, ltlf_to_dfa
from dkl2prism.spec import dfa as dfa_module

needs_mona = pytest.mark.skipif(shutil.which("mona") is None, reason="mona is not installed")


# -- DFA ------------------------------------------------------------------------------------------------


@needs_mona
def test_phi2_dfa_has_five_states_one_accepting_one_rejecting():
    dfa = ltlf_to_dfa("G(!b) & F(a) & F(c)", ["a", "b", "c", "d"])
    assert dfa.propositions == ("a", "b", "c")
    assert dfa.n_states == 5 and dfa.delta.shape == (5, 8)
    assert dfa.accepting.sum() == 1 and dfa.rejecting.sum() == 1
    rej = int(np.flatnonzero(dfa.rejecting)[0])
    assert np.all(dfa.delta[rej] == rej)  # the rejecting state is a sink
    s0 = dfa.initial
    # semantics checked letter by letter: b anywhere rejects; a then c (or together) accepts
    assert dfa.rejecting[dfa.step(s0, {"b"})] and dfa.rejecting[dfa.step(s0, {"a", "b"})]
    assert dfa.accepting[dfa.step(s0, {"a", "c"})]
    s_a = dfa.step(s0, {"a"})
    assert not dfa.accepting[s_a] and dfa.accepting[dfa.step(s_a, {"c"})]
    assert dfa.step(s_a, set()) == s_a and dfa.step(s_a, {"a"}) == s_a
    assert dfa.rejecting[dfa.step(s_a, {"b", "c"})]
    s_c = dfa.step(s0, {"c", "d"})  # d is not in the formula: ignored
    assert s_c not in (s0, s_a) and dfa.accepting[dfa.step(s_c, {"a"})]
    assert dfa.letter_of({"c", "a", "zzz"}) == 0b101


@needs_mona
def test_phi1_dfa_and_brute_force_semantics():
    dfa = ltlf_to_dfa("G(!b) & F(a)", ["a", "b"])
    assert dfa.n_states in (3, 4) and dfa.accepting.sum() >= 1 and dfa.rejecting.sum() == 1
    # every word of length <= 4: some prefix satisfies G(!b) & F(a) iff the DFA visits an accepting state
    letters = [set(), {"a"}, {"b"}, {"a", "b"}]
    for n in range(1, 5):
        for word in itertools.product(letters, repeat=n):
            truth = any(all("b" not in w for w in word[: k + 1]) and any("a" in w for w in word[: k + 1])
                        for k in range(n))
            s, visited = dfa.initial, False
            for w in word:
                s = dfa.step(s, w)
                visited |= bool(dfa.accepting[s])
            assert visited == truth, word


@needs_mona
def test_until_and_absorbing_helpers():
    dfa = ltlf_to_dfa("a U b", ["a", "b"])
    acc = np.flatnonzero(dfa.accepting)
    assert dfa.absorbing_accepting[acc].all()
    assert dfa.step(dfa.initial, {"b"}) in acc
    assert dfa.rejecting[dfa.step(dfa.initial, set())]
    assert dfa.step(dfa.initial, {"a"}) == dfa.initial


@needs_mona
@pytest.mark.parametrize("formula", ["F(a) & G(!a)", "a & !a", "false"])
def test_unsatisfiable_formula_warns(formula):
    with pytest.warns(UserWarning, match="unsatisfiable"):
        dfa = ltlf_to_dfa(formula, ["a"])
    assert not dfa.accepting.any() or dfa.rejecting[np.unique(dfa.delta[dfa.initial])].all()


@needs_mona
@pytest.mark.parametrize("formula", ["F(a) | !F(a)", "true", "X(true)"])
def test_valid_formula_warns(formula):
    with pytest.warns(UserWarning, match="every trace"):
        ltlf_to_dfa(formula, ["a"])


@needs_mona
def test_non_trivial_formula_does_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ltlf_to_dfa("G(!b) & F(a)", ["a", "b"])


@pytest.mark.parametrize(
    "formula, where",
    [("F(a) & G(!b", "at the end of the formula"), ("a -> -> b", "at character 5"), ("G(!Goal)", "at character 3"),
     ("a b", "at character 2")],
)
def test_syntax_error_names_position_and_formula(formula, where):
    with pytest.raises(SpecError) as err:
        ltlf_to_dfa(formula, ["a", "b"])
    msg = str(err.value)
    assert where in msg and repr(formula) in msg and "^" in msg


def test_empty_formula_is_spec_error():
    with pytest.raises(SpecError, match="empty"):
        ltlf_to_dfa("   ", ["a"])


def test_unknown_proposition_lists_regions():
    with pytest.raises(SpecError) as err:
        ltlf_to_dfa("G(!obstacle) & F(goal)", ["goal", "wall"])
    msg = str(err.value)
    assert "'obstacle'" in msg and "goal, wall" in msg and "'goal'" not in msg.split("regions")[0]


def test_missing_mona_is_tool_error(monkeypatch):
    monkeypatch.setattr(dfa_module.shutil, "which", lambda name: None)
    with pytest.raises(ToolError, match="apt-get install -y mona"):
        ltlf_to_dfa("F(a)", ["a"])


@needs_mona
def test_mona_timeout_is_tool_error():
    with pytest.raises(ToolError, match="did not finish"):
        ltlf_to_dfa("G(!b) & F(a) & F(c)", ["a", "b", "c"], timeout_s=1e-9)


@pytest.mark.parametrize("bad", [0, -1.0, float("nan"), "5"])
def test_bad_timeout_is_config_error(bad):
    with pytest.raises(ConfigError, match="positive"):
        ltlf_to_dfa("F(a)", ["a"], timeout_s=bad)


@needs_mona
def test_mona_runs_outside_the_package_dir(tmp_path, monkeypatch):
    import ltlf2dfa

    pkg = __import__("pathlib").Path(ltlf2dfa.__file__).parent
    before = set(pkg.iterdir())
    monkeypatch.chdir(tmp_path)
    ltlf_to_dfa("F(a)", ["a"])
    assert set(pkg.iterdir()) == before and not list(tmp_path.iterdir())


def test_dfa_constructor_checks_shapes():
    with pytest.raises(SpecError):
        DFA("x", ("a",), 2, 0, np.array([False, True]), np.zeros((2, 3), dtype=int))
    with pytest.raises(SpecError):
        DFA("x", ("b", "a"), 1, 0, np.array([False]), np.zeros((1, 4), dtype=int))
