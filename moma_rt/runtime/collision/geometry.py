"""Vectorised triangle geometry for collision detection: face boxes and an exact triangle-triangle test."""

from __future__ import annotations

import numpy as np

from ...vectors import cross, dot






def face_boxes(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounding boxes of triangles. (V, 3), (F, 3) -> lo (F, 3), hi (F, 3)"""
    t = np.take(vertices, faces.reshape(-1), axis=0).reshape(-1, 3, 3)
    return t.min(axis=1), t.max(axis=1)


def face_boxes_t(vertices: np.ndarray, faces_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Face boxes component-major: (V, 3) vertices, (3, F) corner indices -> lo (3, F), hi (3, F).

    Gathering one coordinate at a time from contiguous 1-D arrays is about 2.5x faster than gathering
    (F, 3) rows (measured on Xbot, 49k faces: 1.1 ms against 2.8 ms).
    """
    xt = np.ascontiguousarray(vertices.T)
    nf = faces_t.shape[1]
    lo = np.empty((3, nf))
    hi = np.empty((3, nf))
    for c in range(3):
        a = xt[c][faces_t[0]]
        b = xt[c][faces_t[1]]
        d = xt[c][faces_t[2]]
        np.minimum(a, b, out=lo[c])
        np.minimum(lo[c], d, out=lo[c])
        np.maximum(a, b, out=hi[c])
        np.maximum(hi[c], d, out=hi[c])
    return lo, hi


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Triangle areas. (V, 3), (F, 3) -> (F,)"""
    t = vertices[faces]
    n = cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    return 0.5 * np.sqrt(dot(n, n))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (zero for vertices of degenerate faces only). -> (V, 3)"""
    t = vertices[faces]
    n = cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    out = np.zeros_like(vertices)
    for k in range(3):
        for c in range(3):
            out[:, c] += np.bincount(faces[:, k], weights=n[:, c], minlength=vertices.shape[0])
    length = np.sqrt(dot(out, out))
    return out / np.maximum(length, 1e-300)[:, None]


def _edges_pierce(p: np.ndarray, dp: np.ndarray, q: np.ndarray, nq: np.ndarray) -> np.ndarray:
    """Does an edge of triangles ``p`` cross the inside of triangles ``q``?

    Args:
        p: (N, 3, 3) corners; dp: signed distances of p's corners to q's plane (times |nq|). (N, 3)
        q: (N, 3, 3) corners; nq: q's (unnormalised) normals. (N, 3)

    Returns:
        (N,) bool
    """
    hit = np.zeros(p.shape[0], dtype=bool)
    for i, j in ((0, 1), (1, 2), (2, 0)):
        di, dj = dp[:, i], dp[:, j]
        crosses = di * dj < 0.0
        if not np.any(crosses):
            continue
        t = di / np.where(crosses, di - dj, 1.0)
        x = p[:, i] + t[:, None] * (p[:, j] - p[:, i])
        # x lies in q's plane; it is inside q when it is on the inner side of all three edges.
        inside = crosses.copy()
        for a, b in ((0, 1), (1, 2), (2, 0)):
            inside &= dot(cross(q[:, b] - q[:, a], x - q[:, a]), nq) >= 0.0
        hit |= inside
    return hit


def triangles_intersect(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Exact test whether triangle pairs intersect. (N, 3, 3), (N, 3, 3) -> (N,) bool

    Two non-coplanar triangles intersect exactly when an edge of one crosses the inside of the other (the
    ends of their intersection segment lie on edges). Each triangle is first tested against the other's
    plane, which rejects most pairs cheaply. Coplanar and degenerate pairs count as not intersecting (they
    cannot penetrate), as do pairs that only touch (measure zero).
    """
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    n = p.shape[0]
    result = np.zeros(n, dtype=bool)
    if n == 0:
        return result
    nq = cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0])
    dp = np.einsum("nkc,nc->nk", p - q[:, :1], nq)
    straddle = ~(np.all(dp > 0, axis=1) | np.all(dp < 0, axis=1))
    idx = np.flatnonzero(straddle)
    if idx.size == 0:
        return result
    # np.take: row gathers 3-4x faster than p[idx] (the same values).
    p, q, nq, dp = (np.take(a, idx, axis=0) for a in (p, q, nq, dp))
    np_ = cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    dq = np.einsum("nkc,nc->nk", q - p[:, :1], np_)
    straddle = ~(np.all(dq > 0, axis=1) | np.all(dq < 0, axis=1))
    keep = np.flatnonzero(straddle)
    p, q, nq, dp, np_, dq, idx = (np.take(a, keep, axis=0) for a in (p, q, nq, dp, np_, dq, idx))
    hit = _edges_pierce(p, dp, q, nq) | _edges_pierce(q, dq, p, np_)
    result[idx[hit]] = True
    return result
