"""The IMDP in PRISM's explicit format (PRISM ≥ 4.8 interval MDPs): ``base.tra``, ``base.lab``, ``base.sta``.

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
- ``base.sta``: first line ``(special,x1_lo,x1_hi,x2_lo,x2_hi,...)``, then ``i:(k,lo_1,hi_1,...)``:
  a cell has ``special`` = 0 and its box; the k-th special state (k = 1, 2, … in state order) has
  ``special`` = k and all bounds 0. Its name is the k-th special label of ``base.lab``. An IMDP
  without boxes writes ``(special)`` only.

PRISM's model checker refuses lower bounds equal to 0 (see design/storm.md); the files are written as
they are. :func:`read_prism` rebuilds the identical IMDP from the three files; the action order is
that of first appearance in ``base.tra`` unless ``action_names`` is given (pass the system's names to
keep actions that no row uses, or a different order).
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
    _esc,
    _obj,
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
LAB_HEAD_RE = re.compile(r'(\d+)="([^"]*)"')


def prism_paths(base_path: str | os.PathLike[str]) -> tuple[Path, Path, Path]:
    """(base.tra, base.lab, base.sta) for a base path given with or without one of these suffixes."""
    base = Path(base_path)
    if base.suffix in (".tra", ".lab", ".sta"):
        base = base.with_suffix("")
    return base.with_name(base.name + ".tra"), base.with_name(base.name + ".lab"), base.with_name(base.name + ".sta")


def _special_order(imdp: IMDP) -> list[tuple[str, int]]:
    return sorted(imdp.special_states.items(), key=lambda kv: kv[1])


def _write_tra(imdp: IMDP, path: Path) -> None:
    row_state = imdp.row_state
    choice = np.arange(imdp.n_rows) - imdp.row_group[row_state]
    names = _obj([_esc(imdp.action_name(a)) for a in range(-1, len(imdp.action_names))])
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as f:
        f.write(f"{imdp.n_states} {imdp.n_rows} {imdp.n_transitions}\n")
        for r0, r1 in row_chunks(imdp.row_ptr, imdp.n_rows):
            # per row: 'src choice ' + '%d [lo,hi] ' + name, repeated once per successor
            head = (row_state[r0:r1].astype(str).astype(object) + " " + choice[r0:r1].astype(str).astype(object)
                    + (" %d [" + FLOAT_FMT + "," + FLOAT_FMT + "] ") + names[imdp.row_action[r0:r1] + 1] + "\n")
            template = "".join((head * np.diff(imdp.row_ptr[r0 : r1 + 1])).tolist())
            e0, e1 = int(imdp.row_ptr[r0]), int(imdp.row_ptr[r1])
            f.write(template % interleave(imdp.col[e0:e1], imdp.lo[e0:e1], imdp.hi[e0:e1]))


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


def _write_sta(imdp: IMDP, path: Path) -> None:
    n = 0 if imdp.cell_lower is None else int(imdp.cell_lower.shape[1])
    head = "(" + ",".join([STA_SPECIAL] + [f"x{d + 1}_{side}" for d in range(n) for side in ("lo", "hi")]) + ")\n"
    special = _special_order(imdp)
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as f:
        f.write(head)
        if n and imdp.cell_lower is not None and imdp.cell_upper is not None:
            step = 50_000
            for c0 in range(0, imdp.n_cells, step):
                c1 = min(imdp.n_cells, c0 + step)
                f.write(format_boxes("%d:(0", ",", ")", np.arange(c0, c1), imdp.cell_lower[c0:c1],
                                     imdp.cell_upper[c0:c1]))
        else:
            f.write(("%d:(0)\n" * imdp.n_cells) % tuple(range(imdp.n_cells)))
        zeros = ",0" * (2 * n)
        for k, (_, s) in enumerate(special):
            f.write(f"{s}:({k + 1}{zeros})\n")


def write_prism(imdp: IMDP, base_path: str | os.PathLike[str]) -> tuple[Path, Path, Path]:
    """Write ``base.tra``, ``base.lab`` and ``base.sta`` (each atomically). Returns the three paths."""
    check_file_names(imdp)
    if sorted(imdp.special_states.values()) != list(range(imdp.n_cells, imdp.n_states)):
        raise ImdpError("PRISM export needs every state after the cells to be a named special state "
                        f"(states {imdp.n_cells}..{imdp.n_states - 1}), got {imdp.special_states}")
    tra, lab, sta = prism_paths(base_path)
    _write_tra(imdp, tra)
    _write_lab(imdp, lab)
    _write_sta(imdp, sta)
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


def _read_sta(path: Path, S: int) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    where = str(path)
    lines = TextLines(read_bytes(path, "PRISM .sta"))
    head = lines.text(0).strip() if len(lines) else ""
    if not (head.startswith("(") and head.endswith(")")):
        raise ImdpError(f"{where}: line 1: expected the variable names '({STA_SPECIAL},x1_lo,x1_hi,...)', got "
                        f"{head[:100]!r}")
    names = [v.strip() for v in head[1:-1].split(",")]
    n = (len(names) - 1) // 2
    expected = [STA_SPECIAL] + [f"x{d + 1}_{side}" for d in range(n) for side in ("lo", "hi")]
    if names != expected:
        raise ImdpError(f"{where}: line 1: variables {names} are not dkl2prism's ({','.join(expected[:5])},...)")
    select = np.ones(len(lines), dtype=bool)
    select[0] = False
    select &= lines.first_chars() != 0  # skip blank lines
    if int(select.sum()) != S:
        raise ImdpError(f"{where}: {int(select.sum())} state lines, but the .tra file declares {S} states")
    fields, _ = parse_selected(lines, select, b":()", [1, 0, 1 + 2 * n, 0], where, b",", 2 * n, leading_ints=2)
    ids = integer_column(lines, select, fields[:, 0], "state index", where)
    if not np.array_equal(ids, np.arange(S)):
        i = int(np.argmax(ids != np.arange(S)))
        raise ImdpError(f"{where}: line {lines.number(int(np.flatnonzero(select)[i]))}: expected state {i} "
                        "(states listed 0, 1, ... in order)")
    special = integer_column(lines, select, fields[:, 1], f"'{STA_SPECIAL}' value", where)
    if not n:
        return special, None, None
    values = fields[:, 2:].reshape(S, n, 2)
    return special, values[:, :, 0], values[:, :, 1]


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


def read_prism(base_path: str | os.PathLike[str], action_names: tuple[str, ...] | None = None) -> IMDP:
    """Read ``base.tra``/``base.lab``/``base.sta`` written by :func:`write_prism` into an :class:`IMDP`.

    Errors name the file and line; rows whose intervals admit no distribution are named by
    (state, action) by the IMDP constructor.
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

    special_kind, lower, upper = _read_sta(sta_path, S)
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
    return IMDP(
        n_states=S, action_names=tuple(action_names), row_group=row_group, row_action=row_action, row_ptr=row_ptr,
        col=col, lo=lo, hi=hi, propositions=propositions,
        labels=tuple(np.array(members[2 + k], dtype=np.int64) for k in range(len(propositions))),
        n_cells=n_cells, special_states={name: int(specials[k]) for k, name in enumerate(special_names)},
        cell_lower=None if lower is None else np.ascontiguousarray(lower[:n_cells]),
        cell_upper=None if upper is None else np.ascontiguousarray(upper[:n_cells]),
    )
