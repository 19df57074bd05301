"""IMDP file formats: Storm reads our DRN with identical counts and bit-identical intervals; our DRN and
PRISM readers give back the identical IMDP; malformed files fail with the file and line named."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from dkl2prism.errors import ImdpError
from dkl2prism.imdp.drn import read_drn, write_drn
from dkl2prism.imdp.model import IMDP, SINK_ACTION
from dkl2prism.imdp.prism import cells_path, prism_paths, read_prism, write_prism

try:
    import stormpy
    import stormpy.io

    HAVE_STORM = True
except ImportError:  # pragma: no cover - stormpy is a dependency, but say why the test is skipped
    HAVE_STORM = False
needs_storm = pytest.mark.skipif(not HAVE_STORM, reason="stormpy is not installed")

# values that stress a decimal round trip: smallest normal/subnormal, 1 - ulp, thirds, tenths
TRICKY = np.array([2.2250738585072014e-308, 5e-324, 1 - 2**-53, 1 / 3, 0.1, 0.7, 1e-17, 0.30000000000000004])


def random_imdp(n_cells: int = 40, n_actions: int = 3, k: int = 6, dim: int = 2, seed: int = 0,
                special: tuple[str, ...] = ("outside", "truncated"), action_names: tuple[str, ...] | None = None,
                boxes: bool = True) -> IMDP:
    """A valid random IMDP: k distinct sorted successors per cell row, intervals around a random p."""
    rng = np.random.default_rng(seed)
    S = n_cells + len(special)
    R_cells = n_cells * n_actions
    k = min(k, S)
    cols = np.sort(np.argsort(rng.random((R_cells, S)), axis=1)[:, :k], axis=1)
    p = rng.dirichlet(np.ones(k), size=R_cells)
    lo = np.clip(p - rng.random(p.shape) * 0.05, 0, 1)
    hi = np.clip(p + rng.random(p.shape) * 0.05, 0, 1)
    lo[0] = np.minimum(lo[0], [2.2250738585072014e-308, 5e-324, 1e-17, 0.1, 0.0, 1 / 3][:k])  # tiny lower bounds
    n_sp = len(special)
    row_ptr = np.concatenate([np.arange(0, R_cells * k + 1, k), R_cells * k + np.arange(1, n_sp + 1)])
    row_group = np.concatenate([np.arange(0, R_cells + 1, n_actions), R_cells + np.arange(1, n_sp + 1)])
    names = action_names or tuple(f"a{i}" for i in range(n_actions))
    low = rng.normal(size=(n_cells, dim))
    return IMDP(
        n_states=S, action_names=names, row_group=row_group,
        row_action=np.concatenate([np.tile(np.arange(n_actions), n_cells), np.full(n_sp, SINK_ACTION)]),
        row_ptr=row_ptr, col=np.concatenate([cols.ravel(), np.arange(n_cells, S)]),
        lo=np.concatenate([lo.ravel(), np.ones(n_sp)]), hi=np.concatenate([hi.ravel(), np.ones(n_sp)]),
        propositions=("goal", "obstacle", "never"),
        labels=(np.arange(0, n_cells, 7), np.arange(3, n_cells, 5), np.zeros(0, dtype=np.int64)),
        n_cells=n_cells, special_states={name: n_cells + i for i, name in enumerate(special)},
        cell_lower=low if boxes else None, cell_upper=low + rng.random((n_cells, dim)) if boxes else None,
    )


def grid_imdp() -> IMDP:
    """random_imdp(4 cells, 2 actions, 3 successors) on the 2x2 grid of [0, 1]^2 (the .sta gets indices)."""
    import dataclasses

    lower = np.array([[0.0, 0.0], [0.5, 0.0], [0.0, 0.5], [0.5, 0.5]])
    return dataclasses.replace(random_imdp(n_cells=4, n_actions=2, k=3), cell_lower=lower, cell_upper=lower + 0.5)


def assert_same_imdp(a: IMDP, b: IMDP) -> None:
    """Field-by-field identity; float arrays compared bit for bit."""
    for name in ("n_states", "n_cells", "action_names", "propositions", "special_states"):
        assert getattr(a, name) == getattr(b, name), name
    for name in ("row_group", "row_action", "row_ptr", "col"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    for name in ("lo", "hi", "cell_lower", "cell_upper"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype == np.float64 and x.shape == y.shape, name
            assert np.array_equal(x.view(np.uint64), y.view(np.uint64)), name  # bit-identical
    assert len(a.labels) == len(b.labels)
    for la, lb in zip(a.labels, b.labels):
        assert np.array_equal(la, lb)


# ---------------------------------------------------------------------------------------------------
# DRN
# ---------------------------------------------------------------------------------------------------


def test_drn_round_trip_is_identical(tmp_path: Path) -> None:
    m = random_imdp()
    write_drn(m, tmp_path / "m.drn")
    assert_same_imdp(m, read_drn(tmp_path / "m.drn"))


def test_drn_round_trip_without_boxes_and_odd_action_names(tmp_path: Path) -> None:
    m = random_imdp(n_cells=5, action_names=("phi=+0.50", "a%1", "phi=-1.0e-3"), boxes=False, special=("fail",))
    write_drn(m, tmp_path / "m.drn")
    back = read_drn(tmp_path / "m.drn")
    assert_same_imdp(m, back)
    assert back.cell_lower is None


def test_drn_text_layout_by_hand(tmp_path: Path) -> None:
    # 2 cells + outside: hand-written expectations of every line of the model section
    m = IMDP(n_states=3, action_names=("left", "right"), row_group=np.array([0, 2, 3, 4]),
             row_action=np.array([0, 1, 0, SINK_ACTION]), row_ptr=np.array([0, 2, 3, 5, 6]),
             col=np.array([0, 2, 1, 0, 1, 2]), lo=np.array([0.25, 0.5, 1.0, 0.1, 0.7, 1.0]),
             hi=np.array([0.5, 0.75, 1.0, 0.3, 0.9, 1.0]), propositions=("goal",), labels=(np.array([1]),),
             n_cells=2, special_states={"outside": 2})
    text = write_drn(m, tmp_path / "m.drn").read_text()
    model = text[text.index("@type: MDP"):]
    assert model == (
        "@type: MDP\n@value_type: double-interval\n@parameters\n\n@reward_models\n\n@nr_states\n3\n@nr_choices\n4\n"
        "@model\n"
        "state 0 init\n\taction left\n\t\t0 : [0.25, 0.5]\n\t\t2 : [0.5, 0.75]\n\taction right\n\t\t1 : [1, 1]\n"
        "state 1 init goal\n\taction left\n\t\t0 : [0.10000000000000001, 0.29999999999999999]\n"
        "\t\t1 : [0.69999999999999996, 0.90000000000000002]\n"
        "state 2 outside\n\taction sink\n\t\t2 : [1, 1]\n"
    )
    assert "//# actions left right\n" in text and "//# special outside 2\n" in text
    assert_same_imdp(m, read_drn(tmp_path / "m.drn"))


@needs_storm
def test_storm_reads_our_drn_identically(tmp_path: Path) -> None:
    m = random_imdp(n_cells=12, n_actions=2, k=4, action_names=("phi=+0.50", "b"))
    path = write_drn(m, tmp_path / "m.drn")
    options = stormpy.io.DirectEncodingParserOptions()
    options.build_choice_labeling = True
    sm = stormpy.build_model_from_drn[stormpy.Interval](path, options=options)
    assert (sm.nr_states, sm.nr_choices, sm.nr_transitions) == (m.n_states, m.n_rows, m.n_transitions)
    # labels: init on the cells, propositions, special-state names
    assert sorted(sm.labeling.get_states("init")) == list(range(m.n_cells))
    for p, states in zip(m.propositions, m.labels):
        if len(states):
            assert sorted(sm.labeling.get_states(p)) == states.tolist()
    for name, s in m.special_states.items():
        assert list(sm.labeling.get_states(name)) == [s]
    # every row: its action name; every entry: successor and bit-identical interval
    tm = sm.transition_matrix
    row_state = m.row_state
    for r in range(m.n_rows):
        s = int(row_state[r])
        assert tm.get_row_group_start(s) == m.row_group[s]
        assert sm.choice_labeling.get_labels_of_choice(r) == {m.action_name(int(m.row_action[r]))}
        entries = list(tm.get_row(r))
        e0, e1 = m.row_ptr[r], m.row_ptr[r + 1]
        assert [e.column for e in entries] == m.col[e0:e1].tolist()
        assert [e.value.lower() for e in entries] == m.lo[e0:e1].tolist()
        assert [e.value.upper() for e in entries] == m.hi[e0:e1].tolist()


def tricky_imdp() -> IMDP:
    # one row per tricky value t: successors (0, 1) with intervals [t, t] and [0, 1]
    n = len(TRICKY)
    return IMDP(n_states=2, action_names=tuple(f"t{i}" for i in range(n)), row_group=np.array([0, n, n + 1]),
                row_action=np.append(np.arange(n), 0), row_ptr=np.arange(0, 2 * n + 3, 2),
                col=np.tile([0, 1], n + 1), lo=np.append(np.stack([TRICKY, np.zeros(n)], 1).ravel(), [0.5, 0.5]),
                hi=np.append(np.stack([TRICKY, np.ones(n)], 1).ravel(), [0.5, 0.5]), propositions=(), labels=(),
                n_cells=2)


@needs_storm
def test_storm_reads_tricky_floats_bit_identically(tmp_path: Path) -> None:
    m = tricky_imdp()
    path = write_drn(m, tmp_path / "t.drn")
    sm = stormpy.build_model_from_drn[stormpy.Interval](path, options=stormpy.io.DirectEncodingParserOptions())
    tm = sm.transition_matrix
    got_lo = [e.value.lower() for r in range(m.n_rows) for e in tm.get_row(r)]
    got_hi = [e.value.upper() for r in range(m.n_rows) for e in tm.get_row(r)]
    assert np.array_equal(np.array(got_lo).view(np.uint64), m.lo.view(np.uint64))
    assert np.array_equal(np.array(got_hi).view(np.uint64), m.hi.view(np.uint64))


def test_tricky_floats_round_trip_in_both_formats(tmp_path: Path) -> None:
    m = tricky_imdp()
    write_drn(m, tmp_path / "t.drn")
    assert_same_imdp(m, read_drn(tmp_path / "t.drn"))
    write_prism(m, tmp_path / "t")
    assert_same_imdp(m, read_prism(tmp_path / "t"))


def _drn_lines(tmp_path: Path) -> tuple[Path, list[str]]:
    m = random_imdp(n_cells=4, n_actions=2, k=3)
    path = write_drn(m, tmp_path / "m.drn")
    return path, path.read_text().splitlines()


def _line_of(lines: list[str], prefix: str, nth: int = 0) -> int:
    hits = [i for i, line in enumerate(lines) if line.startswith(prefix)]
    return hits[nth]


@pytest.mark.parametrize(
    "prefix, replacement, message",
    [
        ("\t\t", "\t\t3 : [0.1 0.2]", "expected exactly one ','"),
        ("\t\t", "\t\t3 : [0.1, abc]", "'abc' is not a number"),
        ("\t\t", "\t\t3 : [0.1, 0.2] 7", "expected 3 fields, found 4"),
        ("\t\t", "\t\t3 4 : [0.1, ]", "fields are not where the format puts them"),
        ("\t\t", "\t\t1.5 : [0.1, 0.2]", "'1.5' is not an integer"),
        ("\t\t", "\t\t99 : [0.1, 0.2]", "successor 99 is not a state"),
        ("\t\t", "\t\t3 [0.1, 0.2]", "expected exactly one ':'"),
        ("\taction", "\taction a7", "action 'a7' is not declared"),
        ("\taction", "\taction a0 [1]", "expected 'action NAME'"),
        ("state 1", "state 2 init", "expected 'state 1"),
        ("state 1", "stat 1", "expected 'state 1 [labels]'"),
        ("state 1", "xstate 1", "expected 'state i [labels]'"),
        ("state 1", "state 1 init unknown", "label 'unknown' is not declared"),
    ],
)
def test_drn_malformed_line_names_its_number(tmp_path: Path, prefix: str, replacement: str, message: str) -> None:
    path, lines = _drn_lines(tmp_path)
    i = _line_of(lines, prefix, nth=5 if prefix == "\t\t" else 0)
    lines[i] = replacement
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ImdpError, match=rf"m\.drn: line {i + 1}: .*{_re(message)}"):
        read_drn(path)


def _re(text: str) -> str:
    import re

    return re.escape(text)


def test_drn_structure_errors(tmp_path: Path) -> None:
    path, lines = _drn_lines(tmp_path)
    i = _line_of(lines, "\taction", 1)
    bad = lines[: i + 1] + lines[i + 4 :]  # an action whose 3 transitions are gone
    path.write_text("\n".join(bad) + "\n")
    with pytest.raises(ImdpError, match=rf"line {i + 1}: action has no transition"):
        read_drn(path)
    bad = [line for line in lines if not line.startswith("@model")]
    path.write_text("\n".join(bad) + "\n")
    with pytest.raises(ImdpError, match="unknown header line 'state 0"):
        read_drn(path)
    bad = [line.replace("double-interval", "double") for line in lines]
    path.write_text("\n".join(bad) + "\n")
    with pytest.raises(ImdpError, match="only 'double-interval'"):
        read_drn(path)
    k = lines.index("@nr_states")
    bad = lines[: k + 1] + ["5"] + lines[k + 2 :]
    path.write_text("\n".join(bad) + "\n")
    with pytest.raises(ImdpError, match="@nr_states declares 5 states, the model has 6"):
        read_drn(path)
    with pytest.raises(ImdpError, match="does not exist"):
        read_drn(tmp_path / "missing.drn")


def test_drn_row_without_distribution_is_named_by_state_and_action(tmp_path: Path) -> None:
    path, lines = _drn_lines(tmp_path)
    i = _line_of(lines, "state 2")
    j = i + 2  # first transition of state 2, action a0
    succ = lines[j].split(":")[0]
    lines[j] = f"{succ}: [0.99, 1]"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ImdpError, match=r"row \(state 2, action a0\) admits no distribution"):
        read_drn(path)


def test_foreign_drn_without_metadata(tmp_path: Path) -> None:
    text = ("@type: MDP\n@value_type: double-interval\n@parameters\n\n@reward_models\n\n@nr_states\n2\n"
            "@nr_choices\n3\n@model\nstate 0 init goal\n  action go\n    0 : [0.2, 0.6]\n    1 : [0.4, 0.8]\n"
            "  action stay\n    0 : [1, 1]\nstate 1\n  action go\n    1 : [1, 1]\n")
    (tmp_path / "f.drn").write_text(text)
    m = read_drn(tmp_path / "f.drn")
    assert m.action_names == ("go", "stay") and m.propositions == ("goal",) and m.n_cells == 2
    assert m.row_group.tolist() == [0, 2, 3] and m.col.tolist() == [0, 1, 0, 1]


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(propositions=("init", "obstacle", "never")), "reserved label name"),
        (dict(propositions=("goal", "outside", "never")), "both a proposition and a special state"),
        (dict(propositions=("go al", "obstacle", "never")), "cannot be a state label"),
        (dict(action_names=("sink", "a1", "a2")), "reserved"),
        (dict(action_names=("a 0", "a1", "a2")), "no white space"),
        (dict(action_names=("a0", "a0", "a2")), "distinct"),
    ],
)
def test_names_that_cannot_be_written_are_refused(tmp_path: Path, change: dict, message: str) -> None:
    import dataclasses

    m = dataclasses.replace(random_imdp(n_cells=4), **change)
    with pytest.raises(ImdpError, match=message):
        write_drn(m, tmp_path / "m.drn")
    with pytest.raises(ImdpError, match=message):
        write_prism(m, tmp_path / "m")
    assert not (tmp_path / "m.drn").exists() and not (tmp_path / "m.tra").exists()


# ---------------------------------------------------------------------------------------------------
# PRISM explicit
# ---------------------------------------------------------------------------------------------------


def test_prism_round_trip_is_identical(tmp_path: Path) -> None:
    m = random_imdp()  # random boxes, on no common grid: the .sta gets the 'cell' variable
    paths = write_prism(m, tmp_path / "m")
    assert paths[:3] == prism_paths(tmp_path / "m") == prism_paths(tmp_path / "m.tra")
    assert paths[3] == cells_path(tmp_path / "m.sta") == tmp_path / "m.cells.csv"
    assert (tmp_path / "m.sta").read_text().startswith("(special,cell)\n0:(0,0)\n1:(0,1)\n")
    assert_same_imdp(m, read_prism(tmp_path / "m"))
    m2 = random_imdp(n_cells=6, boxes=False, action_names=("phi=+0.50", "x%", "y"), special=("fail",))
    assert len(write_prism(m2, tmp_path / "n")) == 3 and not (tmp_path / "n.cells.csv").exists()
    assert_same_imdp(m2, read_prism(tmp_path / "n"))
    g = grid_imdp()
    write_prism(g, tmp_path / "g")
    assert (tmp_path / "g.sta").read_text().startswith("(special,x1_lo,x1_hi,x2_lo,x2_hi)\n")
    assert_same_imdp(g, read_prism(tmp_path / "g"))


def test_prism_text_layout_by_hand(tmp_path: Path) -> None:
    m = IMDP(n_states=3, action_names=("left", "right"), row_group=np.array([0, 2, 3, 4]),
             row_action=np.array([0, 1, 0, SINK_ACTION]), row_ptr=np.array([0, 2, 3, 5, 6]),
             col=np.array([0, 2, 1, 0, 1, 2]), lo=np.array([0.25, 0.5, 1.0, 0.1, 0.7, 1.0]),
             hi=np.array([0.5, 0.75, 1.0, 0.3, 0.9, 1.0]), propositions=("goal",), labels=(np.array([1]),),
             n_cells=2, special_states={"outside": 2}, cell_lower=np.array([[0.0, -1.0], [0.5, -1.0]]),
             cell_upper=np.array([[0.5, 1.0], [1.0, 1.0]]))
    tra, lab, sta, _ = write_prism(m, tmp_path / "m")
    assert tra.read_text() == (
        "3 4 6\n0 0 0 [0.25,0.5] left\n0 0 2 [0.5,0.75] left\n0 1 1 [1,1] right\n"
        "1 0 0 [0.10000000000000001,0.29999999999999999] left\n1 0 1 [0.69999999999999996,0.90000000000000002] left\n"
        "2 0 2 [1,1] sink\n"
    )
    assert lab.read_text() == '0="init" 1="deadlock" 2="goal" 3="outside"\n0: 0\n1: 0 2\n2: 3\n'
    # grid: origin (0, -1), unit (0.5, 2) (the smallest widths); edges as indices on it
    assert sta.read_text() == "(special,x1_lo,x1_hi,x2_lo,x2_hi)\n0:(0,0,1,0,1)\n1:(0,1,2,0,1)\n2:(1,0,0,0,0)\n"
    assert cells_path(tmp_path / "m").read_text() == (
        "# dkl2prism cells 1\n# origin,0,-1\n# unit,0.5,2\ncell,x1_lo,x1_hi,x2_lo,x2_hi\n0,0,0.5,-1,1\n1,0.5,1,-1,1\n"
    )
    assert_same_imdp(m, read_prism(tmp_path / "m"))


@pytest.mark.parametrize(
    "suffix, line_no, replacement, message",
    [
        ("tra", 3, "0 0 2 [0.5, 0.75 left", "expected exactly one ']'"),
        ("tra", 3, "0 0 2 [0.5,0.75]", "expected 6 fields, found 5"),
        ("tra", 3, "0 0 2 [0.5,0.75] a0 b", "expected 6 fields, found 7"),
        ("tra", 3, "0 0 2 0.1 [0.5,0.75]", "fields are not where the format puts them"),
        ("tra", 2, "0 1 2 [0.5,0.75] a0", "expected choice 0"),
        ("tra", 3, "0 0 2 [0.5,0.75] a1", "same action"),
        ("tra", 1, "6 24", "expected 3 non-negative integers"),
        ("sta", 3, "1:(0,1,2,0)", "expected 4 ','"),
        ("sta", 3, "2:(0,1,2,0,1)", "expected state 1"),
        ("sta", 3, "1:(0,-1.875,2,0,1)", "'-1.875' is not an integer"),
        ("sta", 3, "1:(0,0.5,2,0,1)", "older version: re-export it"),
        ("sta", 6, "4:(1,0,0,0,1)", "a special state must have all grid indices 0"),
        ("sta", 1, "(special,y1_lo,y1_hi)", "are not dkl2prism's"),
        ("cells.csv", 1, "# dkl2prism cells 99", "newer dkl2prism"),
        ("cells.csv", 1, "cell,x1_lo", "expected '# dkl2prism cells 1'"),
        ("cells.csv", 2, "# origin,0", "expected '# origin,v_1,...,v_2'"),
        ("cells.csv", 3, "# unit,0.5,-0.5", "all > 0"),
        ("cells.csv", 4, "cell,x1_lo,x2_lo,x1_hi,x2_hi", "expected the column names"),
        ("cells.csv", 6, "1,0.5,abc,0,0.5", "'abc' is not a number"),
        ("cells.csv", 6, "1,0.5,1,0", "expected 4 ','"),
        ("cells.csv", 6, "2,0.5,1,0,0.5", "expected cell 1"),
        ("cells.csv", 6, "1,0.5,0.5,0,0.5", "lower < upper"),
        ("cells.csv", 6, "1,0.5,1,0,1", "not at the grid indices of state 1"),
        ("lab", 2, "0: 0 9", "label indices below"),
    ],
)
def test_prism_malformed_line_names_file_and_line(tmp_path: Path, suffix: str, line_no: int, replacement: str,
                                                  message: str) -> None:
    write_prism(grid_imdp(), tmp_path / "m")
    path = tmp_path / f"m.{suffix}"
    lines = path.read_text().splitlines()
    lines[line_no - 1] = replacement
    path.write_text("\n".join(lines) + "\n")
    pattern = rf"m\.{_re(suffix)}: line {line_no}: .*{_re(message)}"
    with pytest.raises(ImdpError, match=pattern):
        read_prism(tmp_path / "m")


def test_prism_missing_file_is_named(tmp_path: Path) -> None:
    write_prism(random_imdp(n_cells=4), tmp_path / "m")
    (tmp_path / "m.sta").unlink()
    with pytest.raises(ImdpError, match=r"m\.sta does not exist"):
        read_prism(tmp_path / "m")


def test_prism_explicit_action_order(tmp_path: Path) -> None:
    m = random_imdp(n_cells=4, n_actions=2)
    write_prism(m, tmp_path / "m")
    back = read_prism(tmp_path / "m", action_names=("a1", "a0", "unused"))
    assert back.action_names == ("a1", "a0", "unused")
    assert np.array_equal(np.where(m.row_action >= 0, 1 - m.row_action, m.row_action), back.row_action)
    with pytest.raises(ImdpError, match="action 'a0' is not one of"):
        read_prism(tmp_path / "m", action_names=("a1",))


# ---------------------------------------------------------------------------------------------------
# Speed (the paper's scale: 25,600 cells × 7 actions × 30 successors ≈ 5.4M transitions)
# ---------------------------------------------------------------------------------------------------


def big_imdp(n_cells: int = 25_600, n_actions: int = 7, k: int = 30, seed: int = 0) -> IMDP:
    rng = np.random.default_rng(seed)
    R = n_cells * n_actions
    cols = np.sort((np.arange(R)[:, None] * 13 + np.arange(k) * 37) % n_cells, axis=1)  # distinct, sorted
    p = rng.dirichlet(np.ones(k), size=R)
    lo = p * rng.uniform(0.5, 1.0, size=p.shape)  # Σ lo ≤ Σ p = 1 ≤ Σ hi
    hi = np.minimum(1.0, p * rng.uniform(1.0, 1.5, size=p.shape))
    grid = np.stack(np.meshgrid(np.arange(160), np.arange(160), indexing="ij"), -1).reshape(-1, 2) * 0.125
    return IMDP(
        n_states=n_cells + 1, action_names=tuple(f"a{i}" for i in range(n_actions)),
        row_group=np.append(np.arange(0, R + 1, n_actions), R + 1),
        row_action=np.append(np.tile(np.arange(n_actions), n_cells), SINK_ACTION),
        row_ptr=np.append(np.arange(0, R * k + 1, k), R * k + 1), col=np.append(cols.ravel(), n_cells),
        lo=np.append(lo.ravel(), 1.0), hi=np.append(hi.ravel(), 1.0), propositions=("goal", "bad"),
        labels=(np.arange(0, n_cells, 97), np.arange(5, n_cells, 31)), n_cells=n_cells,
        special_states={"outside": n_cells}, cell_lower=grid[:n_cells], cell_upper=grid[:n_cells] + 0.125,
    )


@pytest.mark.slow
def test_paper_scale_write_and_read(tmp_path: Path) -> None:
    m = big_imdp()
    t0 = time.perf_counter()
    write_drn(m, tmp_path / "big.drn")
    t1 = time.perf_counter()
    back = read_drn(tmp_path / "big.drn")
    t2 = time.perf_counter()
    write_prism(m, tmp_path / "big")
    t3 = time.perf_counter()
    print(f"\n{m.n_transitions} transitions: write_drn {t1 - t0:.1f} s, read_drn {t2 - t1:.1f} s, "
          f"write_prism {t3 - t2:.1f} s")
    assert_same_imdp(m, back)


@needs_storm
def test_storm_checks_our_labels_with_hand_computed_values(tmp_path: Path) -> None:
    # cell 1: action a goes to goal w.p. [0.6, 0.8] (else outside), b loops or leaves -> V(1) = 0.6;
    # cell 0: a = 0:[.1,.3] 1:[.5,.8] out:[.1,.2] (robust 0.3/0.7), b = 1:[.3,.5] goal:[.5,.7] (robust
    # 0.5*0.6 + 0.5*1 = 0.8) -> V(0) = 0.8; goal = 1 (it is labelled); outside = 0.
    m = IMDP(n_states=4, action_names=("a", "b"), row_group=np.array([0, 2, 4, 5, 6]),
             row_action=np.array([0, 1, 0, 1, 0, SINK_ACTION]), row_ptr=np.array([0, 3, 5, 7, 9, 10, 11]),
             col=np.array([0, 1, 3, 1, 2, 2, 3, 1, 3, 2, 3]),
             lo=np.array([0.1, 0.5, 0.1, 0.3, 0.5, 0.6, 0.2, 0.5, 0.2, 1, 1.0]),
             hi=np.array([0.3, 0.8, 0.2, 0.5, 0.7, 0.8, 0.4, 0.8, 0.5, 1, 1.0]),
             propositions=("goal",), labels=(np.array([2]),), n_cells=3, special_states={"outside": 3})
    sm = stormpy.build_model_from_drn[stormpy.Interval](write_drn(m, tmp_path / "m.drn"))
    prop = stormpy.parse_properties('Pmax=? [F "goal"]')[0]
    res = stormpy.model_checking(sm, prop, uncertainty_resolution_mode=stormpy.UncertaintyResolutionMode.ROBUST)
    assert [res.get_value(s) for s in range(4)] == pytest.approx([0.8, 0.6, 1.0, 0.0], abs=1e-5)
    prop = stormpy.parse_properties('Pmax=? [F "outside"]')[0]
    res = stormpy.model_checking(sm, prop, uncertainty_resolution_mode=stormpy.UncertaintyResolutionMode.ROBUST)
    assert res.get_value(3) == pytest.approx(1.0)
