"""Writing the final round's IMDP files (DRN, PRISM) while Storm runs.

Formatting ~10⁷ floats as text is Python-bound, and Storm's value iteration is single-threaded, so on a
multi-core machine the files are written by a forked child process during synthesis. An interrupted run
stops the child and removes what it left (:meth:`BackgroundExport.stop`).
"""

from __future__ import annotations

import signal
from pathlib import Path
from typing import Any

from dkl2prism.report import Reporter

# blocked across the background export's fork (BackgroundExport.start)
_EXPORT_SIGNALS = {signal.SIGINT, signal.SIGTERM}


class BackgroundExport:
    """Writes the IMDP files (DRN, PRISM) of the final round: in a forked child on a multi-core machine,
    in this process otherwise (module docstring)."""

    def __init__(self, out: Path, rep: Reporter) -> None:
        self.out, self.rep = out, rep
        self.imdp: Any = None
        self.proc: Any = None

    def _write(self) -> None:
        from dkl2prism.imdp.drn import write_drn_and_prism

        write_drn_and_prism(self.imdp, self.out / "imdp.drn", self.out / "imdp")

    def _write_in_child(self) -> None:
        # Ctrl-C or SIGTERM reach the whole process group: the child just ends (no traceback of its own);
        # the parent handles the signal, stops it and removes what it left (stop). The signals were blocked
        # across the fork (start): a Python handler inherited from the parent must never run here, or its
        # exception would unwind the forked child into the parent's code (multiprocessing's bootstrap
        # does not catch what is raised before the target runs).
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, _EXPORT_SIGNALS)
        self._write()

    def start(self, imdp: Any, background: bool = True) -> None:
        import multiprocessing as mp
        import os

        self.imdp = imdp
        if background and (os.cpu_count() or 1) > 1 and "fork" in mp.get_all_start_methods():
            self.proc = mp.get_context("fork").Process(target=self._write_in_child, name="dkl2prism-export")
            blocked = signal.pthread_sigmask(signal.SIG_BLOCK, _EXPORT_SIGNALS)  # deferred here, not lost
            try:
                self.proc.start()
            finally:
                signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        else:
            self._write()

    def stop(self) -> None:
        if self.proc is not None and self.proc.is_alive():
            self.proc.terminate()  # its atomic writes leave at most a temporary file, removed below
            self.proc.join(5)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join()
        self.proc = None
        from dkl2prism.io.atomic import TMP_PREFIX

        for tmp in self.out.glob(f"{TMP_PREFIX}*"):
            tmp.unlink(missing_ok=True)

    def join(self) -> None:
        if self.proc is None:
            return
        self.proc.join()
        if self.proc.exitcode != 0:  # the child's error is on stderr; write again here to raise it
            self.rep.warn("background export failed; writing the IMDP files again in the main process")
            self.proc = None
            self._write()
