"""The vertex-based penalty: the baseline the paper argues against, behind the optimizer's interface.

No face grouping and no cones: each vertex near another part is assigned, at detection, the nearest face
of the other parts (by centroid distance, among the faces whose boxes overlap the vertex's faces), and is
penalised by how far it lies behind that face's plane, fading out sideways over twice the face's
circumradius ``R`` so that a plane does not reach beyond its face:

    rho(v) = (max(0, -h) / sigma)^2 * w(s),   h = (v - c_f) . n_f,   s = |(v - c_f) - h n_f| / (2 R_f),
    w(s) = (1 - s^2)^2 for s < 1, else 0

summed over vertices and divided by the number of vertices. The assignment is held fixed within a solve
(so the objective is smooth and its gradient exact) and re-made at each re-detection, like the face
variant's pair set.
"""

from __future__ import annotations

import numpy as np

from ...vectors import dot
from .detect import CollisionModel
from .parts import separable_joint_pairs
from .penalty import _scatter, receiver_backward, receiver_frames, separable_hits, stacked_indices


class VertexPlan:
    """Index bookkeeping of one fixed (vertex, assigned face) set.

    Attributes:
        vertex_ids: mesh vertices involved (the penalised ones and the faces' corners). (S,)
        num_pairs: assignments.
    """

    def __init__(self, faces: np.ndarray, assignments: np.ndarray) -> None:
        assignments = np.asarray(assignments, dtype=np.int64).reshape(-1, 2)
        recv_faces, recv_local = np.unique(assignments[:, 1], return_inverse=True)
        corners = np.asarray(faces)[recv_faces]
        self.vertex_ids, local = np.unique(np.concatenate([assignments[:, 0], corners.ravel()]),
                                           return_inverse=True)
        n = assignments.shape[0]
        self.eval_vertex = local[:n]
        self.receiver_corners = local[n:].reshape(-1, 3)
        self.eval_receiver = recv_local.reshape(-1)
        self.num_pairs = n

    @classmethod
    def stack(cls, plans: list["VertexPlan"], sizes: list[int]) -> "VertexPlan":
        """One plan over the plans' local points laid end to end (``sizes[i]`` of plan ``i``): its value is
        the sum of theirs (for :class:`~.batch.WindowBatch`)."""
        return stacked_indices(cls.__new__(cls), plans, sizes)

    def evaluate(self, x: np.ndarray, sigma: float, need_grad: bool = True) -> tuple[float, np.ndarray | None]:
        """Penalty and its gradient on the local points x (S, 3)."""
        if self.num_pairs == 0:
            return 0.0, (np.zeros_like(x) if need_grad else None)
        rc = self.receiver_corners
        fr = receiver_frames(x[rc[:, 0]], x[rc[:, 1]], x[rc[:, 2]])
        r = self.eval_receiver
        vi = self.eval_vertex
        n = fr["normal"][r]
        radius = fr["radius"][r]
        e = x[vi] - fr["centre"][r]
        h = dot(e, n)
        rad = e - h[:, None] * n
        rl = np.sqrt(dot(rad, rad))
        s = rl / (2.0 * radius)
        near = s < 1.0
        w = np.where(near, (1.0 - s * s) ** 2, 0.0)
        depth = np.maximum(-h, 0.0) / sigma
        value = float(np.dot(depth * depth, w))
        if not need_grad:
            return value, None
        g_h = -2.0 * depth / sigma * w
        g_s = depth * depth * np.where(near, -4.0 * s * (1.0 - s * s), 0.0)
        g_rl = g_s / (2.0 * radius)
        g_radius = -g_s * s / radius
        g_rad = (g_rl / np.maximum(rl, 1e-300))[:, None] * rad
        g_h = g_h - dot(g_rad, n)
        g_e = g_rad + g_h[:, None] * n
        g_n = -h[:, None] * g_rad + g_h[:, None] * e
        nrec = rc.shape[0]
        g_centre = _scatter(r, -g_e, nrec)
        g_normal = _scatter(r, g_n, nrec)
        g_rr = np.bincount(r, weights=g_radius, minlength=nrec)
        g_a, g_b, g_c = receiver_backward(fr, g_centre, g_normal, g_rr)
        idx = np.concatenate([vi, rc[:, 0], rc[:, 1], rc[:, 2]])
        return value, _scatter(idx, np.concatenate([g_e, g_a, g_b, g_c]), x.shape[0])


class VertexObjective:
    """The per-vertex penalty (see the module docstring) with the optimizer's objective interface."""

    def __init__(self, model: CollisionModel, sigma: float, variable: np.ndarray | None = None) -> None:
        self.model = model
        self.sigma = sigma
        self.separable = separable_joint_pairs(model.character.skeleton, variable)
        self.normaliser = float(model.character.num_vertices)

    def detect(self, vertices: np.ndarray) -> tuple[np.ndarray, int, int]:
        """(vertex, nearest face of another part) assignments (P, 2), the colliding face pairs the variables
        can separate, and all penalised colliding face pairs."""
        return self.select(*self.model.detect(vertices), vertices)

    def select(self, cand: np.ndarray, hit: np.ndarray, vertices: np.ndarray) -> tuple[np.ndarray, int, int]:
        """:meth:`detect` from a detection already made (``CollisionModel.detect``'s candidates and hits)."""
        cand, hit, count, total = separable_hits(cand, hit, self.model.face_joint, self.separable)
        if cand.shape[0] == 0:
            return np.zeros((0, 2), dtype=np.int64), count, total
        f = self.model.faces
        # Every corner of either face against the other face; each vertex keeps the nearest by centroid.
        v = np.concatenate([f[cand[:, 0]], f[cand[:, 1]]], axis=0).reshape(-1)
        other = np.repeat(np.concatenate([cand[:, 1], cand[:, 0]]), 3)
        cen = (vertices[f[other, 0]] + vertices[f[other, 1]] + vertices[f[other, 2]]) / 3.0
        d = vertices[v] - cen
        order = np.lexsort((np.einsum("ni,ni->n", d, d), v))
        v, other = v[order], other[order]
        first = np.concatenate([[True], v[1:] != v[:-1]])
        return np.stack([v[first], other[first]], axis=-1), count, total

    def plan(self, assignments: np.ndarray, vertices: np.ndarray | None = None) -> VertexPlan:
        return VertexPlan(self.model.faces, assignments)

    def evaluate(self, plan: VertexPlan, points: np.ndarray, need_grad: bool = True):
        return plan.evaluate(points, self.sigma, need_grad)
