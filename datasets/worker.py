"""Per-process setup the loaders run once inside each DataLoader worker.

- ``memory.keep_freed_memory()``: freed batch memory is reused instead of faulting in fresh pages.

OpenCV's thread count is deliberately not touched: ``cv2.setNumThreads`` in a forked worker whose
parent already ran OpenCV's thread pool can deadlock (seen here with two workers). Set it in the
parent before the DataLoader starts (``cv2.setNumThreads(1)``) to keep workers single-threaded.

Called from ``MultiViewDataset`` items and ``StreamingMultiView.__iter__`` only when
``torch.utils.data.get_worker_info()`` says this is a worker, so the main process is left alone.
"""

from __future__ import annotations

import os

import torch

from . import memory

_set_up_pid: int | None = None


def setup_if_worker() -> bool:
    """Configure this process once if it is a DataLoader worker; True if it is one."""
    global _set_up_pid
    if torch.utils.data.get_worker_info() is None:
        return False
    if _set_up_pid != os.getpid():
        memory.keep_freed_memory()
        _set_up_pid = os.getpid()
    return True
