"""Covisibility precompute speed and memory: ``python benchmarks/covisibility_speed.py``.

1. A generated 200-frame scene (cameras on a circle in the analytic room looking outward, as in
   the public implementation's measurements) at working size 224x168 on the CPU: the tiled scorer
   (``covisibility.core``) against the straightforward per-pair reference
   (``covisibility.reference``), both timed in this run on the same views; prints the speed-up and
   the largest absolute difference between the two matrices.
2. Peak memory at N = 1000 frames at 112x84, measured in a fresh process: the resident size before
   scoring (views in memory) and the peak while scoring.

Only the scoring is timed (not rendering, not reading shards). Timings on a shared machine vary;
the ratio is measured in the same run, so it is the figure to compare.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import subprocess
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from covisibility.core import covisibility_matrix  # noqa: E402
from covisibility.reference import covisibility_matrix_per_pair  # noqa: E402
from covisibility.scenes import orbit_out_views  # noqa: E402

ABS_TOL_M, REL_TOL = 0.1 + np.log(2) * 0.1, 0.005  # the default metric tolerance


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


def timed(fn, repeats: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def speed(n: int, width: int, height: int, threads: list[int], repeats: int) -> None:
    views = orbit_out_views(n, width, height)
    print(f"speed: {n} frames at {width}x{height}, float32 torch {torch.__version__}, CPU")
    t_ref, ref = timed(lambda: covisibility_matrix_per_pair(views, ABS_TOL_M, REL_TOL), 1)
    print(f"  per-pair reference (numpy, {n * n} pairs):       {t_ref:8.2f} s")
    for k in threads:
        t_fast, fast = timed(lambda: covisibility_matrix(views, ABS_TOL_M, REL_TOL, cpu_threads=k), repeats)
        print(f"  tiled scorer, {k} thread(s) over targets, best of {repeats}: {t_fast:6.2f} s   "
              f"{t_ref / t_fast:6.1f}x faster   max |fast - reference| = {np.abs(fast - ref).max():.2e}")
    nonzero = int((ref > 0).sum() - n)
    print(f"  scene: {nonzero} of {n * (n - 1)} off-diagonal pairs overlap; C[0,1] = {ref[0, 1]:.3f}, "
          f"C[0,{n // 2}] = {ref[0, n // 2]:.3f}")


def memory_child(n: int, width: int, height: int) -> None:
    views = orbit_out_views(n, width, height)
    before = rss_mb()
    t0 = time.perf_counter()
    covisibility_matrix(views, ABS_TOL_M, REL_TOL, cpu_threads=2)
    seconds = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3
    depth_mb = n * width * height * 4 / 1e6
    print(f"memory: {n} frames at {width}x{height}: depth maps {depth_mb:.0f} MB; resident before scoring "
          f"{before:.0f} MB, peak {peak:.0f} MB (+{peak - before:.0f} MB while scoring); scored in {seconds:.1f} s")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="scorer thread counts to time")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--memory-frames", type=int, default=1000)
    ap.add_argument("--memory-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.memory_child:
        memory_child(args.memory_frames, 112, 84)
        return 0
    print(f"{platform.node()}: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    speed(args.frames, 224, 168, args.threads, args.repeats)
    sys.stdout.flush()
    subprocess.run([sys.executable, os.path.abspath(__file__), "--memory-child",
                    "--memory-frames", str(args.memory_frames)], check=True)
    print("public implementation, same 200-frame case on a 2-core machine (docs/covisibility.md): "
          "about 30 s, peak 3.9 GB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
