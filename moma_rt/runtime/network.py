"""The network stage: a whole clip through the model in overlapping windows, streamed in batches.

Windows of the model's W frames overlap by half; their inputs are made ``batch_size`` windows at a time, go
through onnxruntime and are cross-faded into the output buffer as they come back, so memory holds one batch
of windows plus the output (and the caller's input), whatever the clip's length.
"""

from __future__ import annotations

import numpy as np

from .. import features, quat
from ..features import WindowPlan
from .session import ModelSession

FINISH_BLOCK = 1024  # frames per block when the cross-faded output is normalised and the heading restored


def predict_slot_rotations(session: ModelSession, slot_rotations: np.ndarray, observed: np.ndarray,
                           target_static: np.ndarray, *, keep_observed: bool = True, batch_size: int = 16,
                           hop: int | None = None) -> np.ndarray:
    """Canonical per-slot rotations of the target for every frame.

    Args:
        session: the model.
        slot_rotations: canonical source rotations at the model's frame rate (absent slots filled). (T, S, 4)
        observed: slots the source has, (S,) bool, or per frame (T, S) bool (masked reconstruction).
        target_static: the target's static token. (S, 4)
        keep_observed: observed slots keep their input rotation; the network fills the others.
        batch_size: windows per onnxruntime call.
        hop: frames between window starts (default half a window).

    Returns:
        (T, S, 4) float64 unit quaternions, heading restored.
    """
    t, s = slot_rotations.shape[:2]
    hips = session.info.slots.index("hips")
    observed = np.asarray(observed, dtype=bool)
    # The heading per frame is small (T, 4); the heading-free inputs are made per batch of windows, so no
    # clip-long copy of the inputs exists besides the caller's. Same values as features.network_input.
    yaw = features.heading(slot_rotations[:, hips])
    plan = WindowPlan.for_clip(t, session.window, hop)
    length = plan.length
    static = np.broadcast_to(target_static.astype(np.float32), (batch_size, s, 4))
    acc = np.zeros((t, s, 4))
    weights = plan.weights()
    offsets = np.arange(length)
    for first in range(0, len(plan.starts), batch_size):
        starts = plan.starts[first:first + batch_size]
        idx = starts[:, None] + offsets[None]
        frames = idx.ravel()
        seen = observed if observed.ndim == 1 else observed[frames]
        rot, mask, _ = features.network_input(slot_rotations[frames], seen, hips)
        out = session.run(rot.reshape(idx.shape + (s, 4)), mask.reshape(idx.shape + (s,)), static[: len(starts)])
        for i, start in enumerate(starts):
            seg = out[i].astype(np.float64)
            sl = slice(int(start), int(start) + length)
            sign = np.where(np.sum(acc[sl] * seg, axis=-1, keepdims=True) < 0, -1.0, 1.0)
            acc[sl] += sign * seg * weights[first + i, :, None, None]
    # Finish in place, a block of frames at a time (every step is per frame).
    for a in range(0, t, FINISH_BLOCK):
        sl = slice(a, a + FINISH_BLOCK)
        pred = quat.normalize(acc[sl])
        if keep_observed:
            given = features.remove_heading(slot_rotations[sl], yaw[sl])
            keep = np.broadcast_to(observed if observed.ndim == 1 else observed[sl], given.shape[:2])
            pred[keep] = given[keep]
        acc[sl] = features.add_heading(pred, yaw[sl])
    return acc
