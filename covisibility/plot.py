"""Covisibility heatmaps: one PNG per scene, source frames down, target frames across, with a colour bar."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from datasets import covis  # noqa: E402
from datasets import manifest as mf  # noqa: E402

MAX_TICK_LABELS = 40
"""Frame names label the axes up to this many frames; beyond, matplotlib's index ticks."""


def heatmap(result: covis.SceneCovisibility, path: str) -> None:
    """Write ``path`` (PNG): the matrix as an image; NaN (frame without depth) in grey."""
    n = len(result.frame_names)
    size = min(12.0, 3.0 + 0.15 * n)
    fig, ax = plt.subplots(figsize=(size + 1.2, size))
    if result.available:
        cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.6")
        im = ax.imshow(np.ma.masked_invalid(result.matrix), cmap=cmap, vmin=0, vmax=1, interpolation="nearest")
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="fraction of source pixels seen by target")
        if n <= MAX_TICK_LABELS:
            ax.set_xticks(range(n), result.frame_names, rotation=90, fontsize=6)
            ax.set_yticks(range(n), result.frame_names, fontsize=6)
    else:
        ax.text(0.5, 0.5, f"unavailable:\n{result.reason}", ha="center", va="center", wrap=True)
        ax.set_axis_off()
    ax.set_xlabel("target frame")
    ax.set_ylabel("source frame")
    ax.set_title(f"{result.scene} ({n} frames)", fontsize=9)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_dataset(folder: str, scenes: list[str], out_dir: str) -> list[str]:
    """Heatmaps of the given scenes that have a result, as ``out_dir/<scene_key>.png``; returns the paths."""
    manifest = mf.load(folder)
    paths = []
    for scene in scenes:
        key = manifest["scenes"][scene]["key"]
        try:
            result = covis.read(covis.scene_path(folder, key, manifest))
        except FileNotFoundError:
            continue
        paths.append(os.path.join(out_dir, f"{key}.png"))
        heatmap(result, paths[-1])
    return paths
