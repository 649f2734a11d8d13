"""Loss curves from a run's metrics file: total loss and every term, one PNG each run.

    python -m training.plot runs/tiny                 # reads runs/tiny/metrics.jsonl -> runs/tiny/loss.png
    python -m training.plot runs/a/metrics.jsonl --out a.png
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def read_metrics(path: str) -> list[dict]:
    with open(path) as f:
        rows = [json.loads(line) for line in f if line.strip()]
    # A resumed run appends; keep the last record of each step.
    by_step = {r["step"]: r for r in rows}
    return [by_step[s] for s in sorted(by_step)]


def plot(rows: list[dict], out: str) -> None:
    steps = [r["step"] for r in rows]
    terms = sorted({k for r in rows for k in r.get("terms", {})})
    fig, (ax_total, ax_terms) = plt.subplots(1, 2, figsize=(12, 4.5))
    ax_total.plot(steps, [r["loss"] for r in rows], color="black")
    ax_total.set(title="total loss", xlabel="step", yscale="log")
    for name in terms:
        values = [r["terms"].get(name, float("nan")) for r in rows]
        if any(v > 0 for v in values):  # e.g. scale is 0 throughout on non-metric data: no curve
            ax_terms.plot(steps, [v if v > 0 else float("nan") for v in values], label=name)
    ax_terms.set(title="loss terms (unweighted, summed over views)", xlabel="step", yscale="log")
    ax_terms.legend(fontsize=7)
    for ax in (ax_total, ax_terms):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("metrics", help="a run folder or its metrics.jsonl")
    p.add_argument("--out", help="PNG path (default: loss.png beside the metrics file)")
    a = p.parse_args(argv)
    path = os.path.join(a.metrics, "metrics.jsonl") if os.path.isdir(a.metrics) else a.metrics
    rows = read_metrics(path)
    if not rows:
        print(f"{path}: no metrics yet", file=sys.stderr)
        return 1
    out = a.out or os.path.join(os.path.dirname(path), "loss.png")
    plot(rows, out)
    print(f"wrote {out} ({len(rows)} steps)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
