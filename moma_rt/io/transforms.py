"""4x4 transform matrices, batched: TRS compose and decompose, polar rotation, rigid parts and inverses.

The file formats (glTF, FBX) give transforms as matrices with scale, sometimes shear; the skeleton is rigid.
Rotations come back as quaternions (w, x, y, z).
"""

from __future__ import annotations

import numpy as np

from .. import quat


def trs_matrix(t: np.ndarray, r: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Local matrices ``T * R * S``. (..., 3), (..., 4) wxyz, (..., 3) -> (..., 4, 4)"""
    shape = np.broadcast_shapes(t.shape[:-1], r.shape[:-1], s.shape[:-1])
    m = np.zeros(shape + (4, 4))
    m[..., :3, :3] = quat.to_matrix(r) * s[..., None, :]
    m[..., :3, 3] = t
    m[..., 3, 3] = 1.0
    return m


def polar_rotation(m: np.ndarray) -> np.ndarray:
    """Nearest proper rotation to each 3x3: the rotation of its polar decomposition. (..., 3, 3) -> (..., 3, 3)

    For the usual ``R @ diag(s)`` with positive scales the polar rotation is the matrix with normalised
    columns, which is cheap; only sheared or mirrored matrices take the SVD. A mirroring matrix gets the
    rotation of its mirror image through the axis of least stretch, so the result is always proper.
    """
    m = np.asarray(m, dtype=np.float64)
    c = np.moveaxis(m, -1, 0)  # the three columns, each (..., 3)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = c / np.linalg.norm(c, axis=-1, keepdims=True)
    dots = [np.sum(c[i] * c[k], axis=-1) for i, k in ((0, 1), (0, 2), (1, 2))]
    det = np.sum(c[0] * np.cross(c[1], c[2]), axis=-1)
    with np.errstate(invalid="ignore"):
        fine = (np.abs(dots[0]) < 1e-10) & (np.abs(dots[1]) < 1e-10) & (np.abs(dots[2]) < 1e-10) & (det > 0)
    out = np.moveaxis(c, 0, -1)
    if np.all(fine):
        return out
    out = np.where(fine[..., None, None], out, 0.0)
    out[~fine] = _svd_polar(m[~fine])
    return out


def _svd_polar(m: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


def rigid(m: np.ndarray) -> np.ndarray:
    """The rigid part of 4x4 transforms: polar rotation and the same translation. (..., 4, 4)"""
    out = np.zeros(m.shape)
    out[..., :3, :3] = polar_rotation(m[..., :3, :3])
    out[..., :3, 3] = m[..., :3, 3]
    out[..., 3, 3] = 1.0
    return out


def rigid_inverse(g: np.ndarray) -> np.ndarray:
    """Inverse of rigid 4x4 transforms. (..., 4, 4)"""
    out = np.zeros(g.shape)
    rt = np.swapaxes(g[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, g[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def decompose(m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Translation (..., 3), rotation wxyz (..., 4) and scale (..., 3) of 4x4 matrices ``T R S``.

    The rotation is the polar one; the scale is the diagonal of ``R^T M`` (exact without shear).
    """
    r = polar_rotation(m[..., :3, :3])
    stretch = np.swapaxes(r, -1, -2) @ m[..., :3, :3]
    scale = np.diagonal(stretch, axis1=-2, axis2=-1).copy()
    return m[..., :3, 3].copy(), quat.from_matrix(r), scale
