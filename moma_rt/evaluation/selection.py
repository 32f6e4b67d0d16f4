"""What ``moma-eval`` evaluates: the held-out split, the written-down plan, and source/target pair classes.

Every clip and character is named by a *key*, a path relative to the data folder (``MOMA_DATA``); a clip
inside a glTF file is ``path#clip``. Keys may be glob patterns (``motions/bandai-1/data/*_happy_*.bvh``,
``characters/quaternius/Wizard.glb#*``); an absolute path works too, so any folder laid out like
``../shared/data`` (or any file) can be evaluated.

Pair classes (docs/evaluation.md) are decided from the slot sets of the source rig and the target rig:

- **isomorphic**: the two rigs fill exactly the same slots;
- **homeomorphic**: the slot sets differ, but only in intermediate slots of a chain (``spine1``, ``neck``,
  a clavicle), in slots at the end of a chain (``head_end``, toes, ``toe_end``, a hand without fingers, a
  finger's last link, the last tail link) or in face leaves (jaw, eyes): both rigs have the same *limbs*
  (:func:`limbs`), so their trees reduce to the same primal skeleton once chains are contracted;
- **non-homeomorphic**: a limb that one rig has and the other lacks: a finger, the tail, an arm, the torso.
"""

from __future__ import annotations

import fnmatch
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ClipNotFoundError, MomaError
from ..paths import PACKAGE_DIR
from ..slots import SlotSet

SPLIT_FILE = PACKAGE_DIR / "models" / "split_v1.json"

CLASSES = ("isomorphic", "homeomorphic", "non-homeomorphic")

# The written-down plan: which held-out clips and characters each protocol uses (docs/evaluation.md).
# Every entry is held out by models/split_v1.json; a test checks that.
DEFAULT_PLAN = {
    # P1: clips rich in joints (fingers) whose poorer copies are retargeted back onto their own rig.
    # Since stop 31 every held-out clip with at least 10 finger slots (stop 11-30: the first five).
    "p1_clips": ["characters/mixamo/Xbot.glb#run", "characters/mixamo/Xbot.glb#agree",
                 "characters/mixamo/Soldier.glb#Walk", "characters/mixamo/Ybot.glb#talk",
                 "fbx/amy_walk.fbx",  # an FBX rig with fingers (65 joints), held out since stop 11
                 "characters/mixamo/Ybot.glb#idle", "fbx/ue_roll_forward_inplace.fbx",
                 "characters/quaternius/robot.glb#Robot_Dance", "characters/quaternius/RobotExpressive.glb#Wave"],
    # P2: the whole held-out split's real clips (patterns as the split writes them).
    "p2_clips": None,
    # P3: sources, each retargeted onto every P3 target; the targets are the held-out skinned characters.
    "p3_clips": ["motions/bandai-1/data/dataset-1_walk_happy_001.bvh",
                 "motions/bandai-2/data/dataset-2_raise-up-both-hands_feminine_004.bvh",
                 "motions/cmu/01_01.bvh",
                 "characters/mixamo/Xbot.glb#agree",
                 "characters/khronos/Fox.glb#Run",
                 "characters/mixamo/Ybot.glb#talk",
                 "characters/quaternius/Wizard.glb#Punch",
                 "characters/khronos/CesiumMan.gltf#clip0",
                 "characters/misc/girl.glb#RunTrack"],
    "p3_characters": ["characters/mixamo/Ybot.glb", "characters/quaternius/Wizard.glb",
                      "characters/khronos/CesiumMan.gltf", "characters/misc/girl.glb"],
    "p1_frames": 120, "p2_frames": 300, "p3_frames": 90,
    # The pair of the lambda sweep, the collision plot and the contact sheet.
    "focus_pair": ["motions/bandai-1/data/dataset-1_walk_happy_001.bvh", "characters/mixamo/Ybot.glb"],
    "lambdas": [0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9], "lambda_methods": ["face", "vertex"],
    "speed_frames": 2048, "speed_repeats": 3,
}

# --quick: a subset for CI smoke runs (a few minutes on 2 cores, small meshes).
QUICK_PLAN = {
    "p1_clips": ["characters/mixamo/Xbot.glb#agree"],
    "p2_clips": ["motions/bandai-1/data/dataset-1_walk_happy_001.bvh", "characters/mixamo/Xbot.glb#run"],
    "p3_clips": ["motions/bandai-1/data/dataset-1_walk_happy_001.bvh", "characters/khronos/CesiumMan.gltf#clip0"],
    "p3_characters": ["characters/khronos/CesiumMan.gltf", "characters/quaternius/Wizard.glb"],
    "p1_frames": 40, "p2_frames": 60, "p3_frames": 10,
    "focus_pair": ["motions/bandai-1/data/dataset-1_walk_happy_001.bvh", "characters/quaternius/Wizard.glb"],
    "lambdas": [0.3, 0.7, 0.9], "lambda_methods": ["face"],
    "speed_frames": 256, "speed_repeats": 1,
}


@dataclass(frozen=True)
class HeldOutSplit:
    """The held-out characters and clips (``models/split_v1.json``): keys or glob patterns."""

    characters: tuple[str, ...]
    clips: tuple[str, ...]
    version: str
    path: str

    @classmethod
    def load(cls, path: str | Path = SPLIT_FILE) -> "HeldOutSplit":
        path = Path(path)
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            return cls(tuple(doc["held_out_characters"]), tuple(doc["held_out_clips"]), str(doc["version"]),
                       str(path))
        except (OSError, json.JSONDecodeError, KeyError, TypeError) as exc:
            raise MomaError(f"cannot read the held-out split: {exc}", path=path) from None

    def is_held_out_character(self, key: str) -> bool:
        return any(fnmatch.fnmatch(key, p) for p in self.characters)

    def is_held_out_clip(self, key: str) -> bool:
        """A clip is held out when its file is a held-out character or a held-out clip pattern matches."""
        path = key.split("#", 1)[0]
        return self.is_held_out_character(path) or any(fnmatch.fnmatch(key, p) for p in self.clips)

    def clip_patterns(self) -> list[str]:
        """Patterns naming every held-out clip: the clip patterns, and every clip of a held-out character."""
        out = list(self.clips)
        for c in self.characters:
            out.append(c if c.lower().endswith((".bvh", ".txt", ".json", ".npz")) else f"{c}#*")
        return out


@dataclass(frozen=True)
class ClipRef:
    """One clip: its key, file and (for glTF) clip name."""

    key: str
    path: Path
    clip: str | None = None

    def load(self):
        from ..io import load_motion
        return load_motion(self.path, clip=self.clip)


@dataclass(frozen=True)
class CharacterRef:
    key: str
    path: Path

    def load(self):
        from ..io import load_character
        return load_character(self.path)


_GLTF = (".glb", ".gltf")


def _key(path: Path, data: Path) -> str:
    try:
        return path.resolve().relative_to(data.resolve()).as_posix()
    except ValueError:
        return str(path)


def _expand(pattern: str, data: Path) -> list[Path]:
    p = Path(pattern)
    if p.is_absolute():
        if any(ch in pattern for ch in "*?["):
            return sorted(Path(p.anchor).glob(str(p.relative_to(p.anchor))))
        return [p] if p.exists() else []
    return sorted(data.glob(pattern)) if any(ch in pattern for ch in "*?[") else \
        ([data / pattern] if (data / pattern).exists() else [])


def resolve_clips(patterns, data: Path, unmatched: list[str] | None = None) -> list[ClipRef]:
    """Clips named by keys or patterns (``path`` or ``path#clip``, globs in either part), in order, once each.

    A pattern that matches nothing raises ClipNotFoundError, or, given an ``unmatched`` list, is appended
    to it (the split's patterns: a stale entry should be reported, not stop the evaluation).
    """
    from ..io import list_clips

    out: list[ClipRef] = []
    seen = set()
    for pattern in patterns:
        file_part, _, clip_part = pattern.partition("#")
        files = _expand(file_part, data)
        found = []
        for f in files:
            if f.name.endswith(".json") and (f.with_suffix(".bvh")).exists():
                continue  # Bandai label files beside their BVH
            key = _key(f, data)
            if f.suffix.lower() in _GLTF:
                names = list_clips(f)
                chosen = [n for n in names if fnmatch.fnmatchcase(n, clip_part or "*")] if clip_part else names[:1]
                found += [ClipRef(f"{key}#{n}", f, n) for n in chosen]
            elif f.is_file():
                found.append(ClipRef(key, f, None))
        if not found:
            if unmatched is None:
                raise ClipNotFoundError(f"no clip matches {pattern!r}", path=data / file_part)
            unmatched.append(pattern)
        for c in found:
            if c.key not in seen:
                seen.add(c.key)
                out.append(c)
    return out


def resolve_characters(patterns, data: Path) -> list[CharacterRef]:
    """Characters named by keys or patterns, in order, once each. Raises MomaError when one matches nothing."""
    out: list[CharacterRef] = []
    for pattern in patterns:
        files = [f for f in _expand(pattern, data) if f.is_file()]
        if not files:
            raise MomaError(f"no character matches {pattern!r}", path=data / pattern)
        for f in files:
            key = _key(f, data)
            if key not in [c.key for c in out]:
                out.append(CharacterRef(key, f))
    return out


# --------------------------------------------------------------------------------------------------------
# Pair classes from slot sets

def limb_of(slots: SlotSet, s: int) -> str | None:
    """The limb a slot belongs to, or None for the hips (the root) and face/end leaves.

    Limbs: ``torso`` (the spine links), ``head`` (neck, head), ``arm_l``/``arm_r`` (clavicle to hand),
    one limb per finger and side (``index_l``), ``leg_l``/``leg_r`` (thigh to toe) and ``tail``.
    """
    name, kind, group = slots.names[s], slots.kinds[s], slots.groups[s]
    if kind in ("face", "end") or name == "hips":
        return None
    if kind == "finger":
        return f"{slots.chains[s]}{name[-2:]}"
    if group.startswith("hand_"):
        return "arm_" + group[-1]
    if group == "torso":
        return "torso"
    return group


def limbs(slots: SlotSet, present: np.ndarray) -> frozenset[str]:
    """The limbs a slot set has (see :func:`limb_of`). (S,) bool -> set"""
    out = set()
    for s in np.flatnonzero(np.asarray(present, dtype=bool)):
        limb = limb_of(slots, int(s))
        if limb is not None:
            out.add(limb)
    return frozenset(out)


def classify_pair(slots: SlotSet, source_present: np.ndarray, target_present: np.ndarray) -> str:
    """"isomorphic", "homeomorphic" or "non-homeomorphic" (module docstring). (S,), (S,) bool -> str"""
    a = np.asarray(source_present, dtype=bool)
    b = np.asarray(target_present, dtype=bool)
    if np.array_equal(a, b):
        return "isomorphic"
    if limbs(slots, a) == limbs(slots, b):
        return "homeomorphic"
    return "non-homeomorphic"


def pair_difference(slots: SlotSet, source_present: np.ndarray, target_present: np.ndarray) -> dict:
    """What separates two slot sets: slots only in the source, only in the target, and limbs likewise."""
    a = np.asarray(source_present, dtype=bool)
    b = np.asarray(target_present, dtype=bool)
    la, lb = limbs(slots, a), limbs(slots, b)
    return {"source_only_slots": [slots.names[s] for s in np.flatnonzero(a & ~b)],
            "target_only_slots": [slots.names[s] for s in np.flatnonzero(b & ~a)],
            "source_only_limbs": sorted(la - lb), "target_only_limbs": sorted(lb - la)}
