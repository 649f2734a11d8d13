"""Multi-view loader throughput: views per second per worker at 518 px, against decoding alone.

    python benchmarks/loader_throughput.py [--width 768 --height 576 --scenes 2 --frames 24 --items 30]

Builds a fake BlendedMVS tree at native BlendedMVS size, converts it, writes a banded covisibility
matrix, then times in one process (one worker):

- ``decode only``: read each sampled frame's members through the manifest and decode its JPEG
  (``io.decode_image``, RGB) and EXR (``io.decode_exr_depth``), nothing else; a stricter variant
  decodes the JPEG to OpenCV's native BGR (no RGB copy), as the loader does;
- ``random access``: ``MultiViewDataset`` items (walk, read, decode JPEG + EXR + valid PNG,
  resize+crop to a 518 px resolution, photometric augmentation, normalisation to tensors) over
  the same frames;
- ``streaming``: ``StreamingMultiView`` over the same shards read as local files.

The ratio loader / decode-only is the loader's overhead; the target is at least 0.8. Timings are
the best of interleaved rounds, per wall second and per CPU second of this one-thread process (the
CPU figure is the per-worker cost even on a machine shared with other jobs).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
import os
import platform
import sys
import tempfile
import time

import cv2
import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from converters import driver  # noqa: E402
from converters.blendedmvs import BlendedMVSConfig, BlendedMVSConverter  # noqa: E402
from converters.fakes import blendedmvs as fake  # noqa: E402
from datasets import covis, io  # noqa: E402
from datasets.multiview import LoaderConfig, MultiViewDataset  # noqa: E402
from datasets.reader import ShardDataset  # noqa: E402
from datasets.streaming import StreamingMultiView, StreamSource  # noqa: E402


def build(root: str, width: int, height: int, n_scenes: int, n_frames: int) -> str:
    fake.write(os.path.join(root, "raw"), n_scenes=n_scenes, n_frames=n_frames, width=width, height=height)
    summary = driver.run(BlendedMVSConverter(BlendedMVSConfig(root=os.path.join(root, "raw"))),
                         driver.RunOptions(out=os.path.join(root, "shards"), progress=False))
    ds = ShardDataset(summary.out_dir)
    for scene in ds.scenes():
        n = scene.frame_count
        i = np.arange(n)
        band = np.clip(1.0 - np.abs(i[:, None] - i[None, :]) / 6.0, 0.0, 1.0).astype(np.float32)
        covis.write(covis.scene_path(summary.out_dir, scene.key, ds.manifest),
                    covis.SceneCovisibility(scene=scene.name, frame_names=scene.frame_names, matrix=band,
                                            params={"benchmark": "band"}))
    return summary.out_dir


def rates(fn, n: int) -> tuple[float, float]:
    """(per wall second, per CPU second of this process) for ``n`` things done by ``fn``."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return n / (time.perf_counter() - wall), n / (time.process_time() - cpu)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--width", type=int, default=768)
    p.add_argument("--height", type=int, default=576)
    p.add_argument("--scenes", type=int, default=2)
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--items", type=int, default=30, help="multi-view items per timed loop")
    p.add_argument("--rounds", type=int, default=5, help="timed loops per mode, interleaved; the best counts")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cv2.setNumThreads(1)  # one worker = one core
    with tempfile.TemporaryDirectory() as root:
        folder = build(root, args.width, args.height, args.scenes, args.frames)
        cfg = LoaderConfig(split=None, num_views=(2, 4), seed=0)
        ds = MultiViewDataset([(folder, args.items)], cfg)
        ds[0]  # warm up (imports, covisibility cache)
        picked = [(v["scene"], v["frame"]) for i in range(args.items) for v in ds[i]]
        shards = ds.sources[0].shards
        stream = StreamingMultiView([StreamSource.from_folder(folder)], cfg, images_per_batch=8,
                                    batches_per_epoch=max(1, len(picked) // 8), rank=0, world_size=1)
        stream_views = sum(len(views) * len(views[0]["scene"]) for views in stream)

        def decode_only():  # the baseline: the same JPEG and EXR members, our decoders
            for scene, frame in picked:
                fields = shards.read_fields(scene, frame)
                io.decode_image(fields["image.jpg"])
                io.decode_exr_depth(fields["depth.exr"])

        def decode_raw():  # stricter: OpenCV's own BGR output, without our RGB copy
            for scene, frame in picked:
                fields = shards.read_fields(scene, frame)
                cv2.imdecode(np.frombuffer(fields["image.jpg"], np.uint8), cv2.IMREAD_COLOR)
                io.decode_exr_depth(fields["depth.exr"])

        def random_access():
            for i in range(args.items):
                ds[i]

        plain = MultiViewDataset([(folder, args.items)], replace(cfg, augment=None))
        plain[0]

        def random_access_no_augment():  # evaluation-style items: the same crops, no photometric work
            for i in range(args.items):
                plain[i]

        def streaming():
            for _ in stream:
                pass

        modes = (("decode", decode_only, len(picked)), ("raw", decode_raw, len(picked)),
                 ("random", random_access, len(picked)),
                 ("plain", random_access_no_augment, len(picked)),
                 ("stream", streaming, stream_views))
        best = {name: (0.0, 0.0) for name, _, _ in modes}
        # Interleaved rounds, best of each: the machine is shared and the fastest run is the least
        # disturbed. CPU time (one thread) is the per-worker cost even when other jobs compete.
        for _ in range(args.rounds):
            for name, fn, n in modes:
                best[name] = tuple(max(a, b) for a, b in zip(best[name], rates(fn, n)))
    print(f"loader_throughput: {args.scenes} scenes x {args.frames} frames at {args.width}x{args.height}, "
          f"output 518 px ({len(cfg.resolutions)} aspect ratios), 2-4 views, augmentation on, 1 worker "
          f"(torch and OpenCV threads 1), best of {args.rounds} interleaved rounds, "
          f"{platform.python_implementation()} {platform.python_version()}")
    dc = best["decode"][1]
    print(f"  {'':36s} {'per wall s':>12s} {'per CPU s':>12s} {'ratio (CPU)':>12s}")
    for name, label, unit in (("decode", "decode only: JPEG (RGB) + EXR", "frames"),
                              ("raw", "decode only: JPEG (BGR) + EXR", "frames"),
                              ("random", "random access loader", "views"),
                              ("plain", "  the same, augmentation off", "views"),
                              ("stream", "streaming loader (local files)", "views")):
        w, c = best[name]
        print(f"  {label:36s} {w:7.1f} {unit:>6s} {c:7.1f} {unit:>6s} {c / dc:11.2f}x")
    print(f"  loader / stricter BGR baseline (CPU): random access {best['random'][1] / best['raw'][1]:.2f}x, "
          f"streaming {best['stream'][1] / best['raw'][1]:.2f}x")

if __name__ == "__main__":
    main()
