"""Q^? of finished runs decomposed by cause (issue 15, step 1): `dkl2prism/explain.py` on each run directory.

    .venv/bin/python benchmarks/explain_undecided.py runs/demo runs/ref2 --json benchmarks/results/explain.json

Prints each run's table (the same as `dkl2prism explain RUN`) and the time it took; ``--json`` writes one
record per run. Nothing is written into the run directories.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dkl2prism.explain import explain_run, render


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dirs", type=Path, nargs="+")
    ap.add_argument("--json", type=Path, default=None, help="write the results as JSON here")
    args = ap.parse_args(argv)
    records = []
    for d in args.run_dirs:
        x = explain_run(d)
        print(render(x))
        print(f"  ({x.seconds:.1f} s)\n")
        records.append(x.to_json())
    if args.json is not None:
        args.json.write_text(json.dumps(records, indent=1) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
