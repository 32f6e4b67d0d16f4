"""Rest-pose canonicalisation: every rig's joints aligned to one canonical T-pose, slot by slot.

For each mapped joint ``j`` we find its *canonical rest orientation* ``C_j``: the world rotation the joint
would have if the character stood in the canonical T-pose (Y up, facing +Z, left at +X, arms straight out,
palms down, legs straight down). ``C_j = K_j * W0_j`` where ``W0_j`` is the rest world rotation and ``K_j``
turns the rig's rest bone onto the canonical direction:

- the bone direction comes from the joint to the joint of the next slot down the chain (its "aim"),
- the roll about the bone from a reference: the vector between two slots (the hips' legs, the chest's
  clavicles, the hand's index and pinky) or the bend axis of a hinge (knee, elbow, finger curl).

A rig whose rest pose is a real standing pose (every glTF character here, CMU, DeepMimic) takes those
references from the rest pose itself. A rig whose zero pose is not a pose at all (Bandai: every bone along
+X) takes them from the motion: the reference averaged over the clip in the joint's own frame, since a knee
always bends about the same local axis. Either way the per-slot rotation of a frame is

    R_s(t) = W_j(t) * C_j^-1

the world rotation relative to the canonical rest. It is the same number for every rig in the same pose,
which is what copy retargeting and the network exchange. Going back: ``W_j(t) = R_s(t) * C_j``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from . import quat
from .errors import MappingError
from .motion import Motion
from .skeleton import Skeleton, nearest_ancestor
from .slots import SlotMapping, map_skeleton
from .vectors import unit

# Key limbs checked to decide whether a rest pose is a real standing pose, with their allowed angle to the
# canonical direction (arms get room for A-poses).
_PLAUSIBLE = {"upper_leg_l": 45, "upper_leg_r": 45, "lower_leg_l": 45, "lower_leg_r": 45, "spine": 45,
              "spine1": 45, "spine2": 50, "upper_arm_l": 65, "upper_arm_r": 65, "lower_arm_l": 70,
              "lower_arm_r": 70}


# A single tip (child joint or end site) further than this from its slot's canonical direction, in a standing
# rest pose, does not give the bone's direction.
_TIP_LIMIT_DEG = 60.0


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(unit(a), unit(b)), -1.0, 1.0))))


@dataclass(frozen=True, eq=False)
class CanonicalRig:
    """A skeleton, its slot mapping, and its canonical T-pose.

    Attributes:
        mapping: the joints' slots.
        canonical_rest: canonical rest world orientation ``C_j`` of every joint (unmapped joints keep their
            rest rotation relative to their parent). (J, 4)
        follow_slot: slot whose rotation drives each joint: its own slot, or for an unmapped joint that
            sits on a mapped sibling's pivot (Quaternius' three palm bones) that sibling's; else -1. (J,)
        rest_plausible: the rest pose is a standing pose; False means the references came from a motion.
        reference_source: "rest" or "motion".
    """

    mapping: SlotMapping
    canonical_rest: np.ndarray
    follow_slot: np.ndarray
    rest_plausible: bool
    reference_source: str
    # The clip frames the roll references came from (world rotations, positions), when they came from a
    # motion: paired_rig rebuilds the rig from them.
    reference_world: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)
    # Slots the rig has whose frame has no bone (no aim, no plausible single tip): they keep their rest
    # relation to the parent. paired_rig makes the other rig's leaves leaves here too. (S,) bool
    leaf_slots: np.ndarray | None = field(default=None, repr=False)

    @property
    def skeleton(self) -> Skeleton:
        return self.mapping.skeleton

    @property
    def rest_pose_leaves(self) -> np.ndarray | None:
        """``leaf_slots`` where the rest is a standing pose, else None: a leaf's rest relation to its parent
        means a pose only then (Bandai's zero pose is none: its feet shared as leaves tilted the robot's
        feet 60 degrees at every step). What :func:`paired_rig` takes as ``other_leaves``. (S,) bool"""
        return self.leaf_slots if self.rest_plausible else None

    @property
    def slots(self):
        return self.mapping.slots

    @property
    def present(self) -> np.ndarray:
        """Slots the rig fills. (S,) bool"""
        return self.mapping.present

    # -- the canonical T-pose ---------------------------------------------------------------------------

    @cached_property
    def canonical_positions(self) -> np.ndarray:
        """Joint world positions in the canonical T-pose, root at its rest position. (J, 3)"""
        sk = self.skeleton
        # Each bone's canonical vector at once, then summed down the tree (parents come first).
        bone = np.zeros((sk.num_joints, 3))
        bone[1:] = quat.rotate(self.canonical_rest[sk.parents[1:]], sk.rest_offsets[1:])
        p = np.zeros((sk.num_joints, 3))
        p[0] = sk.rest_offsets[0]
        for j in range(1, sk.num_joints):
            p[j] = p[sk.parents[j]] + bone[j]
        # Re-attached joints (IK feet under the root) sit where their slot chain puts them.
        rest_rot, rest_pos = sk.rest_pose
        for j, k, _ in self._reattached:
            turn = quat.mul(self.canonical_rest[k], quat.conj(rest_rot[k]))
            p[j] = p[k] + quat.rotate(turn, rest_pos[j] - rest_pos[k])
            for d in np.flatnonzero(sk.ancestor_matrix[j])[1:]:
                p[d] = p[sk.parents[d]] + quat.rotate(self.canonical_rest[sk.parents[d]], sk.rest_offsets[d])
        return p

    @cached_property
    def canonical_end_sites(self) -> np.ndarray:
        sk = self.skeleton
        par = sk.end_site_parents
        return self.canonical_positions[par] + quat.rotate(self.canonical_rest[par], sk.end_site_offsets)

    @cached_property
    def height(self) -> float:
        """Vertical extent of the canonical T-pose (joints and end sites), the unit the network sees."""
        pts = np.concatenate([self.canonical_positions, self.canonical_end_sites], axis=0)
        h = float(np.ptp(pts[:, 1]))
        if h <= 1e-9:
            h = float(np.ptp(pts, axis=0).max())
        return max(h, 1e-9)

    @cached_property
    def leg_length(self) -> float:
        """Hip-to-ankle length (thigh plus shin), averaged over the legs; the root-motion scale."""
        lengths = []
        p = self.canonical_positions
        for s in ("l", "r"):
            js = [self.mapping.joint_for(f"{c}_{s}") for c in ("upper_leg", "lower_leg", "foot")]
            if min(js) >= 0:
                lengths.append(np.linalg.norm(p[js[1]] - p[js[0]]) + np.linalg.norm(p[js[2]] - p[js[1]]))
            elif min(js[:2]) >= 0:
                # No foot joint (greenman): thigh, and the shin down to its tip.
                tip = self.canonical_positions[js[1]] - [0.0, 0.0, 0.0]
                kids = self.skeleton.children[js[1]]
                ends = [o for q, o in zip(self.skeleton.end_site_parents, self.canonical_end_sites) if q == js[1]]
                ends += [p[k] for k in kids]
                shin = max((np.linalg.norm(e - tip) for e in ends), default=np.linalg.norm(p[js[1]] - p[js[0]]))
                lengths.append(np.linalg.norm(p[js[1]] - p[js[0]]) + shin)
        if lengths:
            return float(np.mean(lengths))
        hips = self.mapping.joint_for("hips")
        drop = float(p[hips, 1] - p[:, 1].min())
        return drop if drop > 0.05 * self.height else 0.5 * self.height

    @cached_property
    def slot_offsets(self) -> np.ndarray:
        """Per slot, the canonical T-pose vector from its parent slot's joint to its joint (hips: zero);
        zero for absent slots. (S, 3), in the rig's units."""
        sj = self.mapping.slot_joints
        p = self.canonical_positions
        out = np.zeros((self.slots.num_slots, 3))
        ps = nearest_ancestor(self.slots.parents, sj >= 0, include_self=False)
        has = (sj >= 0) & (ps >= 0)
        out[has] = p[sj[has]] - p[sj[ps[has]]]
        return out

    @cached_property
    def rest_slot_rotations(self) -> np.ndarray:
        """Per slot, the rig's own rest pose as a slot rotation, ``W0_j C_j^-1``: how its rest bends away from
        the canonical T-pose (a Mixamo spine's curve); the identity for absent slots. A joint holding its rest
        rotation relative to its parent keeps this relation to its parent's slot rotation, also on a rig whose
        rest is not a standing pose. (S, 4)"""
        out = np.tile(quat.identity(), (self.slots.num_slots, 1))
        sj = self.mapping.slot_joints
        has = sj >= 0
        out[has] = quat.mul(self.skeleton.rest_pose[0][sj[has]], quat.conj(self.canonical_rest[sj[has]]))
        return quat.normalize(out)

    def static_token(self) -> np.ndarray:
        """The network's per-slot target description: canonical offset / height and a presence bit. (S, 4)"""
        tok = np.zeros((self.slots.num_slots, 4))
        tok[:, :3] = self.slot_offsets / self.height
        tok[:, 3] = self.present.astype(np.float64)
        return tok

    # -- motion <-> slot rotations ----------------------------------------------------------------------

    def slot_rotations(self, motion: Motion, world: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Per-slot world rotations relative to the canonical rest, for every frame. (T, S, 4)

        Slots this rig lacks take their parent slot's rotation: they hold their canonical rest relative to
        their parent, which is "left at rest".
        """
        wr = motion.fk()[0] if world is None else world[0]
        sj = self.mapping.slot_joints
        out = np.empty((wr.shape[0], self.slots.num_slots, 4))
        out[:] = quat.identity()
        has = sj >= 0
        out[:, has] = quat.mul(wr[:, sj[has]], quat.conj(self.canonical_rest[sj[has]]))
        src = nearest_ancestor(self.slots.parents, has)  # an absent slot: its nearest present ancestor's
        held = ~has & (src >= 0)
        out[:, held] = out[:, src[held]]
        return out

    def hips_positions(self, motion: Motion, world: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """World position of the hips joint per frame. (T, 3)"""
        wp = motion.fk()[1] if world is None else world[1]
        return wp[:, self.mapping.joint_for("hips")]

    def to_motion(self, slot_rotations: np.ndarray, hips_positions: np.ndarray, fps: float, name: str = "",
                  base: Motion | None = None) -> Motion:
        """A motion on this rig from per-slot rotations and a hips trajectory.

        Mapped joints take ``R_s * C_j``; other joints keep their rest rotation relative to their parent,
        or, given ``base`` (a clip on this very rig), its rotations and translations. The root is
        moved so the hips land on ``hips_positions``. Joints whose parent slot is not their rig parent (IK
        feet hanging from the root) are re-attached to where their slot chain puts them.

        Args:
            slot_rotations: (T, S, 4)
            hips_positions: (T, 3)
        """
        sk = self.skeleton
        t = slot_rotations.shape[0]
        rest_world = sk.rest_pose[0]
        world = np.empty((t, sk.num_joints, 4))
        local = np.empty((t, sk.num_joints, 4))
        for j in range(sk.num_joints):
            par = sk.parents[j]
            s = self.follow_slot[j]
            if s >= 0:
                world[:, j] = quat.mul(slot_rotations[:, s], self.canonical_rest[j])
                local[:, j] = world[:, j] if par < 0 else quat.mul(quat.conj(world[:, par]), world[:, j])
            else:
                if base is not None:
                    local[:, j] = base.rotations[:, j]
                elif par < 0:
                    local[:, j] = rest_world[0]
                else:
                    local[:, j] = sk.rest_rotations[j]
                world[:, j] = local[:, j] if par < 0 else quat.mul(world[:, par], local[:, j])
        local = quat.standardize(local)
        if base is not None:
            root, translations = base.root_positions.copy(), base.local_translations()
        else:
            root = np.broadcast_to(sk.rest_offsets[0], (t, 3)).copy()
            translations = self._reattach(world, slot_rotations, root)
        _, wp = sk.fk(local, root, translations)
        hips = self.mapping.joint_for("hips")
        root = root + (hips_positions - wp[:, hips])
        return Motion(sk, local, root, fps, translations, name)

    @cached_property
    def _reattached(self) -> list[tuple[int, int, int]]:
        """(joint, anchor joint, anchor slot) for joints whose slot parent's joint is not a rig ancestor."""
        sk, sj, slots = self.skeleton, self.mapping.slot_joints, self.slots
        out = []
        present_above = nearest_ancestor(slots.parents, sj >= 0, include_self=False)
        for j in range(sk.num_joints):
            s = self.mapping.joint_slots[j]
            if s < 0:
                continue
            ps = int(present_above[s])
            if ps < 0:
                continue
            k = int(sj[ps])
            followers = [i for i in range(sk.num_joints) if self.follow_slot[i] == ps]
            if any(sk.ancestor_matrix[f, j] for f in followers):
                continue
            out.append((j, k, ps))
        return sorted(out, key=lambda r: int(sk.depth[r[1]]))

    def _reattach(self, world: np.ndarray, slot_rotations: np.ndarray, root: np.ndarray) -> np.ndarray | None:
        if not self._reattached:
            return None
        sk = self.skeleton
        t = world.shape[0]
        tr = np.broadcast_to(sk.rest_offsets, (t, sk.num_joints, 3)).copy()
        # Positions only need world rotations and translations: recompute them after each re-attachment.
        p_can = self.canonical_positions
        for j, k, ps in self._reattached:
            wp = _positions_from_world(sk, world, root, tr)
            want = wp[:, k] + quat.rotate(slot_rotations[:, ps], p_can[j] - p_can[k])
            par = sk.parents[j]
            tr[:, j] = quat.rotate(quat.conj(world[:, par]), want - wp[:, par])
        return tr


def _positions_from_world(sk: Skeleton, world: np.ndarray, root: np.ndarray, translations: np.ndarray) -> np.ndarray:
    """Joint positions from world rotations and local translations. (T, J, 4), (T, 3), (T, J, 3) -> (T, J, 3)"""
    p = np.empty(world.shape[:2] + (3,))
    p[:, 0] = root
    for j in range(1, sk.num_joints):
        par = sk.parents[j]
        p[:, j] = p[:, par] + quat.rotate(world[:, par], translations[:, j])
    return p


def canonical_rig(skeleton: Skeleton, mapping: SlotMapping | None = None, motion: Motion | None = None,
                  overrides=None, deform_joints=None, shared_slots: np.ndarray | None = None) -> CanonicalRig:
    """Build the canonical T-pose of a rig.

    Args:
        skeleton: the rig.
        mapping: its slot mapping (mapped by name and structure when None).
        motion: a clip on this rig; used for the roll references only when the rest pose is not a
            standing pose (then required for a good result; without it the rest pose is trusted).
        overrides: user mapping override, passed to :func:`map_skeleton` when ``mapping`` is None.
        deform_joints: the joints carrying skin weights (a Character's), passed on the same way.
        shared_slots: the slots the other rig of a retargeting pair has, (S,) bool, or None. Each slot in it
            then aims at, and takes its roll from, slots in it first (see :func:`paired_rig`).
    """
    mapping = mapping or map_skeleton(skeleton, overrides=overrides, deform_joints=deform_joints)
    if mapping.skeleton is not skeleton and mapping.skeleton.names != skeleton.names:
        raise MappingError("the mapping was made for another skeleton")

    def reference_world():  # up to 400 frames of the clip; computed only for a rig not standing
        step = max(1, motion.num_frames // 400)
        return tuple(w[::step] for w in motion.fk())

    return _build(skeleton, mapping, reference_world if motion is not None and motion.num_frames else None,
                  shared_slots)


def _build(skeleton: Skeleton, mapping: SlotMapping, world, shared_slots, leaves_with=None) -> CanonicalRig:
    """canonical_rig's work. ``world``: None, the reference frames, or a function giving them;
    ``leaves_with``: shared slots to frame as leaves, as the other rig of the pair does, or None."""
    builder = _Builder(skeleton, mapping)
    plausible = builder.rest_is_plausible()
    builder.standing = plausible
    # After the standing check, which judges the rig's own frames.
    builder.shared = None if shared_slots is None else np.asarray(shared_slots, dtype=bool)
    if leaves_with is not None and builder.shared is not None:
        builder.leaves_with = np.asarray(leaves_with, dtype=bool) & builder.shared
    world = None if plausible or world is None else (world() if callable(world) else world)
    c = builder.build(world)
    return CanonicalRig(mapping, c, builder.follow_slot, plausible, "motion" if world is not None else "rest", world,
                        builder.leaves)


def paired_rig(rig: CanonicalRig, other_present: np.ndarray, other_leaves: np.ndarray | None = None) -> CanonicalRig:
    """``rig`` with frames made to agree with the other rig of a retargeting pair, for the slots both have.

    A joint's frame aims at the first slot of its aim list that the rig has, and takes its roll from the
    first reference it has. Two rigs with different slots can then measure the same joint against different
    bones: a spine aims at spine1 on a full rig and at the neck on a rig without spine1 and spine2, a hand
    takes its roll from index and pinky on one rig and from the elbow's hinge on a rig without fingers.
    Copying that joint's rotation then tilts it by the angle between the two bones (constant, and on the
    torso it moves everything above). Here every slot the other rig has too aims at, and takes its roll from,
    slots the other rig has first, so both rigs give it the same frame (the same rotation on the same
    character). Slots only this rig has keep their own frames: the network predicts them in those.

    A shared slot with none of its aims shared is framed by whatever each rig has below it. Where the other
    rig makes it a leaf (a hand whose fingers are gone, a head with eyes but no head end, a thumb whose one
    tip points far from a thumb), it is a leaf here too (``other_leaves``, when both rests are standing
    poses), and a leaf keeps its rest relation to its nearest shared ancestor rather than to a parent the
    other rig lacks (a head without its neck). Otherwise one rig aims the joint at its bone and the other keeps it at rest, and the copy turns
    it by the angle between them (P1 before stop 32: 6 degrees at Mixamo hands, 13 at the robot's head).

    Args:
        rig: one rig of the pair, as :func:`canonical_rig` built it.
        other_present: the slots the other rig has. (S,) bool
        other_leaves: the other rig's ``rest_pose_leaves`` (as built, not paired), or None. Taken only where
            this rig's rest is a standing pose too. (S,) bool

    Returns:
        ``rig`` itself when the other rig has every slot it has and no leaf it frames otherwise (nothing to
        agree on), else a new rig.
    """
    shared = rig.present & np.asarray(other_present, dtype=bool)
    leaves = None if other_leaves is None or not rig.rest_plausible else \
        np.asarray(other_leaves, dtype=bool) & shared
    if leaves is not None and rig.leaf_slots is not None and not (leaves & ~rig.leaf_slots).any():
        leaves = None
    if np.array_equal(shared, rig.present) and leaves is None:
        return rig
    return _build(rig.skeleton, rig.mapping, rig.reference_world, shared, leaves)


def frame_turns(paired: CanonicalRig, own: CanonicalRig) -> np.ndarray:
    """Per slot, the turn of a paired rig's frame against the rig's own frame, ``C'_j C_j^-1`` (identity for
    slots the rig lacks and for frames pairing left alone): a rotation measured in the paired frame, times
    this, is the same world rotation measured in the rig's own frame. (S, 4)"""
    sj = own.mapping.slot_joints
    out = np.tile(quat.identity(), (own.slots.num_slots, 1))
    has = sj >= 0
    out[has] = quat.mul(paired.canonical_rest[sj[has]], quat.conj(own.canonical_rest[sj[has]]))
    return quat.normalize(out)


class _Builder:
    def __init__(self, skeleton: Skeleton, mapping: SlotMapping):
        self.sk = skeleton
        self.mp = mapping
        self.slots = mapping.slots
        self.sj = mapping.slot_joints
        self.w0, self.p0 = skeleton.rest_pose
        self.size = max(float(np.ptp(self.p0, axis=0).max()), 1e-9)
        self.P = self.slots.positions
        self.follow_slot = self._followers()
        self.facing = self._rest_facing()
        # Whether the rest pose is a standing pose, once known (canonical_rig sets it before build).
        self.standing: bool | None = None
        # Slots the other rig of a pair has too (canonical_rig sets it), or None.
        self.shared: np.ndarray | None = None
        # Shared slots the other rig frames as leaves (paired_rig sets it), or None.
        self.leaves_with: np.ndarray | None = None
        # Slots framed as leaves, filled in by build. (S,) bool
        self.leaves = np.zeros(self.slots.num_slots, dtype=bool)

    def _shared_first(self, s: int, items: list, slots_of) -> list:
        """``items`` (aims or roll references of slot ``s``) with those whose slots the other rig has first."""
        if self.shared is None or not self.shared[s]:
            return items
        shared = [all(self.shared[a] for a in slots_of(it)) for it in items]
        return [it for it, ok in zip(items, shared) if ok] + [it for it, ok in zip(items, shared) if not ok]

    def _followers(self) -> np.ndarray:
        sk = self.sk
        follow = self.mp.joint_slots.copy()
        for j in range(1, sk.num_joints):
            if follow[j] >= 0:
                continue
            sibs = [k for k in sk.children[sk.parents[j]] if k != j and self.mp.joint_slots[k] >= 0]
            for k in sibs:
                if np.linalg.norm(self.p0[j] - self.p0[k]) < 1e-4 * self.size and \
                        self.slots.kinds[self.mp.joint_slots[k]] in ("body",) and \
                        self.slots.names[self.mp.joint_slots[k]].startswith("hand"):
                    follow[j] = self.mp.joint_slots[k]
        return follow

    def _rest_facing(self) -> np.ndarray:
        """Yaw taking the rest pose's body-left onto +X (identity when unknown). (4,)"""
        for a, b in (("upper_leg_l", "upper_leg_r"), ("clavicle_l", "clavicle_r"), ("upper_arm_l", "upper_arm_r"),
                     ("foot_l", "foot_r")):
            ja, jb = self.mp.joint_for(a), self.mp.joint_for(b)
            if ja >= 0 and jb >= 0:
                v = self.p0[ja] - self.p0[jb]
                v[1] = 0.0
                if np.linalg.norm(v) > 1e-3 * self.size:
                    return quat.between(v, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
        return quat.identity()

    def aim(self, s: int) -> tuple[np.ndarray, np.ndarray] | None:
        """(rig rest bone direction, canonical direction) for slot ``s``, or None."""
        j = self.sj[s]
        for a in self._shared_first(s, list(self.slots.aims[s]), lambda a: (a,)):
            k = self.sj[a]
            if k >= 0:
                d = self.p0[k] - self.p0[j]
                if np.linalg.norm(d) > 1e-4 * self.size:
                    return d, self.P[a] - self.P[s]
        # No mapped aim: a single child joint or end site is the bone's tip. It lies where the slot's first
        # aim would (a BVH foot's end site where its toe would be: forward and down), or, for a slot with
        # none (a last finger link), continues the parent's bone.
        tips = [self.sk.rest_offsets[c] for c in self.sk.children[j]]
        tips += [o for p, o in zip(self.sk.end_site_parents, self.sk.end_site_offsets) if p == j]
        tips = [t for t in tips if np.linalg.norm(t) > 1e-4 * self.size]
        ps = self.slots.parents[s]
        if len(tips) == 1 and ps >= 0:
            aims = self.slots.aims[s]
            canon = self.P[aims[0]] - self.P[s] if aims else self.P[s] - self.P[ps]
            rest = quat.rotate(self.w0[j], tips[0])
            # In a standing rest pose a tip far from that direction is not the bone (an end site at the
            # nose under a head): the slot is a leaf then.
            if self.standing and _angle_deg(quat.rotate(self.facing, rest), canon) > _TIP_LIMIT_DEG:
                return None
            return rest, canon
        return None

    def rest_is_plausible(self) -> bool:
        for name, limit in _PLAUSIBLE.items():
            s = self.slots.index(name)
            if self.sj[s] < 0:
                continue
            a = self.aim(s)
            if a is None:
                continue
            d = quat.rotate(self.facing, a[0])
            if _angle_deg(d, a[1]) > limit:
                return False
        return True

    def reference(self, s: int, world) -> tuple[np.ndarray, np.ndarray] | None:
        """(rig secondary in rest world coordinates, canonical secondary) for slot ``s``, or None."""
        j = self.sj[s]
        refs = self._shared_first(s, list(self.slots.twists[s]),
                                  lambda ref: ref[1:3] if ref[0] == "pair" else ref[1:4])
        for ref in refs:
            if ref[0] == "pair":
                ka, kb = self.sj[ref[1]], self.sj[ref[2]]
                if ka < 0 or kb < 0:
                    continue
                canon = self.P[ref[1]] - self.P[ref[2]]
                if world is None:
                    v = self.p0[ka] - self.p0[kb]
                else:
                    wr, wp = world
                    v = self._calibrate(j, wr, wp[:, ka] - wp[:, kb])
            else:
                ka, kb, kc = (self.sj[r] for r in ref[1:4])
                if min(ka, kb, kc) < 0:
                    continue
                canon = np.array(ref[4])
                if world is None:
                    v = np.cross(self.p0[kb] - self.p0[ka], self.p0[kc] - self.p0[kb])
                    if np.linalg.norm(v) < 0.05 * np.linalg.norm(self.p0[kb] - self.p0[ka]) * \
                            np.linalg.norm(self.p0[kc] - self.p0[kb]) + 1e-12:
                        # A straight limb has no bend plane: trust the rest pose's roll, carried along
                        # with the limb's swing from its canonical direction (an A-pose arm hangs down).
                        v = self._rest_roll(ref[1], ref[2], canon)
                else:
                    wr, wp = world
                    v = self._calibrate(j, wr, np.cross(wp[:, kb] - wp[:, ka], wp[:, kc] - wp[:, kb]))
            if v is not None and np.linalg.norm(v) > 1e-9:
                return v, canon
        return None

    def _rest_roll(self, sa: int, sb: int, canon: np.ndarray) -> np.ndarray:
        """The canonical hinge axis ``canon`` as a straight rest limb holds it: turned back through the yaw
        and the shortest swing from the limb's canonical direction (slot ``sa`` to ``sb``) to its rest
        direction; no swing in a T-pose, an A-pose arm's swing down."""
        d = self.p0[self.sj[sb]] - self.p0[self.sj[sa]]
        swing = quat.between(quat.rotate(self.facing, d), self.P[sb] - self.P[sa])
        return quat.rotate(quat.conj(self.facing), quat.rotate(quat.conj(swing), canon))

    def _calibrate(self, j: int, wr: np.ndarray, v: np.ndarray) -> np.ndarray | None:
        """A world reference vector seen from joint ``j`` averaged over frames, back in rest world coords.

        Frames weigh by the vector's length, so a straight knee (no bend axis) counts for little.
        """
        local = quat.rotate(quat.conj(wr[:, j]), v)
        mean = local.sum(axis=0)
        n = np.linalg.norm(v, axis=-1).sum()
        if n <= 0 or np.linalg.norm(mean) < 0.2 * n:
            return None
        return quat.rotate(self.w0[j], mean)

    def _shared_ancestor(self, j: int) -> int:
        """The nearest ancestor of joint ``j`` whose slot is shared, else its parent. (-1 for the root)"""
        a = int(self.sk.parents[j])
        while a >= 0:
            s = self.mp.joint_slots[a]
            if s >= 0 and self.shared[s]:
                return a
            a = int(self.sk.parents[a])
        return int(self.sk.parents[j])

    def build(self, world) -> np.ndarray:
        sk = self.sk
        c = np.empty((sk.num_joints, 4))
        k_of = {}
        for j in range(sk.num_joints):
            s = self.mp.joint_slots[j]
            par = sk.parents[j]
            if s < 0:
                fs = self.follow_slot[j]
                if fs >= 0 and self.sj[fs] in k_of:
                    c[j] = quat.mul(k_of[self.sj[fs]], self.w0[j])
                elif par < 0:
                    c[j] = self.w0[j]
                else:
                    c[j] = quat.mul(c[par], sk.rest_rotations[j])
                continue
            a = None if self.leaves_with is not None and self.leaves_with[s] else self.aim(s)
            r = self.reference(s, world)
            if a is None:
                # A leaf slot (eyes, jaw, head end): keep its rest relation to the parent; paired, to the
                # nearest ancestor whose slot the other rig has too, as the other rig does.
                self.leaves[s] = True
                anchor = self._shared_ancestor(j) if self.shared is not None and self.shared[s] else par
                k = quat.mul(c[anchor], quat.conj(self.w0[anchor])) if anchor >= 0 else self.facing
            elif r is None:
                fallback = quat.rotate(quat.conj(self.facing), np.array([0.0, 0.0, 1.0]))
                k = quat.align_frames(a[0], fallback, a[1], np.array([0.0, 0.0, 1.0]))
            else:
                k = quat.align_frames(a[0], r[0], a[1], r[1])
            k_of[j] = k
            c[j] = quat.mul(k, self.w0[j])
        return quat.normalize(c)
