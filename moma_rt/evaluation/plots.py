"""Plots of ``moma-eval``: the lambda trade-off and collisions per frame, PNG through matplotlib's Agg.

matplotlib is imported on first use through :mod:`moma_rt.figures`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..figures import pyplot, save_figure


def lambda_plot(sweep: dict, path: str | Path) -> Path:
    """MSE against FIE for each lambda (one line per optimizer), and the unoptimised point; every λ label is
    placed where it overlaps no other label and no marker (:func:`place_labels`)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4.0))
    base = sweep["no_opt"]
    ax.scatter([base["fie"]], [base["mse"]], color="black", marker="s", zorder=3, label="MoMa, no optimizer")
    labels = []
    for method, colour in (("face", "tab:red"), ("vertex", "tab:blue")):
        pts = [p for p in sweep["points"] if p["method"] == method]
        if not pts:
            continue
        fie = [p["fie"] for p in pts]
        mse = [p["mse"] for p in pts]
        ax.plot(fie, mse, "-o", color=colour, label=f"MoMa + {method} optimizer")
        labels += [((p["fie"], p["mse"]), f"{p['lambda']:g}", colour) for p in pts]
    ax.set_xlabel("FIE (% of faces in self-collision)")
    ax.set_ylabel("MSE (heights², against the reference)")
    source, _, target = str(sweep["pair"]).partition(" -> ")
    ax.set_title(f"λ trade-off: {Path(source).name} -> {Path(target).name}", fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    markers = [xy for xy, _, _ in labels] + [(base["fie"], base["mse"])]
    place_labels(ax, labels, markers)
    return save_figure(fig, path)


# Offsets tried for a label, in points from its marker: the eight directions, near then farther.
_LABEL_OFFSETS = [(dx * r, dy * r) for r in (5, 11, 18) for dx, dy in
                  ((1, 1), (1, -1), (-1, 1), (-1, -1), (1, 0), (-1, 0), (0, 1), (0, -1))]


def place_labels(ax, labels: list, markers: list, marker_points: float = 4.0) -> list:
    """Annotate each ``(xy, text, colour)`` of ``labels`` at the first offset of ``_LABEL_OFFSETS`` whose text
    box overlaps no label placed before it and no marker of ``markers`` (data xy; a square of
    ``marker_points`` points around each) and stays inside the axes; the nearest offset when none is free.
    Returns the annotations (their boxes are what the test checks)."""
    fig = ax.figure
    ax.set_xlim(ax.get_xlim())  # the limits as autoscaled now, fixed before anything is measured
    ax.set_ylim(ax.get_ylim())
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    pad = marker_points * fig.dpi / 72.0
    to_px = ax.transData.transform
    marker_px = np.asarray([to_px(xy) for xy in markers]) if markers else np.zeros((0, 2))
    frame = ax.get_window_extent(renderer)
    legend = ax.get_legend()
    placed, boxes = [], ([legend.get_window_extent(renderer)] if legend is not None else [])
    for xy, text, colour in labels:
        choice = None
        for off in _LABEL_OFFSETS:
            ha = "left" if off[0] > 0 else ("right" if off[0] < 0 else "center")
            va = "bottom" if off[1] > 0 else ("top" if off[1] < 0 else "center")
            ann = ax.annotate(text, xy, textcoords="offset points", xytext=off, fontsize=8, color=colour,
                              ha=ha, va=va)
            box = ann.get_window_extent(renderer)
            free = (box.x0 >= frame.x0 and box.x1 <= frame.x1 and box.y0 >= frame.y0 and box.y1 <= frame.y1
                    and not any(box.overlaps(b) for b in boxes)
                    and not any(box.x0 - pad < m[0] < box.x1 + pad and box.y0 - pad < m[1] < box.y1 + pad
                                for m in marker_px))
            if free:
                choice = (ann, box)
                break
            ann.remove()
        if choice is None:  # crowded beyond every offset: the nearest one
            ann = ax.annotate(text, xy, textcoords="offset points", xytext=_LABEL_OFFSETS[0], fontsize=8,
                              color=colour)
            choice = (ann, ann.get_window_extent(renderer))
        placed.append(choice[0])
        boxes.append(choice[1])
    return placed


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
