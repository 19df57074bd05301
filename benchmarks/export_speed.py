"""Export writers: the former %-format writer against the vectorised one (dkl2prism/imdp/textformat.py),
on the same IMDP, in one process. Both write the DRN file and the PRISM .tra file; the outputs are
checked byte-identical.

    .venv/bin/python benchmarks/export_speed.py [DRN ...] [--json FILE] [--repeat N]

Default input: runs/dubins/imdp.drn (make it with the commands in BENCHMARKS.md). Per IMDP: seconds of
the old writer (tests/imdp/percent_writer.py, the oracle of tests/imdp/test_textformat.py: the code of
write_drn/write_tra before issue 13), of the new writer called separately (write_drn, then write_tra) and
in one pass (write_drn with tra_path, as dkl2prism/runner.py does: each bound formatted once), with
transitions per second; the best of --repeat runs of each. Written to benchmarks/results/export_speed.json.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import json
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

from dkl2prism.imdp.drn import read_drn, write_drn
from dkl2prism.imdp.model import IMDP
from dkl2prism.imdp.prism import write_tra
from dkl2prism.io.atomic import atomic_path

ROOT = Path(__file__).resolve().parents[1]


def _load_percent_writer() -> Any:
    """tests/imdp/percent_writer.py (the former writer, the tests' oracle), loaded from its path."""
    path = ROOT / "tests" / "imdp" / "percent_writer.py"
    spec = importlib.util.spec_from_file_location("percent_writer", path)
    assert spec is not None and spec.loader is not None, path
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_PERCENT = _load_percent_writer()
reference_drn_chunks, reference_tra_chunks = _PERCENT.reference_drn_chunks, _PERCENT.reference_tra_chunks


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 24), b""):
            h.update(block)
    return h.hexdigest()


def _old(imdp: IMDP, drn: Path, tra: Path) -> None:
    # as the former writers did: atomic (fsync'ed) text files
    with atomic_path(drn) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as f:
        for text in reference_drn_chunks(imdp):
            f.write(text)
    with atomic_path(tra) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as f:
        for text in reference_tra_chunks(imdp):
            f.write(text)


def _new_separate(imdp: IMDP, drn: Path, tra: Path) -> None:
    write_drn(imdp, drn)
    write_tra(imdp, tra)


def _new_one_pass(imdp: IMDP, drn: Path, tra: Path) -> None:
    write_drn(imdp, drn, tra_path=tra)


def _best(fn: Any, imdp: IMDP, out: Path, tag: str, repeat: int) -> tuple[float, dict[str, str]]:
    best = float("inf")
    for _ in range(repeat):
        drn, tra = out / f"{tag}.drn", out / f"{tag}.tra"
        t0 = time.perf_counter()
        fn(imdp, drn, tra)
        best = min(best, time.perf_counter() - t0)
    digests = {"drn": _digest(drn), "tra": _digest(tra)}
    drn.unlink()
    tra.unlink()
    return best, digests


def bench(path: Path, repeat: int) -> dict[str, Any]:
    t0 = time.perf_counter()
    imdp = read_drn(path)
    read_s = time.perf_counter() - t0
    E = imdp.n_transitions
    result: dict[str, Any] = {"imdp": str(path), "states": imdp.n_states, "rows": imdp.n_rows, "transitions": E,
                              "read_s": round(read_s, 2)}
    with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
        out = Path(tmp)
        times, digests = {}, {}
        for tag, fn in (("old_percent_format", _old), ("new_separate", _new_separate),
                        ("new_one_pass", _new_one_pass)):
            times[tag], digests[tag] = _best(fn, imdp, out, tag, repeat)
            print(f"  {tag:20s} {times[tag]:8.2f} s  {E / times[tag] / 1e6:6.2f} M transitions/s", flush=True)
    same = all(d == digests["old_percent_format"] for d in digests.values())
    if not same:
        raise SystemExit(f"{path}: the writers' files differ: {digests}")
    result["byte_identical"] = same
    for tag, s in times.items():
        result[tag] = {"seconds": round(s, 3), "transitions_per_s": round(E / s)}
    result["speedup_separate"] = round(times["old_percent_format"] / times["new_separate"], 2)
    result["speedup_one_pass"] = round(times["old_percent_format"] / times["new_one_pass"], 2)
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("drn", nargs="*", default=[str(ROOT / "runs/dubins/imdp.drn")])
    ap.add_argument("--json", default=str(ROOT / "benchmarks/results/export_speed.json"))
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()
    cases = []
    for name in args.drn:
        path = Path(name)
        if not path.exists():
            print(f"{path}: missing, skipped (make the run first, see BENCHMARKS.md)")
            continue
        print(f"{path}:", flush=True)
        cases.append(bench(path, args.repeat))
    record = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                          "load_average_1min": round(os.getloadavg()[0], 2)}, "cases": cases}
    Path(args.json).write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
