"""The training loop: it learns, resumes exactly, stops cleanly on a non-finite loss, and runs as
two torchrun processes on CPU whose ranks see different samples."""

import json
import os
import socket
import subprocess
import sys
import tempfile
import unittest
from unittest import mock

import torch

from tests.training.shards import converted_sample
from training import checkpoint, evaluate, train as train_module
from training.config import get_config
from training.synthetic import synthetic_batch
from training.train import Distributed, LossDiverged, Trainer, train

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def small_config(shards: str, out: str, steps: int):
    """The tiny model on 2 views of 56 x 42 px, one scene per step: a few seconds of CPU steps."""
    cfg = get_config("tiny")
    t = cfg.train
    t.shards, t.out, t.steps, t.views, t.width, t.height = (shards,), out, steps, 2, 56, 42
    t.scenes_per_batch, t.checkpoint_every, t.warmup_steps = 1, 2, 2
    return cfg


class Learning(unittest.TestCase):
    def test_tiny_model_halves_its_loss_within_50_steps(self):
        torch.set_num_threads(min(2, torch.get_num_threads()))
        cfg = get_config("tiny")
        cfg.train.steps, cfg.train.warmup_steps = 50, 5
        batch = synthetic_batch(1, 2, 56, 56)  # one fixed synthetic scene, geometric-input dropout on
        trainer = Trainer(cfg, Distributed())
        losses = []
        for _ in range(50):
            losses.append(trainer.step(batch)[0])
            if len(losses) >= 5 and sum(losses[-5:]) / 5 <= 0.5 * losses[0]:
                break
        self.assertLessEqual(sum(losses[-5:]) / 5, 0.5 * losses[0], f"losses {losses}")


class Loop(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        cls.shards = converted_sample(cls.tmp.name)

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def test_resume_equals_uninterrupted(self):
        def config(out):
            # 2 or 3 views and one of several aspect ratios per batch: epochs differ in length, and the
            # resume lands in epoch 0 while the steps after it run in epoch 1.
            cfg = small_config(self.shards, out, 4)
            cfg.train.views, cfg.train.min_views, cfg.train.scenes_per_batch = 3, 2, 2
            cfg.train.many_aspect_ratios = True
            return cfg

        full = train(config(os.path.join(self.tmp.name, "full")))

        class Interrupted(Exception):
            pass

        def stop_after_two(step, loss):
            if step == 2:
                raise Interrupted

        out = os.path.join(self.tmp.name, "resumed")
        with self.assertRaises(Interrupted):
            train(config(out), on_step=stop_after_two)
        self.assertEqual(checkpoint.load(os.path.join(out, checkpoint.LAST))["step"], 2)
        rest = train(config(out))
        self.assertEqual(len(rest), 2)
        self.assertEqual(rest, full[2:])  # bit-identical losses on the steps after the resume
        with open(os.path.join(out, "metrics.jsonl")) as f:
            steps = [json.loads(line)["step"] for line in f]
        self.assertEqual(steps, [1, 2, 3, 4])

    def test_non_finite_loss_stops_and_keeps_the_checkpoint(self):
        out = os.path.join(self.tmp.name, "nan")
        real = train_module.compute_loss
        calls = []

        def nan_on_third(pred, views, cfg):
            total, terms = real(pred, views, cfg)
            calls.append(1)
            return (total * float("nan"), terms) if len(calls) == 3 else (total, terms)

        with mock.patch.object(train_module, "compute_loss", nan_on_third):
            with self.assertRaisesRegex(LossDiverged, "step 3.*last good checkpoint: .*checkpoint-last.pt"):
                train(small_config(self.shards, out, 4))
        state = checkpoint.load(os.path.join(out, checkpoint.LAST))
        self.assertEqual(state["step"], 2)
        self.assertTrue(all(torch.isfinite(v).all() for v in state["model"].values()))

    def test_evaluate_command(self):
        out = os.path.join(self.tmp.name, "eval")
        train(small_config(self.shards, out, 1))
        result = os.path.join(out, "eval.json")
        code = evaluate.main(["--checkpoint", os.path.join(out, checkpoint.LAST), "--shards", self.shards,
                              "--samples", "2", "--inputs", "images_only", "mvs", "--out", result])
        self.assertEqual(code, 0)
        with open(result) as f:
            metrics = json.load(f)["metrics"]
        self.assertEqual(sorted(metrics), ["images_only", "mvs"])
        for values in metrics.values():
            # BlendedMVS is not metric: no metric-scale number.
            self.assertEqual(sorted(values), ["ate_rmse", "auc5", "points_inlier", "points_rel", "ray_error_deg"])

    def test_two_process_torchrun_on_cpu(self):
        out = os.path.join(self.tmp.name, "ddp")
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
               "--master_port", str(port), "training/train.py", "--config", "tiny", "--shards", self.shards,
               "--steps", "2", "--out", out, "--views", "2", "--set", "train.width=56", "--set", "train.height=42",
               "--set", "train.scenes_per_batch=1"]
        env = dict(os.environ, OMP_NUM_THREADS="1", CUDA_VISIBLE_DEVICES="")
        run = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
        self.assertEqual(run.returncode, 0, run.stdout[-3000:] + run.stderr[-3000:])
        self.assertIn("final loss", run.stdout)
        with open(os.path.join(out, "metrics.jsonl")) as f:
            records = [json.loads(line) for line in f]
        self.assertEqual([r["step"] for r in records], [1, 2])
        for r in records:
            rank0, rank1 = r["samples"]
            self.assertTrue(rank0 and rank1)
            self.assertNotEqual(sorted(rank0), sorted(rank1), f"ranks saw the same sample: {r['samples']}")
        self.assertEqual(checkpoint.load(os.path.join(out, checkpoint.LAST))["step"], 2)


if __name__ == "__main__":
    unittest.main()
