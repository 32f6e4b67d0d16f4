"""Protocol P2, masked reconstruction (the paper's Table 4): per-frame and whole-clip random masks of 5, 8,
10, 15 slots on held-out mocap, filled by the rest pose, the mean pose, the nearest parent, temporal
interpolation, the heuristic fill and MoMa. Definitions: docs/evaluation.md."""

from __future__ import annotations

import time
import zlib

import numpy as np

from .. import features
from ..canonical import canonical_rig
from ..errors import MomaError
from ..slots import default_slots
from .context import EvalContext, joint_positions, position_mse, prepare_clip
from .selection import ClipRef
from .slot_fills import (mean_pose_fill, model_input_fill, nearest_parent_fill, random_masks, rest_pose_fill,
                         temporal_fill)


MASK_COUNTS = (5, 8, 10, 15)


def run_p2(clips: list[ClipRef], ctx: EvalContext, max_frames: int | None,
           counts: tuple[int, ...] = MASK_COUNTS) -> dict:
    """Protocol P2 (Table 4): masked reconstruction on each clip's own rig, at the model's frame rate, in two
    forms: ``per-frame`` (k slots drawn at random in every frame: mocap cleanup) and ``whole-clip`` (k slots
    absent for the whole clip: a poorer skeleton, where interpolation over time cannot help)."""
    from ..runtime.network import predict_slot_rotations

    slots = default_slots()
    hips = slots.index("hips")
    session = ctx.retargeter.session
    mean_local = ctx.mean_local
    rows: list[dict] = []
    skipped: list[str] = []
    for ref in clips:
        t0 = time.perf_counter()
        try:
            clip = prepare_clip(ref.load(), ctx.fps, max_frames)
            rig = canonical_rig(clip.skeleton, motion=clip)
        except MomaError as exc:
            skipped.append(f"{ref.key}: {exc}")
            continue
        if clip.num_frames < 4:
            skipped.append(f"{ref.key}: {clip.num_frames} frames")
            continue
        rot = rig.slot_rotations(clip)
        hips_pos = rig.hips_positions(clip)
        truth = joint_positions(rig.to_motion(rot, hips_pos, clip.fps))
        static = features.target_static(rig)
        maskable = np.flatnonzero(rig.present & (np.arange(slots.num_slots) != hips))
        for form in P2_FORMS:
            for k in counts:
                if maskable.size <= k:
                    skipped.append(f"{ref.key}: {maskable.size} maskable slots, cannot mask {k}")
                    continue
                seed = [ctx.seed, k, zlib.crc32(ref.key.encode())] + ([] if form == "per-frame" else [1])
                if form == "per-frame":
                    masked = random_masks(clip.num_frames, maskable, k, slots.num_slots, seed)
                else:
                    drop = np.random.default_rng(seed).choice(maskable, size=k, replace=False)
                    masked = np.zeros((clip.num_frames, slots.num_slots), dtype=bool)
                    masked[:, drop] = True
                observed = rig.present[None] & ~masked
                net_observed = observed if form == "per-frame" else observed[0]
                # What the runtime serves (observed slots kept, per-frame gaps interpolated), the network's
                # own correction of those gaps, and its raw output on every slot.
                served = predict_slot_rotations(session, rot, net_observed, static, batch_size=ctx.batch_size)
                net = predict_slot_rotations(session, rot, net_observed, static, keep_observed=False,
                                             batch_size=ctx.batch_size)
                fills = {"Rest-pose fill": rest_pose_fill(rot, masked, slots),
                         "Mean-pose fill": mean_pose_fill(rot, masked, slots, mean_local),
                         "Nearest-parent fill": _per_frame_nearest_parent(rot, observed, slots)}
                if form == "per-frame":
                    fills["Temporal interpolation"] = temporal_fill(rot, masked, hips)
                fills["MoMa's input (heuristic fill)"] = model_input_fill(rot, masked, slots, mean_local, hips,
                                                                          ctx.coupling)
                fills["MoMa"] = served
                if form == "whole-clip":
                    fills["MoMa (test-time mirroring)"] = predict_slot_rotations(
                        session, rot, net_observed, static, batch_size=ctx.batch_size, mirror=True)
                if form == "per-frame":
                    fills["MoMa (network on the gaps)"] = predict_slot_rotations(
                        session, rot, net_observed, static, batch_size=ctx.batch_size, gaps="network")
                fills["MoMa (network output)"] = net
                for method, r in fills.items():
                    p = joint_positions(rig.to_motion(r, hips_pos, clip.fps))
                    rows.append({"clip": ref.key, "form": form, "masked": k, "method": method,
                                 "frames": clip.num_frames, "maskable": int(maskable.size),
                                 "mse": position_mse(p, truth, rig.height)})
        ctx.say(f"p2: {ref.key}: {clip.num_frames} frames, {time.perf_counter() - t0:.1f} s")
    return {"rows": rows, "skipped": skipped, "counts": list(counts), "seed": ctx.seed, "forms": list(P2_FORMS)}


P2_FORMS = ("per-frame", "whole-clip")


def _per_frame_nearest_parent(slot_rotations: np.ndarray, observed: np.ndarray, slots) -> np.ndarray:
    """:func:`nearest_parent_fill` frame by frame (each frame its own observed set). (T, S, 4), (T, S) bool"""
    if np.all(observed == observed[:1]):
        return nearest_parent_fill(slot_rotations, observed[0], slots)
    out = np.array(slot_rotations, dtype=np.float64, copy=True)
    # Frames sharing an observed set are filled together.
    keys, inverse = np.unique(observed, axis=0, return_inverse=True)
    for i, key in enumerate(keys):
        frames = np.flatnonzero(inverse.ravel() == i)
        out[frames] = nearest_parent_fill(slot_rotations[frames], key, slots)
    return out
