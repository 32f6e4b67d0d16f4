"""Explicit bounds on what a file may make moma-rt do: frames, seconds, joints, bytes, JSON nesting.

A build farm reads files from many hands. Every reader checks what a file *declares* (a BVH's ``Frames:``
and ``Frame Time:``, an NPZ member's header, a glTF accessor's count, the span of a clip's keys) against
these limits before it allocates, and refuses with a :class:`~moma_rt.errors.LimitError` that names the
file, the limit and how to raise it. The defaults keep any input file of 50 MB or less under about 2 GiB of
memory and well under 20 s before a result or an error, and are far above every real clip we have.

| limit | default | environment variable | what it bounds |
|---|---|---|---|
| ``max_frames`` | 100,000 | ``MOMA_MAX_FRAMES`` | frames of a clip, as read and after resampling |
| ``max_duration`` | 3,600 s | ``MOMA_MAX_DURATION`` | seconds from a clip's first frame to its last |
| ``max_joints`` | 10,000 | ``MOMA_MAX_JOINTS`` | joints of a skeleton |
| ``max_frame_joints`` | 4,000,000 | ``MOMA_MAX_FRAME_JOINTS`` | frames x joints of a clip (128 MB per (T, J, 4) float64 array) |
| ``max_bytes`` | 1 GiB | ``MOMA_MAX_BYTES`` | a file read, a glTF buffer, a decompressed NPZ member |
| ``max_json_depth`` | 512 | ``MOMA_MAX_JSON_DEPTH`` | nesting of a JSON document (glTF, mapping, DeepMimic) |

Raise them for one process with ``moma_rt.limits.set_limits(max_frames=500_000)`` or for everything
(including ``moma-retarget``'s worker processes, which inherit the environment) with the variables above.
Accessor counts of a glTF are also bounded by what the file holds (see :mod:`moma_rt.io.gltf_doc`).
"""

from __future__ import annotations

import os
import re
import stat
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from .errors import LimitError, MomaError

__all__ = ["Limits", "limits", "set_limits", "check", "check_clip", "check_file_size", "json_depth",
           "check_json_depth"]


@dataclass(frozen=True)
class Limits:
    """The bounds in force; see the module docstring for what each one means."""

    max_frames: int = 100_000
    max_duration: float = 3600.0
    max_joints: int = 10_000
    max_frame_joints: int = 4_000_000
    max_bytes: int = 1 << 30
    max_json_depth: int = 512


ENV = {f.name: "MOMA_" + f.name.upper() for f in fields(Limits)}
_overrides: dict[str, float] = {}


def _from_env(name: str, default):
    text = os.environ.get(ENV[name])
    if not text:
        return default
    try:
        value = float(text)
    except ValueError:
        raise LimitError(f"{ENV[name]}={text!r} is not a number") from None
    if not value > 0:
        raise LimitError(f"{ENV[name]}={text!r} must be positive")
    return int(value) if isinstance(default, int) else value


def limits() -> Limits:
    """The limits now in force: :func:`set_limits` values, else the environment, else the defaults."""
    base = Limits()
    values = {f.name: _overrides.get(f.name, _from_env(f.name, getattr(base, f.name))) for f in fields(Limits)}
    return replace(base, **values)


def set_limits(**values) -> Limits:
    """Set limits for this process (``None`` goes back to the environment/default); returns the new ones.

    >>> set_limits(max_frames=500_000, max_duration=4 * 3600)   # doctest: +SKIP
    """
    names = {f.name for f in fields(Limits)}
    for name, value in values.items():
        if name not in names:
            raise TypeError(f"unknown limit {name!r}; limits are {sorted(names)}")
        if value is None:
            _overrides.pop(name, None)
        elif not (isinstance(value, (int, float)) and value > 0):
            raise LimitError(f"limit {name} must be a positive number, got {value!r}")
        else:
            _overrides[name] = value
    return limits()


def _refuse(name: str, value, limit, what: str, path) -> LimitError:
    return LimitError(f"{what}, over the limit {name} = {limit:,.6g}; if the file is meant to "
                      f"be that large, raise it with {ENV[name]} or moma_rt.limits.set_limits({name}=...)",
                      path=path)


def check(name: str, value: float, what: str, path: str | Path | None = None) -> None:
    """Raise :class:`LimitError` when ``value`` exceeds the limit ``name`` (``what`` says what it is)."""
    limit = getattr(limits(), name)
    if not value <= limit:  # also refuses NaN
        raise _refuse(name, value, limit, what, path)


def check_clip(frames: int, joints: int, path: str | Path | None = None, *, fps: float | None = None,
               what: str = "the clip") -> None:
    """Frames, joints, frames x joints and (with ``fps``) the duration of a clip, before allocating it."""
    check("max_joints", joints, f"{what}'s skeleton has {joints} joints", path)
    if fps is not None:
        check("max_duration", max(frames - 1, 0) / fps, f"{what} lasts {max(frames - 1, 0) / fps:.6g} s", path)
    check("max_frames", frames, f"{what} has {frames} frames", path)
    check("max_frame_joints", frames * joints, f"{what} has {frames} frames x {joints} joints", path)


def check_file_size(path: str | Path, what: str = "file") -> int:
    """The size of the regular file ``path``, refused above ``max_bytes``; anything but a regular file (a
    FIFO, a device, a folder) is refused too, since reading it could block or never end."""
    st = os.stat(path)
    if not stat.S_ISREG(st.st_mode):
        raise MomaError(f"{what} is not a regular file", path=path)
    size = st.st_size
    check("max_bytes", size, f"the {what} holds {size} bytes", path)
    return size


_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.DOTALL)
_DEPTH = np.zeros(256, dtype=np.int8)
_DEPTH[[ord("["), ord("{")]] = 1
_DEPTH[[ord("]"), ord("}")]] = -1


def json_depth(text: str | bytes) -> int:
    """Deepest nesting of arrays and objects in a JSON text, found without parsing (strings skipped)."""
    raw = text.encode("utf-8", "surrogatepass") if isinstance(text, str) else text
    if b"[" not in raw and b"{" not in raw:
        return 0
    stripped = _STRING.sub(b'""', raw)
    steps = _DEPTH[np.frombuffer(stripped, dtype=np.uint8)]
    return int(np.cumsum(steps, dtype=np.int64).max(initial=0))


def check_json_depth(text: str | bytes, path: str | Path | None = None, what: str = "the JSON") -> None:
    """Refuse JSON nested deeper than ``max_json_depth`` before ``json.loads`` can recurse on it."""
    depth = json_depth(text)
    check("max_json_depth", depth, f"{what} nests {depth} levels deep", path)
