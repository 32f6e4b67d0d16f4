"""Batched quaternion maths in numpy.

The one convention, stated once: a quaternion is ``(w, x, y, z)`` in the last axis, unit norm, Hamilton
product, rotating column vectors actively: ``rotate(q, v) = q * (0, v) * conj(q)``. Composition reads
right to left like matrices: ``mul(a, b)`` applies ``b`` first, then ``a``. Every function broadcasts over
leading axes, written ``...`` in the shapes below. Angles are radians unless a name says ``_deg``.

The glTF order ``(x, y, z, w)`` is converted at the I/O boundary only (:func:`from_xyzw`, :func:`to_xyzw`).
"""

from __future__ import annotations

import numpy as np

from .vectors import cross, unit

_AXES = {"X": 0, "Y": 1, "Z": 2}


def identity(shape: tuple[int, ...] = (), dtype=np.float64) -> np.ndarray:
    """Identity quaternions of shape ``shape + (4,)``."""
    q = np.zeros(tuple(shape) + (4,), dtype=dtype)
    q[..., 0] = 1.0
    return q


def mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (apply ``b``, then ``a``). (..., 4) x (..., 4) -> (..., 4)."""
    a, b = np.asarray(a), np.asarray(b)
    # Components by indexing, not np.moveaxis: the per-call overhead counts in the collision stage's FK.
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def conj(q: np.ndarray) -> np.ndarray:
    """Conjugate, which is the inverse of a unit quaternion. (..., 4) -> (..., 4)."""
    q = np.asarray(q)
    return q * np.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype if q.dtype.kind == "f" else np.float64)


inverse = conj


def normalize(q: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Unit quaternions; a zero quaternion becomes the identity. (..., 4) -> (..., 4)."""
    q = np.asarray(q, dtype=np.float64 if np.asarray(q).dtype.kind != "f" else np.asarray(q).dtype)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    out = q / np.maximum(n, eps)
    bad = n[..., 0] < eps
    if np.any(bad):
        out = out.copy()
        out[bad] = identity((), out.dtype)
    return out


def standardize(q: np.ndarray) -> np.ndarray:
    """The same rotations with ``w >= 0`` (q and -q are the same rotation). (..., 4) -> (..., 4)."""
    q = np.asarray(q)
    return np.where(q[..., :1] < 0, -q, q)


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v`` (..., 3) by unit quaternions ``q`` (..., 4) -> (..., 3)."""
    q = np.asarray(q)
    v = np.asarray(v)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * cross(u, v)
    return v + w * t + cross(u, t)


def to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of unit quaternions. (..., 4) -> (..., 3, 3)."""
    w, x, y, z = np.moveaxis(np.asarray(q), -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = np.stack(
        [
            1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
            2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
            2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
        ],
        axis=-1,
    )
    return m.reshape(m.shape[:-1] + (3, 3))


def from_matrix(m: np.ndarray) -> np.ndarray:
    """Unit quaternions (w >= 0) of rotation matrices. (..., 3, 3) -> (..., 4).

    Shepperd's method: pick the largest of the four squared components to stay well conditioned.
    """
    m = np.asarray(m, dtype=np.float64)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    cand = np.stack([trace, m00, m11, m22], axis=-1)
    choice = np.argmax(cand, axis=-1)
    q = np.empty(m.shape[:-2] + (4,))
    # Each branch computes all four components from the chosen pivot.
    s0 = np.sqrt(np.maximum(1.0 + trace, 1e-300)) * 2
    b0 = np.stack([0.25 * s0, (m[..., 2, 1] - m[..., 1, 2]) / s0, (m[..., 0, 2] - m[..., 2, 0]) / s0,
                   (m[..., 1, 0] - m[..., 0, 1]) / s0], axis=-1)
    s1 = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-300)) * 2
    b1 = np.stack([(m[..., 2, 1] - m[..., 1, 2]) / s1, 0.25 * s1, (m[..., 0, 1] + m[..., 1, 0]) / s1,
                   (m[..., 0, 2] + m[..., 2, 0]) / s1], axis=-1)
    s2 = np.sqrt(np.maximum(1.0 + m11 - m00 - m22, 1e-300)) * 2
    b2 = np.stack([(m[..., 0, 2] - m[..., 2, 0]) / s2, (m[..., 0, 1] + m[..., 1, 0]) / s2, 0.25 * s2,
                   (m[..., 1, 2] + m[..., 2, 1]) / s2], axis=-1)
    s3 = np.sqrt(np.maximum(1.0 + m22 - m00 - m11, 1e-300)) * 2
    b3 = np.stack([(m[..., 1, 0] - m[..., 0, 1]) / s3, (m[..., 0, 2] + m[..., 2, 0]) / s3,
                   (m[..., 1, 2] + m[..., 2, 1]) / s3, 0.25 * s3], axis=-1)
    q = np.where((choice == 0)[..., None], b0, q)
    q = np.where((choice == 1)[..., None], b1, q)
    q = np.where((choice == 2)[..., None], b2, q)
    q = np.where((choice == 3)[..., None], b3, q)
    return standardize(normalize(q))


def from_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation by ``angle`` (...) about unit ``axis`` (..., 3) -> (..., 4)."""
    axis = np.asarray(axis, dtype=np.float64)
    half = 0.5 * np.asarray(angle, dtype=np.float64)[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * axis], axis=-1)


def from_rotvec(rv: np.ndarray) -> np.ndarray:
    """Quaternions of rotation vectors (axis times angle). (..., 3) -> (..., 4)."""
    rv = np.asarray(rv, dtype=np.float64)
    angle = np.linalg.norm(rv, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(a/2)/a, with its Taylor series near zero.
    small = angle < 1e-6
    k = np.where(small, 0.5 - angle**2 / 48.0, np.sin(half) / np.where(small, 1.0, angle))
    return np.concatenate([np.cos(half), k * rv], axis=-1)


def to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (angle in [0, pi]) of unit quaternions. (..., 4) -> (..., 3)."""
    q = standardize(np.asarray(q, dtype=np.float64))
    w = np.clip(q[..., :1], -1.0, 1.0)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-8
    k = np.where(small, 2.0 / np.maximum(w, 1e-12), angle / np.where(small, 1.0, s))
    return k * q[..., 1:]


def angle(q: np.ndarray) -> np.ndarray:
    """Rotation angle in [0, pi] of unit quaternions. (..., 4) -> (...)."""
    q = np.asarray(q)
    return 2.0 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(q[..., 0]))


def _axis_quat(axis_index: int, angle_rad: np.ndarray) -> np.ndarray:
    half = 0.5 * np.asarray(angle_rad, dtype=np.float64)
    q = np.zeros(half.shape + (4,))
    q[..., 0] = np.cos(half)
    q[..., 1 + axis_index] = np.sin(half)
    return q


def _parse_order(order: str) -> tuple[int, int, int]:
    order = order.upper()
    if len(order) != 3 or set(order) != {"X", "Y", "Z"}:
        raise ValueError(f"Euler order must be a permutation of 'XYZ', got {order!r}")
    return tuple(_AXES[c] for c in order)  # type: ignore[return-value]


def from_euler(angles: np.ndarray, order: str, degrees: bool = False) -> np.ndarray:
    """Quaternions from Euler angles in a BVH channel order.

    ``order`` lists the axes as the channels do, e.g. ``"ZXY"``, and ``angles[..., k]`` is the angle about
    ``order[k]``. The rotation is ``R = R_order[0] @ R_order[1] @ R_order[2]`` (the BVH reading: the last
    channel is applied to the vector first). (..., 3) -> (..., 4).
    """
    axes = _parse_order(order)
    a = np.asarray(angles, dtype=np.float64)
    if degrees:
        a = np.deg2rad(a)
    q = _axis_quat(axes[0], a[..., 0])
    q = mul(q, _axis_quat(axes[1], a[..., 1]))
    return mul(q, _axis_quat(axes[2], a[..., 2]))


def to_euler(q: np.ndarray, order: str, degrees: bool = False) -> np.ndarray:
    """Euler angles in a BVH channel order, the inverse of :func:`from_euler`. (..., 4) -> (..., 3).

    The middle angle lies in [-pi/2, pi/2]. At gimbal lock the last angle is set to zero.
    """
    i, j, k = _parse_order(order)
    r = to_matrix(normalize(q))
    # Parity of the permutation: +1 for the cyclic orders XYZ, YZX, ZXY.
    s = 1.0 if (j - i) % 3 == 1 else -1.0
    sb = np.clip(s * r[..., i, k], -1.0, 1.0)
    beta = np.arcsin(sb)
    alpha = np.arctan2(-s * r[..., j, k], r[..., k, k])
    gamma = np.arctan2(-s * r[..., i, j], r[..., i, i])
    locked = np.abs(sb) > 1.0 - 1e-9
    if np.any(locked):
        # gamma := 0, then R_i(alpha) = R @ R_j(beta)^T; read alpha in the plane of axis i.
        m = r @ np.swapaxes(to_matrix(_axis_quat(j, beta)), -1, -2)
        i1, i2 = (i + 1) % 3, (i + 2) % 3
        alpha_l = np.arctan2(m[..., i2, i1], m[..., i1, i1])
        alpha = np.where(locked, alpha_l, alpha)
        gamma = np.where(locked, 0.0, gamma)
    out = np.stack([alpha, beta, gamma], axis=-1)
    return np.rad2deg(out) if degrees else out


def continuity_signs(q: np.ndarray) -> np.ndarray:
    """Signs (+1 or -1) that put each track of ``q`` in one hemisphere along axis 0 (time): frame t's sign
    flips when ``q[t]`` and ``q[t-1]`` point into opposite hemispheres, so ``q * signs[..., None]`` has
    ``dot(q'[t], q'[t-1]) >= 0`` throughout; the first frame keeps its sign. (T, ..., 4) -> (T, ...)"""
    q = np.asarray(q)
    if len(q) < 2:
        return np.ones(q.shape[:-1])
    flips = np.sum(q[1:] * q[:-1], axis=-1) < 0
    return np.concatenate([np.ones((1,) + flips.shape[1:]), np.cumprod(np.where(flips, -1.0, 1.0), axis=0)])


def continuous(q: np.ndarray) -> np.ndarray:
    """``q`` with its signs flipped so consecutive frames (axis 0) stay in one hemisphere: the same rotations,
    a track without sign jumps (for interpolation and filtering). (T, ..., 4) -> (T, ..., 4)"""
    q = np.asarray(q)
    return q * continuity_signs(q)[..., None]


def slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """Spherical interpolation along the shortest arc; ``t`` broadcasts against (...). -> (..., 4)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if t.ndim and t.shape[-1:] != (1,):
        t = t[..., None]
    elif t.ndim == 0:
        t = t.reshape(1)
    d = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(d < 0, -b, b)
    d = np.abs(d)
    near = d > 0.9995
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    sin_t = np.sin(theta)
    safe = np.where(near, 1.0, sin_t)
    wa = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    wb = np.where(near, t, np.sin(t * theta) / safe)
    return normalize(wa * a + wb * b)


def between(u: np.ndarray, v: np.ndarray, fallback_axis: np.ndarray | None = None) -> np.ndarray:
    """Smallest rotation taking direction ``u`` to direction ``v``. (..., 3) x (..., 3) -> (..., 4).

    For opposite directions the rotation is a half turn about ``fallback_axis`` (made perpendicular to
    ``u``) or, without one, about any axis perpendicular to ``u``.
    """
    u = unit(np.asarray(u, dtype=np.float64))
    v = unit(np.asarray(v, dtype=np.float64))
    u, v = np.broadcast_arrays(u, v)
    d = np.sum(u * v, axis=-1, keepdims=True)
    q = np.concatenate([1.0 + d, np.cross(u, v)], axis=-1)
    opposite = d[..., 0] < -1.0 + 1e-9
    if np.any(opposite):
        if fallback_axis is None:
            trial = np.where(np.abs(u[..., :1]) < 0.9, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
        else:
            trial = np.broadcast_to(np.asarray(fallback_axis, dtype=np.float64), u.shape)
        axis = trial - np.sum(trial * u, axis=-1, keepdims=True) * u
        n = np.linalg.norm(axis, axis=-1, keepdims=True)
        alt = np.cross(u, np.array([0.0, 0.0, 1.0]))
        axis = np.where(n > 1e-6, axis / np.maximum(n, 1e-12), unit(alt + 1e-12))
        half_turn = np.concatenate([np.zeros(u.shape[:-1] + (1,)), axis], axis=-1)
        q = np.where(opposite[..., None], half_turn, q)
    return normalize(q)


def align_frames(primary_from: np.ndarray, secondary_from: np.ndarray,
                 primary_to: np.ndarray, secondary_to: np.ndarray) -> np.ndarray:
    """Rotation taking ``primary_from`` exactly onto ``primary_to`` and ``secondary_from`` as close as it
    can onto ``secondary_to`` (each secondary is first made perpendicular to its primary).
    All (..., 3) -> (..., 4). A secondary parallel to its primary degrades to :func:`between`.
    """
    def frame(p, s):
        p = unit(p)
        s = s - np.sum(s * p, axis=-1, keepdims=True) * p
        s = unit(s)
        return np.stack([p, s, np.cross(p, s)], axis=-1)  # columns

    pf, sf = np.asarray(primary_from, float), np.asarray(secondary_from, float)
    pt, st = np.asarray(primary_to, float), np.asarray(secondary_to, float)
    pf, sf, pt, st = np.broadcast_arrays(pf, sf, pt, st)
    perp_f = np.linalg.norm(sf - np.sum(sf * unit(pf), -1, keepdims=True) * unit(pf), axis=-1)
    perp_t = np.linalg.norm(st - np.sum(st * unit(pt), -1, keepdims=True) * unit(pt), axis=-1)
    m = frame(pt, st) @ np.swapaxes(frame(pf, sf), -1, -2)
    q = from_matrix(m)
    degenerate = (perp_f < 1e-6) | (perp_t < 1e-6)
    if np.any(degenerate):
        q = np.where(degenerate[..., None], between(pf, pt), q)
    return q


def from_xyzw(q: np.ndarray) -> np.ndarray:
    """glTF ``(x, y, z, w)`` to our ``(w, x, y, z)``. (..., 4) -> (..., 4)."""
    q = np.asarray(q)
    return np.concatenate([q[..., 3:4], q[..., :3]], axis=-1)


def to_xyzw(q: np.ndarray) -> np.ndarray:
    """Our ``(w, x, y, z)`` to glTF ``(x, y, z, w)``. (..., 4) -> (..., 4)."""
    q = np.asarray(q)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)

