"""BVH (Biovision hierarchy) motion: read into a :class:`~moma_rt.motion.Motion` (the HIERARCHY section in
:mod:`moma_rt.io.bvh_hierarchy`; :func:`~moma_rt.io.bvh_write.write_bvh` writes one back).

Reading follows the BVH semantics that real exporters rely on:

- any rotation channel order per joint, with 0 to 3 rotation channels; the rotation is the product of the
  per-channel axis rotations in channel order (``R = R_c0 @ R_c1 @ R_c2``, the last channel applied to a
  vector first);
- position channels are allowed on any joint and *replace* that joint's OFFSET as its local translation,
  axis by axis (an axis without a channel keeps the OFFSET's value). Bandai files give every joint 6
  channels; the ``Hips`` child of ``joint_Root`` carries the real trajectory in its position channels.
- the root's position channels give ``Motion.root_positions``; a root without them stays at its OFFSET;
- ``Motion.translations`` is kept only when some non-root joint's animated translation differs from its
  OFFSET by more than ``1e-6`` times the skeleton's size somewhere in the clip, else it is None;
- End Sites become ``Skeleton.end_site_parents`` / ``end_site_offsets``.

The MOTION block is parsed with vectorised numpy: one split of the whole block, token counts per line from
a byte scan, and one float conversion. Python never touches a value one by one unless it is looking for the
line of an error.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .. import limits, quat
from ..errors import InvalidDataError, MomaError, ParseError, UnsupportedFormatError
from ..frames import AXIS_VECTORS, to_y_up
from ..motion import Motion
from ..skeleton import Skeleton
from .bvh_hierarchy import BvhJoint, last_line, parse_hierarchy


# ASCII whitespace as bytes.split() understands it: the byte scan below must agree with the split.
_WHITESPACE = np.zeros(256, dtype=bool)
_WHITESPACE[[9, 10, 11, 12, 13, 32]] = True
# Control bytes that never occur in a text file (everything below 0x20 except tab, LF, VT, FF, CR; and DEL).
_CONTROL = np.zeros(256, dtype=bool)
_CONTROL[[b for b in range(32) if b not in (9, 10, 11, 12, 13)] + [127]] = True

_FRAMES_RE = re.compile(r"^\s*frames\s*:?\s*(\S+)\s*$", re.IGNORECASE)
_FRAME_TIME_RE = re.compile(r"^\s*frame\s*time\s*:?\s*(\S+)\s*$", re.IGNORECASE)

# Relative tolerance (times the skeleton's size) below which an animated translation equals its OFFSET on
# reading (then Motion.translations stays None and memory stays low).
TRANSLATION_TOLERANCE = 1e-6


# -- reading ------------------------------------------------------------------------------------------------


def read_bvh(path: str | Path, *, up_axis: str = "auto") -> Motion:
    """Read a BVH file into a Motion, rotated into moma-rt's Y-up frame.

    Args:
        path: the ``.bvh`` file.
        up_axis: "auto" detects the file's up axis from the skeleton (Z-up files are rotated into Y-up);
            a signed axis ("y", "z", "-x", ...) says which axis of the file points up.

    Returns:
        A Motion named after the file stem, ``fps = 1 / Frame Time``. Joints are in the file's order; names
        are as in the file, and a name that repeats an earlier one gets a numeric suffix (``Hand``,
        ``Hand_1``, ...) because skeleton names must be unique.

    Raises:
        ParseError: bad HIERARCHY syntax, unknown channels, missing MOTION / Frames / Frame Time, frame lines
            with the wrong number of values, a truncated file, non-numeric values, empty or binary files.
        InvalidDataError: NaN or infinite values (naming the line).
        UnsupportedFormatError: more than one ROOT, or UTF-16 text.
        Each error names the file and the 1-based line.
    """
    path = Path(path)
    axis = str(up_axis).lower()
    if axis != "auto" and axis not in AXIS_VECTORS:
        raise MomaError(f"unknown up_axis {up_axis!r}; use 'auto' or one of {sorted(AXIS_VECTORS)}",
                        path=path)
    raw = _read_bytes(path)
    text = _decode(raw, path)
    lines = text.split("\n")
    joints, end_parents, end_offsets, motion_line = parse_hierarchy(lines, path)
    frames, frame_time, data_line = _parse_motion_header(lines, motion_line, path)
    # What the header declares, bounded before anything is allocated (a Frame Time of 1e6 s would make
    # resampling to the network's rate allocate without end).
    limits.check_clip(frames, len(joints), path, fps=1.0 / frame_time)
    data_start = _line_byte_offset(raw, data_line)
    num_channels = sum(len(j.channels) for j in joints)
    values = _parse_frames(raw[data_start:], data_line + 1, frames, num_channels, path, last_line(lines))
    try:
        motion = _build_motion(joints, end_parents, end_offsets, values, frame_time, path.stem)
        return to_y_up(motion, axis)
    except MomaError as err:
        raise err.with_path(path) from None


def _read_bytes(path: Path) -> bytes:
    try:
        limits.check_file_size(path)
        raw = path.read_bytes()
    except FileNotFoundError:
        raise MomaError("file not found", path=path) from None
    except OSError as err:
        raise MomaError(f"cannot read file: {err.strerror or err}", path=path) from None
    # One line-ending convention from here on: CRLF and lone CR become LF (the bytes and the decoded text
    # then agree on where every line starts).
    if b"\r" in raw:
        raw = raw.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    return raw


def _decode(raw: bytes, path: Path) -> str:
    if raw[:2] in (b"\xff\xfe", b"\xfe\xff"):
        raise UnsupportedFormatError("UTF-16 text is not supported; save the BVH as UTF-8 or ASCII",
                                     path=path, line=1)
    if not raw.strip():
        raise ParseError("empty file: expected HIERARCHY", path=path, line=1)
    u = np.frombuffer(raw, dtype=np.uint8)
    control = _CONTROL[u]
    if control.any() and (u[control] == 0).any() or control.mean() > 0.01:
        first = int(np.argmax(control))
        line = int(np.count_nonzero(u[:first] == 10)) + 1
        raise ParseError("binary data, not a BVH text file", path=path, line=line)
    if raw.startswith(b"\xef\xbb\xbf"):
        raw = raw[3:]
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        # latin-1 decodes any byte string; the control-byte check above is what rejects non-text.
        return raw.decode("latin-1")


def _line_byte_offset(raw: bytes, line_index: int) -> int:
    """Byte offset where 0-based line ``line_index`` starts (len(raw) when past the end)."""
    pos = 0
    for _ in range(line_index):
        nxt = raw.find(b"\n", pos)
        if nxt < 0:
            return len(raw)
        pos = nxt + 1
    return pos


def _parse_motion_header(lines: list[str], motion_line: int, path: Path) -> tuple[int, float, int]:
    """``Frames``, ``Frame Time`` and the 0-based index of the last header line."""
    index = motion_line + 1
    header = []
    while index < len(lines) and len(header) < 2:
        if lines[index].strip():
            header.append(index)
        index += 1
    if not header:
        raise ParseError("MOTION without a 'Frames:' line", path=path, line=last_line(lines))
    m = _FRAMES_RE.match(lines[header[0]])
    if m is None:
        raise ParseError(f"expected 'Frames: N', found {lines[header[0]].strip()[:60]!r}",
                         path=path, line=header[0] + 1)
    try:
        frames = int(m.group(1))
    except ValueError:
        raise ParseError(f"Frames: {m.group(1)!r} is not an integer", path=path, line=header[0] + 1) from None
    if frames < 0:
        raise ParseError(f"Frames: must not be negative, got {frames}", path=path, line=header[0] + 1)
    if len(header) < 2:
        raise ParseError("missing 'Frame Time:' line", path=path, line=last_line(lines))
    m = _FRAME_TIME_RE.match(lines[header[1]])
    if m is None:
        raise ParseError(f"expected 'Frame Time: seconds', found {lines[header[1]].strip()[:60]!r}",
                         path=path, line=header[1] + 1)
    try:
        frame_time = float(m.group(1))
    except ValueError:
        raise ParseError(f"Frame Time: {m.group(1)!r} is not a number", path=path,
                         line=header[1] + 1) from None
    if not (np.isfinite(frame_time) and frame_time > 0 and np.isfinite(1.0 / frame_time)):
        raise ParseError(f"Frame Time must be a positive number of seconds, got {m.group(1)!r}",
                         path=path, line=header[1] + 1)
    return frames, frame_time, header[1] + 1


def _parse_frames(block: bytes, first_line: int, frames: int, channels: int, path: Path,
                  last_line: int) -> np.ndarray:
    """The (frames, channels) values of the frame lines in ``block``, which starts at 1-based ``first_line``.

    Blank lines are ignored; every other line is a frame of exactly ``channels`` numbers.
    """
    u = np.frombuffer(block, dtype=np.uint8)
    ws = _WHITESPACE[u]
    starts = np.flatnonzero(~ws[1:] & ws[:-1]) + 1
    if u.size and not ws[0]:
        starts = np.concatenate([[0], starts])
    newlines = np.flatnonzero(u == 10)
    token_line = np.searchsorted(newlines, starts)  # 0-based line within the block, per token
    counts = np.bincount(token_line, minlength=newlines.size + 1)
    filled = np.flatnonzero(counts)
    if filled.size < frames:
        have = filled.size
        detail = ""
        if have and counts[filled[-1]] != channels:
            detail = f"; its last frame line has {counts[filled[-1]]} of {channels} values"
        raise ParseError(f"truncated: Frames: declares {frames} frames but the file ends after {have} frame "
                         f"line(s){detail}", path=path, line=last_line)
    if filled.size > frames:
        extra = int(filled[frames])
        raise ParseError(f"more frame lines than the {frames} that Frames: declares",
                         path=path, line=first_line + extra)
    wrong = np.flatnonzero(counts[filled] != channels)
    if wrong.size:
        bad = int(filled[wrong[0]])
        if bad == int(filled[-1]) and counts[bad] < channels and not block.endswith(b"\n"):
            # The last line stops short and the file has no final newline: cut off mid-line.
            raise ParseError(f"truncated: the last frame line has {counts[bad]} of {channels} values",
                             path=path, line=first_line + bad)
        raise ParseError(f"frame line has {counts[bad]} values, the HIERARCHY declares {channels} channels",
                         path=path, line=first_line + bad)
    tokens = block.split()
    try:
        values = np.array(tokens, dtype=np.float64)
    except ValueError:
        # Only on failure: find the first bad token to name its line.
        for k, tok in enumerate(tokens):
            try:
                float(tok)
            except ValueError:
                text = tok[:40].decode("latin-1")
                raise ParseError(f"{text!r} is not a number", path=path,
                                 line=first_line + int(token_line[k])) from None
        raise ParseError("frame values are not numbers", path=path, line=first_line) from None
    finite = np.isfinite(values)
    if not finite.all():
        k = int(np.argmin(finite))
        raise InvalidDataError(f"frame value {tokens[k][:40].decode('latin-1')!r} is NaN or infinite",
                               path=path, line=first_line + int(token_line[k]))
    return values.reshape(frames, channels)


def unique_names(names: list[str]) -> list[str]:
    """Names made unique: a repeat gets ``_1``, ``_2``, ... (skipping suffixes already taken)."""
    taken = set(names)
    seen: set[str] = set()
    out = []
    for n in names:
        if n in seen:
            k = 1
            while f"{n}_{k}" in taken:
                k += 1
            n = f"{n}_{k}"
            taken.add(n)
        seen.add(n)
        out.append(n)
    return out


def skeleton_size(skeleton: Skeleton) -> float:
    """Largest extent of the rest pose over the three axes (joints and end sites); 1 if it is a point."""
    r, p = skeleton.rest_pose
    pts = np.concatenate([p, skeleton.end_site_positions(r, p)], axis=0)
    size = float(np.ptp(pts, axis=0).max())
    return size if size > 0 else 1.0


def _build_motion(joints: list[BvhJoint], end_parents: list[int], end_offsets: list[np.ndarray],
                  values: np.ndarray, frame_time: float, name: str) -> Motion:
    offsets = np.stack([j.offset for j in joints])
    skeleton = Skeleton(tuple(unique_names([j.name for j in joints])), [j.parent for j in joints], offsets,
                        None, np.asarray(end_parents, dtype=np.int64),
                        np.asarray(end_offsets, dtype=np.float64).reshape(-1, 3))
    t = values.shape[0]
    # Vectorised over joints: the k-th rotation channel of every joint at once (identity where a joint has
    # fewer), so a deep skeleton costs three quaternion products, not three per joint.
    rotations = quat.identity((t, len(joints)))
    rot_columns: list[list[tuple[int, int, int]]] = [[], [], []]  # per k: (joint, column, axis)
    translated: dict[int, np.ndarray] = {}
    column = 0
    for index, joint in enumerate(joints):
        k = 0
        local = None
        for is_rotation, axis in joint.channels:
            if is_rotation:
                rot_columns[k].append((index, column, axis))
                k += 1
            else:
                if local is None:
                    local = np.broadcast_to(joint.offset, (t, 3)).copy()
                local[:, axis] = values[:, column]
            column += 1
        if local is not None:
            translated[index] = local
    for entries in rot_columns:
        if not entries:
            continue
        ji, ci, ai = (np.array(e, dtype=np.int64) for e in zip(*entries))
        half = np.deg2rad(values[:, ci]) * 0.5  # (T, n)
        q = np.zeros((t, len(ji), 4))
        q[..., 0] = np.cos(half)
        q[:, np.arange(len(ji)), 1 + ai] = np.sin(half)
        rotations[:, ji] = quat.mul(rotations[:, ji], q)
    root_positions = translated.pop(0, None)
    if root_positions is None:
        root_positions = np.broadcast_to(offsets[0], (t, 3)).copy()
    translations = None
    tolerance = TRANSLATION_TOLERANCE * skeleton_size(skeleton)
    moving = [j for j, tr in translated.items() if t and np.abs(tr - offsets[j]).max() > tolerance]
    if moving:
        translations = np.broadcast_to(offsets, (t, len(joints), 3)).copy()
        for j, tr in translated.items():
            translations[:, j] = tr
        translations[:, 0] = root_positions
    return Motion(skeleton, rotations, root_positions, 1.0 / frame_time, translations, name)
