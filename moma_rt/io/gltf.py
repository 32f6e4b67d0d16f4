"""glTF 2.0 / GLB characters and clips: :func:`read_gltf_character`, :func:`read_gltf_motion`,
:func:`list_gltf_clips`, and the GLB writer :func:`write_glb` (in :mod:`moma_rt.io.gltf_write`).

How a glTF rig becomes a :class:`~moma_rt.skeleton.Skeleton`:

- The joints are the union of the joints of all skins, plus the non-joint nodes that connect them to their
  lowest common ancestor, so there is exactly one root. Parents come before children in node-tree order.
- Non-joint ancestors above the root (an ``Armature`` node with a rotation and 0.01 scale, say) are baked
  into the root. Every joint's world matrix (with scale) is split into a rigid part ``G`` (polar rotation,
  same translation) and a constant remainder ``S = G^-1 W``; the skeleton is built from the rigid parts,
  so it is scale-free and in world units. The writer re-applies ``S``.
- The rest pose is the nodes' default TRS, not the inverse bind matrices. The mesh is skinned into that rest
  pose with the glTF formula ``v = sum_k w_k * (JointWorld_k @ IBM_k) @ v_bind``.
- Non-skinned meshes under a joint (rigid parts) are included, weighted 1 to their nearest joint. Other
  non-skinned meshes are skipped with a warning. Morph targets are ignored (with a warning).

Clips are sampled at a fixed rate (vectorised over frames): LINEAR (slerp for rotations), STEP and
CUBICSPLINE samplers, then forward kinematics over the whole node hierarchy and the same rigid extraction as
the rest pose, so a clip that holds the default TRS gives the rest pose exactly.
"""

from __future__ import annotations

import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from .. import limits, quat
from ..character import Character
from ..errors import ClipNotFoundError, InvalidDataError, MissingSkinError, MomaError, ParseError, \
    UnsupportedFormatError
from ..motion import Motion
from ..skeleton import Skeleton
from .gltf_doc import GltfDoc, get, is_int, rigid, rigid_inverse, trs_matrix
from .meshes import merge_skinned_parts

__all__ = ["read_gltf_character", "read_gltf_motion", "list_gltf_clips", "write_glb", "GltfRig", "load_rig"]

DEFAULT_FPS = 30
TRANSLATION_TOLERANCE = 1e-5  # of the skeleton's height: below it, joint translations count as rest
FRAME_CHUNK = 2048  # frames sampled per block, bounding memory on long clips
INTERPOLATIONS = ("LINEAR", "STEP", "CUBICSPLINE")
PATH_WIDTH = {"translation": 3, "rotation": 4, "scale": 3}


@contextmanager
def reading(path: str | Path) -> Iterator[None]:
    """Turn every failure while reading ``path`` into a :class:`MomaError` that names it."""
    try:
        yield
    except MomaError as e:
        raise e.with_path(path)
    except Exception as e:  # noqa: BLE001 - a malformed file must surface as a MomaError, whatever broke
        raise ParseError(f"malformed glTF ({type(e).__name__}: {e})", path=path) from e


# -- the rig -------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class GltfRig:
    """A glTF file's joints as a skeleton, with what is needed to go back to node transforms.

    Attributes:
        doc: the loaded document.
        skeleton: scale-free skeleton in world units, rest = the nodes' default TRS.
        joint_nodes: node index of each joint. (J,)
        node_world: default world matrix of every node, with scale. (N, 4, 4)
        stretch: per joint ``S = G^-1 W`` at rest, the constant non-rigid remainder. (J, 4, 4)
        root_parent_world: world matrix of the root's parent node (identity for a scene root). (4, 4)
    """

    doc: GltfDoc
    skeleton: Skeleton
    joint_nodes: tuple[int, ...]
    node_world: np.ndarray
    stretch: np.ndarray
    root_parent_world: np.ndarray

    @property
    def height(self) -> float:
        return skeleton_scale(self.skeleton)


def skeleton_scale(skeleton: Skeleton) -> float:
    """Length scale for tolerances: the rest skeleton's height, or its largest extent if that is tiny."""
    _, p = skeleton.rest_pose
    extent = float(np.ptp(p, axis=0).max()) if len(p) > 1 else 0.0
    h = skeleton.height()
    if h > 0 and h > 1e-3 * extent:
        return h
    return extent if extent > 0 else 1.0  # a degenerate rig (all joints at one point): file units


def local_from_world(g: np.ndarray, parents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations (..., J, 4) and translations (..., J, 3) from rigid world transforms (..., J, 4, 4).

    ``rot = R_parent^T R`` and ``offset = R_parent^T (p - p_parent)``; the root's are its world ones.
    """
    r = g[..., :3, :3]
    p = g[..., :3, 3]
    rp = np.swapaxes(r[..., parents[1:], :, :], -1, -2)
    local_r = np.concatenate([r[..., :1, :, :], rp @ r[..., 1:, :, :]], axis=-3)
    local_t = np.concatenate([p[..., :1, :], np.einsum("...ij,...j->...i", rp, p[..., 1:, :] - p[..., parents[1:], :])],
                             axis=-2)
    return quat.from_matrix(local_r), local_t


def load_rig(doc: GltfDoc) -> GltfRig:
    """Build the unified skeleton of all skins of ``doc`` (see the module docstring)."""
    if not doc.skins:
        raise MissingSkinError("the file holds no skin, so it is not a skinned character "
                               "(export it with its armature and skin weights)", path=doc.path)
    joints: list[int] = []
    seen: set[int] = set()
    for s, skin in enumerate(doc.skins):
        listed = doc.index_list(get(skin, "joints", []), len(doc.nodes), f"skins[{s}].joints")
        if not listed:
            raise doc.error(f"skins[{s}].joints is empty")
        for j in listed:
            if j not in seen:
                seen.add(j)
                joints.append(j)
    limits.check("max_joints", len(joints), f"the skins list {len(joints)} joints", doc.path)
    # Joints below each node, summed children first: the lowest common ancestor is the deepest node above
    # all of them, and the members are the nodes with a joint below them, from that node down. Linear in
    # the nodes, so a 10,000-deep chain costs no more than a wide rig of the same size.
    below = np.zeros(len(doc.nodes), dtype=np.int64)
    below[joints] = 1
    depth = np.zeros(len(doc.nodes), dtype=np.int64)
    for n in doc.node_order:
        p = int(doc.node_parents[n])
        depth[n] = depth[p] + 1 if p >= 0 else 0
    for n in reversed(doc.node_order):
        p = int(doc.node_parents[n])
        if p >= 0:
            below[p] += below[n]
    covering = np.flatnonzero(below == len(joints))
    if covering.size == 0:
        raise UnsupportedFormatError("the skin joints hang from more than one scene root (no common ancestor "
                                     "node), so they do not form one skeleton", path=doc.path)
    root = int(covering[np.argmax(depth[covering])])
    members = set(np.flatnonzero((below > 0) & (depth >= depth[root])).tolist())
    order: list[int] = []
    stack = [root]
    while stack:
        n = stack.pop()
        order.append(n)
        stack.extend(reversed([c for c in doc.node_children[n] if c in members]))
    index_of = {n: j for j, n in enumerate(order)}
    parents = np.array([-1] + [index_of[int(doc.node_parents[n])] for n in order[1:]], dtype=np.int64)
    names = _unique_names(doc, order)

    world = doc.world_matrices()
    joint_world = world[order]
    g = rigid(joint_world)
    stretch = rigid_inverse(g) @ joint_world
    rot, offsets = local_from_world(g, parents)
    skeleton = Skeleton(names, parents, offsets, rot)
    root_parent = int(doc.node_parents[root])
    root_parent_world = world[root_parent] if root_parent >= 0 else np.eye(4)
    return GltfRig(doc, skeleton, tuple(order), world, stretch, root_parent_world)


def _unique_names(doc: GltfDoc, order: list[int]) -> tuple[str, ...]:
    """Node names; a missing or repeated one becomes ``node{index}`` (made unique if even that is taken)."""
    raw = [doc.name_of(doc.nodes[n]) for n in order]
    taken: set[str] = set()
    out = []
    for n, name in zip(order, raw):
        if name is None or name in taken:
            name = f"node{n}"
            k = 1
            while name in taken or name in raw:
                name = f"node{n}_{k}"
                k += 1
        taken.add(name)
        out.append(name)
    return tuple(out)


# -- characters ----------------------------------------------------------------------------------------

def read_gltf_character(path: str | Path) -> Character:
    """Read a skinned glTF/GLB file into a :class:`Character` (skeleton, rest mesh, skin weights).

    Raises:
        MissingSkinError: the file has no skin.
        ParseError, InvalidDataError, UnsupportedFormatError: a corrupt, truncated or unsupported file.
    """
    with reading(path):
        doc = GltfDoc(path)
        rig = load_rig(doc)
        mesh = _read_mesh(doc, rig)
        vertices, faces, skin_joints, skin_weights = mesh if mesh is not None else (None,) * 4
        return Character(rig.skeleton, vertices, faces, skin_joints, skin_weights, name=Path(path).stem,
                         source_path=str(path), source_nodes=rig.joint_nodes)


def _read_mesh(doc: GltfDoc, rig: GltfRig):
    """All skinned meshes and rigid parts, merged: vertices (V, 3), faces (F, 3), joints (V, K), weights."""
    joint_of_node = {n: j for j, n in enumerate(rig.joint_nodes)}
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    skipped: list[str] = []
    skins: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    morph_meshes: set[int] = set()
    unweighted = 0
    for ni, node in enumerate(doc.nodes):
        mi = doc.index(get(node, "mesh"), len(doc.meshes), f"nodes[{ni}].mesh", optional=True)
        if mi is None:
            continue
        si = doc.index(get(node, "skin"), len(doc.skins), f"nodes[{ni}].skin", optional=True)
        attach = None
        if si is None:
            attach = next((joint_of_node[a] for a in doc.ancestors(ni) if a in joint_of_node), None)
            if attach is None:
                skipped.append(doc.name_of(node) or f"nodes[{ni}]")
                continue
        elif si not in skins:
            skins[si] = _skin_matrices(doc, rig, si, joint_of_node)
        prims = get(doc.meshes[mi], "primitives", [])
        if not isinstance(prims, list):
            raise doc.error(f"meshes[{mi}].primitives must be an array")
        for pi, prim in enumerate(prims):
            where = f"meshes[{mi}].primitives[{pi}]"
            mode = get(prim, "mode", 4)
            if not is_int(mode) or not 0 <= mode <= 6:
                raise doc.error(f"{where}.mode = {mode!r} is invalid")
            attrs = _attributes(doc, prim, where)
            if mode < 4 or attrs.get("POSITION") is None:
                continue  # points and lines have no surface
            if get(prim, "targets"):
                morph_meshes.add(mi)
            pos = _vectors(doc, attrs["POSITION"], 3, f"{where}.attributes.POSITION")
            faces = _faces(doc, prim, int(mode), len(pos), where)
            if si is None:
                m = rig.node_world[ni]
                verts = pos @ m[:3, :3].T + m[:3, 3]
                sj = np.full((len(pos), 1), attach, dtype=np.int64)
                sw = np.ones((len(pos), 1))
            else:
                verts, sj, sw, dead = _skin_primitive(doc, attrs, pos, skins[si], where)
                unweighted += dead
            parts.append((verts, faces, sj, sw))
    if skipped:
        warnings.warn(f"{doc.path}: skipped {len(skipped)} mesh node(s) that are neither skinned nor under a "
                      f"joint: {', '.join(skipped[:8])}", stacklevel=3)
    if morph_meshes:
        warnings.warn(f"{doc.path}: morph targets are ignored (meshes {sorted(morph_meshes)})", stacklevel=3)
    if unweighted:
        warnings.warn(f"{doc.path}: {unweighted} skinned vertices have no weight; bound to their skin's first "
                      "joint", stacklevel=3)
    return merge_skinned_parts(parts)


def _attributes(doc: GltfDoc, prim, where: str) -> dict:
    attrs = get(prim, "attributes")
    if not isinstance(attrs, dict):
        raise doc.error(f"{where}.attributes must be an object")
    return {k: v for k, v in attrs.items() if v is not None}


def _vectors(doc: GltfDoc, accessor, width: int, where: str) -> np.ndarray:
    """A float accessor of ``width`` components."""
    a = doc.accessor(accessor, where)
    if a.shape[1] != width or a.dtype.kind != "f":
        raise doc.error(f"{where}: accessors[{accessor}] must be {width}-component floats")
    return a


def _faces(doc: GltfDoc, prim, mode: int, num_vertices: int, where: str) -> np.ndarray:
    """Triangles (F, 3) of a primitive in mode 4 (list), 5 (strip) or 6 (fan)."""
    ii = get(prim, "indices")
    if ii is None:
        idx = np.arange(num_vertices, dtype=np.int64)
    else:
        a = doc.accessor(ii, f"{where}.indices")
        if a.shape[1] != 1 or a.dtype.kind != "i":
            raise doc.error(f"{where}.indices: accessors[{ii}] must be unsigned integer scalars")
        idx = a[:, 0]
        if idx.size and (idx.min() < 0 or idx.max() >= num_vertices):
            raise doc.error(f"{where}.indices: accessors[{ii}] points past the {num_vertices} vertices "
                            f"(max index {int(idx.max())})")
    n = len(idx)
    if mode == 4:
        if n % 3:
            raise doc.error(f"{where}: {n} triangle indices is not a multiple of 3")
        return idx.reshape(-1, 3)
    if n < 3:
        return np.zeros((0, 3), dtype=np.int64)
    i = np.arange(n - 2)
    if mode == 5:  # strip: keep the winding of every other triangle
        return np.stack([idx[i], idx[i + 1 + i % 2], idx[i + 2 - i % 2]], axis=1)
    return np.stack([idx[i + 1], idx[i + 2], np.full(n - 2, idx[0])], axis=1)


def _skin_matrices(doc: GltfDoc, rig: GltfRig, si: int, joint_of_node: dict[int, int]):
    """Skeleton joint of each skin joint (Js,) and its rest ``JointWorld @ IBM`` (Js, 4, 4)."""
    skin = doc.skins[si]
    nodes = doc.index_list(get(skin, "joints", []), len(doc.nodes), f"skins[{si}].joints")
    ibm_i = get(skin, "inverseBindMatrices")
    if ibm_i is None:
        ibm = np.broadcast_to(np.eye(4), (len(nodes), 4, 4))
    else:
        a = doc.accessor(ibm_i, f"skins[{si}].inverseBindMatrices")
        if a.shape[1] != 16 or a.dtype.kind != "f" or len(a) < len(nodes):
            raise doc.error(f"skins[{si}].inverseBindMatrices: accessors[{ibm_i}] must hold {len(nodes)} "
                            "float MAT4")
        ibm = np.swapaxes(a[:len(nodes)].reshape(-1, 4, 4), -1, -2)  # stored column-major
    return (np.array([joint_of_node[n] for n in nodes], dtype=np.int64), rig.node_world[nodes] @ ibm)


def _skin_primitive(doc: GltfDoc, attrs: dict, pos: np.ndarray, skin, where: str):
    """Rest-pose vertices (V, 3), skeleton joints (V, K) and normalised weights (V, K) of one primitive."""
    to_skeleton, bind = skin
    sets = 0
    while f"JOINTS_{sets}" in attrs or f"WEIGHTS_{sets}" in attrs:
        sets += 1
    if sets == 0:
        raise doc.error(f"{where} belongs to a skinned node but has no JOINTS_0/WEIGHTS_0")
    js, ws = [], []
    for k in range(sets):
        if f"JOINTS_{k}" not in attrs or f"WEIGHTS_{k}" not in attrs:
            raise doc.error(f"{where} has only one of JOINTS_{k} and WEIGHTS_{k}")
        ja = doc.accessor(attrs[f"JOINTS_{k}"], f"{where}.attributes.JOINTS_{k}")
        wa = doc.accessor(attrs[f"WEIGHTS_{k}"], f"{where}.attributes.WEIGHTS_{k}")
        if ja.shape[1] != 4 or ja.dtype.kind != "i":
            raise doc.error(f"{where}.attributes.JOINTS_{k}: accessors[{attrs[f'JOINTS_{k}']}] must be "
                            "unsigned integer VEC4")
        if wa.shape[1] != 4 or wa.dtype.kind != "f":
            raise doc.error(f"{where}.attributes.WEIGHTS_{k}: accessors[{attrs[f'WEIGHTS_{k}']}] must be "
                            "float or normalized VEC4")
        if len(ja) != len(pos) or len(wa) != len(pos):
            raise doc.error(f"{where}: JOINTS_{k}/WEIGHTS_{k} count differs from POSITION ({len(pos)})")
        bad = (wa > 0) & ((ja < 0) | (ja >= len(to_skeleton)))
        if np.any(bad):
            raise doc.error(f"{where}.attributes.JOINTS_{k}: accessors[{attrs[f'JOINTS_{k}']}] names joint "
                            f"{int(ja[bad].max())} but the skin has {len(to_skeleton)}")
        js.append(ja)
        ws.append(wa)
    joints = np.concatenate(js, axis=1)
    weights = np.concatenate(ws, axis=1)
    if weights.min(initial=0.0) < -1e-6:
        raise doc.error(f"{where}: negative skin weights", InvalidDataError)
    weights = np.maximum(weights, 0.0)
    joints = np.where(weights > 0, joints, 0)
    total = weights.sum(axis=1)
    dead = total <= 0
    if np.any(dead):
        weights[dead, 0] = 1.0
        total = np.where(dead, 1.0, total)
    weights = weights / total[:, None]
    blended = np.einsum("vk,vkij->vij", weights, bind[joints])
    verts = np.einsum("vij,vj->vi", blended[:, :3, :3], pos) + blended[:, :3, 3]
    # Strongest influences first, then drop the columns that are zero everywhere.
    order = np.argsort(-weights, axis=1, kind="stable")
    weights = np.take_along_axis(weights, order, axis=1)
    joints = np.take_along_axis(to_skeleton[joints], order, axis=1)
    k = max(int((weights > 0).sum(axis=1).max(initial=1)), 1)
    return verts, joints[:, :k], weights[:, :k], int(dead.sum())


# -- clips ---------------------------------------------------------------------------------------------

def clip_names(doc: GltfDoc) -> list[str]:
    """Names of the animations; unnamed ones are ``clip{i}``."""
    return [doc.name_of(a) or f"clip{i}" for i, a in enumerate(doc.animations)]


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
        rot = continuous_quaternions(rot)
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


def continuous_quaternions(q: np.ndarray) -> np.ndarray:
    """Flip quaternion signs so consecutive frames stay in one hemisphere. (T, J, 4)"""
    if len(q) < 2:
        return q
    flips = np.sum(q[1:] * q[:-1], axis=-1) < 0
    sign = np.concatenate([np.ones((1,) + flips.shape[1:]), np.cumprod(np.where(flips, -1.0, 1.0), axis=0)])
    return q * sign[..., None]


def write_glb(character: Character, motion: Motion, path: str | Path, clip_name: str | None = None) -> None:
    """Write ``motion`` baked onto ``character`` as one binary GLB; see :mod:`moma_rt.io.gltf_write`."""
    from .gltf_write import write_glb as _write
    _write(character, motion, path, clip_name)
