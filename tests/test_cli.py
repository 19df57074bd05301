"""The command line on bad input: exit code 2, one message that names the thing and the fix, no traceback,
and nothing written. Internal errors: exit 1, one line asking for a report, the traceback kept in a log.
Help and the global options --quiet, --verbose, --log.

Every case goes through ``dkl2prism.cli.main([...])``; task files are the tiny fixtures in tests/fixtures/
(sys2d, plain GP, 64 cells) edited one line at a time, so that each case breaks exactly one thing.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from dkl2prism import cli
from dkl2prism.cli import EXIT_BAD_INPUT, EXIT_INTERNAL, main
from tests.paths import FIXTURES, TINY, TINY_DATA

# A hand-written IMDP (DRN, double intervals): state 0 can go to the goal state 1 or stay.
HAND_DRN = (
    "@type: MDP\n@value_type: double-interval\n@parameters\n\n@reward_models\n\n@nr_states\n2\n"
    "@nr_choices\n3\n@model\nstate 0 init\n  action go\n    0 : [0.2, 0.6]\n    1 : [0.4, 0.8]\n"
    "  action stay\n    0 : [1, 1]\nstate 1 goal\n  action go\n    1 : [1, 1]\n"
)


def run_cli(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def files_under(path: Path) -> dict[str, int]:
    """Every file below ``path`` with its modification time (ns): 'nothing written' is equality of these."""
    return {p.relative_to(path).as_posix(): p.stat().st_mtime_ns for p in sorted(path.rglob("*")) if p.is_file()}


def edited(tmp_path: Path, old: str, new: str, source: Path = TINY, name: str = "task.toml") -> Path:
    """A copy of a fixture task in tmp_path with one piece of text replaced (which must be there)."""
    text = source.read_text()
    assert old in text, f"fixture {source.name} has no {old!r}"
    dest = tmp_path / name
    dest.write_text(text.replace(old, new, 1))
    return dest


def assert_bad_input(rc: int, err: str, *patterns: str) -> None:
    assert rc == EXIT_BAD_INPUT, err
    assert err.startswith("error: "), err
    assert "Traceback" not in err, err
    for pat in patterns:
        assert re.search(pat, err, flags=re.S), f"{pat!r} not in {err!r}"


def run_rejected(capsys: pytest.CaptureFixture[str], tmp_path: Path, task: Path, *patterns: str,
                 extra: tuple[str, ...] = ()) -> str:
    """`dkl2prism run task` must fail with bad input and leave no run directory behind."""
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, "run", task, "--out", out, "--no-plots", *extra)
    assert_bad_input(rc, err, *patterns)
    assert not out.exists(), f"bad input wrote {files_under(out) if out.is_dir() else out}"
    return err


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One complete tiny run (a few seconds), shared by the export/check/run-directory cases."""
    out = tmp_path_factory.mktemp("run") / "tiny"
    assert main(["--quiet", "run", str(TINY), "--out", str(out), "--no-plots"]) == 0
    return out


def run_copy(finished_run: Path, tmp_path: Path) -> Path:
    dest = tmp_path / "run"
    shutil.copytree(finished_run, dest)
    return dest


# ---------------------------------------------------------------------------------------------------
# Task file


def test_task_file_missing(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    run_rejected(capsys, tmp_path, tmp_path / "nope.toml", r"task file .*nope\.toml does not exist")


def test_task_toml_syntax_error_names_the_line(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    task = edited(tmp_path, 'kind = "gp"', 'kind = "gp')  # unterminated string, line 17 of the fixture
    line = TINY.read_text().splitlines().index('kind = "gp"') + 1
    run_rejected(capsys, tmp_path, task, r"TOML syntax error", rf"line {line}\b")


def test_task_unknown_top_key_suggests_the_closest(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    task = edited(tmp_path, "seed = 0", "sed = 0")
    run_rejected(capsys, tmp_path, task, r"unknown key 'sed'", r"did you mean 'seed'")


def test_task_unknown_table_key_suggests_the_closest(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    task = edited(tmp_path, "gp_steps = 30", "gp_step = 30")
    run_rejected(capsys, tmp_path, task, r"unknown key 'gp_step' in \[model\]", r"did you mean 'gp_steps'")


def test_task_wrong_type_names_key_and_type(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    task = edited(tmp_path, "n_pred = 30", 'n_pred = "30"')
    run_rejected(capsys, tmp_path, task, r"'data\.n_pred' must be an integer", r"str")


def test_task_wrong_type_of_a_list(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    task = edited(tmp_path, "grid_step = [0.5, 0.5]", "grid_step = 0.5")
    run_rejected(capsys, tmp_path, task, r"abstraction\.grid_step' must be a list")


def test_task_missing_required_key(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    task = edited(tmp_path, 'formula = "G(!b) & F(a)"\n', "")
    run_rejected(capsys, tmp_path, task, r"missing required key 'formula'")


def test_task_grid_step_not_dividing_x(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    task = edited(tmp_path, "grid_step = [0.5, 0.5]", "grid_step = [0.3, 0.5]")
    run_rejected(capsys, tmp_path, task, r"grid step \[0\.3, 0\.5\] does not divide X", r"choose a step")


def test_task_region_outside_x(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    task = edited(tmp_path, "b = [[[1.0, 2.0], [1.0, 2.0]]]", "b = [[[1.0, 2.5], [1.0, 2.0]]]")
    run_rejected(capsys, tmp_path, task, r"regions\.b\[0\]", r"not inside X", r"clip it to X")


def test_task_overlapping_regions(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    task = edited(tmp_path, "b = [[[1.0, 2.0], [1.0, 2.0]]]", "b = [[[0.0, 2.0], [0.0, 2.0]]]")
    run_rejected(capsys, tmp_path, task, r"regions 'a' and 'b' overlap", r"make them disjoint")


def test_task_region_not_on_the_grid(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    task = edited(tmp_path, "b = [[[1.0, 2.0], [1.0, 2.0]]]", "b = [[[1.25, 2.0], [1.0, 2.0]]]")
    run_rejected(capsys, tmp_path, task, r"regions\.b\[0\] lower bound 1\.25 in dimension 0 is not on the grid",
                 r"multiple of the step")


@pytest.mark.parametrize("variance", ["0.0", "-1e-4"])
def test_task_non_positive_noise_variance(capsys: pytest.CaptureFixture[str], tmp_path: Path, variance: str) -> None:
    shutil.copy(FIXTURES / "tiny_data.csv", tmp_path)
    task = edited(tmp_path, "noise_var = [1e-4, 1e-4]", f"noise_var = [1e-4, {variance}]", source=TINY_DATA)
    run_rejected(capsys, tmp_path, task, r"noise variances must be positive")


def test_task_unknown_system(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    task = edited(tmp_path, 'system = "sys2d"', 'system = "sys2e"')
    run_rejected(capsys, tmp_path, task, r"unknown system 'sys2e'", r"models/")


def test_task_unknown_model_kind(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    task = edited(tmp_path, 'kind = "gp"', 'kind = "sdkl"')
    run_rejected(capsys, tmp_path, task, r"unknown model kind 'sdkl'", r"did you mean 's-dkl'")


@pytest.mark.parametrize("flag", ["--model-kind", "--model"])
def test_model_override_unknown_kind(capsys: pytest.CaptureFixture[str], tmp_path: Path, flag: str) -> None:
    run_rejected(capsys, tmp_path, TINY, r"--model-kind: model\.kind: unknown model kind 'fdkl'",
                 r"did you mean 'f-dkl'", extra=(flag, "fdkl"))


@pytest.mark.parametrize("flag", ["--refine-rounds", "--refinements"])
def test_negative_refinement_rounds(capsys: pytest.CaptureFixture[str], tmp_path: Path, flag: str) -> None:
    """The override's value is checked by the task's constructors: their message, naming the flag too."""
    err = run_rejected(capsys, tmp_path, TINY, r"--refine-rounds: refine\.rounds must be ≥ 0 and refine\.count > 0",
                       r"got rounds = -1, count = 200", extra=(flag, "-1"))
    assert len(err.strip().splitlines()) == 1


def test_zero_refine_count(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    run_rejected(capsys, tmp_path, TINY, r"--refine-count: refine\.rounds must be ≥ 0 and refine\.count > 0",
                 r"count = 0", extra=("--refine-count", "0"))


def test_accuracy_unknown_model_kind(capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = run_cli(capsys, "accuracy", TINY, "--models", "gp,sdkl")
    assert_bad_input(rc, err, r"--models: model\.kind: unknown model kind 'sdkl'", r"did you mean 's-dkl'")


@pytest.mark.parametrize("argv", [
    ["--model-kind", "f-dkl", "--refine-rounds", "2", "--refine-count", "7"],
    ["--model", "f-dkl", "--refinements", "2", "--refine-count", "7"],
])
def test_run_overrides_and_their_aliases(argv: list[str]) -> None:
    """The flags named as the task file's keys, and the older names kept as aliases, set the same values."""
    from dkl2prism.config import load_task

    args = cli.build_parser().parse_args(["run", str(TINY), *argv])
    task = cli._with_overrides(load_task(TINY), args)  # private: `run`'s overrides, checked without running a task
    assert (task.model.kind, task.refine.rounds, task.refine.count) == ("f-dkl", 2, 7)
    assert task.problem == load_task(TINY).problem


def test_compute_flags_set_the_compute_section(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """--dask / --workers / --device set [compute]; --workers alone asks for a local cluster; a bad value is
    refused before anything runs, naming the flag."""
    from dkl2prism.config import ComputeConfig, load_task

    def compute(*argv: str) -> ComputeConfig:
        args = cli.build_parser().parse_args(["run", str(TINY), *argv])
        return cli._with_overrides(load_task(TINY), args).compute

    assert compute() == ComputeConfig()
    assert compute("--workers", "3") == ComputeConfig(scheduler="local", workers=3)
    assert compute("--dask", "tcp://127.0.0.1:8786") == ComputeConfig(scheduler="tcp://127.0.0.1:8786")
    assert compute("--device", "cuda").device == "cuda"
    run_rejected(capsys, tmp_path, TINY, r"--workers: compute\.workers must be ≥ 1, got 0", extra=("--workers", "0"))
    run_rejected(capsys, tmp_path, TINY, r"--dask: compute\.scheduler must be", extra=("--dask", "lokal"))


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="a CUDA GPU is visible: device = 'cuda' runs")
def test_cuda_without_a_gpu_is_refused_before_anything_is_written(capsys: pytest.CaptureFixture[str],
                                                                 tmp_path: Path) -> None:
    """compute.device = 'cuda' where torch sees no GPU: a ConfigError naming what was asked and what exists,
    from the flag and from a task file, and no run directory."""
    run_rejected(capsys, tmp_path, TINY, r"compute\.device = 'cuda' was asked, but torch\.cuda\.is_available\(\) "
                 r"is False here \(torch .* (built without CUDA|sees no GPU)\); use device = 'cpu'",
                 extra=("--device", "cuda"))
    task = tmp_path / "cuda.toml"
    task.write_text(TINY.read_text() + '\n[compute]\ndevice = "cuda"\n')
    run_rejected(capsys, tmp_path, task, r"compute\.device = 'cuda' was asked")


def test_out_is_a_foreign_directory(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("my own files")
    before = files_under(out)
    rc, _, err = run_cli(capsys, "run", TINY, "--out", out, "--no-plots")
    assert_bad_input(rc, err, r"is not empty and is not a dkl2prism run directory", r"choose an empty")
    assert files_under(out) == before


# ---------------------------------------------------------------------------------------------------
# Formula


def test_formula_syntax_error_names_the_position(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    task = edited(tmp_path, 'formula = "G(!b) & F(a)"', 'formula = "G(!b) & & F(a)"')
    run_rejected(capsys, tmp_path, task, r"syntax error in LTLf formula", r"at character 8")


def test_formula_proposition_without_region(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    task = edited(tmp_path, 'formula = "G(!b) & F(a)"', 'formula = "G(!b) & F(goal)"')
    run_rejected(capsys, tmp_path, task, r"'goal' that name no region", r"the regions are: a, b")


def test_mona_missing(capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from dkl2prism.spec import dfa as dfa_module

    monkeypatch.setattr(dfa_module.shutil, "which", lambda name, *a, **k: None)
    run_rejected(capsys, tmp_path, TINY, r"mona is not installed", r"apt-get install -y mona")


def test_mona_timeout(capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from dkl2prism.spec import dfa as dfa_module

    def slow_run(cmd, *args, timeout=None, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        raise subprocess.TimeoutExpired(cmd, timeout)

    monkeypatch.setattr(dfa_module.subprocess, "run", slow_run)
    run_rejected(capsys, tmp_path, TINY, r"MONA did not finish within 30 s", r"simplify the formula")


def test_unsatisfiable_formula_is_a_warning_not_an_error(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    task = edited(tmp_path, 'formula = "G(!b) & F(a)"', 'formula = "F(a) & G(!a)"')
    rc, out, err = run_cli(capsys, "run", task, "--out", tmp_path / "out", "--no-plots")
    assert rc == 0, err
    assert re.search(r"WARNING: LTLf formula .* is unsatisfiable", err)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    final = summary["final"]
    assert final["q_yes"] == 0.0 and final["q_no"] == pytest.approx(1.0)  # trivially: no state satisfies it


def test_valid_formula_is_a_warning_not_an_error(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    (tmp_path / "m.drn").write_text(HAND_DRN)
    rc, out, err = run_cli(capsys, "check", tmp_path / "m.drn", "--formula", "F(goal) | G(!goal)")
    assert rc == 0, err
    assert re.search(r"WARNING: LTLf formula .* is satisfied by every trace", err)
    assert "p_lo in [1.000000, 1.000000]" in out


# ---------------------------------------------------------------------------------------------------
# Data file (the task gives the system by numbers and names tiny_data.csv beside it)


def data_task(tmp_path: Path, csv_text: str | None = None, name: str = "tiny_data.csv") -> Path:
    task = edited(tmp_path, 'file = "tiny_data.csv"', f'file = "{name}"', source=TINY_DATA)
    if csv_text is not None:
        (tmp_path / name).write_text(csv_text)
    return task


def good_rows() -> list[str]:
    return [ln for ln in (FIXTURES / "tiny_data.csv").read_text().splitlines() if ln and not ln.startswith("#")]


def test_data_file_missing(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    run_rejected(capsys, tmp_path, data_task(tmp_path), r"data file .*tiny_data\.csv does not exist")


def test_data_file_unreadable_format(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    task = data_task(tmp_path, "PK\x03\x04 not a spreadsheet", name="data.xlsx")
    run_rejected(capsys, tmp_path, task, r"unreadable format '\.xlsx'", r"give a \.csv or \.npz")


def test_data_file_corrupt_npz(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    task = data_task(tmp_path, "this is not a zip archive", name="data.npz")
    run_rejected(capsys, tmp_path, task, r"cannot read as NPZ")


def test_data_file_npz_without_arrays(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    task = data_task(tmp_path, name="data.npz")
    np.savez(tmp_path / "data.npz", x=np.zeros((4, 2)), y=np.zeros((4, 2)))
    run_rejected(capsys, tmp_path, task, r"needs arrays 'x', 'u' and 'x_next'")


def test_data_file_wrong_column_count(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    rows = good_rows()
    rows[5] = rows[5].rsplit(",", 1)[0]  # file line 6 (header is line 1): one column short
    run_rejected(capsys, tmp_path, data_task(tmp_path, "\n".join(rows) + "\n"),
                 r"row 6 has 4 columns, expected 5")


def test_data_file_not_a_number(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    rows = good_rows()
    rows[3] = "abc," + rows[3].split(",", 1)[1]
    run_rejected(capsys, tmp_path, data_task(tmp_path, "\n".join(rows) + "\n"), r"row 4, column 1 is not a number")


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_data_file_nan_or_inf_names_the_row(capsys: pytest.CaptureFixture[str], tmp_path: Path, value: str) -> None:
    rows = good_rows()
    parts = rows[10].split(",")
    parts[4] = value
    rows[10] = ",".join(parts)
    run_rejected(capsys, tmp_path, data_task(tmp_path, "\n".join(rows) + "\n"),
                 r"row 11\b", r"column 5 is NaN or infinite", r"remove or repair")


def test_data_file_unknown_action(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    rows = good_rows()
    parts = rows[7].split(",")
    parts[2] = "7"
    rows[7] = ",".join(parts)
    run_rejected(capsys, tmp_path, data_task(tmp_path, "\n".join(rows) + "\n"),
                 r"unknown action id 7", r"action ids are 0\.\.3")


def test_data_file_fewer_points_than_d_pred(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    rows = good_rows()
    header, body = rows[0], rows[1:]
    body = [r for r in body if r.split(",")[2] != "3"] + [r for r in body if r.split(",")[2] == "3"][:10]
    run_rejected(capsys, tmp_path, data_task(tmp_path, "\n".join([header, *body]) + "\n"),
                 r"action a4 \(id 3\) has 10 points, fewer than data\.n_pred = 30", r"give more data")


def test_data_file_all_points_outside_x(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    rows = [f"{10 + i},{10 + i},{i % 4},{11 + i},{11 + i}" for i in range(200)]
    run_rejected(capsys, tmp_path, data_task(tmp_path, "\n".join(rows) + "\n"), r"all 200 points lie outside X")


def test_data_file_empty(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    run_rejected(capsys, tmp_path, data_task(tmp_path, "# nothing here\n"), r"the file is empty")


def test_task_by_numbers_needs_a_data_file(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    task = edited(tmp_path, 'file = "tiny_data.csv"\n', "", source=TINY_DATA)
    run_rejected(capsys, tmp_path, task, r"a system given by numbers needs data\.file")


# ---------------------------------------------------------------------------------------------------
# IMDP files given to `check`


def check_rejected(capsys: pytest.CaptureFixture[str], tmp_path: Path, file: Path, formula: str,
                   *patterns: str) -> None:
    before = files_under(tmp_path)
    rc, _, err = run_cli(capsys, "check", file, "--formula", formula, "--json", tmp_path / "res.json")
    assert_bad_input(rc, err, *patterns)
    assert files_under(tmp_path) == before


def test_check_hand_written_drn(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """The good case the bad ones are edits of: P(F goal) from state 0 is exactly 1 (go until it arrives)."""
    (tmp_path / "m.drn").write_text(HAND_DRN)
    rc, out, err = run_cli(capsys, "check", tmp_path / "m.drn", "--formula", "F(goal)", "--json", tmp_path / "r.json")
    assert rc == 0, err
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["p_lo"][0] == pytest.approx(1.0, abs=1e-5) and res["p_hi"][0] == pytest.approx(1.0, abs=1e-5)
    # the same engine and record as `run` (issue 12): certified, with the optimality gap
    assert res["synthesis"]["certified"] is True and res["p_star"][0] >= res["p_lo"][0]
    assert "optimality gap" in out and "certified" in out


def test_check_malformed_drn_line(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    text = HAND_DRN.replace("    1 : [0.4, 0.8]", "    1 : [0.4; 0.8]")
    line = text.splitlines().index("    1 : [0.4; 0.8]") + 1
    (tmp_path / "m.drn").write_text(text)
    check_rejected(capsys, tmp_path, tmp_path / "m.drn", "F(goal)", rf"m\.drn.*line {line}\b")


def test_check_drn_interval_without_distribution(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    (tmp_path / "m.drn").write_text(HAND_DRN.replace("    1 : [0.4, 0.8]", "    1 : [0.1, 0.3]"))
    check_rejected(capsys, tmp_path, tmp_path / "m.drn", "F(goal)", r"state 0, action go\) admits no distribution")


def test_check_drn_lower_above_one(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    (tmp_path / "m.drn").write_text(HAND_DRN.replace("    0 : [0.2, 0.6]", "    0 : [0.7, 0.9]"))
    check_rejected(capsys, tmp_path, tmp_path / "m.drn", "F(goal)", r"state 0, action go\) admits no distribution")


def test_check_labels_missing_for_the_formula(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    (tmp_path / "m.drn").write_text(HAND_DRN)
    check_rejected(capsys, tmp_path, tmp_path / "m.drn", "F(goal) & G(!obstacle)", r"'obstacle'", r"name no region")


def test_check_malformed_prism_tra_line(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                        finished_run: Path) -> None:
    for suffix in ("tra", "lab", "sta"):
        shutil.copy(finished_run / f"imdp.{suffix}", tmp_path / f"m.{suffix}")
    lines = (tmp_path / "m.tra").read_text().splitlines()
    lines[3] = lines[3].replace("[", "(")
    (tmp_path / "m.tra").write_text("\n".join(lines) + "\n")
    check_rejected(capsys, tmp_path, tmp_path / "m.tra", "F(a)", r"m\.tra.*line 4\b")


def test_check_prism_without_lab(capsys: pytest.CaptureFixture[str], tmp_path: Path, finished_run: Path) -> None:
    for suffix in ("tra", "sta"):
        shutil.copy(finished_run / f"imdp.{suffix}", tmp_path / f"m.{suffix}")
    check_rejected(capsys, tmp_path, tmp_path / "m.tra", "F(a)", r"m\.lab", r"does not exist")


def test_check_missing_and_unknown_files(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    check_rejected(capsys, tmp_path, tmp_path / "none.drn", "F(a)", r"none\.drn does not exist")
    (tmp_path / "m.txt").write_text("hello")
    check_rejected(capsys, tmp_path, tmp_path / "m.txt", "F(a)", r"unknown IMDP file type '\.txt'")


def test_check_bad_formula(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    (tmp_path / "m.drn").write_text(HAND_DRN)
    check_rejected(capsys, tmp_path, tmp_path / "m.drn", "F(goal", r"syntax error in LTLf formula")


# ---------------------------------------------------------------------------------------------------
# Run directories given to `export` / `validate`


def export_rejected(capsys: pytest.CaptureFixture[str], run_dir: Path, *patterns: str) -> None:
    before = files_under(run_dir) if run_dir.is_dir() else None
    rc, _, err = run_cli(capsys, "export", run_dir, "--format", "all")
    assert_bad_input(rc, err, *patterns)
    if before is not None:
        assert files_under(run_dir) == before


def test_export_works_on_a_finished_run(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                        finished_run: Path) -> None:
    rc, _, err = run_cli(capsys, "export", finished_run, "--format", "all", "--to", tmp_path / "exp")
    assert rc == 0, err
    assert (tmp_path / "exp" / "imdp.drn").read_bytes() == (finished_run / "imdp.drn").read_bytes()
    assert (tmp_path / "exp" / "imdp.tra").read_bytes() == (finished_run / "imdp.tra").read_bytes()


def test_export_not_a_run_directory(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("not a run")
    export_rejected(capsys, tmp_path, r"is not a dkl2prism run directory", r"--out")
    export_rejected(capsys, tmp_path / "missing", r"is not a directory")


def test_export_incompatible_version(capsys: pytest.CaptureFixture[str], tmp_path: Path, finished_run: Path) -> None:
    run = run_copy(finished_run, tmp_path)
    manifest = json.loads((run / "manifest.json").read_text())
    manifest["format_version"] = 99
    (run / "manifest.json").write_text(json.dumps(manifest))
    export_rejected(capsys, run, r"run format 99", r"rerun the task or use the dkl2prism version that wrote it")


def test_export_corrupted_summary(capsys: pytest.CaptureFixture[str], tmp_path: Path, finished_run: Path) -> None:
    run = run_copy(finished_run, tmp_path)
    text = (run / "summary.json").read_text()
    (run / "summary.json").write_text(text[: len(text) // 2])
    export_rejected(capsys, run, r"run summary .*summary\.json is corrupted \(invalid JSON at line \d+")


def test_export_corrupted_manifest(capsys: pytest.CaptureFixture[str], tmp_path: Path, finished_run: Path) -> None:
    run = run_copy(finished_run, tmp_path)
    (run / "manifest.json").write_text('{"format": "something else"}')
    export_rejected(capsys, run, r"manifest\.json is corrupted", r"rerun the task")


def test_export_incomplete_run(capsys: pytest.CaptureFixture[str], tmp_path: Path, finished_run: Path) -> None:
    run = run_copy(finished_run, tmp_path)
    (run / "manifest.json").unlink()
    export_rejected(capsys, run, r"holds an incomplete run", r"rerun the task with the same --out to resume")


def test_export_malformed_drn_in_the_run(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                         finished_run: Path) -> None:
    run = run_copy(finished_run, tmp_path)
    lines = (run / "imdp.drn").read_text().splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.strip().startswith("1 : ["))
    lines[i] = lines[i].replace("[", "{")
    (run / "imdp.drn").write_text("\n".join(lines) + "\n")
    before = files_under(tmp_path)
    rc, _, err = run_cli(capsys, "export", run, "--format", "prism", "--to", tmp_path / "exp")
    assert_bad_input(rc, err, rf"imdp\.drn.*line {i + 1}\b")
    assert files_under(tmp_path) == before and not (tmp_path / "exp").exists()


def test_validate_bad_numbers(capsys: pytest.CaptureFixture[str], finished_run: Path) -> None:
    before = files_under(finished_run)
    rc, _, err = run_cli(capsys, "validate", finished_run, "--cells", "0")
    assert_bad_input(rc, err, r"--cells must be positive, got 0")
    assert files_under(finished_run) == before


def test_validate_not_a_run_directory(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    rc, _, err = run_cli(capsys, "validate", tmp_path)
    assert_bad_input(rc, err, r"not a dkl2prism run directory")
    assert files_under(tmp_path) == {}


# ---------------------------------------------------------------------------------------------------
# Internal errors


def test_internal_error_is_one_line_with_the_traceback_in_the_run_log(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from dkl2prism.learning import stage as learn_stage

    def broken(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        raise RuntimeError("simulated bug in a stage")

    monkeypatch.setattr(learn_stage, "learn", broken)
    out = tmp_path / "out"
    log = tmp_path / "session.log"
    rc, _, err = run_cli(capsys, "--log", log, "run", TINY, "--out", out, "--no-plots")
    assert rc == EXIT_INTERNAL
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("internal error (RuntimeError: simulated bug in a stage)")
    assert "This is a bug in dkl2prism; please report it" in last and str(out / "crash.log") in last
    for kept in (out / "crash.log", log):
        text = kept.read_text()
        assert "Traceback" in text and "RuntimeError: simulated bug in a stage" in text and "def broken" not in err
    assert not (out / "manifest.json").exists()  # the run is recognisably incomplete


def test_internal_error_without_run_directory_goes_to_the_log(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import dkl2prism.export.check

    def broken(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        raise ValueError("bug while checking")

    monkeypatch.setattr(dkl2prism.export.check, "check_file", broken)
    monkeypatch.chdir(tmp_path)
    rc, _, err = run_cli(capsys, "check", tmp_path / "m.drn", "--formula", "F(a)")
    assert rc == EXIT_INTERNAL and "Traceback" not in err and "please report it" in err
    assert "ValueError: bug while checking" in (tmp_path / "dkl2prism-crash.log").read_text()


# ---------------------------------------------------------------------------------------------------
# Help and global options


@pytest.mark.parametrize("argv", [["--help"], *[[c, "--help"] for c in ("run", "accuracy", "export", "check",
                                                                        "validate")]])
def test_help_completes(capsys: pytest.CaptureFixture[str], argv: list[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: dkl2prism") and len(out) > 200


def test_help_through_the_console_script(root: Path) -> None:
    """`python -m dkl2prism --help` in a fresh interpreter (imports nothing heavy, exits 0)."""
    import sys

    proc = subprocess.run([sys.executable, "-m", "dkl2prism", "--help"], cwd=root, capture_output=True, text=True,
                          timeout=60, check=False)
    assert proc.returncode == 0 and "run" in proc.stdout and "check" in proc.stdout


def test_usage_errors_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    for argv in ([], ["frobnicate"], ["run"], ["run", "t.toml", "--refinements", "many"]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == EXIT_BAD_INPUT
        assert "usage:" in capsys.readouterr().err
    # --formula is optional (an exported product file needs none): a missing file is the error then
    assert main(["check", "x.drn"]) == EXIT_BAD_INPUT
    assert "x.drn does not exist" in capsys.readouterr().err


@pytest.mark.parametrize("before", [True, False])
def test_quiet_and_verbose_together_is_bad_input(capsys: pytest.CaptureFixture[str], before: bool) -> None:
    """Given in one place they are a mutually exclusive group: argparse's usage error (exit 2)."""
    argv = ["--quiet", "--verbose", "run", str(TINY)] if before else ["run", str(TINY), "--quiet", "--verbose"]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == EXIT_BAD_INPUT
    assert "argument --verbose: not allowed with argument --quiet" in capsys.readouterr().err


@pytest.mark.parametrize("command,defaults", [
    ("validate", ["--cells CELLS      cells to sample (default: 60)", "(default: 200)", "(default: 0)"]),
    ("accuracy", ["(default: all)", "(default: 100000)"]),
    ("export", ["(default: all)"]),
    ("check", ["(default: 1e-06)"]),
    ("run", ["--model-kind KIND, --model KIND", "--refine-rounds N, --refinements N", "--refine-count K",
             "default: the task file's value", "task overrides:", "output:"]),
])
def test_help_shows_defaults_groups_and_aliases(capsys: pytest.CaptureFixture[str], command: str,
                                                defaults: list[str]) -> None:
    with pytest.raises(SystemExit):
        main([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines where the terminal ends
    for expected in defaults:
        assert " ".join(expected.split()) in text, expected
    assert "global options (before or after the command):" in text and "[--quiet | --verbose]" in text
    assert "(default: None)" not in text and "(default: False)" not in text


def test_unwritable_log_is_bad_input(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    rc, _, err = run_cli(capsys, "--log", tmp_path / "no" / "such" / "dir.log", "check", "x.drn", "--formula", "F(a)")
    assert_bad_input(rc, err, r"cannot open the log file", r"writable path")


def test_quiet_verbose_and_log(capsys: pytest.CaptureFixture[str], tmp_path: Path, finished_run: Path) -> None:
    """Re-running a finished run (everything cached, about a second) with each option."""
    run = run_copy(finished_run, tmp_path)
    log = tmp_path / "run.log"
    rc, out, err = run_cli(capsys, "--quiet", "--log", log, "run", TINY, "--out", run, "--no-plots")
    assert rc == 0, err
    assert err == ""  # quiet: no stage lines (and no third-party deprecation noise)
    assert "Q^yes %" in out  # the final table still comes
    text = log.read_text()
    assert "[learn] learning: cached" in text and "[transitions] transition intervals: cached" in text
    assert "partition: 64 cells" in text and "Q^yes %" in text  # the log holds everything, whatever --quiet says

    rc, out, normal = run_cli(capsys, "run", TINY, "--out", run, "--no-plots")
    assert rc == 0 and "[learn] learning: cached" in normal and "IMDP:" not in normal
    rc, out, verbose = run_cli(capsys, "--verbose", "run", TINY, "--out", run, "--no-plots")
    assert rc == 0 and "IMDP: 66 states" in verbose and "[learn] learning: cached" in verbose
    assert len(verbose.splitlines()) > len(normal.splitlines())


def test_main_restores_warning_state(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    import warnings

    shown = warnings.showwarning
    filters = list(warnings.filters)
    run_cli(capsys, "check", tmp_path / "m.drn", "--formula", "F(a)")
    assert warnings.showwarning is shown and warnings.filters == filters


def test_cli_module_exit_codes() -> None:
    assert (cli.EXIT_BAD_INPUT, cli.EXIT_INTERNAL, cli.EXIT_INTERRUPTED) == (2, 1, 130)


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    import dkl2prism

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"dkl2prism {dkl2prism.__version__}"


def test_validate_is_refused_while_another_process_writes_the_run(capsys: pytest.CaptureFixture[str],
                                                                  finished_run: Path, tmp_path: Path) -> None:
    """validate writes validation.json and plots into the run: it takes the run directory's lock, so it
    stops at once (exit 2, the holder's PID) while a run or export holds it, and writes nothing."""
    from tests.lock_holder import lock_held_by_another_process

    run = run_copy(finished_run, tmp_path)
    with lock_held_by_another_process(run) as holder:
        before = files_under(run)
        rc, _, err = run_cli(capsys, "validate", run, "--cells", "4", "--runs", "10")
        assert_bad_input(rc, err, rf"is in use by process {holder.pid}; wait for it or choose another")
        assert files_under(run) == before
    rc, _, _ = run_cli(capsys, "validate", run, "--cells", "4", "--runs", "10")  # the holder is gone
    assert rc == 0 and (run / "validation.json").is_file()


def test_global_options_work_after_the_command_too(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                   finished_run: Path) -> None:
    """`dkl2prism run ... --quiet --log FILE` means what `dkl2prism --quiet --log FILE run ...` does, and
    --quiet with --verbose is refused in whichever places they are given."""
    run = run_copy(finished_run, tmp_path)
    log = tmp_path / "after.log"
    rc, out, err = run_cli(capsys, "run", TINY, "--out", run, "--no-plots", "--quiet", "--log", log)
    assert rc == 0 and err == "" and "Q^yes %" in out
    assert "[learn] learning: cached" in log.read_text()
    rc, _, err = run_cli(capsys, "--quiet", "run", TINY, "--out", run, "--verbose")
    assert_bad_input(rc, err, r"--quiet and --verbose")
    rc, _, err = run_cli(capsys, "export", run, "--format", "drn", "--to", tmp_path / "exp", "--quiet")
    assert rc == 0 and err == "" and (tmp_path / "exp" / "product.drn").is_file()
