"""A generated demo character and walk clip, needing no data files.

:func:`demo_character` is a small humanoid (Y up, facing +Z, about 1.75 m, T-pose rest with identity rest
rotations) with Mixamo joint names without a prefix, skinned to a mesh of tapered capsules around its bones.
:func:`demo_motion` is a procedural walk whose arm swing is wide enough for the hands and forearms to pass
into the hips and belly at the swing's extremes, so the collision stage has something to fix.
Both are deterministic.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from . import quat
from .character import Character
from .motion import Motion
from .skeleton import Skeleton

# name, parent, rest world position (metres). Left is +X for a character facing +Z.
_JOINTS = [
    ("Hips", None, (0.0, 0.98, 0.0)),
    ("Spine", "Hips", (0.0, 1.08, 0.0)),
    ("Spine1", "Spine", (0.0, 1.20, 0.0)),
    ("Spine2", "Spine1", (0.0, 1.32, 0.0)),
    ("Neck", "Spine2", (0.0, 1.48, 0.0)),
    ("Head", "Neck", (0.0, 1.56, 0.0)),
    ("HeadTop_End", "Head", (0.0, 1.75, 0.0)),
]
for _side, _s in (("Left", 1.0), ("Right", -1.0)):
    _JOINTS += [
        (f"{_side}Shoulder", "Spine2", (0.04 * _s, 1.44, 0.0)),
        (f"{_side}Arm", f"{_side}Shoulder", (0.17 * _s, 1.44, 0.0)),
        (f"{_side}ForeArm", f"{_side}Arm", (0.45 * _s, 1.44, 0.0)),
        (f"{_side}Hand", f"{_side}ForeArm", (0.70 * _s, 1.44, 0.0)),
        (f"{_side}HandIndex1", f"{_side}Hand", (0.79 * _s, 1.44, 0.0)),
        (f"{_side}HandIndex2", f"{_side}HandIndex1", (0.83 * _s, 1.44, 0.0)),
    ]
for _side, _s in (("Left", 1.0), ("Right", -1.0)):
    _JOINTS += [
        (f"{_side}UpLeg", "Hips", (0.09 * _s, 0.93, 0.0)),
        (f"{_side}Leg", f"{_side}UpLeg", (0.09 * _s, 0.51, 0.0)),
        (f"{_side}Foot", f"{_side}Leg", (0.09 * _s, 0.09, -0.02)),
        (f"{_side}ToeBase", f"{_side}Foot", (0.09 * _s, 0.03, 0.10)),
        (f"{_side}Toe_End", f"{_side}ToeBase", (0.09 * _s, 0.03, 0.18)),
    ]

JOINT_NAMES = tuple(j[0] for j in _JOINTS)
_POS = {name: np.array(p) for name, _, p in _JOINTS}


def _capsule_table() -> list[tuple[str, np.ndarray, np.ndarray, float, float, int, str | None, str | None]]:
    """Body capsules: (driving joint, start, end, start radius, end radius, sides, blend-in joint at the
    start, blend-out joint at the end). Points are rest world positions."""
    p = _POS
    up = np.array([0.0, 1.0, 0.0])
    caps = [
        ("Hips", p["Hips"], p["Spine"], 0.125, 0.12, 20, None, "Spine"),
        ("Spine", p["Spine"], p["Spine1"], 0.12, 0.125, 20, "Hips", "Spine1"),
        ("Spine1", p["Spine1"], p["Spine2"], 0.125, 0.135, 20, "Spine", "Spine2"),
        ("Spine2", p["Spine2"], p["Spine2"] + 0.08 * up, 0.135, 0.12, 20, "Spine1", None),
        ("Hips", p["LeftUpLeg"], p["RightUpLeg"], 0.11, 0.11, 20, None, None),
        ("Neck", p["Neck"], p["Head"], 0.05, 0.05, 12, "Spine2", "Head"),
        ("Head", p["Head"] + np.array([0, 0.06, 0.01]), p["Head"] + np.array([0, 0.10, 0.01]), 0.09, 0.09, 20,
         "Neck", None),
    ]
    for side, s in (("Left", 1.0), ("Right", -1.0)):
        tip = p[f"{side}HandIndex2"] + np.array([0.035 * s, 0, 0])
        caps += [
            (f"{side}Shoulder", p[f"{side}Shoulder"], p[f"{side}Arm"], 0.05, 0.05, 12, "Spine2", f"{side}Arm"),
            (f"{side}Arm", p[f"{side}Arm"], p[f"{side}ForeArm"], 0.048, 0.04, 12, f"{side}Shoulder",
             f"{side}ForeArm"),
            (f"{side}ForeArm", p[f"{side}ForeArm"], p[f"{side}Hand"], 0.038, 0.03, 12, f"{side}Arm", f"{side}Hand"),
            (f"{side}Hand", p[f"{side}Hand"], p[f"{side}HandIndex1"], 0.03, 0.025, 12, f"{side}ForeArm",
             f"{side}HandIndex1"),
            (f"{side}HandIndex1", p[f"{side}HandIndex1"], p[f"{side}HandIndex2"], 0.012, 0.011, 8, f"{side}Hand",
             f"{side}HandIndex2"),
            (f"{side}HandIndex2", p[f"{side}HandIndex2"], tip, 0.011, 0.01, 8, f"{side}HandIndex1", None),
            (f"{side}UpLeg", p[f"{side}UpLeg"], p[f"{side}Leg"], 0.08, 0.055, 14, "Hips", f"{side}Leg"),
            (f"{side}Leg", p[f"{side}Leg"], p[f"{side}Foot"], 0.05, 0.04, 14, f"{side}UpLeg", f"{side}Foot"),
            (f"{side}Foot", p[f"{side}Foot"], p[f"{side}ToeBase"], 0.04, 0.035, 12, f"{side}Leg",
             f"{side}ToeBase"),
            (f"{side}ToeBase", p[f"{side}ToeBase"], p[f"{side}Toe_End"], 0.03, 0.025, 12, f"{side}Foot", None),
        ]
    return caps


BLEND = 0.25  # fraction of a capsule's length over which its weight blends with the neighbouring joint
ARM_TWIST = 90.0  # degrees of inward upper-arm rotation at the front of the swing
ELBOW_FLEX = 70.0  # extra elbow flexion at the front of the swing


def _capsule(a: np.ndarray, b: np.ndarray, r0: float, r1: float, sides: int, cap_rings: int = 3,
             body_rings: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A tapered capsule from ``a`` to ``b``: vertices (V, 3), outward faces (F, 3), and each vertex's
    position along the axis as a fraction of its length, clamped to [0, 1] (V,)."""
    axis = b - a
    length = float(np.linalg.norm(axis))
    d = axis / length
    helper = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(d, helper)
    u /= np.linalg.norm(u)
    v = np.cross(d, u)
    # Profile (axial coordinate, radius) from the start pole's first ring to the end pole's last ring.
    phi0 = np.linspace(0.0, np.pi / 2, cap_rings + 1)[1:]
    body = np.linspace(0.0, 1.0, body_rings)[1:-1]
    phi1 = np.linspace(np.pi / 2, np.pi, cap_rings + 1)[:-1]
    s = np.concatenate([-r0 * np.cos(phi0), body * length, length - r1 * np.cos(phi1)])
    rad = np.concatenate([r0 * np.sin(phi0), r0 + (r1 - r0) * body, r1 * np.sin(phi1)])
    ang = np.arange(sides) * (2 * np.pi / sides)
    ring = np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v  # (sides, 3)
    rings = a + s[:, None, None] * d + rad[:, None, None] * ring[None]  # (R, sides, 3)
    nr = len(s)
    verts = np.concatenate([(a - r0 * d)[None], rings.reshape(-1, 3), (b + r1 * d)[None]])
    along = np.clip(np.concatenate([[-r0], np.repeat(s, sides), [length + r1]]) / length, 0.0, 1.0)
    k = np.arange(sides)
    k1 = (k + 1) % sides
    first, last = 1, 1 + (nr - 1) * sides
    faces = [np.stack([np.zeros(sides, int), first + k1, first + k], axis=1)]
    for r in range(nr - 1):
        a0, b0 = 1 + r * sides + k, 1 + r * sides + k1
        a1, b1 = a0 + sides, b0 + sides
        faces += [np.stack([a0, b0, b1], axis=1), np.stack([a0, b1, a1], axis=1)]
    faces.append(np.stack([np.full(sides, len(verts) - 1), last + k, last + k1], axis=1))
    return verts, np.concatenate(faces), along


@lru_cache(maxsize=1)
def demo_character() -> Character:
    """The demo humanoid: 31 joints, about 7k triangles, smooth two-influence skin weights."""
    names = JOINT_NAMES
    index = {n: i for i, n in enumerate(names)}
    parents = np.array([-1 if p is None else index[p] for _, p, _ in _JOINTS])
    world = np.array([_POS[n] for n in names])
    offsets = world.copy()
    offsets[1:] = world[1:] - world[parents[1:]]
    skeleton = Skeleton(names, parents, offsets)
    verts, faces, joints, weights = [], [], [], []
    base = 0
    for joint, a, b, r0, r1, sides, blend_in, blend_out in _capsule_table():
        v, f, t = _capsule(a, b, r0, r1, sides)
        j = index[joint]
        # Half weight to the neighbour at the capsule's ends, fading to none BLEND of the way in.
        w_in = 0.5 * np.clip(1.0 - t / BLEND, 0.0, 1.0) if blend_in else np.zeros_like(t)
        w_out = 0.5 * np.clip((t - (1.0 - BLEND)) / BLEND, 0.0, 1.0) if blend_out else np.zeros_like(t)
        other = np.where(w_in > 0, index[blend_in] if blend_in else j, index[blend_out] if blend_out else j)
        w_other = w_in + w_out
        verts.append(v)
        faces.append(f + base)
        joints.append(np.stack([np.full(len(v), j), other], axis=1))
        weights.append(np.stack([1.0 - w_other, w_other], axis=1))
        base += len(v)
    return Character(skeleton, np.concatenate(verts), np.concatenate(faces), np.concatenate(joints),
                     np.concatenate(weights), name="demo")


def _about(axis: str, degrees: np.ndarray) -> np.ndarray:
    """Rotations about a coordinate axis. (T,) -> (T, 4)"""
    unit = {"x": [1.0, 0, 0], "y": [0, 1.0, 0], "z": [0, 0, 1.0]}[axis]
    return quat.from_axis_angle(np.array(unit), np.deg2rad(degrees))


def demo_motion(seconds: float = 4.0, fps: float = 30) -> Motion:
    """A procedural walk on :func:`demo_character`: 1 s cycles, 1.2 m/s along +Z, wide arm swing."""
    character = demo_character()
    sk = character.skeleton
    n = max(int(round(seconds * fps)), 1)
    t = np.arange(n) / fps
    phase = 2 * np.pi * t  # one gait cycle per second
    rot = quat.identity((n, sk.num_joints))
    idx = sk.index

    def put(name, q):
        rot[:, idx(name)] = q

    put("Hips", quat.mul(_about("y", 6 * np.sin(phase)), _about("z", 3 * np.cos(phase))))
    put("Spine1", _about("y", -3 * np.sin(phase)))
    put("Spine2", _about("y", -3 * np.sin(phase)))
    put("Head", _about("y", 3 * np.sin(phase)))
    for side, s, offset in (("Left", 1.0, 0.0), ("Right", -1.0, np.pi)):
        p = phase + offset
        hip = 25 * np.sin(p)  # forward flexion, degrees
        knee = 8 + 52 * np.maximum(0.0, np.cos(p)) ** 2  # bends most mid-swing
        put(f"{side}UpLeg", _about("x", -hip))
        put(f"{side}Leg", _about("x", knee))
        put(f"{side}Foot", _about("x", hip - knee + 5 * np.sin(p)))
        put(f"{side}ToeBase", _about("x", 10 * np.maximum(0.0, -np.sin(p))))
        # The arm swings against the leg of its side, lowered about 80 degrees from the T-pose. Towards the
        # front of the swing the elbow flexes and the upper arm turns inward about its own axis, so the
        # forearm and hand cross into the belly there.
        swing = -np.sin(p) * np.where(np.sin(p) < 0, 22.0, 35.0)  # degrees, forward positive
        extreme = np.abs(np.sin(p))
        front = np.maximum(0.0, -np.sin(p))
        put(f"{side}Shoulder", _about("z", -s * 4 * extreme))
        twist = _about("x", ARM_TWIST * front**2)
        put(f"{side}Arm", quat.mul(quat.mul(_about("x", -swing), _about("z", -s * (80 + 6 * extreme))), twist))
        put(f"{side}ForeArm", _about("y", -s * (20 + ELBOW_FLEX * front)))
        put(f"{side}Hand", _about("z", -s * 10 * extreme))
        put(f"{side}HandIndex1", _about("y", -s * 20 * np.ones(n)))
        put(f"{side}HandIndex2", _about("y", -s * 25 * np.ones(n)))
    root = np.stack([0.02 * np.sin(phase), sk.rest_offsets[0, 1] - 0.02 + 0.015 * np.cos(2 * phase), 1.2 * t],
                    axis=1)
    return Motion(sk, rot, root, float(fps), None, "demo_walk")


__all__ = ["demo_character", "demo_motion", "JOINT_NAMES"]
