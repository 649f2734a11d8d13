"""Keeping freed memory in loader workers (``datasets.malloc``), which allocate the same large buffers per item.

A multi-view item allocates about 3.6 MB of output per 518 px view and frees it when the batch is
consumed; with glibc's defaults the next item's buffers are fresh pages that fault in again
(about 725 page faults per view, a tenth of the loader's time).

The loaders call ``keep_freed_memory_in_worker()`` per item, which applies it once inside a
DataLoader worker and leaves the main process alone; a training script that loads in the main
process may call ``keep_freed_memory()`` itself. OpenCV's thread count is deliberately not set
here: ``cv2.setNumThreads`` in a forked worker whose parent already ran OpenCV's thread pool can
deadlock (seen here with two workers); set it in the parent before the DataLoader starts.
"""

from __future__ import annotations

import torch

from datasets.malloc import keep_freed_memory

__all__ = ["keep_freed_memory", "keep_freed_memory_in_worker"]


def keep_freed_memory_in_worker() -> bool:
    """``keep_freed_memory()`` if this process is a DataLoader worker; True if it is one."""
    if torch.utils.data.get_worker_info() is None:
        return False
    keep_freed_memory()
    return True
