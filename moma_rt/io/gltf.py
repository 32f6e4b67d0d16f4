"""glTF 2.0 / GLB files: :func:`read_gltf_motion`, :func:`list_gltf_clips`, and :func:`read_gltf_character`
(from :mod:`moma_rt.io.gltf_mesh`); the rig in :mod:`moma_rt.io.gltf_rig`, the GLB writer in
:mod:`moma_rt.io.gltf_write`.

Clips are sampled at a fixed rate (vectorised over frames): LINEAR (slerp for rotations), STEP and
CUBICSPLINE samplers, then forward kinematics over the whole node hierarchy and the same rigid extraction as
the rest pose (:func:`~moma_rt.io.gltf_rig.load_rig`), so a clip that holds the default TRS gives the rest
pose exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import limits, quat
from ..errors import ClipNotFoundError, InvalidDataError
from ..motion import Motion
from .gltf_doc import GltfDoc, get, is_int
from .gltf_mesh import read_gltf_character
from .gltf_rig import GltfRig, clip_names, load_rig, local_from_world, reading
from .transforms import rigid, trs_matrix

__all__ = ["read_gltf_character", "read_gltf_motion", "list_gltf_clips", "GltfRig", "load_rig"]

DEFAULT_FPS = 30
TRANSLATION_TOLERANCE = 1e-5  # of the skeleton's height: below it, joint translations count as rest
FRAME_CHUNK = 2048  # frames sampled per block, bounding memory on long clips
INTERPOLATIONS = ("LINEAR", "STEP", "CUBICSPLINE")
PATH_WIDTH = {"translation": 3, "rotation": 4, "scale": 3}


# -- clips ---------------------------------------------------------------------------------------------

def list_gltf_clips(path: str | Path) -> list[str]:
    """Names of the animation clips in a glTF/GLB file (``clip{i}`` for unnamed ones)."""
    with reading(path):
        return clip_names(GltfDoc(path))


def _select_clip(doc: GltfDoc, clip: str | int | None) -> int:
    names = clip_names(doc)
    if not names:
        raise ClipNotFoundError("the file holds no animations", path=doc.path)
    if clip is None:
        return 0
    if isinstance(clip, str):
        if clip in names:
            return names.index(clip)
    elif is_int(clip) and 0 <= int(clip) < len(names):
        return int(clip)
    raise ClipNotFoundError(f"no clip {clip!r}; the file holds {len(names)}: {', '.join(names)}", path=doc.path)


@dataclass
class _Channel:
    node: int
    path: str
    interpolation: str
    times: np.ndarray  # (K,)
    values: np.ndarray  # (K, n) or (K, 3, n) for CUBICSPLINE (in-tangent, value, out-tangent)


def _channels(doc: GltfDoc, a: int) -> list[_Channel]:
    anim = doc.animations[a]
    samplers = get(anim, "samplers", [])
    channels = get(anim, "channels", [])
    if not isinstance(samplers, list) or not isinstance(channels, list):
        raise doc.error(f"animations[{a}].samplers and .channels must be arrays")
    out = []
    for c, ch in enumerate(channels):
        where = f"animations[{a}].channels[{c}]"
        target = get(ch, "target")
        path = get(target, "path")
        node = get(target, "node")
        if not isinstance(path, str) or path not in PATH_WIDTH or node is None:
            continue  # morph weights, or an extension's target
        node = doc.index(node, len(doc.nodes), f"{where}.target.node")
        s = doc.index(get(ch, "sampler"), len(samplers), f"{where}.sampler")
        sw = f"animations[{a}].samplers[{s}]"
        sampler = samplers[s]
        interp = get(sampler, "interpolation", "LINEAR")
        if interp not in INTERPOLATIONS:
            raise doc.error(f"{sw}.interpolation = {interp!r} is invalid")
        times = doc.accessor(get(sampler, "input"), f"{sw}.input")
        if times.shape[1] != 1 or times.dtype.kind != "f" or len(times) == 0:
            raise doc.error(f"{sw}.input must be a non-empty float SCALAR accessor")
        times = times[:, 0]
        if np.any(np.diff(times) < 0):
            raise doc.error(f"{sw}.input: key times decrease")
        values = doc.accessor(get(sampler, "output"), f"{sw}.output")
        width = PATH_WIDTH[path]
        per_key = 3 if interp == "CUBICSPLINE" else 1
        if values.shape[1] != width or values.dtype.kind != "f" or len(values) != per_key * len(times):
            raise doc.error(f"{sw}.output must hold {per_key * len(times)} float {width}-vectors for "
                            f"{len(times)} keys ({interp} {path})")
        if path == "rotation":
            values = quat.from_xyzw(values)
        if interp == "CUBICSPLINE":
            values = values.reshape(len(times), 3, width)
        out.append(_Channel(node, path, interp, times, values))
    return out


def _clip_rate(channels: list[_Channel]) -> float:
    """The key rate when the keys lie on a regular grid (rounded to an integer), else ``DEFAULT_FPS``."""
    if not channels:
        return DEFAULT_FPS
    keys = np.unique(np.round(np.concatenate([c.times for c in channels]), 6))
    gaps = np.diff(keys)
    if len(gaps) < 2:
        return DEFAULT_FPS
    step = float(np.median(gaps))
    on_grid = np.mean(np.abs(gaps - step) <= 0.01 * step)
    rate = round(1.0 / step) if step > 0 else 0
    return float(rate) if on_grid >= 0.9 and 1 <= rate <= 1000 else DEFAULT_FPS


def _sample(ch: _Channel, t: np.ndarray) -> np.ndarray:
    """Channel values at times ``t`` (T,) -> (T, n); held constant outside the keys."""
    times = ch.times
    k = len(times)
    cubic = ch.interpolation == "CUBICSPLINE"
    vals = ch.values[:, 1] if cubic else ch.values
    if k == 1:
        out = np.repeat(vals[:1], len(t), axis=0)
    elif ch.interpolation == "STEP":
        out = vals[np.clip(np.searchsorted(times, t, side="right") - 1, 0, k - 1)]
    else:
        i0 = np.clip(np.searchsorted(times, t, side="right") - 1, 0, k - 2)
        i1 = i0 + 1
        dt = times[i1] - times[i0]
        u = np.clip(np.where(dt > 0, (t - times[i0]) / np.where(dt > 0, dt, 1.0), 0.0), 0.0, 1.0)[:, None]
        if cubic:
            # glTF's Hermite spline: tangents are scaled by the key interval.
            u2, u3 = u * u, u * u * u
            out = ((2 * u3 - 3 * u2 + 1) * vals[i0] + (u3 - 2 * u2 + u) * dt[:, None] * ch.values[i0, 2]
                   + (-2 * u3 + 3 * u2) * vals[i1] + (u3 - u2) * dt[:, None] * ch.values[i1, 0])
        elif ch.path == "rotation":
            out = quat.slerp(quat.normalize(vals[i0]), quat.normalize(vals[i1]), u)
        else:
            out = (1.0 - u) * vals[i0] + u * vals[i1]
    if ch.path == "rotation":
        if np.any(np.linalg.norm(out, axis=-1) < 1e-9):
            raise InvalidDataError(f"animation channel on nodes[{ch.node}] gives a zero rotation quaternion")
        out = quat.normalize(out)
    return out


def read_gltf_motion(path: str | Path, clip: str | int | None = None, fps: float | None = None) -> Motion:
    """Sample an animation clip of a skinned glTF/GLB file into a :class:`Motion` on its skeleton.

    Args:
        path: the file.
        clip: the clip's name or index; the first clip by default.
        fps: sampling rate; default the key rate when the keys are regular (rounded to an integer), else 30.

    Raises:
        ClipNotFoundError: no such clip, or no animations at all (the message lists the clip names).
        MissingSkinError: the file has no skin.
    """
    with reading(path):
        doc = GltfDoc(path)
        a = _select_clip(doc, clip)
        rig = load_rig(doc)
        channels = _channels(doc, a)
        if fps is None:
            fps = _clip_rate(channels)
        elif not (isinstance(fps, (int, float)) and np.isfinite(fps) and fps > 0):
            raise InvalidDataError(f"fps must be a positive number, got {fps!r}")
        t0 = min((c.times[0] for c in channels), default=0.0)
        t1 = max((c.times[-1] for c in channels), default=0.0)
        span = (t1 - t0) * fps
        # Bounded before anything is sampled: two keys 6000 s apart would otherwise make 180,001 frames.
        limits.check_clip(int(np.ceil(span - 1e-3)) + 1 if span > 0 else 1, rig.skeleton.num_joints, doc.path,
                          fps=fps, what=f"animations[{a}]")
        count = int(np.ceil(span - 1e-3)) + 1 if span > 0 else 1
        times = t0 + np.arange(count) / fps
        skeleton = rig.skeleton
        rot = np.empty((count, skeleton.num_joints, 4))
        trans = np.empty((count, skeleton.num_joints, 3))
        for start in range(0, count, FRAME_CHUNK):
            sl = slice(start, min(start + FRAME_CHUNK, count))
            g = _rigid_joint_world(doc, rig, channels, times[sl])
            rot[sl], trans[sl] = local_from_world(g, skeleton.parents)
        rot = quat.continuous(rot)
        deviation = np.abs(trans[:, 1:] - skeleton.rest_offsets[1:]).max(initial=0.0)
        translations = trans if deviation > TRANSLATION_TOLERANCE * rig.height else None
        return Motion(skeleton, rot, trans[:, 0].copy(), float(fps), translations, clip_names(doc)[a])


def _rigid_joint_world(doc: GltfDoc, rig: GltfRig, channels: list[_Channel], t: np.ndarray) -> np.ndarray:
    """Rigid world transforms of the joints at times ``t`` (T,) -> (T, J, 4, 4)."""
    needed = doc.with_ancestors(rig.joint_nodes)
    by_node: dict[int, dict[str, _Channel]] = {}
    for ch in channels:
        if ch.node in needed:
            by_node.setdefault(ch.node, {})[ch.path] = ch  # a later channel on the same path wins
    world: dict[int, np.ndarray] = {}
    for n in doc.node_order:
        if n not in needed:
            continue
        if n in by_node:
            trs = dict(zip(("translation", "rotation", "scale"), doc.node_trs(n)))
            sampled = {p: _sample(ch, t) for p, ch in by_node[n].items()}
            shape = (len(t),)
            local = trs_matrix(*(sampled.get(p, np.broadcast_to(trs[p], shape + trs[p].shape))
                                 for p in ("translation", "rotation", "scale")))
        else:
            local = np.broadcast_to(doc.node_matrix(n), (len(t), 4, 4))
        p = int(doc.node_parents[n])
        world[n] = local if p < 0 else world[p] @ local
    return rigid(np.stack([world[n] for n in rig.joint_nodes], axis=1))
