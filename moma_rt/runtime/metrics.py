"""Evaluation metrics of retargeted motion (definitions: docs/design.md, "Metrics"). numpy only.

Every length is divided by the character's height, so numbers compare across characters.

- :func:`mse`: mean over frames and joints of ``|| (p - p_root) - (p_ref - p_ref_root) ||^2 / height^2``.
- :func:`fie`: per frame, the percentage of faces in at least one penalised colliding pair, averaged over
  frames.
- :func:`sce`: ``MSE * FIE`` (FIE in percent).
- :func:`jitter`: mean joint jerk of a motion divided by that of another (the input): 1 means unchanged.
- :func:`foot_skate`: mean horizontal foot speed, in heights per second, over frames where the foot is in
  contact with the ground.
"""

from __future__ import annotations

import numpy as np

from ..errors import InvalidDataError
from ..motion import Motion


def _positions(x) -> np.ndarray:
    """World joint positions (T, J, 3) of a Motion, or the array itself."""
    if isinstance(x, Motion):
        return x.fk()[1]
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[-1] != 3:
        raise InvalidDataError(f"expected a Motion or (T, J, 3) joint positions, got shape {arr.shape}")
    return arr


def _height(motion_or_positions, height: float | None) -> float:
    if height is not None:
        return float(height)
    if isinstance(motion_or_positions, Motion):
        return motion_or_positions.skeleton.height()
    raise InvalidDataError("height is needed when positions are given as arrays")


def mse(prediction, reference, height: float | None = None, joints=None) -> float:
    """Root-aligned, height-normalised mean squared joint position error.

    ``mean_{t, j} || (p[t, j] - p[t, 0]) - (r[t, j] - r[t, 0]) ||^2 / height^2``

    Args:
        prediction, reference: Motions on skeletons with the same joints, or (T, J, 3) world positions
            (joint 0 the root).
        height: the character's height; default the prediction skeleton's rest height.
        joints: joint indices to average over; default all.

    Returns:
        the error, in heights squared.
    """
    p = _positions(prediction)
    r = _positions(reference)
    if p.shape != r.shape:
        raise InvalidDataError(f"prediction {p.shape} and reference {r.shape} differ in shape")
    h = _height(prediction, height)
    d = (p - p[:, :1]) - (r - r[:, :1])
    if joints is not None:
        d = d[:, np.asarray(joints)]
    return float(np.mean(np.sum(d * d, axis=-1)) / (h * h))


def fie_per_frame(motion: Motion, character, model=None, **model_options) -> np.ndarray:
    """FIE of every frame, in percent: faces in at least one penalised colliding pair over all faces. (T,)

    Args:
        motion: the clip on ``character``.
        character: a skinned Character.
        model: a :class:`moma_rt.runtime.collision.CollisionModel` (built from ``model_options`` when None),
            which says which pairs are penalised.
    """
    from .collision.detect import CollisionModel
    from .collision.report import frame_collisions

    if model is None:
        model = CollisionModel(character, **model_options)
    return frame_collisions(model, character, motion)[1]


def fie(motion: Motion, character, model=None, **model_options) -> float:
    """Mean over frames of :func:`fie_per_frame`, in percent."""
    return float(np.mean(fie_per_frame(motion, character, model, **model_options)))


def sce(mse_value: float, fie_value: float) -> float:
    """The shape-aware combined error: ``MSE * FIE`` (FIE in percent, MSE in heights squared)."""
    return float(mse_value) * float(fie_value)


def mean_jerk(positions: np.ndarray, fps: float) -> float:
    """Mean norm of the third time derivative of joint positions (units per second^3). (T, J, 3), T >= 4"""
    p = np.asarray(positions, dtype=np.float64)
    if p.shape[0] < 4:
        raise InvalidDataError(f"jerk needs at least 4 frames, got {p.shape[0]}")
    j = np.diff(p, n=3, axis=0) * fps ** 3
    return float(np.mean(np.linalg.norm(j, axis=-1)))


def jitter(output, reference, fps: float | None = None) -> float:
    """Jerk ratio: mean joint jerk of ``output`` over that of ``reference`` (the unoptimised input).

    Args:
        output, reference: Motions, or (T, J, 3) positions (then ``fps`` is needed; it cancels in the ratio
            but keeps the intermediate values meaningful).

    Returns:
        the ratio; 1.0 means as smooth as the input, above 1 means jitter was added.
    """
    rate = fps if fps is not None else (output.fps if isinstance(output, Motion) else 1.0)
    base = mean_jerk(_positions(reference), rate)
    if base == 0.0:
        return 1.0 if mean_jerk(_positions(output), rate) == 0.0 else float("inf")
    return mean_jerk(_positions(output), rate) / base


def foot_joints(skeleton) -> np.ndarray:
    """Default feet (:meth:`Skeleton.foot_joints <moma_rt.skeleton.Skeleton.foot_joints>`). (k,)"""
    return skeleton.foot_joints()


def foot_skate(motion, height: float | None = None, feet=None, contact_height: float = 0.03,
               fps: float | None = None, up_axis: int = 1) -> float:
    """Mean horizontal speed of the feet while they touch the ground, in heights per second.

    A foot touches the ground in a frame when its height above its lowest position in the clip is below
    ``contact_height * height``; the speed between frames t and t+1 counts when both touch.

    Args:
        motion: a Motion, or (T, J, 3) positions (then ``height``, ``feet`` and ``fps`` are needed).
        height: the character's height; default the skeleton's.
        feet: foot joint indices; default :func:`foot_joints`.
        contact_height: contact threshold, a fraction of the height.
        fps: frame rate; default the motion's.
        up_axis: the vertical axis (1, Y up).

    Returns:
        the mean speed, or 0.0 when no foot is ever in contact.
    """
    p = _positions(motion)
    h = _height(motion, height)
    if feet is None:
        if not isinstance(motion, Motion):
            raise InvalidDataError("feet are needed when positions are given as arrays")
        feet = foot_joints(motion.skeleton)
    rate = fps if fps is not None else (motion.fps if isinstance(motion, Motion) else None)
    if rate is None:
        raise InvalidDataError("fps is needed when positions are given as arrays")
    feet = np.asarray(feet, dtype=np.int64)
    if feet.size == 0 or p.shape[0] < 2:
        return 0.0
    f = p[:, feet] / h
    up = f[..., up_axis]
    contact = (up - up.min(axis=0, keepdims=True)) < contact_height
    both = contact[1:] & contact[:-1]
    horizontal = [a for a in range(3) if a != up_axis]
    step = np.linalg.norm(np.diff(f[..., horizontal], axis=0), axis=-1) * rate
    if not np.any(both):
        return 0.0
    return float(np.mean(step[both]))
