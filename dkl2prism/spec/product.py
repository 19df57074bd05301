"""Product of the IMDP abstraction with the specification's DFA.

Semantics (docs/soundness.md §5, LTLf by prefix): the DFA reads the label of the state the system *enters*.
From product state (q, s) under action a the IMDP moves to q' with probability in [P̌(q,a,q'), P̂(q,a,q')]
and the DFA to s' = δ(s, L(q')); the initial product state of cell q is (q, δ(s₀, L(q))).

Absorbing sinks, always present and always first:
- ``accept`` (index 0): every pair whose DFA state is accepting (the run has satisfied φ for good);
- ``reject`` (1): every pair whose DFA state cannot reach acceptance any more;
- ``outside`` (2): the IMDP's "outside" state (leaving X fails φ whatever the DFA says);
- ``truncated`` (3): the IMDP's "truncated" lump: a failure for p̌, a success for p̂ (docs/soundness.md §2).
Successors that fall into the same sink are merged into one entry [Σ lo, min(1, Σ hi)]. That is exact: the
sink's members are one and the same product state, and with the other successors' masses fixed the sink's
total mass ranges over exactly that interval (intersected with what is left to 1). The two sums are rounded
outward (:mod:`dkl2prism.imdp.rounding`), so the merged entry contains the exact one; an entry that merged
nothing keeps its bits.

Only pairs reachable from the initial pairs of the cells are built: a breadth-first search whose frontier is
an array of pair codes q·|S| + s, expanded for all its states, rows and entries at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dkl2prism.errors import SpecError
from dkl2prism.imdp.model import IMDP, SINK_ACTION
from dkl2prism.imdp.rounding import segment_sums_outward
from dkl2prism.spec.dfa import DFA

ACCEPT, REJECT, OUTSIDE, TRUNCATED = 0, 1, 2, 3
N_SINKS = 4
MERGE_CHUNK_ENTRIES = 1 << 22  # product entries sorted and merged at once (bounds the temporaries)
SINK_NAMES = ("accept", "reject", "outside", "truncated")


@dataclass(frozen=True)
class Product:
    """The product IMDP × DFA in the IMDP's CSR layout (rows grouped by state, entries by row, columns
    strictly ascending within a row). States 0..3 are the sinks, then the reachable pairs (cell, DFA state)."""

    n_states: int
    action_names: tuple[str, ...]
    row_group: np.ndarray  # (n_states+1,) int64
    row_action: np.ndarray  # (R,) int64, SINK_ACTION for the sinks' self-loops
    row_ptr: np.ndarray  # (R+1,) int64
    col: np.ndarray  # (nnz,) int64
    lo: np.ndarray  # (nnz,) float64
    hi: np.ndarray  # (nnz,) float64
    pair_cell: np.ndarray  # (n_states,) IMDP state of each product state, -1 for the sinks
    pair_dfa: np.ndarray  # (n_states,) DFA state of each product state, -1 for the sinks
    initial_state_of_cell: np.ndarray  # (n_cells,) product state in which a run from that cell starts
    n_cells: int
    n_dfa_states: int
    dfa_propositions: tuple[str, ...]

    accept: int = ACCEPT
    reject: int = REJECT
    outside: int = OUTSIDE
    truncated: int = TRUNCATED

    @property
    def n_rows(self) -> int:
        return int(self.row_action.shape[0])

    @property
    def n_transitions(self) -> int:
        return int(self.col.shape[0])

    @property
    def row_state(self) -> np.ndarray:
        return np.repeat(np.arange(self.n_states, dtype=np.int64), np.diff(self.row_group))

    @property
    def fail_states(self) -> np.ndarray:
        """The absorbing failures of the optimistic bound p̂ (truncated is *not* one of them)."""
        return np.array([self.reject, self.outside], dtype=np.int64)

    def as_imdp(self) -> IMDP:
        """The product as an :class:`IMDP` (labels "accept", "fail", "truncated", "init"), e.g. to export it."""
        init = np.unique(self.initial_state_of_cell)
        return IMDP(
            n_states=self.n_states,
            action_names=self.action_names,
            row_group=self.row_group,
            row_action=self.row_action,
            row_ptr=self.row_ptr,
            col=self.col,
            lo=self.lo,
            hi=self.hi,
            propositions=("accept", "fail", "init", "truncated"),
            labels=(np.array([self.accept]), np.sort(self.fail_states), init, np.array([self.truncated])),
            n_cells=0,
            special_states={name: i for i, name in enumerate(SINK_NAMES)},
            check=False,
        )


def state_letters(imdp: IMDP, dfa: DFA) -> np.ndarray:
    """(imdp.n_states,) the DFA letter of every IMDP state: bit i set iff it carries ``dfa.propositions[i]``.
    IMDP propositions that the formula does not use are ignored."""
    letters = np.zeros(imdp.n_states, dtype=np.int64)
    for i, p in enumerate(dfa.propositions):
        if p not in imdp.propositions:
            raise SpecError(
                f"the formula uses proposition {p!r} but the IMDP labels no state with it; its labels are: "
                f"{', '.join(imdp.propositions) if imdp.propositions else '(none)'}"
            )
        states = imdp.labels[imdp.propositions.index(p)]
        letters[states] |= 1 << i
    return letters


def _ranges(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Concatenation of arange(starts[i], starts[i] + counts[i]) for all i, without a Python loop."""
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    offsets = np.cumsum(counts) - counts  # position of each range's first element in the output
    return np.repeat(starts - offsets, counts) + np.arange(total, dtype=np.int64)


def _merge_rows(
    imdp: IMDP, rows: np.ndarray, tgt: np.ndarray, n_states: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """CSR (row_ptr, col, lo, hi) of the product: the four sinks' self-loops [1, 1], then product row i =
    IMDP row ``rows[i]`` with its entries sent to ``tgt`` (aligned with the IMDP entries of those rows),
    sorted by column, entries that reached the same sink merged into [Σ lo, min(1, Σ hi)].

    Done in chunks of rows (at most MERGE_CHUNK_ENTRIES entries each) so that the sort keys, permutations
    and gathered intervals exist for one chunk at a time: on a 20 M-entry product the one-shot version held
    ≈ 100 bytes per entry of temporaries on top of the IMDP and the result."""
    counts = imdp.row_ptr[rows + 1] - imdp.row_ptr[rows]
    first_entry = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)  # of each row, into tgt
    merged_counts = [np.ones(N_SINKS, dtype=np.int64)]
    col_parts, lo_parts, hi_parts = [np.arange(N_SINKS, dtype=np.int64)], [np.ones(N_SINKS)], [np.ones(N_SINKS)]
    r0 = 0
    while r0 < rows.size:
        r1 = int(np.searchsorted(first_entry, first_entry[r0] + MERGE_CHUNK_ENTRIES, side="right")) - 1
        r1 = min(rows.size, max(r1, r0 + 1))
        e0, e1 = int(first_entry[r0]), int(first_entry[r1])
        local_row = np.repeat(np.arange(r1 - r0, dtype=np.int64), counts[r0:r1])
        src = _ranges(imdp.row_ptr[rows[r0:r1]], counts[r0:r1])
        t = tgt[e0:e1]
        # sort each row's entries by column: rows are already in order, so sort by (row, column)
        order = np.argsort(local_row * n_states + t, kind="stable")
        t_sorted, row_sorted = t[order], local_row[order]
        first = np.ones(order.size, dtype=bool)
        first[1:] = (t_sorted[1:] != t_sorted[:-1]) | (row_sorted[1:] != row_sorted[:-1])
        starts = np.flatnonzero(first)
        src_sorted = src[order]
        col_parts.append(t_sorted[starts])
        lo_sum, hi_sum = segment_sums_outward(imdp.lo[src_sorted], imdp.hi[src_sorted], starts)
        lo_parts.append(np.minimum(lo_sum, 1.0))
        hi_parts.append(np.minimum(hi_sum, 1.0))
        merged_counts.append(np.bincount(row_sorted[starts], minlength=r1 - r0))
        r0 = r1
    row_ptr = np.concatenate([[0], np.cumsum(np.concatenate(merged_counts))]).astype(np.int64)
    # one output array at a time, each part list freed as soon as it is joined
    col = np.concatenate(col_parts)
    del col_parts
    lo = np.concatenate(lo_parts)
    del lo_parts
    hi = np.concatenate(hi_parts)
    return row_ptr, col, lo, hi


def build_product(imdp: IMDP, dfa: DFA) -> Product:
    """Build the reachable part of IMDP × DFA (see the module docstring for the semantics)."""
    n_dfa = dfa.n_states
    n_letters = dfa.n_letters
    delta_flat = dfa.delta.ravel()  # δ(s, ℓ) = delta_flat[s·2^k + ℓ]: 1-D gathers are ~5× faster than 2-D
    letters = state_letters(imdp, dfa)
    accepting = dfa.accepting
    rejecting = dfa.rejecting
    special = imdp.special_states
    outside = special.get("outside", -1)
    truncated = special.get("truncated", -1)
    # product index of each pair code q*n_dfa + s; -1 until discovered
    index = np.full(imdp.n_states * n_dfa, -1, dtype=np.int64)
    n_found = N_SINKS

    def resolve(q_next: np.ndarray, s_next: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Product index of each successor (q', s') and the newly discovered pair codes (sorted)."""
        nonlocal n_found
        target = np.full(q_next.shape, -1, dtype=np.int64)
        target[accepting[s_next]] = ACCEPT
        target[rejecting[s_next]] = REJECT
        target[q_next == truncated] = TRUNCATED  # special IMDP states override the DFA
        target[q_next == outside] = OUTSIDE
        is_pair = target < 0
        codes = q_next[is_pair] * n_dfa + s_next[is_pair]
        new = np.unique(codes[index[codes] < 0])
        index[new] = n_found + np.arange(new.size, dtype=np.int64)
        n_found += int(new.size)
        target[is_pair] = index[codes]
        return target, new

    cells = np.arange(imdp.n_cells, dtype=np.int64)
    initial_state_of_cell, frontier = resolve(cells, dfa.delta[dfa.initial, letters[cells]])

    pair_codes: list[np.ndarray] = []
    pair_rows: list[np.ndarray] = []  # IMDP rows of the product rows, in product-row order
    entry_tgt: list[np.ndarray] = []  # product target of each IMDP entry of those rows, in the same order
    while frontier.size:
        q, s = frontier // n_dfa, frontier % n_dfa
        row_count = imdp.row_group[q + 1] - imdp.row_group[q]
        rows = _ranges(imdp.row_group[q], row_count)
        entry_count = imdp.row_ptr[rows + 1] - imdp.row_ptr[rows]
        entries = _ranges(imdp.row_ptr[rows], entry_count)
        dfa_of_entry = np.repeat(np.repeat(s, row_count), entry_count)
        q_next = imdp.col[entries]
        del entries
        target, new = resolve(q_next, delta_flat[dfa_of_entry * n_letters + letters[q_next]])
        del q_next, dfa_of_entry
        pair_codes.append(frontier)
        pair_rows.append(rows)
        entry_tgt.append(target)
        frontier = new

    codes = np.concatenate(pair_codes) if pair_codes else np.zeros(0, dtype=np.int64)
    rows = np.concatenate(pair_rows) if pair_rows else np.zeros(0, dtype=np.int64)
    tgt = np.concatenate(entry_tgt) if entry_tgt else np.zeros(0, dtype=np.int64)
    del pair_codes, pair_rows, entry_tgt
    n_states = N_SINKS + codes.size  # codes are in product-index order: frontiers are numbered consecutively
    q_of_pair = codes // n_dfa

    # rows: the sinks' self-loops first, then the pairs' rows (all actions of their IMDP state)
    row_group = np.concatenate(
        [np.arange(N_SINKS + 1), N_SINKS + np.cumsum(imdp.row_group[q_of_pair + 1] - imdp.row_group[q_of_pair])]
    ).astype(np.int64)
    row_action = np.concatenate([np.full(N_SINKS, SINK_ACTION), imdp.row_action[rows]]).astype(np.int64)
    row_ptr, col, lo, hi = _merge_rows(imdp, rows, tgt, int(n_states))
    del tgt

    return Product(
        n_states=int(n_states),
        action_names=imdp.action_names,
        row_group=row_group,
        row_action=row_action,
        row_ptr=row_ptr,
        col=col,
        lo=lo,
        hi=hi,
        pair_cell=np.concatenate([np.full(N_SINKS, -1), q_of_pair]).astype(np.int64),
        pair_dfa=np.concatenate([np.full(N_SINKS, -1), codes % n_dfa]).astype(np.int64),
        initial_state_of_cell=initial_state_of_cell,
        n_cells=imdp.n_cells,
        n_dfa_states=n_dfa,
        dfa_propositions=dfa.propositions,
    )
