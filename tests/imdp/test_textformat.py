"""Vectorised number text (dkl2prism/imdp/textformat.py) is byte-identical to Python's '%.17g' / '%d', and
the DRN and .tra files written with it are byte-identical to the former %-format writer's (kept tiny as the
oracle in tests/imdp/percent_writer.py; benchmarks/export_speed.py times it against the new writer)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from dkl2prism.imdp import textformat as tf

# the row-text wrapper of write_drn and its name pieces, private to dkl2prism/imdp/drn.py: one test checks
# that the wrapper keeps its signature (the oracle in percent_writer.py reuses the same pieces)
from dkl2prism.imdp.drn import (
    _drn_rows_text,
    _esc,
    _obj,
    format_boxes,
    read_drn,
    row_chunks,
    state_label_strings,
    write_drn,
)
from dkl2prism.imdp.model import IMDP
from dkl2prism.imdp.prism import read_prism, write_prism, write_tra
from tests.imdp.percent_writer import F, reference_drn_text, reference_tra_text
from tests.imdp.test_drn import assert_same_imdp, random_imdp

# ---------------------------------------------------------------------------------------------------
# Numbers
# ---------------------------------------------------------------------------------------------------


def edge_values() -> np.ndarray:
    """Zeros, ones, subnormals, the smallest normal, powers of ten and their neighbours, ties, the %g
    switch points (1e-4, 1e-5, 1e16, 1e17) and the exponent widths (e+99, e+100)."""
    p10 = np.array([float(f"1e{k}") for k in range(-323, 309)] + [10.0**k for k in range(-300, 300)])
    with np.errstate(over="ignore"):
        near = np.concatenate([p10, np.nextafter(p10, 0), np.nextafter(p10, np.inf),
                               np.nextafter(np.nextafter(p10, 0), 0), 5 * p10, 9.5 * p10, 0.5 * p10])
    fixed = [0.0, -0.0, 1.0, -1.0, 0.5, 2.0, 10.0, 100.0, 0.1, 1 / 3, 2 / 3, 2.2250738585072014e-308,
             2.225073858507201e-308, 5e-324, 1e-323, 4.9406564584124654e-322, 1e-300, 1.7976931348623157e308,
             1000000000000000.25, 1000000000000000.75, 999999999999999.875, 12345678901234567.0,
             99999999999999999.0, 9.9999999999999998e16, 1e16 + 2, 1.00000000000000005e-5, 9.99999999999999e-5,
             0.0001, 0.00010000000000000002, 1e-5, 1e99, 1e100, 1.5, 12.5, 123.456, 1 - 2**-53, 1 + 2**-52,
             0.30000000000000004, 6.7455751810100072e-17, 0.99999999999399991]
    halves = (np.arange(1, 2000) + 0.5) * np.ldexp(1.0, np.arange(-1000, 999))  # short binary fractions
    specials = np.array([np.inf, -np.inf, np.nan])
    return np.concatenate([near, fixed, -np.array(fixed), halves[np.isfinite(halves)], specials])


def random_values(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    bits = rng.integers(0, 2**64, size=n, dtype=np.uint64, endpoint=False).view(np.float64)  # every magnitude
    unit = rng.integers(0, 0x3FF0000000000001, size=n, dtype=np.int64).view(np.float64)  # bit patterns in [0, 1]
    sub = rng.integers(1, 2**52, size=n // 8, dtype=np.int64).view(np.float64)  # subnormals
    prob = rng.random(n) ** 8  # probabilities, many tiny
    places = rng.integers(1, 17, size=n // 8)
    short = np.round(rng.random(n // 8) * 10.0**places) / 10.0**places  # short decimals: trailing zeros
    big_int = rng.integers(0, 2**62, size=n // 8).astype(np.float64)  # integers, fixed notation up to 1e17
    return np.concatenate([bits, unit, sub, prob, short, big_int])


def assert_same_text(values: np.ndarray) -> None:
    text, length = tf.floats(values)
    if tf.Lines(len(values), [(text, length), b"\n"]).tobytes().decode() == ("%.17g\n" * len(values)) % tuple(values):
        return
    got = tf.format_floats(values)
    want = [F % v for v in values.tolist()]
    bad = [i for i, (a, b) in enumerate(zip(got, want)) if a != b]
    assert not bad, [(repr(values[i]), got[i], want[i]) for i in bad[:10]]


def test_edge_values_are_identical_to_percent_format() -> None:
    assert_same_text(edge_values())


def test_a_million_random_doubles_are_identical_to_percent_format() -> None:
    values = random_values(300_000, seed=1)  # 1.01 M values
    assert len(values) >= 1_000_000
    assert_same_text(values)


@pytest.mark.slow
def test_twenty_million_random_doubles_are_identical_to_percent_format() -> None:
    for seed in range(2, 22):
        assert_same_text(random_values(300_000, seed=seed))


def test_ambiguous_roundings_go_to_python() -> None:
    # exact decimal ties at the 17th digit: the fast path must not decide them (Python rounds half to even)
    ties = np.array([1000000000000000.25, 1000000000000000.75, 2000000000000000.25, 4503599627370495.5])
    assert [F % v for v in ties] == tf.format_floats(ties)
    assert tf.format_floats(ties)[:2] == ["1000000000000000.2", "1000000000000000.8"]


def test_integers_are_identical_to_percent_d() -> None:
    rng = np.random.default_rng(0)
    values = np.concatenate([np.arange(0, 20_001), 10 ** np.arange(19) - 1, 10 ** np.arange(19),
                             rng.integers(0, 2**62, size=10_000), [2**63 - 1]])
    text, length = tf.ints(values)
    flat = tf.Lines(len(values), [(text, length), b"\n"]).tobytes().decode()
    assert flat == "".join(f"{v}\n" for v in values.tolist())
    with pytest.raises(ValueError, match="non-negative"):
        tf.ints(np.array([-1]))


def test_format_boxes_matches_percent_format() -> None:
    rng = np.random.default_rng(3)
    lower = np.concatenate([rng.normal(size=(50, 3)) * 10.0 ** rng.integers(-6, 20, size=(50, 3)),
                            np.array([[0.0, -0.0, 12.5], [1e-300, -5e-324, 1234.5678]])])
    upper = lower + 1
    ids = np.arange(len(lower))
    for start, sep, close in (("//#box %d", " ", ""), ("%d:(0", ",", ")"), ("%d", ",", "")):
        template = start + (sep + F) * 6 + close + "\n"
        want = "".join(template % (i, *[v for d in range(3) for v in (lower[i, d], upper[i, d])]) for i in ids)
        assert format_boxes(start, sep, close, ids, lower, upper) == want


# ---------------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------------


def tricky_imdp() -> IMDP:
    imdp = random_imdp(n_cells=300, n_actions=3, k=6, dim=3, seed=5, action_names=("a%b", "go", "x-1"))
    # bounds at the edges of the layout: 1, 0, tiny, just below powers of ten, 17-digit ties in [0, 1]
    lo, hi = imdp.lo.copy(), imdp.hi.copy()
    edge = np.array([0.0, 1e-300, 5e-324, 2.2250738585072014e-308, 9.999999999999999e-5, 1e-4, 1e-5, 0.5, 0.125])
    lo[1 : 1 + len(edge)] = np.minimum(edge, hi[1 : 1 + len(edge)])
    return IMDP(n_states=imdp.n_states, action_names=imdp.action_names, row_group=imdp.row_group,
                row_action=imdp.row_action, row_ptr=imdp.row_ptr, col=imdp.col, lo=lo, hi=hi,
                propositions=imdp.propositions, labels=imdp.labels, n_cells=imdp.n_cells,
                special_states=imdp.special_states, cell_lower=imdp.cell_lower, cell_upper=imdp.cell_upper)


def test_drn_and_tra_files_are_byte_identical_to_the_percent_writer(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    imdp = tricky_imdp()
    monkeypatch.setattr(tf, "WRITE_CHUNK", 1000)  # many chunks, rows cut at chunk ends
    write_drn(imdp, tmp_path / "a.drn")
    write_prism(imdp, tmp_path / "a")
    assert (tmp_path / "a.drn").read_bytes() == reference_drn_text(imdp).encode()
    assert (tmp_path / "a.tra").read_bytes() == reference_tra_text(imdp).encode()
    # both files in one pass: the same bytes
    write_drn(imdp, tmp_path / "b.drn", tra_path=tmp_path / "b.tra")
    assert (tmp_path / "b.drn").read_bytes() == (tmp_path / "a.drn").read_bytes()
    assert (tmp_path / "b.tra").read_bytes() == (tmp_path / "a.tra").read_bytes()
    write_tra(imdp, tmp_path / "c.tra")
    assert (tmp_path / "c.tra").read_bytes() == (tmp_path / "a.tra").read_bytes()
    # read back bit-identically
    assert_same_imdp(read_drn(tmp_path / "b.drn"), imdp)
    assert_same_imdp(read_prism(tmp_path / "a", action_names=imdp.action_names), imdp)


def test_rows_text_wrapper_keeps_its_signature() -> None:
    imdp = tricky_imdp()
    state_lines = _obj([f"state {s}" for s in range(imdp.n_states)]) + state_label_strings(imdp, True) + "\n"
    action_lines = _obj([f"\taction {_esc(imdp.action_name(a))}\n" for a in range(-1, len(imdp.action_names))])
    text = "".join(_drn_rows_text(imdp, r0, r1, state_lines, action_lines)
                   for r0, r1 in row_chunks(imdp.row_ptr, imdp.n_rows, 500))
    full = reference_drn_text(imdp)
    assert full.endswith(text) and full[: -len(text)].endswith("@model\n")


def test_no_partial_file_when_writing_fails(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    imdp = tricky_imdp()

    def boom(*args: object, **kwargs: object) -> bytes:
        raise RuntimeError("disk full")

    monkeypatch.setattr(tf, "tra_rows", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        write_drn(imdp, tmp_path / "x.drn", tra_path=tmp_path / "x.tra")
    assert sorted(os.listdir(tmp_path)) == []


def test_drn_and_prism_in_one_pass_write_the_same_files(tmp_path: Path) -> None:
    from dkl2prism.imdp.drn import write_drn_and_prism

    imdp = tricky_imdp()
    write_drn(imdp, tmp_path / "a.drn")
    separate = write_prism(imdp, tmp_path / "a")
    together = write_drn_and_prism(imdp, tmp_path / "b.drn", tmp_path / "b")
    assert len(together) == len(separate) + 1
    assert (tmp_path / "b.drn").read_bytes() == (tmp_path / "a.drn").read_bytes()
    for a, b in zip(separate, together[1:]):
        assert b.read_bytes() == a.read_bytes(), b.name
    write_tra(imdp, tmp_path / "c.tra")  # the one-pass mode ended with the call
    assert not (tmp_path / "c.drn").exists()
