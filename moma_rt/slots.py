"""The super-skeleton: its slots, and the mapping of any rig's joints onto them.

A slot is a named place in one skeleton that holds every joint moma-rt knows (body, head end, jaw and eyes,
five three-joint fingers per hand, toes, a four-joint tail; quadruped legs use the arm and leg slots). The
slot list is data (``moma_rt/data/slots_v1.json``), versioned, and travels in every model's metadata.

Mapping a rig's joints onto slots runs in this order, each step filling only what the earlier left open:

1. a user override (``{"joint name": "slot" | null}``, from a JSON or TOML file);
2. names: prefixes stripped (``mixamorig:``, ``Bip01_``, ``DEF_``, ...), side markers read (``Left``,
   ``_L``, ``.L``, ``l_``), and the rest looked up in an alias table covering Mixamo, CMU, Bandai,
   Blender/Rigify, Quaternius, Khronos (Fox), DeepMimic, 3ds Max Biped and more;
3. structure: the spine, neck and head slots are assigned along the rig's chain from the hips to the
   joint the arms hang from, since spine counts differ between rigs; ambiguous limb names ("Leg",
   "Shoulder", numbered legs) are resolved by their place in the limb chain;
4. topology for whatever has no usable name (CesiumMan's joints have none): hips is the joint where the
   legs and spine split, legs go down, the chest is where the arms branch, left is +X.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from .errors import MappingError
from .paths import PACKAGE_DIR
from .skeleton import Skeleton

SLOTS_FILE = PACKAGE_DIR / "data" / "slots_v1.json"


@dataclass(frozen=True, eq=False)
class SlotSet:
    """The super-skeleton's slots, parents before children.

    Attributes:
        version: version string of the slot list; models record it.
        names: slot names. (S,)
        parents: parent slot index, -1 for hips. (S,) int
        positions: canonical T-pose joint positions of a character 1 unit tall (Y up, facing +Z, left +X). (S, 3)
        groups: body part of each slot ("torso", "head", "arm_l", "hand_l", "leg_l", "tail", ...). (S,)
        kinds: "body", "finger", "face", "end" or "tail". (S,)
        aims: per slot, the slots whose joints give its bone direction, first mapped one wins.
        twists: per slot, references fixing the roll about the bone: ("pair", a, b) or ("hinge", a, b, c, axis).
    """

    version: str
    names: tuple[str, ...]
    parents: np.ndarray
    positions: np.ndarray
    groups: tuple[str, ...]
    kinds: tuple[str, ...]
    aims: tuple[tuple[int, ...], ...]
    twists: tuple[tuple[tuple, ...], ...]
    document: dict = field(repr=False, default_factory=dict)

    @property
    def num_slots(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no slot named {name!r}") from None

    @property
    def offsets(self) -> np.ndarray:
        """Canonical offset of each slot from its parent slot (hips: its position). (S, 3)"""
        off = self.positions.copy()
        has = self.parents >= 0
        off[has] -= self.positions[self.parents[has]]
        return off

    def to_json(self) -> str:
        """The slot list as the JSON a model's metadata carries."""
        return json.dumps(self.document, separators=(",", ":"))

    @classmethod
    def from_document(cls, doc: dict, source: str = "slot list") -> "SlotSet":
        try:
            rows = doc["slots"]
            names = tuple(str(r["name"]) for r in rows)
            index = {n: i for i, n in enumerate(names)}
            parents = np.array([-1 if r["parent"] is None else index[r["parent"]] for r in rows], dtype=np.int64)
            positions = np.array([r["position"] for r in rows], dtype=np.float64).reshape(len(rows), 3)
            aims = tuple(tuple(index[a] for a in r.get("aim", [])) for r in rows)
            twists = []
            for r in rows:
                opts = []
                for t in r.get("twist", []):
                    if t[0] == "pair":
                        opts.append(("pair", index[t[1]], index[t[2]]))
                    elif t[0] == "hinge":
                        opts.append(("hinge", index[t[1]], index[t[2]], index[t[3]], tuple(float(x) for x in t[4])))
                    else:
                        raise ValueError(f"unknown twist reference {t[0]!r}")
                twists.append(tuple(opts))
            slots = cls(str(doc["version"]), names, parents, positions,
                        tuple(str(r["group"]) for r in rows), tuple(str(r["kind"]) for r in rows),
                        aims, tuple(twists), doc)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise MappingError(f"malformed {source}: {exc}") from None
        if np.any(parents[1:] >= np.arange(1, len(names))) or parents[0] != -1:
            raise MappingError(f"malformed {source}: parents must come before children")
        return slots

    @classmethod
    def from_json(cls, text: str, source: str = "slot list") -> "SlotSet":
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise MappingError(f"malformed {source}: {exc}") from None
        return cls.from_document(doc, source)


@lru_cache(maxsize=1)
def default_slots() -> SlotSet:
    """The slot set this version of moma-rt ships (``slots_v1.json``)."""
    return SlotSet.from_json(SLOTS_FILE.read_text(encoding="utf-8"), str(SLOTS_FILE))


# --------------------------------------------------------------------------------------------------------
# Names: prefixes, sides, aliases

_PREFIXES = re.compile(
    r"^(?:(?:mixamorig\d*|armature|rig|skeleton|def|org|mch|bn|bip0?0?1|b|jnt|joint|cc_base|j_bip_?[clr]?)"
    r"[_\-. :]+)+", re.IGNORECASE)
_NODE_INDEX = re.compile(r"_\d+$")  # Fox: b_Spine01_02, the last number is the node's index


def _split_namespace(name: str) -> str:
    return re.split(r"[:|]", name)[-1]


def normalize_name(name: str) -> tuple[str, str, str | None, int | None]:
    """Read a joint name as (original, base words, side, number).

    ``base`` is lower case with separators removed, side is "l", "r" or None, number the trailing index.
    ``mixamorig:LeftHandIndex2`` -> ("...", "handindex", "l", 2); ``Bip01_L_UpperArm`` -> ("upperarm", "l").
    """
    raw = _split_namespace(name).strip()
    s = raw
    # Fox-style node-index suffixes only when another number precedes them (b_LeftLeg01_015).
    if re.search(r"\d+_\d+$", s):
        s = _NODE_INDEX.sub("", s)
    s = _PREFIXES.sub("", s) or s
    side = None
    patterns = [
        (r"^(left|right)(?=[A-Z_\-. ]|$)", 1), (r"^(left|right)", 1),
        (r"[_\-. ](l|r)$", 1), (r"[_\-. ](l|r)(?=[_\-. ]|\d)", 1), (r"^(l|r)[_\-. ]", 1),
        (r"(left|right)$", 1), (r"[_\-. ](left|right)(?=[_\-. ]|$)", 1),
        (r"^([LR])(?=[A-Z])", 1),
    ]
    for pat, grp in patterns:
        flags = 0 if pat.startswith("^([LR])") else re.IGNORECASE
        m = re.search(pat, s, flags)
        if m:
            side = m.group(grp)[0].lower()
            s = s[:m.start(grp)] + s[m.end(grp):]
            break
    m = re.search(r"(\d+)\D*$", s)
    number = int(m.group(1)) if m else None
    base = re.sub(r"[^a-z]", "", re.sub(r"\d+", "", s.lower()))
    return raw, base, side, number


# Alias table: base word -> category. Limb categories get the side appended later. Categories that are not
# slot names ("spine", "shoulder", "hip", "leg", "finger", ...) are resolved by structure.
_ALIASES: dict[str, str] = {}


def _alias(category: str, *bases: str) -> None:
    for b in bases:
        _ALIASES[b] = category


_alias("hips", "hips", "pelvis", "hip", "hipcenter", "cog")
_alias("spine", "spine", "chest", "upperchest", "abdomen", "torso", "lowerback", "lowerspine", "upperspine",
       "back", "waist", "bodylow", "bodyup", "spinelower", "spineupper", "spinemid", "body", "belly", "ribs")
_alias("neck", "neck", "neckbase", "necktwist")
_alias("head", "head", "face", "skull")
_alias("head_end", "headtopend", "headtop", "headend", "headnub", "headtip", "headtopnub", "topofhead")
_alias("jaw", "jaw", "chin", "mandible")
_alias("eye", "eye", "eyeball")
_alias("shoulder", "shoulder")
_alias("clavicle", "clavicle", "collar", "collarbone", "clav")
_alias("upper_arm", "arm", "upperarm", "uparm", "humerus", "armupper")
_alias("lower_arm", "forearm", "lowerarm", "elbow", "armlower", "lowarm", "radius")
_alias("hand", "hand", "wrist", "palm", "fist", "paw")
_alias("thumb", "thumb", "handthumb", "thumbfinger")
_alias("index", "index", "handindex", "indexfinger", "pointer")
_alias("middle", "middle", "handmiddle", "middlefinger", "fingers", "finger", "fingerfront")
_alias("ring", "ring", "handring", "ringfinger")
_alias("pinky", "pinky", "handpinky", "little", "littlefinger", "pinkyfinger")
_alias("upper_leg", "upleg", "upperleg", "thigh", "legupper", "femur")
_alias("leg", "leg")
_alias("lower_leg", "lowerleg", "calf", "shin", "knee", "leglower", "lowleg", "tibia")
_alias("foot", "foot", "ankle")
_alias("toe", "toe", "toebase", "toes", "ball", "football")
_alias("toe_end", "toeend", "toenub", "toetip", "toesend", "toebaseend")
_alias("tail", "tail")
# Joints that are never a slot: sockets, IK helpers, props, and facial or pelvis links.
_alias("ignore", "hipjoint", "fingerbase", "socket", "sockethat", "sockethand", "weapon", "polet", "poletarget",
       "ikpole", "iktarget", "iklegpole", "iklegtarget", "target", "pole", "prop", "root", "bone", "armature",
       "eyebrow", "ear", "nose", "mouth", "tongue", "lip", "cheek", "trunk", "handle", "grip", "ik", "end",
       "nub", "site", "twist", "armtwist", "legtwist", "handend", "thumbend")

_FINGERS = ("thumb", "index", "middle", "ring", "pinky")


def _category(base: str, number: int | None) -> str | None:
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
    for key in ("socket", "pole", "target", "weapon", "twist", "ik"):
        if key in base:
            return "ignore"
    return None


# --------------------------------------------------------------------------------------------------------
# The mapping

@dataclass(frozen=True, eq=False)
class SlotMapping:
    """Which slot each joint of one skeleton fills.

    Attributes:
        skeleton: the mapped skeleton.
        slots: the super-skeleton.
        joint_slots: slot index of each joint, -1 where a joint fills none. (J,) int
        reasons: how each joint was mapped: "override", "name", "structure", "topology", or why it was
            left out ("no slot for this name", "ignored: helper joint", "duplicate of ...").
    """

    skeleton: Skeleton
    slots: SlotSet
    joint_slots: np.ndarray
    reasons: tuple[str, ...]

    @property
    def slot_joints(self) -> np.ndarray:
        """Joint index filling each slot, -1 where none does. (S,) int"""
        out = np.full(self.slots.num_slots, -1, dtype=np.int64)
        mapped = self.joint_slots >= 0
        out[self.joint_slots[mapped]] = np.flatnonzero(mapped)
        return out

    @property
    def present(self) -> np.ndarray:
        """Slots this skeleton fills. (S,) bool"""
        return self.slot_joints >= 0

    def joint_for(self, slot: str) -> int:
        """Joint filling ``slot``, or -1."""
        return int(self.slot_joints[self.slots.index(slot)])

    @property
    def coverage(self) -> float:
        """Fraction of the skeleton's joints that fill a slot."""
        return float(np.mean(self.joint_slots >= 0))

    def as_dict(self) -> dict[str, str | None]:
        return {n: (self.slots.names[s] if s >= 0 else None) for n, s in zip(self.skeleton.names, self.joint_slots)}

    def report(self) -> str:
        """A human-readable table: every joint, its slot and why; coverage; joints and slots left out."""
        names = self.skeleton.names
        width = max(len(n) for n in names)
        lines = [f"{'joint':<{width}}  {'slot':<12}  how"]
        for j, n in enumerate(names):
            s = self.joint_slots[j]
            lines.append(f"{n:<{width}}  {(self.slots.names[s] if s >= 0 else '-'):<12}  {self.reasons[j]}")
        left_out = [n for n, s in zip(names, self.joint_slots) if s < 0]
        body = [i for i, k in enumerate(self.slots.kinds) if k == "body"]
        missing_body = [self.slots.names[i] for i in body if not self.present[i]]
        lines.append("")
        lines.append(f"coverage: {int(np.sum(self.joint_slots >= 0))}/{len(names)} joints mapped "
                     f"({100 * self.coverage:.0f}%), {int(np.sum(self.present))}/{self.slots.num_slots} slots filled")
        lines.append(f"joints left out ({len(left_out)}): {', '.join(left_out) if left_out else 'none'}")
        lines.append(f"body slots not filled ({len(missing_body)}): "
                     f"{', '.join(missing_body) if missing_body else 'none'}")
        return "\n".join(lines)


def load_mapping_file(path: str | Path) -> dict[str, str | None]:
    """Read a user mapping override: JSON or TOML, ``{"joint name": "slot name" | null}``.

    A TOML file may hold the table at top level or under ``[mapping]``; ``"none"``/``""`` also mean no slot.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise MappingError(f"cannot read mapping file: {exc.strerror}", path=path) from None
    except UnicodeDecodeError:
        raise MappingError("mapping file is not UTF-8 text", path=path) from None
    from . import limits
    limits.check_json_depth(text, path, "the mapping file")  # both parsers recurse on nesting
    if path.suffix.lower() == ".toml":
        import tomllib
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise MappingError(f"malformed TOML: {exc}", path=path) from None
    else:
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise MappingError(f"malformed JSON: {exc.msg}", path=path, line=exc.lineno) from None
    if isinstance(doc, dict) and isinstance(doc.get("mapping"), dict):
        doc = doc["mapping"]
    if not isinstance(doc, dict) or not all(isinstance(k, str) and (v is None or isinstance(v, str))
                                            for k, v in doc.items()):
        raise MappingError('a mapping file holds {"joint name": "slot name" or null}', path=path)
    return {k: (None if v in (None, "", "none", "None") else v) for k, v in doc.items()}


def map_skeleton(skeleton: Skeleton, slots: SlotSet | None = None,
                 overrides: dict[str, str | None] | str | Path | None = None) -> SlotMapping:
    """Map every joint of ``skeleton`` onto a slot (see the module docstring for the order of rules)."""
    slots = slots or default_slots()
    source = None
    if isinstance(overrides, (str, Path)):
        source = overrides
        overrides = load_mapping_file(overrides)
    mapper = _Mapper(skeleton, slots)
    if overrides:
        mapper.apply_overrides(overrides, source)
    mapper.by_names()
    mapper.by_structure()
    mapper.by_topology()
    mapper.resolve_conflicts()
    if mapper.joint_of("hips") < 0 and skeleton.num_joints > 1 and not mapper.locked[0]:
        mapper.slot_of[0] = mapper.slots.index("hips")
        mapper.reason[0] = "fallback: the root (no hips found)"
    if mapper.joint_of("hips") < 0:
        raise MappingError(f"cannot find the hips of this skeleton ({skeleton.num_joints} joints: "
                           f"{', '.join(skeleton.names[:8])}...); give a mapping file", path=source)
    return SlotMapping(skeleton, slots, np.array(mapper.slot_of, dtype=np.int64), tuple(mapper.reason))


class _Mapper:
    """Working state of one mapping: slot per joint, and why."""

    def __init__(self, skeleton: Skeleton, slots: SlotSet):
        self.sk = skeleton
        self.slots = slots
        self.slot_of = [-1] * skeleton.num_joints
        self.reason = ["no slot for this name"] * skeleton.num_joints
        self.locked = [False] * skeleton.num_joints
        self.parsed = [normalize_name(n) for n in skeleton.names]
        self.cat = [_category(p[1], p[3]) for p in self.parsed]
        self.side = [p[2] for p in self.parsed]
        rest_pos = skeleton.rest_pose[1]
        self.rest_pos = rest_pos
        self.left = np.array([1.0, 0.0, 0.0])
        self.size = max(float(np.ptp(rest_pos, axis=0).max()), 1e-9)
        for j, c in enumerate(self.cat):
            if c == "ignore":
                self.reason[j] = "ignored: helper or non-body joint"

    # -- helpers -----------------------------------------------------------------------------------------

    def joint_of(self, slot: str) -> int:
        s = self.slots.index(slot)
        for j, v in enumerate(self.slot_of):
            if v == s:
                return j
        return -1

    def assign(self, j: int, slot: str, how: str) -> bool:
        if j < 0 or self.locked[j] or self.slot_of[j] >= 0:
            return False
        s = self.slots.index(slot)
        if s in self.slot_of:
            return False
        self.slot_of[j] = s
        self.reason[j] = how
        return True

    def ancestors(self, j: int) -> list[int]:
        out = []
        while j > 0:
            j = int(self.sk.parents[j])
            out.append(j)
        return out

    def is_ancestor(self, a: int, j: int) -> bool:
        return bool(self.sk.ancestor_matrix[a, j])

    def subtree(self, j: int) -> np.ndarray:
        return np.flatnonzero(self.sk.ancestor_matrix[j])

    def path(self, top: int, bottom: int) -> list[int]:
        """Joints strictly between ``top`` and ``bottom`` (top is an ancestor), top to bottom."""
        out = []
        j = int(self.sk.parents[bottom])
        while j != top and j > 0:
            out.append(j)
            j = int(self.sk.parents[j])
        return out[::-1]

    def lca(self, joints: list[int]) -> int:
        common = None
        for j in joints:
            chain = {j, *self.ancestors(j)}
            common = chain if common is None else common & chain
        if not common:
            return 0
        return max(common, key=lambda k: int(self.sk.depth[k]))

    def named(self, category: str, side: str | None = None) -> list[int]:
        return [j for j, c in enumerate(self.cat) if c == category and (side is None or self.side[j] == side)
                and not self.locked[j]]

    def side_of(self, j: int, hips: int) -> str | None:
        """Side from the name, else from the rest position relative to the hips along the body's left."""
        if self.side[j]:
            return self.side[j]
        d = float(np.dot(self.subtree_centre(j) - self.rest_pos[hips], self.left))
        if abs(d) < 0.02 * self.size:
            return None
        return "l" if d > 0 else "r"

    def subtree_centre(self, j: int) -> np.ndarray:
        return self.rest_pos[self.subtree(j)].mean(axis=0)

    def detect_left(self, hips: int, legs: list[int]) -> None:
        """The body's left in the rest pose, for rigs without side names: across the two legs, oriented
        by the feet pointing forward (left = up x forward); glTF's +X when the legs say nothing."""
        if len(legs) != 2:
            return
        a, b = (self.subtree_centre(k) for k in legs)
        lateral = a - b
        lateral[1] = 0.0
        if np.linalg.norm(lateral) < 1e-3 * self.size:
            return
        lateral /= np.linalg.norm(lateral)
        fwd = np.zeros(3)
        for k in legs:
            chain = self._single_chain(k)
            if len(chain) >= 2:
                fwd += self.rest_pos[chain[-1]] - self.rest_pos[chain[-2]]
        fwd[1] = 0.0
        fwd -= np.dot(fwd, lateral) * lateral
        if np.linalg.norm(fwd) < 1e-3 * self.size:
            left = lateral if np.dot(lateral, self.left) >= 0 else -lateral
        else:
            left = np.cross(np.array([0.0, 1.0, 0.0]), fwd / np.linalg.norm(fwd))
        self.left = left

    # -- rules ------------------------------------------------------------------------------------------

    def apply_overrides(self, overrides: dict[str, str | None], source) -> None:
        for joint, slot in overrides.items():
            if joint not in self.sk.names:
                raise MappingError(f"mapping names a joint the skeleton does not have: {joint!r}", path=source)
            j = self.sk.index(joint)
            if slot is None:
                self.locked[j] = True
                self.reason[j] = "override: no slot"
                continue
            if slot not in self.slots.names:
                raise MappingError(f"mapping names an unknown slot {slot!r} (for joint {joint!r})", path=source)
            s = self.slots.index(slot)
            if s in self.slot_of:
                raise MappingError(f"mapping gives slot {slot!r} to two joints", path=source)
            self.slot_of[j] = s
            self.reason[j] = "override"
            self.locked[j] = True

    def by_names(self) -> None:
        # Sided limb names first: the hips are then found relative to the legs.
        for side in ("l", "r"):
            for cat in ("upper_leg", "lower_leg", "foot"):
                cands = [j for j in self.named(cat) if self.side[j] == side]
                if cands:
                    self.assign(min(cands, key=lambda k: self.sk.depth[k]), f"{cat}_{side}", "name")
        self._hips()
        hips = self.joint_of("hips")
        # Direct, unambiguous limb and head names.
        direct = ("clavicle", "upper_arm", "lower_arm", "hand", "upper_leg", "lower_leg", "foot", "toe", "toe_end")
        for side in ("l", "r"):
            for cat in direct:
                cands = [j for j in self.named(cat) if self._side(j, hips) == side]
                if cands:
                    self.assign(min(cands, key=lambda k: self.sk.depth[k]), f"{cat}_{side}", "name")
            self._resolve_shoulder(side, hips)
            self._resolve_hip_and_leg(side, hips)
            self._fingers(side, hips)
            eyes = [j for j in self.named("eye") if self._side(j, hips) == side]
            if eyes:
                self.assign(min(eyes, key=lambda k: self.sk.depth[k]), f"eye_{side}", "name")
        for cat in ("head", "jaw"):
            cands = self.named(cat)
            if cands:
                self.assign(min(cands, key=lambda k: self.sk.depth[k]), cat, "name")
        heads = self.named("head_end")
        if heads:
            self.assign(max(heads, key=lambda k: self.sk.depth[k]), "head_end", "name")
        tails = sorted(self.named("tail"), key=lambda k: (self.sk.depth[k], self.parsed[k][3] or 0))
        for k, j in enumerate(tails[:4], start=1):
            self.assign(j, f"tail{k}", "name")

    def _side(self, j: int, hips: int) -> str | None:
        return self.side[j] if self.side[j] else (self.side_of(j, hips) if hips >= 0 else None)

    def _hips(self) -> None:
        cands = [j for j in self.named("hips") if self.side[j] is None]
        legs = [j for j in range(self.sk.num_joints)
                if self.cat[j] in ("upper_leg", "leg", "lower_leg", "foot") and not self.locked[j]]
        if cands:
            if legs:
                above = [c for c in cands if all(self.is_ancestor(c, l) for l in legs if self.side[l])]
                if above:
                    cands = above
            # The deepest hips-named joint above the legs (Elephant: Hips > Bip01_Pelvis).
            best = max(cands, key=lambda k: self.sk.depth[k])
            thighs = [self.joint_of(f"upper_leg_{s}") for s in ("l", "r")]
            thighs = [t for t in thighs if t >= 0]
            if thighs and not all(self.is_ancestor(best, t) for t in thighs):
                # Quaternius: "Hips" leads the spine while the legs hang from its parent "Body".
                self.assign(self.lca(thighs + [best]), "hips", "structure")
            else:
                self.assign(best, "hips", "name")

    def _resolve_shoulder(self, side: str, hips: int) -> None:
        for j in self.named("shoulder"):
            if self._side(j, hips) != side or self.slot_of[j] >= 0:
                continue
            below = self.subtree(j)
            has_upper = any(self.cat[k] == "upper_arm" for k in below if k != j)
            self.assign(j, f"clavicle_{side}" if has_upper else f"upper_arm_{side}", "name")

    def _resolve_hip_and_leg(self, side: str, hips: int) -> None:
        # A sided "hip" is the thigh unless a thigh-named joint hangs below it (then a pelvis link).
        for j in self.named("hips"):
            if self.slot_of[j] >= 0 or self._side(j, hips) != side or not self.side[j]:
                continue
            below = self.subtree(j)
            if any(self.cat[k] in ("upper_leg",) for k in below if k != j):
                self.reason[j] = "ignored: pelvis link"
            else:
                self.assign(j, f"upper_leg_{side}", "name")
        # Plain "Leg" names: walk down the chain and give each the next free leg slot.
        order = ["upper_leg", "lower_leg", "foot", "toe", "toe_end"]
        legs = sorted([j for j in self.named("leg") + self.named("foot") if self._side(j, hips) == side],
                      key=lambda k: (self.sk.depth[k], self.parsed[k][3] or 0))
        for j in legs:
            if self.slot_of[j] >= 0:
                continue
            # First free slot after the nearest mapped leg ancestor.
            start = 0
            for a in self.ancestors(j):
                s = self.slot_of[a]
                if s >= 0 and self.slots.names[s].rsplit("_", 1)[0] in order and self.slots.names[s].endswith(side):
                    start = order.index(self.slots.names[s].rsplit("_", 1)[0]) + 1
                    break
            if self.cat[j] == "foot":
                start = max(start, 2)
            # Only the very next slot: a second leg chain (crab, spider) must not scatter into this one.
            if start < len(order) and self.joint_of(f"{order[start]}_{side}") < 0:
                self.assign(j, f"{order[start]}_{side}", "name")

    def _fingers(self, side: str, hips: int) -> None:
        hand = self.joint_of(f"hand_{side}")
        # Fingers hang from the hand, or beside it from the forearm (Quaternius: three palm joints).
        anchor = int(self.sk.parents[hand]) if hand > 0 else -1
        for f in _FINGERS:
            js = [j for j in self.named(f) if self._side(j, hips) == side and (anchor < 0 or self.is_ancestor(anchor, j))]
            # Order along the chain: depth first, then the name's number; keep the three nearest the hand.
            js = sorted(js, key=lambda k: (self.sk.depth[k], self.parsed[k][3] or 0))
            chain = []
            for j in js:
                if not chain or self.is_ancestor(chain[-1], j):
                    chain.append(j)
            for k, j in enumerate(chain[:3], start=1):
                self.assign(j, f"{f}{k}_{side}", "name")
            for j in chain[3:]:
                if self.slot_of[j] < 0:
                    self.reason[j] = "finger tip: no slot"
        if hand >= 0 and self.joint_of(f"middle1_{side}") < 0:
            # Wizard: Fist > Fist1 > Fist2 is a mitten of fingers; treat it as the middle finger.
            extra = sorted([j for j in self.named("hand") if j != hand and self.is_ancestor(hand, j)],
                           key=lambda k: self.sk.depth[k])
            for k, j in enumerate(extra[:3], start=1):
                self.assign(j, f"middle{k}_{side}", "name")

    def by_structure(self) -> None:
        hips = self.joint_of("hips")
        if hips < 0:
            # No hips name (DeepMimic's "root", girl's "Root"): where the two legs meet.
            legs = [self.joint_of(f"upper_leg_{s}") for s in ("l", "r")]
            if all(j >= 0 for j in legs):
                hips = self.lca(legs)
                if self.slot_of[hips] < 0 and not self.locked[hips]:
                    self.slot_of[hips] = self.slots.index("hips")
                    self.reason[hips] = "structure"
                else:
                    return
            else:
                return
        arm_joints = {s: [self.joint_of(f"{c}_{s}") for c in ("clavicle", "upper_arm", "lower_arm", "hand")]
                      for s in ("l", "r")}
        tops = []
        for s in ("l", "r"):
            js = [j for j in arm_joints[s] if j >= 0]
            if js:
                tops.append(min(js, key=lambda k: self.sk.depth[k]))
        head = self.joint_of("head")
        chest = -1
        if len(tops) == 2:
            chest = self.lca(tops)
            # 3ds Max Biped hangs the clavicles from the neck: the chest is the joint below it.
            while chest > 0 and self.cat[chest] == "neck" and chest != hips:
                chest = int(self.sk.parents[chest])
        elif head >= 0:
            chest = int(self.sk.parents[head])
        if chest >= 0 and chest != hips and self.is_ancestor(hips, chest):
            self.assign(chest, "spine2", "structure")
            between = [j for j in self.path(hips, chest) if not self.locked[j] and self.cat[j] != "ignore"]
            for j, slot in zip(between, ("spine", "spine1")):
                self.assign(j, slot, "structure")
            # Above the chest toward the head: the first is the neck, the top the head.
            if head < 0:
                up = [k for k in self.sk.children[chest] if k not in tops and self.cat[k] != "ignore"
                      and not self.locked[k]]
                if up:
                    j = max(up, key=lambda k: len(self.subtree(k)))
                    chain = [j]
                    while True:
                        kids = [k for k in self.sk.children[chain[-1]] if self.cat[k] != "ignore"]
                        if len(kids) != 1:
                            break
                        chain.append(kids[0])
                    if len(chain) >= 2:
                        self.assign(chain[0], "neck", "structure")
                        self.assign(chain[1], "head", "structure")
                        if len(chain) >= 3:
                            self.assign(chain[2], "head_end", "structure")
                    else:
                        self.assign(chain[0], "head", "structure")
                head = self.joint_of("head")
            if head >= 0 and self.is_ancestor(chest, head):
                necks = [j for j in self.path(chest, head) if not self.locked[j]]
                if necks:
                    self.assign(necks[0], "neck", "structure")
        if head >= 0 and self.joint_of("head_end") < 0:
            kids = [k for k in self.sk.children[head] if self.slot_of[k] < 0 and not self.sk.children[k]
                    and self.cat[k] in (None, "head_end")]
            central = [k for k in kids if abs(self.rest_pos[k, 0] - self.rest_pos[head, 0]) < 0.02 * self.size]
            if len(central) == 1:
                self.assign(central[0], "head_end", "structure")
        # Limb chains whose names gave only part of them (e.g. numbered legs): fill by position in chain.
        for s in ("l", "r"):
            self._fill_chain(s, ("clavicle", "upper_arm", "lower_arm", "hand"))
            self._fill_chain(s, ("upper_leg", "lower_leg", "foot", "toe", "toe_end"))

    def _fill_chain(self, side: str, order: tuple[str, ...]) -> None:
        """Fill gaps in a limb chain between two mapped joints with the unmapped joints between them."""
        mapped = [(k, self.joint_of(f"{c}_{side}")) for k, c in enumerate(order)]
        known = [(k, j) for k, j in mapped if j >= 0]
        for (k0, j0), (k1, j1) in zip(known, known[1:]):
            if k1 - k0 < 2 or not self.is_ancestor(j0, j1):
                continue
            between = [j for j in self.path(j0, j1) if self.slot_of[j] < 0 and not self.locked[j]]
            for j, c in zip(between, order[k0 + 1:k1]):
                self.assign(j, f"{c}_{side}", "structure")
        # A leaf directly below the last mapped leg/arm joint continues the chain (Toe_End, finger tips).
        if known and order[0] == "upper_leg":
            k, j = known[-1]
            if k < len(order) - 1:
                kids = [c for c in self.sk.children[j] if self.slot_of[c] < 0 and not self.locked[c]
                        and self.cat[c] in (None, "toe", "toe_end", "leg")]
                if len(kids) == 1:
                    self.assign(kids[0], f"{order[k + 1]}_{side}", "structure")

    def by_topology(self) -> None:
        """For rigs without usable names: find hips, legs, spine, arms and head from the tree and rest pose."""
        mapped_body = sum(1 for s in self.slot_of if s >= 0)
        if mapped_body >= 8:
            return
        sk = self.sk
        up = self.rest_pos[:, 1]
        nsub = self.sk.ancestor_matrix.sum(axis=1)
        hips = self.joint_of("hips")
        if hips < 0:
            # The first joint (from the root) with at least three children subtrees: two legs and a spine.
            for j in range(sk.num_joints):
                kids = [k for k in sk.children[j] if self.cat[k] != "ignore"]
                if len(kids) >= 3:
                    hips = j
                    break
            if hips < 0:
                return
            self.assign(hips, "hips", "topology")
        kids = [k for k in sk.children[hips] if self.cat[k] != "ignore" and not self.locked[k]]
        if not kids:
            return

        def lowest(k):
            return float(up[self.subtree(k)].min())

        def highest(k):
            return float(up[self.subtree(k)].max())

        spine_root = max(kids, key=lambda k: (highest(k), nsub[k]))
        legs = [k for k in kids if k != spine_root and lowest(k) < up[hips] - 0.1 * self.size]
        if not any(self.side[k] for k in legs):
            self.detect_left(hips, legs)
        for k in legs:
            side = self.side_of(k, hips)
            if side is None:
                continue
            chain = self._single_chain(k)
            for j, c in zip(chain, ("upper_leg", "lower_leg", "foot", "toe", "toe_end")):
                self.assign(j, f"{c}_{side}", "topology")
        # Up the spine to the first joint with arms: at least two side branches.
        j = spine_root
        chain = []
        while True:
            chain.append(j)
            ks = [k for k in sk.children[j] if self.cat[k] != "ignore"]
            sides = [k for k in ks if self.side_of(k, hips) is not None]
            if len(ks) >= 3 or (len(ks) >= 2 and len(sides) >= 2):
                break
            if not ks:
                return
            j = max(ks, key=lambda k: nsub[k])
        chest = chain[-1]
        self.assign(chest, "spine2", "topology")
        for jj, slot in zip(chain[:-1], ("spine", "spine1")):
            self.assign(jj, slot, "topology")
        ks = [k for k in sk.children[chest] if self.cat[k] != "ignore"]
        arms = [k for k in ks if self.side_of(k, hips) is not None]
        centre = [k for k in ks if k not in arms]
        for k in arms:
            side = self.side_of(k, hips)
            chain_a = self._single_chain(k)
            names = ("clavicle", "upper_arm", "lower_arm", "hand") if len(chain_a) >= 4 else \
                ("upper_arm", "lower_arm", "hand")
            for jj, c in zip(chain_a, names):
                self.assign(jj, f"{c}_{side}", "topology")
        if centre:
            chain_h = self._single_chain(max(centre, key=lambda k: highest(k)))
            names = ("neck", "head", "head_end") if len(chain_h) >= 2 else ("head",)
            for jj, c in zip(chain_h, names):
                self.assign(jj, c, "topology")

    def _single_chain(self, j: int) -> list[int]:
        """``j`` and its descendants while each has one child (the larger subtree at a branch)."""
        chain = [j]
        nsub = self.sk.ancestor_matrix.sum(axis=1)
        while True:
            ks = [k for k in self.sk.children[chain[-1]] if self.cat[k] != "ignore"]
            if not ks:
                return chain
            if len(ks) > 1:
                # A hand or foot with several digits ends the limb chain.
                return chain
            chain.append(ks[0] if len(ks) == 1 else max(ks, key=lambda k: nsub[k]))

    def resolve_conflicts(self) -> None:
        """Drop mappings that contradict the slot tree: a slot's joint must lie below its parent slot's
        joint in the rig (IK feet under the root are the one allowed exception: they only need the hips)."""
        changed = True
        while changed:
            changed = False
            for j, s in enumerate(self.slot_of):
                if s < 0 or self.locked[j]:
                    continue
                p = int(self.slots.parents[s])
                while p >= 0 and self.joint_of(self.slots.names[p]) < 0:
                    p = int(self.slots.parents[p])
                if p < 0:
                    continue
                pj = self.joint_of(self.slots.names[p])
                if self.is_ancestor(pj, j) or (self.slots.kinds[s] == "finger" and pj > 0
                                               and self.is_ancestor(int(self.sk.parents[pj]), j)):
                    continue
                name = self.slots.names[s]
                if name.startswith(("foot_", "toe_", "hand_")) and self.is_ancestor(self.joint_of("hips"), j) \
                        or name.startswith(("foot_", "toe_")):
                    continue
                self.slot_of[j] = -1
                self.reason[j] = f"dropped: not below the joint of slot {self.slots.names[p]!r}"
                changed = True
