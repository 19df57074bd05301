"""What the product exports are made of: a finished run's product IMDP × DFA, its strategy and its bounds.

:func:`load_bundle` rebuilds the product exactly as synthesis saw it: ``imdp.drn`` (the last round's IMDP,
bit-identical to the one synthesised), the DFA of ``task.toml``'s formula, :func:`build_product`, then
:func:`lump_zero_lower_bounds` (the transformation synthesis applies before Storm runs; a no-op when every
lower bound is > 0, as the abstraction writes them). It then reads the strategy and p̌/p̂ of every product
state out of ``controller.npz`` and checks that the two fit: the DFA stored in the controller must be the
formula's, the cells' letters the IMDP's, and every reachable pair must have an action among its rows and
finite bounds. Last, the controller's p̌ and p̂ are checked as certificates on the rebuilt product
(:func:`dkl2prism.export.check.first_failing_certificate`): the exported files then claim only bounds
proven sound for the exported model, even if the run was made by code that built the product differently
(e.g. before a change of its rounding). Any mismatch (a controller from another run, an edited task.toml,
bounds that do not hold) is a RunDirError naming what differs; nothing is written before these checks pass.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dkl2prism.errors import Dkl2PrismError, ImdpError, RunDirError
from dkl2prism.imdp.model import SINK_ACTION
from dkl2prism.spec.product import ACCEPT, N_SINKS, OUTSIDE, REJECT, TRUNCATED, Product

# The bounds of the sinks are exact by definition: accept satisfies φ, reject and outside violate it, and
# truncated is a failure for p̌ and a success for p̂ (docs/soundness.md §2).
SINK_P_LO = {ACCEPT: 1.0, REJECT: 0.0, OUTSIDE: 0.0, TRUNCATED: 0.0}
SINK_P_HI = {ACCEPT: 1.0, REJECT: 0.0, OUTSIDE: 0.0, TRUNCATED: 1.0}


@dataclass(frozen=True)
class ProductBundle:
    """The product (zero lower bounds lumped, as synthesised) with one strategy row and [p̌, p̂] per state."""

    product: Product
    formula: str
    action: np.ndarray  # (n_states,) action index of the strategy, SINK_ACTION at the sinks
    rows: np.ndarray  # (n_states,) the product row the strategy takes in each state
    p_lo: np.ndarray  # (n_states,) certified p̌ (controller.npz), exact at the sinks
    p_hi: np.ndarray  # (n_states,) certified p̂
    initial: np.ndarray  # (n_states,) bool: the initial product state of at least one cell
    n_lumped_rows: int

    @property
    def initial_states(self) -> np.ndarray:
        return np.flatnonzero(self.initial)


def formula_of_task(path: Path) -> str:
    """The ``formula`` of a task file, read without loading the system (the run may have moved)."""
    try:
        with open(path, "rb") as f:
            formula = tomllib.load(f).get("formula")
    except FileNotFoundError:
        raise RunDirError(f"{path} does not exist; the run directory needs its task.toml (re-run the task)") from None
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise RunDirError(f"cannot read the formula from {path} ({e}); restore the task file of this run") from None
    if not isinstance(formula, str) or not formula.strip():
        raise RunDirError(f"{path} has no 'formula' string; restore the task file of this run")
    return formula


def strategy_rows(product: Product, action: np.ndarray) -> np.ndarray:
    """The row of each state whose action is ``action[s]`` (synthesis's own mapping,
    :func:`dkl2prism.synthesis.storm.strategy_rows`); RunDirError naming the first state without such a row."""
    from dkl2prism.synthesis.storm import strategy_rows as rows_of

    try:
        return rows_of(product, action)
    except ImdpError as e:
        raise RunDirError(f"{e}: the strategy and the model are from different runs; re-run the task (or export "
                          "it again)") from None


def load_bundle(run_dir: Path) -> ProductBundle:
    """The product, strategy and bounds of the finished run in ``run_dir`` (see the module docstring)."""
    from dkl2prism.imdp.drn import read_drn
    from dkl2prism.spec.dfa import ltlf_to_dfa
    from dkl2prism.spec.product import build_product, state_letters
    from dkl2prism.strategy import StrategyTables
    from dkl2prism.synthesis.storm import lump_zero_lower_bounds

    for name in ("imdp.drn", "controller.npz"):
        if not (run_dir / name).is_file():
            raise RunDirError(f"{run_dir} has no {name}, which the product export needs; re-run the task to "
                              "recreate it")
    formula = formula_of_task(run_dir / "task.toml")
    imdp = read_drn(run_dir / "imdp.drn")
    tables = StrategyTables.load(run_dir / "controller.npz")
    if tables.partition.n_cells != imdp.n_cells or tuple(tables.action_names) != tuple(imdp.action_names):
        raise RunDirError(f"controller.npz ({tables.partition.n_cells} cells, actions {list(tables.action_names)}) "
                          f"does not belong to imdp.drn ({imdp.n_cells} cells, actions {list(imdp.action_names)}); "
                          "re-run the task")
    try:
        dfa = ltlf_to_dfa(formula, imdp.propositions)
    except Dkl2PrismError as e:
        raise RunDirError(f"task.toml's formula {formula!r} does not fit imdp.drn: {e}") from None
    if (dfa.delta.shape != tables.dfa_delta.shape or not np.array_equal(dfa.delta, tables.dfa_delta)
            or dfa.initial != tables.dfa_initial or not np.array_equal(dfa.accepting, tables.dfa_accepting)):
        raise RunDirError(f"controller.npz was synthesised for another formula than task.toml's {formula!r} (their "
                          "DFAs differ); restore the task.toml of this run or re-run the task")
    letters = state_letters(imdp, dfa)
    if not np.array_equal(letters[: imdp.n_cells], tables.cell_letter):
        raise RunDirError("the cells' labels in imdp.drn differ from those in controller.npz; re-run the task")

    product, n_lumped = lump_zero_lower_bounds(build_product(imdp, dfa))
    pairs = slice(N_SINKS, product.n_states)
    cell, dfa_state = product.pair_cell[pairs], product.pair_dfa[pairs]
    action = np.full(product.n_states, SINK_ACTION, dtype=np.int64)
    p_lo = np.array([SINK_P_LO[s] for s in range(N_SINKS)] + [np.nan] * (product.n_states - N_SINKS))
    p_hi = np.array([SINK_P_HI[s] for s in range(N_SINKS)] + [np.nan] * (product.n_states - N_SINKS))
    action[pairs] = tables.strategy[cell, dfa_state]
    p_lo[pairs] = tables.p_lo[cell, dfa_state]
    p_hi[pairs] = tables.p_hi[cell, dfa_state]
    missing = ~np.isfinite(p_lo) | ~np.isfinite(p_hi)
    missing[pairs] |= action[pairs] < 0
    if missing.any():
        s = int(np.argmax(missing))
        raise RunDirError(f"controller.npz has no action or bounds for product state {s} (cell {product.pair_cell[s]}, "
                          f"DFA state {product.pair_dfa[s]}), which is reachable in the product of imdp.drn; the two "
                          "files are from different runs: re-run the task")
    rows = strategy_rows(product, action)
    _check_bounds_hold(product, action, p_lo, p_hi)
    initial = np.zeros(product.n_states, dtype=bool)
    initial[product.initial_state_of_cell] = True
    return ProductBundle(product, formula, action, rows, p_lo, p_hi, initial, n_lumped)


def _check_bounds_hold(product: Product, action: np.ndarray, p_lo: np.ndarray, p_hi: np.ndarray) -> None:
    from dkl2prism.export.check import first_failing_certificate, strategy_chain

    chain, lumped = strategy_chain(product, action)
    s = first_failing_certificate(chain, lumped, p_lo, p_hi)
    if s is not None:
        raise RunDirError(f"controller.npz's bounds [{float(p_lo[s])!r}, {float(p_hi[s])!r}] at product state {s} "
                          f"(cell {product.pair_cell[s]}, DFA state {product.pair_dfa[s]}) do not pass the certificate "
                          "check on the product rebuilt from imdp.drn (the run was made by another dkl2prism "
                          "version?); re-run the task")
