"""The in-memory Storm builder fed in chunks: the same model as one call / the UMB import, whatever the chunking."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from dkl2prism.imdp import IMDP, SINK_ACTION
from dkl2prism.spec import build_product, ltlf_to_dfa
from dkl2prism.spec.product import _ranges
from dkl2prism.synthesis import storm
from dkl2prism.synthesis.storm import _labels, _state_chunks, build_storm_model, synthesize

needs_mona = pytest.mark.skipif(shutil.which("mona") is None, reason="mona is not installed")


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
    labels = _labels(product)  # type: ignore[arg-type]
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
