"""Keeping freed memory in the process, for work that allocates the same large buffers again and again.

glibc's malloc hands large freed blocks back to the kernel (``M_TRIM_THRESHOLD``, and ``mmap`` for
blocks above ``M_MMAP_THRESHOLD``), so the next buffer of the same size is fresh pages that fault
in and are zeroed again: about one page fault per 4 KiB of every decoded view or converted frame.
Raising both thresholds keeps that memory in the process for reuse. Measured in
``benchmarks/loader_throughput.py`` (loader views) and ``benchmarks/convert_throughput.py``
(conversion); numbers in RESULTS.md. A no-op where the C library is not glibc.

The setting is process-wide and inherited by forked children. Users: the loaders' DataLoader
workers (``datasets.loader.memory``) and the conversion driver with its workers.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

log = logging.getLogger(__name__)

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_done = False


def keep_freed_memory(trim_mib: int = 64, mmap_mib: int = 32) -> bool:
    """Let this process keep up to ``trim_mib`` MiB of freed heap and serve blocks below ``mmap_mib``
    MiB from the heap (glibc ``mallopt``). Returns True when applied (now or earlier)."""
    global _done
    if _done:
        return True
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, mmap_mib << 20) == 1 and mallopt(_M_TRIM_THRESHOLD, trim_mib << 20) == 1
    if not ok:
        log.debug("mallopt refused the thresholds; freed memory goes back to the kernel as usual")
    _done = ok
    return ok
