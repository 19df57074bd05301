"""Another process holding a run directory's lock, for the tests of the lock (tests/io/test_rundir.py,
tests/test_cli.py)."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

HOLD = ("import sys, time; from pathlib import Path; from dkl2prism.io.rundir import lock_run_dir; "
        "lock_run_dir(Path(sys.argv[1])); print('locked', flush=True); time.sleep(60)")


@contextmanager
def lock_held_by_another_process(run_dir: Path) -> Iterator[subprocess.Popen[str]]:
    """A child process that takes the lock of ``run_dir`` and keeps it until the block ends (then killed:
    the kernel releases its lock)."""
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(run_dir)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "locked"
        yield holder
    finally:
        holder.kill()
        holder.wait()
        if holder.stdout is not None:  # else its garbage collection warns later, in whichever test runs then
            holder.stdout.close()
