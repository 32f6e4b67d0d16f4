"""Motion: local joint rotations, root trajectory and frame rate on one skeleton."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from . import limits, quat
from .errors import InvalidDataError
from .skeleton import Skeleton


@dataclass(frozen=True, eq=False)
class Motion:
    """An animation clip.

    Attributes:
        skeleton: the joint hierarchy the clip animates.
        rotations: local rotation of every joint per frame, unit (w, x, y, z). (T, J, 4) float64
        root_positions: world position of the root joint per frame. (T, 3)
        fps: frames per second.
        translations: local translation of every joint per frame, for files that animate more than the
            root's translation (Bandai BVH, IK feet in glTF); ``None`` means the rest offsets. Column 0
            is ignored: ``root_positions`` is the root's. (T, J, 3) or None
        name: clip name, for reports and output files.
    """

    skeleton: Skeleton
    rotations: np.ndarray
    root_positions: np.ndarray
    fps: float
    translations: np.ndarray | None = None
    name: str = ""

    def __post_init__(self) -> None:
        rot = np.asarray(self.rotations, dtype=np.float64)
        pos = np.asarray(self.root_positions, dtype=np.float64)
        j = self.skeleton.num_joints
        if rot.ndim != 3 or rot.shape[1:] != (j, 4):
            raise InvalidDataError(f"rotations must be (T, {j}, 4), got {rot.shape}")
        t = rot.shape[0]
        if pos.shape != (t, 3):
            raise InvalidDataError(f"root_positions must be ({t}, 3), got {pos.shape}")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise InvalidDataError(f"fps must be a positive number, got {self.fps}")
        if not (np.all(np.isfinite(rot)) and np.all(np.isfinite(pos))):
            raise InvalidDataError("motion holds NaN or infinite values")
        norms = np.linalg.norm(rot, axis=-1)
        if t and norms.min() < 1e-6:
            raise InvalidDataError("motion holds zero-length quaternions")
        tr = self.translations
        if tr is not None:
            tr = np.asarray(tr, dtype=np.float64)
            if tr.shape != (t, j, 3):
                raise InvalidDataError(f"translations must be ({t}, {j}, 3), got {tr.shape}")
            if not np.all(np.isfinite(tr)):
                raise InvalidDataError("motion translations hold NaN or infinite values")
        object.__setattr__(self, "rotations", rot / norms[..., None] if t else rot)
        object.__setattr__(self, "root_positions", pos)
        object.__setattr__(self, "translations", tr)
        object.__setattr__(self, "fps", float(self.fps))

    @property
    def num_frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def duration(self) -> float:
        """Seconds from the first frame to the last."""
        return max(self.num_frames - 1, 0) / self.fps

    def fk(self) -> tuple[np.ndarray, np.ndarray]:
        """World rotations (T, J, 4) and world positions (T, J, 3) of every frame."""
        return self.skeleton.fk(self.rotations, self.root_positions, self.local_translations())

    def local_translations(self) -> np.ndarray | None:
        """Per-frame local translations with the root's filled in, or None when they are the rest offsets."""
        if self.translations is None:
            return None
        tr = self.translations.copy()
        tr[:, 0] = self.root_positions
        return tr

    def slice(self, start: int, stop: int | None = None) -> "Motion":
        """Frames ``start:stop``."""
        sl = np.s_[start:stop]
        return replace(self, rotations=self.rotations[sl], root_positions=self.root_positions[sl],
                       translations=None if self.translations is None else self.translations[sl])

    def resample(self, fps: float) -> "Motion":
        """The clip at another frame rate: slerp for rotations, linear for translations.

        The first frame is kept; the last output frame is the last one that fits in the clip's duration.
        """
        return resample(self, fps)

    @classmethod
    def rest(cls, skeleton: Skeleton, num_frames: int = 1, fps: float = 30.0, name: str = "rest") -> "Motion":
        """A clip that holds the rest pose."""
        rot = np.broadcast_to(skeleton.rest_rotations, (num_frames, skeleton.num_joints, 4)).copy()
        pos = np.broadcast_to(skeleton.rest_offsets[0], (num_frames, 3)).copy()
        return cls(skeleton, rot, pos, fps, None, name)


def sample_times(num_frames: int, fps_in: float, fps_out: float) -> np.ndarray:
    """Fractional source-frame indices of an ``fps_out`` resampling of ``num_frames`` frames. (T_out,)"""
    if num_frames <= 1:
        return np.zeros(max(num_frames, 0))
    duration = (num_frames - 1) / fps_in
    limits.check("max_duration", duration, f"the clip lasts {duration:.6g} s")
    span = duration * fps_out
    limits.check("max_frames", span + 1, f"the clip resampled to {fps_out:g} fps has {span + 1:.6g} frames")
    count = int(np.floor(span + 1e-9)) + 1
    return np.minimum(np.arange(count) * (fps_in / fps_out), num_frames - 1)


def interpolate_frames(values: np.ndarray, times: np.ndarray, rotations: bool) -> np.ndarray:
    """Sample per-frame ``values`` (T, ...) at fractional frame indices ``times`` (T_out,).

    Rotations (last axis 4) use slerp, anything else linear interpolation.
    """
    t = np.asarray(times, dtype=np.float64)
    i0 = np.clip(np.floor(t).astype(np.int64), 0, max(values.shape[0] - 1, 0))
    i1 = np.minimum(i0 + 1, values.shape[0] - 1)
    w = (t - i0).reshape((-1,) + (1,) * (values.ndim - 1))
    a, b = values[i0], values[i1]
    if rotations:
        return quat.slerp(a, b, w)
    return (1.0 - w) * a + w * b


def resample(motion: Motion, fps: float) -> Motion:
    """See :meth:`Motion.resample`."""
    if not (np.isfinite(fps) and fps > 0):
        raise InvalidDataError(f"target fps must be positive, got {fps}")
    if abs(fps - motion.fps) < 1e-9 * max(fps, 1.0):
        return motion
    if abs(fps - motion.fps) < 1e-5 * fps:
        # Files that store 1/30 s as 0.0333333 read as 30.00003 fps: relabel rather than resample.
        return replace(motion, fps=float(fps))
    t = sample_times(motion.num_frames, motion.fps, fps)
    limits.check("max_frame_joints", len(t) * motion.skeleton.num_joints,
                 f"the clip resampled to {fps:g} fps has {len(t)} frames x {motion.skeleton.num_joints} joints")
    rot = interpolate_frames(motion.rotations, t, rotations=True)
    pos = interpolate_frames(motion.root_positions, t, rotations=False)
    tr = None if motion.translations is None else interpolate_frames(motion.translations, t, rotations=False)
    return Motion(motion.skeleton, rot, pos, fps, tr, motion.name)


def remove_joints(motion: Motion, names: list[str] | tuple[str, ...], end_sites: bool = False) -> Motion:
    """The clip on a poorer skeleton without ``names`` (the root cannot go).

    Kept joints keep their world rotations exactly; a joint whose parent was removed hangs from its nearest
    kept ancestor with the rest offset between them, so its position moves by what the removed joints'
    rotations moved it. This is how a poorer source skeleton (protocol P1) is made from a richer clip.
    A clip that animates translations keeps them: a joint under a kept parent keeps its own, and a re-parented
    joint's is the chain's translations composed through the removed joints' rest rotations (its rest offset
    when nothing is animated), so only the removed joints' rotations are lost.
    With ``end_sites``, a removed joint whose parent is kept and whose whole subtree goes leaves an end site
    at its rest offset, as a BVH leaf keeps an ``End Site``: the kept joint's bone still has its tip.
    """
    sk = motion.skeleton
    drop = set(names)
    unknown = drop - set(sk.names)
    if unknown:
        raise InvalidDataError(f"cannot remove joints the skeleton does not have: {sorted(unknown)[:5]}")
    if sk.names[0] in drop:
        raise InvalidDataError("cannot remove the root joint")
    keep = [j for j, n in enumerate(sk.names) if n not in drop]
    new_index = {j: i for i, j in enumerate(keep)}
    kept = np.zeros(sk.num_joints, dtype=bool)
    kept[keep] = True
    parents = [-1 if p < 0 else new_index[int(p)] for p in sk.nearest_ancestor(kept, include_self=False)[keep]]
    rest_rot, rest_pos = sk.rest_pose
    offsets = np.empty((len(keep), 3))
    rest_local = np.empty((len(keep), 4))
    for i, j in enumerate(keep):
        p = parents[i]
        if p < 0:
            offsets[i], rest_local[i] = sk.rest_offsets[j], sk.rest_rotations[j]
        else:
            k = keep[p]
            offsets[i] = quat.rotate(quat.conj(rest_rot[k]), rest_pos[j] - rest_pos[k])
            rest_local[i] = quat.mul(quat.conj(rest_rot[k]), rest_rot[j])
    ends = [(new_index[p], o) for p, o in zip(sk.end_site_parents, sk.end_site_offsets) if p in new_index]
    if end_sites:
        any_kept_below = (sk.ancestor_matrix & kept).any(axis=1)  # the joint or a descendant is kept
        ends += [(new_index[int(sk.parents[j])], sk.rest_offsets[j]) for j in range(1, sk.num_joints)
                 if not kept[j] and kept[sk.parents[j]] and not any_kept_below[j]]
    new_sk = Skeleton(tuple(sk.names[j] for j in keep), parents, offsets, rest_local,
                      [e[0] for e in ends], np.array([e[1] for e in ends]).reshape(-1, 3))
    world, _ = motion.fk()
    kw = world[:, keep]
    local = kw.copy()
    par = np.array(parents)
    has = par >= 0
    local[:, has] = quat.mul(quat.conj(kw[:, par[has]]), kw[:, has])
    translations = None
    if motion.translations is not None:
        # Dropping them would move every kept joint whose translation is animated (UE's pelvis under a still
        # root, FBX bones whose curves differ from the bind offsets) and make P1's poorer source differ from
        # its truth in more than the removed joints.
        given = motion.translations
        translations = np.empty((motion.num_frames, len(keep), 3))
        for i, j in enumerate(keep):
            t = given[:, j]
            r = int(sk.parents[j])
            while r >= 0 and not kept[r]:
                t = given[:, r] + quat.rotate(sk.rest_rotations[r], t)
                r = int(sk.parents[r])
            translations[:, i] = t
    return Motion(new_sk, quat.standardize(local), motion.root_positions.copy(), motion.fps, translations,
                  motion.name)
