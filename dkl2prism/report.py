"""Terminal output and progress, through the standard ``logging`` module.

Every line the stages report is a record of the logger ``dkl2prism`` (progress messages: of its child
``dkl2prism.progress``, at debug level), so a library user configures handlers and levels the standard way.
A :class:`Reporter` given a ``stream`` also prints those records there itself, as the command line does:
stage lines as they are, debug lines indented, warnings prefixed ``WARNING: ``. Without a stream it only
emits records, and the caller's logging configuration decides what is shown (with none, Python's
last-resort handler prints the warnings on stderr).
"""

from __future__ import annotations

import logging
import threading
import time
import weakref
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Protocol, TextIO

LOGGER_NAME = "dkl2prism"
PROGRESS_LOGGER_NAME = "dkl2prism.progress"

logger = logging.getLogger(LOGGER_NAME)


class ProgressCallback(Protocol):
    """What :meth:`Reporter.progress` returns and the stages call: ``message`` is one line for the debug log;
    ``done`` of ``total`` (when both are given) moves the progress bar."""

    def __call__(self, message: str, done: int | None = None, total: int | None = None) -> None: ...


class TerminalFormatter(logging.Formatter):
    """The command line's look: info lines as they are, debug lines indented by two spaces, warnings and
    errors prefixed by their level ("WARNING: ...")."""

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        if record.levelno >= logging.WARNING:
            return f"{record.levelname}: {text}"
        if record.levelno < logging.INFO:
            return f"  {text}"
        return text


# The handlers dkl2prism attached to its logger itself (a Reporter's stream, the CLI's --log file), and the
# logger's level and propagation as they were before the first of them, restored when the last one goes.
_attached: list[logging.Handler] = []
_saved: dict[str, Any] = {}
_attach_lock = threading.Lock()


def attach_handler(handler: logging.Handler) -> None:
    """Attach ``handler`` to the ``dkl2prism`` logger, at the level it has. While any handler attached here
    is present the logger does not propagate: a caller who configured the root logger as well would
    otherwise see every line twice. The logger's level is lowered so that the handler gets its records."""
    with _attach_lock:
        if not _attached:
            _saved.update(level=logger.level, propagate=logger.propagate)
        if handler not in _attached:
            _attached.append(handler)
            logger.addHandler(handler)
        logger.propagate = False
        _set_level()


def detach_handler(handler: logging.Handler) -> None:
    """Undo :func:`attach_handler` (no-op for a handler not attached there); the last one restores the
    logger's own level and propagation."""
    with _attach_lock:
        if handler not in _attached:
            return
        _attached.remove(handler)
        logger.removeHandler(handler)
        if _attached:
            _set_level()
        else:
            logger.setLevel(_saved["level"])
            logger.propagate = _saved["propagate"]


def _set_level() -> None:
    levels = [h.level for h in _attached]
    if _saved["level"] != logging.NOTSET:
        levels.append(_saved["level"])
    logger.setLevel(min(levels))


@dataclass
class Reporter:
    """Stage starts/ends with timings, info/debug/warning lines and progress, as records of ``dkl2prism``.

    With a ``stream``, it also prints them there (its own handler, attached until :meth:`close` or until the
    Reporter is garbage-collected): warnings only with ``quiet``, debug lines too with ``verbose``, and on a
    terminal a progress bar (not with ``quiet`` or ``verbose``). ``quiet`` and ``verbose`` concern that
    output only; without a stream the caller's logging configuration decides what is shown.
    """

    quiet: bool = False
    verbose: bool = False
    timings: dict[str, float] = field(default_factory=dict)
    stream: TextIO | None = None

    def __post_init__(self) -> None:
        self.handler: logging.Handler | None = None
        if self.stream is None:
            return
        handler = logging.StreamHandler(self.stream)
        handler.setFormatter(TerminalFormatter())
        handler.setLevel(self.level)
        attach_handler(handler)
        self.handler = handler
        # a Reporter dropped without close() must not leave its handler writing to a stream nobody reads
        self._release = weakref.finalize(self, detach_handler, handler)

    @property
    def level(self) -> int:
        """The level of the Reporter's own output: WARNING with quiet, DEBUG with verbose, else INFO."""
        return logging.WARNING if self.quiet else logging.DEBUG if self.verbose else logging.INFO

    def close(self) -> None:
        """Stop printing to the stream (the records still go to the logger)."""
        if self.handler is not None:
            self._release()
            self.handler = None

    def __enter__(self) -> Reporter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def info(self, msg: str) -> None:
        logger.info(msg)

    def debug(self, msg: str) -> None:
        logger.debug(msg)

    def warn(self, msg: str) -> None:
        logger.warning(msg)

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

    def progress(self, name: str) -> ProgressCallback:
        """A callback for the progress of stage ``name``: every message is logged at debug level (on
        ``dkl2prism.progress``); ``done``/``total`` move a tqdm bar on the Reporter's stream when it is a
        terminal and the Reporter is neither quiet nor verbose (there every message is a line already)."""
        progress_log = logging.getLogger(PROGRESS_LOGGER_NAME)
        bar: Any = None

        def cb(message: str, done: int | None = None, total: int | None = None) -> None:
            nonlocal bar
            progress_log.debug("%s: %s", name, message)
            if done is None or total is None or self.stream is None or self.quiet or self.verbose:
                return
            from tqdm import tqdm

            if bar is None or bar.total != total:
                if bar is not None:
                    bar.close()
                # disable=None: drawn only when the stream is a terminal
                bar = tqdm(total=total, desc=f"  {name}", file=self.stream, disable=None, leave=False)
            bar.n = done
            bar.refresh()
            if done >= total:
                bar.close()
                bar = None

        return cb
