"""A finished joint-to-slot mapping, and the user's override file."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import MappingError
from ..skeleton import Skeleton
from .slotset import SlotSet


@dataclass(frozen=True, eq=False)
class SlotMapping:
    """Which slot each joint of one skeleton fills.

    Attributes:
        skeleton: the mapped skeleton.
        slots: the super-skeleton.
        joint_slots: slot index of each joint, -1 where a joint fills none. (J,) int
        reasons: how each joint was decided, led by the rule that decided it ("override", "name",
            "structure", "topology", "deform-bone preference"), with what it read (the alias, the chain);
            or why it was left out ("ignored: control or helper joint", "override: no slot", ...).
        left_empty: slots a ``null`` override left empty on purpose (no other joint takes them).
    """

    skeleton: Skeleton
    slots: SlotSet
    joint_slots: np.ndarray
    reasons: tuple[str, ...]
    left_empty: tuple[str, ...] = ()

    @property
    def slot_joints(self) -> np.ndarray:
        """Joint index filling each slot, -1 where none does. (S,) int"""
        out = np.full(self.slots.num_slots, -1, dtype=np.int64)
        mapped = self.joint_slots >= 0
        out[self.joint_slots[mapped]] = np.flatnonzero(mapped)
        return out

    @property
    def present(self) -> np.ndarray:
        """Slots this skeleton fills. (S,) bool"""
        return self.slot_joints >= 0

    def joint_for(self, slot: str) -> int:
        """Joint filling ``slot``, or -1."""
        return int(self.slot_joints[self.slots.index(slot)])

    @property
    def coverage(self) -> float:
        """Fraction of the skeleton's joints that fill a slot."""
        return float(np.mean(self.joint_slots >= 0))

    def as_dict(self) -> dict[str, str | None]:
        return {n: (self.slots.names[s] if s >= 0 else None) for n, s in zip(self.skeleton.names, self.joint_slots)}

    def report(self) -> str:
        """A human-readable table: every joint, its slot and why; coverage; joints and slots left out."""
        names = self.skeleton.names
        width = max(len(n) for n in names)
        lines = [f"{'joint':<{width}}  {'slot':<12}  how it was decided"]
        for j, n in enumerate(names):
            s = self.joint_slots[j]
            lines.append(f"{n:<{width}}  {(self.slots.names[s] if s >= 0 else '-'):<12}  {self.reasons[j]}")
        left_out = [n for n, s in zip(names, self.joint_slots) if s < 0]
        body = [i for i, k in enumerate(self.slots.kinds) if k == "body"]
        missing_body = [self.slots.names[i] for i in body if not self.present[i]]
        lines.append("")
        lines.append(f"coverage: {int(np.sum(self.joint_slots >= 0))}/{len(names)} joints mapped "
                     f"({100 * self.coverage:.0f}%), {int(np.sum(self.present))}/{self.slots.num_slots} slots filled")
        lines.append(f"joints left out ({len(left_out)}): {', '.join(left_out) if left_out else 'none'}")
        lines.append(f"body slots not filled ({len(missing_body)}): "
                     f"{', '.join(missing_body) if missing_body else 'none'}")
        if self.left_empty:
            lines.append(f"slots left empty by a null override: {', '.join(self.left_empty)}")
        return "\n".join(lines)


def load_mapping_file(path: str | Path) -> dict[str, str | None]:
    """Read a user mapping override: JSON or TOML, ``{"joint name": "slot name" | null}``.

    A TOML file may hold the table at top level or under ``[mapping]``; ``"none"``/``""`` also mean no slot.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise MappingError(f"cannot read mapping file: {exc.strerror}", path=path) from None
    except UnicodeDecodeError:
        raise MappingError("mapping file is not UTF-8 text", path=path) from None
    from .. import limits
    limits.check_json_depth(text, path, "the mapping file")  # both parsers recurse on nesting
    if path.suffix.lower() == ".toml":
        import tomllib
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise MappingError(f"malformed TOML: {exc}", path=path) from None
    else:
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise MappingError(f"malformed JSON: {exc.msg}", path=path, line=exc.lineno) from None
    if isinstance(doc, dict) and isinstance(doc.get("mapping"), dict):
        doc = doc["mapping"]
    if not isinstance(doc, dict) or not all(isinstance(k, str) and (v is None or isinstance(v, str))
                                            for k, v in doc.items()):
        raise MappingError('a mapping file holds {"joint name": "slot name" or null}', path=path)
    return {k: (None if v in (None, "", "none", "None") else v) for k, v in doc.items()}
