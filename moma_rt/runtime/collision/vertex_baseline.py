"""The vertex-based penalty: the baseline the paper argues against, behind the optimizer's interface.

No face grouping and no cones: every vertex near another part is penalised by how far it lies behind the
nearest face of the other parts (by centroid distance, among the faces whose boxes overlap the vertex's
faces, chosen anew at every evaluation):

    rho(v) = (max(0, -h) / sigma)^2,   h = (v - c_f) . n_f,   f the nearest such face

summed over vertices and divided by the number of vertices. The candidate (vertex, face) set is held fixed
within a solve and re-made at each re-detection, like the face variant's pair set; the choice of the
nearest face is piecewise constant, so the gradient is exact almost everywhere.
"""

from __future__ import annotations

import numpy as np

from .detect import CollisionModel
from .penalty import _dot, _scatter, receiver_backward, receiver_frames


class VertexPlan:
    """Index bookkeeping of one fixed set of (vertex, candidate face) combinations.

    Attributes:
        vertex_ids: mesh vertices involved (the penalised ones and the faces' corners). (S,)
        num_pairs: combinations.
    """

    def __init__(self, faces: np.ndarray, combos: np.ndarray) -> None:
        combos = np.asarray(combos, dtype=np.int64).reshape(-1, 2)
        combos = combos[np.lexsort((combos[:, 1], combos[:, 0]))]
        recv_faces, recv_local = np.unique(combos[:, 1], return_inverse=True)
        corners = np.asarray(faces)[recv_faces]
        self.vertex_ids, local = np.unique(np.concatenate([combos[:, 0], corners.ravel()]),
                                           return_inverse=True)
        n = combos.shape[0]
        self.eval_vertex = local[:n]
        self.receiver_corners = local[n:].reshape(-1, 3)
        self.eval_receiver = recv_local.reshape(-1)
        # Combinations of one vertex are contiguous: segment starts for the nearest-face choice.
        first = np.concatenate([[True], combos[1:, 0] != combos[:-1, 0]]) if n else np.zeros(0, bool)
        self.segment_start = np.flatnonzero(first)
        self.segment_of = np.cumsum(first) - 1
        self.num_pairs = n

    def evaluate(self, x: np.ndarray, sigma: float, need_grad: bool = True) -> tuple[float, np.ndarray | None]:
        """Penalty and its gradient on the local points x (S, 3)."""
        if self.num_pairs == 0:
            return 0.0, (np.zeros_like(x) if need_grad else None)
        rc = self.receiver_corners
        a, b, c = x[rc[:, 0]], x[rc[:, 1]], x[rc[:, 2]]
        centroid = (a + b + c) / 3.0
        d = x[self.eval_vertex] - centroid[self.eval_receiver]
        dist = _dot(d, d)
        nearest = dist <= np.minimum.reduceat(dist, self.segment_start)[self.segment_of]
        # One face per vertex (ties: the first).
        pick = np.flatnonzero(nearest)
        pick = pick[np.concatenate([[True], self.segment_of[pick][1:] != self.segment_of[pick][:-1]])]
        fr = receiver_frames(a, b, c)
        r = self.eval_receiver[pick]
        vi = self.eval_vertex[pick]
        e = x[vi] - fr["centre"][r]
        n = fr["normal"][r]
        h = _dot(e, n)
        depth = np.maximum(-h, 0.0) / sigma
        value = float(np.dot(depth, depth))
        if not need_grad:
            return value, None
        g_h = -2.0 * depth / sigma                      # d rho / d h
        g_e = g_h[:, None] * n
        g_n = g_h[:, None] * e
        nrec = rc.shape[0]
        g_centre = _scatter(r, -g_e, nrec)
        g_normal = _scatter(r, g_n, nrec)
        g_a, g_b, g_c = receiver_backward(fr, g_centre, g_normal, np.zeros(nrec))
        idx = np.concatenate([vi, rc[:, 0], rc[:, 1], rc[:, 2]])
        return value, _scatter(idx, np.concatenate([g_e, g_a, g_b, g_c]), x.shape[0])


class VertexObjective:
    """The per-vertex penalty (see the module docstring) with the optimizer's objective interface."""

    def __init__(self, model: CollisionModel, sigma: float, variable: np.ndarray | None = None) -> None:
        from .optimizer import separable_joint_pairs

        self.model = model
        self.sigma = sigma
        self.separable = separable_joint_pairs(model.character.skeleton, variable)
        self.normaliser = float(model.character.num_vertices)

    def detect(self, vertices: np.ndarray) -> tuple[np.ndarray, int]:
        """(vertex, nearest face of another part) assignments (P, 2), and the colliding face pairs."""
        cand, hit = self.model.detect(vertices)
        fj = self.model.face_joint
        movable = self.separable[fj[cand[:, 0]], fj[cand[:, 1]]]
        cand, hit = cand[movable], hit[movable]
        count = int(np.count_nonzero(hit))
        if cand.shape[0] == 0:
            return np.zeros((0, 2), dtype=np.int64), count
        f = self.model.faces
        # Every corner of either face against the other face: the vertex's candidate receivers.
        v = np.concatenate([f[cand[:, 0]], f[cand[:, 1]]], axis=0).reshape(-1)
        other = np.repeat(np.concatenate([cand[:, 1], cand[:, 0]]), 3)
        combos = np.unique(np.stack([v, other], axis=-1), axis=0)
        return combos, count

    def plan(self, assignments: np.ndarray) -> VertexPlan:
        return VertexPlan(self.model.faces, assignments)

    def evaluate(self, plan: VertexPlan, points: np.ndarray, need_grad: bool = True):
        return plan.evaluate(points, self.sigma, need_grad)
