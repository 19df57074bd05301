"""Running the PRISM model checker from tests (not a dependency of dkl2prism).

PRISM is looked up in ``$DKL2PRISM_PRISM`` (a path to the ``prism`` script) or, next to this repository, in
``../shared/tools/prism/bin/prism`` (a built PRISM 4.10, which needs Java 17). Tests that need it call
:func:`require_prism`, which skips them with the reason when PRISM or Java is missing.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
DEFAULT_PRISM = REPO.parent / "shared" / "tools" / "prism" / "bin" / "prism"
RESULT_RE = re.compile(r"^Result: (.*)$", re.MULTILINE)


def prism_path() -> Path | None:
    """The PRISM launcher, or None if it (or Java) is not on this machine."""
    given = os.environ.get("DKL2PRISM_PRISM")
    path = Path(given) if given else DEFAULT_PRISM
    if not path.is_file() or shutil.which("java") is None:
        return None
    return path


def require_prism() -> Path:
    path = prism_path()
    if path is None:
        pytest.skip(f"PRISM not found (set DKL2PRISM_PRISM or build it at {DEFAULT_PRISM}; it needs Java 17)")
    return path


def run_prism(args: list[str], timeout: float = 300.0, cwd: Path | None = None) -> str:
    """Run PRISM with ``args``; return its output. Fails the test (with PRISM's output) on a non-zero
    exit or an ``Error`` line, since PRISM sometimes reports errors with exit code 0."""
    path = require_prism()
    proc = subprocess.run([str(path), *args], capture_output=True, text=True, timeout=timeout, cwd=cwd)
    out = proc.stdout + proc.stderr
    if proc.returncode != 0 or re.search(r"^Error", out, re.MULTILINE):
        pytest.fail(f"PRISM failed (exit {proc.returncode}) on {args}:\n{out[-4000:]}")
    return out


def results(output: str) -> list[str]:
    """The text after each ``Result:`` line of PRISM's output, in order."""
    return RESULT_RE.findall(output)


def read_vector(path: Path) -> np.ndarray:
    """A vector written by PRISM's ``-exportvector`` (one value per line, in state order)."""
    return np.array([float(w) for w in path.read_text().split()], dtype=np.float64)
