"""Why are the undecided cells undecided? Q^? of a finished run decomposed by cause (issue 15, step 1).

A cell is undecided when p̌ < threshold ≤ p̂ from its initial product state (as Q^? counts it). Each
undecided cell is tested for the causes below, at the IMDP row of the strategy's action at that state (a
cell may have several; "first" counts each cell once, at its first cause in this order):

1. ``no_guarantee``: p̌ ≤ the task's precision: no action guarantees anything from the cell.
2. ``leaves_x``: the row's upper-bound mass on ``outside`` plus ``truncated`` is ≥ 1 − threshold: the
   successors may leave X (or the truncated tail may be lost) with more than the task allows.
3. ``straddles``: the row's successors (upper bound > SUCCESSOR_FLOOR) carry different labels: the image of
   the cell straddles a region boundary.
4. ``adversary``: the *same strategy* reaches φ with probability ≥ threshold on the **point chain**, the
   chain whose transition probabilities are fixed to the learned model's prediction at each cell's centre:
   successor cell j of row (c, a) gets Π_d [Φ((u_jd − μ_cd)/s_cd) − Φ((l_jd − μ_cd)/s_cd)],
   s² = σ²(c) + noise variance (the calibrated posterior at the centre; diagonal Gaussian), on the row's
   own successors; the mass left over fails. Nature's freedom inside the intervals (a worst distribution
   at every step) is then what separates p̌ from that value. The point chain is not the system: this is an
   **estimate, not a bound**. Where the strategy has NO_ACTION the state's first action is used.
5. ``wide_image``: the posterior-mean box of the cell under that action is at least as wide as the cell in
   some dimension (max_d (μ̂ − μ̌)_d / (u − l)_d ≥ 1): the abstraction's granularity, the mean box spreads the
   mass over several successors whatever nature does.
6. ``variance``: the posterior variance bound exceeds the process noise in some dimension
   (max_d σ̂²_d / noise_d ≥ 1): the model's own uncertainty widens every interval.
7. ``other``: none of the above.

:func:`explain_run` reads everything from a run directory (its last round); ``dkl2prism explain RUN`` and
``dkl2prism run --explain`` print :func:`render` of it and write ``explain.json``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.special import ndtr

from dkl2prism.errors import RunDirError
from dkl2prism.report import ProgressCallback

CAUSES = ("no_guarantee", "leaves_x", "straddles", "adversary", "wide_image", "variance", "other")
DESCRIPTION = {
    "no_guarantee": "no action guarantees anything (p̌ ≤ precision)",
    "leaves_x": "may leave X / truncated (upper mass ≥ 1 − thr)",
    "straddles": "successors straddle a region boundary",
    "adversary": "nature's freedom (point chain ≥ thr)*",
    "wide_image": "mean box ≥ one cell wide",
    "variance": "posterior variance ≥ process noise",
    "other": "other",
}
SUCCESSOR_FLOOR = 1e-6  # IMDP entries with an upper bound above this count as successors (cause 3)
POINT_SLACK = 1e-9  # relative width of the point chain's intervals (so that the rows admit a distribution)
ENTRY_CHUNK = 1 << 21  # point masses computed at once (entries × dimensions temporaries)


@dataclass(frozen=True)
class Explanation:
    """Per-cell causes of a run's undecided cells (module docstring) and the figures computed from them."""

    run: str
    threshold: float
    precision: float
    volumes: np.ndarray  # (n_cells,) cell volumes
    total_volume: float  # vol(X)
    p_lo: np.ndarray  # (n_cells,) from the initial product state
    p_hi: np.ndarray
    point_value: np.ndarray  # (n_cells,) the strategy's value on the point chain (an estimate)
    undecided: np.ndarray  # (n_cells,) bool
    flags: dict[str, np.ndarray]  # cause → (n_cells,) bool (only meaningful on undecided cells)
    first: np.ndarray  # (n_cells,) index into CAUSES of the first cause, -1 for decided cells
    no_action: np.ndarray  # (n_cells,) bool: NO_ACTION at the initial state (first action used)
    seconds: float

    @property
    def q_maybe(self) -> float:
        return float(self.volumes[self.undecided].sum() / self.total_volume)

    def table(self) -> dict[str, dict[str, float | int]]:
        """Per cause: undecided cells and share of X with that cause (any) and with it as first cause."""
        u, out = self.undecided, {}
        for i, name in enumerate(CAUSES):
            anyc, fm = u & self.flags[name], u & (self.first == i)
            out[name] = {"any_cells": int(anyc.sum()), "any_share": float(self.volumes[anyc].sum() / self.total_volume),
                         "first_cells": int(fm.sum()), "first_share": float(self.volumes[fm].sum() / self.total_volume),
                         # the same test on the decided cells: a cause that most decided cells share explains little
                         "decided_cells": int((~u & self.flags[name]).sum())}
        return out

    def to_json(self) -> dict[str, Any]:
        u = self.undecided
        within = (self.point_value >= self.p_lo - 1e-9) & (self.point_value <= self.p_hi + 1e-9)
        return {
            "run": self.run, "cells": int(u.size), "threshold": self.threshold, "precision": self.precision,
            "undecided_cells": int(u.sum()), "q_maybe": self.q_maybe,
            "median_p_lo_undecided": float(np.median(self.p_lo[u])) if u.any() else None,
            "median_point_value_undecided": float(np.median(self.point_value[u])) if u.any() else None,
            "undecided_with_no_action": int((u & self.no_action).sum()),
            "point_value_within_bounds": float(within.mean()) if within.size else None,
            "causes": self.table(), "order": list(CAUSES),
            "note": "adversary: an estimate (the strategy on the learned model's point chain), not a bound",
            "seconds": self.seconds,
        }


def point_masses(imdp: Any, model: Any, noise_var: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(nnz,) the point chain's mass on every IMDP entry whose successor is a cell (0 on special states):
    for row (c, a), Π_d [Φ((u_jd − μ_d)/s_d) − Φ((l_jd − μ_d)/s_d)] with (μ, σ²) the model's prediction at
    centre c under a and s² = σ² + noise. Chunks of entries, one prediction per (cell, action)."""
    n_cells = imdp.n_cells
    lower, upper = imdp.cell_lower, imdp.cell_upper
    row_state = imdp.row_state
    entry_row = np.repeat(np.arange(imdp.n_rows, dtype=np.int64), np.diff(imdp.row_ptr))
    mass = np.zeros(imdp.col.size)
    n_actions = len(imdp.action_names)
    mu = np.zeros((n_actions, n_cells, lower.shape[1]))
    sd = np.ones_like(mu)
    for a in range(n_actions):  # a loop over actions: each predicts all cells at once
        m, v = model.predict(centres, a)
        mu[a], sd[a] = m, np.sqrt(np.asarray(v) + noise_var)
    for e0 in range(0, mass.size, ENTRY_CHUNK):
        e1 = min(e0 + ENTRY_CHUNK, mass.size)
        r = entry_row[e0:e1]
        c, j = row_state[r], imdp.col[e0:e1]
        a = imdp.row_action[r]
        ok = (c < n_cells) & (j < n_cells) & (a >= 0)
        c, j, a = c[ok], j[ok], a[ok]
        m, s = mu[a, c], sd[a, c]
        p = ndtr((upper[j] - m) / s) - ndtr((lower[j] - m) / s)
        mass[e0:e1][ok] = np.prod(np.clip(p, 0.0, 1.0), axis=1)
    return mass


def point_imdp(imdp: Any, mass: np.ndarray) -> Any:
    """The IMDP with every cell entry fixed to its point mass (relative slack POINT_SLACK, so each row
    admits a distribution) and every special entry (outside, truncated: both failures for p̌) free in
    [0, 1], where the mass left over goes. A row with no special entry is renormalised to sum to one."""
    from dkl2prism.imdp import IMDP

    entry_row = np.repeat(np.arange(imdp.n_rows, dtype=np.int64), np.diff(imdp.row_ptr))
    special = imdp.col >= imdp.n_cells
    has_special = np.bincount(entry_row[special], minlength=imdp.n_rows) > 0
    total = np.bincount(entry_row, weights=mass, minlength=imdp.n_rows)
    positive = np.where(total > 0, total, 1.0)
    # rows without a special entry are renormalised; a row of masses summing above one (rounding) scaled down
    scale = np.where((~has_special & (total > 0)) | (total > 1.0), 1.0 / positive, 1.0)
    m = mass * scale[entry_row]
    lo = np.where(special, 0.0, m * (1.0 - POINT_SLACK))
    hi = np.where(special, 1.0, np.minimum(1.0, m * (1.0 + POINT_SLACK)))
    sink_rows = imdp.row_action < 0  # absorbing self-loops keep [1, 1]
    lo = np.where(sink_rows[entry_row], imdp.lo, lo)
    hi = np.where(sink_rows[entry_row], imdp.hi, hi)
    # a row of cells only whose masses all vanished (far outside the model's reach): let it fail freely
    dead = ~has_special & (total <= 0) & ~sink_rows
    hi = np.where(dead[entry_row], 1.0, hi)
    return IMDP(imdp.n_states, imdp.action_names, imdp.row_group, imdp.row_action, imdp.row_ptr, imdp.col, lo, hi,
                imdp.propositions, imdp.labels, imdp.n_cells, dict(imdp.special_states), imdp.cell_lower,
                imdp.cell_upper, check=True)


def strategy_rows(product: Any, tables: Any) -> tuple[np.ndarray, np.ndarray]:
    """Per product state, the row of the strategy's action (the state's first row for the sinks and where
    the strategy has NO_ACTION) and whether it was NO_ACTION."""
    s = np.arange(product.n_states)
    first = product.row_group[:-1]
    rows = first.copy()
    pair = product.pair_cell >= 0
    act = np.full(product.n_states, -1)
    act[pair] = tables.strategy[product.pair_cell[pair], product.pair_dfa[pair]]
    n_rows = np.diff(product.row_group)
    width = int(n_rows.max())
    # the position of action act[s] among state s's rows (rows are grouped by state; a state has each action once)
    pos = np.full(product.n_states, -1)
    for k in range(width):  # a loop over the row position within a state (≤ the number of actions)
        has = n_rows > k
        r = first[has] + k
        hit = product.row_action[r] == act[s[has]]
        pos[s[has][hit]] = k
    chosen = pos >= 0
    rows[chosen] = first[chosen] + pos[chosen]
    return rows, pair & ~chosen


def explain(imdp: Any, tables: Any, task: Any, model: Any, bounds: Any, dfa: Any, run: str = "",
            progress: ProgressCallback | None = None) -> Explanation:
    """The decomposition (module docstring) of the last round: its IMDP, strategy tables, task, learned model,
    posterior bounds (PosteriorBounds, (n_actions, n_cells, n)) and DFA."""
    from dkl2prism.spec import build_product
    from dkl2prism.synthesis.bellman import Rows
    from dkl2prism.synthesis.certified import evaluate, induced_rows

    t0 = time.perf_counter()
    P = tables.partition
    n_cells = P.n_cells
    if imdp.n_cells != n_cells or bounds.n_cells != n_cells:
        raise RunDirError(f"{run}: the IMDP ({imdp.n_cells} cells), the bounds ({bounds.n_cells}) and the strategy "
                          f"({n_cells}) are not of one round")
    thr, prec = task.synthesis.threshold, task.synthesis.precision
    cells = np.arange(n_cells)
    s0 = tables.initial_dfa_state(cells)
    p_lo, p_hi = tables.cell_bounds()
    undecided = ~(p_lo >= thr) & ~(p_hi < thr)
    act = tables.strategy[cells, s0]
    no_action = act < 0
    act = np.where(no_action, 0, act)

    # the IMDP row of the strategy's action at each cell's initial product state
    row_state, row_action = imdp.row_state, imdp.row_action
    row_of = np.full((n_cells, len(imdp.action_names)), -1)
    in_cells = np.flatnonzero(row_state < n_cells)
    row_of[row_state[in_cells], row_action[in_cells]] = in_cells
    rows = row_of[cells, act]
    if np.any(rows < 0):
        raise RunDirError(f"{run}: some cells have no IMDP row for the strategy's action")
    entry_row = np.repeat(np.arange(imdp.n_rows, dtype=np.int64), np.diff(imdp.row_ptr))
    sel = np.zeros(imdp.n_rows, dtype=bool)
    sel[rows] = True
    e = np.flatnonzero(sel[entry_row])
    e_row, e_col, e_hi = entry_row[e], imdp.col[e], imdp.hi[e]
    special = e_col >= n_cells
    leave_hi = np.bincount(e_row[special], weights=e_hi[special], minlength=imdp.n_rows)[rows]
    succ = (e_hi > SUCCESSOR_FLOOR) & ~special
    lab = P.label[e_col[succ]]
    lab_min = np.full(imdp.n_rows, np.iinfo(np.int64).max)
    lab_max = np.full(imdp.n_rows, np.iinfo(np.int64).min)
    np.minimum.at(lab_min, e_row[succ], lab)
    np.maximum.at(lab_max, e_row[succ], lab)
    straddles = lab_max[rows] > lab_min[rows]
    if progress is not None:
        progress("the strategy's rows", 1, 3)

    noise = np.asarray(task.system.noise_var, dtype=np.float64)
    mass = point_masses(imdp, model, noise, P.centers)
    product = build_product(point_imdp(imdp, mass), dfa)
    if progress is not None:
        progress("the point chain × DFA", 2, 3)
    chosen, _ = strategy_rows(product, tables)
    chain = induced_rows(Rows.of(product, check=False), chosen)
    ev, _ = evaluate(chain, product.n_states, np.array([product.accept]))
    point_value = np.clip(ev.values[product.initial_state_of_cell], 0.0, 1.0)
    if progress is not None:
        progress("the strategy's value on the point chain", 3, 3)

    width = P.upper - P.lower
    mean_w = bounds.mean_hi[act, cells] - bounds.mean_lo[act, cells]
    flags = {
        "no_guarantee": p_lo <= prec,
        "leaves_x": leave_hi >= 1.0 - thr,
        "straddles": straddles,
        "adversary": point_value >= thr,
        "wide_image": np.max(mean_w / width, axis=1) >= 1.0,
        "variance": np.max(bounds.var_hi[act, cells] / noise, axis=1) >= 1.0,
    }
    first = np.full(n_cells, len(CAUSES) - 1)
    for i, name in reversed(list(enumerate(CAUSES[:-1]))):
        first[flags[name]] = i
    flags["other"] = first == len(CAUSES) - 1
    first[~undecided] = -1
    return Explanation(run, thr, prec, P.volumes, float(task.system.state_space.volume), p_lo, p_hi, point_value,
                       undecided, flags, first, no_action, time.perf_counter() - t0)


def _last_stage_key(manifest: dict[str, Any], name: str, run: Path) -> str:
    keys = [s["key"] for s in manifest.get("stages", []) if s.get("name") == name]
    if not keys:
        raise RunDirError(f"{run}: the manifest lists no '{name}' stage (a run written before its stage existed? "
                          "run it again with this version)")
    return str(keys[-1])


def explain_run(run_dir: str | Path, progress: ProgressCallback | None = None, run: Any = None) -> Explanation:
    """The decomposition of a finished run's last round, from its directory (nothing is written); ``run``: the
    directory's :class:`~dkl2prism.runner.Run` where the caller has read it already."""
    import json

    from dkl2prism.bounds.artifact import PosteriorBounds
    from dkl2prism.imdp import IMDP
    from dkl2prism.io.rundir import RunDir
    from dkl2prism.learning import load_model
    from dkl2prism.runner import load_run
    from dkl2prism.synthesis.stage import make_dfa

    d = Path(run_dir)
    run = load_run(d) if run is None else run
    rd = RunDir.open(d)
    manifest = json.loads((d / "manifest.json").read_text())
    arrays, meta = rd.load_stage("transitions", _last_stage_key(manifest, "transitions", d))
    imdp = IMDP.from_arrays(arrays, meta)
    arrays, _ = rd.load_stage("posterior_bounds", _last_stage_key(manifest, "posterior_bounds", d))
    bounds = PosteriorBounds.from_arrays(arrays)
    task = run.task
    return explain(imdp, run.tables, task, load_model(d / "model"), bounds, make_dfa(task), str(d), progress)


def render(x: Explanation) -> str:
    """The decomposition as a terminal table (shares of X in %)."""
    r = x.to_json()
    lines = [f"Why {r['undecided_cells']:,} of {r['cells']:,} cells are undecided (Q^? = {100 * r['q_maybe']:.2f} % "
             f"of X), last round of {x.run}"]
    if r["undecided_cells"]:
        lines.append(f"  median over them: p̌ {r['median_p_lo_undecided']:.3g}, the strategy on the point chain "
                     f"{r['median_point_value_undecided']:.3g}")
    n_decided = r["cells"] - r["undecided_cells"]
    lines.append(f"  {'cause':<50}{'any: % X':>10}{'cells':>8}{'first: % X':>12}{'cells':>8}"
                 f"{'decided cells with it':>23}")
    for name, c in r["causes"].items():
        lines.append(f"  {DESCRIPTION[name]:<50}{100 * c['any_share']:>10.2f}{c['any_cells']:>8,}"
                     f"{100 * c['first_share']:>12.2f}{c['first_cells']:>8,}"
                     f"{c['decided_cells']:>13,} of {n_decided:,}")
    lines.append("  * an estimate, not a bound: the same strategy with the intervals fixed to the learned model's "
                 "prediction at the cells' centres")
    if r["undecided_with_no_action"]:
        lines.append(f"    ({r['undecided_with_no_action']} undecided cells have NO_ACTION there: their first action "
                     "was used)")
    return "\n".join(lines)
