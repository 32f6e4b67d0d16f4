"""Plots of ``moma-eval``: the lambda trade-off and collisions per frame, PNG through matplotlib's Agg.

matplotlib is imported on first use through :mod:`moma_rt.figures`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..figures import pyplot, save_figure


def lambda_plot(sweep: dict, path: str | Path) -> Path:
    """MSE against FIE for each lambda (one line per optimizer), and the unoptimised point."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4.0))
    base = sweep["no_opt"]
    ax.scatter([base["fie"]], [base["mse"]], color="black", marker="s", zorder=3, label="MoMa, no optimizer")
    for method, colour in (("face", "tab:red"), ("vertex", "tab:blue")):
        pts = [p for p in sweep["points"] if p["method"] == method]
        if not pts:
            continue
        fie = [p["fie"] for p in pts]
        mse = [p["mse"] for p in pts]
        ax.plot(fie, mse, "-o", color=colour, label=f"MoMa + {method} optimizer")
        for p in pts:
            ax.annotate(f"{p['lambda']:g}", (p["fie"], p["mse"]), textcoords="offset points", xytext=(4, 4),
                        fontsize=8, color=colour)
    ax.set_xlabel("FIE (% of faces in self-collision)")
    ax.set_ylabel("MSE (heights², against the reference)")
    ax.set_title(f"λ trade-off: {sweep['pair']}", fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def collision_plot(series: dict[str, np.ndarray], title: str, path: str | Path, fps: float | None = None) -> Path:
    """Colliding face pairs per frame, one line per motion (before and after the optimizers)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.0, 3.4))
    styles = {"MoMa (no opt)": ("black", "-"), "MoMa + face opt": ("tab:red", "-"),
              "MoMa + vertex opt": ("tab:blue", "--"), "Copy": ("grey", ":"), "Copy + face opt": ("tab:orange", ":")}
    for name, counts in series.items():
        counts = np.asarray(counts)
        x = np.arange(counts.size) / fps if fps else np.arange(counts.size)
        colour, ls = styles.get(name, (None, "-"))
        ax.plot(x, counts, ls, color=colour, label=f"{name} (mean {counts.mean():.1f})", linewidth=1.4)
    ax.set_xlabel("seconds" if fps else "frame")
    ax.set_ylabel("colliding face pairs")
    ax.set_title(title, fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)
