"""The training curve of a run folder as a PNG: training loss (mean of each 100 steps) and validation loss
against steps, with the compute budget used.

    python -m moma_rt.export.curve runs/default docs/training_curve.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def read_log(run: Path) -> tuple[list[dict], list[dict]]:
    """Training records and validation records of ``run/train.log``."""
    train, val = [], []
    for line in (run / "train.log").read_text(encoding="utf-8").splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by an interruption
        (val if "validation" in rec else train).append(rec)
    # A resumed run logs the steps after its checkpoint again: keep the last record of each step.
    train = list({r["step"]: r for r in train}.values())
    val = list({r["step"]: r for r in val}.values())
    return sorted(train, key=lambda r: r["step"]), sorted(val, key=lambda r: r["step"])


def plot_curve(run: Path, out: Path, title: str | None = None, reference: float | None = None) -> Path:
    """``reference``: a validation loss to draw as a line (the untrained model's, for a residual model)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train, val = read_log(run)
    if not val:
        raise SystemExit(f"{run / 'train.log'}: no validation records")
    fig, ax = plt.subplots(figsize=(10, 4.4), dpi=110)
    if train:
        buckets: dict[int, list[float]] = {}
        for r in train:
            buckets.setdefault((r["step"] - 1) // 100, []).append(r["total"])
        xs = [100 * (k + 1) for k in sorted(buckets)]
        ax.plot(xs, [sum(buckets[k]) / len(buckets[k]) for k in sorted(buckets)], "-", color="0.6",
                label="training loss (mean per 100 steps)")
    ax.plot([r["step"] for r in val], [r["validation"]["total"] for r in val], "o-", color="C0",
            label="validation loss (held-out clips and characters)")
    ax.plot([r["step"] for r in val], [r["validation"]["position"] for r in val], "s--", color="C1",
            label="validation position term")
    if reference is not None:
        ax.axhline(reference, color="C3", lw=1, ls=":", label=f"untrained: the heuristic fill ({reference:.4f})")
    best = min(val, key=lambda r: r["validation"]["total"])
    ax.annotate(f"best {best['validation']['total']:.4f} at step {best['step']}",
                (best["step"], best["validation"]["total"]), textcoords="offset points", xytext=(0, -30),
                ha="center", arrowprops={"arrowstyle": "->", "color": "0.3"}, fontsize=9)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    budget = train[-1].get("budget_seconds", 0.0) / 60.0 if train else 0.0
    ax.set_title(title or f"{run.name}: {val[-1]['step']} steps, {budget:.0f} compute minutes", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Plot a moma-train run's training curve.")
    p.add_argument("run", help="run folder with train.log")
    p.add_argument("out", help="PNG to write")
    p.add_argument("--title", default=None)
    p.add_argument("--reference", type=float, default=None, help="a validation loss to draw as a line")
    args = p.parse_args(argv)
    print(plot_curve(Path(args.run), Path(args.out), args.title, args.reference))
    return 0


if __name__ == "__main__":
    sys.exit(main())
