"""Long native calls that Ctrl-C can interrupt.

Python runs signal handlers in the main thread, between two bytecodes. While the main thread is inside a long
C++ call (Storm's robust value iteration: tens of seconds on a 5D product), a Ctrl-C therefore waits until the
call returns (measured on the demo: 21 s). :func:`interruptible` runs the call in a worker thread while the
main thread waits in short joins, so a KeyboardInterrupt is raised within ``POLL_S``. Storm releases the GIL
while it computes (measured: the main thread ran 91 polls of 0.1 s during a 9 s robust query), so the waiting
costs nothing. The worker is a daemon thread: after an interrupt the command line ends the process
(``os._exit``), which ends the worker too; in a library call the abandoned computation runs on in the
background until it returns, and its result is dropped.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any, TypeVar

POLL_S = 0.1  # how often the waiting main thread gives a pending signal the chance to be handled
T = TypeVar("T")


def interruptible(fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """``fn(*args, **kwargs)`` in a worker thread; its result, or its exception re-raised here. A
    KeyboardInterrupt (or any exception a signal handler raises) reaches the caller within POLL_S."""
    outcome: dict[str, Any] = {}

    def work() -> None:
        try:
            outcome["value"] = fn(*args, **kwargs)
        except BaseException as err:  # handed to the caller, who decides
            outcome["error"] = err

    worker = threading.Thread(target=work, name="dkl2prism-native", daemon=True)
    worker.start()
    while worker.is_alive():
        worker.join(POLL_S)
    if "error" in outcome:
        raise outcome["error"]
    return outcome["value"]  # type: ignore[no-any-return]
