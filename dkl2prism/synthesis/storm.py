"""Robust strategy synthesis and the bounds p̌, p̂, p* on the product IMDP × DFA, in memory.

The strategy is Storm's: Pmax=? [F "accept"] with ROBUST resolution (controller maximises, the intervals
minimise) and a memoryless deterministic scheduler, computed at ``storm_precision`` (coarse pays: Storm's
value iteration creeps up through the cycles the adversary keeps mass in, ≈ 10⁴ sweeps on the demo at
1e-6). :mod:`dkl2prism.synthesis.certified` then improves that strategy until no action improves any state
by more than its switch tolerance, and certifies, per product state:
- p̌: a lower bound of min over the intervals of P(F accept) under the strategy ("truncated" is not
  "accept", so it counts as a failure);
- p̂: 1 − a lower bound of min over the intervals of P(F fail), fail = {reject, outside}; since
  P(F accept) ≤ 1 − P(F fail) for every resolution, p̂ ≥ max over the intervals of P(F accept ∪ truncated);
- p*: an upper bound of the robust optimum max over strategies of min over the intervals of P(F accept),
  so p* − p̌ bounds how far the strategy is from the best that any strategy can guarantee.
Every one of them is checked in floating point (certified.py); none is the output of an iteration that
stopped early. ``engine="storm"`` keeps Storm's strategy at ``precision`` unchanged (its bounds are still
certified). If the certified engine cannot run (memory), Storm's early-stopped value iteration gives the
bounds instead, marked ``certified = False`` and reported.

Zero lower bounds: Storm refuses unbounded reachability on interval models with a [0, u] entry ("requires
graph-preservation"). :func:`lump_zero_lower_bounds` replaces, in each row, the [0, u] entries by one entry
to the "truncated" sink with [δ, min(1, Σ u)], δ = min(ε, 1 − Σ kept lower) (docs: soundness). Every
distribution of the old row maps to one of the new row with the same mass on the kept successors, except
that mass moved to "truncated" (and, when the old lump carried less than δ, up to δ taken from the kept
successors' slack). As "truncated" is a failure for p̌ and a success for p̂, this can only lower p̌ and raise
p̂: both stay sound. p* is checked on the product as given (its certificate needs no positive lower bound).

A smaller model for Storm: with ``storm_prune`` τ > 0 Storm gets the product with every entry of upper
bound < τ lumped into "truncated" (:func:`dkl2prism.synthesis.prune.prune_small_entries`: same states, rows
and actions, each row's box containing the image of the full row's). Its strategy is one of the full
product, and only the strategy (and a starting guess for the evaluation) is taken from Storm: the
improvement, p̌, p̂ and p* are computed and certified on the full product.
"""

from __future__ import annotations

import io
import json
import tarfile
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dkl2prism.config import NO_GUARANTEE_ACTIONS
from dkl2prism.errors import ConfigError, ImdpError, ToolError
from dkl2prism.imdp.model import IMDP, SINK_ACTION
from dkl2prism.imdp.rounding import EPS, room_below_one, segment_sums_outward
from dkl2prism.spec.dfa import ltlf_to_dfa
from dkl2prism.spec.product import Product, build_product
from dkl2prism.synthesis.bellman import one_minus_up
from dkl2prism.synthesis.worker import interruptible

DEFAULT_PRECISION = 1e-6
# Storm's precision for the strategy the engine starts from: on the demo product 0.21 s at 1e-3 against
# 34.5 s at 1e-6, and the improved strategy is the same either way (BENCHMARKS.md)
DEFAULT_STORM_PRECISION = 1e-3
ENGINES = ("certified", "storm")
BUILD_CHUNK_ENTRIES = 1 << 20  # entries handed to Storm's matrix builder per call (bounds the Python temporaries)
UMB_FROM_TRANSITIONS = 1_000_000  # builder "auto": Storm's binary importer from this size (≈ 10× faster)
# δ of the edge that replaces the [0, u] entries of a foreign file (not the abstraction's LUMP_EPSILON): the
# mass the adversary must then send to "truncated" each step
ZERO_LOWER_LUMP_DELTA = 1e-12

Progress = Callable[[str], None]


@dataclass(frozen=True)
class SynthesisTimings:
    build_s: float  # product → Storm model
    storm_s: float  # Storm's robust Pmax with scheduler
    improve_s: float  # strategy improvement (nature's policy iteration per strategy)
    certify_s: float  # the certificates of p̌ and p̂
    optimum_s: float  # the certificate of p*
    total_s: float


@dataclass(frozen=True)
class SynthesisResult:
    """Per product state: the strategy's action (−1 at the sinks), the bounds [p̌, p̂] on the probability of
    satisfying φ under it and p* ≥ the robust optimum; per cell: the same read at the cell's initial
    product state."""

    strategy: np.ndarray  # (n_states,) int64
    p_lo: np.ndarray  # (n_states,) float64
    p_hi: np.ndarray  # (n_states,) float64
    p_star: np.ndarray  # (n_states,) float64, NaN where not certified
    cell_action: np.ndarray  # (n_cells,) int64
    cell_p_lo: np.ndarray  # (n_cells,)
    cell_p_hi: np.ndarray  # (n_cells,)
    cell_p_star: np.ndarray  # (n_cells,)
    pair_cell: np.ndarray  # (n_states,) as in the product
    pair_dfa: np.ndarray  # (n_states,)
    n_cells: int
    n_dfa_states: int
    action_names: tuple[str, ...]
    precision: float
    n_lumped_rows: int  # rows whose zero lower bounds were lumped into "truncated"
    timings: SynthesisTimings
    method: str = "certified"
    certified: bool = True
    storm_precision: float = DEFAULT_STORM_PRECISION
    strategy_iterations: int = 0
    certificate: dict[str, Any] | None = None  # what the checks did (states moved, shifts)
    storm_model: dict[str, Any] | None = None  # what Storm was handed: states, choices, transitions, pruned_below

    def record(self) -> dict[str, Any]:
        """The ``synthesis`` record of summary.json: method, whether every bound is certified, the
        optimality gap p* − p̌ over the cells' initial product states (max, mean), strategy iterations and
        Storm's precision; then what the certificates did."""
        gap = self.cell_p_star - self.cell_p_lo
        finite = gap[np.isfinite(gap)]
        out: dict[str, Any] = {
            "method": self.method,
            "certified": bool(self.certified),
            "optimality_gap_max": float(finite.max()) if finite.size and self.certified else None,
            "optimality_gap_mean": float(finite.mean()) if finite.size and self.certified else None,
            "strategy_iterations": int(self.strategy_iterations),
            "storm_precision": float(self.storm_precision),
            "precision": float(self.precision),
        }
        if self.certificate:
            out["certificate"] = dict(self.certificate)
        if self.storm_model:
            out["storm_model"] = dict(self.storm_model)
        return out

    def table(self, values: np.ndarray, fill: float | int) -> np.ndarray:
        """(n_cells, n_dfa_states) table of a per-product-state array; ``fill`` where no pair was built."""
        out = np.full((self.n_cells, self.n_dfa_states), fill, dtype=np.asarray(values).dtype)
        pairs = self.pair_cell >= 0
        cells = self.pair_cell[pairs]
        in_cells = cells < self.n_cells  # pairs of non-cell IMDP states (if any) have no row in the table
        out[cells[in_cells], self.pair_dfa[pairs][in_cells]] = np.asarray(values)[pairs][in_cells]
        return out

    def strategy_table(self) -> np.ndarray:
        """(n_cells, n_dfa_states) action index for the controller, −1 where the pair is unreachable."""
        return self.table(self.strategy, -1)

    def dense_tables(
        self, product: Product | None = None, n_cells: int | None = None, n_dfa_states: int | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(strategy, p_lo, p_hi) as (n_cells, n_dfa_states) tables: −1 / NaN / NaN where no pair was built
        (including accepting and rejecting DFA states, which the controller reads off the DFA). The
        arguments, when given, are checked against the result's own sizes."""
        if product is not None and not np.array_equal(product.pair_cell, self.pair_cell):
            raise ImdpError("dense_tables: this result was computed on another product")
        if (n_cells is not None and n_cells != self.n_cells) or (
            n_dfa_states is not None and n_dfa_states != self.n_dfa_states
        ):
            raise ImdpError(
                f"dense_tables: the result has {self.n_cells} cells × {self.n_dfa_states} DFA states, "
                f"not {n_cells} × {n_dfa_states}"
            )
        return self.strategy_table(), self.table(self.p_lo, np.nan), self.table(self.p_hi, np.nan)


# -- transformations ------------------------------------------------------------------------------------


def lump_zero_lower_bounds(product: Product, epsilon: float = ZERO_LOWER_LUMP_DELTA) -> tuple[Product, int]:
    """Make the product graph-preserving (no zero lower bound) soundly for p̌ and p̂; see the module
    docstring. Returns the new product and the number of rows changed. Entries [0, 0] are simply dropped."""
    lo, hi, col = product.lo, product.hi, product.col
    entry_row = np.repeat(np.arange(product.n_rows, dtype=np.int64), np.diff(product.row_ptr))
    zero = lo <= 0.0
    if not zero.any():
        return product, 0
    keep = ~zero
    kept_lo = np.bincount(entry_row[keep], weights=lo[keep], minlength=product.n_rows)
    kept_count = np.bincount(entry_row[keep], minlength=product.n_rows)
    zero_count = np.bincount(entry_row[zero], minlength=product.n_rows)
    # Σ u of the zero entries rounded up (k terms: k·EPS relative, see dkl2prism.imdp.rounding)
    zero_hi = np.bincount(entry_row[zero], weights=hi[zero], minlength=product.n_rows)
    zero_hi = np.where(zero_count > 1, np.nextafter(zero_hi * (1.0 + zero_count * EPS), np.inf), zero_hi)
    has_zero = zero_count > 0
    # δ ≤ 1 − Σ kept lower (exact sum, bounded from below) keeps Σ lower ≤ 1; δ ≤ Σ u keeps the lump's
    # interval non-empty
    delta = np.minimum(np.minimum(epsilon, room_below_one(kept_lo, kept_count)), zero_hi)
    # a lump is needed where zero entries could carry mass and the kept lower bounds leave room for δ > 0;
    # where Σ kept lower ≥ 1 every distribution puts no mass on the zero entries, so dropping them is exact
    # (up to the float rounding of that sum, ~1e-16)
    lump = has_zero & (zero_hi > 0) & (delta > 0)
    lump_rows = np.flatnonzero(lump)
    new_row = np.concatenate([entry_row[keep], lump_rows])
    new_col = np.concatenate([col[keep], np.full(lump_rows.size, product.truncated, dtype=np.int64)])
    new_lo = np.concatenate([lo[keep], delta[lump_rows]])
    new_hi = np.concatenate([hi[keep], np.minimum(1.0, zero_hi[lump_rows])])
    key = new_row * product.n_states + new_col
    order = np.argsort(key, kind="stable")
    key = key[order]
    first = np.ones(key.size, dtype=bool)
    first[1:] = key[1:] != key[:-1]
    starts = np.flatnonzero(first)
    merged_row = new_row[order][starts]
    if np.bincount(merged_row, minlength=product.n_rows).min(initial=1) < 1:
        raise ImdpError("a row has only [0, 0] entries; it admits no distribution")
    row_ptr = np.zeros(product.n_rows + 1, dtype=np.int64)
    row_ptr[1:] = np.cumsum(np.bincount(merged_row, minlength=product.n_rows))
    merged_lo, merged_hi = segment_sums_outward(new_lo[order], new_hi[order], starts)
    out = replace(
        product,
        row_ptr=row_ptr,
        col=new_col[order][starts],
        lo=np.minimum(1.0, merged_lo),
        hi=np.minimum(1.0, merged_hi),
    )
    return out, int(has_zero.sum())


# -- Storm ----------------------------------------------------------------------------------------------


def _stormpy() -> Any:
    try:
        import stormpy
        import stormpy.developer.storage  # noqa: F401
    except ImportError as exc:  # pragma: no cover - stormpy is a dependency
        raise ToolError(f"stormpy is not installed ({exc}): pip install stormpy") from None
    return stormpy


Builder = Literal["auto", "memory", "umb"]


def build_storm_model(
    row_group: np.ndarray,
    row_ptr: np.ndarray,
    col: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    labels: dict[str, np.ndarray],
    builder: Builder = "memory",
) -> Any:
    """A Storm interval MDP (``SparseMdp[Interval]``) from CSR arrays.

    ``"memory"``: Storm's ``SparseMatrixBuilder`` fed by ``add_next_values`` in chunks of whole row groups
    (at most BUILD_CHUNK_ENTRIES entries each); it needs one pycarl ``Interval`` object per entry, created
    in Python (≈1–2 µs and ≈300 bytes each, the dominant cost; stormpy 2.0 has no array constructor), so
    the chunks keep those temporaries to a few hundred MB whatever the model's size. ``"umb"``: the same
    arrays written as raw binary into a UMB archive (Storm's binary model format: CSR arrays of uint64,
    (lo, hi) float64 pairs, bit-packed labels) in a private temporary directory and read by Storm's C++
    importer; no per-entry Python work (≈10× faster on large models).
    ``"auto"``: "umb" from UMB_FROM_TRANSITIONS entries, "memory" below. The label "init" gives the initial
    states.
    """
    if builder == "auto":
        builder = "umb" if int(col.shape[0]) >= UMB_FROM_TRANSITIONS else "memory"
    if builder == "umb":
        return _build_via_umb(row_group, row_ptr, col, lo, hi, labels)
    if builder != "memory":
        raise ConfigError(f"The Storm model builder must be 'auto', 'memory' or 'umb'. Got {builder!r} instead.")
    stormpy = _stormpy()
    st = stormpy.developer.storage
    interval = stormpy.Interval
    n_states = int(row_group.shape[0] - 1)
    n_rows = int(row_ptr.shape[0] - 1)
    matrix_builder = st.SparseMatrixBuilder[interval](
        rows=n_rows,
        columns=n_states,
        entries=int(col.shape[0]),
        force_dimensions=False,
        has_custom_row_grouping=True,
        row_groups=n_states,
    )
    # Fed in chunks of whole row groups: one pycarl Interval costs ≈ 300 bytes of Python heap and one listed
    # int ≈ 40, so feeding all 20 M entries of a refined product at once held ≈ 8 GB of temporaries; per
    # chunk they are ≈ BUILD_CHUNK_ENTRIES × 400 bytes and freed before the next one.
    for s0, s1 in _state_chunks(row_group, row_ptr, BUILD_CHUNK_ENTRIES):
        r0, r1 = int(row_group[s0]), int(row_group[s1])
        e0, e1 = int(row_ptr[r0]), int(row_ptr[r1])
        entry_row = np.repeat(np.arange(r0, r1, dtype=np.int64), np.diff(row_ptr[r0 : r1 + 1]))
        values = list(map(interval, lo[e0:e1].tolist(), hi[e0:e1].tolist()))  # the dominant cost
        matrix_builder.add_next_values(entry_row.tolist(), col[e0:e1].tolist(), values, row_group[s0:s1].tolist())
        del values, entry_row
    matrix = matrix_builder.build(n_rows, n_states, n_states)
    del matrix_builder
    labeling = st.StateLabeling(n_states)
    for name, states in labels.items():
        labeling.add_label(name)
        labeling.set_states(name, st.BitVector(n_states, np.asarray(states, dtype=np.int64).tolist()))
    components = st.SparseModelComponents[interval](transition_matrix=matrix, state_labeling=labeling)
    del matrix  # the components hold their own copy, and the model another: free each as soon as it is copied
    model = st.SparseMdp[interval](components)
    del components
    return model


def _state_chunks(row_group: np.ndarray, row_ptr: np.ndarray, max_entries: int) -> list[tuple[int, int]]:
    """Consecutive state ranges [s0, s1) covering all states, each with at most ``max_entries`` entries
    (or a single state, if that one state has more)."""
    n_states = int(row_group.shape[0] - 1)
    if n_states == 0:
        return []
    entries_before = np.asarray(row_ptr, dtype=np.int64)[np.asarray(row_group, dtype=np.int64)]  # (S+1,)
    bounds = [0]
    while bounds[-1] < n_states:
        s0 = bounds[-1]
        # the last state boundary within max_entries of s0's first entry, at least one state further
        s1 = int(np.searchsorted(entries_before, entries_before[s0] + max_entries, side="right")) - 1
        bounds.append(min(n_states, max(s1, s0 + 1)))
    return list(zip(bounds[:-1], bounds[1:]))


def _bit_vector(n: int, states: np.ndarray) -> bytes:
    """UMB bit vector: bit i of the little-endian uint64 word i // 64 is state i."""
    bits = np.zeros(-(-n // 64) * 64, dtype=bool)
    bits[np.asarray(states, dtype=np.int64)] = True
    return np.packbits(bits, bitorder="little").tobytes()


def _build_via_umb(
    row_group: np.ndarray,
    row_ptr: np.ndarray,
    col: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    labels: dict[str, np.ndarray],
) -> Any:
    stormpy = _stormpy()
    st = stormpy.developer.storage
    n_states, n_rows, n_entries = int(row_group.shape[0] - 1), int(row_ptr.shape[0] - 1), int(col.shape[0])
    initial = np.asarray(labels.get("init", np.array([0])), dtype=np.int64)
    aps = {name: states for name, states in labels.items() if name != "init"}  # Storm adds "init" itself
    index = {
        "format-version": 1,
        "format-revision": 0,
        "file-data": {"tool": "dkl2prism"},
        "transition-system": {
            "time": "discrete",
            "#players": 1,
            "#states": n_states,
            "#initial-states": int(np.unique(initial).size),
            "#choices": n_rows,
            "#choice-actions": 0,
            "#branches": n_entries,
            "#branch-actions": 0,
            "#observations": 0,
            "branch-probability-type": {"type": "double-interval", "size": 128},
        },
        "annotations": {
            "aps": {
                name: {"alias": name, "applies-to": ["states"], "type": {"type": "bool", "size": 1}}
                for name in aps
            }
        },
    }
    files = {
        "index.json": json.dumps(index).encode(),
        "state-to-choices.bin": np.ascontiguousarray(row_group, dtype="<u8").tobytes(),
        "state-is-initial.bin": _bit_vector(n_states, initial),
        "choice-to-branches.bin": np.ascontiguousarray(row_ptr, dtype="<u8").tobytes(),
        "branch-to-target.bin": np.ascontiguousarray(col, dtype="<u8").tobytes(),
        "branch-to-probability.bin": np.ascontiguousarray(np.stack([lo, hi], axis=1), dtype="<f8").tobytes(),
    }
    for name, states in aps.items():
        files[f"annotations/aps/{name}/states/values.bin"] = _bit_vector(n_states, states)
    with tempfile.TemporaryDirectory(prefix="dkl2prism-umb-") as tmp:
        path = str(Path(tmp) / "model.umb")
        with tarfile.open(path, "w") as archive:
            for name, data in files.items():
                info = tarfile.TarInfo(name)
                info.size = len(data)
                archive.addfile(info, io.BytesIO(data))
        try:
            options = st.UmbImportOptions()
            options.build_state_valuations = False  # none are written; asking for them makes Storm warn
            options.build_choice_labeling = False
            model = st.sparse_model_from_umb(st.import_umb(path, options), options)
        except RuntimeError as exc:
            raise ToolError(f"Storm could not read the UMB model: {exc}; use builder='memory'") from None
    if not model.supports_uncertainty or model.nr_states != n_states or model.nr_transitions != n_entries:
        raise ToolError("Storm read the UMB model back with another size or value type; use builder='memory'")
    return model


def storm_environment(precision: float) -> Any:
    """The Storm environment of every query here: robust value iteration to ``precision``, absolute stopping."""
    stormpy = _stormpy()
    env = stormpy.Environment()
    min_max = env.solver().min_max()
    # robust value iteration is the only method for interval models; naming it avoids Storm's fallback warning
    min_max.method = stormpy.developer.MinMaxMethod.VALUE_ITERATION
    min_max.precision = stormpy.Rational(float(precision))
    # An absolute stopping test. The relative one never stops in time on states whose value is a tiny
    # positive number creeping up (every lower bound is > 0, down to 2.2e-308): each iteration adds a
    # near-constant δ, so the relative change falls like 1/k and a 66-state model took 10⁶ iterations
    # (31.7 s against 0.004 s, values equal to 7e-41). Stopping early only under-approximates, which
    # keeps p̌ and 1 − P(F fail) sound (module docstring).
    min_max.relative_termination_criterion = False
    return env


def _check(model: Any, prop: str, mode: str, env: Any, scheduler: bool = False) -> Any:
    stormpy = _stormpy()
    formula = stormpy.parse_properties(prop)[0]
    try:  # in a worker thread, so that Ctrl-C ends a long value iteration at once (worker.py)
        return interruptible(
            stormpy.model_checking,
            model,
            formula,
            environment=env,
            uncertainty_resolution_mode=getattr(stormpy.UncertaintyResolutionMode, mode),
            extract_scheduler=scheduler,
        )
    except RuntimeError as exc:
        hint = ""
        if "graph-preservation" in str(exc):
            hint = " (the model has [0, u] intervals; make it graph-preserving with lump_zero_lower_bounds)"
        raise ToolError(f"Storm failed on {prop} ({mode}): {exc}{hint}") from None


def check_reachability(
    model: Any, label: str, mode: str, precision: float = DEFAULT_PRECISION, maximise: bool = True
) -> tuple[np.ndarray, Any]:
    """Storm's value of P{max|min}=? [F label] under an uncertainty resolution mode ("ROBUST", "MINIMIZE", ...)
    for every state, and the scheduler (for an MDP). Low-level: :func:`synthesize` is the pipeline's entry."""
    if mode not in ("ROBUST", "COOPERATIVE", "MINIMIZE", "MAXIMIZE"):
        raise ConfigError(f"The uncertainty resolution mode must be ROBUST, COOPERATIVE, MINIMIZE or MAXIMIZE. "
                          f"Got {mode!r} instead.")
    _check_precision(precision)
    prop = f'P{"max" if maximise else "min"}=? [F "{label}"]'
    result = _check(model, prop, mode, storm_environment(precision), scheduler=True)
    return np.asarray(result.get_value_vector(), dtype=np.float64), result.get_scheduler()


def _scheduler_rows(scheduler: Any, row_group: np.ndarray) -> np.ndarray:
    """Global row chosen by a memoryless deterministic scheduler in each state (vectorised through Storm's
    action support: the set of rows the scheduler uses, exactly one per state)."""
    support = scheduler.compute_action_support(row_group.tolist())
    rows = np.fromiter(iter(support), dtype=np.int64)  # iterating a BitVector yields its set indices
    if rows.size != row_group.shape[0] - 1 or not np.all(np.searchsorted(row_group, rows, side="right") - 1
                                                          == np.arange(rows.size)):
        raise ToolError("Storm's scheduler is not memoryless deterministic with one choice per state")
    return rows


def _induced(product: Product, rows: np.ndarray, labels: dict[str, np.ndarray], builder: Builder) -> Any:
    """The interval DTMC (an interval MDP with one row per state) of a fixed strategy: row ``rows[s]``."""
    counts = product.row_ptr[rows + 1] - product.row_ptr[rows]
    starts = product.row_ptr[rows]
    offsets = np.cumsum(counts) - counts
    entries = np.repeat(starts - offsets, counts) + np.arange(int(counts.sum()), dtype=np.int64)
    row_ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return build_storm_model(
        np.arange(product.n_states + 1, dtype=np.int64),
        row_ptr,
        product.col[entries],
        product.lo[entries],
        product.hi[entries],
        labels,
        builder,
    )


def product_labels(product: Product) -> dict[str, np.ndarray]:
    """The labels :func:`build_storm_model` gets for a product: its accepting sink, its failing states and
    the initial product state of every cell."""
    return {
        "accept": np.array([product.accept]),
        "fail": np.sort(product.fail_states),
        "init": np.unique(product.initial_state_of_cell),
    }


def lowest_rows_where_hopeless(product: Product, rows: np.ndarray, hopeless: np.ndarray) -> np.ndarray:
    """``rows`` (one per product state), with the row of the lowest action index at the states ``hopeless``.

    Meant for the states where no action guarantees more than ε (robust optimum ≤ ε): there every action
    is optimal, and the choice only moves p̂. It cannot lower p̌ anywhere by more than ε. Let σ be the old
    strategy, σ' the new one, H the changed states (p̌_σ(h) ≤ ε on H). For a resolution ν of the intervals
    under σ', let ν' follow ν until H is first entered and resolve worst-case for σ from there. Both
    strategies agree before H, so
        p̌_σ(s) ≤ P_{σ,ν'}(F acc) = P_ν(F acc before H) + Σ_h P_ν(H first entered at h) p̌_σ(h)
               ≤ P_{σ',ν}(F acc) + ε,
    and minimising over ν gives p̌_σ ≤ p̌_σ' + ε. (The new strategy's p̌ and p̂ are then computed as always.)
    """
    hopeless = np.asarray(hopeless, dtype=bool)
    if hopeless.shape != (product.n_states,) or np.shape(rows) != (product.n_states,):
        raise ImdpError(f"lowest_rows_where_hopeless needs one row and one flag per product state "
                        f"({product.n_states}), got {np.shape(rows)} and {hopeless.shape}")
    action = product.row_action
    row_state = product.row_state
    lowest_action = np.minimum.reduceat(action, product.row_group[:-1])
    hit = np.flatnonzero(action == lowest_action[row_state])
    lowest = np.empty(product.n_states, dtype=np.int64)
    lowest[row_state[hit]] = hit  # rows of one state have distinct actions: one hit per state
    return np.where(hopeless, lowest, np.asarray(rows, dtype=np.int64))


def strategy_rows(product: Product, strategy: np.ndarray) -> np.ndarray:
    """Row of each state for a per-state action (−1: the state's first row, e.g. a sink's self-loop);
    ImdpError naming the first state that has no row for its action."""
    strategy = np.asarray(strategy, dtype=np.int64)
    if strategy.shape != (product.n_states,):
        raise ImdpError(f"a strategy needs one action per product state ({product.n_states}), got {strategy.shape}")
    row_state = product.row_state
    match = product.row_action == strategy[row_state]
    first = product.row_group[:-1]
    rows = first.copy()
    hit = np.flatnonzero(match)
    # the last matching row wins; rows of one state have distinct actions in a valid IMDP
    rows[row_state[hit]] = hit
    found = np.zeros(product.n_states, dtype=bool)
    found[row_state[hit]] = True
    bad = ~found & (strategy >= 0)
    if bad.any():
        s = int(np.argmax(bad))
        raise ImdpError(f"product state {s} has no row for action {int(strategy[s])}")
    return rows


def _targets(product: Product) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(target of p̌, failures of p̂, the absorbing zero states of p̌)."""
    target = np.array([product.accept], dtype=np.int64)
    fail = np.sort(product.fail_states)
    zero = np.array([product.reject, product.outside, product.truncated], dtype=np.int64)
    return target, fail, zero


def evaluate_strategy(
    product: Product, strategy: np.ndarray, precision: float = DEFAULT_PRECISION, builder: Builder = "auto"
) -> tuple[np.ndarray, np.ndarray]:
    """Certified (p̌, p̂) per product state of a fixed memoryless strategy (action per state), as in
    :func:`synthesize`. ``precision`` and ``builder`` are accepted for compatibility and not needed: the
    bounds come from nature's policy iteration and their certificates, not from Storm."""
    from dkl2prism.synthesis.bellman import Rows
    from dkl2prism.synthesis.certified import certify_strategy, evaluate, induced_rows

    _check_precision(precision)
    product, _ = lump_zero_lower_bounds(product)
    rows = strategy_rows(product, strategy)
    full = Rows.of(product)
    chain = induced_rows(full, rows)
    target, fail, _ = _targets(product)
    ev, _ = evaluate(chain, product.n_states, target)
    lower, _, p_hi = certify_strategy(chain, product.n_states, target, fail, ev)
    return lower.values, p_hi


def _check_precision(precision: float, what: str = "precision of synthesis") -> None:
    if isinstance(precision, bool) or not (isinstance(precision, (int, float)) and 0 < precision < 1):
        raise ConfigError(f"The {what} must be a number in (0, 1). Got {precision!r} instead.")


def _storm_strategy(model: Any, product: Product, precision: float) -> tuple[np.ndarray, np.ndarray, Any]:
    """Storm's robust Pmax [F accept]: its scheduler's row per state, its values, the raw result."""
    result = _check(model, 'Pmax=? [F "accept"]', "ROBUST", storm_environment(precision), scheduler=True)
    rows = _scheduler_rows(result.get_scheduler(), product.row_group)
    return rows, np.asarray(result.get_value_vector(), dtype=np.float64), result


def _uncertified_bounds(model: Any, product: Product, rows: np.ndarray, result: Any, changed: bool,
                        labels: dict[str, np.ndarray], builder: Builder, precision: float
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Storm's early-stopped value iteration for (p̌, p̂) of a strategy: sound in direction (each approaches
    its value from below) but with no error bound. Used only where the certified engine cannot run."""
    env = storm_environment(precision)
    if changed:
        induced = _induced(product, rows, labels, builder)
    else:  # Storm's own interval DTMC of its scheduler (keeps state indices; ~50x faster than rebuilding)
        induced = model.apply_scheduler(result.get_scheduler().to_value_type(_stormpy().Interval), False)
    p_lo = np.asarray(_check(induced, 'Pmin=? [F "accept"]', "MINIMIZE", env).get_value_vector())
    p_hi = one_minus_up(np.asarray(_check(induced, 'Pmin=? [F "fail"]', "MINIMIZE", env).get_value_vector()))
    return p_lo, p_hi


def synthesize(
    product: Product,
    precision: float = DEFAULT_PRECISION,
    progress: Progress | None = None,
    builder: Builder = "auto",
    no_guarantee_action: str = "storm",
    engine: str = "certified",
    storm_precision: float | None = None,
    # 0 = Storm sees the full product. Off by default: measured on the demo, Dubins and 5D products (BENCHMARKS.md,
    # "A smaller model for Storm") every threshold that shrinks Storm's model perturbs its strategy at hundreds of
    # near-tied states, and the improvement that repairs them (4-8 rounds instead of 1) costs more than Storm saves
    storm_prune: float = 0.0,
) -> SynthesisResult:
    """Robust strategy maximising the worst-case probability of satisfying φ, its certified bounds p̌ ≤ p̂,
    and a certified upper bound p* of the best any strategy can guarantee (module docstring).

    ``engine``: "certified" (Storm's strategy at ``storm_precision``, default 1e-3, improved until no action
    improves any state by more than 1e-10, far below ``precision``); "storm" (Storm's strategy at
    ``precision``, unchanged). ``precision``: also the level below which a state counts as having no
    guarantee. ``progress`` receives one line per stage. ``builder``: see :func:`build_storm_model`
    ("auto": "umb" from UMB_FROM_TRANSITIONS transitions). ``no_guarantee_action``: "storm" keeps the
    strategy everywhere; "lowest" takes the lowest-index action where p* ≤ ``precision``, i.e. where no
    action guarantees more (:func:`lowest_rows_where_hopeless`). ``storm_prune``: Storm's model has the
    entries with an upper bound below it lumped into "truncated" (module docstring; 0: the full product).
    """
    from dkl2prism.synthesis.bellman import Rows
    from dkl2prism.synthesis.certified import certified_synthesis
    from dkl2prism.synthesis.prune import check_prune_threshold, prune_small_entries

    _check_precision(precision)
    if engine not in ENGINES:
        raise ConfigError(f"The synthesis engine must be one of {', '.join(map(repr, ENGINES))}. "
                          f"Got {engine!r} instead.")
    if storm_precision is None:
        storm_precision = DEFAULT_STORM_PRECISION if engine == "certified" else precision
    _check_precision(storm_precision, "Storm precision")
    storm_prune = check_prune_threshold(storm_prune)
    if no_guarantee_action not in NO_GUARANTEE_ACTIONS:
        raise ConfigError(f"no_guarantee_action must be one of {', '.join(map(repr, NO_GUARANTEE_ACTIONS))}, "
                          f"got {no_guarantee_action!r}")
    say = progress or (lambda _msg: None)
    t0 = time.perf_counter()
    original = product
    full_original = Rows.of(original)  # checks every row: finite intervals that admit a distribution
    product, n_lumped = lump_zero_lower_bounds(product)
    if n_lumped:
        warnings.warn(
            f"{n_lumped} rows of the product have zero lower bounds; their [0, u] entries were lumped into "
            "'truncated' (sound for both bounds, but looser)",
            stacklevel=2,
        )
    full = full_original if product is original else Rows.of(product)
    labels = product_labels(product)
    # Storm only picks the starting strategy: a model with the small entries lumped is as good a start and
    # costs Storm in proportion to its (smaller) size; everything below runs on the full product
    for_storm, n_pruned = prune_small_entries(product, storm_prune)
    storm_builder = builder
    if builder == "auto":
        storm_builder = "umb" if for_storm.n_transitions >= UMB_FROM_TRANSITIONS else "memory"
        builder = "umb" if product.n_transitions >= UMB_FROM_TRANSITIONS else "memory"  # for the full product
    say(f"building Storm model: {for_storm.n_states} states, {for_storm.n_rows} choices, "
        f"{for_storm.n_transitions} transitions"
        + (f" ({n_pruned} entries with upper bound < {storm_prune:g} lumped into 'truncated')" if n_pruned else ""))
    model = interruptible(  # seconds of C++ parsing on large products: interruptible like the checks
        build_storm_model, for_storm.row_group, for_storm.row_ptr, for_storm.col, for_storm.lo, for_storm.hi, labels,
        storm_builder
    )
    storm_model = {"states": for_storm.n_states, "choices": for_storm.n_rows, "transitions": for_storm.n_transitions,
                   "pruned_below": storm_prune, "entries_pruned": n_pruned}
    t1 = time.perf_counter()
    say(f"Storm: robust Pmax [F accept] with scheduler (precision {storm_precision:g})")
    rows, storm_values, storm_result = _storm_strategy(model, product, storm_precision)
    t2 = time.perf_counter()
    target, fail, zero = _targets(product)

    def lowest_where_hopeless(current: np.ndarray, p_star: np.ndarray) -> np.ndarray:
        new_rows = lowest_rows_where_hopeless(product, current, p_star <= precision)
        say(f"{int(np.sum(new_rows != current))} states without a guarantee take their lowest-index action")
        return new_rows

    improving = engine == "certified"
    method = (f"Storm robust VI ({storm_precision:g}) + strategy improvement, certified" if improving
              else f"Storm robust VI ({storm_precision:g}), certified evaluation")
    certified = True
    certificate: dict[str, Any] | None = None
    iterations = 0
    try:
        res = certified_synthesis(
            full, product.row_group, product.n_states, rows, target, fail, zero, storm_values, say,
            lowest_where_hopeless if no_guarantee_action == "lowest" else None, improve_strategy=improving)
    except MemoryError:
        res = None
    if res is not None:
        rows, p_lo, p_hi, iterations = res.rows, res.p_lo, res.p_hi, res.strategy_iterations
        p_star = res.p_star
        if product is not original:  # p* is checked on the product as given (zero lower bounds and all)
            from dkl2prism.synthesis.bellman import greedy
            from dkl2prism.synthesis.certified import certify_optimum_upper
            p_star = certify_optimum_upper(full_original, original.row_group, original.n_states, target, zero,
                                           res.p_star, np.ones(original.n_states),
                                           greedy(full_original, res.p_star).p, res.optimum.shift).values
        certificate = {
            "states_lowered_by_check": res.lower.repaired, "states_set_to_zero": res.lower.reset,
            "states_raised_by_optimum_check": res.optimum.repaired, "states_set_to_one": res.optimum.reset,
            "shift": res.lower.shift, "states_improved": res.switched,
        }
        timing = (res.timings["improve"], res.timings["certify"], res.timings["optimum"])
    else:
        certified = False
        method = f"Storm robust VI ({precision:g}), NOT certified (the certified engine ran out of memory)"
        say("the certified engine ran out of memory: p_lo and p_hi from Storm's value iteration, NOT certified")
        warnings.warn("synthesis: the certified engine ran out of memory; p_lo and p_hi are Storm's early-stopped "
                      "value iteration, with no error bound (summary.json: synthesis.certified = false)",
                      stacklevel=2)
        if no_guarantee_action == "lowest":
            rows = lowest_rows_where_hopeless(product, rows, storm_values <= precision)
        t_vi = time.perf_counter()
        # on the full product: Storm's own induced chain would be the pruned one (sound but looser)
        p_lo, p_hi = _uncertified_bounds(model, product, rows, storm_result,
                                         no_guarantee_action == "lowest" or n_pruned > 0, labels, builder, precision)
        p_star = np.full(product.n_states, np.nan)
        timing = (0.0, time.perf_counter() - t_vi, 0.0)
    strategy = product.row_action[rows].copy()
    t4 = time.perf_counter()
    tol = 0.0 if certified else precision
    if np.any(p_lo > p_hi + tol) or (certified and np.any(p_star < p_lo)):
        s = int(np.argmax(np.maximum(p_lo - p_hi, (p_lo - p_star) if certified else -1.0)))
        raise ToolError(f"the bounds are inconsistent at product state {s}: p_lo {p_lo[s]!r}, p_hi {p_hi[s]!r}, "
                        f"p* {p_star[s]!r} (a bug: please report it)")
    p_lo = np.clip(p_lo, 0.0, 1.0)
    p_hi = np.clip(np.maximum(p_hi, p_lo), 0.0, 1.0)  # uncertified path: p_hi ≥ p_lo only within precision
    strategy[strategy == SINK_ACTION] = -1
    init = product.initial_state_of_cell
    return SynthesisResult(
        strategy=strategy,
        p_lo=p_lo,
        p_hi=p_hi,
        p_star=p_star,
        cell_action=strategy[init],
        cell_p_lo=p_lo[init],
        cell_p_hi=p_hi[init],
        cell_p_star=p_star[init],
        pair_cell=product.pair_cell,
        pair_dfa=product.pair_dfa,
        n_cells=product.n_cells,
        n_dfa_states=product.n_dfa_states,
        action_names=product.action_names,
        precision=float(precision),
        n_lumped_rows=n_lumped,
        timings=SynthesisTimings(t1 - t0, t2 - t1, *timing, t4 - t0),
        method=method,
        certified=certified,
        storm_precision=float(storm_precision),
        strategy_iterations=iterations,
        certificate=certificate,
        storm_model=storm_model,
    )


def check_imdp(
    imdp: IMDP,
    formula: str,
    precision: float = DEFAULT_PRECISION,
    timeout_s: float = 30.0,
    builder: Builder = "auto",
    engine: str = "certified",
    storm_precision: float | None = None,
) -> SynthesisResult:
    """Glue for ``dkl2prism check``: formula over the IMDP's own labels → DFA → product → synthesis."""
    dfa = ltlf_to_dfa(formula, imdp.propositions, timeout_s=timeout_s)
    return synthesize(build_product(imdp, dfa), precision=precision, builder=builder, engine=engine,
                      storm_precision=storm_precision)
