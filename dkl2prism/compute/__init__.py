"""Where the bounding stages run (executor.py): one process, or a Dask cluster, with identical results."""

from dkl2prism.compute.executor import (
    CHUNK_CELLS,
    SERIAL,
    DaskExecutor,
    Executor,
    SerialExecutor,
    chunk_ranges,
    open_executor,
)

__all__ = ["CHUNK_CELLS", "SERIAL", "DaskExecutor", "Executor", "SerialExecutor", "chunk_ranges", "open_executor"]
