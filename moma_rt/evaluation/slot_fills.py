"""Slot-space fills of absent or masked slots: the baselines P1 and P2 compare MoMa with."""

from __future__ import annotations


import numpy as np

from .. import features, quat
from ..fills import heuristic_fill
from ..skeleton import nearest_ancestor


def nearest_parent_fill(slot_rotations: np.ndarray, present: np.ndarray, slots) -> np.ndarray:
    """Absent slots copy the local rotation (relative to the parent slot, canonical frame) of their nearest
    present ancestor on the same chain (``index2`` from ``index1``, ``spine1`` from ``spine``); with no such
    ancestor they hold their canonical rest relative to the parent. (T, S, 4), (S,) bool -> (T, S, 4)"""
    out = np.array(slot_rotations, dtype=np.float64, copy=True)
    parents = slots.parents
    ident = quat.identity((out.shape[0],))
    chains = np.array(slots.chains)
    # Per chain, each slot's nearest present ancestor on that chain (strictly above it).
    present = np.asarray(present, dtype=bool)
    above = {c: nearest_ancestor(parents, present & (chains == c), include_self=False) for c in set(slots.chains)}
    for s in range(slots.num_slots):
        p = int(parents[s])
        if present[s] or p < 0:
            continue
        a = int(above[slots.chains[s]][s])
        if a >= 0 and parents[a] >= 0:
            local = quat.mul(quat.conj(out[:, parents[a]]), out[:, a])
        else:
            local = ident
        out[:, s] = quat.mul(out[:, p], local)
    return out


def mean_pose_fill(slot_rotations: np.ndarray, masked: np.ndarray, slots, mean_local: np.ndarray) -> np.ndarray:
    """Masked slots hold the training data's mean local rotation relative to their parent slot (after the
    parent's own fill). (T, S, 4), (T, S) bool, (S, 4) -> (T, S, 4)"""
    out = np.array(slot_rotations, dtype=np.float64, copy=True)
    for s in range(slots.num_slots):
        p = int(slots.parents[s])
        m = masked[:, s]
        if p >= 0 and np.any(m):
            out[m, s] = quat.mul(out[m, p], mean_local[s])
    return out


def model_input_fill(slot_rotations: np.ndarray, masked: np.ndarray, slots, mean_local: np.ndarray | None,
                     hips: int, coupling=None) -> np.ndarray:
    """What a contract-2 model receives for masked slots (``moma_rt.fills.heuristic_fill``: temporal
    interpolation, then between / nearest-parent / mean pose along the chain), heading handled as the
    runtime does. (T, S, 4), (T, S) bool -> (T, S, 4)"""
    yaw = features.heading(slot_rotations[:, hips])
    q = features.remove_heading(slot_rotations, yaw)
    return features.add_heading(heuristic_fill(q, ~masked, slots, mean_local, coupling), yaw)


def rest_pose_fill(slot_rotations: np.ndarray, masked: np.ndarray, slots) -> np.ndarray:
    """Masked slots hold their canonical rest relative to their parent slot (world rotation = the parent's,
    after the parent's own fill). (T, S, 4), (T, S) bool -> (T, S, 4)"""
    out = np.array(slot_rotations, dtype=np.float64, copy=True)
    for s in range(slots.num_slots):
        p = int(slots.parents[s])
        m = masked[:, s]
        if p >= 0 and np.any(m):
            out[m, s] = out[m, p]
    return out


def temporal_fill(slot_rotations: np.ndarray, masked: np.ndarray, hips: int) -> np.ndarray:
    """Masked slots slerp between the nearest earlier and later frames where they are observed, in the
    heading-free canonical frame; one side only: that frame's rotation; never observed: left as given.
    (T, S, 4), (T, S) bool -> (T, S, 4)"""
    yaw = features.heading(slot_rotations[:, hips])
    q = features.remove_heading(slot_rotations, yaw)
    out = q.copy()
    t = q.shape[0]
    frames = np.arange(t)
    for s in range(q.shape[1]):
        m = masked[:, s]
        if not np.any(m):
            continue
        seen = np.flatnonzero(~m)
        if seen.size == 0:
            continue
        at = frames[m]
        k = np.searchsorted(seen, at)
        prev = seen[np.clip(k - 1, 0, seen.size - 1)]
        nxt = seen[np.clip(k, 0, seen.size - 1)]
        prev = np.where(k == 0, nxt, prev)
        nxt = np.where(k == seen.size, prev, nxt)
        span = np.maximum(nxt - prev, 1)
        w = np.clip((at - prev) / span, 0.0, 1.0)[:, None]
        out[at, s] = quat.slerp(q[prev, s], q[nxt, s], w)
    return features.add_heading(out, yaw)


def random_masks(t: int, maskable: np.ndarray, count: int, num_slots: int, seed) -> np.ndarray:
    """Per frame, ``count`` slots drawn without replacement from ``maskable``. -> (T, S) bool"""
    rng = np.random.default_rng(seed)
    order = np.argsort(rng.random((t, maskable.size)), axis=1)[:, :count]
    masked = np.zeros((t, num_slots), dtype=bool)
    masked[np.arange(t)[:, None], maskable[order]] = True
    return masked
