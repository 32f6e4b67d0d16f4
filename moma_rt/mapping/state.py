"""The working state of one mapping: a slot per joint and why, and the tree and geometry helpers the
rules share (ancestors, chains, the body's left in the rest pose, choosing among candidates)."""

from __future__ import annotations

import numpy as np

from ..errors import MappingError
from ..quat import rotate as _rotate
from ..skeleton import Skeleton
from .names import RANK_DEFORM, parse_name
from .slotset import SlotSet

# Categories whose competing candidates must be told apart (else a MappingError names them).
KEY_CATEGORIES = ("clavicle", "upper_arm", "lower_arm", "hand", "upper_leg", "lower_leg", "foot", "head")


class MapperState:
    """Working state of one mapping: slot per joint, and why."""

    def __init__(self, skeleton: Skeleton, slots: SlotSet, deform: np.ndarray | None = None):
        """``deform``: per joint, whether it carries skin weights (None: unknown, a Motion's skeleton)."""
        self.sk = skeleton
        self.slots = slots
        self.slot_of = [-1] * skeleton.num_joints
        self.reason = ["no slot for this name"] * skeleton.num_joints
        self.locked = [False] * skeleton.num_joints
        self.blocked: set[int] = set()  # slots a null override leaves empty
        self.null_slot: dict[int, int] = {}  # nulled joint -> the slot left empty
        self.names = [parse_name(n) for n in skeleton.names]
        self.parsed = [(p.raw, p.base, p.side, p.number) for p in self.names]
        self.cat = [p.category for p in self.names]
        self.side = [p.side for p in self.names]
        self.rank = [p.rank for p in self.names]
        self.deform = deform
        if deform is not None and deform.any():
            self.rank = [RANK_DEFORM if deform[j] else r for j, r in enumerate(self.rank)]
        rest_pos = skeleton.rest_pose[1]
        self.rest_pos = rest_pos
        self.left = np.array([1.0, 0.0, 0.0])
        self.size = max(float(np.ptp(rest_pos, axis=0).max()), 1e-9)
        for j, c in enumerate(self.cat):
            if c == "ignore":
                note = self.names[j].note
                self.reason[j] = note if note.startswith("ignored") else "ignored: helper or non-body joint"

    # -- helpers -----------------------------------------------------------------------------------------

    def joint_of(self, slot: str) -> int:
        s = self.slots.index(slot)
        for j, v in enumerate(self.slot_of):
            if v == s:
                return j
        return -1

    def assign(self, j: int, slot: str, how: str) -> bool:
        if j < 0 or self.locked[j] or self.slot_of[j] >= 0:
            return False
        s = self.slots.index(slot)
        if s in self.slot_of or s in self.blocked:
            return False
        self.slot_of[j] = s
        self.reason[j] = how
        return True

    def ancestors(self, j: int) -> list[int]:
        return self.sk.ancestors(j)

    def is_ancestor(self, a: int, j: int) -> bool:
        return bool(self.sk.ancestor_matrix[a, j])

    def subtree(self, j: int) -> np.ndarray:
        return np.flatnonzero(self.sk.ancestor_matrix[j])

    def path(self, top: int, bottom: int) -> list[int]:
        """Joints strictly between ``top`` and ``bottom`` (top is an ancestor), top to bottom."""
        up = self.sk.ancestors(bottom)
        return (up[:up.index(top)] if top in up else [j for j in up if j > 0])[::-1]

    def lca(self, joints: list[int]) -> int:
        common = None
        for j in joints:
            chain = {j, *self.ancestors(j)}
            common = chain if common is None else common & chain
        if not common:
            return 0
        return max(common, key=lambda k: int(self.sk.depth[k]))

    def named(self, category: str, side: str | None = None) -> list[int]:
        return [j for j, c in enumerate(self.cat) if c == category and (side is None or self.side[j] == side)
                and not self.locked[j]]

    def side_of(self, j: int, hips: int) -> str | None:
        """Side from the name, else from the rest position relative to the hips along the body's left."""
        if self.side[j]:
            return self.side[j]
        d = float(np.dot(self.subtree_centre(j) - self.rest_pos[hips], self.left))
        if abs(d) < 0.02 * self.size:
            return None
        return "l" if d > 0 else "r"

    def subtree_centre(self, j: int) -> np.ndarray:
        return self.rest_pos[self.subtree(j)].mean(axis=0)

    def detect_left(self, hips: int, legs: list[int]) -> None:
        """The body's left in the rest pose, for rigs without side names: across the two legs, oriented
        by the feet pointing forward (left = up x forward); glTF's +X when the legs say nothing."""
        if len(legs) != 2:
            return
        a, b = (self.subtree_centre(k) for k in legs)
        lateral = a - b
        lateral[1] = 0.0
        if np.linalg.norm(lateral) < 1e-3 * self.size:
            return
        lateral /= np.linalg.norm(lateral)
        fwd = np.zeros(3)
        ends = np.asarray(self.sk.end_site_parents)
        for k in legs:
            chain = self._single_chain(k)
            # Toes (joints or end sites) lie ahead of the last joint of the leg; else the last bone.
            last = chain[-1]
            tips = [self.rest_pos[c] for c in self.subtree(last) if c != last]
            tips += [self.rest_pos[last] + _rotate(self.sk.rest_pose[0][last], o)
                     for o in np.asarray(self.sk.end_site_offsets)[ends == last]] if len(ends) else []
            if tips:
                fwd += np.mean(tips, axis=0) - self.rest_pos[last]
            elif len(chain) >= 2:
                fwd += self.rest_pos[chain[-1]] - self.rest_pos[chain[-2]]
        fwd[1] = 0.0
        fwd -= np.dot(fwd, lateral) * lateral
        if np.linalg.norm(fwd) < 1e-3 * self.size:
            left = lateral if np.dot(lateral, self.left) >= 0 else -lateral
        else:
            left = np.cross(np.array([0.0, 1.0, 0.0]), fwd / np.linalg.norm(fwd))
        self.left = left

    # -- rules ------------------------------------------------------------------------------------------

    def note(self, j: int) -> str:
        """What joint ``j``'s name said, for the report: "name (alias 'thigh')"."""
        return f"name ({self.names[j].note})"

    def pick(self, cands: list[int], category: str, side: str | None = None) -> tuple[int, str]:
        """The joint to take among name candidates for one slot, and how it was chosen.

        Candidates along one chain (Wizard's Fist > Fist1 > Fist2, SMPL's wrist > hand) resolve to the
        one nearest the root. Separate chains are told apart by rank: a joint carrying skin weights beats
        a control duplicate, a plain name an FK/ORG one. Chains still tied, for a key category, raise a
        MappingError that names them, unless they are siblings on one pivot (Quaternius' three palms).
        """
        if not cands:
            return -1, ""
        roots = [c for c in cands if not any(o != c and self.is_ancestor(o, c) for o in cands)]
        how = ""
        if len(roots) > 1:
            best = {r: min(self.rank[c] for c in cands if self.is_ancestor(r, c)) for r in roots}
            top = min(best.values())
            kept = [r for r in roots if best[r] == top]
            if len(kept) < len(roots):
                beaten = [self.sk.names[r] for r in roots if r not in kept]
                why = "skin weights" if top == RANK_DEFORM else "a plain name"
                how = f"; deform-bone preference ({why}) over {', '.join(beaten)}"
            roots = kept
        if len(roots) > 1 and category in KEY_CATEGORIES:
            pivots = self.rest_pos[roots]
            siblings = len({int(self.sk.parents[r]) for r in roots}) == 1
            if not siblings or np.ptp(pivots, axis=0).max() > 1e-3 * self.size:
                slot = f"{category}_{side}" if side else category
                raise MappingError(f"ambiguous mapping for slot {slot!r}: candidates "
                                   f"{', '.join(repr(self.sk.names[r]) for r in roots)}; give a mapping file "
                                   f"naming one of them (or pass the character's skinned joints)")
        j = min(roots, key=lambda k: (self.sk.depth[k], k))
        return j, how
