"""The abstraction's transition budget: a clear error instead of exhausting memory (and nothing else changes)."""

from __future__ import annotations

import numpy as np
import pytest

from dkl2prism.abstraction import build_abstraction, builder
from dkl2prism.bounds import PosteriorBounds
from dkl2prism.errors import ImdpError
from dkl2prism.partition import grid_partition
from dkl2prism.systems import Box


def grid_and_boxes(width: float):
    X = Box(np.array([0.0, 0.0]), np.array([2.0, 2.0]))
    part = grid_partition(X, np.array([0.125, 0.125]), {"a": (Box(np.array([1.5, 1.5]), np.array([2.0, 2.0])),)})
    c = part.centers
    mean_lo = np.stack([c - width / 2, c[:, ::-1] - width / 2])
    mean_hi = mean_lo + width
    var_lo = np.full(mean_lo.shape, 1e-4)
    return part, PosteriorBounds(mean_lo, mean_hi, var_lo, 2 * var_lo)


def test_wide_mean_boxes_stop_with_a_clear_error(monkeypatch):
    part, boxes = grid_and_boxes(1.0)
    noise = np.array([1e-3, 1e-3])
    full = build_abstraction(part, boxes, noise, ["u0", "u1"]).imdp
    monkeypatch.setattr(builder, "MAX_TRANSITIONS", full.n_transitions // 4)
    monkeypatch.setattr(builder, "CHUNK_PAIRS", 1 << 12)  # several chunks, so the check fires midway
    with pytest.raises(ImdpError, match=r"more than .* transitions .* per row.*grid cells per dimension"):
        build_abstraction(part, boxes, noise, ["u0", "u1"])


def test_the_budget_and_chunked_joins_leave_the_rows_unchanged(monkeypatch):
    part, boxes = grid_and_boxes(0.2)
    noise = np.array([1e-3, 1e-3])
    one = build_abstraction(part, boxes, noise, ["u0", "u1"]).imdp
    monkeypatch.setattr(builder, "CHUNK_PAIRS", 1 << 10)
    monkeypatch.setattr(builder, "MAX_TRANSITIONS", one.n_transitions)  # exactly at the budget: allowed
    many = build_abstraction(part, boxes, noise, ["u0", "u1"]).imdp
    for name in ("row_group", "row_ptr", "col", "lo", "hi"):
        np.testing.assert_array_equal(getattr(one, name), getattr(many, name), err_msg=name)
