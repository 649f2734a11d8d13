"""Checkpoints: written atomically (temporary file, fsync, rename), read with ``weights_only=True``.

Contents: ``model`` (state_dict), ``optimizer`` (state_dict), ``step`` (steps done), ``config``
(``Config.to_dict()``) and ``rng`` (each rank's dropout generator state, by rank). The learning-rate
schedule and the data position are functions of ``step``, so this is everything an exact resume needs.
"""

from __future__ import annotations

import os

import torch

LAST = "checkpoint-last.pt"
FINAL = "checkpoint-final.pt"


def save_atomic(state: dict, path: str) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load(path: str) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)
