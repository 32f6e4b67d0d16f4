"""Reading joint names: namespaces and prefixes off, words and side markers found, an alias looked up.

A name is cut into words (separators, camelCase, digit runs): ``mixamorig7:LeftUpLeg`` -> Left Up Leg,
``Bip01 L Thigh`` -> L Thigh, ``upperarm_twist_01_l`` -> upperarm twist 01 l, ``lShldrBend`` -> l Shldr
Bend. A word that is a side (``Left``, ``R``, ``l``) sets the side wherever it stands; a lower-case
``lhip`` / ``lfemur`` / ``lefttoebase`` reads as a side and a known word only when the whole word is not
itself known (so ``leg``, ``lowerback`` and ``ribs`` keep their first letter). Control words (``IK``,
``pole``, ``target``, ``CTRL``, ``MCH``, ``RIGMESH``, ``twist``) mark joints that are never a slot;
duplicate-chain words (``FK``, ``ORG``) mark joints that lose to a plain or deform joint of the same name.
The remaining words, joined, are looked up in the alias table (``_ALIASES``), which turns them into a
category: a slot name without its side (``upper_leg``), or a word the structure rules resolve (``shoulder``,
``hips`` with a side, ``leg``, ``spine``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

# Prefixes that carry no meaning (Mixamo, Blender armatures, Rigify DEF-, 3ds Max Biped, Fox's b_, HIK's
# Character1_, CC3's CC_Base_), stripped repeatedly from the front.
_PREFIXES = re.compile(
    r"^(?:(?:mixamorig\d*|armature|rig|skeleton|def|bn|bip0?0?\d|b|jnt|joint|cc_base|character\d*)"
    r"[_\-. :]+)+", re.IGNORECASE)
_VROID = re.compile(r"^J_(Bip|Sec|Adj)_([CLR])_", re.IGNORECASE)
_NODE_INDEX = re.compile(r"_\d+$")  # Fox: b_Spine01_02, the last number is the node's index
_WORDS = re.compile(r"[A-Z]+(?=[A-Z][a-z])|[A-Z]?[a-z]+|[A-Z]+|\d+")

_SIDE_WORDS = {"l": "l", "left": "l", "r": "r", "right": "r"}
_CONTROL_WORDS = {"ik", "pole", "target", "tgt", "ctrl", "ctl", "control", "mch", "rigmesh", "socket", "twist",
                  "wgt", "helper", "weapon", "roll", "attach", "locator", "dummy", "sec", "adj"}
_DUPLICATE_WORDS = {"fk", "org", "drv"}
_NOISE_WORDS = {"bend", "c"}  # DAZ's main segment "lShldrBend"; VRoid's centre "C"

# Ranks of a joint as a candidate: lower wins when two joints compete for one slot.
RANK_DEFORM, RANK_PLAIN, RANK_DUPLICATE = 0, 1, 2


@dataclass(frozen=True)
class JointName:
    """What one joint's name says.

    Attributes:
        raw: the name without its namespace.
        base: the remaining words, lower case, joined ("upperarm", "handindex").
        side: "l", "r" or None.
        number: the trailing number, or None.
        category: alias category ("upper_leg", "shoulder", "ignore", ...) or None for an unknown word.
        rank: RANK_PLAIN, or RANK_DUPLICATE for FK/ORG duplicate chains (deform joints are ranked later).
        note: what decided the category, for the mapping report ("alias 'thigh'", "control word 'ik'").
    """

    raw: str
    base: str
    side: str | None
    number: int | None
    category: str | None
    rank: int
    note: str


def _split_namespace(name: str) -> str:
    return re.split(r"[:|]", name)[-1]


def _strip_generic_prefix(s: str) -> str:
    """``Character1_`` / ``Rig02_``-style prefixes: a word and a number before a separator, when the word is
    not itself a body word (``Spine1_L`` keeps its ``Spine1``)."""
    m = re.match(r"^([A-Za-z]+)(\d+)[_\-. :]+(.+)$", s)
    if m and m.group(1).lower() not in _ALIASES and not any(f in m.group(1).lower() for f in _FINGERS):
        return m.group(3)
    return s


def parse_name(name: str) -> JointName:
    """Read one joint name (see the module docstring)."""
    raw = _split_namespace(name).strip()
    s = raw
    if re.search(r"\d+_\d+$", s):  # Fox-style node-index suffixes only after another number (b_LeftLeg01_015)
        s = _NODE_INDEX.sub("", s)
    side = None
    control = None
    vroid = _VROID.match(s)
    if vroid:
        if vroid.group(1).lower() != "bip":
            control = f"VRoid {vroid.group(1)} bone"
        side = {"c": None, "l": "l", "r": "r"}[vroid.group(2).lower()]
        s = s[vroid.end():]
    biped = bool(re.match(r"^bip0?0?\d", s, re.IGNORECASE))
    s = _PREFIXES.sub("", s) or s
    s = _strip_generic_prefix(s)
    words = _WORDS.findall(s)
    kept: list[str] = []
    digits: list[str] = []
    rank = RANK_PLAIN
    for w in words:
        lw = w.lower()
        if w.isdigit():
            digits.append(w)
        elif lw in _SIDE_WORDS and side is None:
            side = _SIDE_WORDS[lw]
        elif lw in _CONTROL_WORDS:
            control = control or f"control word {w!r}"
        elif lw in _DUPLICATE_WORDS:
            rank = RANK_DUPLICATE
        elif lw in _NOISE_WORDS:
            continue
        else:
            kept.append(lw)
    if side is None and kept and kept[0] not in _ALIASES:
        # Lower-case glued sides: lhip, lfemur, rbuttock, lefttoebase (never leg, lowerback, ribs).
        for pre in ("left", "right", "l", "r"):
            rest = kept[0][len(pre):]
            if kept[0].startswith(pre) and rest and ("".join([rest] + kept[1:]) in _ALIASES or rest in _ALIASES):
                side = _SIDE_WORDS[pre]
                kept[0] = rest
                break
    base = "".join(kept)
    if base not in _ALIASES and len(kept) >= 2 and kept[-1] in _ALIASES and _category(base) is None:
        # Compound "parent_child" names of course rigs: torso_head, lTorso_Clavicle, pelvis_lowerback.
        base = kept[-1]
    number = int(digits[-1]) if digits else None
    if biped and base == "finger" and digits:
        # 3ds Max Biped: Finger0 is the thumb's first segment, Finger01 its second, Finger12 the index's third.
        base, number = _FINGERS[min(int(digits[-1][0]), 4)], len(digits[-1])
    elif base == "finger" and len(digits) == 2 and 1 <= int(digits[0]) <= 5:
        # MakeHuman / DAZ-CMU: finger1-2 is the thumb's second segment, finger5-3 the pinky's third.
        base, number = _FINGERS[int(digits[0]) - 1], int(digits[1])
    if control:
        return JointName(raw, base, side, number, "ignore", rank, f"ignored: {control}")
    category = _category(base)
    note = f"alias {base!r}" if base in _ALIASES else f"word {base!r}"
    return JointName(raw, base, side, number, category, rank, note)


def normalize_name(name: str) -> tuple[str, str, str | None, int | None]:
    """Read a joint name as (original, base words, side, number).

    ``base`` is lower case with separators removed, side is "l", "r" or None, number the trailing index.
    ``mixamorig:LeftHandIndex2`` -> ("...", "handindex", "l", 2); ``Bip01_L_UpperArm`` -> ("upperarm", "l").
    """
    p = parse_name(name)
    return p.raw, p.base, p.side, p.number


# Alias table: base word -> category. Limb categories get the side appended later. Categories that are not
# slot names ("spine", "shoulder", "hips" with a side, "leg", ...) are resolved by structure.
_ALIASES: dict[str, str] = {}


def _alias(category: str, *bases: str) -> None:
    for b in bases:
        _ALIASES[b] = category


_alias("hips", "hips", "pelvis", "hip", "hipcenter", "cog", "spinebase")
_alias("spine", "spine", "chest", "upperchest", "abdomen", "torso", "lowerback", "lowerspine", "upperspine",
       "back", "waist", "bodylow", "bodyup", "spinelower", "spineupper", "spinemid", "body", "belly", "ribs",
       "chestupper", "chestlower", "abdomenupper", "abdomenlower", "upperback", "thorax", "spineshoulder",
       "spinechest", "middleback", "midback")
_alias("neck", "neck", "neckbase", "neckupper", "necklower", "lowerneck", "upperneck")
_alias("head", "head", "face", "skull")
_alias("head_end", "headtopend", "headtop", "headend", "headnub", "headtip", "headtopnub", "topofhead")
_alias("jaw", "jaw", "chin", "mandible")
_alias("eye", "eye", "eyeball")
_alias("shoulder", "shoulder")
_alias("clavicle", "clavicle", "collar", "collarbone", "clav")
_alias("upper_arm", "arm", "upperarm", "uparm", "humerus", "armupper", "shldr")
_alias("lower_arm", "forearm", "lowerarm", "elbow", "armlower", "lowarm", "radius")
_alias("hand", "hand", "wrist", "palm", "fist", "paw")
_alias("thumb", "thumb", "handthumb", "thumbfinger")
_alias("index", "index", "handindex", "indexfinger", "pointer")
_alias("middle", "middle", "handmiddle", "middlefinger", "fingers", "finger", "fingerfront", "mid")
_alias("ring", "ring", "handring", "ringfinger")
_alias("pinky", "pinky", "handpinky", "little", "littlefinger", "pinkyfinger")
_alias("upper_leg", "upleg", "upperleg", "thigh", "legupper", "femur")
_alias("leg", "leg")
_alias("lower_leg", "lowerleg", "calf", "shin", "knee", "leglower", "lowleg", "tibia")
_alias("foot", "foot", "ankle")
_alias("toe", "toe", "toebase", "toes", "ball", "football", "toejoint")
_alias("toe_end", "toeend", "toenub", "toetip", "toesend", "toebaseend")
_alias("tail", "tail")
# Joints that are never a slot: sockets, IK helpers, props, and facial or pelvis links.
_alias("ignore", "hipjoint", "fingerbase", "socket", "sockethat", "sockethand", "weapon", "polet", "poletarget",
       "ikpole", "iktarget", "iklegpole", "iklegtarget", "target", "pole", "prop", "root", "bone", "armature",
       "eyebrow", "ear", "nose", "mouth", "tongue", "lip", "cheek", "trunk", "handle", "grip", "ik", "end",
       "nub", "site", "twist", "armtwist", "legtwist", "handend", "thumbend", "buttock", "carpal",
       "metacarpal", "metatarsals", "metatarsal")

_FINGERS = ("thumb", "index", "middle", "ring", "pinky")


def _category(base: str) -> str | None:
    if base in _ALIASES:
        return _ALIASES[base]
    # Names like "LeftHandIndex4" end with a tip index; "head_end", "Toe_End" and "...Nub" tips.
    for suffix in ("end", "nub", "tip"):
        if base.endswith(suffix) and base[: -len(suffix)] in _ALIASES:
            cat = _ALIASES[base[: -len(suffix)]]
            return {"head": "head_end", "toe": "toe_end"}.get(cat, "ignore")
    for f in _FINGERS:
        if base.endswith(f) or base.startswith(f):
            return f
    for key in ("socket", "pole", "target", "weapon", "twist", "rigmesh"):
        if key in base:
            return "ignore"
    return None
