"""Entries of an IMDP file whose lower bound is the smallest normal double (2.2e-308) or less.

Before issue 13 the abstraction stored a lower bound below 2.2e-308 as 2.2e-308 (unsound for unbounded
reachability in exact arithmetic, docs/soundness.md §2); now such successors go to the ``truncated`` lump,
so an IMDP made by the current code has none. Run it on run directories made by older code to see which
entries the change concerns:

    .venv/bin/python benchmarks/floored_entries.py runs/demo/imdp.drn runs/dubins/imdp.drn
"""

from __future__ import annotations

import sys
import time

import numpy as np

from dkl2prism.imdp.drn import read_drn

TINY = float(np.finfo(np.float64).tiny)


def main(paths: list[str]) -> None:
    for path in paths:
        t0 = time.perf_counter()
        m = read_drn(path)
        floored = m.lo <= TINY * (1 + 1e-7)
        special = np.isin(m.col, list(m.special_states.values()))
        entry_row = np.repeat(np.arange(m.n_rows), np.diff(m.row_ptr))
        print(f"{path} (read in {time.perf_counter() - t0:.1f} s): {m.n_transitions} entries, {int(floored.sum())} "
              f"with lower bound <= 2.2e-308 ({int((floored & special).sum())} of them to a special state), in "
              f"{np.unique(entry_row[floored]).size} of {m.n_rows} rows")
        cells = m.hi[floored & ~special]
        if cells.size:
            print(f"  their upper bounds (cell entries): median {np.median(cells):.3g}, max {cells.max():.3g}")


if __name__ == "__main__":
    main(sys.argv[1:] or ["runs/demo/imdp.drn"])
