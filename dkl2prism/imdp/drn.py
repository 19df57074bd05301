"""The IMDP in Storm's explicit DRN format (``@value_type: double-interval``): writer and reader.

What a file written by :func:`write_drn` contains (the README can copy this):

- Storm's header: ``@type: MDP``, ``@value_type: double-interval``, empty ``@parameters`` and
  ``@reward_models``, ``@nr_states``, ``@nr_choices``, then ``@model``.
- One block per state, states in index order::

      state 7 init goal
      \\taction a1
      \\t\\t3 : [0.012, 0.034000000000000002]
      \\t\\t9 : [0.94999999999999996, 0.98999999999999999]

  Every number is written with 17 significant digits (``%.17g``), which identifies a double
  uniquely: reading the file back (ours or Storm's parser) gives bit-identical bounds.
- **Actions**: a row is named by ``IMDP.action_name(a)``: the system's action names, and ``sink`` for
  the single ``[1, 1]`` self-loop of an absorbing state. ``sink`` and Storm's ``__NOLABEL__`` cannot
  be action names; names may not contain white space, quotes, brackets, commas or colons.
- **State labels**: ``init`` on every cell state (0 .. n_cells-1: each cell is a possible initial
  state, and Storm requires an ``init`` label); each proposition on the states of ``imdp.labels``;
  each special state carries its own name (``outside`` = left X, ``truncated`` = the lump of
  successors dropped by truncation, …), so a property can say ``F "outside"``. Hence ``init``,
  ``deadlock`` and the special-state names cannot be propositions; labels must be identifiers
  (``[A-Za-z_][A-Za-z0-9_]*``).
- **What Storm does not read** sits in ``//#`` comment lines at the top (Storm skips ``//`` lines):
  the format version, the number of cells, the action and proposition names in index order, the
  special states and, one ``//#box i lo_1 hi_1 ... lo_n hi_n`` line per cell, the cells' boxes. With
  them :func:`read_drn` rebuilds the identical IMDP. A DRN file without them (e.g. exported by
  Storm) is read with every state a cell, actions and propositions in order of first appearance
  and the ``init`` label dropped.

Speed: the text is produced by vectorised numpy code, byte-identical to ``'%.17g'``/``'%d'``
(dkl2prism/imdp/textformat.py; no Python statement per transition; figures in
benchmarks/results/export_speed.json) and read back by vectorised byte scans (tests/imdp/test_drn.py).
"""

from __future__ import annotations

import contextlib
import os
import re
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from dkl2prism.errors import ImdpError
from dkl2prism.imdp import textformat as tf
from dkl2prism.imdp.model import IMDP, SINK_ACTION
from dkl2prism.io.atomic import atomic_path

DRN_META_VERSION = 1  # version of the //# metadata block; bump when its meaning changes
SINK_NAME = "sink"
RESERVED_ACTIONS = frozenset({SINK_NAME, "__NOLABEL__"})
RESERVED_LABELS = frozenset({"init", "deadlock"})
LABEL_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
ACTION_FORBIDDEN = re.compile(r"[\s\"'\[\],:]")
CHUNK_ENTRIES = 250_000  # transitions formatted or parsed per chunk (bounds memory, not speed)
FLOAT_FMT = "%.17g"

# ---------------------------------------------------------------------------------------------------
# Names
# ---------------------------------------------------------------------------------------------------


def check_file_names(imdp: IMDP) -> None:
    """Raise ImdpError if a name cannot be written to DRN/PRISM files and read back unambiguously."""
    for a, name in enumerate(imdp.action_names):
        if not name or ACTION_FORBIDDEN.search(name) or not name.isprintable():
            raise ImdpError(
                f"action {a} is named {name!r}: action names in model files must be non-empty and contain no "
                "white space, quotes, brackets, commas or colons; rename the action in the system"
            )
        if name in RESERVED_ACTIONS:
            raise ImdpError(f"action {a} is named {name!r}, which is reserved ({SINK_NAME!r} marks absorbing "
                            "self-loops); rename the action in the system")
    if len(set(imdp.action_names)) != len(imdp.action_names):
        raise ImdpError(f"action names must be distinct, got {list(imdp.action_names)}")
    specials = set(imdp.special_states)
    for kind, names in (("proposition", imdp.propositions), ("special state", tuple(imdp.special_states))):
        for name in names:
            if not LABEL_RE.match(name):
                raise ImdpError(f"{kind} {name!r} cannot be a state label: use letters, digits and '_' only, "
                                "starting with a letter or '_'")
            if name in RESERVED_LABELS:
                raise ImdpError(f"{kind} {name!r} is a reserved label name ({sorted(RESERVED_LABELS)}); rename it")
    if len(set(imdp.propositions)) != len(imdp.propositions):
        raise ImdpError(f"proposition names must be distinct, got {list(imdp.propositions)}")
    clash = specials.intersection(imdp.propositions)
    if clash:
        raise ImdpError(f"{sorted(clash)} is both a proposition and a special state; rename one of them")
    for name, s in imdp.special_states.items():
        if not imdp.n_cells <= s < imdp.n_states:
            raise ImdpError(f"special state {name!r} has index {s}, outside the special range "
                            f"{imdp.n_cells}..{imdp.n_states - 1}")
    if len(set(imdp.special_states.values())) != len(imdp.special_states):
        raise ImdpError("two special states share one index")
    if imdp.cell_lower is not None:
        if imdp.cell_upper is None or imdp.cell_lower.shape != imdp.cell_upper.shape \
                or imdp.cell_lower.ndim != 2 or imdp.cell_lower.shape[0] != imdp.n_cells:
            raise ImdpError(f"cell_lower/cell_upper must both have shape (n_cells={imdp.n_cells}, n)")


def _esc(text: str) -> str:
    return text.replace("%", "%%")  # literal text inside a %-format template


def _obj(strings: Sequence[str] | np.ndarray) -> np.ndarray:
    out = np.empty(len(strings), dtype=object)
    out[:] = list(strings)
    return out


def state_label_strings(imdp: IMDP, with_init: bool) -> np.ndarray:
    """(n_states,) object array: ' init goal outside'-style label suffixes, vectorised over states."""
    labels = np.full(imdp.n_states, "", dtype=object)
    if with_init:
        labels[: imdp.n_cells] = " init"
    for p, states in zip(imdp.propositions, imdp.labels):
        labels[states] = labels[states] + (" " + p)
    for name, s in sorted(imdp.special_states.items(), key=lambda kv: kv[1]):
        labels[s] = labels[s] + " " + name
    return labels


def row_chunks(row_ptr: np.ndarray, n_rows: int, per_chunk: int = CHUNK_ENTRIES) -> Iterator[tuple[int, int]]:
    """Consecutive row ranges [r0, r1) holding about ``per_chunk`` transitions each."""
    r0 = 0
    while r0 < n_rows:
        r1 = int(np.searchsorted(row_ptr, row_ptr[r0] + per_chunk, side="right")) - 1
        r1 = min(max(r1, r0 + 1), n_rows)
        yield r0, r1
        r0 = r1


def interleave(*columns: np.ndarray) -> tuple[object, ...]:
    """Flatten columns row by row into one tuple of Python scalars, the argument of one big %-format."""
    flat: list[object] = [None] * (len(columns[0]) * len(columns))
    for j, c in enumerate(columns):
        flat[j :: len(columns)] = c.tolist()
    return tuple(flat)


def format_box_bytes(start: bytes, after_id: bytes, sep: bytes, close: bytes, ids: np.ndarray, lower: np.ndarray,
                     upper: np.ndarray) -> bytes:
    """Lines ``start i after_id sep lo_1 sep hi_1 ... close`` with ``%.17g`` floats, vectorised (textformat)."""
    fields: list[tf.Field] = [start, tf.ints(np.asarray(ids)), after_id]
    for d in range(lower.shape[1]):
        fields += [sep, tf.floats(lower[:, d]), sep, tf.floats(upper[:, d])]
    fields.append(close + b"\n")
    return bytes(tf.Lines(len(ids), [f for f in fields if not isinstance(f, bytes) or f]).tobytes())


def format_boxes(start: str, sep: str, close: str, ids: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> str:
    """Lines ``start % i``, then ``sep lo_1 sep hi_1 ... close`` with 17-digit floats.

    ``start`` holds the one ``%d`` of the cell index (e.g. ``"//#box %d"`` or ``"%d:(0"``)."""
    before, mark, after = start.partition("%d")
    if not mark or "%" in before + after or len(ids) == 0 or np.min(ids) < 0:  # not that layout: %-format
        template = start + (sep + FLOAT_FMT) * (2 * lower.shape[1]) + close + "\n"
        cols: list[np.ndarray] = [ids]
        for d in range(lower.shape[1]):
            cols += [lower[:, d], upper[:, d]]
        return (template * len(ids)) % interleave(*cols)
    return format_box_bytes(before.encode(), after.encode(), sep.encode(), close.encode(), ids, lower,
                            upper).decode("utf-8")


# ---------------------------------------------------------------------------------------------------
# Writer
# ---------------------------------------------------------------------------------------------------


def _drn_header(imdp: IMDP) -> str:
    lines = [
        "// Interval MDP written by dkl2prism (Storm DRN, value type double-interval).",
        "// Lines starting with '//#' are dkl2prism's own metadata; Storm skips them as comments.",
        f"//# dkl2prism-imdp {DRN_META_VERSION}",
        f"//# cells {imdp.n_cells}",
        "//# actions " + " ".join(imdp.action_names),
        "//# propositions " + " ".join(imdp.propositions),
    ]
    lines += [f"//# special {name} {s}" for name, s in sorted(imdp.special_states.items(), key=lambda kv: kv[1])]
    dim = 0 if imdp.cell_lower is None else int(imdp.cell_lower.shape[1])
    lines.append(f"//# dim {dim}")
    return "\n".join(lines) + "\n"


def _drn_model_header(imdp: IMDP) -> str:
    return (
        "@type: MDP\n@value_type: double-interval\n@parameters\n\n@reward_models\n\n"
        f"@nr_states\n{imdp.n_states}\n@nr_choices\n{imdp.n_rows}\n@model\n"
    )


def _drn_rows_text(imdp: IMDP, r0: int, r1: int, state_lines: np.ndarray, action_lines: np.ndarray) -> str:
    """The DRN text of rows r0..r1-1 (compatibility wrapper of :func:`textformat.drn_rows`).

    ``state_lines``: (n_states,) 'state i labels\\n' strings; ``action_lines``: '\\taction NAME\\n' for
    the sink row then each action, with '%' doubled (as the former %-template writer took them)."""
    states = np.searchsorted(imdp.row_group, np.arange(r0, r1), side="right") - 1
    used = np.unique(states)  # only the states of these rows are converted
    table = tf.Table.of([str(t) for t in state_lines[used].tolist()])
    full = np.zeros((imdp.n_states, table.text.shape[1]), dtype=np.uint8)
    full[used] = table.text
    length = np.zeros(imdp.n_states, dtype=np.int64)
    length[used] = table.length
    actions = tf.Table.of([str(t).replace("%%", "%") for t in action_lines.tolist()])
    return tf.drn_rows(imdp, r0, r1, tf.Table(full, length), actions).decode("utf-8")


def write_drn(imdp: IMDP, path: str | os.PathLike[str], tra_path: str | os.PathLike[str] | None = None) -> Path:
    """Write ``imdp`` to ``path`` in Storm's DRN format (atomically). Returns the path.

    Storm reads it with ``stormpy.build_model_from_drn[stormpy.Interval](path, options=opts)``
    (``opts.build_choice_labeling = True`` keeps the action names). See the module docstring for the
    naming of labels, actions and special states. With ``tra_path``, the PRISM ``.tra`` file of
    :func:`dkl2prism.imdp.prism.write_prism` is written in the same pass (each bound is formatted
    once for both files); the caller writes the ``.lab`` and ``.sta`` files.
    """
    check_file_names(imdp)
    path = Path(path)
    states = tf.drn_state_table(imdp, state_label_strings(imdp, with_init=True))
    actions = tf.drn_action_table(imdp)
    ends = tf.tra_action_table(imdp)
    with contextlib.ExitStack() as stack:
        tmp = stack.enter_context(atomic_path(path))
        f = stack.enter_context(open(tmp, "wb"))
        g = None
        if tra_path is not None:
            g = stack.enter_context(open(stack.enter_context(atomic_path(Path(tra_path))), "wb"))
            g.write(f"{imdp.n_states} {imdp.n_rows} {imdp.n_transitions}\n".encode())
        f.write(_drn_header(imdp).encode("utf-8"))
        if imdp.cell_lower is not None and imdp.cell_upper is not None:
            for c0 in range(0, imdp.n_cells, tf.WRITE_CHUNK // 4):
                c1 = min(imdp.n_cells, c0 + tf.WRITE_CHUNK // 4)
                f.write(format_box_bytes(b"//#box ", b"", b" ", b"", np.arange(c0, c1), imdp.cell_lower[c0:c1],
                                         imdp.cell_upper[c0:c1]))
        f.write(_drn_model_header(imdp).encode("utf-8"))
        for r0, r1 in row_chunks(imdp.row_ptr, imdp.n_rows, tf.WRITE_CHUNK):
            nums = tf.RowFloats.of(imdp, r0, r1)  # each bound formatted once for both files
            f.write(tf.drn_rows(imdp, r0, r1, states, actions, nums))
            if g is not None:
                g.write(tf.tra_rows(imdp, r0, r1, ends, nums))
    return path


def write_drn_and_prism(imdp: IMDP, drn_path: str | os.PathLike[str],
                        base_path: str | os.PathLike[str]) -> tuple[Path, ...]:
    """:func:`write_drn` and :func:`dkl2prism.imdp.prism.write_prism` with one pass over the transitions:
    each bound is formatted once for the DRN and the .tra file. The same bytes as the two calls.
    Returns the paths (the DRN's first, then write_prism's)."""
    from dkl2prism.imdp import prism

    return (Path(drn_path), *prism.write_prism(imdp, base_path, drn_path=drn_path))


# ---------------------------------------------------------------------------------------------------
# Vectorised parsing of numeric lines (shared with the PRISM reader)
# ---------------------------------------------------------------------------------------------------


class LineError(Exception):
    """A malformed line inside a parsed block: ``index`` counts lines from the block's start."""

    def __init__(self, index: int, reason: str) -> None:
        super().__init__(reason)
        self.index = index
        self.reason = reason


def _blank_table(punctuation: bytes) -> np.ndarray:
    table = np.arange(256, dtype=np.uint8)
    for ch in punctuation + b"\t\r\v\f":
        table[ch] = ord(" ")
    return table


def _per_line_count(indicator: np.ndarray, nl: np.ndarray) -> np.ndarray:
    # line of each hit = how many newlines precede it (searchsorted beats a cumsum over every byte 10x)
    return np.bincount(np.searchsorted(nl, np.flatnonzero(indicator)), minlength=len(nl))


def parse_fields(block: np.ndarray, punctuation: bytes, pattern: Sequence[int], separator: bytes = b"",
                 n_separators: int = 0, trailing_name: bool = False,
                 leading_ints: int = 0) -> tuple[np.ndarray, np.ndarray | None]:
    """Parse lines ``f f <p1> f <p2> f ...`` into numbers, checking the layout with whole-array scans.

    ``block``: uint8 bytes of L lines, each ending in ``\\n``. ``punctuation``: characters that occur
    exactly once per line, in this order (b":[,]" for ``j : [lo, hi]``). ``pattern[k]``: how many
    white-space separated fields lie between punctuation k-1 and k (len(punctuation)+1 entries).
    ``separator`` (e.g. b","): counts as white space but must occur ``n_separators`` times per line.
    ``trailing_name``: the last field is a name, returned as bytes, not parsed as a number.
    ``leading_ints``: the first fields are non-negative integers (indices), read digit by digit with
    array arithmetic (exact, and 3x faster than the decimal float reader); returned as float64 columns.
    Returns ((L, T) float64 numbers, (L,) names or None); a violation raises :class:`LineError` at
    the first bad line. Numbers are parsed by numpy's correctly rounded decimal reader.
    """
    nl = np.flatnonzero(block == 10)
    L = len(nl)
    marks = []
    for ch in punctuation:
        where_ch = block == ch
        count = _per_line_count(where_ch, nl)
        if np.any(count != 1):
            i = int(np.argmax(count != 1))
            raise LineError(i, f"expected exactly one '{chr(ch)}', found {count[i]}")
        marks.append(np.flatnonzero(where_ch))  # one per line, so in line order
    for k in range(1, len(marks)):
        bad = marks[k] < marks[k - 1]
        if bad.any():
            i = int(np.argmax(bad))
            raise LineError(i, f"'{chr(punctuation[k])}' comes before '{chr(punctuation[k - 1])}'")
    if separator:
        count = _per_line_count(block == separator[0], nl)
        if np.any(count != n_separators):
            i = int(np.argmax(count != n_separators))
            raise LineError(i, f"expected {n_separators} '{separator.decode()}', found {count[i]}")
    blanked = _blank_table(punctuation + separator)[block]
    filled = blanked > ord(" ")  # a field character; blanks and the newline separate fields
    starts = filled.copy()
    starts[1:] &= ~filled[:-1]
    field_at = np.flatnonzero(starts)
    field_line = np.searchsorted(nl, field_at)
    T = int(sum(pattern))
    count = np.bincount(field_line, minlength=L)
    if np.any(count != T):
        i = int(np.argmax(count != T))
        raise LineError(i, f"expected {T} fields, found {count[i]}")
    # the segment of a field = how many punctuation marks of its line precede it
    segment = np.zeros(field_at.shape, dtype=np.int64)
    for pos in marks:
        segment += field_at > pos[field_line]
    bad_line = np.any(segment.reshape(L, T) != np.repeat(np.arange(len(pattern)), pattern), axis=1)
    if bad_line.any():
        raise LineError(int(np.argmax(bad_line)), f"fields are not where the format puts them (counts per gap "
                                                  f"between '{punctuation.decode()}' must be {list(pattern)})")
    names = None
    if trailing_name:
        first = field_at.reshape(L, T)[:, -1]  # start of each line's last field
        width = int((nl - first).max()) if L else 1
        idx = np.minimum(first[:, None] + np.arange(width), len(block) - 1)
        inside = idx < nl[:, None]
        window = np.where(filled[idx] & inside, blanked[idx], 0).astype(np.uint8)
        names = np.ascontiguousarray(window).view(f"S{width}").ravel()
        blanked[idx[inside]] = ord(" ")  # the names are not numbers: blank them out of the numeric text
        T -= 1
    if leading_ints:
        field_end = np.flatnonzero(filled & ~np.append(filled[1:], False))  # last byte of each field
        length = (field_end - field_at).reshape(L, -1) + 1
    ints = [_digits(blanked, field_at.reshape(L, -1)[:, j], length[:, j]) for j in range(leading_ints)]
    T -= leading_ints
    text = blanked.tobytes()
    values: np.ndarray = np.zeros(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numpy warns when it stops at a bad number: we check the count
        try:
            if T:
                values = np.fromstring(text, dtype=np.float64, sep=" ")
        except ValueError:
            pass
    if values.size != L * T:
        for k, tok in enumerate(text.split()):
            try:
                float(tok)
            except ValueError:
                raise LineError(k // max(T, 1), f"{tok.decode(errors='replace')!r} is not a number") from None
        raise LineError(0, "could not parse the numbers")
    table = values.reshape(L, T)
    if ints:
        table = np.concatenate([np.stack(ints, axis=1).astype(np.float64), table], axis=1)
    return table, names


def _digits(blanked: np.ndarray, start: np.ndarray, length: np.ndarray) -> np.ndarray:
    """The non-negative integers written at ``start`` (``length`` bytes each); blanks them in ``blanked``.

    value = sum_k d_k 10^(len-1-k) over the field's digits d_0 .. d_{len-1} (len <= 18: exact in int64).
    """
    width = int(length.max()) if len(length) else 1
    if width > 18:
        i = int(np.argmax(length > 18))
        raise LineError(i, f"index field of {length[i]} characters is too long")
    offset = np.arange(width)
    inside = offset < length[:, None]
    idx = np.where(inside, start[:, None] + offset, start[:, None])
    d = blanked[idx].astype(np.int64) - ord("0")
    bad = np.any(inside & ((d < 0) | (d > 9)), axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        text = blanked[start[i] : start[i] + length[i]].tobytes().decode(errors="replace")
        raise LineError(i, f"{text!r} is not an integer (expected a non-negative index)")
    power = np.maximum(length[:, None] - 1 - offset, 0)
    value = (np.where(inside, d, 0) * 10**power).sum(axis=1)
    blanked[idx[inside]] = ord(" ")
    return value


class TextLines:
    """The lines of a file as byte spans, found with one vectorised scan (no Python per line)."""

    def __init__(self, data: bytes, first_line_number: int = 1) -> None:
        if data and not data.endswith(b"\n"):
            data = data + b"\n"
        self.buf = np.frombuffer(data, dtype=np.uint8)
        self.end = np.flatnonzero(self.buf == 10)  # position of each line's newline
        self.start = np.concatenate(([0], self.end[:-1] + 1)).astype(np.int64)
        self.first = first_line_number

    def __len__(self) -> int:
        return len(self.end)

    def text(self, i: int) -> str:
        return self.buf[self.start[i] : self.end[i]].tobytes().decode("utf-8", errors="replace").rstrip("\r")

    def number(self, i: int) -> int:
        return self.first + i

    def first_chars(self, width: int = 16) -> np.ndarray:
        """The first non-blank byte of every line: 0 for a blank line, 255 if indented more than ``width``.

        Looks at one column at a time over the lines still blank so far (3 passes for our files).
        """
        length = self.end - self.start
        first = np.zeros(len(self), dtype=np.uint8)
        pending = np.arange(len(self))
        for off in range(width):
            pending = pending[off < length[pending]]  # lines that ended blank keep 0
            if not len(pending):
                break
            ch = self.buf[self.start[pending] + off]
            blank = (ch == 32) | (ch == 9) | (ch == 13)
            first[pending[~blank]] = ch[~blank]
            pending = pending[blank]
        first[pending] = 255
        return first

    def gather(self, select: np.ndarray, i0: int, i1: int) -> np.ndarray:
        """The bytes of the selected lines among lines i0..i1-1, newlines included."""
        a, b = int(self.start[i0]), int(self.end[i1 - 1]) + 1
        per_byte = np.repeat(select[i0:i1], (self.end[i0:i1] - self.start[i0:i1] + 1))
        return self.buf[a:b][per_byte]


def parse_selected(lines: TextLines, select: np.ndarray, punctuation: bytes, pattern: Sequence[int], where: str,
                   separator: bytes = b"", n_separators: int = 0,
                   trailing_name: bool = False, leading_ints: int = 0) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`parse_fields` over the selected lines, in chunks; errors name the file and line."""
    rows = np.flatnonzero(select)
    values, names = [], []
    for k0 in range(0, len(rows), CHUNK_ENTRIES):
        chunk_rows = rows[k0 : k0 + CHUNK_ENTRIES]
        i0, i1 = int(chunk_rows[0]), int(chunk_rows[-1]) + 1
        try:
            v, n = parse_fields(lines.gather(select, i0, i1), punctuation, pattern, separator, n_separators,
                                trailing_name, leading_ints)
        except LineError as err:
            i = int(chunk_rows[err.index])
            raise ImdpError(f"{where}: line {lines.number(i)}: {err.reason}: {lines.text(i)[:100]!r}") from None
        values.append(v)
        if n is not None:
            names.append(n)
    T = int(sum(pattern)) - int(trailing_name)
    out_values = np.concatenate(values) if values else np.zeros((0, T))
    out_names = (np.concatenate(names) if names else np.zeros(0, dtype="S1")) if trailing_name else None
    return out_values, out_names


def integer_column(lines: TextLines, select: np.ndarray, values: np.ndarray, what: str, where: str) -> np.ndarray:
    """A parsed column that must hold integers (state or choice indices), as int64."""
    bad = ~np.isfinite(values) | (values != np.round(values)) | (np.abs(values) > 2.0**53)
    if bad.any():
        e = int(np.argmax(bad))
        i = int(np.flatnonzero(select)[e])
        raise ImdpError(f"{where}: line {lines.number(i)}: {what} {float(values[e])!r} is not an integer: "
                        f"{lines.text(i)[:100]!r}")
    return values.astype(np.int64)


def read_bytes(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise ImdpError(f"{what} file {path} does not exist") from None
    except OSError as err:
        raise ImdpError(f"cannot read {what} file {path}: {err.strerror}") from None


# ---------------------------------------------------------------------------------------------------
# Reader
# ---------------------------------------------------------------------------------------------------

KIND_SKIP, KIND_STATE, KIND_ACTION, KIND_ENTRY = 0, 1, 2, 3


class _Meta:
    def __init__(self) -> None:
        self.version: int | None = None
        self.cells: int | None = None
        self.actions: tuple[str, ...] | None = None
        self.propositions: tuple[str, ...] | None = None
        self.special: dict[str, int] = {}
        self.dim = 0
        self.box_lines: list[bytes] = []
        self.box_first_line = 0


def _parse_header(data: bytes, where: str) -> tuple[_Meta, dict[str, int], int, int]:
    """Returns (metadata, {'nr_states', 'nr_choices'}, byte offset of the body, its first line number)."""
    meta = _Meta()
    counts: dict[str, int] = {}
    pos, number = 0, 0
    seen_type = False
    pending: str | None = None  # a section whose value is on the next line

    def fail(msg: str) -> ImdpError:
        return ImdpError(f"{where}: line {number}: {msg}")

    while pos < len(data):
        nl = data.find(b"\n", pos)
        nl = len(data) if nl < 0 else nl
        raw = data[pos:nl]
        pos = nl + 1
        number += 1
        if raw.startswith(b"//#box "):
            if not meta.box_lines:
                meta.box_first_line = number
            meta.box_lines.append(raw[7:])
            continue
        line = raw.decode("utf-8", errors="replace").rstrip("\r")
        if pending is not None:
            section, pending = pending, None
            if section in ("nr_states", "nr_choices"):
                if not line.strip().isdigit():
                    raise fail(f"@{section} must be followed by a non-negative integer, got {line!r}")
                counts[section] = int(line)
            elif section == "parameters" and line.strip():
                raise fail("parametric models are not supported (the @parameters line must be empty)")
            elif section == "reward_models" and line.strip():
                raise fail("reward models are not supported (the @reward_models line must be empty)")
            continue
        if line.startswith("//#"):
            _parse_meta_line(line[3:].split(), meta, fail)
            continue
        if not line.strip() or line.startswith("//"):
            continue
        if line.startswith("@type:"):
            if line[6:].strip() != "MDP":
                raise fail(f"model type {line[6:].strip()!r}: only MDP (interval MDP) files can be read")
            seen_type = True
        elif line.startswith("@value_type:"):
            if line[12:].strip() != "double-interval":
                raise fail(f"value type {line[12:].strip()!r}: only 'double-interval' files can be read")
        elif line.strip() in ("@parameters", "@reward_models", "@nr_states", "@nr_choices"):
            pending = line.strip()[1:]
        elif line.strip() == "@placeholders":
            raise fail("@placeholders are not supported")
        elif line.strip() == "@model":
            if not seen_type:
                raise fail("@type must be declared before @model")
            if "nr_states" not in counts:
                raise fail("@nr_states must be declared before @model")
            return meta, counts, pos, number + 1
        else:
            raise fail(f"unknown header line {line[:80]!r}")
    raise ImdpError(f"{where}: reached the end of the file before '@model' (not a complete DRN file)")


def _parse_meta_line(words: list[str], meta: _Meta, fail: Callable[[str], ImdpError]) -> None:
    if not words:
        return
    key, rest = words[0], words[1:]
    try:
        if key == "dkl2prism-imdp":
            meta.version = int(rest[0])
            if meta.version > DRN_META_VERSION:
                raise fail(f"written by a newer dkl2prism (metadata version {meta.version}, this one reads "
                           f"up to {DRN_META_VERSION}); upgrade dkl2prism")
        elif key == "cells":
            meta.cells = int(rest[0])
        elif key == "actions":
            meta.actions = tuple(rest)
        elif key == "propositions":
            meta.propositions = tuple(rest)
        elif key == "special":
            meta.special[rest[0]] = int(rest[1])
        elif key == "dim":
            meta.dim = int(rest[0])
    except (IndexError, ValueError):
        raise fail(f"malformed metadata line '//# {' '.join(words)}'") from None


def _boxes(meta: _Meta, where: str) -> tuple[np.ndarray | None, np.ndarray | None]:
    if not meta.box_lines:
        return None, None
    n = meta.dim
    lines = TextLines(b"\n".join(meta.box_lines) + b"\n", meta.box_first_line)
    select = np.ones(len(lines), dtype=bool)
    fields, _ = parse_selected(lines, select, b"", [1 + 2 * n], where, leading_ints=1)
    ids = integer_column(lines, select, fields[:, 0], "cell index", where)
    if meta.cells is None or not np.array_equal(ids, np.arange(meta.cells)):
        raise ImdpError(f"{where}: the '//#box' lines must list cells 0..{meta.cells} in order")
    values = fields[:, 1:].reshape(len(ids), n, 2)
    return np.ascontiguousarray(values[:, :, 0]), np.ascontiguousarray(values[:, :, 1])


def read_drn(path: str | os.PathLike[str]) -> IMDP:
    """Read a DRN interval MDP (ours or Storm's) into an :class:`IMDP`.

    Malformed lines raise ImdpError naming the line number; rows whose intervals admit no
    distribution are named by (state, action) by the IMDP constructor.
    """
    path = Path(path)
    where = str(path)
    data = read_bytes(path, "DRN")
    meta, counts, body_at, body_line = _parse_header(data, where)
    lines = TextLines(data[body_at:], body_line)
    first = lines.first_chars()
    kind = np.full(len(lines), -1, dtype=np.int64)
    kind[first == 0] = KIND_SKIP
    kind[first == ord("/")] = KIND_SKIP  # '//' checked below on the few such lines
    kind[first == ord("s")] = KIND_STATE
    kind[first == ord("a")] = KIND_ACTION
    kind[(first >= ord("0")) & (first <= ord("9"))] = KIND_ENTRY
    for i in np.flatnonzero(first == ord("/")).tolist():
        if not lines.text(i).lstrip().startswith("//"):
            kind[i] = -1
    if np.any(kind < 0):
        i = int(np.argmax(kind < 0))
        raise ImdpError(f"{where}: line {lines.number(i)}: expected 'state i [labels]', 'action NAME', "
                        f"'j : [lo, hi]' or a '//' comment, got {lines.text(i)[:100]!r}")

    # structure: state (action entry+)+, checked on the sequence of meaningful lines
    used = np.flatnonzero(kind != KIND_SKIP)
    seq = kind[used]
    if len(seq) == 0:
        raise ImdpError(f"{where}: the model section has no states")
    nxt = np.append(seq[1:], KIND_STATE)
    follows_ok = np.ones(len(seq), dtype=bool)
    follows_ok[seq == KIND_STATE] = nxt[seq == KIND_STATE] == KIND_ACTION
    follows_ok[seq == KIND_ACTION] = nxt[seq == KIND_ACTION] == KIND_ENTRY
    if seq[0] != KIND_STATE:
        raise ImdpError(f"{where}: line {lines.number(int(used[0]))}: the model must start with a 'state' line")
    if not follows_ok.all():
        k = int(np.argmax(~follows_ok))
        i = int(used[k])
        what = "state has no action" if seq[k] == KIND_STATE else "action has no transition"
        raise ImdpError(f"{where}: line {lines.number(i)}: {what}: {lines.text(i)[:100]!r}")

    state_idx = np.flatnonzero(kind == KIND_STATE)
    action_idx = np.flatnonzero(kind == KIND_ACTION)
    entry_sel = kind == KIND_ENTRY
    S, R = len(state_idx), len(action_idx)
    if S != counts["nr_states"]:
        raise ImdpError(f"{where}: @nr_states declares {counts['nr_states']} states, the model has {S}")
    if counts.get("nr_choices", 0) and R != counts["nr_choices"]:
        raise ImdpError(f"{where}: @nr_choices declares {counts['nr_choices']} choices, the model has {R}")

    # states: ids in order, labels
    state_labels: list[list[str]] = []
    for s, i in enumerate(state_idx.tolist()):
        words = lines.text(i).split()
        if words[0] != "state" or len(words) < 2 or words[1] != str(s):
            raise ImdpError(f"{where}: line {lines.number(i)}: expected 'state {s} [labels]' (states numbered "
                            f"0, 1, ... in order), got {lines.text(i)[:100]!r}")
        labels = [w[1:-1] if len(w) > 1 and w[0] == w[-1] == '"' else w for w in words[2:]]
        for w in labels:
            if w.startswith("[") or w.startswith("{") or '"' in w:
                raise ImdpError(f"{where}: line {lines.number(i)}: state rewards, observations and labels with "
                                f"quotes or spaces are not supported: {lines.text(i)[:100]!r}")
        state_labels.append(labels)

    # actions
    names: list[str] = []
    for i in action_idx.tolist():
        words = lines.text(i).split()
        if words[0] != "action" or len(words) != 2:
            raise ImdpError(f"{where}: line {lines.number(i)}: expected 'action NAME' (no rewards), got "
                            f"{lines.text(i)[:100]!r}")
        names.append(words[1])
    if meta.actions is not None:
        action_names = meta.actions
    else:
        action_names = tuple(dict.fromkeys(n for n in names if n != SINK_NAME))
    index = {n: a for a, n in enumerate(action_names)}
    index[SINK_NAME] = SINK_ACTION
    row_action = np.empty(R, dtype=np.int64)
    for r, n in enumerate(names):
        if n not in index:
            raise ImdpError(f"{where}: line {lines.number(int(action_idx[r]))}: action {n!r} is not declared in "
                            f"the '//# actions' line {list(action_names)}")
        row_action[r] = index[n]

    # transitions
    fields, _ = parse_selected(lines, entry_sel, b":[,]", [1, 0, 1, 1, 0], where, leading_ints=1)
    col = integer_column(lines, entry_sel, fields[:, 0], "successor", where)
    lo, hi = np.ascontiguousarray(fields[:, 1]), np.ascontiguousarray(fields[:, 2])
    # row of each entry = number of action lines before it - 1; state of each row likewise
    entry_row = np.searchsorted(action_idx, np.flatnonzero(entry_sel)) - 1
    row_ptr = np.concatenate(([0], np.cumsum(np.bincount(entry_row, minlength=R))))
    row_state = np.searchsorted(state_idx, action_idx) - 1
    row_group = np.concatenate(([0], np.cumsum(np.bincount(row_state, minlength=S))))
    bad_col = (col < 0) | (col >= S)
    if bad_col.any():
        e = int(np.argmax(bad_col))
        i = int(np.flatnonzero(entry_sel)[e])
        raise ImdpError(f"{where}: line {lines.number(i)}: successor {col[e]} is not a state (0..{S - 1})")

    n_cells = meta.cells if meta.cells is not None else S
    special = dict(meta.special)
    # 'init' is reserved: ours marks the cells, a foreign file's marks Storm's initial states; both are dropped
    if meta.propositions is not None:
        propositions = meta.propositions
    else:
        seen: dict[str, None] = {}
        for labs in state_labels:
            seen.update((w, None) for w in labs if w not in special and w != "init")
        propositions = tuple(seen)
    prop_index = {p: k for k, p in enumerate(propositions)}
    members: list[list[int]] = [[] for _ in propositions]
    for s, labs in enumerate(state_labels):
        for w in labs:
            if w == "init":
                continue
            if w in special:
                if special[w] != s:
                    raise ImdpError(f"{where}: line {lines.number(int(state_idx[s]))}: label {w!r} names special "
                                    f"state {special[w]}, not state {s}")
                continue
            if w not in prop_index:
                raise ImdpError(f"{where}: line {lines.number(int(state_idx[s]))}: label {w!r} is not declared in "
                                f"the '//# propositions' line {list(propositions)}")
            members[prop_index[w]].append(s)
    lower, upper = _boxes(meta, where)
    return IMDP(
        n_states=S, action_names=tuple(action_names), row_group=row_group, row_action=row_action, row_ptr=row_ptr,
        col=col, lo=lo, hi=hi, propositions=tuple(propositions),
        labels=tuple(np.array(m, dtype=np.int64) for m in members), n_cells=n_cells,
        special_states=dict(sorted(special.items(), key=lambda kv: kv[1])), cell_lower=lower, cell_upper=upper,
    )
