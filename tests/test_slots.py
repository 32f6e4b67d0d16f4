"""Slot mapping and canonicalisation on every real character and skeleton, plus synthetic unit cases."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from moma_rt import MappingError, Skeleton, load_character, load_motion
from moma_rt.canonical import canonical_rig
from moma_rt.slots import default_slots, load_mapping_file, map_skeleton, normalize_name
from tests.conftest import real_path

HUMAN = ["hips", "spine2", "head", "upper_arm_l", "lower_arm_l", "upper_arm_r", "lower_arm_r",
         "upper_leg_l", "lower_leg_l", "foot_l", "upper_leg_r", "lower_leg_r", "foot_r"]
HANDS = ["hand_l", "hand_r"]
FINGERS = [f"{f}{k}_{s}" for f in ("thumb", "index", "middle", "ring", "pinky") for k in (1, 2, 3) for s in "lr"]

# (path inside the data folder, slots that must be found)
CASES = [
    ("characters/mixamo/Xbot.glb", HUMAN + HANDS + FINGERS + ["spine", "spine1", "neck", "head_end", "eye_l",
                                                               "eye_r", "toe_l", "toe_r", "clavicle_l"]),
    ("characters/mixamo/Ybot.glb", HUMAN + HANDS + FINGERS + ["spine1", "neck", "toe_l", "toe_end_r"]),
    ("characters/mixamo/Mannequin.glb", HUMAN + HANDS + FINGERS),
    ("characters/mixamo/Soldier.glb", HUMAN + HANDS + ["thumb1_l", "index1_l", "pinky1_r", "toe_l"]),
    ("characters/quaternius/robot.glb", HUMAN + HANDS + ["thumb1_l", "index1_l", "middle1_l", "ring1_l"]),
    ("characters/quaternius/RobotExpressive.glb", HUMAN + HANDS + ["thumb1_r", "index2_r"]),
    ("characters/quaternius/Wizard.glb", HUMAN + HANDS + ["thumb1_l"]),
    ("characters/khronos/CesiumMan.gltf", HUMAN + HANDS + ["toe_l", "toe_r", "neck"]),
    ("characters/khronos/RiggedFigure.glb", HUMAN + HANDS),
    ("characters/khronos/Fox.glb", ["hips", "spine", "neck", "head", "upper_arm_l", "lower_arm_l", "hand_l",
                                    "upper_arm_r", "upper_leg_l", "lower_leg_l", "foot_l", "toe_l",
                                    "upper_leg_r", "tail1", "tail2", "tail3"]),
    ("characters/misc/girl.glb", HUMAN + HANDS + ["clavicle_l", "neck"]),
    ("characters/misc/greenman.glb", ["hips", "spine2", "hand_l", "hand_r", "upper_leg_l", "lower_leg_l",
                                      "upper_leg_r", "lower_leg_r"]),
    ("characters/khronos/SimpleSkin.gltf", ["hips"]),
    ("motions/bandai-1/data/dataset-1_walk_normal_001.bvh", HUMAN + HANDS + ["spine", "neck", "toe_l"]),
    ("motions/bandai-2/data", HUMAN + HANDS),
    ("motions/cmu/01_01.bvh", HUMAN + HANDS + ["spine", "spine1", "neck", "thumb1_l", "middle1_r", "toe_r"]),
    ("motions/reactidle/acted/001_acted.bvh", HUMAN + ["spine", "neck", "clavicle_r"]),
    ("motions/creatures/Elephant-idle1.bvh", HUMAN + HANDS + ["tail1", "tail4", "toe_l"]),
    ("motions/creatures/Crab-dance-long.bvh", ["hips", "upper_leg_l", "upper_leg_r", "eye_l", "eye_r"]),
    # DeepMimic's "neck" carries the head: it fills the head slot.
    ("motions/deepmimic/motions/humanoid3d_walk.txt", HUMAN + HANDS),
    ("motions/deepmimic/motions/dog3d_trot.txt", ["hips", "spine", "spine2", "neck", "head", "upper_arm_l",
                                                  "lower_arm_l", "hand_l", "upper_leg_r", "foot_r", "toe_r",
                                                  "tail1", "tail2"]),
]


def _skeleton(path):
    warnings.simplefilter("ignore")
    if path.is_dir():
        path = sorted(path.glob("*.bvh"))[0]
    if path.suffix in (".glb", ".gltf"):
        return load_character(path).skeleton, None
    m = load_motion(path)
    return m.skeleton, m


@pytest.mark.parametrize("rel,required", CASES, ids=[c[0].split("/")[-1] for c in CASES])
def test_every_real_rig_maps_its_key_slots(rel, required):
    sk, motion = _skeleton(real_path(*rel.split("/")))
    mapping = map_skeleton(sk)
    missing = [s for s in required if not mapping.present[mapping.slots.index(s)]]
    assert not missing, f"{rel}: key slots not found: {missing}\n{mapping.report()}"
    # One joint per slot, and the report names every joint.
    used = mapping.joint_slots[mapping.joint_slots >= 0]
    assert len(used) == len(set(used.tolist()))
    assert all(n in mapping.report() for n in sk.names)


def _canonical_checks(rig):
    """In the canonical T-pose arms point sideways, legs down and the spine up."""
    p = rig.canonical_positions
    j = rig.mapping.joint_for

    def direction(a, b):
        v = p[j(b)] - p[j(a)]
        return v / np.linalg.norm(v)

    checks = {("upper_arm_l", "lower_arm_l"): [1, 0, 0], ("upper_arm_r", "lower_arm_r"): [-1, 0, 0],
              ("lower_arm_l", "hand_l"): [1, 0, 0], ("upper_leg_l", "lower_leg_l"): [0, -1, 0],
              ("lower_leg_r", "foot_r"): [0, -1, 0], ("hips", "spine2"): [0, 1, 0]}
    for (a, b), want in checks.items():
        if j(a) >= 0 and j(b) >= 0:
            assert np.dot(direction(a, b), want) > 0.97, (a, b, direction(a, b))
    for a, b in (("upper_leg_l", "upper_leg_r"), ("upper_arm_l", "upper_arm_r")):
        if j(a) >= 0 and j(b) >= 0:
            assert np.dot(direction(b, a), [1, 0, 0]) > 0.9, f"left is not +X: {a}"


@pytest.mark.parametrize("rel", [c[0] for c in CASES if "Fox" not in c[0] and "dog" not in c[0]
                                 and "Crab" not in c[0] and "SimpleSkin" not in c[0]
                                 and "greenman" not in c[0]], ids=lambda r: r.split("/")[-1])
def test_canonical_t_pose_of_every_humanoid(rel):
    sk, motion = _skeleton(real_path(*rel.split("/")))
    rig = canonical_rig(sk, motion=motion)
    _canonical_checks(rig)
    assert 0.3 < rig.leg_length / rig.height < 0.65


def test_bandai_zero_pose_needs_the_motion():
    sk, motion = _skeleton(real_path("motions", "bandai-1", "data", "dataset-1_walk_normal_001.bvh"))
    rig = canonical_rig(sk, motion=motion)
    assert not rig.rest_plausible and rig.reference_source == "motion"
    # The knees bend backwards in canonical space: thigh-shin-foot bend axis is +X.
    world = motion.fk()
    r = rig.slot_rotations(motion, world)
    slots = rig.slots
    knee = r[:, slots.index("lower_leg_l")]
    from moma_rt import quat
    shin = quat.rotate(knee, np.array([0.0, -1.0, 0.0]))
    thigh = quat.rotate(r[:, slots.index("upper_leg_l")], np.array([0.0, -1.0, 0.0]))
    axis = np.cross(thigh, shin)
    thigh_axis = quat.rotate(r[:, slots.index("upper_leg_l")], np.array([1.0, 0.0, 0.0]))
    bent = np.linalg.norm(axis, axis=1) > 0.2
    assert bent.sum() > 10
    assert np.mean(np.sum(axis[bent] * thigh_axis[bent], axis=1) > 0) > 0.95


def test_normalize_name_reads_conventions():
    assert normalize_name("mixamorig:LeftHandIndex2")[1:] == ("handindex", "l", 2)
    assert normalize_name("Bip01_R_Thigh")[1:3] == ("thigh", "r")
    assert normalize_name("b_LeftLeg01_015")[1:] == ("leg", "l", 1)
    assert normalize_name("upper_arm.L")[1:3] == ("upperarm", "l")
    assert normalize_name("LHipJoint")[1:3] == ("hipjoint", "l")
    assert normalize_name("Ring1")[2] is None


def _toy_skeleton(names):
    # hips > spine > chest > (neck > head, clav_l > arm_l > fore_l > hand_l, clav_r ...), legs.
    parents = [-1, 0, 1, 2, 3, 2, 5, 6, 7, 2, 9, 10, 11, 0, 13, 14, 0, 16, 17]
    pos = np.array([[0, 1, 0], [0, 1.1, 0], [0, 1.3, 0], [0, 1.5, 0], [0, 1.6, 0],
                    [0.05, 1.45, 0], [0.15, 1.45, 0], [0.45, 1.45, 0], [0.7, 1.45, 0],
                    [-0.05, 1.45, 0], [-0.15, 1.45, 0], [-0.45, 1.45, 0], [-0.7, 1.45, 0],
                    [0.1, 0.95, 0], [0.1, 0.5, 0], [0.1, 0.05, 0],
                    [-0.1, 0.95, 0], [-0.1, 0.5, 0], [-0.1, 0.05, 0]], dtype=float)
    off = pos.copy()
    off[1:] -= pos[parents[1:]]
    return Skeleton(tuple(names), parents, off)


def test_topology_maps_unnamed_rig_and_override_file(tmp_path):
    sk = _toy_skeleton([f"n{i}" for i in range(19)])
    m = map_skeleton(sk)
    assert m.as_dict()["n0"] == "hips" and m.as_dict()["n8"] == "hand_l" and m.as_dict()["n15"] == "foot_l"
    assert m.as_dict()["n12"] == "hand_r"
    f = tmp_path / "map.json"
    f.write_text(json.dumps({"n8": None, "n4": "head_end"}))
    m2 = map_skeleton(sk, overrides=f)
    assert m2.as_dict()["n8"] is None and m2.as_dict()["n4"] == "head_end"
    t = tmp_path / "map.toml"
    t.write_text('[mapping]\nn8 = "none"\n')
    assert load_mapping_file(t) == {"n8": None}
    with pytest.raises(MappingError, match="unknown slot"):
        map_skeleton(sk, overrides={"n1": "wing"})
    with pytest.raises(MappingError, match="joint the skeleton does not have"):
        map_skeleton(sk, overrides={"nope": "hips"})
    bad = tmp_path / "bad.json"
    bad.write_text("{\n  'n1': 3\n}")
    with pytest.raises(MappingError) as e:
        load_mapping_file(bad)
    assert "bad.json:2" in str(e.value)


def test_slot_set_is_versioned_data():
    slots = default_slots()
    assert slots.version == "1" and slots.num_slots == 62
    assert np.all(slots.parents[1:] < np.arange(1, slots.num_slots))
    doc = json.loads(slots.to_json())
    assert [s["name"] for s in doc["slots"]] == list(slots.names)
