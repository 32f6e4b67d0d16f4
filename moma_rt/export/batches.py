"""Training batches (numpy): windows of real clips, masked as a source character would see them, with the
FK table of a target character for the loss.

Masks (the paper's scheme, as inputs so ``forward`` stays deterministic):
- slots the source character lacks (its slot set, intersected with the clip's own);
- M random observed slots (M = 10 by default), either for the whole window or drawn per frame;
- with some probability, a random span of frames with every slot masked.
Mirroring (left/right swap across the sagittal plane) doubles the clips.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..features import mirror_rotations, mirror_slots
from ..slots import SlotSet
from .data import ClipData, Dataset, RigTable


@dataclass
class MaskConfig:
    random_slots: int = 10          # M, the paper's best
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


def pad_tables(rigs: list[RigTable], num_joints: int) -> dict[str, np.ndarray]:
    """Stack FK tables padded to ``num_joints``."""
    n = len(rigs)
    out = {"bones": np.zeros((n, num_joints, 3), np.float32), "bone_slot": np.zeros((n, num_joints), np.int64),
           "path": np.zeros((n, num_joints, num_joints), np.float32), "valid": np.zeros((n, num_joints), bool),
           "present": np.zeros((n, rigs[0].present.shape[0]), bool),
           "static": np.zeros((n,) + rigs[0].static.shape, np.float32)}
    for i, r in enumerate(rigs):
        j = r.bones.shape[0]
        out["bones"][i, :j] = r.bones
        out["bone_slot"][i, :j] = r.bone_slot
        out["path"][i, :j, :j] = r.path
        out["valid"][i, :j] = r.valid
        out["present"][i] = r.present
        out["static"][i] = r.static
    return out


class Sampler:
    """Draws training or validation batches from a Dataset."""

    def __init__(self, ds: Dataset, window: int, masks: MaskConfig, held_out: bool = False,
                 group_weights: dict[str, float] | None = None, seed: int = 0):
        self.slots: SlotSet = ds.slots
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
        n_rigs = len(self.rig_keys)
        rot = np.zeros((batch_size, win, s, 4), np.float32)
        truth = np.zeros_like(rot)
        mask = np.zeros((batch_size, win, s), np.float32)
        rig_of = np.zeros(batch_size, np.int64)
        slot_w = np.zeros((batch_size, s), np.float32)
        for b in range(batch_size):
            clip = self.clips[rng.choice(len(self.clips), p=self.clip_p)]
            t = clip.rotations.shape[0]
            start = int(rng.integers(0, max(t - win, 0) + 1))
            idx = np.minimum(np.arange(start, start + win), t - 1)  # short clips hold their last frame
            window = clip.rotations[idx]
            present = clip.present.copy()
            if rng.random() < m.mirror_prob:
                window = mirror_rotations(window, self.mirror)
                present = present[self.mirror]
            own = self.rig_index.get(clip.rig_key, -1)
            src = own if (own >= 0 and rng.random() < m.own_source_prob) else int(rng.integers(n_rigs))
            tgt = own if (own >= 0 and rng.random() < m.own_target_prob) else int(rng.integers(n_rigs))
            observed = present & self.tables["present"][src]
            obs = np.broadcast_to(observed, (win, s)).copy()
            candidates = np.flatnonzero(observed)
            candidates = candidates[candidates != self.hips]
            k = min(m.random_slots, len(candidates) // 2)  # small rigs (DeepMimic: 14) keep half their slots
            if k > 0:
                if rng.random() < m.per_frame_prob:
                    keys = rng.random((win, len(candidates)))
                    drop = np.argsort(keys, axis=1)[:, :k]
                    obs[np.arange(win)[:, None], candidates[drop]] = False
                else:
                    obs[:, rng.choice(candidates, size=k, replace=False)] = False
            if rng.random() < m.span_prob:
                length = int(rng.integers(1, m.max_span + 1))
                s0 = int(rng.integers(0, max(win - length, 0) + 1))
                obs[s0:s0 + length] = False
            rot[b] = np.where(obs[..., None], window, 0.0)
            mask[b] = obs
            truth[b] = window
            rig_of[b] = tgt
            # Rotations are compared where the clip has real data and the target has the slot.
            slot_w[b] = present & self.tables["present"][tgt]
        tb = self.tables
        bone_slot = tb["bone_slot"][rig_of]
        # Joints whose chain runs through a non-body slot the clip never had (fingers of a Bandai clip)
        # have no ground truth: leave them out of the loss.
        clip_has = slot_w > 0
        bone_ok = np.take_along_axis(clip_has, bone_slot, axis=1) | self.kind_body[bone_slot]
        path = tb["path"][rig_of]
        blocked = np.einsum("bij,bj->bi", path, (~bone_ok).astype(np.float32)) > 0
        joint_w = (tb["valid"][rig_of] & ~blocked).astype(np.float32)
        return Batch(rot, mask, tb["static"][rig_of], truth, tb["bones"][rig_of], bone_slot, path, joint_w, slot_w)
