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
        rest_rot, rest_pos = self.skeleton.rest_pose
        delta = quat.mul(world_rotations, quat.conj(rest_rot))
        m = quat.to_matrix(delta)
        t = world_positions - np.einsum("...ij,...j->...i", m, np.broadcast_to(rest_pos, world_positions.shape))
        return np.concatenate([m, t[..., None]], axis=-1)

    def skin_heights(self, world_rotations: np.ndarray, world_positions: np.ndarray) -> np.ndarray:
        """The posed vertices' heights (y) only: ``skin(...)[..., 1]`` at a third of the cost.

        (T, J, 4), (T, J, 3) -> (T, V)
        """
        return self._skin_rows(np.asarray(world_rotations), np.asarray(world_positions), slice(1, 2))[..., 0]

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
        out = self._skin_rows(wr, wp, slice(0, 3))
        return out[0] if single else out

    def _skin_rows(self, wr: np.ndarray, wp: np.ndarray, rows: slice) -> np.ndarray:
        """Coordinates ``rows`` (x, y, z) of the skinned vertices. (T, J, 4), (T, J, 3) -> (T, V, len(rows))"""
        if self.vertices is None:
            raise InvalidDataError(f"character {self.name!r} has no mesh to skin")
        m = self.skinning_transforms(wr, wp)[:, :, rows]  # (T, J, R, 4)
        t, j, r = m.shape[:3]
        # Blend the joint transforms per vertex with one sparse product: (V, J) @ (J, T*R*4).
        blended = (self.weight_matrix @ np.moveaxis(m, 1, 0).reshape(j, t * r * 4)).reshape(-1, t, r, 4)
        # Homogeneous vertices, and a contraction order numpy picks (5x faster than the default einsum).
        homogeneous = np.concatenate([self.vertices, np.ones((len(self.vertices), 1))], axis=1)
        return np.einsum("vtij,vj->tvi", blended, homogeneous, optimize=True)

    def dominant_joints(self) -> np.ndarray:
        """The joint with the largest skin weight for each vertex. (V,) int"""
        return self.skin_joints[np.arange(self.num_vertices), np.argmax(self.skin_weights, axis=1)]
