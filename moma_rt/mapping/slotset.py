"""The super-skeleton's slots: a versioned list (``moma_rt/data/slots_v1.json``) every model records.

A slot is a named place in one skeleton that holds every joint moma-rt knows (body, head end, jaw and eyes,
five three-joint fingers per hand, toes, a four-joint tail; quadruped legs use the arm and leg slots).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from functools import cached_property, lru_cache

import numpy as np

from ..errors import MappingError
from ..paths import PACKAGE_DIR

SLOTS_FILE = PACKAGE_DIR / "data" / "slots_v1.json"
_LINK_NUMBER = re.compile(r"\d+$")


def slot_chain(name: str) -> str:
    """The chain a slot lies on: its name without side and link number (``index2_l`` -> ``index``,
    ``spine1`` -> ``spine``, ``toe_end_l`` -> ``toe_end``)."""
    if name.endswith(("_l", "_r")):
        name = name[:-2]
    return _LINK_NUMBER.sub("", name)


@dataclass(frozen=True, eq=False)
class SlotSet:
    """The super-skeleton's slots, parents before children.

    Attributes:
        version: version string of the slot list; models record it.
        names: slot names. (S,)
        parents: parent slot index, -1 for hips. (S,) int
        positions: canonical T-pose joint positions of a character 1 unit tall (Y up, facing +Z, left +X). (S, 3)
        groups: body part of each slot ("torso", "head", "arm_l", "hand_l", "leg_l", "tail", ...). (S,)
        kinds: "body", "finger", "face", "end" or "tail". (S,)
        aims: per slot, the slots whose joints give its bone direction, first mapped one wins.
        twists: per slot, references fixing the roll about the bone: ("pair", a, b) or ("hinge", a, b, c, axis).
    """

    version: str
    names: tuple[str, ...]
    parents: np.ndarray
    positions: np.ndarray
    groups: tuple[str, ...]
    kinds: tuple[str, ...]
    aims: tuple[tuple[int, ...], ...]
    twists: tuple[tuple[tuple, ...], ...]
    document: dict = field(repr=False, default_factory=dict)

    @property
    def num_slots(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no slot named {name!r}") from None

    @cached_property
    def chains(self) -> tuple[str, ...]:
        """The chain of each slot (:func:`slot_chain`). (S,)"""
        return tuple(slot_chain(n) for n in self.names)

    @property
    def offsets(self) -> np.ndarray:
        """Canonical offset of each slot from its parent slot (hips: its position). (S, 3)"""
        off = self.positions.copy()
        has = self.parents >= 0
        off[has] -= self.positions[self.parents[has]]
        return off

    def to_json(self) -> str:
        """The slot list as the JSON a model's metadata carries."""
        return json.dumps(self.document, separators=(",", ":"))

    @classmethod
    def from_document(cls, doc: dict, source: str = "slot list") -> "SlotSet":
        try:
            rows = doc["slots"]
            names = tuple(str(r["name"]) for r in rows)
            index = {n: i for i, n in enumerate(names)}
            parents = np.array([-1 if r["parent"] is None else index[r["parent"]] for r in rows], dtype=np.int64)
            positions = np.array([r["position"] for r in rows], dtype=np.float64).reshape(len(rows), 3)
            aims = tuple(tuple(index[a] for a in r.get("aim", [])) for r in rows)
            twists = []
            for r in rows:
                opts = []
                for t in r.get("twist", []):
                    if t[0] == "pair":
                        opts.append(("pair", index[t[1]], index[t[2]]))
                    elif t[0] == "hinge":
                        opts.append(("hinge", index[t[1]], index[t[2]], index[t[3]], tuple(float(x) for x in t[4])))
                    else:
                        raise ValueError(f"unknown twist reference {t[0]!r}")
                twists.append(tuple(opts))
            slots = cls(str(doc["version"]), names, parents, positions,
                        tuple(str(r["group"]) for r in rows), tuple(str(r["kind"]) for r in rows),
                        aims, tuple(twists), doc)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise MappingError(f"malformed {source}: {exc}") from None
        if np.any(parents[1:] >= np.arange(1, len(names))) or parents[0] != -1:
            raise MappingError(f"malformed {source}: parents must come before children")
        return slots

    @classmethod
    def from_json(cls, text: str, source: str = "slot list") -> "SlotSet":
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise MappingError(f"malformed {source}: {exc}") from None
        return cls.from_document(doc, source)


@lru_cache(maxsize=1)
def default_slots() -> SlotSet:
    """The slot set this version of moma-rt ships (``slots_v1.json``)."""
    return SlotSet.from_json(SLOTS_FILE.read_text(encoding="utf-8"), str(SLOTS_FILE))
