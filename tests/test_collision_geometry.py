"""The exact triangle-triangle test, against python-fcl and hand-made cases."""

from __future__ import annotations

import numpy as np
import pytest

from moma_rt.runtime.collision.geometry import face_boxes, triangles_intersect, vertex_normals


def _fcl_intersect(p: np.ndarray, q: np.ndarray) -> bool:
    fcl = pytest.importorskip("fcl")

    def obj(tri):
        m = fcl.BVHModel()
        m.beginModel(3, 1)
        m.addSubModel(np.asarray(tri, dtype=np.float64), np.array([[0, 1, 2]]))
        m.endModel()
        return fcl.CollisionObject(m)

    return fcl.collide(obj(p), obj(q), fcl.CollisionRequest(), fcl.CollisionResult()) > 0


def test_matches_fcl_on_random_triangles():
    rng = np.random.default_rng(7)
    n = 600
    p = rng.normal(size=(n, 3, 3))
    q = rng.normal(size=(n, 3, 3)) * 0.8 + 0.2
    mine = triangles_intersect(p, q)
    ref = np.array([_fcl_intersect(p[i], q[i]) for i in range(n)])
    assert 0.1 < ref.mean() < 0.9  # both outcomes are exercised
    assert np.array_equal(mine, ref)


def test_hand_made_cases():
    base = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    pierce = np.array([[0.2, 0.2, -1], [0.3, 0.2, 1], [0.2, 0.3, 1]], float)       # crosses the inside
    beside = pierce + np.array([3.0, 0, 0])                                         # crosses the plane only
    above = base + np.array([0, 0, 0.5])                                            # parallel, apart
    coplanar = base + np.array([0.2, 0.2, 0])                                       # overlapping, flat
    segment = np.array([[0.2, 0.2, -1], [0.2, 0.2, 1], [0.2, 0.2, 1]], float)      # degenerate, piercing
    flat_apart = np.array([[2, 2, 0], [3, 2, 0], [2, 3, 0]], float)                  # coplanar, apart
    cases = np.stack([pierce, beside, above, coplanar, segment, flat_apart])
    got = triangles_intersect(np.broadcast_to(base, cases.shape), cases)
    # A degenerate triangle is a segment and still pierces (the collision model drops such faces).
    assert got.tolist() == [True, False, False, False, True, False]
    # Symmetric in its two arguments.
    assert triangles_intersect(cases, np.broadcast_to(base, cases.shape)).tolist() == got.tolist()


def test_boxes_and_normals():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])  # a tetrahedron, outward winding
    lo, hi = face_boxes(v, f)
    assert np.array_equal(lo[3], [0, 0, 0]) and np.array_equal(hi[3], [1, 1, 1])
    n = vertex_normals(v, f)
    centre = v.mean(axis=0)
    assert np.all(np.einsum("ij,ij->i", n, v - centre) > 0)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
