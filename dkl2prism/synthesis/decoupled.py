"""Tighter certified bounds for a fixed strategy from the product structure of the Gaussian: orthogonally
decoupled transition sets (Mathiesen et al. 2024, arXiv 2411.11803), issue 15.

Setting. The learned model moves x to x' with x'_d ~ N(m_d(x), s_d²(x) + noise_d), independently over the
output dimensions d given x (one GP per output, diagonal noise). For x in cell c and action a the bounds
stage gives m_d(x) ∈ [mean_lo, mean_hi] and s_d²(x) ∈ [var_lo, var_hi]. The joint IMDP bounds the mass of
every successor *cell* separately, which lets nature pick any distribution with those cell intervals; the
true successor distribution is a product of one 1-D Gaussian per dimension, all from one x.

Slots and marginal boxes. Per dimension d let E_d be the distinct cell edges of the partition along d (a
grid refined by halvings: every cell is a union of *elementary boxes*, products of consecutive-edge
intervals [E_d[k], E_d[k+1]]), K_d the number of elementary intervals. For a row (cell c, action a) the
*window* along d is the elementary intervals k0 .. k1 within WINDOW_SIGMAS standard deviations of the mean
range, the *window box* the product of the windows, and the successor's coordinate d falls in one of the
*slots*

    below X (−∞, E_d[0]) | X left of the window [E_d[0], E_d[k0]] | the window's slots (padded with empty
    slots to a common width) | X right of it [E_d[k1+1], E_d[K]] | above X.

Any window is sound (it only decides what is resolved and what is merged). The window is cut into slots
only at the edges E_d[j] (k0 < j ≤ k1) where a cell boundary across d meets the row's window box, i.e. two
elementary boxes of the window box, neighbours across E_d[j], lie in different cells (*local slots*;
:func:`window_slots`, by a summed-area table of those boundaries, :func:`boundary_tables`). All that the
argument below needs of the window's slots is that every *slot box* (one window slot per dimension) lies
inside one cell. Local slots have it: if a slot box held elementary boxes of two cells, a path of
elementary boxes inside it from one to the other, one index changing by one per step, changes cell at some
step, across an edge E_d[j] strictly inside the slot along d between two elementary boxes of the window box,
which is then a cut: a contradiction. (The *elementary slots*, each window interval its own slot, have it
trivially; on a grid of equal cells every edge is a cut and the two coincide. Fewer cuts never loosen the
bound in exact arithmetic: the exact mass interval of a union of slots lies inside the sum of its parts'
intervals, so every marginal the merged box allows splits into one the finer boxes allow, on parts of equal
W.) Why: a split adds its edges to E_d for the whole partition, so with elementary slots every row's window
gets finer with every round, also far from any split cell; a local slot is only as fine as the cells the
row's window meets (Dubins, 4 × 4,600 splits, round 3: 24.5 M slot combinations instead of 121 M).

Every slot's mass h lies in [lo, hi], the exact outward-rounded extrema of the 1-D Gaussian mass over mean ∈
[mean_lo, mean_hi] and total variance ∈ [var_lo + noise, var_hi + noise] (bounds/transitions.py:
_interval_bounds_from_sigma, floor 0), so for every x in c the marginal p_d(·|x) of dimension d lies in the
box B_d(c, a) = {p : lo ≤ p ≤ hi, Σ p = 1}. The successor distribution from x is Π_d p_d(k_d|x), hence it
lies in the set of *conditional products* p_1(k_1) p_2(k_2|k_1) … p_n(k_n|k_<n) with every conditional in
its box.

Decoupled Bellman operator (of a reachability problem: the success problem, target = accepting DFA states,
and the failure problem, target = rejecting DFA states or leaving X, whose lower bound gives p̂ = 1 − it).
For a value vector v over product states (c, q) (s = c·n_dfa + q) and a live state s = (c, q) with action
a = σ(c, q):

    W_n(k) = v(cell(k), δ(q, L(cell(k))))   k a slot box of the window (cell(k) the cell containing it);
             the outside value (0 success, 1 failure) if a slot is outside X;
             0 on the merged slots and padding (a "truncated" mass: neither target; the failure problem's
             0 is what makes p̂ = 1 − it count it as a success, the success problem's 0 a failure);
    W_{d−1}(k_<d) = min_{p ∈ B_d} Σ_k p(k) W_d(k_<d, k)      (innermost dimension first),
    T(v)(s) = W_0.

Special slots (how T is evaluated). W_n is u (the outside value) wherever some coordinate is an outside
slot, and 0 wherever none is but some coordinate is a merged or padding slot. So below a prefix k_≤d that
ends in an outside slot (its other entries window slots) every inner value is u, and the inner recursion is u
exactly (every B_e holds a distribution, the true marginal, and Σ p = 1); below one that ends in a merged
slot it is Z_{d+1}, the recursive min over the dimensions e > d of u·[some k_e outside]: Z_n = 0 and
Z_e = min_{p ∈ B_e} (u on e's two outside slots, Z_{e+1} on its other slots). Hence only the window slot
combinations need a tensor (Π_d w_d entries, not Π_d (w_d + 4): 64 against 512 for windows of 4 slots in
3D, 243 against 16,807 for 3 slots in 5D), and level d's vector of a window prefix is [u, Z_{d+1}, the
window slots' inner values, Z_{d+1}, u] (:func:`window_recursive_min`; the same recursion as
:func:`recursive_min` of the full tensor, its constants exact where that one's level bounds them from below).
Padding slots carry no mass (lo = hi = 0), so their value (0) does not change the minimum.

Fixed states: the target 1; the other decided DFA states 0; live states without an action (product states
the joint IMDP never reaches) 0, i.e. the success problem counts reaching them as a failure and the failure
problem as a success, both pessimistic for the bound being computed.

Why T bounds the truth (argued for the success problem; the failure problem is the same with its target).
Let V(x, q) be the probability of success under the controller from x with DFA state q, and
L(c, q) = inf_{x ∈ c} V(x, q). For x in c, V(x, q) = E_x[V(x', δ(q, L(x')))] (0 outside X), and on a
slot box the integrand is ≥ the constant L(cell, q') (the box lies in that cell), on merged slots ≥ 0. So
V(x, q) ≥ Σ_k Π_d p_d(k_d|x) W_n[L](k) ≥ T(L)(c, q): the recursive minimum is at most the value at any
conditional product (each inner min is pointwise in the prefix, over a set that contains the product's
conditional), in particular at x's own product. Taking the infimum over x: T(L) ≤ L.

Route used for the bounds (monotone iteration from a certified bound). T is monotone. If v ≤ L then
T(v) ≤ T(L) ≤ L, and a float-sound lower bound T̃(v) ≤ T(v) too; so v ← max(v, T̃(v)), started from the
run's certified p̌ (which is ≤ L: that is what the joint IMDP's certificate proves, for every product state),
stays ≤ L at every sweep, Gauss–Seidel order included (each update reads only vectors that are ≤ L). The
failure problem starts from 1 − p̂ rounded down (≤ the certified lower bound of the failure probability the
engine computed p̂ from, ≤ the true one), and p̂_out = 1 − its result rounded up. This needs nothing beyond
the run's own certificate (in particular not that the joint IMDP's intervals are products of these factors),
and the output is never worse than the run's bounds. Since every iterate is ≤ L, the iteration may stop after
any number of sweeps (the budget: ``sweeps`` and ``tol`` of :func:`decoupled_bounds`, synthesis.decoupled_sweeps
and decoupled_tolerance): a cap costs tightness, never soundness. Nor does the soundness of the output rest on
the independent certificate below; that one is a cross-check (synthesis.decoupled_check).

Independent certificate (:func:`check_lower_certificate`; no graph condition, no use of the run's bounds).
If v' ∈ [0, 1], v' = 1 on the target, v' = 0 at every other fixed state, and a float-sound lower bound of
T(v')(s) is STRICTLY greater than v'(s) at every live state with v'(s) > 0, then v' ≤ V_od = lfp T ≤ L.
Proof: x = v' − V_od, m = max x > 0 attained at s* with v'(s*) > 0 (elsewhere x ≤ 0); T(V_od)(s*) is
attained by a conditional product p* (the minimisers of every level composed), and T(v')(s*) ≤ p*·v', so
m = v'(s*) − V_od(s*) < T(v')(s*) − T(V_od)(s*) ≤ p*·(v' − V_od) ≤ m, a contradiction. (V_od ≤ L: the
Kleene iterates T^k(1_target) are below every T-pre-fixed point, L among them.) :func:`certify_lower` makes
such a v' from a candidate: shifted down by η·w (w ≈ the worst expected number of steps, so the strict check
has a margin ≈ η per state), failing states lowered by a margin relative to their deficit until it passes.
:func:`decoupled_bounds` runs it on both of its results as a cross-check that does not lean on the run's
bounds (Dubins φ1, 4 × 4,600 splits: both pass in every round; the certified vector is at most 1e-12 below
the output in the initial round, and up to 0.05 below it at a few thousand states in the refined rounds,
where the repair lowers states whose strict inequality fails).

Float soundness of T̃ (per level, along the slot axis, L entries): by weak duality, for every λ
    min_{p ∈ B} p·W ≥ g(λ) = λ + Σ_k lo_k (W_k − λ)⁺ − Σ_k hi_k (λ − W_k)⁺
(p·W = λ + Σ p_k (W_k − λ), each term ≥ lo_k (W_k − λ) where W_k ≥ λ, ≥ hi_k (W_k − λ) below), attained at
nature's greedy breakpoint λ. fl(g) is within γ_{L+4} (|λ| + Σ |t_k|) of g (two roundings per term, a sum of
L + 1 terms; Higham §3.1, §4.2; bellman.py's one-level bound, here dense along the last axis), so
fl(g) − that allowance, one float down, clipped to [0, 1] (the exact minimum of values in [0, 1] is in
[0, 1]) is a lower bound. The recursion is monotone in W, so lower bounds of the inner levels give a lower
bound of the outer: T̃(v) ≤ T(v).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from dkl2prism.bounds.artifact import PosteriorBounds
from dkl2prism.bounds.transitions import _interval_bounds_from_sigma
from dkl2prism.partition import Partition
from dkl2prism.strategy import NO_ACTION, StrategyTables
from dkl2prism.synthesis.bellman import UNIT_ROUNDOFF, gamma, one_minus_up

WINDOW_SIGMAS = 7.0  # the window: elementary intervals within this many standard deviations of the mean range
CHUNK_ELEMENTS = 1 << 21  # rows per vectorised evaluation: a largest tensor of at most about this many entries
PAD_RATIO = 1.25  # ... or padded to more than about this many times its rows' own largest tensors
MIN_CHUNK_ROWS = 64  # ... once it has this many rows (fewer, larger chunks below: numpy's per-call overhead)
CACHE_ELEMENTS = 1 << 26  # index tensors kept across sweeps: at most about this many entries (int32: 256 MiB)
MAX_ELEMENTARY = 50_000_000  # elementary boxes of a partition beyond which the decoupled bounds are skipped
OUTSIDE, ZERO = -1, -2  # slot codes: outside X; merged / padding (value 0)
SWEEPS = 200  # default sweep budget of the monotone iteration (synthesis.decoupled_sweeps' default)
TOLERANCE = 1e-9  # ... which stops once no value moves by more than this in a sweep (decoupled_tolerance's)
INDEPENDENT_STEP_SWEEPS = 8  # sweeps of the expected steps w (the certificate's shift direction) in decoupled_bounds


# ---------------------------------------------------------------------------------------------------
# Geometry: elementary boxes and per-dimension marginal boxes


@dataclass(frozen=True)
class Elementary:
    """The elementary boxes of a partition: ``edges[d]`` the distinct cell edges along d, ``cell`` (Π K_d,)
    the cell containing each elementary box (C order over (k_1, …, k_n))."""

    edges: tuple[np.ndarray, ...]
    cell: np.ndarray

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(e.size - 1 for e in self.edges)


def elementary_boxes(partition: Partition) -> Elementary:
    """Distinct edges per dimension and the cell of every elementary box (located at its centre: an
    elementary box lies inside exactly one cell, whose edges are among the edges, so its centre is interior)."""
    P = partition
    edges = tuple(np.unique(np.concatenate([P.lower[:, d], P.upper[:, d]])) for d in range(P.dim))
    shape = tuple(e.size - 1 for e in edges)
    total = int(np.prod(shape))
    if total > MAX_ELEMENTARY:
        raise ValueError(f"{total} elementary boxes (more than {MAX_ELEMENTARY})")
    mids = [0.5 * (e[:-1] + e[1:]) for e in edges]
    grid = np.meshgrid(*mids, indexing="ij")
    centres = np.stack([g.reshape(-1) for g in grid], axis=1)
    cell = np.empty(total, dtype=np.int64)
    step = 1 << 18
    for i in range(0, total, step):
        cell[i:i + step] = P.locate(centres[i:i + step])
    return Elementary(edges, cell)


@dataclass(frozen=True)
class Windows:
    """Per row (a (cell, action) pair) and dimension: first window interval ``k0`` and window length ``nw``."""

    k0: np.ndarray  # (R, n) int64
    nw: np.ndarray  # (R, n) int64, ≥ 1


def _sigmas(b: PosteriorBounds, noise: np.ndarray, cells: np.ndarray, actions: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(R, n) mean bounds and standard deviations of the total variance (posterior + noise, added as
    variances: the builder's convention)."""
    m_lo, m_hi = b.mean_lo[actions, cells], b.mean_hi[actions, cells]
    s_lo = np.sqrt(b.var_lo[actions, cells] + noise[None, :])
    s_hi = np.sqrt(b.var_hi[actions, cells] + noise[None, :])
    return m_lo, m_hi, s_lo, s_hi


def windows(el: Elementary, b: PosteriorBounds, noise: np.ndarray, cells: np.ndarray, actions: np.ndarray
            ) -> Windows:
    """The elementary intervals within WINDOW_SIGMAS deviations of each row's mean range (at least one)."""
    m_lo, m_hi, _s_lo, s_hi = _sigmas(b, noise, cells, actions)
    k0s, nws = [], []
    for d, e in enumerate(el.edges):
        K = e.size - 1
        a = m_lo[:, d] - WINDOW_SIGMAS * s_hi[:, d]
        c = m_hi[:, d] + WINDOW_SIGMAS * s_hi[:, d]
        k0 = np.searchsorted(e[1:], a, side="right")  # first interval with upper edge > a
        k1 = np.searchsorted(e[:-1], c, side="left") - 1  # last interval with lower edge < c
        k0 = np.clip(k0, 0, K - 1)
        k1 = np.clip(k1, k0, K - 1)
        k0s.append(k0)
        nws.append(k1 - k0 + 1)
    return Windows(np.stack(k0s, 1).astype(np.int64), np.stack(nws, 1).astype(np.int64))


def boundary_tables(el: Elementary) -> list[np.ndarray]:
    """Per dimension d the summed-area table of the cell boundaries across d: B_d[k] = 1 where the elementary
    boxes k and k + e_d lie in different cells (K_d − 1 entries along d, K_a along every other a), S_d[k] =
    Σ_{j < k} B_d[j] (componentwise <; one leading zero plane per axis), so that the number of boundaries in
    any box of B's index space is an inclusion–exclusion of 2^n entries of S_d. int32: counts ≤ Π K ≤
    MAX_ELEMENTARY < 2^31."""
    shape, n = el.shape, len(el.shape)
    cell = el.cell.reshape(shape)
    out = []
    for d in range(n):
        lo = np.take(cell, np.arange(shape[d] - 1), axis=d)
        hi = np.take(cell, np.arange(1, shape[d]), axis=d)
        S = (lo != hi).astype(np.int32)
        for ax in range(n):
            np.cumsum(S, axis=ax, out=S)
        out.append(np.pad(S, [(1, 0)] * n))
    return out


@dataclass(frozen=True)
class Slots:
    """The window slots of each row, per dimension d: ``start[d]``, ``stop[d]`` (R, w_d) the elementary
    intervals [start, stop) each slot covers (the slot is [E_d[start], E_d[stop]]), ``count`` (R, n) the
    slots used (≥ 1); beyond ``count`` a dummy slot start = k0, stop = k0 + 1 that no mass is given to."""

    start: tuple[np.ndarray, ...]
    stop: tuple[np.ndarray, ...]
    count: np.ndarray


def window_slots(el: Elementary, win: Windows, tables: list[np.ndarray] | None = None,
                 block: int = 1 << 22) -> Slots:
    """Each row's window cut into slots along every dimension (module docstring, "local slots").

    With ``tables`` (:func:`boundary_tables`) the window along d is cut only at the edges E_d[j], k0 < j ≤ k1,
    where some cell boundary across d crosses the row's window box: the boundary count of the box
    [j − 1, j) × Π_{a ≠ d} [k0_a, k0_a + nw_a) of B_d is positive. Without, at every edge (each elementary
    interval its own slot, the elementary slots). ``block``: about this many (row, edge) pairs at a time."""
    R, n = win.k0.shape
    starts, stops, counts = [], [], []
    for d in range(n):
        w = int(win.nw[:, d].max()) if R else 1
        i = np.arange(w)
        inside = i[None, :] < win.nw[:, d:d + 1]
        cut = inside & (i[None, :] > 0)  # a cut before window interval i: at edge E_d[k0 + i]
        if tables is not None and w > 1:
            S = tables[d]
            K = el.shape[d]
            step = max(1, block // w)
            for r0 in range(0, R, step):
                r1 = min(R, r0 + step)
                k0 = win.k0[r0:r1]
                kn = k0 + win.nw[r0:r1]
                jb = np.minimum(k0[:, d:d + 1] + i[None, :] - 1, K - 2).clip(0)  # B_d index of edge k0 + i
                total = np.zeros(jb.shape, dtype=np.int64)
                for corner in range(1 << n):  # inclusion–exclusion over the box's 2^n corners
                    sign, idx = 1, []
                    for a in range(n):
                        up = (corner >> a) & 1
                        sign = sign if up else -sign
                        if a == d:
                            idx.append(jb + up)
                        else:
                            idx.append(np.broadcast_to((kn[:, a] if up else k0[:, a])[:, None], jb.shape))
                    total += sign * S[tuple(idx)]
                cut[r0:r1] &= total > 0
        is_start = cut.copy()
        is_start[:, 0] = True
        slot = np.cumsum(is_start, axis=1) - 1
        count = is_start.sum(1)
        wl = int(count.max()) if R else 1
        k0d = win.k0[:, d]
        start = np.repeat(k0d[:, None], wl, axis=1)
        rr, ii = np.nonzero(is_start)
        start[rr, slot[rr, ii]] = k0d[rr] + ii
        stop = np.empty_like(start)
        stop[:, :-1] = start[:, 1:]
        s = np.arange(wl)[None, :]
        last = s == count[:, None] - 1
        stop = np.where(last, (k0d + win.nw[:, d])[:, None], stop)
        pad = s >= count[:, None]
        start = np.where(pad, k0d[:, None], start)
        stop = np.where(pad, k0d[:, None] + 1, stop)
        starts.append(start)
        stops.append(stop)
        counts.append(count)
    return Slots(tuple(starts), tuple(stops), np.stack(counts, 1).astype(np.int64))


def marginal_boxes(el: Elementary, b: PosteriorBounds, noise: np.ndarray, cells: np.ndarray, actions: np.ndarray,
                   win: Windows, widths: tuple[int, ...] | None = None, slots: Slots | None = None
                   ) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Per dimension d the slot codes ``g`` (R, S_d) and the mass bounds ``lo``, ``hi`` (R, S_d) of the rows
    (cells[r], actions[r]) with S_d = widths[d] + 4 slots: 0 below X, 1 X left of the window, 2 .. S_d − 3
    the window's slots (``slots``, :func:`window_slots`; the elementary slots if None; padding beyond their
    count: [0, 0]), S_d − 2 X right of it, S_d − 1 above X. ``g`` is the first elementary interval of a window
    slot (the slot's cell is that of any elementary box in it), OUTSIDE for slots outside X, ZERO for the
    merged and padding slots."""
    m_lo, m_hi, s_lo, s_hi = _sigmas(b, noise, cells, actions)
    R = cells.size
    if slots is None:
        slots = window_slots(el, win)
    if widths is None:
        widths = tuple(int(x) for x in slots.count.max(0)) if R else (1,) * len(el.edges)
    gs, los, his = [], [], []
    for d, e in enumerate(el.edges):
        K, w = e.size - 1, widths[d]
        S = w + 4
        k0, nw = win.k0[:, d], win.nw[:, d]
        used = np.arange(w)[None, :] < slots.count[:, d:d + 1]
        first, stop = _pad_to(slots.start[d], w, k0), _pad_to(slots.stop[d], w, k0 + 1)
        a = np.empty((R, S))
        c = np.empty((R, S))
        a[:, 0], c[:, 0] = -np.inf, e[0]
        a[:, S - 1], c[:, S - 1] = e[-1], np.inf
        a[:, 2:S - 2], c[:, 2:S - 2] = e[first], e[stop]
        k1 = k0 + nw - 1
        has_l, has_r = k0 > 0, k1 < K - 1
        # merged slots (an interval of X where present; a dummy valid interval where not, zeroed below)
        a[:, 1], c[:, 1] = e[0], np.where(has_l, e[k0], e[1])
        a[:, S - 2], c[:, S - 2] = np.where(has_r, e[np.minimum(k1 + 1, K)], e[K - 1]), e[-1]
        md = (slice(None), slice(d, d + 1))
        lo, hi = _interval_bounds_from_sigma(a, c, m_lo[md], m_hi[md], s_lo[md], s_hi[md], floor=0.0)
        present = np.ones((R, S), dtype=bool)
        present[:, 1], present[:, S - 2] = has_l, has_r
        present[:, 2:S - 2] = used
        lo = np.where(present, lo, 0.0)
        hi = np.where(present, hi, 0.0)
        g = np.full((R, S), ZERO, dtype=np.int64)
        g[:, 0] = g[:, S - 1] = OUTSIDE
        g[:, 2:S - 2] = np.where(used, first, ZERO)
        gs.append(g)
        los.append(lo)
        his.append(hi)
    return gs, los, his


def _pad_to(x: np.ndarray, w: int, fill: np.ndarray) -> np.ndarray:
    """The first ``w`` columns of ``x`` (R, ·), padded with ``fill`` (R,) where it has fewer."""
    if x.shape[1] >= w:
        return x[:, :w]
    return np.concatenate([x, np.repeat(fill[:, None], w - x.shape[1], axis=1)], axis=1)


# ---------------------------------------------------------------------------------------------------
# One level: min over a box of distributions along the last axis


def level_min(W: np.ndarray, lo: np.ndarray, hi: np.ndarray, sound: bool = True) -> np.ndarray:
    """min_{p : lo ≤ p ≤ hi, Σ p = 1} Σ_k p_k W_k along the last axis (lo, hi broadcast against W).

    ``sound``: a float-sound lower bound (the dual bound at nature's greedy breakpoint λ, less its rounding
    allowance γ_{L+4}(|λ| + Σ|t|), one float down, clipped to [0, 1]: module docstring); otherwise the
    plain floating-point value of the dual at λ (= the minimum in exact arithmetic)."""
    L = W.shape[-1]
    lo_b, hi_b = np.broadcast_to(lo, W.shape), np.broadcast_to(hi, W.shape)
    order = np.argsort(W, axis=-1, kind="stable")
    # slack and room from the (small, broadcast) boxes: one gather of the W-sized tensor, not three
    slack = np.take_along_axis(np.broadcast_to(hi - lo, W.shape), order, -1)
    room = 1.0 - np.sum(lo, axis=-1, keepdims=True)
    before = np.cumsum(slack, -1) - slack
    # the greedy fills the entries in increasing W: the breakpoint is the first whose slack it does not fill
    # (any λ gives a valid dual bound, so how exactly the float comparison picks it does not matter)
    not_full = (room - before < slack) & (slack > 0)
    j = np.where(not_full.any(-1), np.argmax(not_full, -1), L - 1)
    lam = np.take_along_axis(W, np.take_along_axis(order, j[..., None], -1), -1)
    dif = W - lam
    terms = np.where(dif >= 0.0, lo_b * dif, hi_b * dif)
    g = lam[..., 0] + terms.sum(-1)
    if not sound:
        return g
    allowance = gamma(L + 4) * (np.abs(lam[..., 0]) + np.abs(terms).sum(-1)) * (1.0 + 4 * UNIT_ROUNDOFF)
    return np.clip(np.nextafter(g - allowance, -np.inf), 0.0, 1.0)


def recursive_min(W: np.ndarray, lo: list[np.ndarray], hi: list[np.ndarray], sound: bool = True) -> np.ndarray:
    """W_0 (R,) from W_n (R, S_1, …, S_n) and the per-dimension boxes lo[d], hi[d] (R, S_d): the min over
    B_d along axis d, innermost dimension first (each level pointwise in the prefix k_<d)."""
    n = len(lo)
    R = W.shape[0]
    for d in reversed(range(n)):
        shp = (R,) + (1,) * d + (-1,)
        W = level_min(W, lo[d].reshape(shp), hi[d].reshape(shp), sound=sound)
    return W


def window_recursive_min(W: np.ndarray, lo: list[np.ndarray], hi: list[np.ndarray], outside: float,
                         sound: bool = True) -> np.ndarray:
    """:func:`recursive_min` of the full slot tensor, from its window part only: W (R, w_1, …, w_n) on the
    window slot combinations, lo[d], hi[d] (R, w_d + 4) in marginal_boxes' layout, ``outside`` the value u of
    leaving X (module docstring, "special slots"). At level d the vector along d of a window prefix is
    [u, Z_{d+1}, inner values of the window slots, Z_{d+1}, u], Z the value below a merged slot."""
    n = len(lo)
    R = W.shape[0]
    u = float(outside)
    Z = np.zeros(R)  # Z_n: nothing inside the innermost dimension
    for d in reversed(range(n)):
        S = lo[d].shape[1]
        pre = W.shape[1:-1]
        full = np.empty((R,) + pre + (S,))
        full[..., 0] = full[..., S - 1] = u
        full[..., 1] = full[..., S - 2] = Z.reshape((R,) + (1,) * len(pre))
        full[..., 2:S - 2] = W
        shp = (R,) + (1,) * d + (S,)
        W = level_min(full, lo[d].reshape(shp), hi[d].reshape(shp), sound=sound)
        if d > 0:  # Z_d = min over B_d of [u on the outside slots, Z_{d+1} elsewhere]
            zv = np.empty((R, S))
            zv[:, 0] = zv[:, S - 1] = u
            zv[:, 1:S - 1] = Z[:, None]
            Z = level_min(zv, lo[d], hi[d], sound=sound)
    return W


# ---------------------------------------------------------------------------------------------------
# Reachability problems over the product and their Bellman operator


@dataclass(frozen=True)
class Problem:
    """A reachability problem of the strategy's product: ``fixed`` (n_states,) the fixed values (NaN on the
    live states with an action, ``rows``), ``outside`` the value of leaving X (1 failure, 0 success)."""

    fixed: np.ndarray
    outside: float

    @property
    def live(self) -> np.ndarray:
        return np.flatnonzero(np.isnan(self.fixed))


@dataclass
class Chunk:
    """Rows evaluated together: product states ``states``, their DFA state ``q``, the row's slot codes and
    boxes (marginal_boxes), and the flat product-state index tensor (cached when small)."""

    states: np.ndarray
    q: np.ndarray
    g: list[np.ndarray]
    lo: list[np.ndarray]
    hi: list[np.ndarray]
    index: np.ndarray | None = None


class Operator:
    """T̃ (and its plain-float twin) for the live product states of one strategy (module docstring)."""

    def __init__(self, partition: Partition, bounds: PosteriorBounds, noise: np.ndarray, tables: StrategyTables,
                 chunk_elements: int = CHUNK_ELEMENTS, local: bool = True,
                 cache_elements: int = CACHE_ELEMENTS) -> None:
        """``local``: the local slots (each row's window cut only where a cell boundary crosses it; module
        docstring); False: the elementary slots (every window interval its own slot: never tighter, up to
        rounding, and the same on a grid of equal cells; for comparison). ``cache_elements``: index tensors
        kept across sweeps, at most about this many entries in all (the rest are rebuilt at every evaluation)."""
        self.el = elementary_boxes(partition)
        self.n_dfa = int(tables.dfa_delta.shape[0])
        self.tables = tables
        self.n_states = partition.n_cells * self.n_dfa
        acc, rej = tables.dfa_accepting, tables.dfa_rejecting
        live_q = ~(acc | rej)
        strat = tables.strategy.reshape(-1)
        q_all = np.arange(self.n_states) % self.n_dfa
        self.states = np.flatnonzero(live_q[q_all] & (strat >= 0))
        self.accepting = acc[q_all]
        self.rejecting = rej[q_all]
        cells, actions = self.states // self.n_dfa, strat[self.states]
        noise = np.asarray(noise, dtype=np.float64)
        win = windows(self.el, bounds, noise, cells, actions)
        slots = window_slots(self.el, win, boundary_tables(self.el) if local else None)
        self.slot_counts = slots.count
        width = slots.count
        # rows of similar slot counts together: lexicographic order of the counts (dimension 0 first), and a
        # chunk closes once its largest tensor (padded to its largest count per dimension) would pass about
        # chunk_elements entries, or PAD_RATIO × its rows' own (after MIN_CHUNK_ROWS rows)
        order = np.lexsort(width.T[::-1])
        # a row's largest tensor: the innermost level's, its window combinations with that level's 4 specials
        own = np.prod(width[:, :-1], axis=1) * (width[:, -1] + 4)
        self.chunks: list[Chunk] = []
        cached = 0
        i = 0
        while i < order.size:
            j = i + 1
            top = width[order[i]].copy()
            exact = int(own[order[i]])
            while j < order.size:
                nxt = np.maximum(top, width[order[j]])
                padded = (j + 1 - i) * int(np.prod(nxt[:-1])) * int(nxt[-1] + 4)
                wasteful = j - i >= MIN_CHUNK_ROWS and padded > PAD_RATIO * (exact + own[order[j]])
                if padded > chunk_elements or wasteful:
                    break
                top = nxt
                exact += int(own[order[j]])
                j += 1
            rows = np.sort(order[i:j])
            sub = Windows(win.k0[rows], win.nw[rows])
            sub_slots = Slots(tuple(x[rows] for x in slots.start), tuple(x[rows] for x in slots.stop),
                              slots.count[rows])
            g, lo, hi = marginal_boxes(self.el, bounds, noise, cells[rows], actions[rows], sub,
                                       tuple(int(x) for x in top), sub_slots)
            ch = Chunk(self.states[rows], self.states[rows] % self.n_dfa, g, lo, hi)
            if cached + (j - i) * int(np.prod(top)) <= cache_elements:
                ch.index = self._index(ch)
                cached += ch.index.size
            self.chunks.append(ch)
            i = j
        # window slot combinations evaluated per sweep (padding included)
        self.elements = sum(ch.states.size * int(np.prod([g.shape[1] - 4 for g in ch.g])) for ch in self.chunks)

    def _index(self, ch: Chunk, full: bool = False) -> np.ndarray:
        """(R, w_1, …, w_n) product-state index of every window slot combination (n_states on padding: value
        0, and no mass there). ``full``: (R, S_1, …, S_n) over all slots, with n_states for ZERO (value 0),
        n_states + 1 for OUTSIDE (the problem's outside value; outside beats merged): the tensor of
        :func:`recursive_min`, which the evaluation does not build (:func:`window_recursive_min`)."""
        n = len(ch.g)
        R = ch.states.size
        shape_el = self.el.shape
        flat = np.zeros((R,) + (1,) * n, dtype=np.int64)
        outside = np.zeros((R,) + (1,) * n, dtype=bool)
        zero = np.zeros((R,) + (1,) * n, dtype=bool)
        for d in range(n):
            g = ch.g[d] if full else ch.g[d][:, 2:-2]
            gd = g.reshape((R,) + (1,) * d + (-1,) + (1,) * (n - d - 1))
            outside = outside | (gd == OUTSIDE)
            zero = zero | (gd == ZERO)
            flat = flat * shape_el[d] + np.maximum(gd, 0)
        ok = ~(outside | zero)
        cell = self.el.cell[np.where(ok, flat, 0)]
        letter = self.tables.cell_letter[cell]
        q_next = self.tables.dfa_delta[ch.q.reshape((R,) + (1,) * n), letter]
        idx = cell * self.n_dfa + q_next
        idx = np.where(outside, self.n_states + 1, np.where(zero, self.n_states, idx))
        return idx.astype(np.int32 if self.n_states + 2 < 2 ** 31 else np.int64)  # half the memory of a cache

    def problem(self, failure: bool) -> Problem:
        """The success problem (target accepting) or the failure problem (target rejecting or leaving X)."""
        fixed = np.where(self.rejecting if failure else self.accepting, 1.0, 0.0)
        fixed[self.states] = np.nan
        return Problem(fixed, 1.0 if failure else 0.0)

    def evaluate(self, ch: Chunk, values: np.ndarray, outside: float, sound: bool = True,
                 maximise: bool = False) -> np.ndarray:
        """T̃(values) at the chunk's states (``values`` (n_states,), fixed states included): innermost
        dimension first. ``maximise`` (plain float only) gives the recursive max instead."""
        idx = ch.index if ch.index is not None else self._index(ch)
        ext = np.concatenate([values, [0.0, outside]])
        W = ext[idx]
        if maximise:  # max_p p·W = −min_p p·(−W), level by level
            return -window_recursive_min(-W, ch.lo, ch.hi, -outside, sound=False)
        return window_recursive_min(W, ch.lo, ch.hi, outside, sound=sound)

    def bellman(self, values: np.ndarray, outside: float, sound: bool = True) -> np.ndarray:
        """(n_states,) T̃(values) at the live states, ``values`` elsewhere."""
        out = values.copy()
        for ch in self.chunks:
            out[ch.states] = self.evaluate(ch, values, outside, sound)
        return out

    def iterate(self, start: np.ndarray, prob: Problem, sweeps: int, tol: float) -> tuple[np.ndarray, int, float]:
        """v ← max(v, T̃(v)), Gauss–Seidel over the chunks, from ``start`` (a lower bound of L: module docstring;
        the fixed states are set to the problem's values). Returns (v, sweeps done, last sweep's largest move)."""
        v = np.where(np.isnan(prob.fixed), np.nan_to_num(start, nan=0.0), prob.fixed)
        v = np.clip(v, 0.0, 1.0)
        change, done = np.inf, 0
        while done < sweeps and change > tol:
            done += 1
            change = 0.0
            for ch in self.chunks:
                t = self.evaluate(ch, v, prob.outside)
                old = v[ch.states]
                new = np.maximum(old, t)
                change = max(change, float(np.max(new - old, initial=0.0)))
                v[ch.states] = new
        return v, done, change


# ---------------------------------------------------------------------------------------------------
# The independent certificate


def check_lower_certificate(op: Operator, prob: Problem, values: np.ndarray) -> np.ndarray:
    """(n_states,) bool: the states where ``values`` fails the strict certificate (module docstring): a fixed
    state whose value differs from the problem's, a value outside [0, 1], or a live state with v > 0 where the
    float-sound T̃(v) is not strictly above v. No failures ⇒ values ≤ V_od ≤ the true probability."""
    v = np.asarray(values, dtype=np.float64)
    fixed = ~np.isnan(prob.fixed)
    bad = ~np.isfinite(v) | (v < 0) | (v > 1)
    bad |= fixed & (v != np.nan_to_num(prob.fixed))
    if bad.any():
        return bad
    t = op.bellman(v, prob.outside)
    return ~fixed & (v > 0) & ~(t > v)


@dataclass(frozen=True)
class Certified:
    values: np.ndarray
    passed: bool
    lowered: int  # states the repair lowered
    rounds: int


def expected_steps(op: Operator, prob: Problem, sweeps: int) -> np.ndarray:
    """w ≈ nature's worst expected number of steps among the live states, w ← 1 + max-recursion(w) (plain
    float, ``sweeps`` times from 0): only the direction of the certificate's shift, the check decides."""
    w = np.zeros(op.n_states)
    for _ in range(sweeps):
        nxt = w.copy()
        for ch in op.chunks:
            nxt[ch.states] = 1.0 + op.evaluate(ch, w, 0.0, sound=False, maximise=True)
        w = nxt
    return w


def certify_lower(op: Operator, prob: Problem, candidate: np.ndarray, eta: float = 1e-13, step_sweeps: int = 20,
                  rounds: int = 30, margin: float = 1e-6, steps: np.ndarray | None = None) -> Certified:
    """A vector that passes :func:`check_lower_certificate`, from ``candidate``: shifted down by η·w
    (:func:`expected_steps`), then failing states lowered to their bound less (1 + margin) × the deficit
    (relative, so the lowering dies out instead of creeping), for ``rounds`` rounds, then to 0 (0 needs no check).
    Lowering keeps every hypothesis; only the final whole check decides. ``steps``: w computed before (it
    depends on the operator only, not on the problem), else :func:`expected_steps` with ``step_sweeps``."""
    live = np.isnan(prob.fixed)
    w = expected_steps(op, prob, step_sweeps) if steps is None else steps
    v = np.where(live, np.clip(np.nan_to_num(candidate) - eta * w, 0.0, 1.0), np.nan_to_num(prob.fixed))
    moved = np.zeros(op.n_states, dtype=bool)
    for r in range(rounds + 1):
        t = op.bellman(v, prob.outside)
        fail = live & (v > 0) & ~(t > v)
        if not fail.any():
            return Certified(v, True, int(moved.sum()), r + 1)
        moved |= fail
        if r < rounds:
            deficit = v[fail] - t[fail]
            v[fail] = np.clip(v[fail] - (1 + margin) * deficit - 4 * np.spacing(v[fail]), 0.0, 1.0)
        else:
            v[fail] = 0.0
    passed = not check_lower_certificate(op, prob, v).any()
    return Certified(v, passed, int(moved.sum()), rounds + 1)


# ---------------------------------------------------------------------------------------------------
# The stage's entry point


def decoupled_bounds(partition: Partition, bounds: PosteriorBounds, noise: np.ndarray, tables: StrategyTables,
                     sweeps: int = SWEEPS, tol: float = TOLERANCE, certified: bool = True, independent: bool = True,
                     local: bool = True) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """(p̌, p̂) per (cell, DFA state), tightened by the decoupled operator under the tables' strategy, and a
    record {"certified", "states_raised", "seconds", ...}. p̌_out ≥ the tables' p̌ and p̂_out ≤ their p̂; both
    stay bounds of the true probability under the strategy (module docstring: monotone iteration from the
    run's certified bounds). NaN entries (unreachable product states) stay NaN.

    ``certified`` False says the tables' bounds are not certified (synthesis fell back to value iteration that
    stopped early): the iteration then starts from 0 (p̌) and 1 (p̂), whose iterates are certified by
    monotonicity alone (Kleene: T^k(0) ≤ lfp), and the output, still combined with the tables' bounds, is as
    uncertified as they are (the record says so).

    ``sweeps``, ``tol``: the monotone iteration's budget per problem (at most ``sweeps`` sweeps, fewer once no
    value moves by more than ``tol`` in one); every iterate is a bound, so the cap only costs tightness. The
    record's "sweeps" says how many ran per problem (lower, upper), "capped" whether the budget stopped it.

    ``independent``: also run the strict certificate (:func:`certify_lower`, which does not use the run's
    bounds) on both results; the record's "independent" says whether each passed, how many states its repair
    lowered and by how much at most the certified vector lies below the output (the η·w shift, ~1e-12). The
    output is the monotone iteration's either way."""
    t0 = time.perf_counter()
    shape = tables.p_lo.shape
    p_lo, p_hi = tables.p_lo.copy(), tables.p_hi.copy()
    try:
        op = Operator(partition, bounds, noise, tables, local=local)
    except ValueError as e:  # too many elementary boxes: keep the run's bounds
        return p_lo, p_hi, {"certified": True, "states_raised": 0, "seconds": time.perf_counter() - t0,
                            "skipped": str(e)}
    t_op = time.perf_counter() - t0
    lo0 = np.nan_to_num(p_lo.reshape(-1), nan=0.0)
    t_it = time.perf_counter()
    succ = op.problem(failure=False)
    v, sweeps_lo, change_lo = op.iterate(lo0 if certified else np.zeros_like(lo0), succ, sweeps, tol)
    # 1 − p̂ rounded down is ≤ the certified failure lower bound p̂ was made from (p̂ = that rounded up from 1 − it)
    hi0 = np.nan_to_num(p_hi.reshape(-1), nan=1.0)
    y0 = 1.0 - hi0
    y0 = np.where(hi0 >= 0.5, y0, np.nextafter(y0, -np.inf)).clip(0.0, 1.0)  # exact for p̂ ≥ 1/2 (Sterbenz)
    fail = op.problem(failure=True)
    y, sweeps_hi, change_hi = op.iterate(y0 if certified else np.zeros_like(y0), fail, sweeps, tol)
    t_it = time.perf_counter() - t_it
    check: dict[str, Any] = {}
    if independent:
        t1 = time.perf_counter()
        w = expected_steps(op, succ, INDEPENDENT_STEP_SWEEPS)  # one shift direction serves both problems
        for name, prob, vec in (("lower", succ, v), ("upper", fail, y)):
            c = certify_lower(op, prob, vec, steps=w)
            live_s = op.states
            check[name] = {"passed": c.passed, "lowered": c.lowered, "rounds": c.rounds,
                           "max_shortfall": float(np.max(vec[live_s] - c.values[live_s], initial=0.0))}
        check["seconds"] = time.perf_counter() - t1
    new_lo = np.maximum(lo0, v).reshape(shape)
    new_hi = np.minimum(hi0, one_minus_up(y)).reshape(shape)
    nan = np.isnan(tables.p_lo)
    live = ~nan & (tables.strategy != NO_ACTION)
    new_lo = np.where(live, new_lo, tables.p_lo)
    new_hi = np.where(live, new_hi, tables.p_hi)
    raised = int(np.sum(new_lo[live] > tables.p_lo[live])) + int(np.sum(new_hi[live] < tables.p_hi[live]))
    record = {"certified": bool(certified), "states_raised": raised, "seconds": time.perf_counter() - t0,
              "sweeps": [sweeps_lo, sweeps_hi], "last_change": [change_lo, change_hi],
              # the sweep budget, not the tolerance, stopped the problem's iteration (its output still sound)
              "capped": [bool(change_lo > tol), bool(change_hi > tol)], "max_sweeps": int(sweeps),
              "tolerance": float(tol), "iteration_s": t_it,
              "rows": int(op.states.size), "chunks": len(op.chunks), "slot_combinations": int(op.elements),
              "operator_s": t_op}
    if independent:
        record["independent"] = check
    return new_lo, new_hi, record
