"""The evaluation protocols P1 to P4 on real data (definitions: docs/evaluation.md, metrics: docs/design.md).

- :func:`run_p1`: cross-skeleton with real ground truth: a clip with fingers loses joints, is retargeted back
  onto its own full rig, and is compared with itself (copy, nearest-parent fill, MoMa).
- :func:`run_p2`: masked reconstruction: per-frame random masks of 5, 8, 10, 15 slots on held-out mocap,
  filled by the rest pose, by temporal interpolation and by MoMa.
- :func:`run_p3`: shape-aware: every source onto every skinned target, five rows (copy, MoMa, each with and
  without the optimizer), split by pair class; the optimizer's timings against collisions per frame; the
  lambda trade-off on one pair.
- :func:`run_p4`: speed: the network stage (onnxruntime, and torch eager on the same weights when torch and
  the checkpoint are there) and end-to-end seconds per clip.

Every function returns plain dicts and lists (the JSON the CLI writes); nothing here prints tables.
"""

from __future__ import annotations

import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

from ..errors import MomaError
from .context import EvalContext, feet_joints, prepare_clip
from .machine import matmul_gflops
from .p1_cross_skeleton import P1_VARIANTS, p1_removed_joints, run_p1
from .p2_masked import MASK_COUNTS, P2_FORMS, run_p2
from .p3_shape import (COLLISION_BINS, ROWS, class_means, optimizer_bins, optimizer_by_target,
                       run_lambda_sweep, run_p3)
from .p4_speed import find_checkpoint, run_p4
from .selection import CharacterRef, ClipRef
from .slot_fills import (mean_pose_fill, model_input_fill, nearest_parent_fill, random_masks,
                         rest_pose_fill, temporal_fill)

__all__ = ["COLLISION_BINS", "EvalContext", "EvalPlan", "MASK_COUNTS", "P1_VARIANTS", "P2_FORMS", "ROWS", "class_means",
           "feet_joints", "find_checkpoint", "mean_pose_fill", "model_input_fill", "nearest_parent_fill",
           "optimizer_bins", "optimizer_by_target", "p1_removed_joints", "prepare_clip", "random_masks",
           "rest_pose_fill", "run_all", "run_lambda_sweep", "run_p1", "run_p2", "run_p3", "run_p4", "temporal_fill"]


@dataclass
class EvalPlan:
    """Which clips and characters each protocol uses, and how much of each clip (see selection.py)."""

    p1_clips: list[ClipRef]
    p2_clips: list[ClipRef]
    p3_clips: list[ClipRef]
    p3_characters: list[CharacterRef]
    p1_frames: int | None
    p2_frames: int | None
    p3_frames: int | None
    lambdas: list[float]
    lambda_methods: list[str]
    speed_frames: int
    speed_repeats: int
    focus_pair: tuple[str, str] | None = None

    def describe(self) -> dict:
        return {"p1_clips": [c.key for c in self.p1_clips], "p2_clips": [c.key for c in self.p2_clips],
                "p3_clips": [c.key for c in self.p3_clips], "p3_characters": [c.key for c in self.p3_characters],
                "p1_frames": self.p1_frames, "p2_frames": self.p2_frames, "p3_frames": self.p3_frames,
                "lambdas": list(self.lambdas), "lambda_methods": list(self.lambda_methods),
                "focus_pair": list(self.focus_pair) if self.focus_pair else None,
                "speed_frames": self.speed_frames, "speed_repeats": self.speed_repeats}


def run_all(plan: EvalPlan, ctx: EvalContext, protocols=("p1", "p2", "p3", "p4"),
            checkpoint: Path | None = None) -> dict:
    """Run the chosen protocols; returns the results dict (JSON-ready, except the ``_keep`` entry of P3)."""
    results: dict = {"load_average_start": list(os.getloadavg()), "matmul_gflops_start": matmul_gflops(seconds=0.5)}
    warnings.simplefilter("ignore", UserWarning)
    t0 = time.perf_counter()
    session = ctx.retargeter.session
    results["model"] = {"path": str(session.path), "window": session.window, "fps": session.fps,
                        "attention": session.info.attention, "keep_observed": session.info.keep_observed,
                        "steps": (session.info.training or {}).get("steps")}
    if "p1" in protocols:
        results["p1"] = run_p1(plan.p1_clips, ctx, plan.p1_frames)
    if "p2" in protocols:
        results["p2"] = run_p2(plan.p2_clips, ctx, plan.p2_frames)
    if "p3" in protocols:
        p3 = run_p3(plan.p3_clips, plan.p3_characters, ctx, plan.p3_frames, focus=plan.focus_pair)
        p3["class_means"] = class_means(p3["pairs"])
        p3["table5_by_target"] = optimizer_by_target(p3["pairs"])
        p3["table5_bins"] = optimizer_bins(p3["frames_log"])
        p3["lambda_sweep"] = run_lambda_sweep(p3["_keep"], ctx, plan.lambdas, plan.lambda_methods)
        results["p3"] = p3
    if "p4" in protocols:
        if not plan.p3_clips and not plan.p2_clips:
            raise MomaError("the speed protocol needs a clip")
        clip = (plan.p3_clips or plan.p2_clips)[0]
        target = plan.p3_characters[0] if plan.p3_characters else None
        results["p4"] = run_p4(clip, target, ctx, plan.speed_frames, plan.speed_repeats, checkpoint,
                               plan.p3_frames)
    results["seconds"] = time.perf_counter() - t0
    results["load_average_end"] = list(os.getloadavg())
    results["matmul_gflops_end"] = matmul_gflops(seconds=0.5)
    return results
