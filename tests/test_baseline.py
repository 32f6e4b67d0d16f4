"""Copy-rotation retargeting on real pairs: bone directions are copied slot by slot, root scaled by legs."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from moma_rt import load_character, load_motion, quat
from moma_rt.baseline import retarget_copy
from moma_rt.canonical import canonical_rig, paired_rig
from tests.conftest import real_path

warnings.filterwarnings("ignore", category=UserWarning)


def _first_aim(rig, s):
    for a in rig.slots.aims[s]:
        if rig.mapping.slot_joints[a] >= 0:
            return a
    return -1


def _compare_bones(src_motion, out_motion):
    """Cosine between source and target world bone directions for every slot both rigs aim the same way."""
    src = canonical_rig(src_motion.skeleton, motion=src_motion)
    tgt = canonical_rig(out_motion.skeleton)
    _, ps = src_motion.fk()
    _, pt = out_motion.fk()
    cos = {}
    for s, name in enumerate(src.slots.names):
        js, jt = src.mapping.slot_joints[s], tgt.mapping.slot_joints[s]
        a = _first_aim(src, s)
        if js < 0 or jt < 0 or a < 0 or a != _first_aim(tgt, s):
            continue
        # Only bones that are rigid in both rigs (CMU's Neck > Neck1 > Head has an unmapped joint between).
        ja = tgt.mapping.slot_joints[a]
        reattached = any(j == ja and k == jt for j, k, _ in tgt._reattached)
        if src_motion.skeleton.parents[src.mapping.slot_joints[a]] != js or \
                (out_motion.skeleton.parents[ja] != jt and not reattached):
            continue
        ds = ps[:, src.mapping.slot_joints[a]] - ps[:, js]
        dt = pt[:, tgt.mapping.slot_joints[a]] - pt[:, jt]
        ls, lt = np.linalg.norm(ds, axis=1), np.linalg.norm(dt, axis=1)
        if ls.min() < 1e-9 or lt.min() < 1e-9:
            continue  # a zero-length bone (CMU's hip links) has no direction
        ds /= ls[:, None]
        dt /= lt[:, None]
        cos[name] = float(np.min(np.sum(ds * dt, axis=1)))
    return cos, src, tgt, ps, pt


PAIRS = [
    (("motions", "bandai-1", "data", "dataset-1_walk_normal_001.bvh"), None, ("characters", "mixamo", "Xbot.glb")),
    (("motions", "cmu", "01_01.bvh"), None, ("characters", "khronos", "CesiumMan.gltf")),
    (("characters", "mixamo", "Xbot.glb"), "walk", ("characters", "quaternius", "robot.glb")),
    (("motions", "deepmimic", "motions", "humanoid3d_run.txt"), None, ("characters", "mixamo", "Soldier.glb")),
]


@pytest.mark.parametrize("src,clip,tgt", PAIRS, ids=["bandai-xbot", "cmu-cesiumman", "xbot-robot", "deepmimic-soldier"])
def test_copy_transfers_bone_directions_and_scales_root(src, clip, tgt):
    motion = load_motion(real_path(*src), clip=clip)
    if motion.num_frames > 600:
        motion = motion.slice(0, 600)
    target = load_character(real_path(*tgt))
    out = retarget_copy(motion, target)
    assert out.skeleton is target.skeleton and out.num_frames == motion.num_frames and out.fps == motion.fps
    cos, src_rig, tgt_rig, ps, pt = _compare_bones(motion, out)
    for needed in ("upper_leg_l", "lower_leg_r", "upper_arm_l", "lower_arm_r"):
        assert needed in cos, f"{needed} not compared: {sorted(cos)}"
    bad = {k: v for k, v in cos.items() if v < 0.999}
    assert not bad, f"bone directions differ: {bad}"
    # Hips trajectory: horizontal displacement scaled by the leg-length ratio.
    scale = tgt_rig.leg_length / src_rig.leg_length
    hs = ps[:, src_rig.mapping.joint_for("hips")]
    ht = pt[:, tgt_rig.mapping.joint_for("hips")]
    np.testing.assert_allclose((ht - ht[0])[:, [0, 2]], scale * (hs - hs[0])[:, [0, 2]],
                               atol=1e-6 * tgt_rig.height)


def test_copy_onto_the_same_rig_is_identity():
    path = real_path("characters", "khronos", "Fox.glb")
    motion = load_motion(path, clip="Walk")
    out = retarget_copy(motion, load_character(path))
    _, p0 = motion.fk()
    _, p1 = out.fk()
    h = canonical_rig(motion.skeleton).height
    assert np.abs(p0 - p1).max() < 1e-6 * h
    wr0, _ = motion.fk()
    wr1, _ = out.fk()
    assert np.min(np.abs(np.sum(wr0 * wr1, axis=-1))) > 1 - 1e-9


def test_copy_keeps_palm_roll_between_mixamo_rigs():
    motion = load_motion(real_path("characters", "mixamo", "Xbot.glb"), clip="agree")
    out = retarget_copy(motion, load_character(real_path("characters", "mixamo", "Ybot.glb")))
    src = canonical_rig(motion.skeleton)
    tgt = canonical_rig(out.skeleton)
    _, ps = motion.fk()
    _, pt = out.fk()
    for side in "lr":
        a = [src.mapping.joint_for(f"index1_{side}"), src.mapping.joint_for(f"pinky1_{side}")]
        b = [tgt.mapping.joint_for(f"index1_{side}"), tgt.mapping.joint_for(f"pinky1_{side}")]
        vs = ps[:, a[0]] - ps[:, a[1]]
        vt = pt[:, b[0]] - pt[:, b[1]]
        c = np.sum(vs * vt, 1) / np.linalg.norm(vs, axis=1) / np.linalg.norm(vt, axis=1)
        assert c.min() > 0.95, f"{side} palm roll differs: min cos {c.min():.3f}"


def test_missing_slots_stay_at_rest_relative_to_parent():
    # Bandai has no fingers: Xbot's fingers keep their canonical rest relative to the hand (in the hand's
    # frame paired with Bandai's, the one its rotation is copied in).
    motion = load_motion(real_path("motions", "bandai-1", "data", "dataset-1_bow_normal_001.bvh")).slice(0, 100)
    target = load_character(real_path("characters", "mixamo", "Xbot.glb"))
    out = retarget_copy(motion, target)
    source = canonical_rig(motion.skeleton, motion=motion)
    rig = paired_rig(canonical_rig(target.skeleton), source.present, source.rest_pose_leaves)
    wr, _ = out.fk()
    hand = rig.mapping.joint_for("hand_l")
    finger = rig.mapping.joint_for("index2_l")
    rel = quat.mul(quat.conj(quat.mul(wr[:, hand], quat.conj(rig.canonical_rest[hand]))),
                   quat.mul(wr[:, finger], quat.conj(rig.canonical_rest[finger])))
    assert quat.angle(rel).max() < 1e-6
