"""Protocol P1, cross-skeleton with real ground truth: a clip with fingers loses joints (four removal
patterns; an end site is left where a removed subtree hung), is retargeted back onto its own full rig and
compared with itself (copy, nearest-parent fill, mean-pose fill, MoMa). Definitions: docs/evaluation.md."""

from __future__ import annotations

import time

import numpy as np

from ..baseline import retarget_copy
from ..canonical import CanonicalRig, canonical_rig, paired_rig
from ..errors import MomaError
from ..motion import remove_joints
from ..runtime import metrics
from ..slots import SlotMapping, default_slots
from .context import (EvalContext, copy_hips, finite_or_none, is_finger_slot, joint_positions, own_rig_character,
                      position_mse, prepare_clip)
from .selection import ClipRef
from .slot_fills import mean_pose_fill, model_input_fill, nearest_parent_fill


# P1 variants: which slots the poorer source loses (a predicate on slot index).
def _p1_distal(slots, s: int) -> bool:
    """spine1, finger links 2 and 3, toes and head end (the first finger link stays)"""
    name = slots.names[s]
    if is_finger_slot(slots, s):
        return slots.chains[s] + "1" not in name
    return name in ("spine1", "toe_l", "toe_r", "toe_end_l", "toe_end_r", "head_end")


def _p1_no_fingers(slots, s: int) -> bool:
    """every finger link, spine1, toes and head end"""
    return is_finger_slot(slots, s) or _p1_distal(slots, s)


def _p1_spine(slots, s: int) -> bool:
    """spine1 and spine2 from the middle of the spine (children re-parented to spine)"""
    return slots.names[s] in ("spine1", "spine2")


def _p1_neck(slots, s: int) -> bool:
    """the neck (the head re-parented to spine2)"""
    return slots.names[s] == "neck"


P1_VARIANTS = {"distal links": _p1_distal, "no fingers": _p1_no_fingers, "spine links": _p1_spine,
               "neck": _p1_neck}


def p1_removed_joints(rig: CanonicalRig, drop_slot) -> list[int]:
    """Joints the poorer source loses: those filling a dropped slot, and unmapped joints hanging from one."""
    sk = rig.skeleton
    slots = rig.slots
    mapped = rig.mapping.joint_slots >= 0
    own = np.array([bool(drop_slot(slots, int(s))) if s >= 0 else False for s in rig.mapping.joint_slots])
    gone = sk.inherit(own, mapped, default=False)
    return [int(j) for j in np.flatnonzero(gone)]


def p1_bone_ends(rig: CanonicalRig, removed: list[int]) -> list[int]:
    """The removed joints and the kept joints hanging from one (the ends of the removed bones). A removed
    joint's own position depends only on its ancestors' rotations; its rotation, which is what a fill
    estimates, shows at its children (the neck's at the head, spine2's at the neck and clavicles)."""
    parents = rig.skeleton.parents
    gone = np.zeros(rig.skeleton.num_joints, dtype=bool)
    gone[removed] = True
    ends = ~gone & (parents >= 0) & gone[np.maximum(parents, 0)]
    return [int(j) for j in np.flatnonzero(gone | ends)]


def run_p1(clips: list[ClipRef], ctx: EvalContext, max_frames: int | None) -> dict:
    """Protocol P1 on each clip with fingers (at least 10 finger slots). See the module docstring."""
    slots = default_slots()
    mean_local = ctx.mean_local
    rows: list[dict] = []
    skipped: list[str] = []
    for ref in clips:
        t0 = time.perf_counter()
        try:
            full = prepare_clip(ref.load(), ctx.fps, max_frames)
        except MomaError as exc:
            skipped.append(f"{ref.key}: {exc}")
            continue
        character = own_rig_character(ref, full, ctx)
        rig = canonical_rig(full.skeleton, motion=full)
        fingers = sum(1 for s in np.flatnonzero(rig.present) if is_finger_slot(slots, int(s)))
        if fingers < 10:
            skipped.append(f"{ref.key}: {fingers} finger slots (P1 needs a clip rich in joints, at least 10)")
            continue
        hips = rig.mapping.joint_for("hips")
        hips_first = np.array([hips] + [j for j in range(full.skeleton.num_joints) if j != hips])
        position_in_order = np.argsort(hips_first)
        for variant, drop in P1_VARIANTS.items():
            removed = p1_removed_joints(rig, drop)
            kept = [j for j in range(full.skeleton.num_joints) if j not in set(removed)]
            poor = remove_joints(full, [full.skeleton.names[j] for j in removed], end_sites=True)
            # The poorer rig keeps the slots its joints had: P1 measures the filling, not the name mapper.
            oracle = SlotMapping(poor.skeleton, slots, rig.mapping.joint_slots[kept].copy(),
                                 ("oracle: the full rig's slot",) * len(kept))
            poor_rig = canonical_rig(poor.skeleton, oracle, motion=poor)
            # The fills' outputs go onto the full rig in frames paired with the poorer rig's, as the
            # Retargeter and copy put them (canonical.paired_rig).
            rig_out = paired_rig(rig, poor_rig.present, poor_rig.rest_pose_leaves)
            outputs = {
                "Copy (missing at rest)": retarget_copy(poor, character, source_rig=poor_rig, target_rig=rig),
                "Nearest-parent fill": rig_out.to_motion(
                    nearest_parent_fill(poor_rig.slot_rotations(poor), poor_rig.present, slots),
                    copy_hips(poor, poor_rig, rig), full.fps, full.name),
                "Mean-pose fill": rig_out.to_motion(
                    mean_pose_fill(poor_rig.slot_rotations(poor),
                                   np.broadcast_to(~poor_rig.present, (poor.num_frames, slots.num_slots)),
                                   slots, mean_local),
                    copy_hips(poor, poor_rig, rig), full.fps, full.name),
                "MoMa's input (heuristic fill)": rig_out.to_motion(
                    model_input_fill(poor_rig.slot_rotations(poor),
                                     np.broadcast_to(~poor_rig.present, (poor.num_frames, slots.num_slots)),
                                     slots, mean_local, slots.index("hips"), ctx.coupling),
                    copy_hips(poor, poor_rig, rig), full.fps, full.name),
                "MoMa": ctx.retargeter.retarget(poor, character, optimize=False, method="moma",
                                                source_mapping=oracle).motion,
                "MoMa (test-time mirroring)": ctx.retargeter.retarget(poor, character, optimize=False, method="moma",
                                                                      source_mapping=oracle, mirror=True).motion,
                # The other inference choice: every slot from the network, observed ones included.
                "MoMa (network output)": ctx.retargeter.retarget(poor, character, optimize=False, method="moma",
                                                                 source_mapping=oracle, keep_observed=False).motion,
            }
            # Aligned on the hips (first), not on joint 0: a rig's root can be a ground control (the UE
            # mannequin's ``root``) that its own clip keeps still while the Retargeter moves it with the hips.
            truth = joint_positions(full)[:, hips_first]
            removed_here = [position_in_order[j] for j in removed]
            bones_here = [position_in_order[j] for j in p1_bone_ends(rig, removed)]
            for method, out in outputs.items():
                p = joint_positions(out)[:, hips_first]
                rows.append({"clip": ref.key, "variant": variant, "method": method,
                             "frames": full.num_frames, "joints_removed": len(removed),
                             "slots_removed": int(rig.present.sum() - poor_rig.present.sum()),
                             "mse": position_mse(p, truth, rig.height),
                             "mse_removed": position_mse(p, truth, rig.height, joints=removed_here),
                             "mse_bones": position_mse(p, truth, rig.height, joints=bones_here),
                             # Jitter is a third difference: a pose clip of 2-3 frames has none.
                             "jitter": (finite_or_none(metrics.jitter(p, truth, fps=full.fps))
                                        if full.num_frames >= 4 else None)})
        ctx.say(f"p1: {ref.key}: {full.num_frames} frames, {time.perf_counter() - t0:.1f} s")
    return {"rows": rows, "skipped": skipped, "variants": {k: v.__doc__ for k, v in P1_VARIANTS.items()},
            "end_sites": True}

