"""The strategy on the product: ``strategy.csv`` (with the certified bounds) and Storm's scheduler text.

``strategy.csv``: ``#`` comment lines saying what the columns are, the header line
``state,cell,dfa_state,initial,action,choice,p_lo,p_hi``, then one line per product state in state order:
the pair (−1, −1 at the sinks 0..3), ``initial`` = 1 where some cell's run starts (the ``init`` label),
the strategy's action name (empty at the sinks), ``choice`` = the index of that action among the state's
choices in product.drn / product.tra (0 at the sinks; Storm's and PRISM's local choice index), and the
certified bounds p̌ (``p_lo``) and p̂ (``p_hi``) from controller.npz (exact at the sinks: accept 1/1,
reject and outside 0/0, truncated 0/1).

Soundness of the written bounds: each is written with 17 significant digits (``%.17g``), which identifies
a double uniquely, so reading the file back (numpy, Python, any correctly rounding parser) gives exactly
the certified double: no lower bound rises and no upper bound falls in the round trip. (Fewer digits would
need outward rounding; 17 need none.)

``strategy.sched``: the same choices in Storm's text format for a memoryless deterministic scheduler, the
format ``Scheduler.to_str()`` in stormpy (and ``storm --exportscheduler FILE``) writes: a rule of 67 ``_``,
``Fully defined memoryless deterministic scheduler:``, ``model state:    choice(s)``, then per state its
index right-aligned in 12 characters, 4 spaces and the local choice index, and the rule again. stormpy has
no reader for it (it is for people and diff tools); tests check it equals Storm's own text of a scheduler
with these choices.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dkl2prism.errors import Dkl2PrismError
from dkl2prism.export.bundle import ProductBundle
from dkl2prism.imdp.drn import FLOAT_FMT, interleave
from dkl2prism.imdp.model import SINK_ACTION
from dkl2prism.io.atomic import atomic_write_text

CSV_VERSION = 1
CSV_COLUMNS = ("state", "cell", "dfa_state", "initial", "action", "choice", "p_lo", "p_hi")
SCHED_RULE = "_" * 67


def local_choice(bundle: ProductBundle) -> np.ndarray:
    """(n_states,) index of the strategy's row among its state's rows."""
    return bundle.rows - bundle.product.row_group[:-1]


def write_strategy_csv(bundle: ProductBundle, path: Path) -> Path:
    p = bundle.product
    names = np.array(["", *p.action_names], dtype=object)[bundle.action + 1]  # SINK_ACTION (-1) → ""
    head = [
        f"# dkl2prism strategy {CSV_VERSION}",
        "# formula " + " ".join(bundle.formula.split()),
        "# One line per state of product.drn / product.tra (0 accept, 1 reject, 2 outside, 3 truncated, then the",
        "# pairs): cell and dfa_state of the pair (-1 at the sinks); initial = 1 where a cell's run starts;",
        "# the strategy's action and its choice index in that state (the sinks: no action, choice 0);",
        "# p_lo, p_hi = the certified bounds on P(formula) from the state ('truncated' a failure for p_lo, not",
        "# for p_hi), exact doubles (17 digits). induced.drn / induced.tra is the product under this strategy.",
        ",".join(CSV_COLUMNS),
    ]
    template = "%d,%d,%d,%d,%s,%d," + FLOAT_FMT + "," + FLOAT_FMT + "\n"
    body = (template * p.n_states) % interleave(np.arange(p.n_states), p.pair_cell, p.pair_dfa,
                                                 bundle.initial.astype(np.int64), names, local_choice(bundle),
                                                 bundle.p_lo, bundle.p_hi)
    atomic_write_text(path, "\n".join(head) + "\n" + body)
    return path


def write_storm_scheduler(bundle: ProductBundle, path: Path) -> Path:
    n = bundle.product.n_states
    body = ("%12d    %d\n" * n) % interleave(np.arange(n), local_choice(bundle))
    atomic_write_text(path, f"{SCHED_RULE}\nFully defined memoryless deterministic scheduler:\n"
                            f"model state:    choice(s)\n{body}{SCHED_RULE}\n")
    return path


def read_strategy_csv(path: Path, action_names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The columns of a ``strategy.csv`` (``action`` as indices into ``action_names``, SINK_ACTION where
    empty). Dkl2PrismError naming the file when it is missing or malformed."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise Dkl2PrismError(f"{path} does not exist; a product file is checked against the strategy.csv that "
                             "'dkl2prism export RUN --format all' writes beside it") from None
    except OSError as e:
        raise Dkl2PrismError(f"cannot read {path}: {e.strerror}") from None
    lines = text.splitlines()
    header = next((i for i, ln in enumerate(lines) if not ln.startswith("#")), None)
    if header is None or lines[header].strip() != ",".join(CSV_COLUMNS):
        raise Dkl2PrismError(f"{path}: expected the header line {','.join(CSV_COLUMNS)!r}; write the file again "
                             "with 'dkl2prism export RUN --format all'")
    try:
        table = np.loadtxt(lines[header + 1 :], dtype=str, delimiter=",", ndmin=2)
        if table.shape[1] != len(CSV_COLUMNS):
            raise ValueError(f"{table.shape[1]} columns")
        cols = {name: table[:, k] for k, name in enumerate(CSV_COLUMNS)}
        out: dict[str, np.ndarray] = {name: cols[name].astype(np.int64)
                                      for name in ("state", "cell", "dfa_state", "initial", "choice")}
        out["p_lo"], out["p_hi"] = cols["p_lo"].astype(np.float64), cols["p_hi"].astype(np.float64)
    except ValueError as e:
        raise Dkl2PrismError(f"{path}: malformed line ({e}); write the file again with 'dkl2prism export RUN "
                             "--format all'") from None
    index = {name: a for a, name in enumerate(action_names)}
    index[""] = SINK_ACTION
    names, inverse = np.unique(cols["action"], return_inverse=True)  # map the few distinct names, not each line
    unknown = [str(n) for n in names.tolist() if n not in index]
    if unknown:
        raise Dkl2PrismError(f"{path}: action {unknown[0]!r} is not one of the model's actions {list(action_names)}")
    out["action"] = np.array([index[str(n)] for n in names.tolist()], dtype=np.int64)[inverse.reshape(-1)]
    return out
