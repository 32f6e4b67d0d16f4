"""Training data: real clips as per-slot canonical rotations, training characters as FK tables, the split.

Every real clip in the data folder (the BVH sets, DeepMimic, and the animation clips inside the glTF
characters) is read, resampled to the model's frame rate and turned into heading-free canonical slot
rotations (``moma_rt.features``). In canonical space the copy baseline is the identity, so "this clip
copy-retargeted onto character B" is the same rotations read through B's canonical T-pose: a training pair
needs only the clip, the slots a source character A observes, and the FK table of the target B. That is
how the multi-skeleton set is made (the paper's Mixamo pairs were made the same way).

An FK table describes a character in canonical space: the canonical T-pose bone vector of every joint
(divided by height) and the slot whose rotation turns it, so joint positions relative to the hips are
``p_j = sum over the path hips..j of R[slot_i] * bone_i``.
"""

from __future__ import annotations

import fnmatch
import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import features, quat
from ..canonical import CanonicalRig, canonical_rig
from ..errors import MomaError
from ..io import list_clips, load_character, load_motion
from ..motion import Motion
from ..slots import SlotSet, default_slots

from ..paths import PACKAGE_DIR

MODELS_DIR = PACKAGE_DIR / "models"  # a link to the repository's models/ folder, packaged into wheels


# ---------------------------------------------------------------------------------------------------------
# The split

@dataclass(frozen=True)
class Split:
    """Which characters and clips are held out. Keys are paths relative to the data folder, a glTF clip is
    ``path#clip``; entries may be glob patterns."""

    held_out_characters: tuple[str, ...]
    held_out_clips: tuple[str, ...]
    version: str = "1"

    @classmethod
    def load(cls, path: str | Path) -> "Split":
        return cls.from_dict(json.loads(Path(path).read_text(encoding="utf-8")))

    @classmethod
    def from_dict(cls, doc: dict) -> "Split":
        """The split of :meth:`to_dict`'s form (a split file, or the one a checkpoint keeps)."""
        return cls(tuple(doc["held_out_characters"]), tuple(doc["held_out_clips"]), str(doc.get("version", "1")))

    def to_dict(self) -> dict:
        return {"version": self.version, "held_out_characters": list(self.held_out_characters),
                "held_out_clips": list(self.held_out_clips)}

    def is_held_out_character(self, key: str) -> bool:
        return any(fnmatch.fnmatch(key, p) for p in self.held_out_characters)

    def is_held_out_clip(self, key: str) -> bool:
        path = key.split("#", 1)[0]
        return self.is_held_out_character(path) or any(fnmatch.fnmatch(key, p) for p in self.held_out_clips)


def default_split() -> Split:
    return Split.load(MODELS_DIR / "split_v1.json")


# ---------------------------------------------------------------------------------------------------------
# Sources in the data folder

# Each entry: (group, glob relative to the data folder). A group is a sampling stratum.
CLIP_SOURCES = (
    ("bandai", "motions/bandai-1/data/*.bvh"),
    ("bandai", "motions/bandai-2/data/*.bvh"),
    ("reactidle", "motions/reactidle/*/*.bvh"),
    ("cmu", "motions/cmu/*.bvh"),
    ("creatures", "motions/creatures/*.bvh"),
    ("deepmimic", "motions/deepmimic/motions/*.txt"),
    ("gltf", "characters/*/*.glb"),
    ("gltf", "characters/*/*.gltf"),
    ("fbx", "fbx/*.fbx"),
)
# Rigs that are characters (training targets and sources) without a mesh: one clip each stands for its
# skeleton, since Bandai-style zero poses need a motion for their canonical T-pose.
SKELETON_CHARACTERS = (
    "motions/bandai-1/data/dataset-1_walk_normal_001.bvh",
    "motions/reactidle/genuine/002_genuine.bvh",
    "motions/cmu/01_01.bvh",
    "motions/creatures/Elephant-idle1.bvh",
    "motions/creatures/Crab-dance-long.bvh",
    "motions/deepmimic/motions/humanoid3d_walk.txt",
    "motions/deepmimic/motions/dog3d_trot.txt",
)
# glTF files that are not characters to learn from (a 2-joint unit-test asset; a bind-pose-only file).
# FBX files without a motion to learn from: a 2-frame T-pose, and a file that holds no animation.
EXCLUDED = ("characters/khronos/SimpleSkin.gltf", "fbx/mixamo_tpose.fbx", "fbx/mixamo_model_skeleton_fbx2013.fbx")
STATIC_CLIPS = ("characters/mixamo/Mannequin.glb#*",)


@dataclass
class ClipData:
    """One real clip in network space."""

    key: str
    group: str
    rig_key: str
    rotations: np.ndarray  # (T, S, 4) float32, heading-free canonical
    present: np.ndarray  # (S,) bool, slots the clip's rig has


@dataclass
class RigTable:
    """One character as an FK table in canonical space (see the module docstring)."""

    key: str
    present: np.ndarray  # (S,) bool
    static: np.ndarray  # (S, 4) float32
    bones: np.ndarray  # (J, 3) float32, canonical bone vector / height (hips and excluded joints: 0)
    bone_slot: np.ndarray  # (J,) int, slot turning each bone
    path: np.ndarray  # (J, J) float32, path[j, i] = 1 when bone i lies between the hips and joint j
    valid: np.ndarray  # (J,) bool, joints below the hips (the loss's joints)
    rest: np.ndarray  # (S, 4) float32, the rig's rest pose as slot rotations (CanonicalRig.rest_slot_rotations)


def rig_table(rig: CanonicalRig, key: str) -> RigTable:
    sk = rig.skeleton
    slots = rig.slots
    jn = sk.num_joints
    hips = rig.mapping.joint_for("hips")
    fk_parent = sk.parents.copy()
    for j, k, _ in rig._reattached:
        fk_parent[j] = k
    # Walk the FK tree from the hips. Joints not below the hips (roots above it, IK helpers) are not bodies.
    order = sorted(range(jn), key=lambda j: _fk_depth(fk_parent, j))
    valid = np.zeros(jn, dtype=bool)
    valid[hips] = True
    bone_slot = np.zeros(jn, dtype=np.int64)
    path = np.zeros((jn, jn), dtype=np.float32)
    joint_slot = np.full(jn, -1, dtype=np.int64)  # slot whose rotation each joint's frame follows
    joint_slot[hips] = slots.index("hips")
    cp = rig.canonical_positions
    bones = np.zeros((jn, 3), dtype=np.float32)
    for j in order:
        p = fk_parent[j]
        if j == hips or p < 0 or not valid[p]:
            continue
        valid[j] = True
        own = rig.follow_slot[j]
        joint_slot[j] = own if own >= 0 else joint_slot[p]
        bone_slot[j] = joint_slot[p]
        bones[j] = (cp[j] - cp[p]) / rig.height
        path[j] = path[p]
        path[j, j] = 1.0
    return RigTable(key, rig.present.copy(), rig.static_token().astype(np.float32), bones, bone_slot, path, valid,
                    rig.rest_slot_rotations.astype(np.float32))


def _fk_depth(parent: np.ndarray, j: int) -> int:
    d = 0
    seen = set()
    while parent[j] >= 0 and j not in seen:
        seen.add(j)
        j = int(parent[j])
        d += 1
    return d


def clip_rotations(motion: Motion, rig: CanonicalRig, fps: float) -> np.ndarray:
    """Heading-free canonical slot rotations of a clip at ``fps``. -> (T, S, 4) float32"""
    m = motion.resample(fps)
    r = rig.slot_rotations(m)
    yaw = features.heading(r[:, rig.slots.index("hips")])
    return features.remove_heading(r, yaw).astype(np.float32)


@dataclass
class Dataset:
    """All clips and character tables, split into train and held-out parts."""

    slots: SlotSet
    fps: float
    clips: list[ClipData] = field(default_factory=list)
    rigs: dict[str, RigTable] = field(default_factory=dict)
    split: Split | None = None
    skipped: list[str] = field(default_factory=list)

    def train_clips(self) -> list[ClipData]:
        return [c for c in self.clips if not self.split.is_held_out_clip(c.key)]

    def held_out_clips(self) -> list[ClipData]:
        return [c for c in self.clips if self.split.is_held_out_clip(c.key)]

    def train_rigs(self) -> list[RigTable]:
        return [r for k, r in self.rigs.items() if not self.split.is_held_out_character(k)]

    def held_out_rigs(self) -> list[RigTable]:
        return [r for k, r in self.rigs.items() if self.split.is_held_out_character(k)]

    def summary(self) -> dict:
        def frames(cs):
            return int(sum(c.rotations.shape[0] for c in cs))
        groups = sorted({c.group for c in self.clips})
        return {
            "fps": self.fps,
            "clips_train": len(self.train_clips()), "clips_held_out": len(self.held_out_clips()),
            "frames_train": frames(self.train_clips()), "frames_held_out": frames(self.held_out_clips()),
            "frames_by_group": {g: frames([c for c in self.train_clips() if c.group == g]) for g in groups},
            "characters_train": sorted(r.key for r in self.train_rigs()),
            "characters_held_out": sorted(r.key for r in self.held_out_rigs()),
            "skipped": self.skipped,
        }


def build_dataset(data_dir: str | Path, fps: float = 30.0, split: Split | None = None,
                  slots: SlotSet | None = None, limit_per_group: int | None = None,
                  log=print) -> Dataset:
    """Read every clip and character in ``data_dir`` into network space.

    Args:
        limit_per_group: read at most this many clip files per group (for quick tests).
    """
    data_dir = Path(data_dir)
    slots = slots or default_slots()
    ds = Dataset(slots, fps, split=split or default_split())
    rig_cache: dict[str, CanonicalRig] = {}
    warnings.simplefilter("ignore", UserWarning)
    # Characters with meshes.
    for pattern in ("characters/*/*.glb", "characters/*/*.gltf"):
        for path in sorted(data_dir.glob(pattern)):
            key = path.relative_to(data_dir).as_posix()
            if key in EXCLUDED:
                continue
            try:
                ch = load_character(path)
                rig = canonical_rig(ch.skeleton)
                rig_cache[key] = rig
                ds.rigs[key] = rig_table(rig, key)
            except MomaError as exc:
                ds.skipped.append(f"{key}: {exc}")
    for key in SKELETON_CHARACTERS:
        path = data_dir / key
        if not path.exists():
            continue
        try:
            m = load_motion(path)
            rig = canonical_rig(m.skeleton, motion=m)
            ds.rigs[key] = rig_table(rig, key)
        except MomaError as exc:
            ds.skipped.append(f"{key}: {exc}")
    # Clips.
    counts: dict[str, int] = {}
    for group, pattern in CLIP_SOURCES:
        for path in sorted(data_dir.glob(pattern)):
            rel = path.relative_to(data_dir).as_posix()
            if rel in EXCLUDED:
                continue
            if limit_per_group is not None and counts.get(group, 0) >= limit_per_group:
                break
            counts[group] = counts.get(group, 0) + 1
            try:
                if group == "gltf":
                    rig = rig_cache.get(rel)
                    if rig is None:
                        continue
                    for name in list_clips(path):
                        key = f"{rel}#{name}"
                        if any(fnmatch.fnmatch(key, p) for p in STATIC_CLIPS):
                            continue
                        m = load_motion(path, clip=name)
                        ds.clips.append(ClipData(key, group, rel, clip_rotations(m, rig, fps), rig.present.copy()))
                else:
                    m = load_motion(path)
                    rig = canonical_rig(m.skeleton, motion=m)
                    rig_key = _skeleton_key(rel)
                    ds.clips.append(ClipData(rel, group, rig_key, clip_rotations(m, rig, fps), rig.present.copy()))
            except MomaError as exc:
                ds.skipped.append(f"{rel}: {exc}")
        log(f"  read {group}: {sum(1 for c in ds.clips if c.group == group)} clips")
    return ds


# Which skeleton character each clip folder's clips belong to (by path prefix).
_SKELETON_OF = (
    ("motions/bandai-", SKELETON_CHARACTERS[0]),
    ("motions/reactidle/", SKELETON_CHARACTERS[1]),
    ("motions/cmu/", SKELETON_CHARACTERS[2]),
    ("motions/creatures/Elephant", SKELETON_CHARACTERS[3]),
    ("motions/creatures/Crab", SKELETON_CHARACTERS[4]),
    ("motions/deepmimic/motions/humanoid3d", SKELETON_CHARACTERS[5]),
    ("motions/deepmimic/motions/dog3d", SKELETON_CHARACTERS[6]),
)


def _skeleton_key(rel: str) -> str:
    """The skeleton character a BVH/DeepMimic clip belongs to."""
    for prefix, key in _SKELETON_OF:
        if rel.startswith(prefix):
            return key
    return rel


_RIG_FIELDS = ("present", "static", "bones", "bone_slot", "path", "valid", "rest")


def save_dataset(ds: Dataset, path: str | Path) -> None:
    """Cache a Dataset as one NPZ (derived from the data folder: keep it out of the repository)."""
    arrays = {"meta": np.array(json.dumps({
        "fps": ds.fps, "split": ds.split.to_dict(), "skipped": ds.skipped,
        "clips": [(c.key, c.group, c.rig_key) for c in ds.clips],
        "rigs": list(ds.rigs)}))}
    for i, c in enumerate(ds.clips):
        arrays[f"clip{i}_rot"] = c.rotations
        arrays[f"clip{i}_present"] = c.present
    for i, (k, r) in enumerate(ds.rigs.items()):
        for name in _RIG_FIELDS:
            arrays[f"rig{i}_{name}"] = getattr(r, name)
    from ..io.atomic import atomic_path
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def load_dataset(path: str | Path, slots: SlotSet | None = None) -> Dataset:
    z = np.load(path, allow_pickle=False)
    meta = json.loads(str(z["meta"]))
    s = meta["split"]
    ds = Dataset(slots or default_slots(), meta["fps"],
                 split=Split(tuple(s["held_out_characters"]), tuple(s["held_out_clips"]), s["version"]),
                 skipped=meta["skipped"])
    for i, (key, group, rig_key) in enumerate(meta["clips"]):
        ds.clips.append(ClipData(key, group, rig_key, z[f"clip{i}_rot"], z[f"clip{i}_present"]))
    for i, k in enumerate(meta["rigs"]):
        # A cache from before stop 31 has no rest poses: the canonical T-pose stands in for them.
        rest = z[f"rig{i}_rest"] if f"rig{i}_rest" in z.files else \
            np.tile(quat.identity(dtype=np.float32), (len(ds.slots.names), 1))
        ds.rigs[k] = RigTable(k, *(z[f"rig{i}_{n}"] for n in _RIG_FIELDS[:-1]), rest)
    return ds
