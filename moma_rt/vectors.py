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
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), dtype=np.result_type(a, b, np.float16))
    out[..., 0] = ay * bz - az * by
    out[..., 1] = az * bx - ax * bz
    out[..., 2] = ax * by - ay * bx
    return out


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot products over the last axis. (..., n), (..., n) -> (...,)"""
    return np.einsum("...i,...i->...", a, b)


def unit(v: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """``v`` divided by its length, a length under ``eps`` counting as ``eps`` (so zero stays zero). (..., n)"""
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), eps)
