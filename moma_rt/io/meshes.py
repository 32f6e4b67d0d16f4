"""Skinned mesh parts merged into one mesh: what the glTF and FBX readers share."""

from __future__ import annotations

import numpy as np


def merge_skinned_parts(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]):
    """Concatenate (vertices (V, 3), faces (F, 3) or flat, skin joints (V, K), skin weights (V, K)) parts.

    Faces are offset to the merged vertex numbering; parts with fewer influences per vertex are padded
    (joints repeat their last entry with weight 0). Returns the merged four arrays, or None for no parts.
    """
    if not parts:
        return None
    k = max(p[2].shape[1] for p in parts)
    verts, faces, joints, weights, base = [], [], [], [], 0
    for v, f, sj, sw in parts:
        pad = k - sj.shape[1]
        verts.append(v)
        faces.append(f + base)
        joints.append(np.pad(sj, ((0, 0), (0, pad)), mode="edge") if pad else sj)
        weights.append(np.pad(sw, ((0, 0), (0, pad))) if pad else sw)
        base += len(v)
    return (np.concatenate(verts), np.concatenate(faces).reshape(-1, 3), np.concatenate(joints),
            np.concatenate(weights))
