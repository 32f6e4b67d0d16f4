"""Small generated skinned characters for tests and examples of the collision stage (no data files)."""

from __future__ import annotations

import numpy as np

from ... import quat
from ...character import Character
from ...motion import Motion
from ...skeleton import Skeleton


def capsule_chain(num_bones: int = 5, bone_length: float = 1.0, radius: float = 0.3, rings_per_bone: int = 6,
                  ring_vertices: int = 12) -> Character:
    """A closed tube around a straight chain of joints along +Y, skinned smoothly to the chain.

    Bending the chain folds the tube onto itself, which gives self-collisions between non-neighbour
    bones. Vertices blend linearly between the two joints nearest along the axis.

    Returns:
        a Character with ``num_bones + 1`` joints ("j0" root ... "jN" tip, the tip a leaf).
    """
    nj = num_bones + 1
    offsets = np.zeros((nj, 3))
    offsets[1:, 1] = bone_length
    skel = Skeleton(tuple(f"j{i}" for i in range(nj)), np.arange(-1, nj - 1), offsets)
    total = num_bones * bone_length
    heights = np.linspace(0.0, total, num_bones * rings_per_bone + 1)
    ang = np.linspace(0.0, 2.0 * np.pi, ring_vertices, endpoint=False)
    ring = np.stack([np.cos(ang) * radius, np.zeros_like(ang), np.sin(ang) * radius], axis=-1)
    body = (heights[:, None, None] * np.array([0.0, 1.0, 0.0]) + ring[None]).reshape(-1, 3)
    bottom = np.array([[0.0, -radius * 0.5, 0.0]])
    top = np.array([[0.0, total + radius * 0.5, 0.0]])
    vertices = np.concatenate([body, bottom, top], axis=0)
    nr, m = heights.shape[0], ring_vertices
    faces = []
    i = np.arange(m)
    j = (i + 1) % m
    for r in range(nr - 1):
        a, b = r * m + i, r * m + j
        c, d = (r + 1) * m + i, (r + 1) * m + j
        faces.append(np.stack([a, c, b], -1))
        faces.append(np.stack([b, c, d], -1))
    nb, nt = nr * m, nr * m + 1
    faces.append(np.stack([np.full(m, nb), i, j], -1))
    faces.append(np.stack([np.full(m, nt), (nr - 1) * m + j, (nr - 1) * m + i], -1))
    faces = np.concatenate(faces, axis=0)
    # Skin: blend between the joints below and above a vertex's height (the tip joint carries no mesh).
    y = np.clip(vertices[:, 1], 0.0, total - 1e-9)
    seg = np.minimum((y / bone_length).astype(np.int64), num_bones - 1)
    frac = y / bone_length - seg
    lower = np.clip(frac < 0.5, 0, 1)
    # Weight shifts from the bone's joint to its neighbour over the half nearest that neighbour.
    other = np.where(lower, np.maximum(seg - 1, 0), np.minimum(seg + 1, num_bones - 1))
    t = np.where(lower, 0.5 - frac, frac - 0.5)
    w_other = np.clip(t, 0.0, 0.5)
    sj = np.stack([seg, other], axis=-1)
    sw = np.stack([1.0 - w_other, w_other], axis=-1)
    same = sj[:, 0] == sj[:, 1]
    sw[same] = [1.0, 0.0]
    return Character(skel, vertices, faces, sj, sw, name="capsule_chain")


def bend_motion(character: Character, angles_deg: np.ndarray, axis=(0.0, 0.0, 1.0), fps: float = 30.0) -> Motion:
    """A clip bending every non-root joint of a chain about ``axis`` by ``angles_deg[t]`` degrees. (T,)"""
    angles = np.radians(np.asarray(angles_deg, dtype=np.float64))
    nj = character.skeleton.num_joints
    rot = np.broadcast_to(quat.identity(), (angles.shape[0], nj, 4)).copy()
    q = quat.from_axis_angle(np.asarray(axis, dtype=np.float64), angles)  # (T, 4)
    rot[:, 1:] = q[:, None]
    root = np.broadcast_to(character.skeleton.rest_offsets[0], (angles.shape[0], 3)).copy()
    return Motion(character.skeleton, rot, root, fps, None, "bend")
