"""The oracle of tests/imdp/test_textformat.py: the %-format DRN and .tra writer as it was before
dkl2prism/imdp/textformat.py (tiny, kept byte for byte). benchmarks/export_speed.py loads this file by its
path to time it against the new writer, so it imports nothing from tests/."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

# the header pieces and name escaping of write_drn, private to dkl2prism/imdp/drn.py: the oracle reuses
# them so that it differs from the writer only in how the numbers are formatted
from dkl2prism.imdp.drn import _drn_header, _drn_model_header, _esc, _obj, row_chunks, state_label_strings
from dkl2prism.imdp.model import IMDP

F = "%.17g"


def _flat(*columns: np.ndarray) -> tuple[object, ...]:
    out: list[object] = [None] * (len(columns[0]) * len(columns))
    for j, c in enumerate(columns):
        out[j :: len(columns)] = c.tolist()
    return tuple(out)


def reference_drn_text(imdp: IMDP) -> str:
    """The whole DRN file as the %-format writer produced it."""
    return "".join(reference_drn_chunks(imdp))


def reference_tra_text(imdp: IMDP) -> str:
    """The whole .tra file as the %-format writer produced it."""
    return "".join(reference_tra_chunks(imdp))


def reference_drn_chunks(imdp: IMDP) -> Iterator[str]:
    parts = [_drn_header(imdp)]
    if imdp.cell_lower is not None and imdp.cell_upper is not None:
        n = imdp.cell_lower.shape[1]
        cols = [np.arange(imdp.n_cells)]
        for d in range(n):
            cols += [imdp.cell_lower[:, d], imdp.cell_upper[:, d]]
        parts.append(("//#box %d" + (" " + F) * (2 * n) + "\n") * imdp.n_cells % _flat(*cols))
    parts.append(_drn_model_header(imdp))
    state_lines = _obj([f"state {s}" for s in range(imdp.n_states)]) + state_label_strings(imdp, True) + "\n"
    action_lines = _obj([f"\taction {_esc(imdp.action_name(a))}\n" for a in range(-1, len(imdp.action_names))])
    entry = "\t\t%d : [" + F + ", " + F + "]\n"
    for r0, r1 in row_chunks(imdp.row_ptr, imdp.n_rows):
        counts = np.diff(imdp.row_ptr[r0 : r1 + 1])
        rows = action_lines[imdp.row_action[r0:r1] + 1] + np.full(r1 - r0, entry, dtype=object) * counts
        first = imdp.row_group[:-1]
        starts = first[(first >= r0) & (first < r1)]
        states = np.searchsorted(imdp.row_group, starts, side="right") - 1
        rows[starts - r0] = state_lines[states] + rows[starts - r0]
        e0, e1 = int(imdp.row_ptr[r0]), int(imdp.row_ptr[r1])
        parts.append("".join(rows.tolist()) % _flat(imdp.col[e0:e1], imdp.lo[e0:e1], imdp.hi[e0:e1]))
        yield "".join(parts)
        parts = []
    yield "".join(parts)


def reference_tra_chunks(imdp: IMDP) -> Iterator[str]:
    row_state = imdp.row_state
    choice = np.arange(imdp.n_rows) - imdp.row_group[row_state]
    names = _obj([_esc(imdp.action_name(a)) for a in range(-1, len(imdp.action_names))])
    yield f"{imdp.n_states} {imdp.n_rows} {imdp.n_transitions}\n"
    for r0, r1 in row_chunks(imdp.row_ptr, imdp.n_rows):
        head = (row_state[r0:r1].astype(str).astype(object) + " " + choice[r0:r1].astype(str).astype(object)
                + (" %d [" + F + "," + F + "] ") + names[imdp.row_action[r0:r1] + 1] + "\n")
        template = "".join((head * np.diff(imdp.row_ptr[r0 : r1 + 1])).tolist())
        e0, e1 = int(imdp.row_ptr[r0]), int(imdp.row_ptr[r1])
        yield template % _flat(imdp.col[e0:e1], imdp.lo[e0:e1], imdp.hi[e0:e1])
