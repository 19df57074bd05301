"""Bounds over one-dimensional kernel inputs (S-DKL) from one shared grid of intervals."""

from __future__ import annotations

from typing import Any

import numpy as np

from dkl2prism.bounds.branch_bound import BranchAndBound, _bound_in_slices
from dkl2prism.bounds.enclosures import _Prepared


def _bounds_1d_grid(
    pre: _Prepared, zlo: np.ndarray, zhi: np.ndarray, bnb: BranchAndBound
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """One-dimensional kernel inputs (S-DKL): bound once on a fine grid of intervals covering all boxes,
    then each box's bound is the extreme over the grid intervals that cover it (a range-max query on a
    sparse table). Sound because the covering intervals' union contains the box; the over-reach is at
    most one grid step at each end. The step is lengthscale / grid_per_lengthscale, or a 32nd of the
    narrow boxes' width (their 10 % quantile) where that is finer: with a fixed step a refined cell's
    interval (on Dubins 0.02 wide against a step of 0.02) would be bounded over up to three times its width.
    None (bound each box directly) if the grid it needs would be too big."""
    a, b = float(np.min(zlo)), float(np.max(zhi))
    length = 1.0 / np.sqrt(2.0 * pre.gamma)
    coarse = length / bnb.grid_per_lengthscale
    step = coarse
    widths = zhi - zlo
    narrow = float(np.quantile(widths, 0.1)) / 32.0
    if narrow > 0.0:
        step = min(step, narrow)
    G_max = min(2**20, max(4 * zlo.shape[0], 4096))
    if (b - a) / step > G_max:
        wanted = step
        step = (b - a) / G_max  # as fine as the size limit allows
        if step > coarse or step > 4.0 * wanted:
            return None  # too coarse for these boxes: bound each box directly
    G = max(1, int(np.ceil((b - a) / step)))
    edges = a + step * np.arange(G + 1)
    edges[-1] = max(b, edges[-1])
    c = (0.5 * (edges[:-1] + edges[1:]))[:, None]
    h = (0.5 * (edges[1:] - edges[:-1]))[:, None]
    sb = _bound_in_slices(pre, c, h, bnb, want_seen=False)
    # covering index range [i0, i1]: edges[i0] <= zlo and edges[i1 + 1] >= zhi (fixed up after rounding)
    i0 = np.clip(np.floor((zlo - a) / step).astype(np.int64), 0, G - 1)
    i1 = np.clip(np.floor((zhi - a) / step).astype(np.int64), 0, G - 1)
    for _ in range(2):
        i0 = np.where(edges[i0] > zlo, np.maximum(i0 - 1, 0), i0)
        i1 = np.where(edges[i1 + 1] < zhi, np.minimum(i1 + 1, G - 1), i1)
    if not (np.all(edges[i0] <= zlo) and np.all(edges[i1 + 1] >= zhi)):
        return None  # cannot happen for finite input; fall back to the direct bounds rather than guess
    return (
        _range_reduce(sb.mean_lo, i0, i1, np.minimum),
        _range_reduce(sb.mean_hi, i0, i1, np.maximum),
        np.maximum(_range_reduce(sb.var_lo, i0, i1, np.minimum), 0.0),
        _range_reduce(sb.var_hi, i0, i1, np.maximum),
    )


def _range_reduce(values: np.ndarray, i0: np.ndarray, i1: np.ndarray, op: Any) -> np.ndarray:
    """op over values[i0[k] : i1[k] + 1] for every k, via a sparse table (levels of 2^j-wide extremes)."""
    table = [values]
    width = 1
    while 2 * width <= values.shape[0]:
        prev = table[-1]
        table.append(op(prev[:-width], prev[width:]))
        width *= 2
    span = i1 - i0 + 1
    level = np.floor(np.log2(span)).astype(np.int64)
    # guard the float log2 at exact powers of two
    level = np.where((1 << (level + 1)) <= span, level + 1, level)
    level = np.where((1 << level) > span, level - 1, level)
    out = np.empty(i0.shape[0])
    for j in np.unique(level):
        sel = level == j
        t = table[int(j)]
        out[sel] = op(t[i0[sel]], t[i1[sel] - (1 << int(j)) + 1])
    return out
