"""What every protocol shares: the context (model, loaded assets, caches) and small helpers on clips."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import quat
from ..baseline import ground_offset, same_rig, scale_root_motion
from ..canonical import CanonicalRig
from ..character import Character
from ..motion import Motion
from ..runtime import metrics
from ..runtime.retargeter import Retargeter, build_collision_model, foot_joints
from .selection import CharacterRef, ClipRef


@dataclass
class EvalContext:
    """What every protocol shares: the data folder, the Retargeter (one onnxruntime session), caches."""

    data: Path
    model: Path | None = None
    threads: int | None = None
    batch_size: int = 16
    seed: int = 0
    log: object = None
    _retargeter: Retargeter | None = None
    _characters: dict = field(default_factory=dict)
    _collision: dict = field(default_factory=dict)

    @property
    def retargeter(self) -> Retargeter:
        if self._retargeter is None:
            self._retargeter = Retargeter(self.model, threads=self.threads, batch_size=self.batch_size)
        return self._retargeter

    @property
    def fps(self) -> float:
        """The network's frame rate: every protocol runs its clips at it."""
        return float(self.retargeter.session.fps)

    @property
    def mean_local(self) -> np.ndarray:
        """The model's fill mean pose (per-slot local rotations, (S, 4)); the identity for a contract-1 model,
        which has none (its mean-pose rows then show the rest pose)."""
        mean = self.retargeter.session.info.mean_local_array()
        return quat.identity((self.retargeter.session.info.slots.num_slots,)) if mean is None else mean

    @property
    def coupling(self):
        """The model's fitted finger coupling (``moma_rt.fills.FingerCoupling``), or None."""
        return self.retargeter.session.info.coupling()

    def say(self, text: str) -> None:
        if self.log is not None:
            self.log(text)

    def character(self, ref: CharacterRef | Path) -> Character:
        key = str(ref.path if isinstance(ref, CharacterRef) else ref)
        if key not in self._characters:
            self._characters[key] = (ref.load() if isinstance(ref, CharacterRef) else
                                     CharacterRef(key, Path(key)).load())
        return self._characters[key]

    def collision_model(self, character: Character, rig: CanonicalRig):
        """The optimizer's collision model of a character: FIE of every row is measured with it."""
        key = id(character)
        if key not in self._collision:
            # The Retargeter's own collision model (bind-pose and canonical T-pose contacts filtered).
            self._collision[key] = build_collision_model(character, rig)
        return self._collision[key]


def prepare_clip(motion: Motion, fps: float, max_frames: int | None) -> Motion:
    """The clip at ``fps``, its first ``max_frames`` frames."""
    m = motion.resample(fps)
    if max_frames is not None and m.num_frames > max_frames:
        m = m.slice(0, max_frames)
    return m


def joint_positions(m: Motion) -> np.ndarray:
    return m.fk()[1]


def position_mse(pred: Motion | np.ndarray, ref: Motion | np.ndarray, height: float, joints=None) -> float:
    p = pred if isinstance(pred, np.ndarray) else joint_positions(pred)
    r = ref if isinstance(ref, np.ndarray) else joint_positions(ref)
    return metrics.mse(p, r, height=height, joints=joints)


def finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def own_rig_character(ref: ClipRef, motion: Motion, ctx: EvalContext) -> Character:
    """The clip's own rig as a character: the glTF character it came from, else a skeleton-only one."""
    if ref.path.suffix.lower() in (".glb", ".gltf"):
        ch = ctx.character(ref.path)
        if same_rig(ch.skeleton, motion.skeleton):
            return ch
    return Character(motion.skeleton, name=ref.key)


def feet_joints(rig: CanonicalRig) -> np.ndarray:
    """Foot-skate joints: the optimizer's own (:func:`~moma_rt.runtime.retargeter.foot_joints`). (k,)"""
    return foot_joints(rig)


def is_finger_slot(slots, s: int) -> bool:
    return slots.kinds[s] == "finger"


def copy_hips(motion: Motion, src: CanonicalRig, tgt: CanonicalRig) -> np.ndarray:
    """The hips trajectory the copy baseline gives the target (ground-offset, leg-length scaled). (T, 3)"""
    world = motion.fk()
    hips = src.hips_positions(motion, world)
    ground = ground_offset(world[1], src.height)
    return scale_root_motion(hips - np.array([0.0, ground, 0.0]), src, tgt)
