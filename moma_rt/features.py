"""What the network sees and says, in numpy: shared by training (moma_rt.export) and the runtime.

Per frame and slot the network exchanges the slot's canonical rotation (``moma_rt.canonical``) with the
character's heading taken out: ``q' = yaw(t)^-1 * q``, where ``yaw(t)`` turns +Z onto the hips' facing
direction in the ground plane. A clip walking north and one walking east then look the same to the model,
which a small model trained on a CPU cannot afford to learn twice. The heading is put back afterwards.

Windows of ``W`` frames overlap by ``W - hop``; :meth:`WindowPlan.weights` ramps each over its overlaps and
:mod:`moma_rt.runtime.network` cross-fades the windows with them (sign-aligned, normalised).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import quat
from .canonical import CanonicalRig
from .slots import SlotSet

_Y = np.array([0.0, 1.0, 0.0])
_Z = np.array([0.0, 0.0, 1.0])


def heading(hips_rotations: np.ndarray) -> np.ndarray:
    """Yaw about +Y of the hips' facing (+Z of the canonical hips rotated into the world). (T, 4) -> (T, 4)

    A hips lying face down or up (no horizontal facing) falls back to its up axis tipped forward.
    """
    fwd = quat.rotate(hips_rotations, _Z)
    alt = quat.rotate(hips_rotations, _Y)
    horizontal = np.hypot(fwd[:, 0], fwd[:, 2])
    use_alt = horizontal < 1e-3
    if np.any(use_alt):
        # Facing straight up or down: the up vector's horizontal part points the other way of the face.
        flip = np.where(fwd[:, 1:2] > 0, -1.0, 1.0)
        fwd = np.where(use_alt[:, None], flip * alt, fwd)
    angle = np.arctan2(fwd[:, 0], fwd[:, 2])
    return quat.from_axis_angle(np.broadcast_to(_Y, fwd.shape), angle)


def remove_heading(slot_rotations: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """``yaw^-1 * q`` per frame, with w >= 0. (T, S, 4), (T, 4) -> (T, S, 4)"""
    return quat.standardize(quat.mul(quat.conj(yaw)[:, None], slot_rotations))


def add_heading(slot_rotations: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """``yaw * q`` per frame. (T, S, 4), (T, 4) -> (T, S, 4)"""
    return quat.mul(yaw[:, None], slot_rotations)


def network_input(slot_rotations: np.ndarray, observed: np.ndarray, hips_index: int = 0
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Heading-free rotations with unobserved slots zeroed, the source mask, and the heading.

    Args:
        slot_rotations: canonical per-slot rotations of the source. (T, S, 4)
        observed: slots the source observes. (S,) or (T, S) bool

    Returns:
        rotations (T, S, 4) float32, source_mask (T, S) float32, yaw (T, 4) float64.
    """
    yaw = heading(slot_rotations[:, hips_index])
    rot = remove_heading(slot_rotations, yaw)
    mask = np.broadcast_to(np.asarray(observed, dtype=bool), rot.shape[:2])
    rot = np.where(mask[..., None], rot, 0.0).astype(np.float32)
    return rot, mask.astype(np.float32), yaw


def target_static(rig: CanonicalRig) -> np.ndarray:
    """The target's static token for the network. (S, 4) float32"""
    return rig.static_token().astype(np.float32)


@dataclass(frozen=True)
class WindowPlan:
    """How a clip of ``num_frames`` frames is cut into windows of ``window`` frames.

    Attributes:
        starts: first frame of each window. (N,)
        window: frames per window.
        hop: frames between window starts (``window // 2`` for half overlap).
    """

    starts: np.ndarray
    window: int
    hop: int
    num_frames: int

    @classmethod
    def for_clip(cls, num_frames: int, window: int, hop: int | None = None) -> "WindowPlan":
        hop = hop or max(1, window // 2)
        if num_frames <= window:
            starts = np.zeros(1, dtype=np.int64)
        else:
            starts = np.arange(0, num_frames - window + 1, hop, dtype=np.int64)
            if starts[-1] + window < num_frames:
                starts = np.append(starts, num_frames - window)
        return cls(starts, window, hop, num_frames)

    @property
    def length(self) -> int:
        """Frames in each window (shorter than ``window`` only for a clip shorter than one window)."""
        return min(self.window, self.num_frames)

    def weights(self) -> np.ndarray:
        """Per window and frame, a blend weight ramping up and down over the overlaps. (N, L)

        Interior windows are tents with flat tops; the clip's first and last frames have one window only.
        """
        n, length = len(self.starts), self.length
        f = np.arange(length) + 0.5
        ramp = max(length - self.hop, 1)
        up = np.minimum(1.0, f / ramp)
        down = np.minimum(1.0, (length - f) / ramp)
        w = np.repeat(np.minimum(up, down)[None], n, axis=0)
        if n == 1:
            return np.ones((1, length))
        w[0] = down
        w[-1] = up
        return w


def mirror_slots(slots: SlotSet) -> np.ndarray:
    """Index of each slot's left/right mirror (itself for central slots). (S,) int"""
    idx = np.arange(slots.num_slots)
    for i, n in enumerate(slots.names):
        if n.endswith("_l"):
            idx[i] = slots.index(n[:-2] + "_r")
        elif n.endswith("_r"):
            idx[i] = slots.index(n[:-2] + "_l")
    return idx


def mirror_rotations(rotations: np.ndarray, mirror: np.ndarray) -> np.ndarray:
    """Mirror canonical rotations across the body's sagittal (YZ) plane and swap sides. (..., S, 4)"""
    m = rotations[..., mirror, :] * np.array([1.0, 1.0, -1.0, -1.0], dtype=rotations.dtype)
    return m
