"""Progress and terminal output: one place that knows about --quiet/--verbose."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TextIO


@dataclass
class Reporter:
    """Prints stage starts/ends with timings; ``quiet`` silences everything but warnings."""

    quiet: bool = False
    verbose: bool = False
    timings: dict[str, float] = field(default_factory=dict)
    stream: TextIO = field(default_factory=lambda: sys.stderr)

    def info(self, msg: str) -> None:
        if not self.quiet:
            print(msg, file=self.stream, flush=True)

    def debug(self, msg: str) -> None:
        if self.verbose and not self.quiet:
            print(f"  {msg}", file=self.stream, flush=True)

    def warn(self, msg: str) -> None:
        print(f"WARNING: {msg}", file=self.stream, flush=True)

    @contextmanager
    def stage(self, name: str, what: str, *, cached: bool = False) -> Iterator[None]:
        if cached:
            self.info(f"[{name}] {what}: cached")
            self.timings.setdefault(name, 0.0)
            yield
            return
        self.info(f"[{name}] {what} ...")
        t0 = time.perf_counter()
        yield
        dt = time.perf_counter() - t0
        self.timings[name] = self.timings.get(name, 0.0) + dt
        self.info(f"[{name}] done in {dt:.2f} s")

    def progress(self, name: str):  # noqa: ANN201 - returns a callback
        def cb(msg: str) -> None:
            self.debug(f"{name}: {msg}")

        return cb

    def tqdm_disable(self) -> bool:
        return self.quiet
