"""The IMDP in PRISM's explicit format (PRISM ≥ 4.8 interval MDPs): ``base.tra``, ``base.lab``, ``base.sta``,
and the cells' exact boxes in ``base.cells.csv``.

What :func:`write_prism` writes (the README can copy this):

- ``base.tra``: ``states choices transitions``, then one line per transition,
  ``src choice dst [lo,hi] action`` (no space inside the brackets; choices numbered per state from 0
  in the IMDP's row order; numbers with 17 significant digits, so bounds read back bit-identically).
  Absorbing special states have one choice, action ``sink``, ``[1,1]`` to themselves.
- ``base.lab``: first line ``0="init" 1="deadlock" 2="p_1" ... `` — PRISM's two standard labels, then
  the propositions in IMDP order, then the special-state names in state order; then ``s: i j ...``
  for every state with a label. ``init`` marks every cell state (each cell is a possible initial
  state); ``deadlock`` marks none (absorbing states have self-loops); a special state carries its own
  name (``outside``, ``truncated``, …).
- ``base.sta`` (PRISM reads integer state variables only): the first line names the variables, then
  ``i:(v_1,...)`` per state. ``special`` is 0 for a cell and k for the k-th special state (k = 1, 2, …
  in state order; its name is the k-th special label of ``base.lab``). The other variables:

  - boxes on a common grid (always the case for dkl2prism's partitions: a regular grid refined by
    halving): ``(special,x1_lo,x1_hi,x2_lo,x2_hi,...)``, the box's edges as integer indices on the
    finest grid, ``x_d = origin_d + index * unit_d``, where ``origin_d`` is the smallest lower edge
    and ``unit_d`` the smallest cell width in dimension d (rounded so that it divides the span
    exactly). The boxes are on the grid if every edge is within 1e-6 units of a grid point and every
    index fits PRISM's 32-bit integers. Special states have all indices 0.
  - boxes not on a common grid (e.g. an IMDP read from someone else's file), or no boxes:
    ``(special,cell)``, ``cell`` = the cell's state index (0 for the special states).

- ``base.cells.csv`` (written only when the IMDP has boxes; PRISM does not read it): the exact boxes,
  every number with 17 significant digits::

      # dkl2prism cells 1
      # origin,-2,-2
      # unit,0.125,0.125
      cell,x1_lo,x1_hi,x2_lo,x2_hi
      0,-2,-1.875,-2,-1.875

  ``# origin none`` and ``# unit none`` when the boxes are not on a common grid. Line ``i + 5`` is
  cell state ``i``. An IMDP without boxes removes a stale ``base.cells.csv`` left by an earlier export.

PRISM's model checker refuses lower bounds equal to 0 (see docs/model-checkers.md); the files are written as
they are. :func:`read_prism` rebuilds the identical IMDP (bit-identical boxes) from the three files and
``base.cells.csv``, and checks that the sidecar's boxes have the ``.sta`` file's grid indices. Without
the sidecar the boxes are ``origin + index * unit`` if ``grid=(origin, unit)`` is given (exact only up
to the rounding of that product) and absent otherwise. The action order is that of first appearance
in ``base.tra`` unless ``action_names`` is given (pass the system's names to keep actions that no row
uses, or a different order).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from dkl2prism.errors import ImdpError
from dkl2prism.imdp.drn import (
    FLOAT_FMT,
    SINK_NAME,
    TextLines,
    check_file_names,
    format_boxes,
    integer_column,
    interleave,
    parse_selected,
    read_bytes,
    row_chunks,
)
from dkl2prism.imdp.model import IMDP, SINK_ACTION
from dkl2prism.io.atomic import atomic_path, atomic_write_text

STA_SPECIAL = "special"
STA_CELL = "cell"
LAB_HEAD_RE = re.compile(r'(\d+)="([^"]*)"')
CELLS_VERSION = 1  # version of the base.cells.csv layout; bump when its meaning changes
CELLS_SUFFIX = ".cells.csv"
GRID_TOLERANCE = 1e-6  # an edge is on the grid if within this many units of a grid point
STA_INT_MAX = 2**31 - 1  # PRISM keeps state variables in Java ints


def prism_paths(base_path: str | os.PathLike[str]) -> tuple[Path, Path, Path]:
    """(base.tra, base.lab, base.sta) for a base path given with or without one of these suffixes."""
    base = Path(base_path)
    if base.suffix in (".tra", ".lab", ".sta"):
        base = base.with_suffix("")
    return base.with_name(base.name + ".tra"), base.with_name(base.name + ".lab"), base.with_name(base.name + ".sta")


def cells_path(base_path: str | os.PathLike[str]) -> Path:
    """``base.cells.csv``, the sidecar with the exact boxes, for the same base path as :func:`prism_paths`."""
    tra = prism_paths(base_path)[0]
    return tra.with_name(tra.name[: -len(".tra")] + CELLS_SUFFIX)


def sta_variables(dim: int, on_grid: bool) -> list[str]:
    """The ``.sta`` variable names: grid indices of the box edges, or the cell's index."""
    if on_grid:
        return [STA_SPECIAL] + [f"x{d + 1}_{side}" for d in range(dim) for side in ("lo", "hi")]
    return [STA_SPECIAL, STA_CELL]


def box_grid(lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(origin, unit) of the finest common grid of the boxes, or None if they are not on one.

    origin_d = the smallest lower edge; unit_d = span_d / round(span_d / w_d), with w_d the smallest
    width, so that the top edge is a whole number of units despite the rounding of w_d. Which grid
    is chosen does not matter for soundness: the indices only name the boxes; :func:`grid_indices`
    accepts it only if every edge maps back to within GRID_TOLERANCE units of a grid point.
    """
    if lower.ndim != 2 or not len(lower) or not (np.isfinite(lower).all() and np.isfinite(upper).all()):
        return None
    width = (upper - lower).min(axis=0)
    if np.any(width <= 0):
        return None
    origin = lower.min(axis=0)
    span = upper.max(axis=0) - origin
    steps = np.rint(span / width)
    if np.any(steps > STA_INT_MAX):
        return None
    unit = span / steps
    if grid_indices(lower, upper, origin, unit) is None:
        return None
    return origin, unit


def grid_indices(lower: np.ndarray, upper: np.ndarray, origin: np.ndarray,
                 unit: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Integer (lower, upper) edge indices of the boxes on the grid ``origin + k * unit``, or None if an
    edge is off the grid by more than GRID_TOLERANCE units, an index is out of 0..STA_INT_MAX, or a box
    is empty on the grid."""
    with np.errstate(all="ignore"):
        k_lo, k_hi = np.rint((lower - origin) / unit), np.rint((upper - origin) / unit)
        off = np.maximum(np.abs(origin + k_lo * unit - lower), np.abs(origin + k_hi * unit - upper))
    if not (np.all(off <= GRID_TOLERANCE * unit) and np.all(k_lo >= 0) and np.all(k_hi <= STA_INT_MAX)
            and np.all(k_hi > k_lo)):
        return None
    return k_lo.astype(np.int64), k_hi.astype(np.int64)


def _special_order(imdp: IMDP) -> list[tuple[str, int]]:
    return sorted(imdp.special_states.items(), key=lambda kv: kv[1])


def write_tra(imdp: IMDP, path: Path, drn_path: str | os.PathLike[str] | None = None) -> None:
    """The PRISM transitions file ``path`` (.tra) of ``imdp`` alone (:func:`write_prism` writes it with the
    .lab and .sta files); with ``drn_path``, the DRN file too, in the same pass."""
    # the numbers are formatted by vectorised code (dkl2prism/imdp/textformat.py), byte-identical to '%.17g'
    from dkl2prism.imdp import textformat as tf
    from dkl2prism.imdp.drn import write_drn

    if drn_path is not None:  # the DRN file in the same pass, each number formatted once
        write_drn(imdp, drn_path, tra_path=path)
        return
    ends = tf.tra_action_table(imdp)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(f"{imdp.n_states} {imdp.n_rows} {imdp.n_transitions}\n".encode())
        for r0, r1 in row_chunks(imdp.row_ptr, imdp.n_rows, tf.WRITE_CHUNK):
            f.write(tf.tra_rows(imdp, r0, r1, ends))


def _label_names(imdp: IMDP) -> list[str]:
    return ["init", "deadlock", *imdp.propositions, *(name for name, _ in _special_order(imdp))]


def _write_lab(imdp: IMDP, path: Path) -> None:
    names = _label_names(imdp)
    head = " ".join(f'{i}="{n}"' for i, n in enumerate(names)) + "\n"
    members = np.full(imdp.n_states, "", dtype=object)
    members[: imdp.n_cells] = " 0"
    for k, states in enumerate(imdp.labels):
        members[states] = members[states] + f" {2 + k}"
    for k, (_, s) in enumerate(_special_order(imdp)):
        members[s] = members[s] + f" {2 + len(imdp.propositions) + k}"
    has = np.flatnonzero(members != "")
    lines = np.arange(imdp.n_states)[has].astype(str).astype(object) + ":" + members[has] + "\n"
    atomic_write_text(path, head + "".join(lines.tolist()))


def _int_lines(first: np.ndarray, columns: np.ndarray) -> str:
    """Lines ``first_i:(c_i1,c_i2,...)`` of non-negative integers, built by one %-format call."""
    template = "%d:(" + ",".join(["%d"] * columns.shape[1]) + ")\n"
    return (template * len(first)) % interleave(first, *columns.T)


def _write_sta(imdp: IMDP, path: Path, edges: tuple[np.ndarray, np.ndarray] | None) -> None:
    """``edges``: the cells' (lower, upper) grid indices, or None to write the ``cell`` variable."""
    n = 0 if edges is None else int(edges[0].shape[1])
    head = "(" + ",".join(sta_variables(n, edges is not None)) + ")\n"
    n_special = imdp.n_states - imdp.n_cells
    width = 1 + (2 * n if edges is not None else 1)
    specials = np.zeros((n_special, width), dtype=np.int64)
    specials[:, 0] = np.arange(1, n_special + 1)  # states after the cells are the specials, in order
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as f:
        f.write(head)
        step = 50_000  # cells per format call (bounds the template's memory)
        for c0 in range(0, imdp.n_cells, step):
            c1 = min(imdp.n_cells, c0 + step)
            ids = np.arange(c0, c1)
            cols = np.zeros((c1 - c0, width), dtype=np.int64)
            if edges is None:
                cols[:, 1] = ids
            else:
                cols[:, 1::2], cols[:, 2::2] = edges[0][c0:c1], edges[1][c0:c1]
            f.write(_int_lines(ids, cols))
        f.write(_int_lines(np.arange(imdp.n_cells, imdp.n_states), specials))


def _write_cells(path: Path, lower: np.ndarray, upper: np.ndarray,
                 grid: tuple[np.ndarray, np.ndarray] | None) -> None:
    n = lower.shape[1]

    def row(name: str, values: np.ndarray | None) -> str:
        if values is None:
            return f"# {name} none\n"
        return f"# {name}," + ",".join(FLOAT_FMT % v for v in values.tolist()) + "\n"
    head = (f"# dkl2prism cells {CELLS_VERSION}\n" + row("origin", None if grid is None else grid[0])
            + row("unit", None if grid is None else grid[1])
            + ",".join([STA_CELL] + [f"x{d + 1}_{side}" for d in range(n) for side in ("lo", "hi")]) + "\n")
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as f:
        f.write(head)
        step = 50_000
        for c0 in range(0, len(lower), step):
            c1 = min(len(lower), c0 + step)
            f.write(format_boxes("%d", ",", "", np.arange(c0, c1), lower[c0:c1], upper[c0:c1]))


def write_prism(imdp: IMDP, base_path: str | os.PathLike[str],
                drn_path: str | os.PathLike[str] | None = None) -> tuple[Path, ...]:
    """Write ``base.tra``, ``base.lab``, ``base.sta`` and, if the IMDP has boxes, ``base.cells.csv``
    (each atomically). Returns the paths written. ``drn_path``: also write the DRN file there, in the same
    pass over the transitions as the .tra file (:func:`dkl2prism.imdp.drn.write_drn_and_prism`)."""
    check_file_names(imdp)
    if sorted(imdp.special_states.values()) != list(range(imdp.n_cells, imdp.n_states)):
        raise ImdpError("PRISM export needs every state after the cells to be a named special state "
                        f"(states {imdp.n_cells}..{imdp.n_states - 1}), got {imdp.special_states}")
    lower, upper = imdp.cell_lower, imdp.cell_upper
    boxes = (lower, upper) if lower is not None and upper is not None and lower.shape[1] and imdp.n_cells else None
    grid = None if boxes is None else box_grid(*boxes)
    edges = None if boxes is None or grid is None else grid_indices(*boxes, *grid)
    tra, lab, sta = prism_paths(base_path)
    cells = cells_path(base_path)
    write_tra(imdp, tra, drn_path)
    _write_lab(imdp, lab)
    _write_sta(imdp, sta, edges)
    if boxes is not None:
        _write_cells(cells, *boxes, grid)
        return tra, lab, sta, cells
    cells.unlink(missing_ok=True)  # a stale sidecar would give these cells another IMDP's boxes
    return tra, lab, sta


# ---------------------------------------------------------------------------------------------------
# Reader
# ---------------------------------------------------------------------------------------------------


def _header_ints(lines: TextLines, count: int, where: str) -> list[int]:
    words = lines.text(0).split() if len(lines) else []
    if len(words) != count or not all(w.isdigit() for w in words):
        raise ImdpError(f"{where}: line 1: expected {count} non-negative integers, got "
                        f"{(lines.text(0) if len(lines) else '')[:100]!r}")
    return [int(w) for w in words]


def _read_sta(path: Path, S: int) -> tuple[np.ndarray, int | None, np.ndarray]:
    """(special value per state, dimension n of the grid indices or None for ``cell``/no variables,
    (S, m) int64 values of the other variables)."""
    where = str(path)
    lines = TextLines(read_bytes(path, "PRISM .sta"))
    head = lines.text(0).strip() if len(lines) else ""
    if not (head.startswith("(") and head.endswith(")")):
        raise ImdpError(f"{where}: line 1: expected the variable names '({STA_SPECIAL},x1_lo,x1_hi,...)' or "
                        f"'({STA_SPECIAL},{STA_CELL})', got {head[:100]!r}")
    names = [v.strip() for v in head[1:-1].split(",")]
    n = (len(names) - 1) // 2
    dim: int | None = n
    if names in ([STA_SPECIAL], sta_variables(0, False)):
        dim = None
    elif names != sta_variables(n, True):
        raise ImdpError(f"{where}: line 1: variables {names} are not dkl2prism's ({STA_SPECIAL},x1_lo,x1_hi,...) "
                        f"or ({STA_SPECIAL},{STA_CELL})")
    select = np.ones(len(lines), dtype=bool)
    select[0] = False
    select &= lines.first_chars() != 0  # skip blank lines
    if int(select.sum()) != S:
        raise ImdpError(f"{where}: {int(select.sum())} state lines, but the .tra file declares {S} states")
    m = len(names)
    try:
        fields, _ = parse_selected(lines, select, b":()", [1, 0, m, 0], where, b",", m - 1, leading_ints=1 + m)
    except ImdpError as err:
        raise ImdpError(f"{err} (dkl2prism writes non-negative integers here; a .sta with real-valued boxes "
                        "comes from an older version: re-export it with 'dkl2prism export RUN --format imdp')"
                        ) from None
    ids = fields[:, 0].astype(np.int64)
    if not np.array_equal(ids, np.arange(S)):
        i = int(np.argmax(ids != np.arange(S)))
        raise ImdpError(f"{where}: line {lines.number(int(np.flatnonzero(select)[i]))}: expected state {i} "
                        "(states listed 0, 1, ... in order)")
    values = fields[:, 1:].astype(np.int64)
    n_cells = int(np.argmax(values[:, 0] != 0)) if np.any(values[:, 0] != 0) else S
    expected_other = np.zeros((S, m - 1), dtype=np.int64)
    if names == sta_variables(0, False):
        expected_other[:n_cells, 0] = np.arange(n_cells)
        bad = np.any(values[:, 1:] != expected_other, axis=1)
        what = f"'{STA_CELL}' must be the state index for a cell and 0 for a special state"
    else:
        bad = np.zeros(S, dtype=bool)
        bad[n_cells:] = np.any(values[n_cells:, 1:] != 0, axis=1)
        what = "a special state must have all grid indices 0"
    if bad.any():
        i = int(np.flatnonzero(select)[int(np.argmax(bad))])
        raise ImdpError(f"{where}: line {lines.number(i)}: {what}: {lines.text(i)[:100]!r}")
    return values[:, 0], dim, values[:, 1:]


def _read_cells(path: Path, n_cells: int) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray, np.ndarray]:
    """(origin or None, unit or None, lower, upper) from a ``base.cells.csv`` written by :func:`write_prism`."""
    where = str(path)
    lines = TextLines(read_bytes(path, "cell boxes"))
    text = [lines.text(i).strip() if i < len(lines) else "" for i in range(4)]
    words = text[0].split()
    if len(words) != 4 or words[:3] != ["#", "dkl2prism", "cells"] or not words[3].isdigit():
        raise ImdpError(f"{where}: line 1: expected '# dkl2prism cells {CELLS_VERSION}', got {text[0][:100]!r}")
    if int(words[3]) > CELLS_VERSION:
        raise ImdpError(f"{where}: line 1: written by a newer dkl2prism (cells format {words[3]}, this one reads up "
                        f"to {CELLS_VERSION}); upgrade dkl2prism")
    names = [w.strip() for w in text[3].split(",")]
    n = (len(names) - 1) // 2
    if n < 1 or names != [STA_CELL] + [f"x{d + 1}_{side}" for d in range(n) for side in ("lo", "hi")]:
        raise ImdpError(f"{where}: line 4: expected the column names 'cell,x1_lo,x1_hi,...', got {text[3][:100]!r}")
    grid: list[np.ndarray | None] = []
    for k, key in ((1, "origin"), (2, "unit")):
        if text[k] == f"# {key} none":
            grid.append(None)
            continue
        parts = [w.strip() for w in text[k].split(",")]
        try:
            values = np.array([float(w) for w in parts[1:]], dtype=np.float64)
        except ValueError:
            values = np.zeros(0)
        if parts[0] != f"# {key}" or values.shape != (n,) or not np.isfinite(values).all() or \
                (key == "unit" and np.any(values <= 0)):
            raise ImdpError(f"{where}: line {k + 1}: expected '# {key},v_1,...,v_{n}' ({n} finite numbers"
                            f"{', all > 0' if key == 'unit' else ''}) or '# {key} none', got {text[k][:100]!r}")
        grid.append(values)
    if (grid[0] is None) != (grid[1] is None):
        raise ImdpError(f"{where}: lines 2-3: give both origin and unit, or neither")
    select = np.ones(len(lines), dtype=bool)
    select[:4] = False
    select &= lines.first_chars() != 0
    if int(select.sum()) != n_cells:
        raise ImdpError(f"{where}: {int(select.sum())} box lines, but the .sta file has {n_cells} cells")
    fields, _ = parse_selected(lines, select, b"", [1 + 2 * n], where, b",", 2 * n, leading_ints=1)
    ids = fields[:, 0].astype(np.int64)
    if not np.array_equal(ids, np.arange(n_cells)):
        i = int(np.argmax(ids != np.arange(n_cells)))
        raise ImdpError(f"{where}: line {lines.number(int(np.flatnonzero(select)[i]))}: expected cell {i} "
                        "(cells listed 0, 1, ... in order)")
    box = fields[:, 1:].reshape(n_cells, n, 2)
    lower, upper = np.ascontiguousarray(box[:, :, 0]), np.ascontiguousarray(box[:, :, 1])
    bad = ~(np.isfinite(lower) & np.isfinite(upper)).all(axis=1) | np.any(upper <= lower, axis=1)
    if bad.any():
        i = int(np.flatnonzero(select)[int(np.argmax(bad))])
        raise ImdpError(f"{where}: line {lines.number(i)}: a box needs finite edges with lower < upper: "
                        f"{lines.text(i)[:100]!r}")
    return grid[0], grid[1], lower, upper


def _cell_boxes(sta_path: Path, n_cells: int, dim: int | None, index: np.ndarray,
                grid: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The cells' boxes: from the sidecar (checked against the .sta grid indices), else from ``grid``."""
    path = cells_path(sta_path)
    k_lo, k_hi = index[:n_cells, 0::2], index[:n_cells, 1::2]
    if not path.exists():
        if dim is None or grid is None:
            return None, None
        given_origin, given_unit = (np.asarray(g, dtype=np.float64).reshape(-1) for g in grid)
        if given_origin.shape != (dim,) or given_unit.shape != (dim,):
            raise ImdpError(f"grid=(origin, unit) needs {dim} numbers each for {sta_path}, got "
                            f"{given_origin.shape[0]} and {given_unit.shape[0]}")
        return given_origin + k_lo * given_unit, given_origin + k_hi * given_unit
    origin, unit, lower, upper = _read_cells(path, n_cells)
    if dim is None:
        return lower, upper
    if origin is None or unit is None or lower.shape[1] != dim:
        raise ImdpError(f"{path} does not belong to {sta_path}: the .sta has grid indices in {dim} dimensions, the "
                        f"sidecar {'no grid' if origin is None else f'{lower.shape[1]} dimensions'}; export both again")
    edges = grid_indices(lower, upper, origin, unit)
    bad = np.ones(n_cells, dtype=bool) if edges is None else \
        np.any((edges[0] != k_lo) | (edges[1] != k_hi), axis=1)
    if bad.any():
        c = int(np.argmax(bad))
        raise ImdpError(f"{path}: line {c + 5}: the box of cell {c} is not at the grid indices of state {c} in "
                        f"{sta_path}; the files come from different exports: export both again")
    return lower, upper


def _read_lab(path: Path, S: int) -> tuple[list[str], list[list[int]]]:
    """(label names, states of each label)."""
    where = str(path)
    text = read_bytes(path, "PRISM .lab").decode("utf-8", errors="replace")
    rows = text.splitlines()
    head = rows[0] if rows else ""
    pairs = LAB_HEAD_RE.findall(head)
    if not pairs or LAB_HEAD_RE.sub("", head).strip():
        raise ImdpError(f"{where}: line 1: expected '0=\"init\" 1=\"deadlock\" 2=\"...\"', got {head[:100]!r}")
    if [int(i) for i, _ in pairs] != list(range(len(pairs))):
        raise ImdpError(f"{where}: line 1: label indices must be 0, 1, 2, ... in order")
    names = [n for _, n in pairs]
    if names[:2] != ["init", "deadlock"]:
        raise ImdpError(f"{where}: line 1: the first two labels must be \"init\" and \"deadlock\", got {names[:2]}")
    members: list[list[int]] = [[] for _ in names]
    last = -1
    for number, row in enumerate(rows[1:], start=2):
        if not row.strip():
            continue
        state, sep, rest = row.partition(":")
        try:
            s = int(state)
            idx = [int(w) for w in rest.split()]
        except ValueError:
            s, idx = -1, []
        if not sep or s < 0 or s >= S or s <= last or any(not 0 <= i < len(names) for i in idx):
            raise ImdpError(f"{where}: line {number}: expected 's: i j ...' with states ascending below {S} and "
                            f"label indices below {len(names)}, got {row[:100]!r}")
        last = s
        for i in idx:
            members[i].append(s)
    return names, members


def read_prism(base_path: str | os.PathLike[str], action_names: tuple[str, ...] | None = None,
               grid: tuple[np.ndarray, np.ndarray] | None = None) -> IMDP:
    """Read ``base.tra``/``base.lab``/``base.sta`` (and ``base.cells.csv`` if present) written by
    :func:`write_prism` into an :class:`IMDP`.

    ``grid=(origin, unit)``: used only without the sidecar, to turn the ``.sta`` grid indices into
    boxes ``origin + index * unit``. Errors name the file and line; rows whose intervals admit no
    distribution are named by (state, action) by the IMDP constructor.
    """
    tra_path, lab_path, sta_path = prism_paths(base_path)
    where = str(tra_path)
    lines = TextLines(read_bytes(tra_path, "PRISM .tra"))
    S, R, E = _header_ints(lines, 3, where)
    select = np.ones(len(lines), dtype=bool)
    select[0] = False
    select &= lines.first_chars() != 0
    if int(select.sum()) != E:
        raise ImdpError(f"{where}: line 1 declares {E} transitions, the file has {int(select.sum())}")
    fields, names_field = parse_selected(lines, select, b"[,]", [3, 1, 1, 1], where, trailing_name=True,
                                         leading_ints=3)
    assert names_field is not None
    src = integer_column(lines, select, fields[:, 0], "source state", where)
    choice = integer_column(lines, select, fields[:, 1], "choice", where)
    col = integer_column(lines, select, fields[:, 2], "successor", where)
    lo, hi = np.ascontiguousarray(fields[:, 3]), np.ascontiguousarray(fields[:, 4])
    act = names_field
    line_of = np.flatnonzero(select)

    def fail_at(e: int, msg: str) -> ImdpError:
        i = int(line_of[e])
        return ImdpError(f"{where}: line {lines.number(i)}: {msg}: {lines.text(i)[:100]!r}")

    # rows: a new row starts where (src, choice) changes; sources ascending, choices 0, 1, ... per source
    if E:
        new_row = np.ones(E, dtype=bool)
        new_row[1:] = (src[1:] != src[:-1]) | (choice[1:] != choice[:-1])
        bad = np.zeros(E, dtype=bool)
        bad[1:] = src[1:] < src[:-1]
        if (src < 0).any() or (src >= S).any() or bad.any():
            e = int(np.argmax(bad | (src < 0) | (src >= S)))
            raise fail_at(e, f"source states must be ascending in 0..{S - 1}")
        starts = np.flatnonzero(new_row)
        row_src = src[starts]
        first_of_state = np.ones(len(starts), dtype=bool)
        first_of_state[1:] = row_src[1:] != row_src[:-1]
        # expected choice number = position of the row within its state
        group_start = np.maximum.accumulate(np.where(first_of_state, np.arange(len(starts)), 0))
        want = np.arange(len(starts)) - group_start
        if np.any(choice[starts] != want):
            k = int(np.argmax(choice[starts] != want))
            raise fail_at(int(starts[k]), f"expected choice {want[k]} (choices numbered 0, 1, ... per state)")
        row_of = np.cumsum(new_row) - 1
        same = act == act[starts][row_of]
        if not same.all():
            raise fail_at(int(np.argmax(~same)), "all transitions of one choice must carry the same action")
    else:
        starts = np.zeros(0, dtype=np.int64)
        row_src = starts
    if len(starts) != R:
        raise ImdpError(f"{where}: line 1 declares {R} choices, the file has {len(starts)}")
    row_names = [a.decode("utf-8", errors="replace") for a in act[starts].tolist()]
    if action_names is None:
        action_names = tuple(dict.fromkeys(n for n in row_names if n != SINK_NAME))
    index = {n: a for a, n in enumerate(action_names)}
    index[SINK_NAME] = SINK_ACTION
    unknown = [k for k, n in enumerate(row_names) if n not in index]
    if unknown:
        raise fail_at(int(starts[unknown[0]]), f"action {row_names[unknown[0]]!r} is not one of {list(action_names)}")
    row_action = np.array([index[n] for n in row_names], dtype=np.int64)
    row_ptr = np.append(starts, E)
    row_group = np.concatenate(([0], np.cumsum(np.bincount(row_src, minlength=S))))

    special_kind, dim, sta_values = _read_sta(sta_path, S)
    specials = np.flatnonzero(special_kind != 0)
    n_cells = int(specials[0]) if len(specials) else S
    if not np.array_equal(specials, np.arange(n_cells, S)) or \
            not np.array_equal(special_kind[specials], np.arange(1, len(specials) + 1)):
        raise ImdpError(f"{sta_path}: special states must come after the cells, numbered "
                        f"{STA_SPECIAL}=1, 2, ... in order")
    names, members = _read_lab(lab_path, S)
    n_special = len(specials)
    if len(names) < 2 + n_special:
        raise ImdpError(f"{lab_path}: line 1: {n_special} special states need {n_special} special labels at the end")
    special_names = names[len(names) - n_special :]
    propositions = tuple(names[2 : len(names) - n_special])
    cells = list(range(n_cells))
    if members[0] != cells or members[1]:
        raise ImdpError(f"{lab_path}: \"init\" must label exactly the cells 0..{n_cells - 1} and \"deadlock\" no "
                        "state (as dkl2prism writes them)")
    for k, name in enumerate(special_names):
        if members[len(names) - n_special + k] != [int(specials[k])]:
            raise ImdpError(f"{lab_path}: special label {name!r} must label exactly state {int(specials[k])}")
    lower, upper = _cell_boxes(sta_path, n_cells, dim, sta_values, grid)
    return IMDP(
        n_states=S, action_names=tuple(action_names), row_group=row_group, row_action=row_action, row_ptr=row_ptr,
        col=col, lo=lo, hi=hi, propositions=propositions,
        labels=tuple(np.array(members[2 + k], dtype=np.int64) for k in range(len(propositions))),
        n_cells=n_cells, special_states={name: int(specials[k]) for k, name in enumerate(special_names)},
        cell_lower=lower, cell_upper=upper,
    )
