"""Character: a skeleton with an optional skinned triangle mesh, and linear blend skinning."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from . import quat
from .errors import InvalidDataError
from .skeleton import Skeleton, _frozen


@dataclass(frozen=True, eq=False)
class Character:
    """A retargeting target (or source): skeleton, and for skinned characters a mesh.

    The mesh is stored in the skeleton's rest pose, in world coordinates, so skinning needs no inverse
    bind matrices: a vertex moves with ``world(t) * world_rest^-1`` of its joints.

    Attributes:
        skeleton: joints and rest pose.
        vertices: rest-pose vertex positions. (V, 3) float64, or None for a skeleton-only character
        faces: triangles as vertex indices. (F, 3) int64
        skin_joints: joint index of each vertex influence. (V, K) int64
        skin_weights: weight of each influence, rows sum to 1. (V, K) float64
        name: for reports.
        source_path: the file it was read from, so writers can keep its materials; None if generated.
        source_nodes: glTF node index of each joint in ``source_path``. (J,) or None
    """

    skeleton: Skeleton
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    skin_joints: np.ndarray | None = None
    skin_weights: np.ndarray | None = None
    name: str = ""
    source_path: str | None = None
    source_nodes: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if self.vertices is None:
            return
        v = np.asarray(self.vertices, dtype=np.float64)
        f = np.asarray(self.faces, dtype=np.int64)
        sj = np.asarray(self.skin_joints, dtype=np.int64)
        sw = np.asarray(self.skin_weights, dtype=np.float64)
        nv = v.shape[0]
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
            raise InvalidDataError(f"mesh must be (V, 3) vertices and (F, 3) faces, got {v.shape}, {f.shape}")
        if sj.shape != sw.shape or sj.ndim != 2 or sj.shape[0] != nv:
            raise InvalidDataError(f"skin arrays must both be (V, K) with V={nv}, got {sj.shape}, {sw.shape}")
        if f.size and (f.min() < 0 or f.max() >= nv):
            raise InvalidDataError("faces index vertices that do not exist")
        if sj.size and (sj.min() < 0 or sj.max() >= self.skeleton.num_joints):
            raise InvalidDataError("skin influences name joints that do not exist")
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(sw))):
            raise InvalidDataError("mesh holds NaN or infinite values")
        total = sw.sum(axis=1, keepdims=True)
        if np.any(total <= 0):
            raise InvalidDataError(f"{int(np.sum(total <= 0))} vertices have no skin weight")
        for name, arr in (("vertices", v), ("faces", f), ("skin_joints", sj), ("skin_weights", sw / total)):
            object.__setattr__(self, name, _frozen(arr))

    @property
    def has_mesh(self) -> bool:
        return self.vertices is not None

    @property
    def num_vertices(self) -> int:
        return 0 if self.vertices is None else int(self.vertices.shape[0])

    @property
    def num_faces(self) -> int:
        return 0 if self.faces is None else int(self.faces.shape[0])

    @cached_property
    def weight_matrix(self) -> sp.csr_matrix:
        """Skin weights as a sparse (V, J) matrix."""
        v, k = self.skin_joints.shape
        rows = np.repeat(np.arange(v), k)
        m = sp.csr_matrix((self.skin_weights.ravel(), (rows, self.skin_joints.ravel())),
                          shape=(v, self.skeleton.num_joints))
        m.sum_duplicates()
        return m

    def height(self) -> float:
        """Vertical (Y) extent of the rest mesh, or of the skeleton when there is no mesh."""
        if self.vertices is None:
            return self.skeleton.height()
        return float(np.ptp(self.vertices[:, 1]))

    def skinning_transforms(self, world_rotations: np.ndarray, world_positions: np.ndarray) -> np.ndarray:
        """Per-joint 3x4 transforms from the rest pose to the posed one. (..., J, 4), (..., J, 3) -> (..., J, 3, 4)"""
        return self.joint_transforms(quat.to_matrix(world_rotations), world_positions)

    def joint_transforms(self, world_matrices: np.ndarray, world_positions: np.ndarray,
                         scale: float = 1.0) -> np.ndarray:
        """Rest-to-posed transforms ``[W_j R_rest_j^T | p_j - W_j R_rest_j^T scale r_j]`` of every joint.

        Args:
            world_matrices: joint world rotation matrices. (..., J, 3, 3)
            world_positions: joint world positions, already multiplied by ``scale``. (..., J, 3)
            scale: multiplies every length (the rest positions here, the vertices where they are applied).

        Returns:
            (..., J, 3, 4): ``m @ [scale * v, 1]`` is a vertex of the rest mesh moved rigidly with joint j.
        """
        rest_rot_t, rest_pos = self._rest_frames
        m = np.matmul(world_matrices, rest_rot_t)
        t = world_positions - np.einsum("...ij,...j->...i", m, np.broadcast_to(rest_pos * scale, world_positions.shape))
        return np.concatenate([m, t[..., None]], axis=-1)

    @cached_property
    def _rest_frames(self) -> tuple[np.ndarray, np.ndarray]:
        """Transposed rest world rotation matrices (J, 3, 3) and rest positions (J, 3)."""
        rest_rot, rest_pos = self.skeleton.rest_pose
        return np.swapaxes(quat.to_matrix(rest_rot), -1, -2), np.asarray(rest_pos)

    @cached_property
    def _skin_operands(self) -> tuple[sp.csr_matrix, np.ndarray]:
        """The weights as (J, V) CSR and the rest vertices component-major (3, V): what :meth:`_blend` uses."""
        return self.weight_matrix.T.tocsr(), np.ascontiguousarray(np.asarray(self.vertices).T)

    def skin_frame(self, world_matrices: np.ndarray, world_positions: np.ndarray, scale: float = 1.0) -> np.ndarray:
        """Linear blend skinning of one frame from rotation matrices: the fast path of the shape stage.

        Args:
            world_matrices: joint world rotation matrices. (J, 3, 3)
            world_positions: joint world positions, already multiplied by ``scale``. (J, 3)
            scale: multiplies every length of the result (1 / height in the optimizer).

        Returns:
            posed vertices times ``scale``, (V, 3), a transposed view of a component-major (3, V) array.
        """
        m = self.joint_transforms(world_matrices, world_positions, scale)
        return self._blend(m[None], scale)[0].T

    def skin_heights(self, world_rotations: np.ndarray, world_positions: np.ndarray) -> np.ndarray:
        """The posed vertices' heights (y) only: ``skin(...)[..., 1]`` at a third of the cost.

        (T, J, 4), (T, J, 3) -> (T, V)
        """
        m = self.skinning_transforms(np.asarray(world_rotations), np.asarray(world_positions))[:, :, 1:2]
        return self._blend(m)[:, 0]

    def skin(self, world_rotations: np.ndarray, world_positions: np.ndarray) -> np.ndarray:
        """Linear blend skinning of a batch of frames.

        Args:
            world_rotations: joint world rotations. (T, J, 4) or (J, 4)
            world_positions: joint world positions. (T, J, 3) or (J, 3)

        Returns:
            Posed vertex positions, (T, V, 3) or (V, 3).
        """
        single = np.ndim(world_rotations) == 2
        wr = np.asarray(world_rotations)[None] if single else np.asarray(world_rotations)
        wp = np.asarray(world_positions)[None] if single else np.asarray(world_positions)
        out = np.ascontiguousarray(np.swapaxes(self._blend(self.skinning_transforms(wr, wp)), 1, 2))
        return out[0] if single else out

    def _blend(self, transforms: np.ndarray, scale: float = 1.0) -> np.ndarray:
        """The one linear blend skinning: rows of per-joint transforms blended by the skin weights and applied
        to the rest vertices. (T, J, R, 4) -> (T, R, V), ``sum_j w_vj (M_j[:, :3] scale v + M_j[:, 3])``"""
        if self.vertices is None:
            raise InvalidDataError(f"character {self.name!r} has no mesh to skin")
        weights_t, v = self._skin_operands
        t, j, r = transforms.shape[:3]
        # One sparse product for every frame and row: (V, J) @ (J, T*R*4), then component-major rows.
        coeff = np.moveaxis(transforms, 1, 0).reshape(j, t * r * 4)
        blended = np.asarray((weights_t.T @ coeff).T, order="C").reshape(t, r, 4, -1)
        out = blended[:, :, 0] * v[0]
        out += blended[:, :, 1] * v[1]
        out += blended[:, :, 2] * v[2]
        if scale != 1.0:
            out *= scale
        out += blended[:, :, 3]
        return out

    def dominant_joints(self) -> np.ndarray:
        """The joint with the largest skin weight for each vertex. (V,) int"""
        return self.skin_joints[np.arange(self.num_vertices), np.argmax(self.skin_weights, axis=1)]
