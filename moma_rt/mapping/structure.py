"""The structure rules: spine, neck and head along the chain from the hips to the arms; limb chains
filled between named joints; for rigs whose names say nothing, the whole body from the tree and the rest
geometry; and the final check that each slot's joint lies below its parent slot's joint."""

from __future__ import annotations

import numpy as np

from ..errors import MappingError


class StructureRules:
    """Mixin of :class:`~moma_rt.mapping.state.MapperState`: the rules that read the tree and rest pose."""

    def by_structure(self) -> None:
        hips = self.joint_of("hips")
        if hips < 0:
            # No hips name (DeepMimic's "root", girl's "Root"): where the two legs meet.
            legs = [self.joint_of(f"upper_leg_{s}") for s in ("l", "r")]
            if not all(j >= 0 for j in legs):
                return
            hips = self.lca(legs)
            if not self.assign(hips, "hips", "structure: where the thighs meet"):
                return
        arm_joints = {s: [self.joint_of(f"{c}_{s}") for c in ("clavicle", "upper_arm", "lower_arm", "hand")]
                      for s in ("l", "r")}
        tops = []
        for s in ("l", "r"):
            js = [j for j in arm_joints[s] if j >= 0]
            if js:
                tops.append(min(js, key=lambda k: self.sk.depth[k]))
        head = self.joint_of("head")
        chest = -1
        if len(tops) == 2:
            chest = self.lca(tops)
            # 3ds Max Biped hangs the clavicles from the neck: the chest is the joint below it.
            while chest > 0 and self.cat[chest] == "neck" and chest != hips:
                chest = int(self.sk.parents[chest])
        elif head >= 0:
            chest = int(self.sk.parents[head])
        if chest >= 0 and chest != hips and self.is_ancestor(hips, chest):
            self.assign(chest, "spine2", "structure: the chest, where the arms branch")
            between = [j for j in self.path(hips, chest) if not self.locked[j] and self.cat[j] != "ignore"]
            for j, slot in zip(between, ("spine", "spine1")):
                self.assign(j, slot, "structure: spine chain from the hips to the chest")
            if head < 0:
                up = [k for k in self.sk.children[chest] if k not in tops and self.cat[k] != "ignore"
                      and not self.locked[k]]
                if up:
                    self._neck_and_head(max(up, key=lambda k: len(self.subtree(k))), "structure")
                head = self.joint_of("head")
            if head >= 0 and self.is_ancestor(chest, head):
                necks = [j for j in self.path(chest, head) if not self.locked[j]]
                if necks:
                    self.assign(necks[0], "neck", "structure: first joint from the chest to the head")
        if head >= 0 and self.joint_of("head_end") < 0:
            kids = [k for k in self.sk.children[head] if self.slot_of[k] < 0 and not self.sk.children[k]
                    and self.cat[k] in (None, "head_end")]
            central = [k for k in kids if abs(self.rest_pos[k, 0] - self.rest_pos[head, 0]) < 0.02 * self.size]
            if len(central) == 1:
                self.assign(central[0], "head_end", "structure: the leaf above the head")
        # Limb chains whose names gave only part of them (e.g. numbered legs): fill by position in chain.
        for s in ("l", "r"):
            self._fill_chain(s, ("clavicle", "upper_arm", "lower_arm", "hand"))
            self._fill_chain(s, ("upper_leg", "lower_leg", "foot", "toe", "toe_end"))

    def _neck_and_head(self, j: int, rule: str) -> None:
        """The chain above the chest, from ``j``: the head ends it, the neck starts it.

        A leaf a head's length above its parent with no end site is the head's tip (glTF's HeadTop_End),
        so the head is the joint below it; short segments (Rigify's spine.004-.006) are neck and head.
        """
        chain = [j]
        while True:
            kids = [k for k in self.sk.children[chain[-1]] if self.cat[k] != "ignore" and not self.locked[k]]
            if len(kids) != 1:
                break
            chain.append(kids[0])
        head = len(chain) - 1
        last = chain[-1]
        has_end_site = bool(np.any(np.asarray(self.sk.end_site_parents) == last))
        if head >= 1 and not self.sk.children[last] and not has_end_site and \
                np.linalg.norm(self.rest_pos[last] - self.rest_pos[chain[-2]]) > 0.07 * self.size:
            self.assign(last, "head_end", f"{rule}: tip above the head")
            head -= 1
        self.assign(chain[head], "head", f"{rule}: the head ends the spine")
        if head >= 1:
            self.assign(chain[0], "neck", f"{rule}: first joint from the chest to the head")

    def _fill_chain(self, side: str, order: tuple[str, ...]) -> None:
        """Fill gaps in a limb chain between two mapped joints with the unmapped joints between them."""
        mapped = [(k, self.joint_of(f"{c}_{side}")) for k, c in enumerate(order)]
        known = [(k, j) for k, j in mapped if j >= 0]
        for (k0, j0), (k1, j1) in zip(known, known[1:]):
            if k1 - k0 < 2 or not self.is_ancestor(j0, j1):
                continue
            between = [j for j in self.path(j0, j1) if self.slot_of[j] < 0 and not self.locked[j]]
            for j, c in zip(between, order[k0 + 1:k1]):
                self.assign(j, f"{c}_{side}", "structure: between named joints of the limb")
        # A leaf directly below the last mapped leg/arm joint continues the chain (Toe_End, finger tips).
        if known and order[0] == "upper_leg":
            k, j = known[-1]
            if k < len(order) - 1:
                kids = [c for c in self.sk.children[j] if self.slot_of[c] < 0 and not self.locked[c]
                        and self.cat[c] in (None, "toe", "toe_end", "leg")]
                if len(kids) == 1:
                    self.assign(kids[0], f"{order[k + 1]}_{side}", "structure: next joint down the leg")

    def by_topology(self) -> None:
        """For rigs without usable names: the hips, legs, spine, arms and head from the tree and rest pose.

        Legs are the chains from the hips downward, arms the chains sideways from the top of the spine; in
        each limb the two longest consecutive bones are thigh and shin (upper and lower arm), so a pelvis
        link before the thigh or a clavicle before the upper arm is told apart by length.
        """
        mapped_body = sum(1 for s in self.slot_of if s >= 0)
        if mapped_body >= 8:
            return
        sk = self.sk
        up = self.rest_pos[:, 1]
        nsub = self.sk.ancestor_matrix.sum(axis=1)
        hips = self.joint_of("hips")

        def lowest(k):
            return float(up[self.subtree(k)].min())

        def highest(k):
            return float(up[self.subtree(k)].max())

        if hips < 0:
            # The first joint (from the root) where two chains go down and one up: two legs and a spine
            # (leaf IK targets beside the feet are no legs); else the first with three child subtrees.
            def splits(j):
                kids = [k for k in sk.children[j] if self.cat[k] != "ignore"]
                down = [k for k in kids if nsub[k] >= 2 and lowest(k) < up[j] - 0.15 * self.size]
                return len(down) >= 2 and any(highest(k) > up[j] + 0.1 * self.size for k in kids if k not in down)

            cands = [j for j in range(sk.num_joints) if splits(j)] or \
                [j for j in range(sk.num_joints) if len([k for k in sk.children[j] if self.cat[k] != "ignore"]) >= 3]
            if not cands or not self.assign(cands[0], "hips", "topology: where the legs and the spine split"):
                return
            hips = cands[0]
        # Locked joints (a null override) still shape the tree: a nulled thigh's leg is still a leg.
        kids = [k for k in sk.children[hips] if self.cat[k] != "ignore"]
        if not kids:
            return

        spine_root = max(kids, key=lambda k: (highest(k), nsub[k]))
        legs = [k for k in kids if k != spine_root and lowest(k) < up[hips] - 0.1 * self.size]
        if len(legs) > 2:
            floor = min(lowest(k) for k in legs)
            legs = [k for k in legs if lowest(k) < floor + 0.05 * self.size]
        if len(legs) > 2:
            raise MappingError("ambiguous legs: more than two chains go down from the hips "
                               f"({', '.join(repr(sk.names[k]) for k in legs)}); give a mapping file")
        if not any(self.side[k] for k in legs):
            self.detect_left(hips, legs)
        for k in legs:
            side = self.side_of(k, hips)
            if side is None:
                continue
            chain = self._single_chain(k)
            i = self._longest_pair(chain)
            for j, c in zip(chain[i:], ("upper_leg", "lower_leg", "foot", "toe", "toe_end")):
                self.assign(j, f"{c}_{side}", "topology: leg chain down from the hips")
        # Up the spine to the first joint with arms: at least two side branches.
        j = spine_root
        chain = []
        while True:
            chain.append(j)
            ks = [k for k in sk.children[j] if self.cat[k] != "ignore"]
            sides = [k for k in ks if self.side_of(k, hips) is not None]
            if len(ks) >= 3 or (len(ks) >= 2 and len(sides) >= 2):
                break
            if not ks:
                return
            j = max(ks, key=lambda k: nsub[k])
        chest = chain[-1]
        self.assign(chest, "spine2", "topology: the chest, where the arms branch")
        for jj, slot in zip(chain[:-1], ("spine", "spine1")):
            self.assign(jj, slot, "topology: spine chain up from the hips")
        ks = [k for k in sk.children[chest] if self.cat[k] != "ignore"]
        arms = [k for k in ks if self.side_of(k, hips) is not None]
        centre = [k for k in ks if k not in arms]
        for k in arms:
            side = self.side_of(k, hips)
            chain_a = self._single_chain(k)
            # The upper arm is the first joint out from the body's midline; a clavicle starts on it.
            lateral = [abs(float(np.dot(self.rest_pos[c] - self.rest_pos[chest], self.left))) for c in chain_a]
            i = next((n for n, d in enumerate(lateral) if d > 0.05 * self.size), 0)
            i = min(i, max(len(chain_a) - 2, 0))
            if i >= 1:
                self.assign(chain_a[i - 1], f"clavicle_{side}", "topology: arm chain, the joint before the upper arm")
            for jj, c in zip(chain_a[i:], ("upper_arm", "lower_arm", "hand")):
                self.assign(jj, f"{c}_{side}", "topology: arm chain sideways from the chest")
        if centre:
            self._neck_and_head(max(centre, key=lambda k: highest(k)), "topology")

    def _longest_pair(self, chain: list[int]) -> int:
        """Index in a limb chain of the joint that starts its two longest consecutive bones (upper arm and
        forearm after a clavicle, thigh and shin after a pelvis link)."""
        if len(chain) < 3:
            return 0
        p = self.rest_pos[chain]
        bones = np.linalg.norm(np.diff(p, axis=0), axis=1)
        return int(np.argmax(bones[:-1] + bones[1:]))

    def _single_chain(self, j: int) -> list[int]:
        """``j`` and its descendants while each has one child (a hand or foot with several digits ends it)."""
        chain = [j]
        while True:
            ks = [k for k in self.sk.children[chain[-1]] if self.cat[k] != "ignore"]
            if len(ks) != 1:
                return chain
            chain.append(ks[0])

    def resolve_conflicts(self) -> None:
        """Drop mappings that contradict the slot tree: a slot's joint must lie below its parent slot's
        joint in the rig (IK feet under the root are the one allowed exception: they only need the hips)."""
        changed = True
        while changed:
            changed = False
            for j, s in enumerate(self.slot_of):
                if s < 0 or self.locked[j]:
                    continue
                p = int(self.slots.parents[s])
                while p >= 0 and self.joint_of(self.slots.names[p]) < 0:
                    p = int(self.slots.parents[p])
                if p < 0:
                    continue
                pj = self.joint_of(self.slots.names[p])
                if self.is_ancestor(pj, j) or (self.slots.kinds[s] == "finger" and pj > 0
                                               and self.is_ancestor(int(self.sk.parents[pj]), j)):
                    continue
                name = self.slots.names[s]
                if name.startswith(("foot_", "toe_", "hand_")) and self.is_ancestor(self.joint_of("hips"), j) \
                        or name.startswith(("foot_", "toe_")):
                    continue
                self.slot_of[j] = -1
                self.reason[j] = f"dropped: not below the joint of slot {self.slots.names[p]!r}"
                changed = True
