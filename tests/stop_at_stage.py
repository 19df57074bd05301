"""Run the dkl2prism command line, held at the start of one stage, so that a test can signal it there
(tests/test_resume.py).

    python -m tests.stop_at_stage <stage> <marker-file> <seconds> -- <dkl2prism arguments>

(from the repository root, so that the package it runs is the checkout's, as ``python -m dkl2prism`` finds it).

When stage ``<stage>`` starts (computed, not read from the cache), the process writes its PID to
``<marker-file>`` and sleeps for ``<seconds>`` inside the stage; everything else is ``python -m dkl2prism``
with those arguments: the same ``main()``, exit codes and output.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from dkl2prism import cli
from dkl2prism.report import Reporter


def hold_at(stage: str, marker: Path, seconds: float) -> None:
    """Make every Reporter stop inside ``stage`` when that stage is computed."""
    real_stage = Reporter.stage

    @contextmanager
    def stage_then_hold(self: Reporter, name: str, what: str, *, cached: bool = False) -> Iterator[None]:
        with real_stage(self, name, what, cached=cached):
            if name == stage and not cached:
                marker.write_text(str(os.getpid()))
                time.sleep(seconds)  # a signal ends the sleep with KeyboardInterrupt, as it would real work
            yield

    Reporter.stage = stage_then_hold  # type: ignore[method-assign]


def main(argv: list[str]) -> None:
    if len(argv) < 4 or argv[3] != "--":
        raise SystemExit(__doc__)
    hold_at(argv[0], Path(argv[1]), float(argv[2]))
    # main() without arguments reads sys.argv, and only then ends the process the way `python -m
    # dkl2prism` does (os._exit with 130/143 after a signal: cli.main explains why)
    sys.argv = ["dkl2prism", *argv[4:]]
    raise SystemExit(cli.main())


if __name__ == "__main__":
    main(sys.argv[1:])
