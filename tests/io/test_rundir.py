"""The run directory (io/rundir.py): every bad directory named, the stage cache exact, stage keys, the lock.

Atomic writes are in tests/io/test_atomic.py."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from dkl2prism.errors import RunDirError
from dkl2prism.io import (
    RUN_FORMAT_VERSION,
    RunDir,
    load_summary,
    stage_key,
)

CONFIG = 'name = "t"\nsystem = "sys2d"\n'


# ---------------------------------------------------------------------------------------------------
# stage keys
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Cfg:
    grid: tuple[float, ...] = (0.125, 0.125)
    kind: str = "s-dkl"


def test_stage_key_changes_exactly_when_an_input_changes() -> None:
    arr = np.arange(6, dtype=np.float64).reshape(2, 3)
    base = stage_key("bounds", {"a": 1, "b": [1.0, 2.5]}, "upstream-key", arr, Cfg(), b"raw")
    same = stage_key("bounds", {"b": [1.0, 2.5], "a": 1}, "upstream-key", arr.copy(), Cfg(), b"raw")
    assert base == same and len(base) == 64  # dict order and array identity do not matter
    changed = [
        stage_key("posterior", {"a": 1, "b": [1.0, 2.5]}, "upstream-key", arr, Cfg(), b"raw"),  # stage name
        stage_key("bounds", {"a": 2, "b": [1.0, 2.5]}, "upstream-key", arr, Cfg(), b"raw"),  # config value
        stage_key("bounds", {"a": 1, "b": [1.0, 2.5 + 1e-15]}, "upstream-key", arr, Cfg(), b"raw"),  # tiny float
        stage_key("bounds", {"a": 1, "b": [1.0, 2.5]}, "upstream-kez", arr, Cfg(), b"raw"),  # upstream key
        stage_key("bounds", {"a": 1, "b": [1.0, 2.5]}, "upstream-key", arr + 1e-300, Cfg(), b"raw"),  # bytes
        stage_key("bounds", {"a": 1, "b": [1.0, 2.5]}, "upstream-key", arr.reshape(3, 2), Cfg(), b"raw"),  # shape
        stage_key("bounds", {"a": 1, "b": [1.0, 2.5]}, "upstream-key", arr.astype(np.float32), Cfg(), b"raw"),
        stage_key("bounds", {"a": 1, "b": [1.0, 2.5]}, "upstream-key", arr, Cfg(kind="gp"), b"raw"),  # dataclass
        stage_key("bounds", {"a": 1, "b": [1.0, 2.5]}, "upstream-key", arr, Cfg(), b"raw!"),  # bytes part
        stage_key("bounds", {"a": 1, "b": [1.0, 2.5]}, "upstream-key", arr, Cfg()),  # a part less
    ]
    assert len(set(changed)) == len(changed) and base not in changed
    # framing: moving a boundary between parts changes the key
    assert stage_key("s", "ab", "c") != stage_key("s", "a", "bc")
    assert stage_key("s", b"ab", b"c") != stage_key("s", b"a", b"bc")


def test_stage_key_refuses_unhashable_inputs() -> None:
    with pytest.raises(TypeError, match="cannot hash a object"):
        stage_key("s", object())
    with pytest.raises(TypeError, match="object arrays"):
        stage_key("s", np.array([None, 1], dtype=object))


# ---------------------------------------------------------------------------------------------------
# the run directory
# ---------------------------------------------------------------------------------------------------


def finished_run(path: Path) -> RunDir:
    run = RunDir.create(path, CONFIG, {"task": "t"})
    run.record_environment()
    key = stage_key("learn", {"epochs": 3})
    run.save_stage("learn", key, {"w": np.arange(4.0), "idx": np.array([3, 1], dtype=np.int32)}, {"loss": 0.5})
    run.write_text("imdp.drn", "// model\n")
    (path / "controller.npz").write_bytes(b"x")  # written by someone else, listed at the end
    run.finish({"q_yes": 0.9}, files=["controller.npz"])
    return run


def test_complete_run_round_trip(tmp_path: Path) -> None:
    run = finished_run(tmp_path / "run")
    opened = RunDir.open(tmp_path / "run")
    assert opened.is_complete and opened.meta == {"task": "t"}
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert manifest["format_version"] == RUN_FORMAT_VERSION and manifest["format"] == "dkl2prism-run"
    assert [s["name"] for s in manifest["stages"]] == ["learn"]
    assert {"task.toml", "environment.json", "imdp.drn", "controller.npz", "summary.json"} <= set(manifest["files"])
    assert load_summary(tmp_path / "run") == {"q_yes": 0.9} == load_summary(tmp_path / "run" / "summary.json")
    assert (tmp_path / "run" / "task.toml").read_text() == CONFIG
    env = json.loads((tmp_path / "run" / "environment.json").read_text())
    assert env["packages"]["numpy"] == np.__version__ and env["machine"]["cpu_count"] == os.cpu_count()
    assert env["config"] == CONFIG and "python" in env
    assert run.is_complete and not run.stray_temporaries()


def test_stage_saved_then_loaded_identically(tmp_path: Path) -> None:
    run = RunDir.create(tmp_path / "run", CONFIG)
    key = stage_key("posterior", "upstream", np.arange(3))
    arrays = {"mean_lo": np.array([[0.1, 1 / 3], [5e-324, -0.0]]), "n": np.array(7, dtype=np.int64),
              "mask": np.array([True, False]), "empty": np.zeros((0, 3))}
    assert not run.has_stage("posterior", key)
    run.save_stage("posterior", key, arrays, {"note": "x", "sizes": [1, 2]})
    assert run.has_stage("posterior", key)
    assert not run.has_stage("posterior", stage_key("posterior", "other"))
    loaded, meta = RunDir.open(tmp_path / "run", allow_incomplete=True).load_stage("posterior", key)
    assert meta == {"note": "x", "sizes": [1, 2]}
    assert set(loaded) == set(arrays)
    for k, v in arrays.items():
        assert loaded[k].dtype == v.dtype and loaded[k].shape == v.shape
        assert loaded[k].tobytes() == v.tobytes()  # bit-identical, -0.0 and subnormals included
    run.save_stage("empty", key, {}, {})  # a stage that only records that it ran
    assert run.load_stage("empty", key) == ({}, {})


def test_interrupted_stage_save_is_not_a_cached_stage(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    run = RunDir.create(tmp_path / "run", CONFIG)
    key = stage_key("bounds", 1)

    def broken_savez(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez", broken_savez)
    with pytest.raises(KeyboardInterrupt):
        run.save_stage("bounds", key, {"a": np.zeros(3)}, {})
    assert not run.has_stage("bounds", key)
    assert not list((tmp_path / "run" / "stages").rglob("*.*"))


def test_corrupted_stage_files_are_named(tmp_path: Path) -> None:
    run = RunDir.create(tmp_path / "run", CONFIG)
    key = stage_key("bounds", 1)
    run.save_stage("bounds", key, {"a": np.zeros(3)}, {})
    npz = tmp_path / "run" / "stages" / "bounds" / f"{key}.npz"
    npz.write_bytes(b"not a zip")
    with pytest.raises(RunDirError, match=rf"{key}\.npz are corrupted"):
        run.load_stage("bounds", key)
    (npz.with_suffix(".json")).write_text("{")
    with pytest.raises(RunDirError, match=rf"{key}\.json is corrupted"):
        run.load_stage("bounds", key)
    with pytest.raises(RunDirError, match="is not cached"):
        run.load_stage("bounds", stage_key("bounds", 2))


def test_open_refuses_what_is_not_a_run(tmp_path: Path) -> None:
    with pytest.raises(RunDirError, match="is not a directory"):
        RunDir.open(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RunDirError, match=r"not a dkl2prism run directory \(it has no manifest.json and no run files"):
        RunDir.open(tmp_path / "empty")
    with pytest.raises(RunDirError, match="not a dkl2prism run directory"):
        load_summary(tmp_path / "empty")


def test_incomplete_run_is_recognised(tmp_path: Path) -> None:
    run = RunDir.create(tmp_path / "run", CONFIG)
    run.save_stage("learn", stage_key("learn", 1), {"a": np.zeros(1)}, {})
    with pytest.raises(RunDirError, match="incomplete run"):
        RunDir.open(tmp_path / "run")
    with pytest.raises(RunDirError, match="incomplete run"):
        load_summary(tmp_path / "run")
    assert not RunDir.open(tmp_path / "run", allow_incomplete=True).is_complete


def test_corrupted_manifest_and_summary_are_named(tmp_path: Path) -> None:
    finished_run(tmp_path / "run")
    (tmp_path / "run" / "summary.json").write_text('{"q_yes": 0.9')
    with pytest.raises(RunDirError, match=r"run summary .*summary\.json is corrupted \(invalid JSON at line 1"):
        RunDir.open(tmp_path / "run")
    with pytest.raises(RunDirError, match=r"summary\.json is corrupted"):
        load_summary(tmp_path / "run")
    (tmp_path / "run" / "manifest.json").write_text("[1, 2")
    with pytest.raises(RunDirError, match=r"run manifest .*manifest\.json is corrupted"):
        RunDir.open(tmp_path / "run")
    (tmp_path / "run" / "manifest.json").write_text('{"hello": 1}')
    with pytest.raises(RunDirError, match=r"manifest\.json is corrupted \(not a dkl2prism run manifest\)"):
        RunDir.open(tmp_path / "run")


def test_incompatible_format_version_says_who_wrote_it(tmp_path: Path) -> None:
    finished_run(tmp_path / "run")
    path = tmp_path / "run" / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest.update(format_version=RUN_FORMAT_VERSION + 1, package_version="9.9.9")
    path.write_text(json.dumps(manifest))
    with pytest.raises(RunDirError, match=rf"written by dkl2prism 9\.9\.9 in run format {RUN_FORMAT_VERSION + 1}"):
        RunDir.open(tmp_path / "run")
    with pytest.raises(RunDirError, match="run format"):
        RunDir.create(tmp_path / "run", CONFIG)  # never resumes into a foreign format


def test_create_resumes_a_run_and_refuses_foreign_directories(tmp_path: Path) -> None:
    finished_run(tmp_path / "run")
    key = stage_key("learn", {"epochs": 3})
    again = RunDir.create(tmp_path / "run", CONFIG, {"task": "t"})
    assert not (tmp_path / "run" / "manifest.json").exists()  # incomplete until it finishes again
    assert again.has_stage("learn", key)  # cached stages survive
    arrays, meta = again.load_stage("learn", key)
    assert meta == {"loss": 0.5} and arrays["idx"].tolist() == [3, 1]
    again.finish()
    assert [s["name"] for s in RunDir.open(tmp_path / "run").manifest["stages"]] == ["learn"]  # type: ignore[index]

    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("precious")
    with pytest.raises(RunDirError, match="not empty and is not a dkl2prism run directory"):
        RunDir.create(tmp_path / "mine", CONFIG)
    (tmp_path / "user").mkdir()
    (tmp_path / "user" / "task.toml").write_text("mine")  # a task.toml alone does not make a run directory
    with pytest.raises(RunDirError, match="not empty and is not a dkl2prism run directory"):
        RunDir.create(tmp_path / "user", CONFIG)
    assert (tmp_path / "user" / "task.toml").read_text() == "mine"
    (tmp_path / "file").write_text("x")
    with pytest.raises(RunDirError, match="is not a directory"):
        RunDir.create(tmp_path / "file", CONFIG)


def test_manifest_refuses_to_list_missing_files(tmp_path: Path) -> None:
    run = RunDir.create(tmp_path / "run", CONFIG)
    with pytest.raises(RunDirError, match=r"\['imdp.drn'\] do not exist"):
        run.write_manifest(["imdp.drn"])
    assert not (tmp_path / "run" / "manifest.json").exists()


def test_load_summary_without_summary(tmp_path: Path) -> None:
    run = RunDir.create(tmp_path / "run", CONFIG)
    run.finish()
    with pytest.raises(RunDirError, match="has no summary.json"):
        load_summary(tmp_path / "run")


# ---------------------------------------------------------------------------------------------------
# the lock and the self-healing stage cache (issue 17)
# ---------------------------------------------------------------------------------------------------


def test_a_second_writer_is_refused_at_once_and_a_dead_holder_leaves_no_lock(tmp_path: Path) -> None:
    import time

    from dkl2prism.io.rundir import unlock_run_dir
    from tests.lock_holder import lock_held_by_another_process

    path = tmp_path / "run"
    finished_run(path)
    unlock_run_dir(path)  # this process is done writing
    with lock_held_by_another_process(path) as holder:
        t0 = time.monotonic()
        with pytest.raises(RunDirError, match=rf"is in use by process {holder.pid}; wait for it or choose another"):
            RunDir.create(path, CONFIG)
        assert time.monotonic() - t0 < 1.0  # at once, no waiting
        assert RunDir.open(path).is_complete  # readers take no lock, and the refused writer changed nothing
    RunDir.create(path, CONFIG)  # the kernel released the killed holder's lock
    unlock_run_dir(path)


@pytest.mark.parametrize("damage", ["truncated", "empty", "other arrays", "not a zip", "other values"])
def test_a_damaged_stage_file_is_recomputed_with_one_warning(tmp_path: Path, damage: str) -> None:
    run = RunDir.create(tmp_path / "run", CONFIG)
    key = stage_key("bounds", 1)
    run.save_stage("bounds", key, {"a": np.arange(1000.0)}, {"m": 1})
    npz = tmp_path / "run" / "stages" / "bounds" / f"{key}.npz"
    data = npz.read_bytes()
    if damage == "truncated":
        npz.write_bytes(data[: len(data) // 2])
    elif damage == "empty":
        npz.write_bytes(b"")
    elif damage == "other arrays":
        with open(npz, "wb") as f:
            np.savez(f, b=np.zeros(2))
    elif damage == "other values":  # a valid file with the right array names (say, another key's): the digest
        with open(npz, "wb") as f:
            np.savez(f, a=np.arange(1000.0) + 1.0)
    else:
        npz.write_bytes(b"not a zip")
    with pytest.warns(UserWarning, match=rf"{key}\.npz are corrupted .*: recomputing the stage") as record:
        assert not run.has_stage("bounds", key)
    assert len(record) == 1
    assert not npz.exists() and not npz.with_suffix(".json").exists()
    run.save_stage("bounds", key, {"a": np.arange(1000.0)}, {"m": 1})
    assert run.has_stage("bounds", key)
    arrays, meta = run.load_stage("bounds", key)
    assert np.array_equal(arrays["a"], np.arange(1000.0)) and meta == {"m": 1}
