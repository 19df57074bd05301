"""The exported IMDP is sound as a model in exact arithmetic (issue 13, item 1).

A checker that reads ``imdp.drn`` with rationals must never get a lower bound above the truth. Before,
lower bounds below the smallest normal double (TINY = 2.2e-308) were stored as TINY; reachability has no
horizon, so where every exit of a cell was below TINY the floor fixed the *ratio* between the exits and
with it the value. The counterexample of the issue: X = [0, 1], cells [0, .5] and [.5, 1] = a, φ = F(a),
mean box [0.2, 0.471], posterior variance 0, noise 2.5e-5, truncation 1e-9. The stored row was self
[0.99999999668, 1], a [TINY, 3.3e-9], outside [TINY, 4.45e-308]: exact minimum 1/3 on the stored IMDP,
while the learned model with μ ≡ 0.2 gives ≈ 1e-434. Now such entries go to the ``truncated`` lump.
"""

from __future__ import annotations

import re
from fractions import Fraction

import numpy as np

from dkl2prism.abstraction import build_abstraction
from dkl2prism.bounds import PosteriorBounds
from dkl2prism.bounds.transitions import TINY
from dkl2prism.imdp.drn import write_drn
from dkl2prism.partition import grid_partition
from dkl2prism.systems import Box
from tests.synthesis.test_certified import exact_vertices

ENTRY_RE = re.compile(r"^\t\t(\d+) : \[([^,\]]+), ([^\]]+)\]$")
STATE_RE = re.compile(r"^state (\d+)")


def exact_rows(path) -> dict[int, list[dict[int, tuple[Fraction, Fraction]]]]:
    """state → its rows, each {successor: (lo, hi)} with the file's decimals read exactly."""
    rows: dict[int, list[dict[int, tuple[Fraction, Fraction]]]] = {}
    state = -1
    for line in path.read_text().splitlines():
        if m := STATE_RE.match(line):
            state = int(m.group(1))
            rows[state] = []
        elif line.startswith("\taction "):
            rows[state].append({})
        elif m := ENTRY_RE.match(line):
            rows[state][-1][int(m.group(1))] = (Fraction(m.group(2)), Fraction(m.group(3)))
    return rows


def exact_min_reach_one_loop(row: dict[int, tuple[Fraction, Fraction]], self_state: int,
                             value: dict[int, Fraction]) -> Fraction:
    """Exact min over the row's distributions of the value of a state whose only choice is ``row``:
    v = (Σ_{j≠s} p_j value_j) / (1 − p_s), a linear-fractional function, minimal at a vertex."""
    succ = sorted(row)
    best = None
    for p in exact_vertices([row[j][0] for j in succ], [row[j][1] for j in succ]):
        dist = dict(zip(succ, p))
        stay = dist.get(self_state, Fraction(0))
        v = Fraction(0) if stay == 1 else sum(dist[j] * value[j] for j in succ if j != self_state) / (1 - stay)
        best = v if best is None or v < best else best
    assert best is not None
    return best


def test_the_counterexample_of_the_issue_is_sound_in_exact_arithmetic(tmp_path):
    part = grid_partition(Box(np.array([0.0]), np.array([1.0])), np.array([0.5]),
                          {"a": (Box(np.array([0.5]), np.array([1.0])),)})
    mean_lo = np.array([[[0.2], [0.7]]])
    mean_hi = np.array([[[0.471], [0.8]]])
    var = np.zeros((1, 2, 1))
    bounds = PosteriorBounds(mean_lo, mean_hi, var, var)
    imdp = build_abstraction(part, bounds, np.array([2.5e-5]), ["u"], truncation=1e-9).imdp
    assert np.all(imdp.lo >= TINY)
    path = write_drn(imdp, tmp_path / "imdp.drn")
    rows = exact_rows(path)
    outside, truncated = imdp.special_states["outside"], imdp.special_states["truncated"]
    row = rows[0][0]
    # a (cell 1) and outside have true lower bounds far below TINY (60 and 40 standard deviations away):
    # they are not stored with a raised lower bound, their mass is in the lump
    assert 1 not in row and outside not in row and truncated in row
    # φ = F(a) with the lump a failure: the exact minimum on the exported file is 0 ≤ the learned model's
    # ≈ 1e-434 (before: 1/3)
    value = {1: Fraction(1), outside: Fraction(0), truncated: Fraction(0)}
    assert exact_min_reach_one_loop(row, 0, value) == 0
    # the optimistic reading (lump a success) stays an upper bound: the maximum is 1 ≥ the truth
    assert row[truncated][1] >= Fraction(float(3.3e-9))


def test_no_stored_lower_bound_exceeds_a_sampled_true_mass():
    """Random 2-D rows with tiny noise (many exits below TINY): every stored lower bound is ≥ TINY and
    below every sampled true mass; the moved entries' mass is covered by the lump."""
    from tests.abstraction.test_builder import assert_rows_sound

    rng = np.random.default_rng(5)
    part = grid_partition(Box(np.array([0.0, 0.0]), np.array([1.0, 1.0])), np.array([0.25, 0.25]), {})
    N = part.n_cells
    c = rng.uniform(0.05, 0.95, size=(2, N, 2))
    w = rng.uniform(0.0, 0.4, size=(2, N, 2))
    mean_lo, mean_hi = np.clip(c - w, 0.0, 1.0), np.clip(c + w, 0.0, 1.0)
    var_lo = np.zeros((2, N, 2))
    var_hi = rng.uniform(0.0, 1e-5, size=(2, N, 2))
    noise = np.array([1e-5, 4e-5])
    bounds = PosteriorBounds(mean_lo, mean_hi, var_lo, var_hi)
    imdp = build_abstraction(part, bounds, noise, ["a", "b"], truncation=1e-9).imdp
    assert np.all(imdp.lo >= TINY)
    stats = assert_rows_sound(imdp, part, bounds, noise, 64, rng)
    assert stats["rows"] == 2 * N and stats.get("moved_outside", 0) > 0


def test_outward_segment_sums_bracket_the_exact_sums():
    from dkl2prism.imdp.rounding import room_below_one, segment_sums_outward

    rng = np.random.default_rng(11)
    counts = rng.integers(1, 200, size=80)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    n = int(counts.sum())
    # magnitudes from 1e-300 to 1, so that the sums round in every way
    lo = 10.0 ** rng.uniform(-300, 0, size=n) * rng.uniform(size=n)
    hi = np.minimum(1.0, lo * (1 + rng.uniform(size=n)))
    lo_sum, hi_sum = segment_sums_outward(lo, hi, starts)
    room = room_below_one(np.add.reduceat(lo, starts), counts)
    for i, (a, k) in enumerate(zip(starts, counts)):
        exact_lo = sum(Fraction(float(x)) for x in lo[a : a + k])
        exact_hi = sum(Fraction(float(x)) for x in hi[a : a + k])
        assert Fraction(float(lo_sum[i])) <= exact_lo and Fraction(float(hi_sum[i])) >= exact_hi
        assert Fraction(float(room[i])) <= 1 - exact_lo
        if k == 1:  # a single term is kept exactly
            assert lo_sum[i] == lo[a] and hi_sum[i] == hi[a]


def test_the_product_merges_sink_entries_outward():
    """Entries that reach the same sink: the merged interval contains the exact sums of the IMDP's."""
    from dkl2prism.spec.dfa import ltlf_to_dfa
    from dkl2prism.spec.product import build_product

    part = grid_partition(Box(np.array([0.0, 0.0]), np.array([1.0, 1.0])), np.array([0.25, 0.25]),
                          {"a": (Box(np.array([0.5, 0.5]), np.array([1.0, 1.0])),)})
    rng = np.random.default_rng(3)
    N = part.n_cells
    c = rng.uniform(0.2, 0.8, size=(1, N, 2))
    mean_lo, mean_hi = c - 0.1, c + 0.1
    var = np.full((1, N, 2), 1e-3)
    bounds = PosteriorBounds(mean_lo, mean_hi, var, var)
    imdp = build_abstraction(part, bounds, np.array([1e-2, 1e-2]), ["u"], truncation=1e-6).imdp
    dfa = ltlf_to_dfa("F(a)", imdp.propositions)
    product = build_product(imdp, dfa)
    accept = product.accept
    a_cells = set(imdp.labels[0].tolist())  # F(a): entering an a cell accepts
    checked = 0
    for r in range(4, product.n_rows):
        s = int(np.searchsorted(product.row_group, r, side="right") - 1)
        q = int(product.pair_cell[s])
        imdp_row = imdp.row_group[q] + (r - product.row_group[s])
        e0, e1 = imdp.row_ptr[imdp_row], imdp.row_ptr[imdp_row + 1]
        into_a = [e for e in range(e0, e1) if imdp.col[e] in a_cells]
        p0, p1 = product.row_ptr[r], product.row_ptr[r + 1]
        k = [e for e in range(p0, p1) if product.col[e] == accept]
        if len(into_a) > 1 and k:
            exact_lo = sum(Fraction(float(imdp.lo[e])) for e in into_a)
            exact_hi = sum(Fraction(float(imdp.hi[e])) for e in into_a)
            assert Fraction(float(product.lo[k[0]])) <= exact_lo
            assert Fraction(float(product.hi[k[0]])) >= min(exact_hi, Fraction(1))
            checked += 1
    assert checked > 0
