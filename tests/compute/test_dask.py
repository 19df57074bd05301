"""The Dask path of the bounding stages (compute/executor.py, issue 16): bit-identical to one process, its
compute settings outside the stage keys, no Dask import without it, and a worker killed mid-stage either
retried to the same bytes or a clear error with nothing half-written.

The runs are the pinned task (tests/fixtures/pinned.toml: the shipped S-DKL model, 1,024 cells, one
refinement round), with chunks of CHUNK = 50 cells instead of 4,096 so that every bounding stage of both
rounds is cut into several chunks (the chunk boundaries are the driver's: patching them here reaches the
workers). A LocalCluster of 2 workers starts in a few seconds.
"""

from __future__ import annotations

import functools
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import dkl2prism
from dkl2prism.compute import executor as compute_executor
from dkl2prism.config import ComputeConfig, load_task
from dkl2prism.errors import ComputeError
from dkl2prism.report import Reporter
from tests.paths import PINNED, ROOT, TINY

CHUNK = 50
BOUNDING = ("relaxation", "posterior_bounds", "transitions")


@pytest.fixture
def small_chunks(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(compute_executor, "CHUNK_CELLS", CHUNK)


def _run(out: Path, scheduler: str = "none", workers: int = 2) -> dkl2prism.Run:
    task = load_task(PINNED).with_compute(scheduler=scheduler, workers=workers)
    return dkl2prism.run_task(task, out, Reporter(quiet=True), plots=False)


def _stage_arrays(out: Path) -> dict[str, bytes]:
    """Every array of every cached stage file, by file and name."""
    arrays = {}
    for f in sorted((out / "stages").rglob("*.npz")):
        with np.load(f) as z:
            arrays.update({f"{f.relative_to(out)}:{k}": z[k].tobytes() for k in z.files})
    return arrays


def test_chunks_do_not_depend_on_the_workers() -> None:
    assert compute_executor.chunk_ranges(10, 4) == [(0, 4), (4, 8), (8, 10)]
    assert compute_executor.chunk_ranges(0, 4) == [(0, 0)]  # one empty chunk: the result keeps its shapes


def test_scheduler_none_imports_no_dask(tmp_path: Path) -> None:
    code = ("import sys, dkl2prism; from dkl2prism.report import Reporter; from dkl2prism.config import load_task;"
            f"dkl2prism.run_task(load_task({str(TINY)!r}), {str(tmp_path / 'run')!r}, Reporter(quiet=True),"
            " plots=False); print(sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "MPLBACKEND": "Agg"}, check=False)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "[]"


def test_local_cluster_gives_the_same_bytes_and_shares_the_cache(tmp_path: Path, small_chunks: None) -> None:
    pytest.importorskip("distributed", reason="the Dask tests need the 'dask' extra (pip install .[dask])")
    serial, dask = tmp_path / "serial", tmp_path / "dask"
    a = _run(serial)
    environ = dict(os.environ)
    b = _run(dask, "local", 2)
    assert dict(os.environ) == environ  # the nannies' OMP_NUM_THREADS=1 etc. are not left behind
    assert (serial / "imdp.drn").read_bytes() == (dask / "imdp.drn").read_bytes()
    assert _stage_arrays(serial) == _stage_arrays(dask)  # every stage of both rounds, bit for bit
    assert [(r["q_yes"], r["q_no"]) for r in a.summary["rounds"]] == [(r["q_yes"], r["q_no"])
                                                                      for r in b.summary["rounds"]]
    # the compute settings are not in the keys: the serial run resumed on a cluster computes nothing
    files = sorted((serial / "stages").rglob("*"))
    again = _run(serial, "local", 2)
    assert sorted((serial / "stages").rglob("*")) == files
    for r in again.summary["rounds"]:
        assert all(r["timings_s"][s] == 0.0 for s in BOUNDING), r["timings_s"]


def _first(marker: Path) -> bool:
    """Whether this is the first call to create ``marker`` (atomic: two workers starting at once race)."""
    try:
        os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return False
    return True


def _dies(marker: Path, every_time: bool, model: Any, chunk: Any) -> Any:
    """The posterior chunk, but the worker running it kills itself (once, or every time)."""
    from dkl2prism.bounds.stage import posterior_on_boxes

    if every_time or _first(marker):
        os.kill(os.getpid(), signal.SIGKILL)
    lo, hi, relaxations, device = chunk
    return posterior_on_boxes(model, lo, hi, relaxations, device=device)


def _kill_workers(monkeypatch: pytest.MonkeyPatch, marker: Path, every_time: bool) -> None:
    import cloudpickle

    from dkl2prism.bounds import stage as bounds_stage

    # the workers may not import this test module: send the function itself
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    monkeypatch.setattr(bounds_stage, "_posterior_chunk", functools.partial(_dies, marker, every_time))


def test_a_killed_worker_is_replaced_and_its_chunk_recomputed(tmp_path: Path, small_chunks: None,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("distributed", reason="the Dask tests need the 'dask' extra (pip install .[dask])")
    _kill_workers(monkeypatch, tmp_path / "killed", every_time=False)
    _run(tmp_path / "dask", "local", 2)
    assert (tmp_path / "killed").exists()  # a worker did die mid-stage
    monkeypatch.undo()
    monkeypatch.setattr(compute_executor, "CHUNK_CELLS", CHUNK)
    _run(tmp_path / "serial")
    assert (tmp_path / "serial" / "imdp.drn").read_bytes() == (tmp_path / "dask" / "imdp.drn").read_bytes()


def test_workers_that_keep_dying_stop_the_run_with_a_clear_error(tmp_path: Path, small_chunks: None,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("distributed", reason="the Dask tests need the 'dask' extra (pip install .[dask])")
    import dask

    _kill_workers(monkeypatch, tmp_path / "killed", every_time=True)
    out = tmp_path / "run"
    with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
        with pytest.raises(ComputeError, match="Dask workers died while computing a chunk"):
            _run(out, "local", 2)
    assert list((out / "stages" / "relaxation").iterdir())  # the stage before is complete and cached
    posterior = out / "stages" / "posterior_bounds"
    assert not posterior.exists() or not list(posterior.iterdir())  # nothing half-written
    assert not (out / "imdp.drn").exists()


def test_an_unreachable_scheduler_stops_the_run_before_it_writes(capsys: pytest.CaptureFixture[str],
                                                                  tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("distributed", reason="the Dask tests need the 'dask' extra (pip install .[dask])")
    from tests.test_cli import run_rejected

    monkeypatch.setattr(compute_executor, "CONNECT_TIMEOUT_S", 2)
    run_rejected(capsys, tmp_path, TINY, r"could not reach the Dask scheduler at tcp://127\.0\.0\.1:9",
                 extra=("--dask", "tcp://127.0.0.1:9"))


def test_an_unreachable_scheduler_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("distributed", reason="the Dask tests need the 'dask' extra (pip install .[dask])")
    monkeypatch.setattr(compute_executor, "CONNECT_TIMEOUT_S", 2)
    with pytest.raises(ComputeError, match="could not reach the Dask scheduler at tcp://127.0.0.1:9"):
        with compute_executor.open_executor(ComputeConfig(scheduler="tcp://127.0.0.1:9")):
            pass
