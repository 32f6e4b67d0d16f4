"""Batched 3-vector helpers in the last axis, numpy only: cross and dot products, unit vectors.

Written out per component because ``np.cross`` and ``np.dot`` carry a per-call overhead that dominates on
the small batches of the collision stage and the level-by-level FK loop. (..., 3) arrays throughout.
"""

from __future__ import annotations

import numpy as np


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross products ``a x b``. (..., 3), (..., 3) -> (..., 3), broadcast"""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    # Shape and dtype without the general routines when they are plain (most calls): they cost as much here.
    shape = a.shape if a.shape == b.shape else np.broadcast_shapes(a.shape, b.shape)
    dtype = a.dtype if a.dtype == b.dtype and a.dtype.kind == "f" else np.result_type(a, b, np.float16)
    out = np.empty(shape, dtype=dtype)
    np.subtract(ay * bz, az * by, out=out[..., 0])
    np.subtract(az * bx, ax * bz, out=out[..., 1])
    np.subtract(ax * by, ay * bx, out=out[..., 2])
    return out


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot products over the last axis. (..., n), (..., n) -> (...,)"""
    return np.einsum("...i,...i->...", a, b)


def unit(v: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """``v`` divided by its length, a length under ``eps`` counting as ``eps`` (so zero stays zero). (..., n)"""
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), eps)
