"""Training batches (numpy): windows of real clips, masked as a source character would see them, with the
FK table of a target character for the loss.

Masks (the paper's scheme, as inputs so ``forward`` stays deterministic):
- slots the source character lacks (its slot set, intersected with the clip's own);
- poorer skeletons: with some probability, whole patterns absent for the window (every finger, the distal
  finger links, spine links or the neck, toes, the head end);
- M random observed slots (M drawn from ``random_slots_min..random_slots``), either for the whole window or
  drawn per frame;
- with some probability, a random span of frames with every slot masked.
Leaf joints held still: with some probability the clip's fingers and end slots are held at the rest pose or
at one frame's pose, in the input and the truth alike, so predicting motion there is an error.
Mirroring (left/right swap across the sagittal plane) doubles the clips.

Model v2 input: unobserved tokens carry the heuristic fill (``moma_rt.fills``), computed over the window
with ``context`` extra frames on each side, as the runtime computes it over the whole clip.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import quat
from ..features import mirror_rotations, mirror_slots
from ..fills import heuristic_fill
from ..slots import SlotSet
from .data import ClipData, Dataset, RigTable


@dataclass
class MaskConfig:
    random_slots: int = 10          # M, the paper's best (the most drawn when random_slots_min is smaller)
    random_slots_min: int | None = None  # None: always M
    absent_prob: float = 0.0        # drop whole patterns of a poorer skeleton (fingers, spine links, ...)
    pattern_probs: dict | None = None  # per pattern of absent_patterns, how often it is dropped then (0.5)
    still_prob: float = 0.0         # hold the clip's fingers and end slots still (rest or one frame)
    context: int = 16               # frames of context on each side for the input's temporal fill
    per_frame_prob: float = 0.5     # draw the M slots per frame instead of per window
    span_prob: float = 0.25         # mask every slot over a span of frames
    max_span: int = 8
    own_source_prob: float = 0.3    # source character = the clip's own rig (reconstruction pairs)
    own_target_prob: float = 0.3    # target character = the clip's own rig
    mirror_prob: float = 0.5


@dataclass
class Batch:
    rotations: np.ndarray      # (B, W, S, 4) float32, zeros where masked
    source_mask: np.ndarray    # (B, W, S) float32
    target_static: np.ndarray  # (B, S, 4) float32
    truth: np.ndarray          # (B, W, S, 4) float32, the clip's rotations (what copy onto the target gives)
    bones: np.ndarray          # (B, J, 3) float32
    bone_slot: np.ndarray      # (B, J) int64
    path: np.ndarray           # (B, J, J) float32
    joint_weight: np.ndarray   # (B, J) float32, 1 for joints the loss uses
    slot_weight: np.ndarray    # (B, S) float32, slots whose rotation the loss compares
    target_rest: np.ndarray    # (B, S, 4) float32, the target's rest pose as slot rotations (served spine links)


def pad_tables(rigs: list[RigTable], num_joints: int) -> dict[str, np.ndarray]:
    """Stack FK tables padded to ``num_joints``."""
    n = len(rigs)
    out = {"bones": np.zeros((n, num_joints, 3), np.float32), "bone_slot": np.zeros((n, num_joints), np.int64),
           "path": np.zeros((n, num_joints, num_joints), np.float32), "valid": np.zeros((n, num_joints), bool),
           "present": np.zeros((n, rigs[0].present.shape[0]), bool),
           "static": np.zeros((n,) + rigs[0].static.shape, np.float32),
           "rest": np.zeros((n,) + rigs[0].rest.shape, np.float32)}
    for i, r in enumerate(rigs):
        j = r.bones.shape[0]
        out["bones"][i, :j] = r.bones
        out["bone_slot"][i, :j] = r.bone_slot
        out["path"][i, :j, :j] = r.path
        out["valid"][i, :j] = r.valid
        out["present"][i] = r.present
        out["static"][i] = r.static
        out["rest"][i] = r.rest
    return out


class Sampler:
    """Draws training or validation batches from a Dataset."""

    def __init__(self, ds: Dataset, window: int, masks: MaskConfig, held_out: bool = False,
                 group_weights: dict[str, float] | None = None, seed: int = 0, fill: bool = False,
                 mean_local: np.ndarray | None = None, coupling=None):
        self.slots: SlotSet = ds.slots
        self.fill = fill
        self.mean_local = mean_local
        self.coupling = coupling  # the fill's finger coupling (moma_rt.fills.FingerCoupling) or None
        self.window = window
        self.masks = masks
        self.rng = np.random.default_rng(seed)
        self.clips: list[ClipData] = ds.held_out_clips() if held_out else ds.train_clips()
        rigs = ds.held_out_rigs() + ds.train_rigs() if held_out else ds.train_rigs()
        if not self.clips or not rigs:
            raise ValueError("no clips or characters for this split")
        self.rig_keys = [r.key for r in rigs]
        self.num_joints = max(r.bones.shape[0] for r in ds.rigs.values())
        self.tables = pad_tables(rigs, self.num_joints)
        self.rig_index = {k: i for i, k in enumerate(self.rig_keys)}
        self.mirror = mirror_slots(self.slots)
        self.kind_body = np.array([k == "body" for k in self.slots.kinds])
        self.hips = self.slots.index("hips")
        self.patterns = absent_patterns(self.slots)
        self.pattern_probs = pattern_probabilities(masks.pattern_probs, self.patterns)
        kinds = self.slots.kinds
        self.leaf = np.array([k in ("finger", "end") for k in kinds])
        # Sampling weight per clip: group weight shared by the group's clips in proportion to length.
        groups = sorted({c.group for c in self.clips})
        gw = group_weights or {}
        w = np.zeros(len(self.clips))
        for g in groups:
            idx = [i for i, c in enumerate(self.clips) if c.group == g]
            lengths = np.array([max(self.clips[i].rotations.shape[0], 1) for i in idx], float)
            w[idx] = gw.get(g, 1.0) * lengths / lengths.sum()
        self.clip_p = w / w.sum()

    def sample(self, batch_size: int) -> Batch:
        rng, m = self.rng, self.masks
        s, win = self.slots.num_slots, self.window
        ctx = m.context if self.fill else 0
        span = win + 2 * ctx
        n_rigs = len(self.rig_keys)
        rot = np.zeros((batch_size, span, s, 4), np.float32)
        truth = np.zeros_like(rot)
        mask = np.zeros((batch_size, span, s), bool)
        rig_of = np.zeros(batch_size, np.int64)
        slot_w = np.zeros((batch_size, s), np.float32)
        for b in range(batch_size):
            clip = self.clips[rng.choice(len(self.clips), p=self.clip_p)]
            t = clip.rotations.shape[0]
            start = int(rng.integers(0, max(t - win, 0) + 1))
            # Short clips hold their last frame; the context frames are clamped to the clip.
            idx = np.clip(np.arange(start - ctx, start + win + ctx), 0, t - 1)
            window = clip.rotations[idx]
            present = clip.present.copy()
            if rng.random() < m.mirror_prob:
                window = mirror_rotations(window, self.mirror)
                present = present[self.mirror]
            if rng.random() < m.still_prob:
                window = self.hold_leaves(window, present, rng)
            own = self.rig_index.get(clip.rig_key, -1)
            src = own if (own >= 0 and rng.random() < m.own_source_prob) else int(rng.integers(n_rigs))
            tgt = own if (own >= 0 and rng.random() < m.own_target_prob) else int(rng.integers(n_rigs))
            observed = present & self.tables["present"][src]
            if rng.random() < m.absent_prob:
                observed = drop_patterns(observed, self.patterns, self.pattern_probs, rng)
            obs = np.broadcast_to(observed, (span, s)).copy()
            candidates = np.flatnonzero(observed)
            candidates = candidates[candidates != self.hips]
            top = min(m.random_slots, len(candidates) // 2)  # small rigs (DeepMimic: 14) keep half their slots
            low = top if m.random_slots_min is None else min(m.random_slots_min, top)
            k = int(rng.integers(low, top + 1)) if top > 0 else 0
            if k > 0:
                if rng.random() < m.per_frame_prob:
                    keys = rng.random((span, len(candidates)))
                    drop = np.argsort(keys, axis=1)[:, :k]
                    obs[np.arange(span)[:, None], candidates[drop]] = False
                else:
                    obs[:, rng.choice(candidates, size=k, replace=False)] = False
            if rng.random() < m.span_prob:
                length = int(rng.integers(1, m.max_span + 1))
                s0 = ctx + int(rng.integers(0, max(win - length, 0) + 1))
                obs[s0:s0 + length] = False
            rot[b] = np.where(obs[..., None], window, 0.0)
            mask[b] = obs
            truth[b] = window
            rig_of[b] = tgt
            # Rotations are compared where the clip has real data and the target has the slot.
            slot_w[b] = present & self.tables["present"][tgt]
        if self.fill:
            rot = heuristic_fill(rot, mask, self.slots, self.mean_local, self.coupling).astype(np.float32)
        keep = slice(ctx, ctx + win)
        rot, truth = np.ascontiguousarray(rot[:, keep]), np.ascontiguousarray(truth[:, keep])
        mask = mask[:, keep].astype(np.float32)
        tb = self.tables
        bone_slot = tb["bone_slot"][rig_of]
        # Joints whose chain runs through a non-body slot the clip never had (fingers of a Bandai clip)
        # have no ground truth: leave them out of the loss.
        clip_has = slot_w > 0
        bone_ok = np.take_along_axis(clip_has, bone_slot, axis=1) | self.kind_body[bone_slot]
        path = tb["path"][rig_of]
        blocked = np.einsum("bij,bj->bi", path, (~bone_ok).astype(np.float32)) > 0
        joint_w = (tb["valid"][rig_of] & ~blocked).astype(np.float32)
        return Batch(rot, mask, tb["static"][rig_of], truth, tb["bones"][rig_of], bone_slot, path, joint_w, slot_w,
                     tb["rest"][rig_of])

    def hold_leaves(self, window: np.ndarray, present: np.ndarray, rng) -> np.ndarray:
        """The window with its fingers and end slots held still relative to their parents: at the rest pose
        (identity local rotation) or at one frame's local rotation. (L, S, 4) -> (L, S, 4)"""
        out = window.astype(np.float64).copy()
        parents = self.slots.parents
        frame = None if rng.random() < 0.5 else int(rng.integers(window.shape[0]))
        for slot in np.flatnonzero(self.leaf & present):
            p = int(parents[slot])
            if frame is None:
                local = quat.identity()
            else:
                local = quat.mul(quat.conj(window[frame, p]), window[frame, slot])
            out[:, slot] = quat.mul(out[:, p], local)
        return quat.standardize(out).astype(np.float32)


def pattern_probabilities(given: dict | None, patterns: dict) -> dict[str, float]:
    """Per pattern of :func:`absent_patterns`, how often a window with absent patterns drops it: ``given``
    (``MaskConfig.pattern_probs``) where it names the pattern, else 0.5 (the rate before stop 23)."""
    unknown = set(given or {}) - set(patterns)
    if unknown:
        raise ValueError(f"masks.pattern_probs: unknown patterns {sorted(unknown)}; the patterns are "
                         f"{sorted(patterns)}")
    out = {name: float((given or {}).get(name, 0.5)) for name in patterns}
    bad = {k: v for k, v in out.items() if not 0.0 <= v <= 1.0}
    if bad:
        raise ValueError(f"masks.pattern_probs must lie in [0, 1]: {bad}")
    return out


def drop_patterns(observed: np.ndarray, patterns: dict, probs: dict, rng) -> np.ndarray:
    """``observed`` with, per pattern and with its probability, one of its alternatives (drawn uniformly)
    removed: a poorer skeleton. (S,) bool -> (S,) bool"""
    out = observed.copy()
    for name, alternatives in patterns.items():
        if rng.random() < probs[name]:
            out &= ~alternatives[int(rng.integers(len(alternatives)))]
    return out


def absent_patterns(slots: SlotSet) -> dict[str, list[np.ndarray]]:
    """What poorer skeletons lack, as alternatives per pattern: each a (S,) bool of the slots removed.

    fingers: every finger link; distal: finger links 2 and 3, or 3 only; spine: spine1, spine2, both, or the
    neck; toes: toes and toe ends, or toe ends only; head_end.
    """
    names, kinds = slots.names, slots.kinds

    def of(pred) -> np.ndarray:
        return np.array([bool(pred(n, k)) for n, k in zip(names, kinds)])

    def link(n: str) -> int:
        return int(n.rstrip("_lr")[-1]) if n.rstrip("_lr")[-1:].isdigit() else 0

    return {
        "fingers": [of(lambda n, k: k == "finger")],
        "distal": [of(lambda n, k: k == "finger" and link(n) >= 2), of(lambda n, k: k == "finger" and link(n) == 3)],
        "spine": [of(lambda n, k: n == "spine1"), of(lambda n, k: n == "spine2"),
                  of(lambda n, k: n in ("spine1", "spine2")), of(lambda n, k: n == "neck")],
        "toes": [of(lambda n, k: n.startswith("toe")), of(lambda n, k: n.startswith("toe_end"))],
        "head_end": [of(lambda n, k: n == "head_end")],
    }
