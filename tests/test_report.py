"""Terminal output through ``logging`` (dkl2prism/report.py): the levels of --quiet/default/--verbose, no line
twice when the caller configured the root logger too, the --log file, what a library caller sees without any
configuration, and the progress protocol ``cb(message, done, total)``."""

from __future__ import annotations

import gc
import io
import logging
import re
import subprocess
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from dkl2prism.cli import main
from dkl2prism.report import LOGGER_NAME, Reporter
from tests.paths import ROOT, TINY

PACKAGE_LOG = logging.getLogger(LOGGER_NAME)


class Terminal(io.StringIO):
    """A stream that says it is a terminal (tqdm draws its bar only there)."""

    def isatty(self) -> bool:
        return True


@pytest.fixture(autouse=True)
def no_handler_left() -> Iterator[None]:
    """Every test leaves the package logger as it found it: no handler of ours, propagating, level unset."""
    yield
    gc.collect()
    assert PACKAGE_LOG.handlers == [] and PACKAGE_LOG.propagate and PACKAGE_LOG.level == logging.NOTSET


def say_everything(rep: Reporter) -> None:
    with rep.stage("learn", "learning"):
        rep.debug("a debug line")
        rep.progress("learn")("step 1/2", 1, 2)
    rep.info("an info line")
    rep.warn("a warning")


# ---------------------------------------------------------------------------------------------------
# A Reporter with a stream


@pytest.mark.parametrize(("flags", "want"), [
    ({}, ["[learn] learning ...", "[learn] done in", "an info line", "WARNING: a warning"]),
    ({"quiet": True}, ["WARNING: a warning"]),
    ({"verbose": True}, ["[learn] learning ...", "  a debug line", "  learn: step 1/2", "[learn] done in",
                         "an info line", "WARNING: a warning"]),
])
def test_reporter_levels(flags: dict[str, bool], want: list[str]) -> None:
    out = io.StringIO()
    with Reporter(stream=out, **flags) as rep:
        say_everything(rep)
    lines = out.getvalue().splitlines()
    assert len(lines) == len(want) and all(line.startswith(w) for line, w in zip(lines, want)), lines
    assert set(rep.timings) == {"learn"}


def test_a_cached_stage_is_one_line_and_counts_zero_time() -> None:
    out = io.StringIO()
    with Reporter(stream=out) as rep, rep.stage("transitions", "transition intervals", cached=True):
        pass
    assert out.getvalue() == "[transitions] transition intervals: cached\n" and rep.timings == {"transitions": 0.0}


def test_no_line_twice_with_a_root_handler_and_root_gets_them_after_close() -> None:
    root_out, ours = io.StringIO(), io.StringIO()
    root = logging.getLogger()
    handler = logging.StreamHandler(root_out)
    old_level = root.level
    root.addHandler(handler)
    root.setLevel(logging.DEBUG)
    try:
        with Reporter(stream=ours) as rep:
            rep.info("once")
        assert ours.getvalue() == "once\n" and "once" not in root_out.getvalue()
        rep.info("to the root")  # closed: the records propagate again, to the caller's own handlers
        assert "to the root" in root_out.getvalue() and "to the root" not in ours.getvalue()
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)


def test_a_dropped_reporter_lets_go_of_its_stream() -> None:
    out = io.StringIO()
    Reporter(stream=out).info("while alive")
    gc.collect()
    assert out.getvalue() == "while alive\n" and PACKAGE_LOG.handlers == []


def test_two_reporters_with_streams_keep_the_logger_open_until_the_last_closes() -> None:
    a, b = io.StringIO(), io.StringIO()
    with Reporter(stream=a, verbose=True) as ra:
        with Reporter(stream=b, quiet=True):
            ra.debug("d")
            ra.warn("w")
        assert not PACKAGE_LOG.propagate
        ra.debug("after")
    assert a.getvalue() == "  d\nWARNING: w\n  after\n" and b.getvalue() == "WARNING: w\n"


# ---------------------------------------------------------------------------------------------------
# Without a stream: records only


def test_without_a_stream_the_records_go_to_the_callers_logging(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG, logger=LOGGER_NAME)
    rep = Reporter(quiet=True)
    assert PACKAGE_LOG.handlers == []
    say_everything(rep)
    got = [(r.name, r.levelname, r.getMessage()) for r in caplog.records]
    assert ("dkl2prism", "INFO", "[learn] learning ...") in got and ("dkl2prism", "WARNING", "a warning") in got
    assert ("dkl2prism.progress", "DEBUG", "learn: step 1/2") in got


def test_without_any_logging_configuration_only_warnings_show() -> None:
    """What `run_task(task, out)` prints when the caller configured nothing (README, Python API)."""
    code = ("from dkl2prism.report import Reporter\nr = Reporter()\nwith r.stage('learn', 'learning'):\n"
            "    r.debug('d'); r.progress('learn')('m', 1, 2)\nr.info('i'); r.warn('w')\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60,
                          check=True)
    assert proc.stderr == "w\n" and proc.stdout == ""


# ---------------------------------------------------------------------------------------------------
# Progress


def test_progress_moves_a_bar_on_a_terminal() -> None:
    term = Terminal()
    with Reporter(stream=term) as rep:
        cb = rep.progress("transitions")
        cb("transition rows 2/4 (50 %)", 2, 4)
        drawn = term.getvalue()
        cb("transition rows 4/4 (100 %)", 4, 4)
    assert "transitions" in drawn and "2/4" in drawn
    assert "transition rows" not in term.getvalue()  # messages are debug lines, not shown at info level


@pytest.mark.parametrize(("stream", "flags"), [(io.StringIO, {}), (Terminal, {"quiet": True})])
def test_no_bar_off_a_terminal_or_when_quiet(stream: type[io.StringIO], flags: dict[str, bool]) -> None:
    out = stream()
    with Reporter(stream=out, **flags) as rep:
        rep.progress("relaxation")("1/4 actions", 1, 4)
    assert out.getvalue() == ""


def test_verbose_shows_every_message_as_a_line_and_no_bar() -> None:
    term = Terminal()
    with Reporter(stream=term, verbose=True) as rep:
        cb = rep.progress("relaxation")
        cb("1/2 actions", 1, 2)
        cb("2/2 actions", 2, 2)
    assert term.getvalue() == "  relaxation: 1/2 actions\n  relaxation: 2/2 actions\n"


def test_a_message_without_counts_is_logged_and_draws_nothing() -> None:
    term, loud = Terminal(), io.StringIO()
    with Reporter(stream=term) as rep:
        rep.progress("synthesis")("building Storm model")
    with Reporter(stream=loud, verbose=True) as rep:
        rep.progress("synthesis")("building Storm model")
    assert term.getvalue() == "" and loud.getvalue() == "  synthesis: building Storm model\n"


# ---------------------------------------------------------------------------------------------------
# The command line


@pytest.fixture
def fake_run(monkeypatch: pytest.MonkeyPatch) -> None:
    """`dkl2prism run` with the pipeline replaced by one that reports one line of every kind."""
    import dkl2prism.runner
    import dkl2prism.summary

    def run_task(task: Any, out: Any, rep: Reporter, plots: bool = True) -> Any:
        say_everything(rep)
        warnings.warn("a Python warning", UserWarning, stacklevel=1)
        return SimpleNamespace(summary={})

    monkeypatch.setattr(dkl2prism.runner, "run_task", run_task)
    monkeypatch.setattr(dkl2prism.summary, "summary_table", lambda summary: "THE TABLE")


def cli(capsys: pytest.CaptureFixture[str], tmp_path: Path, *flags: str) -> tuple[int, str, str]:
    rc = main([*flags, "run", str(TINY), "--out", str(tmp_path / "run"), "--no-plots"])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.parametrize(("flag", "want"), [
    (None, ["[learn] learning ...", "[learn] done in", "an info line", "WARNING: a warning",
            "WARNING: a Python warning"]),
    ("--quiet", ["WARNING: a warning", "WARNING: a Python warning"]),
    ("--verbose", ["[learn] learning ...", "  a debug line", "  learn: step 1/2", "[learn] done in",
                   "an info line", "WARNING: a warning", "WARNING: a Python warning"]),
])
def test_cli_levels(capsys: pytest.CaptureFixture[str], tmp_path: Path, fake_run: None, flag: str | None,
                    want: list[str]) -> None:
    rc, out, err = cli(capsys, tmp_path, *([flag] if flag else []))
    assert rc == 0 and out == "THE TABLE\n"
    lines = err.splitlines()
    assert len(lines) == len(want) and all(line.startswith(w) for line, w in zip(lines, want)), err


def test_cli_prints_each_line_once_when_the_root_logger_prints_to_stderr_too(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, fake_run: None
) -> None:
    root = logging.getLogger()
    handler = logging.StreamHandler(sys.stderr)  # capsys's stream, like the terminal of a caller
    handler.setFormatter(logging.Formatter("ROOT %(message)s"))
    old_level = root.level
    root.addHandler(handler)
    root.setLevel(logging.DEBUG)
    try:
        rc, _, err = cli(capsys, tmp_path)
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)
    assert rc == 0 and err.count("an info line") == 1 and err.count("a warning") == 1 and "ROOT" not in err, err


def test_cli_log_file_holds_everything_whatever_quiet_says(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                           fake_run: None) -> None:
    log = tmp_path / "session.log"
    rc, out, err = cli(capsys, tmp_path, "--quiet", "--log", str(log))
    assert rc == 0 and out == "THE TABLE\n"
    assert err == "WARNING: a warning\nWARNING: a Python warning\n"
    text = log.read_text()
    for line in ("INFO dkl2prism --quiet --log", "DEBUG a debug line", "DEBUG learn: step 1/2",
                 "INFO [learn] done in", "WARNING a warning", "INFO THE TABLE"):
        assert line in text, text
    assert all(re.match(r"\d{4}-\d\d-\d\d ", line) for line in text.splitlines()), text
