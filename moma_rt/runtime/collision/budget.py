"""The source budget: how far the optimizer may take a motion from the source clip it was retargeted from.

Issue 11's goal "the motion stays the network's" is measured as the MSE against the source: the source's
joint positions and the output's, each relative to its hips and divided by its own rig's height (the
canonical T-pose's, the same definition on both sides), over the joints that fill the same slot
(``benchmarks/bench_collision.py`` and ``moma-eval`` P3 measure exactly this). The runtime has the
source, so it can hold that goal itself: with a :class:`SourceAnchor`, the optimizer chooses the penalty's
unit per clip (the ladder in :mod:`.optimizer`) and scales a correction down (:mod:`.clip`) so that the
output's MSE against the source is at most ``1 + source_budget`` times the input's.

This module knows joint indices and slot numbers only, no rig or file format: the Retargeter passes the
arrays (:func:`~moma_rt.runtime.retargeter.source_anchor`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...errors import InvalidDataError

# Fewer shared joints than this and the measure says nothing about a pose.
MIN_SHARED_JOINTS = 3


@dataclass(frozen=True)
class SourceAnchor:
    """The source clip's joint positions, placed on the target's joints that fill the same slot.

    Attributes:
        positions: per frame, each target joint's source counterpart minus the source's hips, in source
            heights; NaN at target joints no source joint shares a slot with. (T, J, 3)
        origin: the target's hips joint: target positions are taken relative to it.
        target_height: the height target positions are divided by (world units).
    """

    positions: np.ndarray
    origin: int
    target_height: float = 1.0

    def __post_init__(self) -> None:
        p = np.asarray(self.positions, dtype=np.float64)
        if p.ndim != 3 or p.shape[2] != 3:
            raise InvalidDataError(f"source anchor positions must be (T, J, 3), got {p.shape}")
        if not 0 <= int(self.origin) < p.shape[1]:
            raise InvalidDataError(f"source anchor origin {self.origin} outside 0..{p.shape[1] - 1}")
        if not self.target_height > 0:
            raise InvalidDataError(f"source anchor target_height must be positive, got {self.target_height!r}")
        object.__setattr__(self, "positions", p)
        object.__setattr__(self, "origin", int(self.origin))
        object.__setattr__(self, "target_height", float(self.target_height))

    @property
    def shared(self) -> np.ndarray:
        """Target joints with a source counterpart. (J,) bool"""
        return ~np.isnan(self.positions[0, :, 0]) if self.positions.shape[0] else np.zeros(0, dtype=bool)

    def mse(self, positions: np.ndarray) -> float:
        """Mean squared distance of target world joint positions (T, J, 3) to the source's, each relative to
        its hips and over its height, over the shared joints (heights squared)."""
        shared = self.shared
        rel = (positions[:, shared] - positions[:, self.origin:self.origin + 1]) / self.target_height
        d = rel - self.positions[:, shared]
        return float(np.mean(np.sum(d * d, axis=-1)))


    def displacement(self, positions: np.ndarray, base_positions: np.ndarray) -> float:
        """Mean squared distance between two target world poses (T, J, 3) over the shared joints, over the
        target's height (heights squared): how far a correction moved the motion."""
        d = (positions[:, self.shared] - base_positions[:, self.shared]) / self.target_height
        return float(np.mean(np.sum(d * d, axis=-1)))


def source_anchor(source_positions: np.ndarray, source_slots: np.ndarray, source_hips: int,
                  source_height: float, target_slots: np.ndarray, target_hips: int,
                  target_height: float) -> SourceAnchor | None:
    """The :class:`SourceAnchor` of a source clip for a target skeleton, matching joints by slot.

    Args:
        source_positions: the source's world joint positions. (T, Js, 3)
        source_slots, target_slots: each joint's slot, -1 for none. (Js,), (Jt,) int
        source_hips, target_hips: each side's hips joint.
        source_height, target_height: each side's height (its positions are divided by it).

    Returns:
        The anchor, or None when fewer than ``MIN_SHARED_JOINTS`` joints share a slot.
    """
    source_slots = np.asarray(source_slots, dtype=np.int64)
    target_slots = np.asarray(target_slots, dtype=np.int64)
    of_slot = {int(s): j for j, s in enumerate(source_slots.tolist()) if s >= 0}
    pairs = [(j, of_slot[int(s)]) for j, s in enumerate(target_slots.tolist()) if s >= 0 and int(s) in of_slot]
    if len(pairs) < MIN_SHARED_JOINTS or not source_height > 0:
        return None
    tj, sj = (np.array(x, dtype=np.int64) for x in zip(*pairs))
    src = np.asarray(source_positions, dtype=np.float64)
    out = np.full((src.shape[0], target_slots.shape[0], 3), np.nan)
    out[:, tj] = (src[:, sj] - src[:, source_hips:source_hips + 1]) / float(source_height)
    return SourceAnchor(out, target_hips, target_height)
