"""Copy-rotation retargeting: the paper's "Copy" row and Mixamo's own method.

Both rigs are aligned to the canonical T-pose (``moma_rt.canonical``); each slot's world rotation relative to
that canonical rest is copied from source to target; slots the source lacks hold their canonical rest
relative to their parent; the hips trajectory is scaled by the ratio of leg lengths, and a skinned target
is then moved up or down so its mesh stands on the floor.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .canonical import CanonicalRig, canonical_rig, paired_rig
from .character import Character
from .motion import Motion
from .skeleton import Skeleton
from .slots import SlotMapping


def scale_root_motion(hips: np.ndarray, source: CanonicalRig, target: CanonicalRig) -> np.ndarray:
    """The source hips trajectory scaled to the target by leg length, about the origin. (T, 3) -> (T, 3)"""
    scale = target.leg_length / source.leg_length
    return scale * hips


def ground_offset(world_positions: np.ndarray, height: float) -> float:
    """Height of a clip's ground: 0, unless its feet are clearly off y = 0 (more than 5% of its height,
    as in some BVH exports); then the 5th percentile of the lowest joint. (T, J, 3) -> float"""
    lowest = np.percentile(world_positions[:, :, 1].min(axis=1), 5)
    return float(lowest) if abs(lowest) > 0.05 * height else 0.0


MAX_FLOOR_SHIFT = 0.15  # of the target's height: planting corrects ankle heights, it does not relocate


def floor_shift(motion: Motion, character: Character, height: float, frames: int = 48) -> float:
    """Vertical shift that puts a skinned target's mesh on the floor (y = 0).

    Scaling the root by leg length ignores how high each rig's ankle sits above its soles, so a mesh can
    end up a few percent of its height in or above the floor. The shift makes the 5th percentile, over a
    sample of frames, of the mesh's lowest point zero. 0 for skeleton-only targets, for shifts larger than
    ``MAX_FLOOR_SHIFT`` of the height (a clip that never touches the floor), and for empty clips.
    """
    if not character.has_mesh or motion.num_frames == 0:
        return 0.0
    idx = np.unique(np.linspace(0, motion.num_frames - 1, min(frames, motion.num_frames)).astype(np.int64))
    tr = motion.local_translations()
    wr, wp = motion.skeleton.fk(motion.rotations[idx], motion.root_positions[idx], None if tr is None else tr[idx])
    lowest = character.skin_heights(wr, wp).min(axis=1)
    shift = -float(np.percentile(lowest, 5))
    return shift if abs(shift) <= MAX_FLOOR_SHIFT * height else 0.0


def shifted(motion: Motion, dy: float) -> Motion:
    """The clip moved up by ``dy``."""
    if dy == 0.0:
        return motion
    from dataclasses import replace
    return replace(motion, root_positions=motion.root_positions + np.array([0.0, dy, 0.0]))


def same_rig(a: Skeleton, b: Skeleton) -> bool:
    """Same joint names, hierarchy and rest offsets (to float precision)."""
    return (a.names == b.names and np.array_equal(a.parents, b.parents)
            and np.allclose(a.rest_offsets, b.rest_offsets, rtol=1e-6, atol=1e-9))


def retarget_copy(motion: Motion, target: Character | Skeleton | str | Path, *,
                  source_mapping: SlotMapping | None = None, target_mapping: SlotMapping | None = None,
                  source_rig: CanonicalRig | None = None, target_rig: CanonicalRig | None = None,
                  plant: bool = True) -> Motion:
    """Retarget ``motion`` onto ``target`` by copying canonical per-slot rotations.

    Args:
        motion: the source clip.
        target: a Character, a Skeleton, or a path to one (glTF/GLB/BVH).
        source_mapping, target_mapping: slot mappings (found by name and structure when None).
        source_rig, target_rig: prepared canonical rigs, to skip their construction.
        plant: put a skinned target's mesh on the floor (:func:`floor_shift`).

    Returns:
        The clip on the target skeleton, at the source frame rate. Joints without a slot follow their
        parent at rest, except on the very same rig, where their rotations are copied too (so a clip
        retargeted onto its own rig comes back unchanged).
    """
    if isinstance(target, (str, Path)):
        from .io import load_character
        target = load_character(target)
    skeleton = target.skeleton if isinstance(target, Character) else target
    src = source_rig or canonical_rig(motion.skeleton, source_mapping, motion=motion)
    same = same_rig(motion.skeleton, skeleton) and target_mapping is None and target_rig is None
    # On its own rig the clip comes back unchanged: same canonical pose, and unmapped joints copied.
    tgt = src if same else (target_rig or canonical_rig(skeleton, target_mapping))
    # Rotations are copied in frames that agree on the slots both rigs have (a rig without spine1 measures
    # its spine to the neck, and so does the target's); sizes still come from each rig's own T-pose.
    src_pair = src if same else paired_rig(src, tgt.present, tgt.rest_pose_leaves)
    tgt_pair = tgt if same else paired_rig(tgt, src.present, src.rest_pose_leaves)
    world = motion.fk()
    rotations = src_pair.slot_rotations(motion, world)
    hips = src.hips_positions(motion, world)
    ground = ground_offset(world[1], src.height)
    hips = scale_root_motion(hips - np.array([0.0, ground, 0.0]), src, tgt)
    base = None
    if same:
        base = motion
        hips = hips + np.array([0.0, ground, 0.0])
    out = tgt_pair.to_motion(rotations, hips, motion.fps, motion.name, base)
    if plant and not same and isinstance(target, Character):
        out = shifted(out, floor_shift(out, target, tgt.height))
    return out
