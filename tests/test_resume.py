"""Nothing lost: runs interrupted mid-stage (SIGINT, SIGKILL) resume to the identical result; two runs with the
same seed give bit-identical files; changing one setting recomputes only the stages that depend on it.

The runs are real ``python -m dkl2prism run`` processes on the tiny fixture task (sys2d, plain GP, 64 cells,
a few seconds each). To interrupt a run inside a given stage deterministically, the run is started through
tests/stop_at_stage.py instead: the same command line, but the process writes a marker file when the stage
starts and waits there, and the test then sends the signal. One case interrupts real work (the GP training)
instead.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dkl2prism.cli import EXIT_INTERRUPTED, EXIT_TERMINATED, main
from dkl2prism.errors import RunDirError
from dkl2prism.io.rundir import RunDir
from tests.paths import FIXTURES, ROOT, TINY

OUTPUTS = ("imdp.drn", "imdp.tra", "imdp.lab", "imdp.sta")
EXIT_WITHIN_S = 2.0  # issue 17: a signal ends the run within this, at any stage
HOLD_S = 120  # how long a run held at a stage waits there for the test's signal


def command(out: Path, task: Path = TINY) -> list[str]:
    return [sys.executable, "-m", "dkl2prism", "run", str(task), "--out", str(out), "--no-plots"]


def command_held_at(stage: str, marker: Path, out: Path, task: Path = TINY) -> list[str]:
    """:func:`command`, but the process writes ``marker`` when ``stage`` starts and waits there
    (tests/stop_at_stage.py, run as ``python -m tests.stop_at_stage`` from the repository root: the package
    it imports is the checkout's, as for ``python -m dkl2prism``)."""
    return [sys.executable, "-m", "tests.stop_at_stage", stage, str(marker), str(HOLD_S), "--",
            *command(out, task)[3:]]


def env(**extra: str) -> dict[str, str]:
    e = dict(os.environ)
    e.update(MPLBACKEND="Agg", **extra)
    return e


def run_to_end(out: Path, task: Path = TINY, **extra_env: str) -> str:
    """A complete run in a fresh process; returns its stderr (the stage log)."""
    proc = subprocess.run(command(out, task), cwd=ROOT, env=env(**extra_env), capture_output=True, text=True,
                          timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    return proc.stderr


def _default_signals() -> None:
    """In the child, before exec: SIGINT and SIGTERM at their defaults, as in a user's terminal. A test run
    started in the background of a non-interactive shell inherits SIGINT *ignored*, and Python then
    installs no KeyboardInterrupt handler, so the Ctrl-C this test sends would be lost."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def survivors(pgid: int) -> list[str]:
    """The live processes (not zombies) of a process group, as "pid (name)", read from /proc."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:  # ended while we looked
            continue
        name_end = text.rindex(")")
        fields = text[name_end + 2:].split()  # state, ppid, pgrp, ...
        if int(fields[2]) == pgid and fields[0] != "Z":
            found.append(f"{stat.parent.name} ({text[text.index('(') + 1:name_end]})")
    return found


def interrupted_at(out: Path, tmp_path: Path, stage: str, sig: signal.Signals,
                   task: Path = TINY) -> tuple[int, str]:
    """Start a run, wait until ``stage`` has started (the marker file), send ``sig``; (returncode, stderr).
    The run must end within EXIT_WITHIN_S of the signal and leave no process of its group behind."""
    marker = tmp_path / f"stopped-at-{stage}"
    errfile = tmp_path / f"stderr-{stage}.txt"
    with open(errfile, "w") as err:
        proc = subprocess.Popen(command_held_at(stage, marker, out, task), cwd=ROOT, stderr=err,
                                stdout=subprocess.DEVNULL, start_new_session=True, env=env(PYTHONFAULTHANDLER="1"),
                                preexec_fn=_default_signals)
        try:
            deadline = time.monotonic() + 240
            while not marker.exists():
                assert proc.poll() is None, f"run ended before stage {stage}: {errfile.read_text()}"
                assert time.monotonic() < deadline, f"stage {stage} never started"
                time.sleep(0.05)
            os.killpg(proc.pid, sig)  # the whole process group, as Ctrl-C in a terminal or a job kill does
            sent = time.monotonic()
            try:
                rc = proc.wait(timeout=120)
                took = time.monotonic() - sent
            except subprocess.TimeoutExpired:
                # say where it hangs: SIGABRT makes the fault handler print every thread's stack to stderr
                os.killpg(proc.pid, signal.SIGABRT)
                proc.wait(timeout=30)
                stack = errfile.read_text()
                raise AssertionError(f"the run did not exit within 120 s of {sig.name}:\n{stack}") from None
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    if sig != signal.SIGKILL:  # (SIGKILL ends the group at once by itself)
        assert took < EXIT_WITHIN_S, f"the run took {took:.1f} s to exit after {sig.name} in stage {stage}"
        deadline = time.monotonic() + 2.0  # a dying child may need a moment to be gone
        while survivors(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not survivors(proc.pid), f"left behind after {sig.name} in stage {stage}: {survivors(proc.pid)}"
    return rc, errfile.read_text()


def figures(obj: Any) -> Any:
    """The summary without anything that measures time (those differ between runs by nature)."""
    if isinstance(obj, dict):
        return {k: figures(v) for k, v in obj.items() if k not in ("timings_s", "plots")}
    if isinstance(obj, list):
        return [figures(v) for v in obj]
    return obj


def assert_same_result(a: Path, b: Path) -> None:
    for name in OUTPUTS:
        assert (a / name).read_bytes() == (b / name).read_bytes(), f"{name} differs between {a} and {b}"
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    assert figures(sa) == figures(sb)
    with np.load(a / "controller.npz") as za, np.load(b / "controller.npz") as zb:
        assert sorted(za.files) == sorted(zb.files)
        for k in za.files:
            assert np.array_equal(za[k], zb[k], equal_nan=za[k].dtype.kind in "fc"), f"controller array {k} differs"
    RunDir.open(b)  # complete: the manifest was written last


def assert_incomplete(out: Path, killed: bool = False) -> None:
    """No manifest, so the directory reads as an incomplete run. After SIGINT no temporary file is left
    (atomic writes remove theirs); after SIGKILL one may be (allowed: never a target file)."""
    assert not (out / "manifest.json").exists()
    with pytest.raises(RunDirError, match="incomplete run"):
        RunDir.open(out)
    if not killed:
        assert RunDir.open(out, allow_incomplete=True).stray_temporaries() == []


@pytest.fixture(scope="module")
def baseline(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("baseline") / "run"
    run_to_end(out, PYTHONHASHSEED="1")
    return out


# ---------------------------------------------------------------------------------------------------
# Determinism


def test_same_seed_gives_bit_identical_outputs(baseline: Path, tmp_path: Path) -> None:
    """A second process (other hash seed, other directory) writes the same IMDP files byte for byte."""
    out = tmp_path / "again"
    run_to_end(out, PYTHONHASHSEED="2")
    assert_same_result(baseline, out)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rounds"][0]["cells"] == 64 and summary["seed"] == 0


# ---------------------------------------------------------------------------------------------------
# Interrupted runs resume


def test_sigint_mid_stage_exits_130_and_resumes_to_the_same_result(baseline: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    rc, err = interrupted_at(out, tmp_path, "transitions", signal.SIGINT)
    assert rc == EXIT_INTERRUPTED, err
    last = err.strip().splitlines()[-1]
    assert last == "interrupted: finished stages are kept; run the same command again to resume"
    assert "Traceback" not in err
    assert_incomplete(out)
    assert list((out / "stages" / "learn").glob("*.json"))
    assert list((out / "stages" / "posterior_bounds").glob("*.json"))
    assert not (out / "stages" / "transitions").exists()

    log = run_to_end(out)
    assert "[learn] learning: cached" in log
    assert "[posterior_bounds] posterior mean/variance bounds: cached" in log  # from the cache
    assert "[transitions] transition intervals (4 actions × 64 cells) ..." in log  # the interrupted stage reruns
    assert_same_result(baseline, out)


@pytest.mark.parametrize(("stage", "sig"), [
    ("learn", signal.SIGTERM), ("posterior_bounds", signal.SIGINT), ("synthesis", signal.SIGTERM),
    ("export", signal.SIGTERM),
])
def test_a_signal_in_any_stage_ends_the_run_at_once_and_it_resumes(baseline: Path, tmp_path: Path, stage: str,
                                                                    sig: signal.Signals) -> None:
    """Every stage of the tiny task (transitions: the test above; relaxation: the DKL test below): exit
    within EXIT_WITHIN_S with 130 (SIGINT) or 143 (SIGTERM), no process left in the run's group (the
    background export included), no temporary file, and the rerun gives the same bytes."""
    out = tmp_path / "run"
    rc, err = interrupted_at(out, tmp_path, stage, sig)
    how = "terminated" if sig == signal.SIGTERM else "interrupted"
    assert rc == (EXIT_TERMINATED if sig == signal.SIGTERM else EXIT_INTERRUPTED), err
    assert err.strip().splitlines()[-1] == f"{how}: finished stages are kept; run the same command again to resume"
    assert "Traceback" not in err
    assert_incomplete(out)
    run_to_end(out)
    assert_same_result(baseline, out)


def test_a_signal_during_the_network_relaxation_ends_the_run_and_it_resumes(tmp_path: Path) -> None:
    """The relaxation stage exists only for a model with networks: a tiny S-DKL task, interrupted there and
    resumed, against the same task run uninterrupted."""
    task = tmp_path / "tiny_dkl.toml"
    task.write_text(TINY.read_text().replace('kind = "gp"', 'kind = "s-dkl"\nhidden = [8]\nepochs = 3')
                    .replace('system = "sys2d"', f'system = "{ROOT / "models" / "sys2d.py"}"'))
    whole = tmp_path / "whole"
    run_to_end(whole, task)
    out = tmp_path / "run"
    rc, err = interrupted_at(out, tmp_path, "relaxation", signal.SIGTERM, task)
    assert rc == EXIT_TERMINATED, err
    assert "Traceback" not in err
    assert_incomplete(out)
    run_to_end(out, task)
    assert_same_result(whole, out)


def test_sigkill_mid_stage_resumes_to_the_same_result(baseline: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    rc, _ = interrupted_at(out, tmp_path, "synthesis", signal.SIGKILL)
    assert rc == -signal.SIGKILL
    assert_incomplete(out, killed=True)

    log = run_to_end(out)
    assert "[learn] learning: cached" in log and "[transitions] transition intervals: cached" in log
    assert "[synthesis] Storm robust synthesis" in log  # killed before it finished: recomputed
    assert_same_result(baseline, out)


@pytest.mark.slow
def test_sigint_during_training_resumes_to_the_same_result(baseline: Path, tmp_path: Path) -> None:
    """Not held at a stage: the signal lands inside the GP's Adam loop (torch), which must stop cleanly as well."""
    out = tmp_path / "run"
    errfile = tmp_path / "stderr.txt"
    with open(errfile, "w") as err:
        proc = subprocess.Popen(command(out), cwd=ROOT, stderr=err, stdout=subprocess.DEVNULL, env=env(),
                                start_new_session=True, preexec_fn=_default_signals)
        try:
            deadline = time.monotonic() + 240
            while "[learn] training" not in errfile.read_text():
                assert proc.poll() is None, errfile.read_text()
                assert time.monotonic() < deadline
                time.sleep(0.02)
            time.sleep(0.3)
            os.killpg(proc.pid, signal.SIGINT)
            rc = proc.wait(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    text = errfile.read_text()
    if rc == 0:  # pragma: no cover - the machine trained faster than 0.3 s: nothing to test this time
        pytest.skip("training finished before the signal arrived")
    assert rc == EXIT_INTERRUPTED, text
    assert "Traceback" not in text and "interrupted: finished stages are kept" in text
    assert_incomplete(out)
    assert not list((out / "stages").glob("learn/*.json"))
    run_to_end(out)
    assert_same_result(baseline, out)


@pytest.mark.slow
def test_kill_while_rewriting_a_finished_run_leaves_it_recognisably_incomplete(baseline: Path,
                                                                               tmp_path: Path) -> None:
    out = tmp_path / "run"
    shutil.copytree(baseline, out)
    rc, _ = interrupted_at(out, tmp_path, "export", signal.SIGKILL)
    assert rc == -signal.SIGKILL
    assert_incomplete(out, killed=True)  # the old manifest went first: the directory no longer claims to be complete
    log = run_to_end(out)
    for stage in ("learn", "transitions", "synthesis"):
        assert f"[{stage}] " in log and ": cached" in log
    assert_same_result(baseline, out)


# ---------------------------------------------------------------------------------------------------
# Changing one setting recomputes only what depends on it (in-process, on a copy of the baseline)


def variant(tmp_path: Path, old: str, new: str) -> Path:
    text = TINY.read_text()
    assert old in text
    p = tmp_path / "variant.toml"
    p.write_text(text.replace(old, new, 1))
    return p


def rerun(capsys: pytest.CaptureFixture[str], baseline: Path, tmp_path: Path, task: Path,
          monkeypatch: pytest.MonkeyPatch | None = None) -> tuple[Path, str]:
    """Re-run ``task`` over a copy of the baseline run; returns (run directory, stage log).

    With ``monkeypatch``, the run is stopped by a Ctrl-C (KeyboardInterrupt) just as it reaches a fresh Storm
    synthesis: the cases that only ask which stages are reused then need not wait for Storm.
    """
    out = tmp_path / "run"
    shutil.copytree(baseline, out)
    if monkeypatch is not None:
        from dkl2prism.synthesis import stage as synthesis_stage

        def ctrl_c(*args: Any, **kwargs: Any) -> Any:
            print("[synthesis] Storm robust synthesis (stopped by the test)", file=sys.stderr)
            raise KeyboardInterrupt

        monkeypatch.setattr(synthesis_stage, "synthesize_round", ctrl_c)
    rc = main(["run", str(task), "--out", str(out), "--no-plots"])
    _, err = capsys.readouterr()
    assert rc == (0 if monkeypatch is None else EXIT_INTERRUPTED), err
    if monkeypatch is not None:
        assert err.strip().endswith("run the same command again to resume")
        assert not (out / "manifest.json").exists()
    return out, err


def test_nothing_is_written_after_an_interrupted_run_exits(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    from dkl2prism.synthesis import stage as synthesis_stage

    def ctrl_c(*args: Any, **kwargs: Any) -> Any:
        raise KeyboardInterrupt

    monkeypatch.setattr(synthesis_stage, "synthesize_round", ctrl_c)
    out = tmp_path / "run"
    assert main(["run", str(TINY), "--out", str(out), "--no-plots"]) == EXIT_INTERRUPTED
    at_exit = {p.relative_to(out).as_posix(): p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    time.sleep(2.0)
    later = {p.relative_to(out).as_posix(): p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    assert later == at_exit
    assert RunDir.open(out, allow_incomplete=True).stray_temporaries() == []


def test_an_interrupt_right_after_the_export_fork_never_unwinds_the_child(capsys: pytest.CaptureFixture[str],
                                                                         baseline: Path, tmp_path: Path,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """The background export is forked just before synthesis; an interrupt there stops it at once (SIGTERM).
    The child inherits main()'s SIGTERM handler, and if that handler ran in the child before the export
    began, its exception escaped multiprocessing's bootstrap and the *child* went on running the caller's
    code (in CI: a second pytest session). Signals are now blocked across the fork: never a second process."""
    from dkl2prism.synthesis import stage as synthesis_stage

    def ctrl_c(*args: Any, **kwargs: Any) -> Any:
        raise KeyboardInterrupt

    monkeypatch.setattr(synthesis_stage, "synthesize_round", ctrl_c)
    me, escaped = os.getpid(), tmp_path / "escaped"
    for i in range(10):
        out = tmp_path / f"run{i}"
        shutil.copytree(baseline, out)
        for stage in ("transitions", "synthesis"):  # recompute the IMDP (the export is forked) and reach synthesis
            shutil.rmtree(out / "stages" / stage)
        rc = main(["--quiet", "run", str(TINY), "--out", str(out), "--no-plots"])
        if os.getpid() != me:  # the escaped child: say so and end before it runs anything else
            escaped.write_text(f"round {i}")
            os._exit(3)
        assert rc == EXIT_INTERRUPTED
    assert not escaped.exists(), escaped.read_text()
    assert "Traceback" not in capsys.readouterr().err


def test_same_task_again_is_all_cached(capsys: pytest.CaptureFixture[str], baseline: Path, tmp_path: Path) -> None:
    out, log = rerun(capsys, baseline, tmp_path, TINY)
    assert "[learn] learning: cached" in log and "[transitions] transition intervals: cached" in log
    assert "[synthesis] product and Storm synthesis: cached" in log
    assert "[posterior_bounds] posterior mean/variance bounds: cached" in log and "training" not in log
    assert_same_result(baseline, out)


def test_changing_precision_reuses_learning_posterior_and_imdp(capsys: pytest.CaptureFixture[str], baseline: Path,
                                                              tmp_path: Path) -> None:
    task = variant(tmp_path, "[abstraction]", "[synthesis]\nprecision = 1e-5\n\n[abstraction]")
    out, log = rerun(capsys, baseline, tmp_path, task)
    assert "[learn] learning: cached" in log
    assert "[posterior_bounds] posterior mean/variance bounds: cached" in log  # reused
    assert "[transitions] transition intervals: cached" in log
    assert "[synthesis] Storm robust synthesis, improved and certified ..." in log  # recomputed
    assert (out / "imdp.drn").read_bytes() == (baseline / "imdp.drn").read_bytes()


def test_cached_posterior_stage_says_cached(capsys: pytest.CaptureFixture[str], baseline: Path,
                                            tmp_path: Path) -> None:
    _, log = rerun(capsys, baseline, tmp_path, TINY)
    assert "[posterior_bounds] posterior mean/variance bounds: cached" in log
    assert "[relaxation]" not in log


def test_changing_the_formula_reuses_the_imdp(capsys: pytest.CaptureFixture[str], baseline: Path,
                                             tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    task = variant(tmp_path, 'formula = "G(!b) & F(a)"', 'formula = "F(a)"')
    _, log = rerun(capsys, baseline, tmp_path, task, monkeypatch)
    assert "[learn] learning: cached" in log and "[transitions] transition intervals: cached" in log
    assert "[synthesis] Storm robust synthesis" in log


def test_changing_truncation_reuses_learning_and_posterior(capsys: pytest.CaptureFixture[str], baseline: Path,
                                                          tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    task = variant(tmp_path, "grid_step = [0.5, 0.5]", "grid_step = [0.5, 0.5]\ntruncation = 1e-7")
    _, log = rerun(capsys, baseline, tmp_path, task, monkeypatch)
    assert "[learn] learning: cached" in log and "[posterior_bounds] posterior mean/variance bounds: cached" in log
    assert "[transitions] transition intervals (4 actions × 64 cells) ..." in log
    assert "[synthesis] Storm robust synthesis" in log


def test_changing_the_grid_reuses_learning_only(capsys: pytest.CaptureFixture[str], baseline: Path,
                                               tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    task = variant(tmp_path, "grid_step = [0.5, 0.5]", "grid_step = [0.5, 0.25]")
    _, log = rerun(capsys, baseline, tmp_path, task, monkeypatch)
    assert "[learn] learning: cached" in log and "partition: 128 cells" in log
    assert "[posterior_bounds] posterior mean/variance bounds ..." in log
    assert "[transitions] transition intervals (4 actions × 128 cells) ..." in log


def test_changing_the_model_retrains(capsys: pytest.CaptureFixture[str], baseline: Path, tmp_path: Path,
                                    monkeypatch: pytest.MonkeyPatch) -> None:
    task = variant(tmp_path, "gp_steps = 30", "gp_steps = 20")
    _, log = rerun(capsys, baseline, tmp_path, task, monkeypatch)
    assert "[learn] training gp (4 actions) ..." in log and "learning: cached" not in log
    assert "[posterior_bounds] posterior mean/variance bounds ..." in log and "intervals: cached" not in log


# ---------------------------------------------------------------------------------------------------
# Stale caches: an input that changes a stage's result must change its key


def test_moving_a_region_relabels_the_imdp(capsys: pytest.CaptureFixture[str], baseline: Path,
                                           tmp_path: Path) -> None:
    """Same grid, region 'a' moved: the cached IMDP/strategy (keyed without the labels) must not be reused."""
    from dkl2prism.config import load_task
    from dkl2prism.imdp.drn import read_drn
    from dkl2prism.partition import grid_partition

    task_file = variant(tmp_path, "a = [[[-0.5, 0.5], [-0.5, 0.5]]]", "a = [[[-1.5, -0.5], [-1.5, -0.5]]]")
    out = tmp_path / "run"
    shutil.copytree(baseline, out)
    rc = main(["run", str(task_file), "--out", str(out), "--no-plots"])
    _, log = capsys.readouterr()
    assert rc == 0, log
    task = load_task(task_file)
    part = grid_partition(task.system.state_space, task.grid_step, task.regions)
    imdp = read_drn(out / "imdp.drn")
    want = {p: np.flatnonzero(part.label == part.propositions.index(p)).tolist() for p in part.propositions}
    got = {p: [int(s) for s in lab if s < part.n_cells] for p, lab in zip(imdp.propositions, imdp.labels)}
    assert got == want, log


def test_changing_noise_variance_retrains(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """Calibration uses the noise variance: a task given by numbers with another noise_var must retrain."""
    from dkl2prism.synthesis import stage as synthesis_stage

    def ctrl_c(*args: Any, **kwargs: Any) -> Any:
        raise KeyboardInterrupt

    monkeypatch.setattr(synthesis_stage, "synthesize_round", ctrl_c)
    shutil.copy(FIXTURES / "tiny_data.csv", tmp_path)
    first = tmp_path / "task.toml"
    shutil.copy(FIXTURES / "tiny_data.toml", first)
    out = tmp_path / "run"
    assert main(["run", str(first), "--out", str(out), "--no-plots"]) == EXIT_INTERRUPTED
    capsys.readouterr()
    first.write_text(first.read_text().replace("noise_var = [1e-4, 1e-4]", "noise_var = [4e-4, 4e-4]"))
    assert main(["run", str(first), "--out", str(out), "--no-plots"]) == EXIT_INTERRUPTED
    _, log = capsys.readouterr()
    assert "[learn] training gp" in log and "learning: cached" not in log


def test_editing_the_system_file_retrains(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """The learning key hashes the system file's contents, not its name: a run over an edited
    models/sys2d.py trains again (and so recomputes every bound after it), an unchanged one reuses it."""
    from dkl2prism.synthesis import stage as synthesis_stage

    def ctrl_c(*args: Any, **kwargs: Any) -> Any:
        raise KeyboardInterrupt

    monkeypatch.setattr(synthesis_stage, "synthesize_round", ctrl_c)
    (tmp_path / "models").mkdir()
    (tmp_path / "specs").mkdir()
    system = tmp_path / "models" / "sys2d.py"  # what `system = "sys2d"` in specs/t.toml resolves to
    shutil.copy(ROOT / "models" / "sys2d.py", system)
    task = tmp_path / "specs" / "t.toml"
    shutil.copy(TINY, task)
    out = tmp_path / "run"
    logs = []
    for edit in (False, False, True):
        if edit:
            system.write_text(system.read_text() + "\n# edited: the dynamics may have changed\n")
        assert main(["run", str(task), "--out", str(out), "--no-plots"]) == EXIT_INTERRUPTED
        logs.append(capsys.readouterr()[1])
    assert "[learn] training gp" in logs[0]
    assert "[learn] learning: cached" in logs[1]
    assert "[posterior_bounds] posterior mean/variance bounds: cached" in logs[1]
    assert "[learn] training gp" in logs[2] and "learning: cached" not in logs[2]
    assert (out / "sys2d.py").read_text() == system.read_text()  # the run keeps the system it was made with


def test_switching_back_to_earlier_model_settings_loads_the_right_model(
    capsys: pytest.CaptureFixture[str], baseline: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from dkl2prism.synthesis import stage as synthesis_stage

    def ctrl_c(*args: Any, **kwargs: Any) -> Any:
        raise KeyboardInterrupt

    monkeypatch.setattr(synthesis_stage, "synthesize_round", ctrl_c)
    other_model = variant(tmp_path, "gp_steps = 30", "gp_steps = 20")
    finer = tmp_path / "finer.toml"  # the baseline's model settings, on a finer grid (new posterior bounds)
    finer.write_text(TINY.read_text().replace("grid_step = [0.5, 0.5]", "grid_step = [0.5, 0.25]"))
    reused, fresh = tmp_path / "reused", tmp_path / "fresh"
    shutil.copytree(baseline, reused)
    for task, out in ((other_model, reused), (finer, reused), (finer, fresh)):
        assert main(["run", str(task), "--out", str(out), "--no-plots"]) == EXIT_INTERRUPTED
    capsys.readouterr()
    for stage in ("learn", "posterior_bounds"):
        keys = {p.name for p in (fresh / "stages" / stage).glob("*.npz")}
        assert keys <= {p.name for p in (reused / "stages" / stage).glob("*.npz")}
    (key,) = [p.name for p in (fresh / "stages" / "posterior_bounds").glob("*.npz")]
    posterior = Path("stages") / "posterior_bounds" / key
    with np.load(reused / posterior) as a, np.load(fresh / posterior) as b:
        for name in b.files:
            assert np.array_equal(a[name], b[name]), f"posterior bounds {name} come from another model"


def test_other_code_for_a_stage_recomputes_it(capsys: pytest.CaptureFixture[str], baseline: Path, tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """A run directory made by other code (here: another posterior-bounds package) recomputes that stage instead of
    reusing its old results; the stages before it stay cached, and so does the IMDP when the new bounds are
    the same numbers (its key hashes them)."""
    from dkl2prism.bounds import stage as bounds_stage

    real = bounds_stage.code_digest
    monkeypatch.setattr(bounds_stage, "code_digest",
                        lambda *parts: real(*parts) + ("-other" if "bounds" in parts else ""))
    out, log = rerun(capsys, baseline, tmp_path, TINY)
    assert "[learn] learning: cached" in log
    assert "[posterior_bounds] posterior mean/variance bounds: cached" not in log
    assert "[posterior_bounds] posterior mean/variance bounds ..." in log
    assert "[transitions] transition intervals: cached" in log
    assert_same_result(baseline, out)


def test_a_damaged_stage_file_is_recomputed_to_the_same_result(baseline: Path, tmp_path: Path) -> None:
    """Issue 17: a truncated stage file in a finished run is recomputed with one warning line (no exit 2, no
    ResourceWarning), and the run ends with the same IMDP bytes."""
    out = tmp_path / "run"
    shutil.copytree(baseline, out)
    victim = sorted((out / "stages" / "posterior_bounds").glob("*.npz"))[0]
    victim.write_bytes(victim.read_bytes()[:100])
    err = run_to_end(out, PYTHONHASHSEED="1", PYTHONWARNINGS="always::ResourceWarning")
    assert err.count("recomputing the stage") == 1, err
    assert "ResourceWarning" not in err
    assert (out / "imdp.drn").read_bytes() == (baseline / "imdp.drn").read_bytes()


def test_a_second_run_into_a_busy_directory_exits_2_at_once(tmp_path: Path) -> None:
    """Issue 17: while one `dkl2prism run` writes runs/x (held inside a stage by tests/stop_at_stage.py), a second one
    into the same directory exits 2 at once naming the first's PID, and changes nothing; so does an export
    into it. The first then ends normally on SIGINT."""
    out = tmp_path / "run"
    marker = tmp_path / "stopped"
    first = subprocess.Popen(command_held_at("transitions", marker, out), cwd=ROOT, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, start_new_session=True, preexec_fn=_default_signals,
                             env=env())
    try:
        deadline = time.monotonic() + 240
        while not marker.exists():
            assert first.poll() is None and time.monotonic() < deadline, "the first run never reached its stage"
            time.sleep(0.05)
        before = sorted(p.relative_to(out).as_posix() for p in out.rglob("*"))
        busy = f"is in use by process {first.pid}; wait for it or choose another --out"
        for second, says in ((command(out), busy),
                             # an export reads the run first: an unfinished one is refused before any lock
                             ([sys.executable, "-m", "dkl2prism", "export", str(out)],
                              "holds an incomplete run (no manifest.json: the run was interrupted or is still "
                              "running)")):
            t0 = time.monotonic()
            proc = subprocess.run(second, cwd=ROOT, env=env(), capture_output=True, text=True, timeout=120)
            assert proc.returncode == 2 and says in proc.stderr, proc.stderr
            assert time.monotonic() - t0 < 30  # interpreter start-up and imports; no waiting for the lock
        assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*")) == before
        os.killpg(first.pid, signal.SIGINT)
        assert first.wait(timeout=60) == EXIT_INTERRUPTED
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()


CREEPING_STORM = r"""
import os, sys, time
import numpy as np
from dkl2prism.synthesis import storm as st
from dkl2prism.synthesis.worker import interruptible

# a line of n states, each a self-loop [0.9999, 0.99999], a step on [1e-5, 1e-4] and an exit to "fail"
# (state 1) on [1e-6, 1e-5]; the last steps into "accept" (state 0). No state's value is 0 or 1, so Storm
# must iterate, and robust value iteration to 1e-12 creeps for minutes
n = 2000
row_group = np.arange(n + 3, dtype=np.int64)
cols, lo, hi = [[0], [1]], [[1.0], [1.0]], [[1.0], [1.0]]
for s in range(2, n + 2):
    nxt = s + 1 if s < n + 1 else 0
    pair = sorted([(s, 0.9999, 0.99999), (nxt, 1e-5, 1e-4), (1, 1e-6, 1e-5)])
    cols.append([c for c, _, _ in pair]); lo.append([a for _, a, _ in pair]); hi.append([b for _, _, b in pair])
row_ptr = np.concatenate([[0], np.cumsum([len(c) for c in cols])]).astype(np.int64)
flat = lambda x: np.array([v for r in x for v in r])
model = st.build_storm_model(row_group, row_ptr, flat(cols).astype(np.int64), flat(lo), flat(hi),
                             {"accept": np.array([0]), "init": np.arange(2, n + 2)}, "memory")
t0 = time.time()
print("started", flush=True)
try:
    st.check_reachability(model, "accept", "ROBUST", 1e-12)
    print(f"finished in {time.time() - t0:.1f} s", flush=True)
except KeyboardInterrupt:
    print("interrupted", flush=True)
    sys.stdout.flush()
    os._exit(130)
"""


def test_ctrl_c_ends_a_long_storm_query_within_two_seconds(tmp_path: Path) -> None:
    """Issue 17: Storm's value iteration runs in a worker thread (synthesis/worker.py), so SIGINT is handled
    at once instead of when Storm returns (minutes on this model)."""
    script = tmp_path / "creep.py"
    script.write_text(CREEPING_STORM)
    proc = subprocess.Popen([sys.executable, str(script)], cwd=ROOT, stdout=subprocess.PIPE, text=True,
                            env=env(), start_new_session=True, preexec_fn=_default_signals)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "started"
        time.sleep(1.0)  # well inside the value iteration
        assert proc.poll() is None
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)
        rc = proc.wait(timeout=30)
        elapsed = time.monotonic() - t0
        assert rc == 130 and proc.stdout.read().strip() == "interrupted"
        assert elapsed < 2.0, f"SIGINT took {elapsed:.1f} s to end the Storm query"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stdout is not None:  # else its garbage collection warns later, in whichever test runs then
            proc.stdout.close()
