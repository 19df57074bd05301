"""Pins the pipeline's outputs on one small task (tests/fixtures/pinned.toml: the demo's problem on its
1,024-cell grid from the shipped S-DKL model, no training, one refinement round of 60 cells): the bytes
of ``imdp.drn``, the controller's tables and the Q values of both rounds. A change meant to restructure
code without changing results must leave them as they are; a change that means to alter them updates the
constants here and says why in its commit.

The figures were produced on this project's CI image (CPU PyTorch 2.13, 2 cores). Floating-point sums in
CROWN and the kernel bounds are reproducible there run to run (tests/test_resume.py checks determinism
across processes); a different CPU could round a last bit differently, which this test would show.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

import dkl2prism
from dkl2prism.config import load_task
from dkl2prism.report import Reporter
from dkl2prism.strategy import StrategyTables
from tests.paths import PINNED

DRN_SHA256 = "59485413d158f0d6bd7f1384e5bd89670845c411ee54cdba1c17c8444ca17ca4"
# (Q^yes, Q^no) of the initial round and of refinement 1: exact multiples of a cell's share of X
Q_VALUES = [(0.7060546875, 0.1748046875), (0.72412109375, 0.18115234375)]
TABLES_SHA256 = "c08659e710c7482bbc6d033797535d75ad348dd3d42484fa418dda77eabd03e9"


def _tables_digest(tables: StrategyTables) -> str:
    h = hashlib.sha256()
    for a in (tables.strategy, tables.p_lo, tables.p_hi, tables.partition.lower, tables.partition.upper):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def test_pinned_task_gives_the_same_files_and_figures(tmp_path: Path) -> None:
    out = tmp_path / "run"
    run = dkl2prism.run_task(load_task(PINNED), out, Reporter(quiet=True), plots=False)
    rounds = run.summary["rounds"]
    assert [(r["q_yes"], r["q_no"]) for r in rounds] == Q_VALUES
    assert hashlib.sha256((out / "imdp.drn").read_bytes()).hexdigest() == DRN_SHA256
    assert _tables_digest(run.tables) == TABLES_SHA256
