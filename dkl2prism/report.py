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
        """A callback for a stage's progress messages. A message with a count "k/N" moves a tqdm bar
        (on a terminal, unless quiet); every message is printed with --verbose."""
        import re

        bar: dict[str, object] = {}
        count = re.compile(r"(\d+)/(\d+)")

        def cb(msg: str) -> None:
            self.debug(f"{name}: {msg}")
            m = count.search(msg)
            if m is None or self.quiet or self.verbose:
                return
            k, total = int(m.group(1)), int(m.group(2))
            from tqdm import tqdm

            b = bar.get("bar")
            if b is None or getattr(b, "total", None) != total:
                if b is not None:
                    b.close()  # type: ignore[attr-defined]
                b = tqdm(total=total, desc=f"  {name}", file=self.stream, disable=None, leave=False,
                         unit=" " + msg[: m.start()].strip().split(" ")[-1] if m.start() else " it")
                bar["bar"] = b
            b.n = k  # type: ignore[attr-defined]
            b.refresh()  # type: ignore[attr-defined]
            if k >= total:
                b.close()  # type: ignore[attr-defined]
                bar.pop("bar", None)

        return cb

    def tqdm_disable(self) -> bool:
        return self.quiet
