"""Forward kinematics and linear blend skinning of one frame under rotation increments, with exact gradients.

The optimizer varies a rotation-vector increment ``delta_j`` on a few joints ("variable joints"): the local
rotation ``q_j`` of the frame becomes ``q_j * exp(delta_j)``. Every other joint moves rigidly with its
nearest variable ancestor-or-self (its *anchor*), so one frame is set up once (:class:`FramePose`) and each
evaluation only runs FK over the variable joints.

Any point that moves with the skeleton (a joint, or a skinned vertex) is a weighted sum of *entries*
``w_e * (W_a z_e + P_a)`` where ``(W_a, P_a)`` is the world rotation and position of the entry's anchor and
``z_e`` a constant vector in the anchor's frame (influences of one vertex that share an anchor are merged).
This is LBS written relative to the anchors, so it is exact, not an approximation.

Gradients: rotating variable joint ``j`` by a world axis ``omega`` moves every entry anchored in its subtree
by ``omega x (y_e - w_e P_j)``, so the world torque is
``tau_j = sum_{e in subtree(j)} y_e x g_e - P_j x sum_{e in subtree(j)} w_e g_e`` with
``y_e = w_e (W_a z_e + P_a)`` and ``g_e`` the gradient on the entry's point. The increment's gradient is then
``J_r(delta_j)^T W_j^T tau_j`` (``J_r`` the right Jacobian of SO(3)). This is the ancestor-aggregated skin
weight trick of docs/design.md, kept exact for vertices whose influences straddle a subtree boundary.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ... import quat
from ...skeleton import Skeleton
from ...vectors import cross




def exp_and_right_jacobian(delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation matrices exp(delta) and right Jacobians J_r(delta) of rotation vectors. (N, 3) -> 2 x (N, 3, 3)

    ``exp(delta + d) ~= exp(delta) exp(J_r(delta) d)``. With ``K = [delta]x`` and ``K^2 = d d^T - t^2 I``:
    ``exp = (1 - b t^2) I + a K + b d d^T`` and ``J_r = (1 - c t^2) I - b K + c d d^T``.
    """
    theta2 = np.einsum("ni,ni->n", delta, delta)
    theta = np.sqrt(theta2)
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    sin, cos = np.sin(safe), np.cos(safe)
    # Taylor series near zero keep both maps smooth at the identity.
    a = np.where(small, 1.0 - theta2 / 6.0, sin / safe)                              # sin t / t
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - cos) / (safe * safe))            # (1 - cos t) / t^2
    c = np.where(small, 1.0 / 6.0 - theta2 / 120.0, (safe - sin) / (safe ** 3))      # (t - sin t) / t^3
    n = delta.shape[0]
    k = np.zeros((n, 9))
    k[:, 1], k[:, 2], k[:, 5] = -delta[:, 2], delta[:, 1], -delta[:, 0]
    k[:, 3], k[:, 6], k[:, 7] = delta[:, 2], -delta[:, 1], delta[:, 0]
    k = k.reshape(n, 3, 3)
    outer = delta[:, :, None] * delta[:, None, :]
    eye = np.eye(3)
    rot = (1.0 - b * theta2)[:, None, None] * eye + a[:, None, None] * k + b[:, None, None] * outer
    jac = (1.0 - c * theta2)[:, None, None] * eye - b[:, None, None] * k + c[:, None, None] * outer
    return rot, jac


class FramePose:
    """One frame of a motion, set up for evaluations under increments on ``variable`` joints.

    Args:
        skeleton: the character's skeleton (lengths as given; scale ``scale`` is applied to positions).
        local_rotations: the frame's local rotations. (J, 4)
        root_position: (3,)
        offsets: the frame's local translations, or None for the rest offsets. (J, 3)
        variable: variable joint indices, ascending. (n,)
        scale: multiplies all positions (1 / height in the optimizer).
        base_world: the frame's FK (world rotations (J, 4), positions (J, 3), unscaled) when the caller
            has it already; computed otherwise.
    """

    def __init__(self, skeleton: Skeleton, local_rotations: np.ndarray, root_position: np.ndarray,
                 offsets: np.ndarray | None, variable: np.ndarray, scale: float = 1.0,
                 base_world: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        self.skeleton = skeleton
        self.local_rotations = np.asarray(local_rotations, dtype=np.float64)
        self.variable = np.asarray(variable, dtype=np.int64)
        nj = skeleton.num_joints
        nv = self.variable.shape[0]
        if base_world is None:
            wr, wp = skeleton.fk(self.local_rotations, np.asarray(root_position) * 1.0, offsets)
        else:
            wr, wp = base_world
        self.base_rot = quat.to_matrix(wr)        # (J, 3, 3)
        self.base_pos = wp * scale                # (J, 3)
        self.scale = scale
        slot = np.full(nj, -1, dtype=np.int64)
        slot[self.variable] = np.arange(nv)
        parents = skeleton.parents
        # anchor[k]: slot of the nearest variable ancestor-or-self of k, or nv ("fixed": identity, origin).
        anchor = skeleton.inherit(slot, slot >= 0, default=nv)
        self.anchor = anchor
        var_parent = np.array([anchor[parents[j]] if parents[j] >= 0 else nv for j in self.variable],
                              dtype=np.int64)
        self.var_parent = var_parent
        # Constant relative transforms of each variable joint (before its increment) in its variable
        # parent's frame; for joints without one, the base world transform itself.
        w_ext, p_ext = self._extended(self.base_rot[self.variable], self.base_pos[self.variable])
        wpar = w_ext[var_parent]
        self.rel_rot = np.einsum("nji,njk->nik", wpar, self.base_rot[self.variable])
        self.rel_pos = np.einsum("nji,nj->ni", wpar, self.base_pos[self.variable] - p_ext[var_parent])
        # Levels of the variable tree, so FK is one vectorised step per level.
        depth = np.zeros(nv, dtype=np.int64)
        for i in range(nv):
            depth[i] = 0 if var_parent[i] == nv else depth[var_parent[i]] + 1
        self.levels = [np.flatnonzero(depth == d) for d in range(int(depth.max()) + 1)] if nv else []
        # subtree[i, e]: True when variable slot i is an ancestor-or-self of slot e (extended by "fixed").
        sub = np.zeros((nv, nv + 1), dtype=bool)
        for i in range(nv):
            sub[i, i] = True
            p = var_parent[i]
            while p != nv:
                sub[p, i] = True
                p = var_parent[p]
        self.subtree = sub
        self._level_parents = [(lv, self.var_parent[lv]) for lv in self.levels]
        self._local_h = np.zeros((nv, 4, 4))
        self._local_h[:, :3, 3] = self.rel_pos
        self._local_h[:, 3, 3] = 1.0
        # Every joint relative to its anchor, for whole-skeleton transforms.
        a = anchor
        self.anchor_rot = np.einsum("nji,njk->nik", w_ext[a], self.base_rot)
        self.anchor_pos = np.einsum("nji,nj->ni", w_ext[a], self.base_pos - p_ext[a])

    @staticmethod
    def _extended(rot: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Append the "fixed" anchor (identity, origin) to per-slot transforms."""
        return (np.concatenate([rot, np.eye(3)[None]], axis=0),
                np.concatenate([pos, np.zeros((1, 3))], axis=0))

    def forward(self, delta: np.ndarray) -> dict[str, np.ndarray]:
        """World rotations and positions of the variable joints (plus the fixed anchor) under ``delta``.

        Args:
            delta: increments. (n, 3)

        Returns:
            dict with ``rot`` (n + 1, 3, 3), ``pos`` (n + 1, 3), ``jac`` (n, 3, 3).
        """
        nv = self.variable.shape[0]
        e_rot, jac = exp_and_right_jacobian(np.asarray(delta, dtype=np.float64).reshape(nv, 3))
        # Homogeneous 4x4 transforms: one matrix product per tree level.
        local = self._local_h.copy()
        np.matmul(self.rel_rot, e_rot, out=local[:, :3, :3])
        h = np.empty((nv + 1, 4, 4))
        h[nv] = np.eye(4)
        for level, par in self._level_parents:
            h[level] = h[par] @ local[level]
        rot = h[:, :3, :3]
        pos = h[:, :3, 3]
        return dict(rot=rot, pos=pos, jac=jac)

    def all_joints(self, state: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """World rotation matrices (J, 3, 3) and positions (J, 3) of every joint under the state."""
        a = self.anchor
        rot = state["rot"][a]
        return rot @ self.anchor_rot, np.einsum("nij,nj->ni", rot, self.anchor_pos) + state["pos"][a]

    def delta_gradient(self, state: dict[str, np.ndarray], torque: np.ndarray) -> np.ndarray:
        """Map world torques on the variable joints (n, 3) to gradients on the increments (n, 3)."""
        nv = self.variable.shape[0]
        local_t = np.einsum("nji,nj->ni", state["rot"][:nv], torque)
        return np.einsum("nji,nj->ni", state["jac"], local_t)

    def rotations_with(self, delta: np.ndarray) -> np.ndarray:
        """The frame's local rotations with the increments applied. (n, 3) -> (J, 4)"""
        out = self.local_rotations.copy()
        out[self.variable] = quat.mul(out[self.variable], quat.from_rotvec(np.asarray(delta).reshape(-1, 3)))
        return out

    def joint_points(self) -> "PointSet":
        """All joint positions as a :class:`PointSet`."""
        nj = self.skeleton.num_joints
        return PointSet(self, np.arange(nj), self.anchor, self.anchor_pos, np.ones(nj), nj)

    def vertex_points(self, character, vertex_ids: np.ndarray) -> "PointSet":
        """Skinned vertices of ``character`` as a :class:`PointSet` (the character's own rest-to-posed joint
        transforms, relative to the anchors).

        Args:
            character: the skinned character whose skeleton this frame poses.
            vertex_ids: the mesh vertices wanted. (S,)
        """
        vertex_ids = np.asarray(vertex_ids, dtype=np.int64)
        skin_joints, skin_weights = character.skin_joints[vertex_ids], character.skin_weights[vertex_ids]
        s, k = skin_joints.shape
        nv = self.variable.shape[0]
        jn = skin_joints.reshape(-1)
        wt = skin_weights.reshape(-1)
        keep = wt > 0
        vid = np.repeat(np.arange(s), k)[keep]
        jn, wt = jn[keep], wt[keep]
        # The influence's posed point at delta = 0, then expressed in its anchor's frame.
        m = character.joint_transforms(self.base_rot, self.base_pos, self.scale)[jn]
        y0 = np.einsum("nij,nj->ni", m[:, :, :3], character.vertices[vertex_ids][vid] * self.scale) + m[:, :, 3]
        a = self.anchor[jn]
        w_ext, p_ext = self._extended(self.base_rot[self.variable], self.base_pos[self.variable])
        z = np.einsum("nji,nj->ni", w_ext[a], y0 - p_ext[a])
        # Merge influences of one vertex that share an anchor: sum w z, sum w.
        key = vid * (nv + 1) + a
        uniq, inv = np.unique(key, return_inverse=True)
        wsum = np.bincount(inv, weights=wt)
        zsum = np.stack([np.bincount(inv, weights=wt * z[:, c]) for c in range(3)], axis=-1)
        return PointSet(self, uniq // (nv + 1), uniq % (nv + 1), zsum / wsum[:, None], wsum, s)


class PointSet:
    """Points moving with a :class:`FramePose`: ``x_p = sum_{e in p} w_e (W_{a_e} z_e + P_{a_e})``.

    Attributes:
        point: output point of each entry. (E,)
        anchor: anchor slot of each entry (n = fixed). (E,)
        z: entry vector in its anchor's frame. (E, 3)
        weight: entry weight. (E,)
        num_points: number of output points.
    """

    def __init__(self, pose: FramePose, point: np.ndarray, anchor: np.ndarray, z: np.ndarray,
                 weight: np.ndarray, num_points: int) -> None:
        self.pose = pose
        self.point = point
        self.anchor = anchor
        self.z = z
        self.weight = weight
        self.num_points = num_points
        e = point.shape[0]
        self.gather = sp.csr_matrix((weight, (point, np.arange(e))), shape=(num_points, e))
        # torque_matrix[i, e] = 1 when entry e is anchored in the subtree of variable slot i.
        mask = pose.subtree[:, anchor]  # (n, E)
        self.torque_matrix = sp.csr_matrix(mask.astype(np.float64))

    def positions(self, state: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Point positions (num_points, 3) and the unweighted entry points W_a z + P_a (E, 3)."""
        a = self.anchor
        y = np.einsum("nij,nj->ni", np.take(state["rot"], a, axis=0), self.z) + np.take(state["pos"], a, axis=0)
        return self.gather @ y, y

    def torque(self, state: dict[str, np.ndarray], entry_points: np.ndarray,
               grad_points: np.ndarray) -> np.ndarray:
        """World torques on the variable joints from gradients on the points (num_points, 3). -> (n, 3)"""
        g = grad_points[self.point] * self.weight[:, None]
        # One sparse product for both sums (its per-call cost is most of it at these sizes).
        both = self.torque_matrix @ np.concatenate([cross(entry_points, g), g], axis=1)
        nv = self.pose.variable.shape[0]
        return both[:, :3] - cross(state["pos"][:nv], both[:, 3:])
