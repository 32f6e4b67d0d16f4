"""The HIERARCHY section of a BVH file: joints, their OFFSETs and CHANNELS, End Sites.

Any rotation channel order per joint, with 0 to 3 rotation channels; position channels on any joint.
Errors name the file and the 1-based line.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InvalidDataError, ParseError, UnsupportedFormatError

# channel name (lower case) -> (is_rotation, axis index)
_CHANNEL_KINDS = {
    "xposition": (False, 0), "yposition": (False, 1), "zposition": (False, 2),
    "xrotation": (True, 0), "yrotation": (True, 1), "zrotation": (True, 2),
}
_AXIS_LETTERS = "XYZ"


@dataclass
class BvhJoint:
    name: str
    parent: int
    line: int
    offset: np.ndarray | None = None
    # (is_rotation, axis) per channel, in file order
    channels: list[tuple[bool, int]] = field(default_factory=list)
    has_channels: bool = False


def last_line(lines: list[str]) -> int:
    """1-based number of the last line that holds anything (1 for an empty file)."""
    for index in range(len(lines) - 1, -1, -1):
        if lines[index].strip():
            return index + 1
    return 1


def parse_float(token: str, what: str, path: Path, line: int) -> float:
    try:
        v = float(token)
    except ValueError:
        raise ParseError(f"{what}: {token!r} is not a number", path=path, line=line) from None
    if not np.isfinite(v):
        raise InvalidDataError(f"{what}: {token!r} is not finite", path=path, line=line)
    return v


def _tokenize_hierarchy(lines: list[str], path: Path) -> tuple[list[tuple], int]:
    """Hierarchy tokens ``(kind, value, line)`` up to the MOTION line, and that line's 0-based index."""
    tokens: list[tuple] = []
    for index, text in enumerate(lines):
        n = index + 1
        parts = text.split()
        i = 0
        while i < len(parts):
            word = parts[i]
            key = word.upper()
            if key == "MOTION":
                if i != 0 or len(parts) != 1:
                    raise ParseError("MOTION must stand on a line of its own", path=path, line=n)
                return tokens, index
            if key == "HIERARCHY":
                tokens.append(("hierarchy", None, n))
                i += 1
            elif key in ("ROOT", "JOINT"):
                rest = parts[i + 1:]
                brace = rest.index("{") if "{" in rest else len(rest)
                name = " ".join(rest[:brace])
                if not name:
                    raise ParseError(f"{word} without a name", path=path, line=n)
                tokens.append((key.lower(), name, n))
                i += 1 + brace
            elif key == "END":
                tokens.append(("end", None, n))
                i += 2 if i + 1 < len(parts) and parts[i + 1].upper() == "SITE" else 1
            elif word == "{":
                tokens.append(("open", None, n))
                i += 1
            elif word == "}":
                tokens.append(("close", None, n))
                i += 1
            elif key == "OFFSET":
                vals = parts[i + 1:i + 4]
                if len(vals) != 3:
                    raise ParseError(f"OFFSET needs 3 numbers, found {len(vals)}", path=path, line=n)
                offset = np.array([parse_float(v, "OFFSET", path, n) for v in vals])
                tokens.append(("offset", offset, n))
                i += 4
            elif key == "CHANNELS":
                if i + 1 >= len(parts):
                    raise ParseError("CHANNELS without a count", path=path, line=n)
                try:
                    count = int(parts[i + 1])
                except ValueError:
                    raise ParseError(f"CHANNELS count {parts[i + 1]!r} is not an integer",
                                     path=path, line=n) from None
                if not 0 <= count <= 6:
                    raise ParseError(f"CHANNELS count must be 0 to 6, got {count}", path=path, line=n)
                names = parts[i + 2:i + 2 + count]
                if len(names) != count:
                    raise ParseError(f"CHANNELS {count} lists {len(names)} channel names", path=path, line=n)
                channels = []
                for c in names:
                    kind = _CHANNEL_KINDS.get(c.lower())
                    if kind is None:
                        raise ParseError(f"unknown channel {c!r} (expected X/Y/Z position or rotation)",
                                         path=path, line=n)
                    if kind in channels:
                        raise ParseError(f"channel {c!r} given twice", path=path, line=n)
                    channels.append(kind)
                tokens.append(("channels", channels, n))
                i += 2 + count
            else:
                raise ParseError(f"unexpected {word!r} in HIERARCHY", path=path, line=n)
    raise ParseError("no MOTION section" if tokens else "no HIERARCHY found", path=path, line=last_line(lines))


def parse_hierarchy(lines: list[str], path: Path):
    """Joints, end sites and the 0-based index of the MOTION line, from the HIERARCHY section."""
    tokens, motion_line = _tokenize_hierarchy(lines, path)
    joints: list[BvhJoint] = []
    end_parents: list[int] = []
    end_offsets: list[np.ndarray] = []
    # Stack of open blocks: ("joint", index) or ("end", [offset or None]).
    stack: list[tuple[str, object]] = []
    pending: tuple[str, object, int] | None = None  # a ROOT/JOINT/End Site waiting for its "{"
    root_closed = False
    seen_hierarchy = False

    def fail(msg: str, line: int) -> None:
        raise ParseError(msg, path=path, line=line)

    for kind, value, line in tokens:
        if pending is not None and kind != "open":
            fail(f"expected '{{' after the {pending[0].upper()} on line {pending[2]}", line)
        if kind == "hierarchy":
            if seen_hierarchy or joints:
                fail("HIERARCHY given twice", line)
            seen_hierarchy = True
        elif kind == "root":
            if root_closed or stack:
                if root_closed:
                    raise UnsupportedFormatError("more than one ROOT: moma-rt reads one skeleton per file",
                                                 path=path, line=line)
                fail("ROOT inside another joint", line)
            pending = ("root", value, line)
        elif kind == "joint":
            if not stack or stack[-1][0] != "joint":
                fail("JOINT outside a ROOT or JOINT block", line)
            pending = ("joint", value, line)
        elif kind == "end":
            if not stack or stack[-1][0] != "joint":
                fail("End Site outside a joint", line)
            pending = ("end", None, line)
        elif kind == "open":
            if pending is None:
                fail("unexpected '{'", line)
            what, name, _ = pending
            pending = None
            if what == "end":
                stack.append(("end", [None, line]))
            else:
                parent = -1 if what == "root" else int(stack[-1][1])
                joints.append(BvhJoint(name=name, parent=parent, line=line))
                stack.append(("joint", len(joints) - 1))
        elif kind == "close":
            if not stack:
                fail("unmatched '}'", line)
            what, info = stack.pop()
            if what == "end":
                if info[0] is None:
                    fail("End Site without an OFFSET", line)
                end_parents.append(int(stack[-1][1]))
                end_offsets.append(info[0])
            else:
                joint = joints[int(info)]
                if joint.offset is None:
                    fail(f"joint {joint.name!r} has no OFFSET", line)
                if not stack:
                    root_closed = True
        elif kind == "offset":
            if not stack:
                fail("OFFSET outside a joint", line)
            what, info = stack[-1]
            if what == "end":
                if info[0] is not None:
                    fail("End Site has a second OFFSET", line)
                info[0] = value
            else:
                joint = joints[int(info)]
                if joint.offset is not None:
                    fail(f"joint {joint.name!r} has a second OFFSET", line)
                joint.offset = value
        elif kind == "channels":
            if not stack or stack[-1][0] != "joint":
                fail("CHANNELS outside a joint", line)
            joint = joints[int(stack[-1][1])]
            if joint.has_channels:
                fail(f"joint {joint.name!r} has a second CHANNELS line", line)
            joint.channels = value
            joint.has_channels = True
    motion_n = motion_line + 1
    if pending is not None:
        fail(f"expected '{{' after the {pending[0].upper()} on line {pending[2]}", motion_n)
    if stack:
        fail(f"{len(stack)} block(s) not closed before MOTION (missing '}}')", motion_n)
    if not joints:
        fail("HIERARCHY holds no ROOT", motion_n)
    return joints, end_parents, end_offsets, motion_line
