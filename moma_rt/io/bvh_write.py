"""Write a :class:`~moma_rt.motion.Motion` as a BVH file (atomically): :func:`write_bvh`."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .. import quat
from ..errors import MomaError
from ..motion import Motion
from ..skeleton import Skeleton
from .atomic import atomic_path
from .bvh import skeleton_size, unique_names

# The writer's tolerance is far tighter: a joint whose translation differs from its OFFSET by more than
# float noise gets position channels, so sub-threshold differences in a motion that keeps its translations
# are not dropped (several of them along a chain would add up).
WRITE_TRANSLATION_TOLERANCE = 1e-12
# Indentation stops deepening here: a 10,000-deep chain would otherwise write 250 MB of tabs.
MAX_INDENT = 32


def _sanitize_names(names: tuple[str, ...]) -> list[str]:
    clean = [re.sub(r"\s+", "_", n.strip()) or f"joint{j}" for j, n in enumerate(names)]
    # BVH reads braces as structure; keep them out of names.
    clean = [n.replace("{", "_").replace("}", "_") for n in clean]
    return unique_names(clean)


def _depth_first(skeleton: Skeleton) -> list[int]:
    """Joint indices in depth-first order, the order BVH writes blocks and frame columns in."""
    order: list[int] = []
    stack = [0]
    children = skeleton.children
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children[j]))
    return order


def animated_translation_joints(motion: Motion, tolerance: float = WRITE_TRANSLATION_TOLERANCE) -> np.ndarray:
    """Non-root joints whose translation in ``motion`` differs from their rest offset somewhere by more
    than ``tolerance`` times the skeleton's size. (K,) int"""
    if motion.translations is None or motion.num_frames == 0:
        return np.zeros(0, dtype=np.int64)
    sk = motion.skeleton
    diff = np.abs(motion.translations - sk.rest_offsets).max(axis=(0, 2))
    diff[0] = 0.0
    return np.flatnonzero(diff > tolerance * skeleton_size(sk))


def _fmt(v: np.ndarray) -> str:
    return " ".join("%.9g" % float(x) for x in v)


def write_bvh(motion: Motion, path: str | Path, *, rotation_order: str = "ZXY") -> None:
    """Write ``motion`` as a BVH file, atomically.

    The root, and every joint whose translation is animated (``motion.translations`` differs from the rest
    offset), get 6 channels (``Xposition Yposition Zposition`` then the rotations in ``rotation_order``);
    the other joints get 3 rotation channels. BVH has no rest rotations, so the motion's local rotations
    are written as the channel values and the skeleton's rest offsets as OFFSETs: FK positions are
    unchanged. End sites become End Site blocks. Joint names have whitespace replaced by ``_`` (and are
    made unique again); joints are written depth-first, which is the order a reader gets them back in.
    Values carry 9 significant digits, enough for a round trip well inside 1e-5 of the character's size.
    """
    path = Path(path)
    order = str(rotation_order).upper()
    if len(order) != 3 or set(order) != set("XYZ"):
        raise MomaError(f"rotation_order must be a permutation of 'XYZ', got {rotation_order!r}", path=path)
    sk = motion.skeleton
    names = _sanitize_names(sk.names)
    animated = set(int(j) for j in animated_translation_joints(motion))
    with_position = {0} | animated
    translations = motion.local_translations()
    ends_of: list[list[int]] = [[] for _ in range(sk.num_joints)]
    for e, p in enumerate(sk.end_site_parents):
        ends_of[int(p)].append(e)
    rot_channels = " ".join(f"{a}rotation" for a in order)
    out = ["HIERARCHY"]
    dfs = _depth_first(sk)
    # Emit blocks depth-first with an explicit stack of (joint, closing?) so deep chains need no recursion.
    stack: list[tuple[int, bool]] = [(0, False)]
    depth = 0
    while stack:
        j, closing = stack.pop()
        if closing:
            for e in ends_of[j]:
                pad = "\t" * min(depth, MAX_INDENT)
                out += [f"{pad}End Site", f"{pad}{{", f"{pad}\tOFFSET {_fmt(sk.end_site_offsets[e])}", f"{pad}}}"]
            depth -= 1
            out.append("\t" * min(depth, MAX_INDENT) + "}")
            continue
        pad = "\t" * min(depth, MAX_INDENT)
        out.append(f"{pad}{'ROOT' if j == 0 else 'JOINT'} {names[j]}")
        out.append(f"{pad}{{")
        out.append(f"{pad}\tOFFSET {_fmt(sk.rest_offsets[j])}")
        if j in with_position:
            out.append(f"{pad}\tCHANNELS 6 Xposition Yposition Zposition {rot_channels}")
        else:
            out.append(f"{pad}\tCHANNELS 3 {rot_channels}")
        depth += 1
        stack.append((j, True))
        stack.extend((c, False) for c in reversed(sk.children[j]))
    t = motion.num_frames
    columns = []
    for j in dfs:
        if j in with_position:
            columns.append(motion.root_positions if j == 0 else translations[:, j])
        columns.append(quat.to_euler(motion.rotations[:, j], order, degrees=True))
    data = np.concatenate(columns, axis=1) if t else np.zeros((0, 0))
    # Exact zeros print as "0" rather than "-0", and tiny Euler noise stays readable.
    data = np.where(data == 0.0, 0.0, data)
    out += ["MOTION", f"Frames: {t}", "Frame Time: %.9g" % (1.0 / motion.fps)]
    header = "\n".join(out) + "\n"
    body = ""
    if t:
        # One formatting call for the whole block, no Python loop over frames.
        row = " ".join(["%.9g"] * data.shape[1])
        body = ("\n".join([row] * t) % tuple(data.ravel().tolist())) + "\n"
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="\n") as f:
            f.write(header)
            f.write(body)
