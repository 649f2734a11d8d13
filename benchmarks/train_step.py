"""Tiny-config training-step time and peak memory at 4 and 16 views, with and without per-view decoding.

    python benchmarks/train_step.py                      # 4 and 16 views, full and per-view decoding
    python benchmarks/train_step.py --views 4 --steps 10 --size 112 --scenes 2

Each case runs in its own process so its peak memory is its own: on CUDA the allocator's peak
(``torch.cuda.max_memory_allocated``), on CPU the process's peak resident set (``ru_maxrss``) and
its rise over the resident set just before the first step. One step = dropout draw, forward, loss,
backward, clipping and AdamW update on a fixed synthetic batch (``training.synthetic``), geometric
inputs drawn as in training. The first step is a warm-up and not timed; the median of the rest is shown.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def run_case(views: int, per_view: bool, steps: int, size: int, scenes: int, threads: int) -> dict:
    import torch

    from training.config import get_config
    from training.synthetic import synthetic_batch
    from training.train import Distributed, Trainer, to_device

    torch.set_num_threads(threads)
    cfg = get_config("tiny")
    cfg.model.decode_views_per_chunk = 1 if per_view else None
    env = Distributed()
    trainer = Trainer(cfg, env)
    batch = to_device(synthetic_batch(scenes, views, size, size), env.device)
    cuda = env.device.type == "cuda"
    before = rss_mib()
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    times = []
    for _ in range(steps + 1):
        start = time.perf_counter()
        trainer.step(batch)
        if cuda:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    out = {"views": views, "per_view_decoding": per_view, "scenes": scenes, "size": size, "device": str(env.device),
           "threads": threads, "step_s_median": statistics.median(times[1:]), "step_s_min": min(times[1:]),
           "first_step_s": times[0]}
    if cuda:
        out["peak_mib"] = torch.cuda.max_memory_allocated() / 2**20
    else:
        out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        out["rss_rise_mib"] = out["peak_rss_mib"] - before
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--views", type=int, nargs="+", default=[4, 16])
    p.add_argument("--steps", type=int, default=5, help="timed steps per case (after one warm-up)")
    p.add_argument("--size", type=int, default=112, help="square image side, a multiple of 14")
    p.add_argument("--scenes", type=int, default=2, help="scenes per batch")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--case", help=argparse.SUPPRESS)  # internal: "views,per_view" run in this process
    a = p.parse_args(argv)
    if a.case:
        views, per_view = a.case.split(",")
        print(json.dumps(run_case(int(views), per_view == "1", a.steps, a.size, a.scenes, a.threads)))
        return 0
    print(f"tiny config, {a.scenes} scenes x V views of {a.size}x{a.size} px, {a.threads} threads, "
          f"median of {a.steps} steps after a warm-up")
    print(f"{'views':>5} {'decoding':>9} {'step s':>8} {'min s':>7} {'peak MiB':>9} {'rise MiB':>9}")
    for views in a.views:
        for per_view in (False, True):
            cmd = [sys.executable, os.path.abspath(__file__), "--case", f"{views},{int(per_view)}",
                   "--steps", str(a.steps), "--size", str(a.size), "--scenes", str(a.scenes), "--threads", str(a.threads)]
            r = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1])
            peak = r.get("peak_mib", r.get("peak_rss_mib"))
            rise = r.get("rss_rise_mib", float("nan"))
            print(f"{views:>5} {'per-view' if per_view else 'all':>9} {r['step_s_median']:>8.3f} {r['step_s_min']:>7.3f} "
                  f"{peak:>9.0f} {rise:>9.0f}   ({r['device']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
