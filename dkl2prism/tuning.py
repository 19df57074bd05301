"""Process-wide tuning that the hot paths measurably need.

glibc's malloc returns large freed blocks to the kernel (mmap/munmap above a threshold, heap trimming
above another) and takes them back on the next allocation, page by page. The bound computations allocate
and free the same few hundred-kilobyte temporaries millions of times, so on the Dubins benchmark about a
third of their CPU time went to page faults in the kernel (system time 0.67 s of 2.1 s; 0.03 s with the
thresholds below, same results). Raising both thresholds keeps freed blocks in the process for reuse.
Blocks above 64 MiB are still returned at once, so peak memory is unchanged.

Only glibc has mallopt; elsewhere this does nothing (the results are the same, only slower).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


@functools.cache
def keep_freed_memory_for_reuse() -> bool:
    """Set glibc's mmap threshold to 64 MiB and its trim threshold to 256 MiB (once per process).
    Returns whether it took effect."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    ok_mmap = mallopt(_M_MMAP_THRESHOLD, 64 << 20)
    ok_trim = mallopt(_M_TRIM_THRESHOLD, 256 << 20)
    return bool(ok_mmap and ok_trim)
