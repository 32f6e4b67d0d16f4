"""A window's frames stacked, so that one evaluation of the window's objective is a few numpy calls for all of
its frames instead of a few for each (round 8).

Every frame of a window poses the same skeleton with the same variable joints, so the frames share the
variable tree (levels, anchors, subtrees) and differ only in their constant transforms and points. Here the
per-frame pieces of :mod:`.kinematics` are laid side by side:

- FK: the frames' local transforms as one (W, n, 4, 4) array, one batched product per tree level;
- joints: one (W, J, 3) array of anchor-frame vectors, and the frames' shared torque matrix;
- vertices: every frame's entries in one list, their anchors numbered across frames
  (``frame * (n + 1) + anchor``), with block-diagonal gather and torque matrices;
- penalty: the frames' plans in one plan over the stacked vertices (``PenaltyPlan.stack``), whose value is
  the sum of theirs.

The arithmetic is the per-frame arithmetic, in the same order within a frame; sums over frames (the
penalty's value) are taken in another order, so results agree with :class:`~.kinematics.FramePose` to
rounding (the window's gradient test checks both).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ...vectors import cross
from .kinematics import exp_and_right_jacobian
from .penalty import _offsets


def _block_diagonal(blocks: list, rows: int | None = None) -> sp.csr_matrix:
    """CSR block diagonal of sparse blocks; a block of ``rows`` by 0 where an entry is None."""
    out = [sp.csr_matrix((rows, 0)) if b is None else b for b in blocks]
    return sp.block_diag(out, format="csr")


class WindowBatch:
    """The frames of one window (:class:`~.window.FrameTerms`, in time order) set up for stacked evaluations.

    Args:
        frames: the window's frames; their poses share the skeleton and the variable joints.
        objective: the penalty (its ``evaluate`` on the stacked plan).
    """

    def __init__(self, frames, objective) -> None:
        pose = frames[0].pose
        self.objective = objective
        self.num_frames = w = len(frames)
        self.num_variable = n = pose.variable.shape[0]
        self.level_parents = pose._level_parents
        self.rel_rot = np.stack([f.pose.rel_rot for f in frames])          # (W, n, 3, 3)
        self.local_h = np.stack([f.pose._local_h for f in frames])         # (W, n, 4, 4)
        joints = frames[0].joints
        self.joint_anchor = joints.anchor                                   # (J,)
        self.joint_z = np.stack([f.joints.z for f in frames])               # (W, J, 3)
        self.joint_torque = joints.torque_matrix                            # (n, J), shared
        self.joint_weight = joints.weight                                   # (J,) ones
        with_plan = [i for i, f in enumerate(frames) if f.plan is not None]
        if not with_plan:
            self.plan = None
            return
        verts = [frames[i].verts for i in with_plan]
        self.vertex_anchor = np.concatenate([v.anchor + i * (n + 1) for i, v in zip(with_plan, verts)])
        self.vertex_z = np.concatenate([v.z for v in verts])
        self.vertex_weight = np.concatenate([v.weight for v in verts])
        sizes = [v.num_points for v in verts]
        self.vertex_point = np.concatenate([v.point + s for v, s in zip(verts, _offsets(sizes))])
        self.gather = _block_diagonal([v.gather for v in verts])
        # Torque rows of every frame (frames without pairs get empty columns).
        by_frame = {i: v.torque_matrix for i, v in zip(with_plan, verts)}
        self.vertex_torque = _block_diagonal([by_frame.get(i) for i in range(w)], rows=n)
        self.plan = type(frames[with_plan[0]].plan).stack([frames[i].plan for i in with_plan], sizes)

    def forward(self, deltas: np.ndarray) -> dict[str, np.ndarray]:
        """World rotations and positions of every frame's variable joints (and fixed anchor) under
        ``deltas`` (W, n, 3). -> ``rot`` (W, n + 1, 3, 3), ``pos`` (W, n + 1, 3), ``jac`` (W, n, 3, 3)"""
        w, n = self.num_frames, self.num_variable
        e_rot, jac = exp_and_right_jacobian(deltas.reshape(w * n, 3))
        local = self.local_h.copy()
        np.matmul(self.rel_rot, e_rot.reshape(w, n, 3, 3), out=local[:, :, :3, :3])
        h = np.empty((w, n + 1, 4, 4))
        h[:, n] = np.eye(4)
        for level, par in self.level_parents:
            h[:, level] = h[:, par] @ local[:, level]
        return dict(rot=h[:, :, :3, :3], pos=h[:, :, :3, 3], jac=jac.reshape(w, n, 3, 3))

    def joint_positions(self, state) -> np.ndarray:
        """Every frame's joint positions. -> (W, J, 3)"""
        a = self.joint_anchor
        return np.einsum("wjab,wjb->wja", state["rot"][:, a], self.joint_z) + state["pos"][:, a]

    def _torque(self, matrix, state, entry_points: np.ndarray, grad_entries: np.ndarray) -> np.ndarray:
        """World torques on each frame's variable joints from entry points and their gradients, both
        (W, E, 3) (joints) or (E, 3) (the stacked vertices). -> (W, n, 3)"""
        w, n = self.num_frames, self.num_variable
        both = np.concatenate([cross(entry_points, grad_entries), grad_entries], axis=-1)
        if both.ndim == 3:  # joints: one matrix for every frame
            summed = (matrix @ both.transpose(1, 0, 2).reshape(both.shape[1], w * 6)).reshape(n, w, 6)
            summed = summed.transpose(1, 0, 2)
        else:
            summed = (matrix @ both).reshape(w, n, 6)
        return summed[..., :3] - cross(state["pos"][:, :n], summed[..., 3:])

    def joint_torque_of(self, state, positions: np.ndarray, grad: np.ndarray) -> np.ndarray:
        """Torques from gradients on the joint positions (W, J, 3). -> (W, n, 3)"""
        return self._torque(self.joint_torque, state, positions, grad * self.joint_weight[:, None])

    def penalty(self, state, weight: float) -> tuple[float, np.ndarray]:
        """``weight`` times the frames' penalty, and its torques. -> float, (W, n, 3)"""
        w, n = self.num_frames, self.num_variable
        if self.plan is None:
            self.last_value = 0.0
            return 0.0, np.zeros((w, n, 3))
        y = self._vertex_points(state)
        xi, g_x = self.objective.evaluate(self.plan, self.gather @ y)
        self.last_value = xi
        g = np.take(weight * g_x, self.vertex_point, axis=0) * self.vertex_weight[:, None]
        return weight * xi, self._torque(self.vertex_torque, state, y, g)

    def penalty_value(self, deltas: np.ndarray) -> float:
        """The frames' penalty (unweighted) under ``deltas`` (W, n, 3), without its gradient."""
        if self.plan is None:
            return 0.0
        y = self._vertex_points(self.forward(deltas))
        return float(self.objective.evaluate(self.plan, self.gather @ y, need_grad=False)[0])

    def _vertex_points(self, state) -> np.ndarray:
        """The stacked vertex entry points of every frame with a plan, in world space. -> (E, 3)"""
        a = self.vertex_anchor
        rot = state["rot"].reshape(-1, 3, 3)
        pos = state["pos"].reshape(-1, 3)
        # np.take: row gathers 3-4x faster than rot[a] here (same values).
        return np.einsum("nij,nj->ni", np.take(rot, a, axis=0), self.vertex_z) + np.take(pos, a, axis=0)

    def delta_gradient(self, state, torque: np.ndarray) -> np.ndarray:
        """World torques (W, n, 3) to gradients on the increments (W, n, 3)."""
        n = self.num_variable
        local_t = np.einsum("wnji,wnj->wni", state["rot"][:, :n], torque)
        return np.einsum("wnji,wnj->wni", state["jac"], local_t)
