"""The network stage: a whole clip through the model in overlapping windows, streamed in batches.

Windows of the model's W frames overlap by half; their inputs are made ``batch_size`` windows at a time, go
through onnxruntime and are cross-faded into the output buffer as they come back, so memory holds one batch
of windows plus the output (and the caller's input), whatever the clip's length.

A contract-2 model (model v2) gets the heuristic fill of ``moma_rt.fills`` in its unobserved tokens: slots
the source lacks are filled per batch of windows (chain and mean-pose fill, frame by frame); per-frame masks
are interpolated over the whole clip first, which is one clip-long array more.
"""

from __future__ import annotations

import numpy as np

from .. import features, quat
from ..features import WindowPlan
from ..fills import (chain_fill, heuristic_fill, rest_under_parent, served_as_fill, served_at_rest,
                     spine_links_between, unsupported_leaves)
from .session import ModelSession

FINISH_BLOCK = 1024  # frames per block when the cross-faded output is normalised and the heading restored
# Each frame's prediction is made with little regard for the next window's, so predicted joints shake
# (jitter 3.2x the source's on P1 with model v1). One frame was enough for v1; model v2 still shook at
# 1.2-1.5x on P1 with it, and two frames bring every P1 pattern to 0.94-1.04x at the same error (docs/model.md).
SMOOTH_FRAMES = 2.0
# Test-time mirroring: each window also goes through the network mirrored left/right, and the two
# predictions are averaged (twice the network's work). Off by default; see docs/model.md.
MIRROR = False
# Fingers of a hand, the face or the tail that the source lacks entirely get the heuristic fill (the
# training data's mean pose relative to the served parent), not the network's: with nothing of them in the
# clip, its prediction was worse than the mean pose on held-out clips (P1 "no fingers", docs/model.md).
# So do the finger links, head, feet and toes the source never has, and spine1 and spine2 when it has
# neither (fills.served_as_fill): the network's were worse than the fill on training clips too; between a
# spine and neck it has, on a target with both, those two are estimated from those and the clavicles, about the
# target's rest curve (fills.served_between, fills.spine_links_between).
# A neck the source never has, between a spine2 and a head it has, is served at rest under its served parent
# (fills.served_at_rest), about the target rig's own rest (fills.rest_under_parent).
FILL_UNSUPPORTED_LEAVES = True


def predict_slot_rotations(session: ModelSession, slot_rotations: np.ndarray, observed: np.ndarray,
                           target_static: np.ndarray, *, keep_observed: bool = True, batch_size: int = 16,
                           hop: int | None = None, smooth_frames: float | None = None,
                           gaps: str = "interpolate", mirror: bool | None = None,
                           fill_leaves: bool | None = None, served_rotations: np.ndarray | None = None,
                           input_turns: np.ndarray | None = None,
                           target_rest: np.ndarray | None = None) -> np.ndarray:
    """Canonical per-slot rotations of the target for every frame.

    Args:
        session: the model.
        slot_rotations: canonical source rotations at the model's frame rate (absent slots filled). (T, S, 4)
        observed: slots the source has, (S,) bool, or per frame (T, S) bool (masked reconstruction).
        target_static: the target's static token. (S, 4)
        keep_observed: observed slots keep their input rotation; the network fills the others.
        gaps: with a per-frame ``observed`` and ``keep_observed``, how a slot the clip has in other frames is
            filled where it is missing: "interpolate" serves the temporal interpolation of the heuristic
            fill (on held-out clips the model v2 network was 1.1-2.2x worse than it there, Table 4
            per-frame), "network" serves the network's correction of it. Slots missing from every frame
            are the network's either way.
        mirror: also run every window mirrored across the sagittal plane (sides swapped) and average the
            un-mirrored prediction with the direct one (None: ``MIRROR``).
        fill_leaves: with ``keep_observed``, finger, face and tail slots of a group the source observes
            nowhere, and the other slots of ``fills.served_as_fill`` it never observes (finger links, head,
            feet, toes), are served as the heuristic fill around their served neighbours; spine1 and spine2
            it never observes, between a spine and neck it does, from those and the clavicles
            (``fills.served_between``, ``fills.spine_links_between``); and a neck it never observes (between
            an observed spine2 and head) at its rig's rest under its served parent (``fills.served_at_rest``,
            ``fills.rest_under_parent``) (None: ``FILL_UNSUPPORTED_LEAVES``).
        batch_size: windows per onnxruntime call.
        hop: frames between window starts (default half a window).
        smooth_frames: sigma, in frames, of a Gaussian over time applied to the network's output before
            observed slots are put back (0: none; None: ``SMOOTH_FRAMES``).
        served_rotations: with ``keep_observed``, what observed slots are served as, when not
            ``slot_rotations``: the source measured in frames paired with the target's
            (``canonical.paired_rig``). (T, S, 4), or None.
        input_turns: per slot, a turn the network's input takes, ``slot_rotations * input_turns``: a poorer
            source's rotations turned into the target's own frames (``canonical.frame_turns``), the frames
            the network was trained in; observed slots are still served as ``slot_rotations`` (or
            ``served_rotations``). Applied a batch of windows at a time, so the clip is not copied. (S, 4), or
            None.
        target_rest: the target's rest pose as slot rotations, in the frames served slots go out in
            (``CanonicalRig.rest_slot_rotations`` of the paired target): spine links served between the spine
            and neck, and a neck served at rest, keep the rig's rest curve (``fills.spine_links_between``,
            ``fills.rest_under_parent``). (S, 4), or None: the canonical T-pose.

    Returns:
        (T, S, 4) float64 unit quaternions, heading restored.
    """
    t, s = slot_rotations.shape[:2]
    hips = session.info.slots.index("hips")
    observed = np.asarray(observed, dtype=bool)
    if 0 < t < session.window:
        # Training fills a short clip's window by holding its last frame (export/batches.py), so the network
        # never saw a window shorter than its own; a pose or a clip under one window is served the same way.
        # Run on the window-long clip and keep the clip's own frames (P1 on a 2-frame T-pose: 52x its input's
        # error in a 2-frame window; docs/model.md, stop 28).
        frames = np.minimum(np.arange(session.window), t - 1)
        held = slot_rotations[frames]
        if observed.ndim == 2:
            observed = observed[frames]
        return predict_slot_rotations(session, held, observed, target_static, keep_observed=keep_observed,
                                      batch_size=batch_size, hop=hop, smooth_frames=smooth_frames, gaps=gaps,
                                      mirror=mirror, fill_leaves=fill_leaves,
                                      served_rotations=None if served_rotations is None
                                      else served_rotations[frames], input_turns=input_turns,
                                      target_rest=target_rest)[:t]
    def network_view(r: np.ndarray) -> np.ndarray:
        """Rotations as the network reads them: ``input_turns`` applied. (..., T, S, 4) -> (..., T, S, 4)"""
        return r if input_turns is None else quat.normalize(quat.mul(r, input_turns))

    # The heading per frame is small (T, 4); the heading-free inputs are made per batch of windows, so no
    # clip-long copy of the inputs exists besides the caller's. Same values as features.network_input.
    hips_in = slot_rotations[:, hips] if input_turns is None else \
        quat.normalize(quat.mul(slot_rotations[:, hips], input_turns[hips]))
    yaw = features.heading(hips_in)
    slots = session.info.slots
    mean_local = session.info.mean_local_array()
    coupling = session.info.coupling()
    clip_fill = None
    if session.info.fills_input and observed.ndim == 2:
        # Per-frame gaps are interpolated across the whole clip (a window alone may not see both ends).
        # float32 first, as the per-batch inputs are, so a per-frame mask that never changes gives the
        # same numbers as the slot mask.
        given = features.remove_heading(network_view(slot_rotations), yaw).astype(np.float32)
        clip_fill = heuristic_fill(np.where(observed[..., None], given, 0.0).astype(np.float32), observed, slots,
                                   mean_local, coupling).astype(np.float32)
        del given
    if gaps not in ("interpolate", "network"):
        raise ValueError(f"gaps must be 'interpolate' or 'network', not {gaps!r}")
    # Slot-frames served as the input gives them: observed ones, and interpolated gaps of slots seen elsewhere.
    served_as_input = observed
    if keep_observed and gaps == "interpolate" and clip_fill is not None:
        served_as_input = observed | observed.any(axis=0)[None]
    fill_leaves = FILL_UNSUPPORTED_LEAVES if fill_leaves is None else bool(fill_leaves)
    leaves = between_seen = hand_rest = deviation = None
    target_has = np.asarray(target_static)[:, 3] > 0
    rest = None
    if fill_leaves and keep_observed and session.info.fills_input:
        seen_anywhere = observed if observed.ndim == 1 else observed.any(axis=0)
        between_seen = seen_anywhere
        rest = served_at_rest(seen_anywhere, slots)
        rest = rest if rest.any() else None
        leaves = served_as_fill(seen_anywhere, slots, target_has)
        leaves = leaves if leaves.any() else None
        # Fingers of a hand the source has none of: the training clips' mean pose about the target's own rest.
        deviation = session.info.rest_deviation_array()
        if deviation is not None and target_rest is not None:
            fingers = unsupported_leaves(seen_anywhere, slots) & target_has & \
                np.array([k == "finger" for k in slots.kinds])
            hand_rest = fingers if fingers.any() else None
    plan = WindowPlan.for_clip(t, session.window, hop)
    length = plan.length
    static = np.broadcast_to(target_static.astype(np.float32), (batch_size, s, 4))
    mirror = MIRROR if mirror is None else bool(mirror)
    if mirror:
        sides = features.mirror_slots(slots)
        # The mirrored target: sides swapped, lateral (x) offsets negated; the presence bit stays.
        mirrored_static = np.broadcast_to((target_static[sides] * np.array([-1.0, 1.0, 1.0, 1.0]))
                                          .astype(np.float32), (batch_size, s, 4))
    acc = np.zeros((t, s, 4))
    weights = plan.weights()
    offsets = np.arange(length)
    for first in range(0, len(plan.starts), batch_size):
        starts = plan.starts[first:first + batch_size]
        # The batch's windows overlap: inputs are made once for the frames they span, then cut into windows.
        lo, hi = int(starts[0]), int(starts[-1]) + length
        local = starts[:, None] - lo + offsets[None]
        seen = observed if observed.ndim == 1 else observed[lo:hi]
        rot, mask, _ = features.network_input(network_view(slot_rotations[lo:hi]), seen, hips)
        if clip_fill is not None:
            rot = clip_fill[lo:hi]
        elif session.info.fills_input:
            # Slots absent for the whole clip: the chain and mean-pose fill, frame by frame.
            rot = heuristic_fill(rot, mask > 0, slots, mean_local, coupling).astype(np.float32)
        win_rot, win_mask = rot[local], mask[local]
        n = len(starts)
        if mirror:
            both = session.run(np.concatenate([win_rot, features.mirror_rotations(win_rot, sides)]),
                               np.concatenate([win_mask, win_mask[..., sides]]),
                               np.concatenate([static[:n], mirrored_static[:n]]))
            out, back = both[:n], features.mirror_rotations(both[n:], sides)
            out = quat.normalize(out + np.where(np.sum(out * back, axis=-1, keepdims=True) < 0, -back, back))
        else:
            out = session.run(win_rot, win_mask, static[:n])
        if keep_observed:
            # Observed slots are served as given, so the cross-fade and the smoothing of their neighbours
            # read the given rotation there too, not the network's (a model trained on the served output
            # leaves its observed outputs untrained).
            given_here = win_mask > 0 if served_as_input is observed else served_as_input[lo:hi][local]
            out = np.where(given_here[..., None], win_rot, out)
        for i, start in enumerate(starts):
            seg = out[i].astype(np.float64)
            sl = slice(int(start), int(start) + length)
            sign = np.where(np.sum(acc[sl] * seg, axis=-1, keepdims=True) < 0, -1.0, 1.0)
            acc[sl] += sign * seg * weights[first + i, :, None, None]
    # Finish in place, a block of frames at a time. The smoothing reads `halo` raw frames on each side; the
    # raw frames before the block were overwritten, so they are kept aside.
    smooth_frames = SMOOTH_FRAMES if smooth_frames is None else float(smooth_frames)
    halo = int(4.0 * smooth_frames + 0.5) if smooth_frames > 0 else 0
    before = acc[:0].copy()
    for a in range(0, t, FINISH_BLOCK):
        b = min(a + FINISH_BLOCK, t)
        sl = slice(a, b)
        if halo:
            lead = len(before)
            raw = np.concatenate([before, acc[a:min(b + halo, t)]])
            # The last `halo` raw frames before the next block (they may span several blocks).
            before = raw[:lead + b - a][-halo:].copy()
            pred = smooth_over_time(raw, smooth_frames)[lead:lead + b - a]
        else:
            pred = quat.normalize(acc[sl])
        if keep_observed:
            given = features.remove_heading((slot_rotations if served_rotations is None else served_rotations)[sl],
                                            yaw[sl])
            keep = np.broadcast_to(observed if observed.ndim == 1 else observed[sl], given.shape[:2])
            pred[keep] = given[keep]
            if served_as_input is not observed:
                gap = served_as_input[sl] & ~observed[sl]
                pred[gap] = clip_fill[sl][gap]
            if rest is not None:
                pred = rest_under_parent(pred, rest, slots, target_rest)
            if between_seen is not None:
                pred = spine_links_between(pred, between_seen, slots, target_has, target_rest)
            if leaves is not None:
                # Rule 5 (a finger the source lacks takes a neighbour's bends) only here: the network's input
                # keeps the fill it was trained on.
                pred = quat.normalize(chain_fill(pred, ~leaves, slots, mean_local, coupling, neighbour_fingers=True))
            if hand_rest is not None:
                pred = rest_under_parent(pred, hand_rest, slots, target_rest, deviation)
        acc[sl] = features.add_heading(pred, yaw[sl])
    return acc


def smooth_over_time(rotations: np.ndarray, sigma: float) -> np.ndarray:
    """Quaternion tracks averaged over neighbouring frames with a Gaussian of ``sigma`` frames, normalised.

    (T, S, 4) -> (T, S, 4). Each slot's track is first put in one hemisphere along time, so q and -q do not
    cancel; the ends repeat the first and last frame. Each output keeps the sign of its input frame, so the
    result does not depend on where a track was cut.
    """
    from scipy.ndimage import gaussian_filter1d

    q = quat.normalize(rotations)
    sign = quat.continuity_signs(q)
    out = quat.normalize(gaussian_filter1d(q * sign[..., None], sigma, axis=0, mode="nearest", truncate=4.0))
    return out * sign[..., None]
