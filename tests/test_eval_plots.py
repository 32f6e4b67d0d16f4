"""The λ sweep plot's labels: none overlaps another label or a marker, even where the points crowd."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from moma_rt.evaluation.plots import lambda_plot, place_labels  # noqa: E402
from moma_rt.figures import pyplot  # noqa: E402


def _sweep(rng):
    lambdas = [0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]
    points = []
    for method in ("face", "vertex"):
        # Two curves that cross and crowd: the round-6 plot had "0.7" on a marker and "0.3" on "0.8".
        fie = 0.03 + 0.004 * rng.standard_normal(len(lambdas))
        mse = 9e-4 + 1e-4 * rng.standard_normal(len(lambdas))
        points += [{"method": method, "lambda": l, "fie": float(f), "mse": float(m)}
                   for l, f, m in zip(lambdas, fie, mse)]
    return {"pair": "clips/walk.bvh -> characters/Ybot.glb", "no_opt": {"fie": 0.12, "mse": 3e-4},
            "points": points}


def test_lambda_plot_labels_overlap_no_label_and_no_marker(tmp_path):
    sweep = _sweep(np.random.default_rng(0))
    assert lambda_plot(sweep, tmp_path / "lam.png").stat().st_size > 0
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4.0))
    ax.scatter([sweep["no_opt"]["fie"]], [sweep["no_opt"]["mse"]])
    labels = []
    for method in ("face", "vertex"):
        pts = [p for p in sweep["points"] if p["method"] == method]
        ax.plot([p["fie"] for p in pts], [p["mse"] for p in pts], "-o")
        labels += [((p["fie"], p["mse"]), f"{p['lambda']:g}", "k") for p in pts]
    markers = [xy for xy, _, _ in labels] + [(0.12, 3e-4)]
    anns = place_labels(ax, labels, markers)
    renderer = fig.canvas.get_renderer()
    boxes = [a.get_window_extent(renderer) for a in anns]
    for i, a in enumerate(boxes):
        for b in boxes[i + 1:]:
            assert not a.overlaps(b)
    px = [ax.transData.transform(m) for m in markers]
    for box in boxes:
        assert not any(box.x0 < x < box.x1 and box.y0 < y < box.y1 for x, y in px)
    # The naive placement (every label up and to the right) does overlap here, so the test can fail.
    naive = [ax.annotate(t, xy, textcoords="offset points", xytext=(4, 4), fontsize=8) for xy, t, _ in labels]
    nboxes = [a.get_window_extent(renderer) for a in naive]
    assert any(a.overlaps(b) for i, a in enumerate(nboxes) for b in nboxes[i + 1:])
    plt.close(fig)
