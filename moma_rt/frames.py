"""World frames: detect a file's up axis from its skeleton and rotate a motion into moma-rt's Y-up frame."""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np

from . import quat
from .motion import Motion
from .skeleton import Skeleton

AXIS_VECTORS = {
    "x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0),
    "y": (0.0, 1.0, 0.0), "-y": (0.0, -1.0, 0.0),
    "z": (0.0, 0.0, 1.0), "-z": (0.0, 0.0, -1.0),
}

_LOW = re.compile(r"foot|toe|ankle|heel", re.IGNORECASE)
_HIGH = re.compile(r"head|neck|spine|chest|hip|pelvis", re.IGNORECASE)


def detect_up_axis(names: tuple[str, ...] | list[str], world_positions: np.ndarray) -> str:
    """The signed axis ("y", "z", "-x", ...) that points up in a posed or rest skeleton.

    Up is taken from the feet to the hips, spine and head (found by name), which holds for bipeds and
    quadrupeds alike; averaged over frames so a rest pose that is not a standing pose (Bandai's zero pose
    lies along X) does not mislead it. Without such names, from the lowest-indexed leaf to the root.

    Args:
        names: joint names. (J,)
        world_positions: joint positions, (T, J, 3) or (J, 3).
    """
    p = np.asarray(world_positions, dtype=np.float64).reshape(-1, len(names), 3)
    low = [i for i, n in enumerate(names) if _LOW.search(n)]
    high = [i for i, n in enumerate(names) if _HIGH.search(n) and not _LOW.search(n)]
    if low and high:
        v = (p[:, high].mean(axis=1) - p[:, low].mean(axis=1)).mean(axis=0)
    else:
        v = (p[:, 0] - p.mean(axis=1)).mean(axis=0)
        if np.linalg.norm(v) < 1e-9:
            return "y"
    k = int(np.argmax(np.abs(v)))
    return ("-" if v[k] < 0 else "") + "xyz"[k]


def up_to_y_rotation(axis: str) -> np.ndarray:
    """The quarter-turn rotation taking ``axis`` to +Y (about X or Z, so a Z-up file keeps its facing). (4,)"""
    a = axis.lower()
    if a not in AXIS_VECTORS:
        raise ValueError(f"unknown axis {axis!r}; use one of {sorted(AXIS_VECTORS)}")
    fallback = np.array([1.0, 0.0, 0.0]) if a in ("-y",) else None
    return quat.between(np.array(AXIS_VECTORS[a]), np.array([0.0, 1.0, 0.0]), fallback)


def rotate_world(motion: Motion, rotation: np.ndarray) -> Motion:
    """Rotate a whole clip (and its skeleton's rest root) by a world rotation. (4,)"""
    rotation = np.asarray(rotation, dtype=np.float64)
    sk = motion.skeleton
    offsets = sk.rest_offsets.copy()
    offsets[0] = quat.rotate(rotation, offsets[0])
    rest_rot = sk.rest_rotations.copy()
    rest_rot[0] = quat.mul(rotation, rest_rot[0])
    new_sk = Skeleton(sk.names, sk.parents, offsets, rest_rot, sk.end_site_parents, sk.end_site_offsets)
    rot = motion.rotations.copy()
    rot[:, 0] = quat.mul(rotation, rot[:, 0])
    pos = quat.rotate(rotation, motion.root_positions)
    return replace(motion, skeleton=new_sk, rotations=rot, root_positions=pos)


def to_y_up(motion: Motion, up_axis: str = "auto") -> Motion:
    """``motion`` rotated so its up axis is +Y. ``up_axis`` is "auto" (detected) or a signed axis."""
    axis = up_axis.lower()
    if axis == "auto":
        if motion.num_frames:
            step = max(1, motion.num_frames // 64)
            tr = motion.local_translations()
            _, wp = motion.skeleton.fk(motion.rotations[::step], motion.root_positions[::step],
                                       None if tr is None else tr[::step])
        else:
            wp = motion.skeleton.rest_pose[1]
        axis = detect_up_axis(motion.skeleton.names, wp)
    if axis == "y":
        return motion
    return rotate_world(motion, up_to_y_rotation(axis))
