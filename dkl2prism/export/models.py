"""The product IMDP and the strategy-induced interval DTMC as Storm DRN and PRISM explicit files.

Both models have the product's states in the product's order: 0 ``accept``, 1 ``reject``, 2 ``outside``,
3 ``truncated`` (absorbing, one ``[1,1]`` self-loop named ``sink``), then the reachable pairs (cell, DFA
state). Labels: ``init`` on the initial product state of every cell (a sink, if the cell's own label
decides φ), ``accept`` on 0, ``fail`` on 1 and 2 (what p̂ counts as failure), ``reject`` on 1, ``outside``
on 2, ``truncated`` on 3. Intervals are written with 17 significant digits, so both checkers read the
product's doubles bit for bit: the files describe exactly the model whose p̌ and p̂ synthesis certified.

- ``product.drn`` (``@type: MDP``) and ``product.tra/.lab/.sta``: every choice of every state, the rows in
  the product's order (choice k of a state is its k-th row, named by its action). With ``pad=True`` a state
  with fewer choices than the most any state has gets copies of its last choice appended until it has as
  many (the sinks: copies of their self-loop). That changes no value: a copy offers the controller exactly
  the distributions the original offers, and nature the same set of resolutions, so every max/min over
  choices and resolutions is the same; choice indices of the original rows are unchanged, so the strategy
  files fit padded and unpadded files alike.
- ``induced.drn`` (``@type: DTMC``, value type ``double-interval``: Storm reads it as an interval DTMC) and
  ``induced.tra/.lab/.sta`` (PRISM's interval DTMC: header ``states transitions``, then ``src dst [lo,hi]``):
  the one row the strategy takes in each state. Its action line in the DRN names the strategy's action.
- ``.sta``: ``(sink,cell,dfa)``, integers as PRISM requires: ``sink`` = 1..4 for accept, reject, outside,
  truncated and 0 for a pair; ``cell`` and ``dfa`` the pair's cell and DFA state, −1 at the sinks.
- ``//#`` comment lines at the top of the DRN files (Storm skips them) say what the file is:
  ``//# dkl2prism-product 1``, ``//# kind product|induced``, the formula, the numbers of cells and DFA
  states, how many rows synthesis lumped (zero lower bounds, none in files from the abstraction), whether
  choices are padded, and the action and label names in order (so :func:`read_drn` reads the product back
  with the run's action indices).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dkl2prism.export.bundle import ProductBundle
from dkl2prism.imdp.drn import FLOAT_FMT, _drn_rows_text, _esc, _obj, interleave, row_chunks
from dkl2prism.imdp.model import IMDP
from dkl2prism.imdp.prism import write_tra
from dkl2prism.io.atomic import atomic_path, atomic_write_text
from dkl2prism.spec.product import ACCEPT, N_SINKS, OUTSIDE, REJECT, TRUNCATED

PRODUCT_META_VERSION = 1
# label names in the order of PRISM's .lab header (after "init" and "deadlock") and of '//# propositions'
LABELS = ("accept", "fail", "reject", "outside", "truncated")
LABEL_STATES = {"accept": (ACCEPT,), "fail": (REJECT, OUTSIDE), "reject": (REJECT,), "outside": (OUTSIDE,),
                "truncated": (TRUNCATED,)}
IDTMC_ENTRY = "%d %d [" + FLOAT_FMT + "," + FLOAT_FMT + "]\n"


def _as_imdp(bundle: ProductBundle, row_group: np.ndarray, row_action: np.ndarray, row_ptr: np.ndarray,
             col: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> IMDP:
    """An IMDP view (unchecked: the product is checked where it is built) for the shared row writers."""
    p = bundle.product
    return IMDP(n_states=p.n_states, action_names=p.action_names, row_group=row_group, row_action=row_action,
                row_ptr=row_ptr, col=col, lo=lo, hi=hi, propositions=(), labels=(), n_cells=0, check=False)


def _gather_rows(row_ptr: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(new row_ptr, entry indices) of the rows ``rows`` taken in this order, without a loop per row."""
    counts = row_ptr[rows + 1] - row_ptr[rows]
    offsets = np.cumsum(counts) - counts
    entries = np.repeat(row_ptr[rows] - offsets, counts) + np.arange(int(counts.sum()), dtype=np.int64)
    return np.concatenate([[0], np.cumsum(counts)]).astype(np.int64), entries


def product_model(bundle: ProductBundle, pad: bool = False) -> IMDP:
    """The product as an IMDP view; ``pad``: every state gets the largest number of choices (module docstring)."""
    p = bundle.product
    if not pad:
        return _as_imdp(bundle, p.row_group, p.row_action, p.row_ptr, p.col, p.lo, p.hi)
    counts = np.diff(p.row_group)
    m = int(counts.max())
    state = np.repeat(np.arange(p.n_states, dtype=np.int64), m)
    k = np.tile(np.arange(m, dtype=np.int64), p.n_states)
    rows = p.row_group[state] + np.minimum(k, counts[state] - 1)  # choices past the last repeat the last
    row_ptr, entries = _gather_rows(p.row_ptr, rows)
    return _as_imdp(bundle, np.arange(0, m * p.n_states + 1, m, dtype=np.int64), p.row_action[rows], row_ptr,
                    p.col[entries], p.lo[entries], p.hi[entries])


def induced_model(bundle: ProductBundle) -> IMDP:
    """The strategy-induced interval DTMC as an IMDP view with one row per state (the strategy's)."""
    p = bundle.product
    row_ptr, entries = _gather_rows(p.row_ptr, bundle.rows)
    return _as_imdp(bundle, np.arange(p.n_states + 1, dtype=np.int64), p.row_action[bundle.rows], row_ptr,
                    p.col[entries], p.lo[entries], p.hi[entries])


def label_members(bundle: ProductBundle) -> dict[str, np.ndarray]:
    """The states of each label, "init" first."""
    out = {"init": bundle.initial_states}
    out.update({name: np.array(states, dtype=np.int64) for name, states in LABEL_STATES.items()})
    return out


def _drn_header(bundle: ProductBundle, model: IMDP, kind: str, padded: bool) -> str:
    p = bundle.product
    what = "product IMDP x DFA" if kind == "product" else "interval DTMC induced by the strategy on the product"
    lines = [
        f"// The {what} of a dkl2prism run (Storm DRN, value type double-interval).",
        "// States: 0 accept, 1 reject, 2 outside, 3 truncated (absorbing), then the pairs (cell, DFA state) listed",
        "// in strategy.csv. Lines starting with '//#' are dkl2prism's metadata; Storm skips them as comments.",
        f"//# dkl2prism-product {PRODUCT_META_VERSION}",
        f"//# kind {kind}",
        "//# formula " + " ".join(bundle.formula.split()),
        f"//# product-cells {p.n_cells}",
        f"//# product-dfa-states {p.n_dfa_states}",
        f"//# product-lumped-rows {bundle.n_lumped_rows}",
        f"//# product-padded {int(padded)}",
        "//# actions " + " ".join(p.action_names),
        "//# propositions " + " ".join(LABELS),
    ]
    return "\n".join(lines) + "\n" + (
        f"@type: {'MDP' if kind == 'product' else 'DTMC'}\n@value_type: double-interval\n@parameters\n\n"
        f"@reward_models\n\n@nr_states\n{model.n_states}\n@nr_choices\n{model.n_rows}\n@model\n"
    )


def write_drn(bundle: ProductBundle, model: IMDP, path: Path, kind: str, padded: bool = False) -> Path:
    """Write ``model`` (:func:`product_model` or :func:`induced_model` of ``bundle``) as DRN, atomically."""
    labels = np.full(model.n_states, "", dtype=object)
    for name, states in label_members(bundle).items():
        labels[states] = labels[states] + (" " + name)
    ids = np.arange(model.n_states).astype(str).astype(object)
    state_lines = _obj(["state "] * model.n_states) + ids + labels + "\n"
    # index a+1: the sink row (a = -1) maps to position 0
    action_lines = _obj([f"\taction {_esc(model.action_name(a))}\n" for a in range(-1, len(model.action_names))])
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as f:
        f.write(_drn_header(bundle, model, kind, padded))
        for r0, r1 in row_chunks(model.row_ptr, model.n_rows):
            f.write(_drn_rows_text(model, r0, r1, state_lines, action_lines))
    return path


def _write_lab(bundle: ProductBundle, path: Path) -> None:
    members = label_members(bundle)
    names = ["init", "deadlock", *LABELS]
    head = " ".join(f'{i}="{n}"' for i, n in enumerate(names)) + "\n"
    n = bundle.product.n_states
    text = np.full(n, "", dtype=object)
    for i, name in enumerate(names):
        if name in members:
            text[members[name]] = text[members[name]] + f" {i}"
    has = np.flatnonzero(text != "")
    lines = has.astype(str).astype(object) + ":" + text[has] + "\n"
    atomic_write_text(path, head + "".join(lines.tolist()))


def _write_sta(bundle: ProductBundle, path: Path) -> None:
    p = bundle.product
    sink = np.zeros(p.n_states, dtype=np.int64)
    sink[:N_SINKS] = np.arange(1, N_SINKS + 1)
    body = ("%d:(%d,%d,%d)\n" * p.n_states) % interleave(np.arange(p.n_states), sink, p.pair_cell, p.pair_dfa)
    atomic_write_text(path, "(sink,cell,dfa)\n" + body)


def _write_idtmc_tra(model: IMDP, path: Path) -> None:
    src = np.repeat(np.arange(model.n_states, dtype=np.int64), np.diff(model.row_ptr))  # one row per state
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as f:
        f.write(f"{model.n_states} {model.n_transitions}\n")
        for r0, r1 in row_chunks(model.row_ptr, model.n_rows):
            e0, e1 = int(model.row_ptr[r0]), int(model.row_ptr[r1])
            f.write((IDTMC_ENTRY * (e1 - e0)) % interleave(src[e0:e1], model.col[e0:e1], model.lo[e0:e1],
                                                           model.hi[e0:e1]))


def write_prism(bundle: ProductBundle, model: IMDP, base: Path, kind: str) -> list[Path]:
    """``base.tra``, ``base.lab``, ``base.sta`` of ``model`` (IMDP for kind "product", interval DTMC for
    "induced"), each atomically. Returns the paths."""
    tra, lab, sta = (base.with_name(base.name + ext) for ext in (".tra", ".lab", ".sta"))
    if kind == "product":
        write_tra(model, tra)
    else:
        _write_idtmc_tra(model, tra)
    _write_lab(bundle, lab)
    _write_sta(bundle, sta)
    return [tra, lab, sta]
