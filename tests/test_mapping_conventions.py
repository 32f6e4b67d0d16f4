"""Joint mapping across naming conventions: synthetic rigs of every convention, the real rigs and
characters key joint by key joint, null overrides, ambiguity, deform-bone preference, the structure
fallback on real geometry, and A-pose rest poses canonicalised to the same T-pose."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from moma_rt import Character, MappingError, Motion, load_character, load_motion, quat
from moma_rt.canonical import canonical_rig
from moma_rt.runtime.retargeter import Retargeter
from moma_rt.slots import map_skeleton, normalize_name, parse_name
from tests.conftest import real_path
from tests.mapping_rigs import KEY, build, conventions, duplicate_chains

CONVENTIONS = conventions()


def _key_joints(mapping, slots=KEY) -> dict[str, str | None]:
    sk = mapping.skeleton
    return {s: (sk.names[mapping.joint_for(s)] if mapping.joint_for(s) >= 0 else None) for s in slots}


@pytest.mark.parametrize("name", list(CONVENTIONS))
def test_every_convention_maps_the_key_joints_exactly(name):
    sk, expected = CONVENTIONS[name]
    assert set(expected) == set(KEY), f"{name}: the synthetic rig lacks key joints"
    mapping = map_skeleton(sk)
    assert _key_joints(mapping) == expected, mapping.report()


def test_convention_details():
    """Beyond the 14 key joints: what each convention gets wrong most easily."""
    sk, _ = CONVENTIONS["DAZ Genesis"]
    m = map_skeleton(sk).as_dict()
    assert m["neck"] == "neck" and m["chestUpper"] == "spine2" and m["lCollar"] == "clavicle_l"
    assert m["lShldrTwist"] is None and m["lButtock"] is None and m["lCarpal2"] is None
    assert m["lThumb1"] == "thumb1_l" and m["lMid2"] == "middle2_l" and m["rPinky3"] == "pinky3_r"
    sk, _ = CONVENTIONS["3ds Max Biped Bip01"]
    m = map_skeleton(sk).as_dict()
    assert m["Bip01 L Finger0"] == "thumb1_l" and m["Bip01 L Finger01"] == "thumb2_l"
    assert m["Bip01 R Finger4"] == "pinky1_r" and m["Bip01 L Clavicle"] == "clavicle_l"
    sk, _ = CONVENTIONS["UE mannequin"]
    m = map_skeleton(sk).as_dict()
    assert all(m[n] is None for n in ("ik_foot_root", "ik_foot_l", "ik_hand_gun", "ik_hand_r",
                                      "upperarm_twist_01_l", "calf_twist_01_r"))
    assert m["index_01_l"] == "index1_l" and m["ball_r"] == "toe_r" and m["clavicle_l"] == "clavicle_l"
    sk, _ = CONVENTIONS["HIK Character1_"]
    m = map_skeleton(sk).as_dict()
    assert all(v is None for k, v in m.items() if "RIGMESH" in k or "Ctrl" in k)
    sk, _ = CONVENTIONS["CMU ASF"]
    m = map_skeleton(sk).as_dict()
    assert m["lhipjoint"] is None and m["thorax"] == "spine2" and m["lclavicle"] == "clavicle_l"
    sk, _ = CONVENTIONS["SMPL"]
    m = map_skeleton(sk).as_dict()
    assert m["left_collar"] == "clavicle_l" and m["left_foot"] == "toe_l"
    sk, _ = CONVENTIONS["Kinect"]
    assert map_skeleton(sk).as_dict()["FootLeft"] == "toe_l"
    sk, _ = CONVENTIONS["Rigify DEF-"]
    m = map_skeleton(sk).as_dict()
    assert all(v is None for k, v in m.items() if k.startswith(("ORG-", "MCH-")))
    assert m["DEF-spine.004"] == "neck" and m["DEF-thigh.L.001"] is None


def test_names_are_read_word_by_word():
    assert normalize_name("lHip")[1:3] == ("hip", "l")
    assert normalize_name("lhip")[1:3] == ("hip", "l")
    assert normalize_name("leg")[1:3] == ("leg", None)  # not "l" + "eg"
    assert normalize_name("lowerback")[1:3] == ("lowerback", None)
    assert normalize_name("ribs")[2] is None and normalize_name("Ring1")[2] is None
    assert normalize_name("rfemur")[1:3] == ("femur", "r")
    assert normalize_name("lefttoebase")[1:3] == ("toebase", "l")
    for n in ("LeftUpLeg", "L_Thigh", "Thigh_L", "thigh.L", "Character1_LeftUpLeg", "mixamorig7:LeftUpLeg",
              "Bip01 L Thigh", "J_Bip_L_UpperLeg", "DEF-thigh.L", "HipLeft", "left_hip", "lThighBend", "thigh_l"):
        p = parse_name(n)
        assert p.side == "l" and p.category in ("upper_leg", "hips"), (n, p)
    assert parse_name("ik_foot_l").category == "ignore"
    assert parse_name("MCH-thigh_ik.L").category == "ignore"
    assert parse_name("Character1_LeftLeg_RIGMESH").category == "ignore"
    assert parse_name("ORG-thigh.L").rank > parse_name("DEF-thigh.L").rank


def _real(rel):
    warnings.simplefilter("ignore")
    path = real_path(*rel.split("/"))
    if path.suffix in (".glb", ".gltf"):
        c = load_character(path)
        return c.skeleton, c
    return load_motion(path).skeleton, None


_L = lambda *n: dict(zip(KEY, n))  # noqa: E731  (hips, legs l, legs r, arms l, arms r, head)
_MIXAMO = _L(*[f"mixamorig:{n}" for n in ("Hips", "LeftUpLeg", "LeftLeg", "LeftFoot", "RightUpLeg", "RightLeg",
                                          "RightFoot", "LeftArm", "LeftForeArm", "LeftHand", "RightArm",
                                          "RightForeArm", "RightHand", "Head")])
_QUATERNIUS = _L("Body", "UpperLeg.L", "LowerLeg.L", "Foot.L", "UpperLeg.R", "LowerLeg.R", "Foot.R", "UpperArm.L",
                 "LowerArm.L", "Palm2.L", "UpperArm.R", "LowerArm.R", "Palm2.R", "Head")
_KHRONOS = _L("node2", "node7", "node8", "node9", "node3", "node4", "node5", "node16", "node17", "node18",
              "node13", "node14", "node15", "node20")
_DAZ_CMU = _L("hip", "lhip", "lknee", "lfoot", "rhip", "rknee", "rfoot", "lshoulder", "lelbow", "lhand",
              "rshoulder", "relbow", "rhand", "head")
REAL = {
    "rigs/daz_pirouette.bvh": _L("hip", "lThigh", "lShin", "lFoot", "rThigh", "rShin", "rFoot", "lShldr",
                                 "lForeArm", "lHand", "rShldr", "rForeArm", "rHand", "head"),
    "rigs/daz_cmu_49_04.bvh": _DAZ_CMU,
    "rigs/daz_cmu_102_01cc.bvh": _DAZ_CMU,
    "rigs/games105_idle.bvh": _L("RootJoint", "lHip", "lKnee", "lAnkle", "rHip", "rKnee", "rAnkle", "lShoulder",
                                 "lElbow", "lWrist", "rShoulder", "rElbow", "rWrist", "torso_head"),
    "characters/mixamo/Xbot.glb": _MIXAMO, "characters/mixamo/Ybot.glb": _MIXAMO,
    "characters/mixamo/Soldier.glb": _MIXAMO, "characters/mixamo/Mannequin.glb": _MIXAMO,
    "characters/quaternius/robot.glb": _QUATERNIUS, "characters/quaternius/RobotExpressive.glb": _QUATERNIUS,
    "characters/quaternius/Wizard.glb": dict(_QUATERNIUS, hand_l="Fist.L", hand_r="Fist.R"),
    "characters/khronos/CesiumMan.gltf": _KHRONOS, "characters/khronos/RiggedFigure.glb": _KHRONOS,
    "characters/misc/girl.glb": _L("Root", "UpperLeg.L", "LowerLeg.L", "Foot.L", "UpperLeg.R", "LowerLeg.R",
                                   "Foot.R", "UpperArm.L", "LowerArm.L", "Palm.L", "UpperArm.R", "LowerArm.R",
                                   "Palm.R", "Head"),
    "motions/bandai-1/data/dataset-1_walk_normal_001.bvh": _L(
        "Hips", "UpperLeg_L", "LowerLeg_L", "Foot_L", "UpperLeg_R", "LowerLeg_R", "Foot_R", "UpperArm_L",
        "LowerArm_L", "Hand_L", "UpperArm_R", "LowerArm_R", "Hand_R", "Head"),
    "motions/cmu/01_01.bvh": _L("Hips", "LeftUpLeg", "LeftLeg", "LeftFoot", "RightUpLeg", "RightLeg", "RightFoot",
                                "LeftArm", "LeftForeArm", "LeftHand", "RightArm", "RightForeArm", "RightHand",
                                "Head"),
    # No hands in this capture.
    "motions/reactidle/acted/001_acted.bvh": _L("pelvis", "thigh.L", "shin.L", "foot.L", "thigh.R", "shin.R",
                                                "foot.R", "upper_arm.L", "forearm.L", None, "upper_arm.R",
                                                "forearm.R", None, "face"),
    # DeepMimic's "neck" carries the head.
    "motions/deepmimic/motions/humanoid3d_walk.txt": _L(
        "root", "left_hip", "left_knee", "left_ankle", "right_hip", "right_knee", "right_ankle", "left_shoulder",
        "left_elbow", "left_wrist", "right_shoulder", "right_elbow", "right_wrist", "neck"),
}


@pytest.mark.parametrize("rel", list(REAL), ids=lambda r: r.split("/")[-1])
def test_real_rigs_map_every_key_joint_right(rel):
    sk, character = _real(rel)
    deform = character if character is not None and character.has_mesh else None
    mapping = map_skeleton(sk, deform_joints=deform)
    assert _key_joints(mapping) == REAL[rel], mapping.report()
    if "daz" in rel:
        assert mapping.as_dict()["neck"] == "neck"  # not the chest


RENAMED = ["motions/cmu/01_01.bvh", "rigs/games105_idle.bvh", "rigs/daz_pirouette.bvh", "rigs/daz_cmu_49_04.bvh",
           "rigs/daz_cmu_102_01cc.bvh", "motions/reactidle/acted/001_acted.bvh", "characters/mixamo/Xbot.glb"]


@pytest.mark.parametrize("rel", RENAMED, ids=lambda r: r.split("/")[-1])
def test_structure_fallback_on_real_geometry_with_meaningless_names(rel):
    """joint1..jointN: legs down from the hips, arms sideways from the chest, head at the spine's end."""
    sk, _ = _real(rel)
    anonymous = dataclasses.replace(sk, names=tuple(f"joint{i + 1}" for i in range(sk.num_joints)))
    mapping = map_skeleton(anonymous)
    want = {s: (f"joint{sk.index(n) + 1}" if n else None) for s, n in REAL[rel].items()}
    assert _key_joints(mapping) == want, mapping.report()
    assert all(r.startswith(("topology", "structure", "fallback")) for r, s in
               zip(mapping.reasons, mapping.joint_slots) if s >= 0)


def test_null_override_leaves_the_slot_empty(tmp_path):
    sk, expected = CONVENTIONS["Mixamo mixamorig:"]
    m = map_skeleton(sk, overrides={"mixamorig:LeftUpLeg": None})
    d = m.as_dict()
    assert d["mixamorig:LeftUpLeg"] is None
    assert m.joint_for("upper_leg_l") == -1  # nothing slid up into it
    assert d["mixamorig:LeftLeg"] == "lower_leg_l" and d["mixamorig:LeftFoot"] == "foot_l"
    assert m.left_empty == ("upper_leg_l",) and "upper_leg_l" in m.report()
    # The same from a file, and on a rig mapped by structure alone.
    f = tmp_path / "map.json"
    f.write_text('{"mixamorig:LeftArm": null}')
    m = map_skeleton(sk, overrides=f)
    assert m.joint_for("upper_arm_l") == -1 and m.as_dict()["mixamorig:LeftForeArm"] == "lower_arm_l"
    anon, _ = build({"hips": "a", "spine": "b", "spine1": "c", "neck": "d", "head": "e", "upper_arm": "f{s}",
                     "lower_arm": "g{s}", "hand": "h{s}", "upper_leg": "i{s}", "lower_leg": "j{s}", "foot": "k{s}"})
    m = map_skeleton(anon, overrides={"il": None})
    assert m.joint_for("upper_leg_l") == -1 and m.as_dict()["jl"] == "lower_leg_l"
    # A null that settles a tie leaves nothing empty: the other candidate takes the slot.
    dup, exp, _ = duplicate_chains()
    nulls = {n: None for n in dup.names if n.startswith(("IK|", "FK|"))}
    m = map_skeleton(dup, overrides=nulls)
    assert _key_joints(m, list(exp)) == exp and m.left_empty == ()


def test_ambiguity_is_an_error_listing_the_candidates():
    dup, _, _ = duplicate_chains()
    with pytest.raises(MappingError) as err:
        map_skeleton(dup)
    msg = str(err.value)
    assert "ambiguous" in msg and "'IK|UpperLeg.L'" in msg and "'FK|UpperLeg.L'" in msg and "'UpperLeg.L'" in msg
    # Two equally named thighs in two namespaces, no skin to tell them apart.
    sk, _ = build(_mixamo_names(), [("Other:LeftUpLeg", "Hips", (0.12, -0.05, 0.0))])
    with pytest.raises(MappingError, match="Other:LeftUpLeg"):
        map_skeleton(sk)


def _mixamo_names():
    return {k: v.replace("mixamorig:", "") for k, v in
            {"hips": "Hips", "spine": "Spine", "spine1": "Spine1", "neck": "Neck", "head": "Head",
             "clavicle": "{Side}Shoulder", "upper_arm": "{Side}Arm", "lower_arm": "{Side}ForeArm",
             "hand": "{Side}Hand", "upper_leg": "{Side}UpLeg", "lower_leg": "{Side}Leg", "foot": "{Side}Foot"}.items()}


def test_deform_bones_win_over_control_chains():
    dup, expected, deform = duplicate_chains()
    for given in (deform, [dup.index(n) for n in deform], np.isin(dup.names, deform)):
        m = map_skeleton(dup, deform_joints=given)
        assert _key_joints(m, list(expected)) == expected
    j = dup.index("UpperLeg.L")
    assert "deform-bone preference" in m.reasons[j] and "IK|UpperLeg.L" in m.reasons[j]
    # From a Character: the skinned joints are the deform joints.
    verts = np.zeros((len(deform), 3))
    skin = np.array([[dup.index(n)] for n in deform])
    char = Character(dup, verts, np.zeros((0, 3), dtype=np.int64), skin, np.ones((len(deform), 1)))
    assert _key_joints(map_skeleton(dup, deform_joints=char), list(expected)) == expected
    rig = canonical_rig(dup, deform_joints=char)
    assert rig.mapping.joint_for("upper_leg_l") == j


def test_report_says_how_each_joint_was_decided():
    sk, _ = CONVENTIONS["UE mannequin"]
    report = map_skeleton(sk, overrides={"head": "head"}).report()
    lines = {line.split()[0]: line for line in report.splitlines()[1:] if line.strip()}
    assert "alias 'thigh'" in lines["thigh_l"]
    assert "structure" in lines["spine_01"]
    assert "override" in lines["head"]
    assert "ignored: control word 'ik'" in lines["ik_foot_l"]
    assert "twist" in lines["upperarm_twist_01_l"]


# --------------------------------------------------------------------------------------------------------
# Rest poses: A-pose and other bind poses canonicalise to the same T-pose

def _a_pose(skeleton, degrees=45.0):
    """The same rig with its upper arms turned ``degrees`` down in the rest pose (an A-pose bind)."""
    rot = skeleton.rest_rotations.copy()
    world = skeleton.rest_pose[0]
    m = map_skeleton(skeleton)
    for side, sign in (("l", -1.0), ("r", 1.0)):
        j = m.joint_for(f"upper_arm_{side}")
        w = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.radians(sign * degrees))
        par = world[skeleton.parents[j]]
        # A world turn about the forward axis, expressed in the parent's frame.
        rot[j] = quat.mul(quat.mul(quat.conj(par), quat.mul(w, par)), rot[j])
    return dataclasses.replace(skeleton, rest_rotations=rot)


def _round_trip(motion, a_skeleton):
    r = Retargeter()
    there = r.retarget(motion, Character(a_skeleton, name="A"), method="copy", optimize=False).motion
    back = r.retarget(there, Character(motion.skeleton, name="T"), method="copy", optimize=False).motion
    return there, back


def test_a_pose_rig_round_trip_is_unchanged():
    """T-pose rig -> A-pose rig (arms 45 degrees down) -> T-pose rig: the clip comes back.

    Error bound: joint positions within 1e-6 of the body height, joint world rotations within 1e-4 rad
    (float64 round trip; the two rigs differ only in their bind pose)."""
    sk, _ = CONVENTIONS["Mixamo mixamorig:"]
    rng = np.random.default_rng(0)
    t = 40
    rotations = quat.normalize(np.concatenate([np.ones((t, sk.num_joints, 1)),
                                               0.3 * rng.normal(size=(t, sk.num_joints, 3))], axis=2))
    unmapped = map_skeleton(sk).joint_slots < 0  # joints no slot drives keep their rest on any target
    rotations[:, unmapped] = sk.rest_rotations[unmapped]
    root = np.cumsum(0.01 * rng.normal(size=(t, 3)), axis=0) + sk.rest_offsets[0]
    motion = Motion(sk, rotations, root, 30.0)
    a_sk = _a_pose(sk)
    assert map_skeleton(a_sk).as_dict() == map_skeleton(sk).as_dict()
    # Both bind poses canonicalise to the same T-pose.
    rig_t, rig_a = canonical_rig(sk), canonical_rig(a_sk)
    assert np.allclose(rig_t.canonical_positions, rig_a.canonical_positions, atol=1e-9)
    there, back = _round_trip(motion, a_sk)
    wr0, wp0 = motion.fk()
    wr1, wp1 = back.fk()
    height = rig_t.height
    assert np.abs(wp1 - wp0).max() < 1e-6 * height
    assert quat.angle(quat.mul(quat.conj(wr0), wr1)).max() < 1e-4
    # On the A-pose rig the arms move as on the T-pose rig: same world positions.
    assert np.abs(there.fk()[1] - wp0).max() < 1e-6 * height


@pytest.mark.parametrize("rel", ["motions/cmu/01_01.bvh", "rigs/daz_pirouette.bvh", "rigs/games105_idle.bvh"],
                         ids=lambda r: r.split("/")[-1])
def test_a_pose_round_trip_on_real_clips(rel):
    """A real clip onto its own rig re-bound in an A-pose (arms 40 degrees down), and back, lands where the
    same round trip through the unchanged T-pose rig lands: within 1e-6 of the body height. (Copying
    leaves joints no slot drives, such as CMU's hip links, at rest either way: that part is not the bind
    pose's doing, so the reference is the T-pose round trip, not the clip itself.)"""
    warnings.simplefilter("ignore")
    motion = load_motion(real_path(*rel.split("/")))
    motion = dataclasses.replace(motion, rotations=motion.rotations[:120], root_positions=motion.root_positions[:120],
                                 translations=None if motion.translations is None else motion.translations[:120])
    _, back_a = _round_trip(motion, _a_pose(motion.skeleton, 40.0))
    _, back_t = _round_trip(motion, motion.skeleton)
    height = canonical_rig(motion.skeleton).height
    err = np.abs(back_a.fk()[1] - back_t.fk()[1]).max()
    assert err < 1e-6 * height, err
    mapped = map_skeleton(motion.skeleton).joint_slots >= 0
    turn = quat.angle(quat.mul(quat.conj(motion.fk()[0][:, mapped]), back_a.fk()[0][:, mapped]))
    assert turn.max() < 1e-4, turn.max()
