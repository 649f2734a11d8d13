"""A straightforward per-pair implementation of the covisibility score, for tests and the benchmark.

Same definition as ``covisibility.core`` (see its docstring), written the obvious way: a Python loop
over every ordered pair, numpy float64 over the source's valid pixels, no culling, no batching.
Pinhole intrinsics without skew (``datasets.geometry.project``), which is all the tests generate.
"""

from __future__ import annotations

import numpy as np

from datasets.geometry import backproject, project

from .core import View


def covisibility_matrix_per_pair(views: list[View], abs_tol: float, rel_tol: float) -> np.ndarray:
    n = len(views)
    out = np.zeros((n, n), np.float32)
    for i, src in enumerate(views):
        if src.depth is None or not (src.depth > 0).any():
            continue
        ok = src.depth > 0
        vv, uu = np.nonzero(ok)
        world = backproject(src.depth[ok], src.K, src.world_from_cam, u=uu.astype(float), v=vv.astype(float))
        for j, tgt in enumerate(views):
            if tgt.depth is None:
                continue
            if i == j:
                out[i, j] = 1.0
                continue
            h, w = tgt.depth.shape
            uv, z = project(world, tgt.K, tgt.world_from_cam)
            col, row = np.floor(uv[:, 0] + 0.5), np.floor(uv[:, 1] + 0.5)
            inside = (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
            d = tgt.depth[row[inside].astype(int), col[inside].astype(int)].astype(np.float64)
            zi = z[inside]
            agree = (d > 0) & (np.abs(zi - d) < abs_tol + rel_tol * zi)
            out[i, j] = agree.sum() / ok.sum()
    no_depth = [i for i, v in enumerate(views) if v.depth is None]
    out[no_depth, :] = np.nan
    out[:, no_depth] = np.nan
    return out
