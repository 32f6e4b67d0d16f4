"""Heuristic fills of the slots a source does not observe: what a user could write in an afternoon, and what
the network starts from.

Slot rotations here are canonical and heading-free (``moma_rt.features``), shaped ``(..., T, S, 4)`` with
any leading batch axes; ``observed`` is ``(..., T, S)`` (or anything that broadcasts to it).

- :func:`temporal_fill`: a slot observed in some frames is slerped between its nearest observed frames
  before and after (one side only: that frame held). Mocap cleanup: per-frame gaps.
- :func:`chain_fill`: a slot never observed lies between its parent and the next observed slot down its
  chain (``spine1`` between ``spine`` and ``spine2``); at a chain's end it takes, relative to its parent
  slot, the local rotation of its nearest observed ancestor on the same chain (``index3`` from ``index2``:
  the "nearest-parent" fill); with nothing on its chain it takes ``fallback_local`` (the rest pose,
  identity, or the training data's mean local rotation of that slot, :func:`mean_local_rotations`).
  A finger link under a seen link of its finger can instead follow a fitted coupling
  (:func:`fit_finger_coupling`: the training data's linear relation between the links' bends).
- :func:`heuristic_fill`: the two in that order; every slot comes out a unit quaternion.

The network (model v2, ``moma_rt.export.model``) receives this fill for the unobserved tokens and predicts a
residual rotation on top of it, so an untrained network returns the fill itself.
"""

from __future__ import annotations


import itertools

import numpy as np

from . import quat
from .slots import SlotSet

# Rule 2 of chain_fill on fingers: how much of the parent link's bend a copied finger link takes, from the
# mean pose (0) to the parent's own bend (1). Measured in docs/model.md ("The fill of missing links"); the
# spine keeps the whole bend (1), which measured better there.
FINGER_BEND_SHARE = 0.5
# Rule 1 of chain_fill with a mean pose: how far a missing link lies from its parent's estimate (0) toward
# its child's (1). Chosen on training windows (docs/model.md, "A mean-corrected between").
BETWEEN_CHILD_SHARE = 0.7
# Per-slot overrides of that share. Empty for the shipped model, whose network learned its corrections on
# the common share: stop 27 fitted one per slot on training clips (benchmarks/fit_between_shares.py; a
# clavicle 0.4, a forearm 1.0, ...) with one slot missing at a time; on whole-clip Table 4 they helped one
# training sample's fill (8 slots 0.84 -> 0.64x the mean pose) and hurt another's, and the network's output
# on them was level or worse (docs/model.md, stop 27).
BETWEEN_CHILD_SHARES: dict[str, float] = {}


# Ridge weight of the finger coupling's fit (:func:`fit_finger_coupling`), per frame of data; it pulls the
# fit toward the shipped rule 2 (half the parent's bend, half the mean pose). Chosen by leaving each
# training clip with fingers out in turn (docs/model.md, "Stop 29").
FINGER_COUPLING_RIDGE = 0.3

# A fitted finger coupling: ``{(slot, seen_ancestor): (4, 3) matrix}``, slot indices of one finger; the
# slot's local rotation vector is ``[rotvec(local of the ancestor), 1] @ matrix``.
FingerCoupling = dict[tuple[int, int], np.ndarray]


def between_child_share(name: str) -> float:
    """Rule 1's share toward the child's estimate for the slot ``name`` (``BETWEEN_CHILD_SHARES``)."""
    return BETWEEN_CHILD_SHARES.get(name, BETWEEN_CHILD_SHARE)


def same_chain_as_parent(slots: SlotSet) -> np.ndarray:
    """Per slot, whether its parent slot lies on the same chain and has a parent of its own (so it has a
    local rotation to copy). (S,) bool"""
    out = np.zeros(slots.num_slots, dtype=bool)
    for s in range(slots.num_slots):
        p = int(slots.parents[s])
        if p >= 0 and slots.parents[p] >= 0:
            out[s] = slots.chains[s] == slots.chains[p]
    return out


def temporal_fill(rotations: np.ndarray, observed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unobserved frames of each slot slerped between the nearest observed frames.

    Args:
        rotations: heading-free canonical slot rotations; only observed entries are read. (..., T, S, 4)
        observed: (..., T, S) bool.

    Returns:
        filled (..., T, S, 4) float64 (slots never observed are left as given), and ``seen``: whether each
        slot is observed in at least one frame. (..., S) bool
    """
    q = np.asarray(rotations, dtype=np.float64)
    obs = np.broadcast_to(np.asarray(observed, dtype=bool), q.shape[:-1])
    t = q.shape[-3]
    frames = np.arange(t).reshape((t, 1))
    prev = np.maximum.accumulate(np.where(obs, frames, -1), axis=-2)
    nxt = np.flip(np.minimum.accumulate(np.flip(np.where(obs, frames, t), axis=-2), axis=-2), axis=-2)
    seen = prev[..., -1, :] >= 0
    prev_ok, next_ok = prev >= 0, nxt < t
    prev = np.where(prev_ok, prev, nxt)
    nxt = np.where(next_ok, nxt, prev)
    prev = np.clip(prev, 0, t - 1)
    nxt = np.clip(nxt, 0, t - 1)
    # Only the unobserved entries with an observed frame somewhere are interpolated.
    gap = ~obs & np.expand_dims(seen, -2)
    where = np.nonzero(gap)
    lead, slot = where[:-2], where[-1]
    a = q[lead + (prev[gap], slot)]
    b = q[lead + (nxt[gap], slot)]
    span = np.maximum(nxt[gap] - prev[gap], 1)
    w = np.clip((where[-2] - prev[gap]) / span, 0.0, 1.0)
    out = q.copy()
    out[gap] = quat.slerp(a, b, w[:, None])
    return out, seen


def chain_children(slots: SlotSet, depth: int = 4) -> np.ndarray:
    """Per slot, the next slots down its chain (the first aim slot that is a direct child, then its own, ...),
    -1 where the chain ends. (S, depth) int"""
    out = np.full((slots.num_slots, depth), -1, dtype=np.int64)
    for s in range(slots.num_slots):
        cur = s
        for k in range(depth):
            aims = slots.aims[cur]
            if not aims or slots.parents[aims[0]] != cur:
                break
            cur = int(aims[0])
            out[s, k] = cur
    return out


def finger_ancestors(slots: SlotSet, s: int) -> list[int]:
    """The links above finger slot ``s`` on its own finger, nearest first (``index3``: ``index2``,
    ``index1``); empty for a slot that is not a finger's."""
    out: list[int] = []
    if slots.kinds[s] != "finger":
        return out
    a = int(slots.parents[s])
    while a >= 0 and slots.kinds[a] == "finger" and slots.chains[a] == slots.chains[s]:
        out.append(a)
        a = int(slots.parents[a])
    return out


def whole_fingers(present: np.ndarray, slots: SlotSet) -> np.ndarray:
    """Per slot, whether it is a link of a finger the rig has whole: every link from the first to the tip,
    and the hand. (S,) bool -> (S,) bool"""
    present = np.asarray(present, dtype=bool)
    out = np.zeros(slots.num_slots, dtype=bool)
    for s in range(slots.num_slots):
        if slots.kinds[s] != "finger":
            continue
        finger = [i for i in range(slots.num_slots) if slots.kinds[i] == "finger"
                  and slots.chains[i] == slots.chains[s] and slots.groups[i] == slots.groups[s]]
        first = [i for i in finger if slots.kinds[int(slots.parents[i])] != "finger"]
        hands = [int(slots.parents[i]) for i in first]
        out[s] = present[finger].all() and present[hands].all()
    return out


def local_rotvecs(rotations: np.ndarray, slots: SlotSet, s: int) -> np.ndarray:
    """Slot ``s``'s rotation relative to its parent slot as a rotation vector. (..., S, 4) -> (..., 3)"""
    p = int(slots.parents[s])
    return quat.to_rotvec(quat.standardize(quat.mul(quat.conj(rotations[..., p, :]), rotations[..., s, :])))


def _rule2_prior(slots: SlotSet, s: int, a: int, mean_log: np.ndarray) -> np.ndarray:
    """Rule 2 of :func:`chain_fill` on fingers, linearised in rotation vectors: each link down from ``a``
    takes FINGER_BEND_SHARE of its parent's bend and the rest of its mean. (4, 3)"""
    above = finger_ancestors(slots, s)
    prior = np.vstack([np.eye(3), np.zeros((1, 3))])
    for link in reversed([s] + above[:above.index(a)]):
        prior = FINGER_BEND_SHARE * prior
        prior[3] += (1.0 - FINGER_BEND_SHARE) * mean_log[link]
    return prior


def fit_finger_coupling(clips, present, slots: SlotSet, fallback_local: np.ndarray,
                        ridge: float = FINGER_COUPLING_RIDGE, mirrored: bool = True) -> FingerCoupling:
    """Fit, per finger link and each link above it on its finger, the linear relation between the upper
    link's bend and the lower one's (rotation vectors of local rotations, with an intercept), by ridge
    regression toward rule 2 of :func:`chain_fill` (the prior, so little data leaves the shipped rule).
    Fingers bend together (a curled index curls all three links), which rule 2's copy of half the parent's
    bend captures only on average.

    Args:
        clips: iterable of heading-free canonical slot rotations, each (T, S, 4).
        present: iterable of the slots each clip has, each (S,) bool.
        fallback_local: the mean local rotation per slot, rule 2's prior. (S, 4)
        ridge: penalty on the departure from the prior, per frame of data.
        mirrored: each clip also mirrored left to right (``features.mirror_rotations``), so each hand's fit
            sees the other's motion too, as training sees mirrored windows (stop 29: 4% lower error when
            leaving each training clip out, at every ridge tried).

    Returns:
        ``{(slot, ancestor): (4, 3)}`` for every pair with data in some clip.
    """
    from .features import mirror_rotations, mirror_slots

    mean_log = quat.to_rotvec(quat.standardize(np.asarray(fallback_local, dtype=np.float64)))
    xs: dict[tuple[int, int], list] = {}
    ys: dict[tuple[int, int], list] = {}
    sides = mirror_slots(slots)
    views = ((np.asarray(r, dtype=np.float64), np.asarray(h, dtype=bool)) for r, h in zip(clips, present))
    if mirrored:
        views = (v for r, h in views for v in ((r, h), (mirror_rotations(r, sides), h[sides])))
    for rot, has in views:
        # Only whole fingers: a rig with fewer links (a stylised robot's two-link finger) spreads one bend
        # over them differently (stop 29: fitted with those too, the coupling was worse than rule 2 on
        # Mixamo training clips).
        for s in np.flatnonzero(whole_fingers(has, slots)):
            for a in finger_ancestors(slots, s):
                xs.setdefault((s, a), []).append(local_rotvecs(rot, slots, a))
                ys.setdefault((s, a), []).append(local_rotvecs(rot, slots, s))
    out: FingerCoupling = {}
    for key in xs:
        x = np.concatenate(xs[key])
        xa = np.hstack([x, np.ones((len(x), 1))])
        y = np.concatenate(ys[key])
        prior = _rule2_prior(slots, key[0], key[1], mean_log)
        gram = xa.T @ xa + ridge * len(x) * np.eye(4)
        out[key] = prior + np.linalg.solve(gram, xa.T @ (y - xa @ prior))
    return out


def coupling_to_json(coupling: FingerCoupling, slots: SlotSet) -> dict[str, list]:
    """``{"index3_l<index1_l": (4, 3) nested lists}``, the form kept in checkpoints and model metadata."""
    return {f"{slots.names[s]}<{slots.names[a]}": [[round(float(v), 8) for v in row] for row in m]
            for (s, a), m in sorted(coupling.items())}


def coupling_from_json(data: dict, slots: SlotSet) -> FingerCoupling:
    """Inverse of :func:`coupling_to_json`; a ValueError names an unknown slot or a bad matrix."""
    out: FingerCoupling = {}
    for key, rows in data.items():
        names = key.split("<")
        if len(names) != 2 or not set(names) <= set(slots.names):
            raise ValueError(f"finger coupling {key!r}: not 'slot<ancestor' of known slots")
        m = np.asarray(rows, dtype=np.float64)
        if m.shape != (4, 3) or not np.isfinite(m).all():
            raise ValueError(f"finger coupling {key!r}: expected a finite 4 x 3 matrix, got shape {m.shape}")
        out[(slots.index(names[0]), slots.index(names[1]))] = m
    return out


def _coupled_local(out: np.ndarray, rows: np.ndarray, seen: np.ndarray, slots: SlotSet, s: int,
                   coupling: FingerCoupling, local: np.ndarray) -> np.ndarray:
    """Rule 2's local rotation of finger slot ``s`` replaced, in the rows where the nearest seen link above
    it on its finger has a fitted coupling, by the coupling's prediction. (R, T, 4) -> (R, T, 4)"""
    local = local.copy()
    unseen_between = np.ones(rows.size, dtype=bool)
    for a in finger_ancestors(slots, s):
        hit = np.flatnonzero(unseen_between & seen[rows, a])
        m = coupling.get((s, a))
        if hit.size and m is not None:
            x = local_rotvecs(out[rows[hit]], slots, a)
            local[hit] = quat.from_rotvec(x @ m[:3] + m[3])
        unseen_between &= ~seen[rows, a]
    return local


def chain_fill(rotations: np.ndarray, seen: np.ndarray, slots: SlotSet,
               fallback_local: np.ndarray | None = None,
               coupling: FingerCoupling | None = None, neighbour_fingers: bool = False) -> np.ndarray:
    """Slots not ``seen`` filled from their neighbours on the chain, parents first:

    1. between: the next link down the chain seen (``spine1`` missing, ``spine2`` seen) puts the slot half
       way on the slerp from its parent's rotation to that link's; with ``fallback_local``, on the slerp
       from what the parent says (its rotation times the slot's mean local rotation) to what the link says
       (its rotation times the inverse of its own), :func:`between_child_share` of the way;
    2. nearest-parent: else the local rotation of the parent, when the parent's own local rotation is data
       on the same chain (``index3`` copies ``index2``'s bend; ``spine1`` copies ``spine``'s when ``spine2``
       is missing too, and ``spine2`` then lies between it and the neck by rule 1); a finger's copy
       is shrunk toward ``fallback_local`` (``FINGER_BEND_SHARE``), or, with ``coupling``, follows the
       fitted relation to the nearest seen link of its finger (:func:`fit_finger_coupling`);
    3. else between a seen slot further down the chain, at the slot's share of the links between;
    4. else ``fallback_local`` relative to the parent (None: the rest pose, identity);
    5. with ``neighbour_fingers``, then a long finger none of whose links is seen, on a hand where another
       long finger's first link is (a rig with a middle finger only, as the CMU skeleton), takes link by link
       the bends of the nearest such finger (``NEIGHBOUR_FINGERS``; stop 29: 0.34x the mean pose's error on
       the training clips with whole fingers, index, ring and pinky missing; docs/model.md). The runtime
       applies it to what it serves, not to the network's input, which was trained without it.

    Rule 2 before rule 3 and both shares were chosen by the training loss on training windows
    (``docs/model.md``, "The fill of missing links").

    Args:
        rotations: slot rotations, valid where ``seen``. (..., T, S, 4)
        seen: slots with data in every frame (observed, or temporally filled). (..., S) bool
        fallback_local: local rotation of a slot with nothing on its chain to go by. (S, 4) or None
        coupling: fitted finger coupling (:func:`fit_finger_coupling`), or None: rule 2 as written.
        neighbour_fingers: apply rule 5.

    Returns:
        (..., T, S, 4) float64.
    """
    q = np.asarray(rotations, dtype=np.float64)
    lead = q.shape[:-3]
    out = q.reshape((-1,) + q.shape[-3:]).copy()  # (N, T, S, 4)
    seen = np.broadcast_to(np.asarray(seen, dtype=bool), lead + q.shape[-2:-1]).reshape(out.shape[0], -1)
    same = same_chain_as_parent(slots)
    below = chain_children(slots)
    mean = None if fallback_local is None else np.asarray(fallback_local, dtype=np.float64)
    # Whether a slot's local rotation is data (seen, or filled from seen slots on its chain).
    has_data = seen.copy()
    for s in range(slots.num_slots):
        p = int(slots.parents[s])
        rows = np.flatnonzero(~seen[:, s])
        if p < 0 or rows.size == 0:
            continue
        fallback = quat.identity() if mean is None else mean[s]
        parent = out[rows, :, p]
        if same[s]:
            copy = has_data[rows, p]
            local = quat.mul(quat.conj(out[rows, :, int(slots.parents[p])]), parent)
            if mean is not None and slots.kinds[s] == "finger":
                # A finger's copied bend, shrunk toward the mean pose (FINGER_BEND_SHARE of the way from it).
                local = quat.slerp(np.broadcast_to(fallback, local.shape), local, FINGER_BEND_SHARE)
            if coupling:
                local = _coupled_local(out, rows, seen, slots, s, coupling, local)
            local = np.where(copy[:, None, None], local, fallback)
        else:
            copy = np.zeros(rows.size, dtype=bool)
            local = np.broadcast_to(fallback, parent.shape)
        filled = quat.mul(parent, local)
        # The first seen slot down the chain, if every link before it is unseen: the next link (rule 1)
        # overrides the copy, a further one (rule 3) only the fallback.
        found = np.zeros(rows.size, dtype=bool)
        for k, d in enumerate(below[s]):
            if d < 0:
                break
            hit = np.flatnonzero(~found & seen[rows, d] & ((k == 0) | ~copy))
            if hit.size and k == 0 and mean is not None:
                # Two estimates of the slot: its parent's rotation times its mean local rotation, and its
                # child's times the inverse of the child's; the slot's share of the way to the second.
                from_parent = quat.mul(parent[hit], np.broadcast_to(mean[s], parent[hit].shape))
                child = out[rows[hit], :, d]
                from_child = quat.mul(child, np.broadcast_to(quat.conj(mean[d]), child.shape))
                filled[hit] = quat.slerp(from_parent, from_child, between_child_share(slots.names[s]))
            elif hit.size:
                filled[hit] = quat.slerp(parent[hit], out[rows[hit], :, d], 1.0 / (k + 2))
            found |= seen[rows, d]
        has_data[rows, s] = copy | found
        out[rows, :, s] = filled
    if neighbour_fingers:
        _neighbour_fingers(out, seen, slots)
    return out.reshape(q.shape)


# Rule 5 of chain_fill: the long fingers of a hand in their order; a finger the source has no link of takes
# the bends of the nearest one it has (ties toward the middle finger, then the index side). The thumb moves
# on its own and is neither a source nor a target.
NEIGHBOUR_FINGERS = ("index", "middle", "ring", "pinky")


def _neighbour_fingers(out: np.ndarray, seen: np.ndarray, slots: SlotSet) -> None:
    """Rule 5 of :func:`chain_fill`, in place: in each row, a long finger none of whose links is seen, on a
    hand where another long finger's first link is, takes link by link the local rotations of the nearest
    such finger (already filled down its links). (N, T, S, 4), (N, S) bool"""
    order = {f: i for i, f in enumerate(NEIGHBOUR_FINGERS)}
    middle = order["middle"]
    for side in ("l", "r"):
        links = {f: [f"{f}{k}_{side}" for k in (1, 2, 3)] for f in NEIGHBOUR_FINGERS}
        if not all(n in slots.names for f in links for n in links[f]):
            continue
        idx = {f: [slots.index(n) for n in links[f]] for f in links}
        for target in NEIGHBOUR_FINGERS:
            todo = ~seen[:, idx[target]].any(axis=1)
            sources = sorted((f for f in NEIGHBOUR_FINGERS if f != target),
                             key=lambda f: (abs(order[f] - order[target]), abs(order[f] - middle)))
            for source in sources:
                hit = np.flatnonzero(todo & seen[:, idx[source][0]])
                if hit.size == 0:
                    continue
                for t, src in zip(idx[target], idx[source]):
                    local = quat.mul(quat.conj(out[hit, :, slots.parents[src]]), out[hit, :, src])
                    out[hit, :, t] = quat.mul(out[hit, :, slots.parents[t]], local)
                todo[hit] = False


LEAF_KINDS = ("finger", "face", "tail")


def unsupported_leaves(seen: np.ndarray, slots: SlotSet) -> np.ndarray:
    """Finger, face and tail slots of a group (one hand's fingers, the jaw and eyes, the tail) of which the
    source observes no slot at all: there is nothing in the clip to predict them from. (..., S) bool -> (..., S) bool"""
    seen = np.asarray(seen, dtype=bool)
    groups, kinds = np.array(slots.groups), np.array(slots.kinds)
    out = np.zeros(seen.shape, dtype=bool)
    for group, kind in set(zip(slots.groups, slots.kinds)):
        members = (groups == group) & (kinds == kind)
        if kind in LEAF_KINDS:
            out |= members & ~seen[..., members].any(axis=-1, keepdims=True)
    return out


# Body slots served as the fill when the source never has them (besides fingers, toes, and spine1 and
# spine2 when both are missing): see served_as_fill.
FILL_WHEN_ABSENT = ("head", "foot_l", "foot_r")
# Slots served at rest relative to their served parent (the identity local rotation, as a copy retarget
# does) when the source never has them but has their parent and children: see served_at_rest.
REST_WHEN_ABSENT = ("neck",)


def served_at_rest(seen: np.ndarray, slots: SlotSet) -> np.ndarray:
    """Slots the runtime serves at rest relative to their served parent, not as the network's correction nor
    as the chain fill: the neck (``REST_WHEN_ABSENT``) when the source has it in no frame but has its parent
    (spine2) and its children (the head), a link missing between two observed bones, as in a rig without a
    neck. There the network's neck and its input (the between fill) were both worse than leaving it at rest,
    on training clips too (P1 "neck" on 38 training clips with fingers, removed bones: 1.47x and 1.45x
    copy's error, geometric mean; docs/model.md, stop 25). Where the head or spine2 is missing as well, the
    evidence says nothing, and the neck stays the network's (stop 26). (..., S) bool -> (..., S) bool"""
    seen = np.asarray(seen, dtype=bool)
    out = np.zeros(seen.shape, dtype=bool)
    for name in REST_WHEN_ABSENT:
        if name not in slots.names:
            continue
        i = slots.index(name)
        parent, children = slots.parents[i], np.flatnonzero(slots.parents == i)
        around = np.ones(seen.shape[:-1], dtype=bool) if parent < 0 else seen[..., parent]
        out[..., i] = ~seen[..., i] & around & seen[..., children].all(axis=-1)
    return out


def rest_under_parent(rotations: np.ndarray, mask: np.ndarray, slots: SlotSet,
                      target_rest: np.ndarray | None = None, deviation: np.ndarray | None = None) -> np.ndarray:
    """``rotations`` with the slots of ``mask`` at rest under their parent slot: turned from the target's rest
    pose as their parent is, ``R_s = R_p P_p^-1 P_s`` (``P`` = ``target_rest``), so the rig's own rest bend
    between them is kept; with ``target_rest`` None the parent's canonical rotation (the canonical T-pose).
    With ``deviation`` ((S, 4) local rotations, :func:`rest_deviation_rotations`), each slot turns that much
    further from its rest: ``R_s = R_p P_p^-1 P_s D_s``, the training clips' mean pose about the target's rest.
    Slots are done parents first, so a chain of them follows its first served ancestor. On P1's neck, on the
    training clips with fingers (removed bones, the fill alone), the rig's rest against the T-pose: Mixamo/FBX
    7.58e-5 -> 7.08e-5, robots 1.698e-2 -> 1.669e-2 (better on all 26; docs/model.md, stop 31).

    Args:
        rotations: slot rotations. (..., T, S, 4)
        mask: slots to put at rest, (S,) or broadcastable to (..., 1, S).
        target_rest: the target's rest pose as slot rotations, (S, 4) or (..., 1, S, 4); None: the T-pose.

    Returns:
        A new array (the input when ``mask`` is empty). (..., T, S, 4)
    """
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        return rotations
    q = np.array(rotations, dtype=np.float64)
    rest = None if target_rest is None else np.asarray(target_rest, np.float64)
    for i in np.flatnonzero(mask.reshape(-1, mask.shape[-1]).any(axis=0)):  # parents come first in slot order
        p = int(slots.parents[i])
        if p < 0:
            continue
        held = q[..., p, :] if rest is None else \
            quat.mul(q[..., p, :], quat.mul(quat.conj(rest[..., p, :]), rest[..., i, :]))
        if deviation is not None:
            held = quat.mul(held, deviation[i])
        where = np.broadcast_to(mask[..., i], q.shape[:-2])
        q[..., i, :] = np.where(where[..., None], quat.normalize(held), q[..., i, :])
    return q


# Spine links a source lacks between a spine and a neck it has (see served_between and spine_links_between).
SPINE_LINKS_BETWEEN = ("spine", ("spine1", "spine2"), "neck")
# Both clavicles: the chest's turn, seen past the missing links (spine_links_between).
SPINE_LINKS_CHEST = ("clavicle_l", "clavicle_r")
# Shares of the estimated bend (spine1, spine2): of the chest's bend, which ends at spine2, and of the
# neck's excess, which ends past it (without both clavicles).
SPINE_BEND_SHARES_CHEST = (0.5, 1.0)
SPINE_BEND_SHARES_NECK = (1.0 / 3.0, 2.0 / 3.0)
# Spine1 alone between a spine and spine2 the source has: this share of spine2's turn beyond the spine's (from
# their rests); on the training clips with fingers better than the chain fill on 9 of 12 Mixamo/FBX clips and
# all 26 robot clips (docs/model.md, stop 31).
SPINE1_BETWEEN_SHARE = 0.5
# Radians: below about this much turn of the neck beyond the spine its direction is mostly noise, and the bend
# along it fades in as |n|^2 / (|n|^2 + soft^2) (on the training clips less jitter: 1.037 -> 1.025x the truth's).
SPINE_BEND_SOFT = 0.1


def served_between(seen: np.ndarray, slots: SlotSet, target_present: np.ndarray | None = None) -> np.ndarray:
    """Slots the runtime serves between the observed spine and neck (:func:`spine_links_between`: from those
    and the clavicles, about the target's rest curve): spine1 and spine2 when the source has neither in any
    frame but has the spine and the neck (P1's spine links; a rig with one spine joint), and the target has
    both; and spine1 alone when the source lacks it between a spine and spine2 it has (P1's distal links, a
    Bandai source) and the target has it, half way between their turns from rest (since stop 31: the
    network's spine1 there was worse than its input on most training clips, the input's chain fill worse
    than this on 9 of 12 Mixamo/FBX and all 26 robot clips). The chain fill there (spine1 copying the
    spine's local bend, then spine2 between it and the neck through the mean pose) was worse on every
    training clip group, and on the robots (whose "spine" is a pelvis bent far from the hips) hundreds of
    times copy's error (docs/model.md, stop 30). A target with one of the two
    links keeps the chain fill, which puts it between the spine and neck through the mean pose (slightly
    better there on whole-clip masks of training clips).

    Args:
        seen: slots the source has. (..., S) bool
        target_present: slots the target has, shaped like ``seen``; None: every slot.

    Returns:
        (..., S) bool
    """
    seen = np.asarray(seen, dtype=bool)
    out = np.zeros(seen.shape, dtype=bool)
    below, links, above = SPINE_LINKS_BETWEEN
    if not set((below, above) + links) <= set(slots.names):
        return out
    idx = [slots.index(n) for n in links]
    target = np.ones(seen.shape, dtype=bool) if target_present is None else np.asarray(target_present, dtype=bool)
    both = seen[..., slots.index(below)] & seen[..., slots.index(above)] & ~seen[..., idx].any(axis=-1)
    both = both & target[..., idx].all(axis=-1)
    out[..., idx] = both[..., None]
    # Spine1 alone, between a spine and spine2 the source has (P1's distal links; a Bandai source).
    first, second = idx
    alone = seen[..., slots.index(below)] & seen[..., second] & ~seen[..., first] & target[..., first]
    out[..., first] |= alone
    return out


def spine_links_between(rotations: np.ndarray, seen: np.ndarray, slots: SlotSet,
                        target_present: np.ndarray | None = None,
                        target_rest: np.ndarray | None = None) -> np.ndarray:
    """``rotations`` with the slots of :func:`served_between` estimated from the spine, the neck and the
    clavicles around them.

    Spine1 alone (spine2 seen) turns half way from the spine's turn to spine2's (``SPINE1_BETWEEN_SHARE``).
    Turns are world turns away from the target's own rest pose, ``Q = R P^-1`` (``P`` = ``target_rest``).
    With no bend of their own, spine1 and spine2 turn as the spine does (the rig's rest curve kept). Their
    bend is the part of the chest's turn beyond the spine's (the mean of the two clavicles') that lies along
    the neck's turn beyond the spine's, between none and all of the neck's (faded in over the neck's first
    ``SPINE_BEND_SOFT`` radians, where its direction is noise): a shrug or one shoulder raised
    moves the clavicles in opposite ways and averages out, a head turn moves only the neck, a bent spine moves
    both. Spine2 takes the whole bend, spine1 half (``SPINE_BEND_SHARES_CHEST``). Without both clavicles, on
    the source and the target, the bend is the neck's excess at a third and two thirds
    (``SPINE_BEND_SHARES_NECK``): with ``target_rest`` None that is stop 30's equal-share slerp from the
    spine to the neck. Chosen on the training clips with fingers (docs/model.md, stop 31).

    Args:
        rotations: slot rotations, served ones in the frames they go out in. (..., T, S, 4)
        seen: slots the source has, broadcastable to (..., T, S) along the last axis: (S,) or (..., 1, S).
        target_present: slots the target has, shaped like ``seen``; None: every slot.
        target_rest: the target's rest pose as slot rotations in the frames the rotations go out in
            (``CanonicalRig.rest_slot_rotations`` of the paired rig), (S, 4) or (..., 1, S, 4); None: the
            canonical T-pose.

    Returns:
        A new array (the input when no slot is served between). (..., T, S, 4)
    """
    mask = served_between(seen, slots, target_present)
    if not mask.any():
        return rotations
    q = np.array(rotations, dtype=np.float64)
    below, links, above = SPINE_LINKS_BETWEEN
    rest = quat.identity((slots.num_slots,)) if target_rest is None else np.asarray(target_rest, np.float64)

    def turn(name: str) -> np.ndarray:  # the world turn from the target's rest
        i = slots.index(name)
        return quat.mul(q[..., i, :], quat.conj(rest[..., i, :]))

    spine = turn(below)

    def beyond(name: str) -> np.ndarray:  # its turn beyond the spine's, as a world rotation vector
        return quat.to_rotvec(quat.mul(turn(name), quat.conj(spine)))

    neck = beyond(above)
    bend = neck[..., None, :] * np.array(SPINE_BEND_SHARES_NECK)[:, None]  # (..., T, 2, 3)
    # Spine1 alone between a seen spine and spine2: half of spine2's turn beyond the spine's.
    alone = np.broadcast_to(np.asarray(seen, dtype=bool)[..., slots.index(links[1])], q.shape[:-2])[..., None]
    if alone.any():
        bend[..., 0, :] = np.where(alone, SPINE1_BETWEEN_SHARE * beyond(links[1]), bend[..., 0, :])
    if set(SPINE_LINKS_CHEST) <= set(slots.names):
        sides = [slots.index(n) for n in SPINE_LINKS_CHEST]
        has = np.asarray(seen, dtype=bool)[..., sides].all(axis=-1)
        if target_present is not None:
            has = has & np.asarray(target_present, dtype=bool)[..., sides].all(axis=-1)
        has = np.broadcast_to(np.asarray(has)[..., None, None], neck.shape[:-1] + (1, 1))
        if has.any():
            left, right = (quat.mul(turn(n), quat.conj(spine)) for n in SPINE_LINKS_CHEST)
            right = np.where(np.sum(left * right, axis=-1, keepdims=True) < 0, -right, right)
            chest = quat.to_rotvec(quat.normalize(left + right))
            size = np.linalg.norm(neck, axis=-1, keepdims=True)
            along = neck / np.maximum(size, 1e-12)
            shared = np.clip(np.sum(chest * along, axis=-1, keepdims=True), 0.0, size) * along
            shared = shared * (size ** 2 / (size ** 2 + SPINE_BEND_SOFT ** 2))
            chest_bend = shared[..., None, :] * np.array(SPINE_BEND_SHARES_CHEST)[:, None]
            bend = np.where(has & ~alone[..., None], chest_bend, bend)
    for k, name in enumerate(links):
        i = slots.index(name)
        link = quat.mul(quat.mul(quat.from_rotvec(bend[..., k, :]), spine), rest[..., i, :])
        where = np.broadcast_to(mask[..., i], q.shape[:-2])
        q[..., i, :] = np.where(where[..., None], quat.normalize(link), q[..., i, :])
    return q


def served_as_fill(seen: np.ndarray, slots: SlotSet, target_present: np.ndarray | None = None) -> np.ndarray:
    """Slots the runtime serves as the heuristic fill, not the network's correction, when the source has them
    in no frame: :func:`unsupported_leaves`, every finger link, the head, the feet, the toes and toe ends,
    and ``spine1`` and ``spine2`` when both are missing. The network's corrections of these were worse than the
    fill they start from, on clips it trained on too (docs/model.md, stops 23 and 24):

    - toes on Mixamo rigs (P1 distal links with end sites, 8 training clips: 3.4e-5 against 1.9e-5);
    - finger links under a seen one (P1 distal links, removed joints: MoMa 4.86e-5 -> 4.66e-5 on 6 training
      clips, 8.63e-5 -> 7.79e-5 on the 5 held-out ones);
    - the head and the feet (whole-clip masks of P2 on training clips, squared rotation error of the slot:
      head 0.157 against the fill's 0.010, feet 0.31-0.39 against 0.11; with them served as the fill the
      joint-position MSE fell 0.7-1.4%);
    - spine2 above a missing spine1 (P1 spine links, removed bones: 2.09e-4 -> 1.32e-4 on the training
      clips, 2.10e-4 -> 1.46e-4 held out), and that spine1 too (stop 26: 5.11e-4 -> 2.02e-4 on the 12
      Mixamo and FBX training clips with fingers, where the network's spine1 was 1.86x its input, geometric
      mean; whole-clip Table 4 on 57 training clips within 0.2%).

    Since stop 30 spine1 and spine2 between a seen spine and neck, on a target with both, and since stop 31
    spine1 alone between a seen spine and spine2 (the network's until then), are :func:`served_between`
    instead; ``target_present`` (slots the target has, shaped like ``seen``; None:
    every slot) says which. (..., S) bool -> (..., S) bool"""
    seen = np.asarray(seen, dtype=bool)
    listed = np.array([k == "finger" or n.startswith("toe") or n in FILL_WHEN_ABSENT
                       for n, k in zip(slots.names, slots.kinds)])
    out = unsupported_leaves(seen, slots) | (listed & ~seen)
    if {"spine1", "spine2"} <= set(slots.names):
        spine1, spine2 = slots.index("spine1"), slots.index("spine2")
        both = ~(seen[..., spine1] | seen[..., spine2])
        out[..., spine1] |= both
        out[..., spine2] |= both
    return out & ~served_at_rest(seen, slots) & ~served_between(seen, slots, target_present)


def heuristic_fill(rotations: np.ndarray, observed: np.ndarray, slots: SlotSet,
                   fallback_local: np.ndarray | None = None,
                   coupling: FingerCoupling | None = None) -> np.ndarray:
    """Temporal interpolation where a slot is observed in some frame, then the chain fill for the rest.
    (..., T, S, 4), (..., T, S) or (S,) bool -> (..., T, S, 4) unit quaternions, observed entries unchanged."""
    q = np.asarray(rotations, dtype=np.float64)
    obs = np.broadcast_to(np.asarray(observed, dtype=bool), q.shape[:-1])
    filled, seen = temporal_fill(q, obs)
    return quat.normalize(chain_fill(filled, seen, slots, fallback_local, coupling))


def rest_deviation_rotations(clips, present, rests, slots: SlotSet) -> np.ndarray:
    """Each slot's mean local rotation relative to its rig's own rest local rotation, over clips that have the
    slot and its parent: ``mean_t (P_p^-1 P_s)^-1 R_p(t)^-1 R_s(t)``. The mean pose about each rig's rest,
    where :func:`mean_local_rotations` is the mean pose about the canonical T-pose; fingers a source lacks
    are served from it about the target's rest (:func:`rest_under_parent`). (S, 4)

    Args:
        clips: iterable of heading-free canonical slot rotations, each (T, S, 4).
        present: iterable of the slots each clip has, each (S,) bool.
        rests: iterable of each clip's rig's rest pose as slot rotations, each (S, 4)
            (``CanonicalRig.rest_slot_rotations``).
    Slots no clip has (and the hips) get the identity.
    """
    acc = np.zeros((slots.num_slots, 4))
    parents = slots.parents
    child = np.flatnonzero(parents >= 0)
    for rot, has, rest in zip(clips, present, rests):
        has = np.asarray(has, dtype=bool)
        r = np.asarray(rot, dtype=np.float64)
        rest = np.asarray(rest, dtype=np.float64)
        rest_local = quat.mul(quat.conj(rest[parents[child]]), rest[child])
        local = quat.mul(quat.conj(r[:, parents[child]]), r[:, child])
        deviation = quat.standardize(quat.mul(quat.conj(rest_local)[None], local))
        both = has[child] & has[parents[child]]
        acc[child] += np.where(both[:, None], deviation.sum(axis=0), 0.0)
    out = quat.identity((slots.num_slots,))
    norm = np.linalg.norm(acc, axis=-1)
    ok = norm > 0
    out[ok] = acc[ok] / norm[ok, None]
    return out


def mean_local_rotations(clips, present, slots: SlotSet) -> np.ndarray:
    """Each slot's mean rotation relative to its parent slot over clips that have both. (S, 4)

    Args:
        clips: iterable of heading-free canonical slot rotations, each (T, S, 4).
        present: iterable of the slots each clip has, each (S,) bool.
    Slots no clip has (and the hips) get the identity.
    """
    # The mean pose about the canonical T-pose: the same mean with every rig's rest at the identity.
    return rest_deviation_rotations(clips, present, itertools.repeat(quat.identity((slots.num_slots,))), slots)
