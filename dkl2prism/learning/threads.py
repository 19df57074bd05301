"""Run torch single-threaded inside a block (restoring the caller's setting afterwards).

The learning stage's torch work is many small operations (batched 64-128 wide matmuls, Cholesky
factors of a few hundred rows). For those, intra-op threading costs more in fork/join than it gains,
and on a busy machine it is several times slower (measured: batch GP fit 1.4 s on one thread vs
10.3 s on two under load). One thread also keeps results identical across machines.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch


@contextmanager
def single_threaded() -> Iterator[None]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
