"""Run torch single-threaded inside a block (restoring the caller's setting afterwards).

The learning stage's torch work is many small operations (batched 64-128 wide matmuls, Cholesky
factors of a few hundred rows). For those, intra-op threading costs more in fork/join than it gains,
and on a busy machine it is several times slower (measured: batch GP fit 1.4 s on one thread vs
10.3 s on two under load). One thread also keeps results identical across machines.

The same holds for numpy/scipy's BLAS (OpenBLAS), whose threads spin-wait between small calls: under load
scipy's Cholesky factor of one 400 x 400 kernel matrix took 169 ms with two threads (42 of them, 7.1 s, for
the Dubins posterior arrays; BENCHMARKS.md, learning speed), so the block limits that pool to one thread too.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from threadpoolctl import threadpool_limits


@contextmanager
def single_threaded() -> Iterator[None]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            yield
    finally:
        torch.set_num_threads(threads)
