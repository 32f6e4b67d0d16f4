"""Canonical rest frames of slots whose bone ends in an end site instead of a mapped joint (BVH leaves)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from moma_rt import Skeleton, load_character, load_motion, quat
from moma_rt.baseline import retarget_copy
from moma_rt.canonical import canonical_rig, paired_rig
from tests.conftest import real_path
from tests.mapping_rigs import conventions


def _leaves_as_end_sites(sk: Skeleton, names: list[str], extra_end_sites=()) -> Skeleton:
    """The rig without the leaf joints ``names``, each left as an end site of its parent at its rest offset
    (as a BVH without toes keeps an End Site under the foot); ``extra_end_sites``: (parent name, offset)."""
    keep = [j for j, n in enumerate(sk.names) if n not in names]
    assert all(not any(sk.names[c] not in names for c in sk.children[sk.names.index(n)]) for n in names)
    new = {j: i for i, j in enumerate(keep)}
    parents = [-1 if sk.parents[j] < 0 else new[int(sk.parents[j])] for j in keep]
    ends = [(new[int(sk.parents[sk.names.index(n)])], sk.rest_offsets[sk.names.index(n)]) for n in names
            if sk.parents[sk.names.index(n)] in new]
    ends += [(new[sk.names.index(p)], np.asarray(o, float)) for p, o in extra_end_sites]
    return Skeleton(tuple(sk.names[j] for j in keep), parents, sk.rest_offsets[keep], sk.rest_rotations[keep],
                    [e[0] for e in ends], np.array([e[1] for e in ends]).reshape(-1, 3))


@pytest.fixture(scope="module")
def mixamo() -> Skeleton:
    return conventions()["Mixamo mixamorig:"][0]


def _rest(rig, name: str) -> np.ndarray:
    return rig.canonical_rest[rig.skeleton.names.index(name)]


def test_a_foot_ending_in_an_end_site_gets_the_frame_it_has_with_its_toe(mixamo):
    toes = ["mixamorig:LeftToeBase", "mixamorig:LeftToe_End", "mixamorig:RightToeBase", "mixamorig:RightToe_End"]
    full = canonical_rig(mixamo)
    poor = _leaves_as_end_sites(mixamo, toes[1::2])  # toe ends only: the toe base keeps its end site
    poor = _leaves_as_end_sites(poor, toes[0::2])    # then the toes: the foot ends in an end site
    rig = canonical_rig(poor)
    assert rig.mapping.slot_joints[rig.slots.index("toe_l")] < 0
    for foot in ("mixamorig:LeftFoot", "mixamorig:RightFoot"):
        # The end site lies where the toe was, so the foot's bone is the same bone (it used to be aimed
        # along the shin: the feet of every BVH without toes pointed 73 degrees down on ReActIdle).
        assert quat.angle(quat.mul(_rest(rig, foot), quat.conj(_rest(full, foot)))) < 1e-6


def test_an_end_site_far_from_the_bone_is_not_taken_for_it(mixamo):
    """A head whose one end site is at the nose (forward) is a leaf: it keeps its rest relation to the neck,
    as with no end site at all, instead of being turned 90 degrees to point the nose up."""
    bare = _leaves_as_end_sites(mixamo, ["mixamorig:HeadTop_End"])
    no_tip = Skeleton(bare.names, bare.parents, bare.rest_offsets, bare.rest_rotations)
    nose = Skeleton(bare.names, bare.parents, bare.rest_offsets, bare.rest_rotations,
                    [bare.names.index("mixamorig:Head")], np.array([[0.0, 0.02, 0.12]]))
    up = canonical_rig(bare)      # the end site where the head top was: the bone
    leaf = canonical_rig(no_tip)
    at_nose = canonical_rig(nose)
    head = "mixamorig:Head"
    assert quat.angle(quat.mul(_rest(at_nose, head), quat.conj(_rest(leaf, head)))) < 1e-6
    assert quat.angle(quat.mul(_rest(up, head), quat.conj(_rest(canonical_rig(mixamo), head)))) < 1e-6


def test_reactidle_feet_and_head_keep_their_direction_on_a_mixamo_target():
    """ReActIdle's BVH ends its feet and head in end sites: the retargeted feet point where the source's
    do, and the head is not tipped over (it was 87 degrees from the neck's line before stop 23)."""
    warnings.filterwarnings("ignore", category=UserWarning)
    src = load_motion(real_path("motions", "reactidle", "acted", "001_acted.bvh")).slice(0, 200)
    out = retarget_copy(src, load_character(real_path("characters", "mixamo", "Xbot.glb")))
    sk, (wr, wp) = src.skeleton, src.fk()
    ends = sk.end_site_positions(wr, wp)
    tsk, (_, tp) = out.skeleton, out.fk()

    def angle(a, b):
        cos = (a * b).sum(-1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
        return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))

    for side in ("Left", "Right"):
        foot = sk.names.index(f"foot.{side[0]}")
        tip = [k for k, p in enumerate(sk.end_site_parents) if p == foot][0]
        t_foot, t_toe = tsk.names.index(f"mixamorig:{side}Foot"), tsk.names.index(f"mixamorig:{side}ToeBase")
        assert angle(ends[:, tip] - wp[:, foot], tp[:, t_toe] - tp[:, t_foot]).max() < 2.0
    head, top, neck = (tsk.names.index(f"mixamorig:{n}") for n in ("Head", "HeadTop_End", "Neck"))
    assert angle(tp[:, top] - tp[:, head], tp[:, head] - tp[:, neck]).mean() < 35.0


def test_remove_joints_with_end_sites_leaves_the_tips_of_removed_subtrees(mixamo):
    """P1's poorer rigs: a removed subtree under a kept joint leaves one end site at its rest offset (the
    toe under the foot, the head top under the head); a removed joint with kept children (spine1) leaves
    none; the kept joints move exactly as before."""
    from moma_rt import Motion
    from moma_rt.motion import remove_joints

    rng = np.random.default_rng(0)
    rot = quat.normalize(np.tile(quat.identity(), (4, mixamo.num_joints, 1))
                         + 0.2 * rng.normal(size=(4, mixamo.num_joints, 4)))
    clip = Motion(mixamo, rot, np.tile([0.0, 1.0, 0.0], (4, 1)), 30.0)
    gone = ["mixamorig:LeftToeBase", "mixamorig:LeftToe_End", "mixamorig:HeadTop_End", "mixamorig:Spine1"]
    plain, tipped = remove_joints(clip, gone), remove_joints(clip, gone, end_sites=True)
    assert plain.skeleton.end_site_parents.size == mixamo.end_site_parents.size
    parents = [tipped.skeleton.names[p] for p in tipped.skeleton.end_site_parents[mixamo.end_site_parents.size:]]
    assert sorted(parents) == ["mixamorig:Head", "mixamorig:LeftFoot"]
    offsets = tipped.skeleton.end_site_offsets[mixamo.end_site_parents.size:]
    for name, off in zip(parents, offsets):
        child = "mixamorig:LeftToeBase" if name.endswith("Foot") else "mixamorig:HeadTop_End"
        np.testing.assert_allclose(off, mixamo.rest_offsets[mixamo.names.index(child)])
    # Each tip sits where the removed joint was relative to its parent, in every frame (the head itself moves:
    # spine1's rotation is gone).
    wr, wp = clip.fk()
    twr, twp = tipped.fk()
    tips = tipped.skeleton.end_site_positions(twr, twp)[:, mixamo.end_site_parents.size:]
    for k, name in enumerate(parents):
        child = "mixamorig:LeftToeBase" if name.endswith("Foot") else "mixamorig:HeadTop_End"
        np.testing.assert_allclose(tips[:, k] - twp[:, tipped.skeleton.names.index(name)],
                                   wp[:, mixamo.names.index(child)] - wp[:, mixamo.names.index(name)], atol=1e-9)
    np.testing.assert_allclose(tipped.rotations, plain.rotations)


def _poorer(mixamo, gone):
    """A random clip on the synthetic Mixamo rig, the same clip without the joints ``gone`` (their children
    re-parented, as P1 makes them), and the poorer rig's mapping: the slots its joints had."""
    from moma_rt import Motion
    from moma_rt.motion import remove_joints
    from moma_rt.slots import SlotMapping

    rng = np.random.default_rng(3)
    rot = quat.normalize(np.tile(quat.identity(), (6, mixamo.num_joints, 1))
                         + 0.2 * rng.normal(size=(6, mixamo.num_joints, 4)))
    clip = Motion(mixamo, rot, np.tile([0.0, 1.0, 0.0], (6, 1)), 30.0)
    poor = remove_joints(clip, list(gone), end_sites=True)
    full_rig = canonical_rig(mixamo)
    kept = [mixamo.names.index(n) for n in poor.skeleton.names]
    oracle = SlotMapping(poor.skeleton, full_rig.slots, full_rig.mapping.joint_slots[kept].copy(),
                         ("oracle",) * len(kept))
    return clip, poor, oracle


def _worst_world_angle(src, out) -> float:
    """Largest world-rotation difference over the joints of ``src`` that ``out``'s rig has too, in degrees."""
    a, b = src.fk()[0], out.fk()[0]
    names = [n for n in src.skeleton.names if n in out.skeleton.names]
    return max(float(np.degrees(quat.angle(quat.mul(quat.conj(a[:, src.skeleton.names.index(n)]),
                                                     b[:, out.skeleton.names.index(n)])).max())) for n in names)


GONE = {"spine links": ("mixamorig:Spine1", "mixamorig:Spine2"), "neck": ("mixamorig:Neck",),
        "fingers": tuple(f"mixamorig:LeftHand{f}{i}" for f in ("Thumb", "Index", "Middle", "Ring", "Pinky")
                         for i in (1, 2, 3, 4))}


@pytest.mark.parametrize("pattern", sorted(GONE))
def test_paired_frames_keep_every_joint_both_rigs_have_on_the_same_character(mixamo, pattern):
    """A clip copied between a rig and the same rig without some joints, either way: every joint both have
    keeps its world rotation exactly. Each rig's own frames aim the hips and spine at different bones when
    spine links or the neck are missing, and tilt the torso."""
    names = [n for n in GONE[pattern] if n in mixamo.names]
    clip, poor, oracle = _poorer(mixamo, names)
    assert _worst_world_angle(poor, retarget_copy(poor, mixamo, source_mapping=oracle)) < 1e-6
    assert _worst_world_angle(clip, retarget_copy(clip, poor.skeleton, target_mapping=oracle)) < 1e-6
    if pattern != "fingers":
        own_src, own_tgt = canonical_rig(poor.skeleton, oracle), canonical_rig(mixamo)
        unpaired = own_tgt.to_motion(own_src.slot_rotations(poor), own_src.hips_positions(poor), poor.fps)
        assert _worst_world_angle(poor, unpaired) > 1.0


def test_paired_rig_changes_only_the_frames_of_slots_both_rigs_have(mixamo):
    """The rig itself when the other rig has every slot it has; else the slots only this rig has keep their
    own frames (the network predicts them in those), and the shared ones aim at shared slots."""
    _, poor, oracle = _poorer(mixamo, GONE["spine links"])
    full, lean = canonical_rig(mixamo), canonical_rig(poor.skeleton, oracle)
    assert paired_rig(lean, full.present) is lean
    assert paired_rig(full, full.present) is full
    paired = paired_rig(full, lean.present)
    slots = full.slots
    own = [full.mapping.joint_for(n) for n in ("spine1", "spine2")]
    np.testing.assert_allclose(paired.canonical_rest[own], full.canonical_rest[own])
    # The hips aim at the spine on both rigs now (at spine2 on the full rig's own): the lean rig's frame.
    assert slots.aims[slots.index("hips")][0] == slots.index("spine2")
    hips_full, hips_lean = full.mapping.joint_for("hips"), lean.mapping.joint_for("hips")
    assert quat.angle(quat.mul(quat.conj(full.canonical_rest[hips_full]), paired.canonical_rest[hips_full])) > 0.05
    np.testing.assert_allclose(quat.standardize(paired.canonical_rest[hips_full]),
                               quat.standardize(lean.canonical_rest[hips_lean]), atol=1e-9)


def test_a_rig_framed_from_its_motion_pairs_from_the_same_frames():
    """Bandai's zero pose is not a pose, so its roll references come from the clip. Paired with CesiumMan
    (no clavicles), the rig is rebuilt from the clip frames it kept: the same frames as building it from the
    clip with the shared slots directly."""
    motion = load_motion(real_path("motions", "bandai-1", "data", "dataset-1_walk_normal_001.bvh")).slice(0, 200)
    rig = canonical_rig(motion.skeleton, motion=motion)
    assert rig.reference_source == "motion" and rig.reference_world is not None
    target = canonical_rig(load_character(real_path("characters", "khronos", "CesiumMan.gltf")).skeleton)
    assert (rig.present & ~target.present).any()
    paired = paired_rig(rig, target.present)
    direct = canonical_rig(motion.skeleton, rig.mapping, motion=motion, shared_slots=rig.present & target.present)
    np.testing.assert_allclose(quat.standardize(paired.canonical_rest), quat.standardize(direct.canonical_rest),
                               atol=1e-12)
    clavicle = rig.mapping.joint_for("clavicle_l")
    np.testing.assert_allclose(paired.canonical_rest[clavicle], rig.canonical_rest[clavicle])  # not shared


def test_a_bone_far_from_its_canonical_direction_pairs_as_the_leaf_the_poorer_rig_makes_it(mixamo):
    """The robot's thumb: its bone to thumb2 points far from the canonical thumb. A rig without thumb2 keeps
    an end site there, which the tip rule finds implausible and makes thumb1 a leaf; paired with that rig,
    the full rig judges the bone the same way, so a copied thumb keeps its world rotation (on the robot in
    P1 every method's thumbs were 97 degrees off before stop 32). Here an index finger bent straight back."""
    index2 = mixamo.names.index("mixamorig:LeftHandIndex2")
    offsets = mixamo.rest_offsets.copy()
    offsets[index2] = -offsets[index2]
    bent = Skeleton(mixamo.names, mixamo.parents, offsets, mixamo.rest_rotations, mixamo.end_site_parents,
                    mixamo.end_site_offsets)
    clip, poor, oracle = _poorer(bent, ["mixamorig:LeftHandIndex2"])
    lean, full = canonical_rig(poor.skeleton, oracle), canonical_rig(bent)
    index1 = full.slots.index("index1_l")
    # Each rig's own frames disagree (the full rig aims index1 at index2, the poorer one makes it a leaf) ...
    own = quat.angle(quat.mul(quat.conj(full.canonical_rest[full.mapping.slot_joints[index1]]),
                              lean.canonical_rest[lean.mapping.slot_joints[index1]]))
    assert np.degrees(own) > 30.0
    # ... and paired, every joint both rigs have keeps its world rotation, either way.
    assert _worst_world_angle(poor, retarget_copy(poor, bent, source_mapping=oracle)) < 1e-6
    assert _worst_world_angle(clip, retarget_copy(clip, poor.skeleton, target_mapping=oracle)) < 1e-6


def test_robot_thumbs_keep_their_world_rotation_from_a_source_without_thumb2():
    """The real case: the Quaternius robot's *Dance* without its second thumb links, copied back onto the
    robot: Thumb.L and Thumb.R turn exactly as in the clip."""
    from moma_rt.motion import remove_joints
    from moma_rt.slots import SlotMapping

    clip = load_motion(real_path("characters", "quaternius", "robot.glb"), clip="Robot_Dance").slice(0, 40)
    rig = canonical_rig(clip.skeleton, motion=clip)
    gone = ["Thumb2.L", "Thumb2.R"]
    poor = remove_joints(clip, gone, end_sites=True)
    kept = [clip.skeleton.names.index(n) for n in poor.skeleton.names]
    oracle = SlotMapping(poor.skeleton, rig.slots, rig.mapping.joint_slots[kept].copy(), ("oracle",) * len(kept))
    out = retarget_copy(poor, clip.skeleton, source_rig=canonical_rig(poor.skeleton, oracle, motion=poor),
                        target_rig=rig)
    a, b = clip.fk()[0], out.fk()[0]
    for name in ("Thumb.L", "Thumb.R"):
        j = clip.skeleton.names.index(name)
        assert np.degrees(quat.angle(quat.mul(quat.conj(a[:, j]), b[:, j])).max()) < 1e-4, name


def test_remove_joints_keeps_animated_translations(mixamo):
    """A clip that animates bone translations (UE's pelvis under a still root, FBX curves off the bind
    offsets) keeps them on the poorer rig: joints with no removed ancestor keep their world positions
    exactly, and with translations at the rest offsets the result is that of a clip without them."""
    from moma_rt import Motion
    from moma_rt.motion import remove_joints

    rng = np.random.default_rng(5)
    t, j = 5, mixamo.num_joints
    rot = quat.normalize(np.tile(quat.identity(), (t, j, 1)) + 0.2 * rng.normal(size=(t, j, 4)))
    root = np.tile([0.0, 1.0, 0.0], (t, 1))
    moved = mixamo.rest_offsets[None] * (1.0 + 0.1 * rng.normal(size=(t, j, 1))) + 0.01 * rng.normal(size=(t, j, 3))
    gone = ["mixamorig:Spine1", "mixamorig:LeftToe_End"]
    clip = Motion(mixamo, rot, root, 30.0, moved)
    poor = remove_joints(clip, gone, end_sites=True)
    assert poor.translations is not None
    below = mixamo.ancestor_matrix[[mixamo.names.index(n) for n in gone]].any(axis=0)
    untouched = [n for k, n in enumerate(mixamo.names) if not below[k]]
    wp, pp = clip.fk()[1], poor.fk()[1]
    for n in untouched:
        np.testing.assert_allclose(pp[:, poor.skeleton.names.index(n)], wp[:, mixamo.names.index(n)], atol=1e-12)
    # Spine2 hangs from the spine through spine1's rest rotation and both animated translations.
    s1, s2 = mixamo.names.index("mixamorig:Spine1"), mixamo.names.index("mixamorig:Spine2")
    np.testing.assert_allclose(poor.translations[:, poor.skeleton.names.index("mixamorig:Spine2")],
                               moved[:, s1] + quat.rotate(mixamo.rest_rotations[s1], moved[:, s2]), atol=1e-12)
    at_rest = Motion(mixamo, rot, root, 30.0, np.broadcast_to(mixamo.rest_offsets, (t, j, 3)).copy())
    plain = remove_joints(Motion(mixamo, rot, root, 30.0), gone, end_sites=True)
    np.testing.assert_allclose(remove_joints(at_rest, gone, end_sites=True).fk()[1], plain.fk()[1], atol=1e-12)


def test_ue_clip_without_spine_02_keeps_the_legs_where_they_were():
    """The real case: UE's rifle jog animates the pelvis and most bones' translations; without spine_02 the
    legs (no removed ancestor) stay exactly where the clip has them (0.15 m off before stop 32)."""
    from moma_rt.motion import remove_joints

    clip = load_motion(real_path("fbx", "ue_rifle_jog_fwd.fbx")).slice(0, 20)
    assert clip.translations is not None
    poor = remove_joints(clip, ["spine_02"], end_sites=True)
    wp, pp = clip.fk()[1], poor.fk()[1]
    for n in ("pelvis", "foot_l", "foot_r", "ball_r", "spine_01"):
        np.testing.assert_allclose(pp[:, poor.skeleton.names.index(n)], wp[:, clip.skeleton.names.index(n)],
                                   atol=1e-9, err_msg=n)


def _p1_copied_back(clip, rig) -> dict:
    """Each P1 pattern's poorer clip copied back onto ``clip``'s own rig: per pattern, the largest world-rotation
    difference, in degrees, over the mapped joints both rigs have, and that joint's name."""
    from moma_rt.evaluation.p1_cross_skeleton import P1_VARIANTS, p1_removed_joints
    from moma_rt.motion import remove_joints
    from moma_rt.slots import SlotMapping

    sk = clip.skeleton
    out = {}
    for variant, drop in P1_VARIANTS.items():
        removed = set(p1_removed_joints(rig, drop))
        if not removed:
            continue
        kept = [j for j in range(sk.num_joints) if j not in removed]
        poor = remove_joints(clip, [sk.names[j] for j in sorted(removed)], end_sites=True)
        oracle = SlotMapping(poor.skeleton, rig.slots, rig.mapping.joint_slots[kept].copy(), ("oracle",) * len(kept))
        back = retarget_copy(poor, sk, source_rig=canonical_rig(poor.skeleton, oracle, motion=poor), target_rig=rig)
        both = [j for j in kept if rig.mapping.joint_slots[j] >= 0]
        a, b = clip.fk()[0][:, both], back.fk()[0][:, both]
        per_joint = np.degrees(quat.angle(quat.mul(quat.conj(a), b))).max(axis=0)
        k = int(np.argmax(per_joint))
        out[variant] = (float(per_joint[k]), sk.names[both[k]])
    return out


P1_CLIPS = [("characters/mixamo/Soldier.glb", "Walk"), ("characters/mixamo/Xbot.glb", "run"),
            ("fbx/ue_roll_forward_inplace.fbx", None), ("characters/quaternius/robot.glb", "Robot_Dance")]


@pytest.mark.parametrize("path,clip", P1_CLIPS)
def test_every_p1_pattern_copies_the_joints_both_rigs_have_exactly(path, clip):
    """P1's poorer clips copied back onto their own full rig: every mapped joint both rigs have turns in the
    world exactly as in the clip, for all four removal patterns. Before stop 32 a hand without its fingers
    (6 degrees on Mixamo, 13 on UE), a head with eyes but no head end (Xbot, 10), a head without its neck
    (the robot, 13) and the robot's thumbs without thumb2 (97) were copied in frames the two rigs made
    differently, so every method in P1 carried that error."""
    full = load_motion(real_path(*path.split("/")), clip=clip).slice(0, 30)
    for variant, (worst, joint) in _p1_copied_back(full, canonical_rig(full.skeleton, motion=full)).items():
        assert worst < 1e-3, (variant, joint, worst)


def _stance_tilt(source_path, source_clip, target_path) -> float:
    """Mean tilt, in degrees, of the target's feet from their rest orientation over the frames each foot is
    lowest (a fifth of the clip): feet flat at rest should land flat."""
    src = load_motion(real_path(*source_path.split("/")), clip=source_clip).slice(0, 200)
    target = load_character(real_path(*target_path.split("/")))
    out = retarget_copy(src, target)
    rig = canonical_rig(target.skeleton)
    w0 = target.skeleton.rest_pose[0]
    wr, wp = out.fk()
    tilts = []
    for name in ("foot_l", "foot_r"):
        j = rig.mapping.joint_for(name)
        up = quat.rotate(quat.mul(wr[:, j], quat.conj(w0[j])), np.array([0.0, 1.0, 0.0]))
        low = wp[:, j, 1] <= np.percentile(wp[:, j, 1], 20)
        tilts.append(np.degrees(np.arccos(np.clip(up[low, 1], -1.0, 1.0))).mean())
    return float(np.mean(tilts))


def test_leaves_shared_between_standing_rigs_land_the_feet_flat():
    """The robot's feet are leaves (no toe joint). Paired with it, Soldier's feet are framed as leaves too,
    so a walk copied onto the robot lands them flat (stance tilt 3.8 degrees; 15 when Soldier's feet were
    aimed at its toes), and the robot's walk lands Xbot's feet flat (1.4; 20 before)."""
    assert _stance_tilt("characters/mixamo/Soldier.glb", "Walk", "characters/quaternius/robot.glb") < 8.0
    assert _stance_tilt("characters/quaternius/robot.glb", "Robot_Walking", "characters/mixamo/Xbot.glb") < 8.0


def test_leaves_of_a_rig_whose_rest_is_not_a_pose_are_not_shared():
    """Bandai's zero pose is not a pose, so its leaves (head, hands, toes) say nothing about a bone: shared,
    they tilted the robot's feet 60 degrees at every step. The robot keeps its own frames there (stance tilt
    13-17 degrees, as before stop 32)."""
    motion = load_motion(real_path("motions", "bandai-1", "data", "dataset-1_walk_normal_001.bvh")).slice(0, 200)
    rig = canonical_rig(motion.skeleton, motion=motion)
    assert not rig.rest_plausible and rig.leaf_slots.any() and rig.rest_pose_leaves is None
    assert _stance_tilt("motions/bandai-1/data/dataset-1_walk_normal_001.bvh", None,
                        "characters/quaternius/robot.glb") < 25.0


@pytest.mark.parametrize("convention", sorted(conventions()))
def test_every_naming_convention_copies_p1s_poorer_rigs_back_exactly(convention):
    """Each rig naming convention's synthetic rig, cut down by every P1 pattern and copied back onto itself:
    the joints both rigs have keep their world rotations. Before stop 32 the head without its neck was 9.7
    degrees off on most conventions (a leaf keeping its rest relation to a parent the other rig lacks), and
    Kinect's wrist without its hand tip 6."""
    from moma_rt import Motion

    sk = conventions()[convention][0]
    rng = np.random.default_rng(0)
    clip = Motion(sk, quat.normalize(np.tile(quat.identity(), (4, sk.num_joints, 1))
                                     + 0.2 * rng.normal(size=(4, sk.num_joints, 4))),
                  np.tile([0.0, 1.0, 0.0], (4, 1)), 30.0)
    for variant, (worst, joint) in _p1_copied_back(clip, canonical_rig(sk)).items():
        assert worst < 1e-4, (variant, joint, worst)
