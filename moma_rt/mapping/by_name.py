"""The name rules: overrides, direct alias hits, and the names the structure around them resolves
(a sided "hip", a "shoulder", plain numbered "Leg" chains, fingers, the hips above the legs)."""

from __future__ import annotations

from ..errors import MappingError
from .names import _FINGERS


class NameRules:
    """Mixin of :class:`~moma_rt.mapping.state.MapperState`: the rules that read names."""

    def apply_overrides(self, overrides: dict[str, str | None], source, blocked: dict[str, str] | None = None) -> None:
        """Lock the user's choices. ``blocked``: slot -> nulled joint, the slots null overrides leave empty."""
        for joint, slot in overrides.items():
            if joint not in self.sk.names:
                raise MappingError(f"mapping names a joint the skeleton does not have: {joint!r}", path=source)
            j = self.sk.index(joint)
            if slot is None:
                self.locked[j] = True
                empty = [k for k, v in (blocked or {}).items() if v == joint]
                self.reason[j] = "override: no slot" + (f" (slot {empty[0]} left empty)" if empty else "")
                continue
            if slot not in self.slots.names:
                raise MappingError(f"mapping names an unknown slot {slot!r} (for joint {joint!r})", path=source)
            s = self.slots.index(slot)
            if s in self.slot_of:
                raise MappingError(f"mapping gives slot {slot!r} to two joints", path=source)
            self.slot_of[j] = s
            self.reason[j] = "override"
            self.locked[j] = True
        self.blocked = {self.slots.index(k) for k in (blocked or {})}
        # A nulled joint still stands where its slot is, for the chain rules below it.
        self.null_slot = {self.sk.index(v): self.slots.index(k) for k, v in (blocked or {}).items()}

    def _take(self, cands: list[int], cat: str, side: str | None, slot: str) -> None:
        j, how = self.pick(cands, cat, side)
        if j >= 0:
            self.assign(j, slot, self.note(j) + how)

    def by_names(self) -> None:
        # Sided limb names first: the hips are then found relative to the legs.
        for side in ("l", "r"):
            for cat in ("upper_leg", "lower_leg", "foot"):
                self._take([j for j in self.named(cat) if self.side[j] == side], cat, side, f"{cat}_{side}")
        self._hips()
        hips = self.joint_of("hips")
        # Direct, unambiguous limb and head names.
        direct = ("clavicle", "upper_arm", "lower_arm", "hand", "upper_leg", "lower_leg", "foot", "toe", "toe_end")
        for side in ("l", "r"):
            for cat in direct:
                self._take([j for j in self.named(cat) if self._side(j, hips) == side], cat, side, f"{cat}_{side}")
            self._resolve_shoulder(side, hips)
            self._resolve_hip_and_leg(side, hips)
            self._fingers(side, hips)
            self._take([j for j in self.named("eye") if self._side(j, hips) == side], "eye", side, f"eye_{side}")
        for cat in ("head", "jaw"):
            self._take(self.named(cat), cat, None, cat)
        heads = self.named("head_end")
        if heads:
            j = max(heads, key=lambda k: self.sk.depth[k])
            self.assign(j, "head_end", self.note(j))
        tails = sorted(self.named("tail"), key=lambda k: (self.sk.depth[k], self.parsed[k][3] or 0))
        for k, j in enumerate(tails[:4], start=1):
            self.assign(j, f"tail{k}", self.note(j) + f", tail joint {k} from the hips")

    def _side(self, j: int, hips: int) -> str | None:
        return self.side[j] if self.side[j] else (self.side_of(j, hips) if hips >= 0 else None)

    def _hips(self) -> None:
        cands = [j for j in self.named("hips") if self.side[j] is None]
        legs = [j for j in range(self.sk.num_joints)
                if self.cat[j] in ("upper_leg", "leg", "lower_leg", "foot") and not self.locked[j]]
        if cands:
            if legs:
                above = [c for c in cands if all(self.is_ancestor(c, l) for l in legs if self.side[l])]
                if above:
                    cands = above
            # The deepest hips-named joint above the legs (Elephant: Hips > Bip01_Pelvis).
            best = max(cands, key=lambda k: self.sk.depth[k])
            thighs = [self.joint_of(f"upper_leg_{s}") for s in ("l", "r")]
            thighs = [t for t in thighs if t >= 0]
            if thighs and not all(self.is_ancestor(best, t) for t in thighs):
                # Quaternius: "Hips" leads the spine while the legs hang from its parent "Body".
                self.assign(self.lca(thighs + [best]), "hips", "structure: where the thighs meet")
            else:
                self.assign(best, "hips", self.note(best) + (", the deepest above the legs" if len(cands) > 1 else ""))

    def _resolve_shoulder(self, side: str, hips: int) -> None:
        for j in self.named("shoulder"):
            if self._side(j, hips) != side or self.slot_of[j] >= 0:
                continue
            below = self.subtree(j)
            has_upper = any(self.cat[k] == "upper_arm" for k in below if k != j)
            self.assign(j, f"clavicle_{side}" if has_upper else f"upper_arm_{side}",
                        "name ('shoulder' above an upper arm: clavicle)" if has_upper else
                        "name ('shoulder' with no upper-arm name below: the upper arm)")

    def _resolve_hip_and_leg(self, side: str, hips: int) -> None:
        # A sided "hip" is the thigh unless a thigh-named joint hangs below it (then a pelvis link).
        for j in self.named("hips"):
            if self.slot_of[j] >= 0 or self._side(j, hips) != side or not self.side[j]:
                continue
            below = self.subtree(j)
            if any(self.cat[k] in ("upper_leg",) for k in below if k != j):
                self.reason[j] = "ignored: pelvis link (a sided 'hip' above a thigh)"
            else:
                self.assign(j, f"upper_leg_{side}", "name (a sided 'hip' with no thigh below: the thigh)")
        # Plain "Leg" names: walk down the chain and give each the next free leg slot.
        order = ["upper_leg", "lower_leg", "foot", "toe", "toe_end"]
        legs = sorted([j for j in self.named("leg") + self.named("foot") if self._side(j, hips) == side],
                      key=lambda k: (self.sk.depth[k], self.parsed[k][3] or 0))
        for j in legs:
            if self.slot_of[j] >= 0:
                continue
            # First free slot after the nearest mapped leg ancestor.
            start = 0
            for a in self.ancestors(j):
                s = self.slot_of[a] if self.slot_of[a] >= 0 else self.null_slot.get(a, -1)
                if s >= 0 and self.slots.names[s].rsplit("_", 1)[0] in order and self.slots.names[s].endswith(side):
                    start = order.index(self.slots.names[s].rsplit("_", 1)[0]) + 1
                    break
            if self.cat[j] == "foot":
                start = max(start, 2)
            # Only the very next slot: a second leg chain (crab, spider) must not scatter into this one.
            if start < len(order) and self.joint_of(f"{order[start]}_{side}") < 0:
                self.assign(j, f"{order[start]}_{side}", self.note(j) + ", the next joint down the leg")

    def _fingers(self, side: str, hips: int) -> None:
        hand = self.joint_of(f"hand_{side}")
        # Fingers hang from the hand, or beside it from the forearm (Quaternius: three palm joints).
        anchor = int(self.sk.parents[hand]) if hand > 0 else -1
        for f in _FINGERS:
            js = [j for j in self.named(f) if self._side(j, hips) == side and (anchor < 0 or self.is_ancestor(anchor, j))]
            # Order along the chain: depth first, then the name's number; keep the three nearest the hand.
            js = sorted(js, key=lambda k: (self.sk.depth[k], self.parsed[k][3] or 0))
            chain = []
            for j in js:
                if not chain or self.is_ancestor(chain[-1], j):
                    chain.append(j)
            for k, j in enumerate(chain[:3], start=1):
                self.assign(j, f"{f}{k}_{side}", self.note(j) + f", segment {k} from the hand")
            for j in chain[3:]:
                if self.slot_of[j] < 0:
                    self.reason[j] = "finger tip: no slot"
        if hand >= 0 and self.joint_of(f"middle1_{side}") < 0:
            # Wizard: Fist > Fist1 > Fist2 is a mitten of fingers; treat it as the middle finger.
            extra = sorted([j for j in self.named("hand") if j != hand and self.is_ancestor(hand, j)],
                           key=lambda k: self.sk.depth[k])
            for k, j in enumerate(extra[:3], start=1):
                self.assign(j, f"middle{k}_{side}", self.note(j) + ", below the hand: a mitten as the middle finger")
