"""Synthetic humanoid skeletons in every naming convention the mapper reads, for tests and the benchmark.

Each convention names the roles of one template body (T-pose, Y up, facing +Z, left at +X, 1.8 units tall).
A role missing from a convention's table is left out of its rig, and a joint's parent is the nearest
present role up the template tree (so CMU's ``lhipjoint`` sits between the hips and the thigh only where a
convention names it). ``extra`` adds joints that are not template roles: twist bones, IK helpers, decoys.
"""

from __future__ import annotations

import numpy as np

from moma_rt import Skeleton

KEY = ("hips", "upper_leg_l", "lower_leg_l", "foot_l", "upper_leg_r", "lower_leg_r", "foot_r",
       "upper_arm_l", "lower_arm_l", "hand_l", "upper_arm_r", "lower_arm_r", "hand_r", "head")

# role -> (position of the left or central joint, parent roles in order of preference)
_FINGER_X = {"thumb": (0.72, -0.02, 0.05), "index": (0.79, 0.0, 0.03), "middle": (0.80, 0.0, 0.0),
             "ring": (0.79, 0.0, -0.02), "pinky": (0.77, -0.005, -0.04)}
_TEMPLATE: dict[str, tuple[tuple[float, float, float], tuple[str, ...]]] = {
    "root": ((0.0, 0.0, 0.0), ()),
    "hips": ((0.0, 1.0, 0.0), ("root",)),
    "spine": ((0.0, 1.1, 0.0), ("hips",)),
    "spine1": ((0.0, 1.2, 0.0), ("spine", "hips")),
    "spine2": ((0.0, 1.3, 0.0), ("spine1", "spine", "hips")),
    "spine3": ((0.0, 1.38, 0.0), ("spine2", "spine1", "spine", "hips")),
    "neck": ((0.0, 1.5, 0.0), ("spine3", "spine2", "spine1", "spine", "hips")),
    "neck2": ((0.0, 1.55, 0.0), ("neck",)),
    "head": ((0.0, 1.6, 0.0), ("neck2", "neck", "spine3", "spine2", "spine1", "spine")),
    "head_end": ((0.0, 1.8, 0.0), ("head",)),
    "hipjoint": ((0.05, 0.98, 0.0), ("hips",)),
    "clavicle": ((0.03, 1.45, 0.0), ("spine3", "spine2", "spine1", "spine", "hips")),
    "upper_arm": ((0.18, 1.45, 0.0), ("clavicle", "spine3", "spine2", "spine1", "spine", "hips")),
    "lower_arm": ((0.45, 1.45, 0.0), ("upper_arm",)),
    "hand": ((0.70, 1.45, 0.0), ("lower_arm",)),
    "hand_tip": ((0.80, 1.45, 0.0), ("hand",)),
    "upper_leg": ((0.10, 0.95, 0.0), ("hipjoint", "hips")),
    "lower_leg": ((0.10, 0.52, 0.0), ("upper_leg",)),
    "foot": ((0.10, 0.08, 0.0), ("lower_leg",)),
    "toe": ((0.10, 0.02, 0.12), ("foot",)),
    "toe_end": ((0.10, 0.02, 0.20), ("toe",)),
}
for _f, (_x, _y, _z) in _FINGER_X.items():
    _TEMPLATE[f"{_f}1"] = ((_x, 1.45 + _y, _z), ("hand",))
    _TEMPLATE[f"{_f}2"] = ((_x + 0.03, 1.45 + _y, _z), (f"{_f}1",))
    _TEMPLATE[f"{_f}3"] = ((_x + 0.055, 1.45 + _y, _z), (f"{_f}2",))
_SIDED = {r for r in _TEMPLATE if r not in ("root", "hips", "spine", "spine1", "spine2", "spine3", "neck", "neck2",
                                            "head", "head_end")}


def build(names: dict[str, str], extra: list[tuple[str, str, tuple[float, float, float]]] = (),
          parents: dict[str, str] | None = None) -> tuple[Skeleton, dict[str, str]]:
    """A T-pose skeleton and its expected key-joint names.

    Args:
        names: role -> joint name; a sided role is named with ``{s}`` / ``{S}`` / ``{side}`` / ``{Side}``
            placeholders ("l"/"r", "L"/"R", "left"/"right", "Left"/"Right").
        extra: (name, parent joint name, offset from the parent) of joints outside the template.
        parents: role -> parent role, overriding the template (3ds Max Biped hangs the clavicles off the neck).
    Returns:
        the skeleton, and slot -> joint name for the key slots the convention names.
    """
    parents = parents or {}
    joints: list[tuple[str, int, np.ndarray]] = []
    index: dict[str, int] = {}  # role key ("hand_l") -> joint index

    def side_name(pattern: str, s: str) -> str:
        return pattern.format(s=s, S=s.upper(), side={"l": "left", "r": "right"}[s],
                              Side={"l": "Left", "r": "Right"}[s])

    order = list(_TEMPLATE)
    for role in order:
        if role not in names:
            continue
        for s in (("l", "r") if role in _SIDED else ("",)):
            key = f"{role}_{s}" if s else role
            pos = np.array(_TEMPLATE[role][0])
            if s == "r":
                pos[0] = -pos[0]
            prefs = (parents[role],) if role in parents else _TEMPLATE[role][1]
            par = -1
            for p in prefs:
                pk = f"{p}_{s}" if (p in _SIDED and s) else p
                if pk in index:
                    par = index[pk]
                    break
            name = side_name(names[role], s) if s else names[role]
            index[key] = len(joints)
            joints.append((name, par, pos))
    by_name = {n: i for i, (n, _, _) in enumerate(joints)}
    for name, parent, off in extra:
        par = by_name[parent]
        joints.append((name, par, joints[par][2] + np.array(off)))
        by_name[name] = len(joints) - 1
    names_out = tuple(n for n, _, _ in joints)
    par_arr = np.array([p for _, p, _ in joints])
    pos = np.array([p for _, _, p in joints])
    off = pos.copy()
    off[1:] -= pos[par_arr[1:]]
    expected = {k: joints[index[k]][0] for k in KEY if k in index}
    return Skeleton(names_out, par_arr, off), expected


def _mixamo(prefix: str) -> dict[str, str]:
    return {"hips": f"{prefix}Hips", "spine": f"{prefix}Spine", "spine1": f"{prefix}Spine1",
            "spine2": f"{prefix}Spine2", "neck": f"{prefix}Neck", "head": f"{prefix}Head",
            "head_end": f"{prefix}HeadTop_End", "clavicle": prefix + "{Side}Shoulder", "upper_arm": prefix + "{Side}Arm",
            "lower_arm": prefix + "{Side}ForeArm", "hand": prefix + "{Side}Hand",
            "index1": prefix + "{Side}HandIndex1", "index2": prefix + "{Side}HandIndex2",
            "thumb1": prefix + "{Side}HandThumb1", "upper_leg": prefix + "{Side}UpLeg",
            "lower_leg": prefix + "{Side}Leg", "foot": prefix + "{Side}Foot", "toe": prefix + "{Side}ToeBase",
            "toe_end": prefix + "{Side}Toe_End"}


def conventions() -> dict[str, tuple[Skeleton, dict[str, str]]]:
    """Every convention's synthetic rig: name -> (skeleton, expected slot -> joint name)."""
    out = {}
    for prefix in ("mixamorig:", "mixamorig7:", "Model:", "Mutant:", "mixamorig_", ""):
        out[f"Mixamo {prefix or 'bare'}"] = build(_mixamo(prefix))
    hik = {k: v.replace("{Side}", "{Side}") for k, v in _mixamo("Character1_").items() if k != "head_end"}
    hik["root"] = "Character1_Reference"
    decoys = [(f"Character1_{s}{p}_RIGMESH", "Character1_Hips", (0.1 if s == "Left" else -0.1, -0.4, 0.0))
              for s in ("Left", "Right") for p in ("UpLeg", "Leg", "Foot")]
    decoys += [("Character1_Ctrl_LeftLeg", "Character1_Reference", (0.1, 0.5, 0.0)),
               ("Character1_Ctrl_LeftFoot", "Character1_Ctrl_LeftLeg", (0.0, -0.45, 0.0))]
    out["HIK Character1_"] = build(hik, decoys)
    out["HIK namespace"] = build({k: "Take001:" + v for k, v in _mixamo("").items()})
    daz = {"hips": "hip", "spine": "abdomen", "spine1": "abdomen2", "spine2": "chest", "spine3": "chestUpper",
           "neck": "neck", "neck2": "neckUpper", "head": "head", "clavicle": "{s}Collar",
           "upper_arm": "{s}ShldrBend", "lower_arm": "{s}ForearmBend", "hand": "{s}Hand",
           "upper_leg": "{s}ThighBend", "lower_leg": "{s}Shin", "foot": "{s}Foot", "toe": "{s}Toe"}
    for f, w in (("thumb", "Thumb"), ("index", "Index"), ("middle", "Mid"), ("ring", "Ring"), ("pinky", "Pinky")):
        for k in (1, 2, 3):
            daz[f"{f}{k}"] = "{s}" + f"{w}{k}"
    out["DAZ Genesis"] = build(daz, [(f"{s}ShldrTwist", f"{s}ShldrBend", (0.1 if s == "l" else -0.1, 0, 0))
                                     for s in "lr"]
                               + [(f"{s}Buttock", "hip", (0.08 if s == "l" else -0.08, -0.05, -0.05)) for s in "lr"]
                               + [(f"{s}Carpal{k}", f"{s}Hand", (0.04 if s == "l" else -0.04, 0, 0.01 * k))
                                  for s in "lr" for k in (1, 2, 3, 4)])
    daz_old = dict(daz, upper_arm="{s}Shldr", lower_arm="{s}ForeArm", upper_leg="{s}Thigh")
    out["DAZ/Poser"] = build(daz_old)
    for bip in ("Bip01", "Bip001"):
        biped = {"root": bip, "hips": f"{bip} Pelvis", "spine": f"{bip} Spine", "spine1": f"{bip} Spine1",
                 "neck": f"{bip} Neck", "head": f"{bip} Head", "clavicle": bip + " {S} Clavicle",
                 "upper_arm": bip + " {S} UpperArm", "lower_arm": bip + " {S} Forearm", "hand": bip + " {S} Hand",
                 "upper_leg": bip + " {S} Thigh", "lower_leg": bip + " {S} Calf", "foot": bip + " {S} Foot",
                 "toe": bip + " {S} Toe0"}
        for n, f in enumerate(("thumb", "index", "middle", "ring", "pinky")):
            biped[f"{f}1"], biped[f"{f}2"] = bip + " {S} " + f"Finger{n}", bip + " {S} " + f"Finger{n}1"
        out[f"3ds Max Biped {bip}"] = build(biped, parents={"clavicle": "neck", "upper_leg": "spine"})
    asf = {"hips": "root", "hipjoint": "{s}hipjoint", "upper_leg": "{s}femur",
           "lower_leg": "{s}tibia", "foot": "{s}foot", "toe": "{s}toes", "spine": "lowerback",
           "spine1": "upperback", "spine2": "thorax", "neck": "lowerneck", "neck2": "upperneck", "head": "head",
           "clavicle": "{s}clavicle", "upper_arm": "{s}humerus", "lower_arm": "{s}radius", "hand": "{s}wrist",
           "hand_tip": "{s}hand", "thumb1": "{s}thumb"}
    out["CMU ASF"] = build(asf)  # ASF's root is the pelvis
    for variant, cap in (("lower", str.lower), ("camel", lambda w: w[0].upper() + w[1:])):
        course = {"hips": "pelvis", "spine": "lowerback", "spine2": "chest", "neck": "neck", "head": "head",
                  "upper_leg": "{s}" + cap("hip"), "lower_leg": "{s}" + cap("knee"), "foot": "{s}" + cap("ankle"),
                  "toe": "{s}" + cap("toe"), "upper_arm": "{s}" + cap("shoulder"), "lower_arm": "{s}" + cap("elbow"),
                  "hand": "{s}" + cap("wrist")}
        out[f"course rig ({variant})"] = build(course)
    ue = {"root": "root", "hips": "pelvis", "spine": "spine_01", "spine1": "spine_02", "spine2": "spine_03",
          "neck": "neck_01", "head": "head", "clavicle": "clavicle_{s}", "upper_arm": "upperarm_{s}",
          "lower_arm": "lowerarm_{s}", "hand": "hand_{s}", "upper_leg": "thigh_{s}", "lower_leg": "calf_{s}",
          "foot": "foot_{s}", "toe": "ball_{s}"}
    for f in ("thumb", "index", "middle", "ring", "pinky"):
        for k in (1, 2, 3):
            ue[f"{f}{k}"] = f"{f}_0{k}_" + "{s}"
    ue_extra = [("ik_foot_root", "root", (0, 0, 0)), ("ik_foot_l", "ik_foot_root", (0.1, 0.08, 0)),
                ("ik_foot_r", "ik_foot_root", (-0.1, 0.08, 0)), ("ik_hand_root", "root", (0, 0, 0)),
                ("ik_hand_gun", "ik_hand_root", (0.7, 1.45, 0)), ("ik_hand_l", "ik_hand_gun", (0, 0, 0)),
                ("ik_hand_r", "ik_hand_gun", (-1.4, 0, 0))]
    ue_extra += [(f"{b}_twist_01_{s}", f"{b}_{s}", (0.1 if s == "l" else -0.1, 0, 0)) for b in ("upperarm", "lowerarm")
                 for s in "lr"]
    ue_extra += [(f"{b}_twist_01_{s}", f"{b}_{s}", (0, -0.2, 0)) for b in ("thigh", "calf") for s in "lr"]
    out["UE mannequin"] = build(ue, ue_extra)
    vroid = {"root": "Root", "hips": "J_Bip_C_Hips", "spine": "J_Bip_C_Spine", "spine1": "J_Bip_C_Chest",
             "spine2": "J_Bip_C_UpperChest", "neck": "J_Bip_C_Neck", "head": "J_Bip_C_Head",
             "clavicle": "J_Bip_{S}_Shoulder", "upper_arm": "J_Bip_{S}_UpperArm", "lower_arm": "J_Bip_{S}_LowerArm",
             "hand": "J_Bip_{S}_Hand", "upper_leg": "J_Bip_{S}_UpperLeg", "lower_leg": "J_Bip_{S}_LowerLeg",
             "foot": "J_Bip_{S}_Foot", "toe": "J_Bip_{S}_ToeBase", "index1": "J_Bip_{S}_Index1",
             "thumb1": "J_Bip_{S}_Thumb1", "pinky1": "J_Bip_{S}_Little1"}
    out["VRoid"] = build(vroid, [("J_Sec_Hair1_01", "J_Bip_C_Head", (0, 0.1, -0.05)),
                                 ("J_Adj_L_FaceEye", "J_Bip_C_Head", (0.03, 0.05, 0.08))])
    out["Rigify DEF-"] = rigify()
    for label, pat in ((".L/.R", "{}.{S}"), ("_l/_r", "{}_{s}"), ("_L/_R", "{}_{S}"), ("Left/Right", "{Side}{}"),
                       ("L_ prefix", "{S}_{}"), ("left_ prefix", "{side}_{}")):
        words = {"clavicle": "Clavicle", "upper_arm": "UpperArm", "lower_arm": "LowerArm", "hand": "Hand",
                 "upper_leg": "Thigh", "lower_leg": "Shin", "foot": "Foot", "toe": "Toe"}
        blender = {"root": "Armature", "hips": "Hips", "spine": "Spine", "spine1": "Chest", "neck": "Neck",
                   "head": "Head"}
        blender.update({r: pat.replace("{}", w) for r, w in words.items()})
        out[f"Blender {label}"] = build(blender)
    smpl = {"hips": "pelvis", "spine": "spine1", "spine1": "spine2", "spine2": "spine3", "neck": "neck",
            "head": "head", "clavicle": "{side}_collar", "upper_arm": "{side}_shoulder", "lower_arm": "{side}_elbow",
            "hand": "{side}_wrist", "hand_tip": "{side}_hand", "upper_leg": "{side}_hip",
            "lower_leg": "{side}_knee", "foot": "{side}_ankle", "toe": "{side}_foot"}
    out["SMPL"] = build(smpl)
    kinect = {"hips": "SpineBase", "spine": "SpineMid", "spine2": "SpineShoulder", "neck": "Neck", "head": "Head",
              "upper_arm": "Shoulder{Side}", "lower_arm": "Elbow{Side}", "hand": "Wrist{Side}",
              "hand_tip": "Hand{Side}", "upper_leg": "Hip{Side}", "lower_leg": "Knee{Side}",
              "foot": "Ankle{Side}", "toe": "Foot{Side}"}
    out["Kinect"] = build(kinect, [(f"HandTip{s}", f"Hand{s}", (0.05 if s == "Left" else -0.05, 0, 0))
                                   for s in ("Left", "Right")]
                          + [(f"Thumb{s}", f"Wrist{s}", (0.03 if s == "Left" else -0.03, 0, 0.04))
                             for s in ("Left", "Right")])
    openni = {"hips": "torso", "neck": "neck", "head": "head", "upper_arm": "{side}_shoulder",
              "lower_arm": "{side}_elbow", "hand": "{side}_hand", "upper_leg": "{side}_hip",
              "lower_leg": "{side}_knee", "foot": "{side}_foot"}
    out["OpenNI"] = build(openni)
    return out


def rigify() -> tuple[Skeleton, dict[str, str]]:
    """A Rigify export: DEF- deform chain with bendy segments, and ORG-/MCH- chains beside it."""
    names = {"root": "root", "hips": "DEF-spine", "spine": "DEF-spine.001", "spine1": "DEF-spine.002",
             "spine2": "DEF-spine.003", "neck": "DEF-spine.004", "neck2": "DEF-spine.005", "head": "DEF-spine.006",
             "clavicle": "DEF-shoulder.{S}", "upper_arm": "DEF-upper_arm.{S}", "lower_arm": "DEF-forearm.{S}",
             "hand": "DEF-hand.{S}", "upper_leg": "DEF-thigh.{S}", "lower_leg": "DEF-shin.{S}",
             "foot": "DEF-foot.{S}", "toe": "DEF-toe.{S}"}
    extra = []
    for s, x in (("L", 1), ("R", -1)):
        extra += [(f"DEF-thigh.{s}.001", f"DEF-thigh.{s}", (0, -0.2, 0)),
                  (f"DEF-upper_arm.{s}.001", f"DEF-upper_arm.{s}", (0.13 * x, 0, 0)),
                  (f"ORG-thigh.{s}", "root", (0.1 * x, 0.95, 0)), (f"ORG-shin.{s}", f"ORG-thigh.{s}", (0, -0.43, 0)),
                  (f"ORG-foot.{s}", f"ORG-shin.{s}", (0, -0.44, 0)),
                  (f"MCH-thigh_ik.{s}", "root", (0.1 * x, 0.95, 0)),
                  (f"MCH-shin_ik.{s}", f"MCH-thigh_ik.{s}", (0, -0.43, 0)),
                  (f"ORG-upper_arm.{s}", "root", (0.18 * x, 1.45, 0)),
                  (f"ORG-forearm.{s}", f"ORG-upper_arm.{s}", (0.27 * x, 0, 0)),
                  (f"ORG-hand.{s}", f"ORG-forearm.{s}", (0.25 * x, 0, 0))]
    return build(names, extra)


def duplicate_chains() -> tuple[Skeleton, dict[str, str], list[str]]:
    """A Blender rig with IK and FK copies of every limb beside its deform bones, all with plain names
    under their own parent (the copies differ only by their armature namespace). Returns the skeleton,
    the expected key joints and the deform joints' names."""
    base = {"root": "Armature", "hips": "Hips", "spine": "Spine", "spine1": "Chest", "neck": "Neck",
            "head": "Head", "clavicle": "Shoulder.{S}", "upper_arm": "UpperArm.{S}", "lower_arm": "LowerArm.{S}",
            "hand": "Hand.{S}", "upper_leg": "UpperLeg.{S}", "lower_leg": "LowerLeg.{S}", "foot": "Foot.{S}"}
    sk0, expected = build(base)
    extra = []
    for chain in ("IK", "FK"):
        for s, x in (("L", 1), ("R", -1)):
            extra += [(f"{chain}|UpperLeg.{s}", "Armature", (0.1 * x, 0.95, 0)),
                      (f"{chain}|LowerLeg.{s}", f"{chain}|UpperLeg.{s}", (0, -0.43, 0)),
                      (f"{chain}|Foot.{s}", f"{chain}|LowerLeg.{s}", (0, -0.44, 0)),
                      (f"{chain}|UpperArm.{s}", "Chest", (0.18 * x, 0.25, 0)),
                      (f"{chain}|LowerArm.{s}", f"{chain}|UpperArm.{s}", (0.27 * x, 0, 0)),
                      (f"{chain}|Hand.{s}", f"{chain}|LowerArm.{s}", (0.25 * x, 0, 0))]
    sk, _ = build(base, extra)
    return sk, expected, list(sk0.names)
