"""Where the bounding stages' chunks run: in this process, or as tasks of a Dask cluster.

The stages cut their cells into fixed chunks (:func:`chunk_ranges`: the boundaries depend only on the
number of cells, never on the executor or the worker count) and hand one function, the chunk descriptions
and one shared object (the model, the grid index) to :meth:`Executor.map`, which yields each chunk's
result in chunk order. Serial and Dask runs therefore evaluate the same function on the same chunks, and a
float computation on the same inputs gives the same bits: the stage artifacts, and so ``imdp.drn``, are
bit-identical whatever the scheduler (tests/compute/test_dask.py), and the compute settings stay out of the
stage keys.

:class:`SerialExecutor` imports nothing. :class:`DaskExecutor` is the only place that touches Dask (the
``dask`` extra): the shared object is scattered to every worker once (cached per object, so the model goes
out once per run), at most ``window`` chunks are in flight, and the driver takes the results in order,
releasing each future as soon as it is copied out. So a worker holds the chunk it computes plus at most a
few finished ones waiting to be gathered, and the driver one chunk's result at a time.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
from collections.abc import Callable, Iterable, Iterator
from typing import TYPE_CHECKING, Any, Protocol

from dkl2prism.errors import ComputeError

if TYPE_CHECKING:
    from dkl2prism.config import ComputeConfig

CHUNK_CELLS = 4096  # cells per chunk: tens of MB of rows per chunk, ≈ 20 chunks on the 82 k-cell benchmark
CONNECT_TIMEOUT_S = 20  # how long to wait for a scheduler address before giving up
_log = logging.getLogger("dkl2prism")


def chunk_ranges(n: int, size: int | None = None) -> list[tuple[int, int]]:
    """[start, end) ranges of ``size`` (default CHUNK_CELLS) items covering 0..n: the same for every executor.
    No items is one empty chunk, so that a stage's result still comes from its chunk function (its shapes)."""
    size = CHUNK_CELLS if size is None else size
    return [(s, min(n, s + size)) for s in range(0, n, size)] or [(0, 0)]


class Executor(Protocol):
    """Runs ``fn(shared, chunk)`` for every chunk and yields the results in chunk order. ``fn`` is a
    module-level function (a worker imports it); ``chunks`` is consumed lazily, so the driver builds each
    chunk's inputs only when it is sent."""

    workers: int

    def map(self, fn: Callable[[Any, Any], Any], chunks: Iterable[Any], shared: Any) -> Iterator[Any]: ...


class SerialExecutor:
    """Every chunk in this process, one after the other (scheduler "none": no Dask import)."""

    workers = 1

    def map(self, fn: Callable[[Any, Any], Any], chunks: Iterable[Any], shared: Any) -> Iterator[Any]:
        for chunk in chunks:
            yield fn(shared, chunk)


SERIAL = SerialExecutor()


def _run_chunk(fn: Callable[[Any, Any], Any], shared: Any, chunk: Any) -> Any:
    """A chunk on a worker. The bound code sets torch and BLAS to one thread itself (crown.py, posterior.py),
    as in the serial path; the worker processes have one thread each, so this is the whole machine's share.
    The worker keeps freed memory for reuse as the driver does (tuning.py; once per process): without it,
    and with the trim threshold of 64 KiB that Dask's nanny sets, the relaxation of 102,400 Dubins cells took
    126 s on one worker against 35 s in the driver (page faults on every large temporary)."""
    from dkl2prism.tuning import keep_freed_memory_for_reuse

    keep_freed_memory_for_reuse()
    return fn(shared, chunk)


class DaskExecutor:
    """Chunks as tasks of a dask.distributed client (module docstring)."""

    def __init__(self, client: Any, window: int | None = None) -> None:
        self.client = client
        self.workers = max(1, sum(client.nthreads().values()))
        # two chunks per worker thread in flight: one computing, one ready to be gathered
        self.window = window or 2 * self.workers
        self._scattered: dict[int, tuple[Any, Any]] = {}  # id(obj) → (obj, future): keeps obj alive

    def share(self, obj: Any) -> Any:
        """The future of ``obj`` scattered to every worker (once per object: later calls reuse it)."""
        hit = self._scattered.get(id(obj))
        if hit is None or hit[0] is not obj:
            hit = (obj, self.client.scatter(obj, broadcast=True, hash=False))
            self._scattered[id(obj)] = hit
        return hit[1]

    def map(self, fn: Callable[[Any, Any], Any], chunks: Iterable[Any], shared: Any) -> Iterator[Any]:
        from distributed import KilledWorker
        from distributed.client import FutureCancelledError

        shared_future = self.share(shared)
        pending: collections.deque[Any] = collections.deque()
        try:
            for chunk in chunks:
                pending.append(self.client.submit(_run_chunk, fn, shared_future, chunk, pure=False))
                if len(pending) >= self.window:
                    yield self._take(pending.popleft())
            while pending:
                yield self._take(pending.popleft())
        except (KilledWorker, FutureCancelledError) as e:
            # KilledWorker: a chunk's workers died more than allowed-failures times; cancelled: every worker
            # holding the shared object died with it. Scatter anew on the next call.
            self._scattered.clear()
            raise ComputeError(
                f"Dask workers died while computing a chunk ({type(e).__name__}: {e}); the stage was not stored. "
                "Check the workers' memory (a chunk's rows) and logs, then run again: finished stages are cached"
            ) from None
        except (OSError, TimeoutError) as e:  # the scheduler connection (CommClosedError is an OSError)
            raise ComputeError(f"lost the connection to the Dask scheduler ({type(e).__name__}: {e}); "
                               "the stage was not stored: run again") from None
        finally:
            for f in pending:
                f.cancel()

    @staticmethod
    def _take(future: Any) -> Any:
        try:
            return future.result()
        finally:
            future.release()  # the worker may free the chunk's result now

    def forget_shared(self) -> None:
        """Release the scattered objects (the workers drop them)."""
        for _, f in self._scattered.values():
            f.release()
        self._scattered.clear()


def _restore_environ(saved: dict[str, str]) -> None:
    for k in set(os.environ) - set(saved):
        del os.environ[k]
    for k, v in saved.items():
        if os.environ.get(k) != v:
            os.environ[k] = v


@contextlib.contextmanager
def open_executor(compute: ComputeConfig) -> Iterator[Executor]:
    """The executor of [compute] for the duration of a run: serial, a LocalCluster of ``workers`` one-thread
    processes (closed at the end, also on error), or a client of the scheduler at an address."""
    if not compute.uses_dask:
        yield SERIAL
        return
    try:
        import distributed
    except ImportError:
        raise ComputeError(f"compute.scheduler = {compute.scheduler!r} needs Dask: pip install 'dkl2prism[dask]' "
                           "(or use scheduler 'none')") from None
    with contextlib.ExitStack() as stack:
        if compute.scheduler == "local":
            # Dask's nannies live in this process and set the workers' variables (OMP_NUM_THREADS=1,
            # MALLOC_TRIM_THRESHOLD_, ...) in os.environ before each spawn, and leave them: a process this run
            # starts afterwards, or a later run in this process (tests), would inherit them. Put them back.
            stack.callback(_restore_environ, dict(os.environ))
            cluster = stack.enter_context(distributed.LocalCluster(
                n_workers=compute.workers, threads_per_worker=1, processes=True, dashboard_address=None,
                silence_logs=logging.ERROR))
            client = stack.enter_context(distributed.Client(cluster))
            _log.info(f"  compute: Dask LocalCluster, {compute.workers} worker processes of one thread")
        else:
            try:
                client = stack.enter_context(distributed.Client(compute.scheduler, timeout=CONNECT_TIMEOUT_S))
            except (OSError, TimeoutError) as e:
                raise ComputeError(f"could not reach the Dask scheduler at {compute.scheduler} within "
                                   f"{CONNECT_TIMEOUT_S} s ({type(e).__name__}): start it, or check the address "
                                   "(compute.scheduler / --dask)") from None
            if not client.nthreads():
                raise ComputeError(f"the Dask scheduler at {compute.scheduler} has no workers: start some "
                                   "(dask worker ADDRESS --nthreads 1)")
            _log.info(f"  compute: Dask scheduler {compute.scheduler}, {sum(client.nthreads().values())} worker "
                      "threads")
        executor = DaskExecutor(client)
        try:
            yield executor
        finally:
            executor.forget_shared()
