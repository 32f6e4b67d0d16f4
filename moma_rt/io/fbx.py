"""FBX characters and clips, read through ``ufbx`` (the ufbx author's Python bindings; optional extra
``moma-rt[fbx]``): :func:`read_fbx_motion`, :func:`read_fbx_character`, :func:`list_fbx_clips`.

What FBX makes hard is left to ufbx, and read back already resolved:

- Units and axes: the file is loaded converted to metres and to Y up, +Z front, right-handed (glTF's frame),
  whatever its ``UnitScaleFactor`` and axis system (Z-up Max/UE files, Y-up Maya/Mixamo files). ufbx
  modifies transforms and geometry, so no 0.01 scale is left on any node.
- Pre/post-rotation, rotation order, pivots and offsets: ufbx evaluates each node's local transform
  (``evaluate_transform``); this module never reads raw Euler properties. Geometric transforms apply to a
  node's own geometry only: they are in the skin clusters' ``geometry_to_bone`` and in
  ``geometry_to_world``, never in the skeleton.

How an FBX scene becomes a :class:`~moma_rt.skeleton.Skeleton`:

- Joints are the skeleton nodes (``LimbNode``/``Limb``/``Root`` attributes, ufbx bones), every node a skin
  cluster binds (a null used as a bone counts), and the non-bone nodes between them and their lowest common
  ancestor, so the skeleton is one tree. Helper nulls hanging below or beside the bones, meshes, cameras and
  lights are not joints. IK helper bones (UE's ``ik_foot_root``, ``ik_hand_gun``) are bones, so they are
  joints; the joint mapper leaves them unmapped.
- If the bones form several separate trees under the scene root, the tree with the most bones is kept (a
  warning names what was dropped).
- Names stay as in the file, namespaces included (``mixamorig:Hips``, ``Model:Hips``); the mapper strips
  the prefixes. A repeated or empty name becomes ``name_2`` / ``node{i}``.
- Non-joint ancestors above the root (a Blender ``Armature`` null, say) are baked into the root, and each
  joint keeps only the rigid part of its world matrix (as for glTF), so the skeleton is in metres and
  scale-free.
- The rest pose is the bind pose where the file has one (the skin clusters' bind matrices); joints without
  one (unskinned bones, IK helpers) follow their parent with their default local transform. Files with no
  skin rest in the nodes' default transforms. (``BindPose`` elements are not read: the bindings crash on
  them, and the clusters hold the same matrices for every bone that moves the mesh.)

Clips are animation stacks (takes), by name. Each is sampled at the file's frame rate (its time mode) over
the stack's time span, and frame 0 of the :class:`~moma_rt.motion.Motion` is the span's start, also when a
take starts above zero. A character's mesh is every skinned mesh merged (an LOD group keeps its first level
only), skinned into the rest pose; non-skinned meshes under a joint ride rigidly on it.
"""

from __future__ import annotations

import traceback
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, TypeVar

import numpy as np

from .. import quat
from ..character import Character
from ..errors import (ClipNotFoundError, InvalidDataError, MissingSkinError, MomaError, OptionalDependencyError,
                      ParseError, UnsupportedFormatError)
from ..motion import Motion
from ..skeleton import Skeleton
from .gltf import continuous_quaternions, local_from_world, skeleton_scale
from .gltf_doc import rigid, trs_matrix

__all__ = ["read_fbx_motion", "read_fbx_character", "list_fbx_clips", "INSTALL_HINT"]

INSTALL_HINT = 'pip install "moma-rt[fbx]"'
DEFAULT_FPS = 30.0
MAX_FRAMES = 200_000  # as for glTF: longer spans are corrupt times, not clips
TRANSLATION_TOLERANCE = 1e-5  # of the skeleton's height: below it, joint translations count as rest

T = TypeVar("T")


def _ufbx(path):
    try:
        import ufbx  # noqa: PLC0415 - optional dependency
    except ImportError:
        raise OptionalDependencyError(f"reading FBX needs the ufbx package: {INSTALL_HINT}", path=path) from None
    return ufbx


def _with_scene(path: str | Path, extract: Callable[[object], T], *, geometry: bool, animation: bool) -> T:
    """Load ``path`` with ufbx, run ``extract(scene)`` (which must return plain data), free the scene.

    The bindings (ufbx 0.0.5) cache one wrapper object per element, and their list indexing returns a cached
    wrapper without a new reference, which frees it under its other holders. So every element list is
    read at most once while its elements live (``list(scene.nodes)`` first of all), and elements reached
    again come through properties (``node.parent``, ``node.mesh``, ``cluster.bone_node``), which count
    references right. ``extract`` returns numpy arrays and Python values only; on failure the frames of the
    traceback are cleared, and the scene is released by reference counting (an explicit ``free()`` with
    wrappers still alive crashes). Every failure becomes a :class:`MomaError` that names the file.
    """
    ufbx = _ufbx(path)
    axes = ufbx.CoordinateAxes(right=ufbx.CoordinateAxis.POSITIVE_X, up=ufbx.CoordinateAxis.POSITIVE_Y,
                               front=ufbx.CoordinateAxis.POSITIVE_Z)
    try:
        scene = ufbx.load_file(
            str(path), target_axes=axes, target_unit_meters=1.0,
            space_conversion=ufbx.SpaceConversion.MODIFY_GEOMETRY,
            inherit_mode_handling=ufbx.InheritModeHandling.COMPENSATE,
            geometry_transform_handling=ufbx.GeometryTransformHandling.PRESERVE,
            file_format=ufbx.FileFormat.FBX, ignore_geometry=not geometry, ignore_animation=not animation,
            load_external_files=False)
    except ufbx.UfbxError as e:
        raise _load_error(ufbx, e, path) from None
    except Exception as e:  # noqa: BLE001 - whatever the bindings raise, the user sees a MomaError
        raise ParseError(f"cannot read FBX ({type(e).__name__}: {e})", path=path) from None
    failure: Exception | None = None
    try:
        result = extract(scene)
    except Exception as e:  # noqa: BLE001
        failure = e
    if failure is not None:
        traceback.clear_frames(failure.__traceback__)
        failure.__traceback__ = None
    del scene  # freed by the bindings once no wrapper refers to it (an explicit free() can crash them)
    if failure is None:
        return result
    if isinstance(failure, MomaError):
        raise failure.with_path(path)
    raise ParseError(f"malformed FBX ({type(failure).__name__}: {failure})", path=path) from None


def _load_error(ufbx, e, path) -> MomaError:
    text = str(e).strip() or type(e).__name__
    if isinstance(e, ufbx.UnsupportedVersionError):
        return UnsupportedFormatError(f"unsupported FBX version ({text})", path=path)
    if isinstance(e, ufbx.TruncatedFileError):
        return ParseError(f"truncated FBX file ({text})", path=path)
    if isinstance(e, (ufbx.UnrecognizedFileFormatError, ufbx.EmptyFileError)):
        return ParseError(f"not an FBX file ({text})", path=path)
    if isinstance(e, ufbx.FileNotFoundError):
        return MomaError("file not found", path=path)
    return ParseError(f"malformed FBX ({text})", path=path)


# -- reading the scene into plain arrays ---------------------------------------------------------------

def _matrix(m) -> np.ndarray:
    """A ufbx affine matrix (four column vectors) as a 4x4 array."""
    out = np.eye(4)
    out[:3, :] = np.array(m, dtype=np.float64).reshape(4, 3).T
    return out


@dataclass(frozen=True)
class _Rig:
    """The joints of a scene, with what sampling and skinning need.

    Attributes:
        skeleton: scale-free skeleton in metres, rest = bind pose (else default pose).
        joint_ids: ufbx node index of each joint. (J,)
        chain: node indices to evaluate for the clip: the joints and all their ancestors, parents first.
        parents: ufbx parent index of every node (-1 for the scene root). (N,)
        static_world: default world matrix of every node, with scale. (N, 4, 4)
        rest_world: world matrix of each joint in the rest pose, with scale. (J, 4, 4)
    """

    skeleton: Skeleton
    joint_ids: np.ndarray
    chain: tuple[int, ...]
    parents: np.ndarray
    static_world: np.ndarray
    rest_world: np.ndarray


def _build_rig(scene, nodes: list) -> _Rig:
    n_nodes = len(nodes)
    parents = np.array([-1 if n.parent is None else int(n.parent.typed_id) for n in nodes], dtype=np.int64)
    children: list[list[int]] = [[] for _ in range(n_nodes)]
    for i, p in enumerate(parents):
        if p >= 0:
            children[p].append(i)
    candidates = {i for i, n in enumerate(nodes) if n.bone is not None}
    bind: dict[int, np.ndarray] = {}
    for sd in list(scene.skin_deformers):
        for c in list(sd.clusters):
            b = c.bone_node
            if b is not None:
                i = int(b.typed_id)
                candidates.add(i)
                bind.setdefault(i, _matrix(c.bind_to_world))
    candidates.discard(0)  # the scene root is never a joint
    if not candidates:
        raise UnsupportedFormatError("the file holds no skeleton (no bones / LimbNodes and no skin clusters)")

    def ancestors(i: int) -> list[int]:
        out = [i]
        while parents[out[-1]] >= 0:
            out.append(int(parents[out[-1]]))
        return out

    chains = {i: ancestors(i) for i in candidates}
    # Separate trees under the scene root: keep the one with the most bones.
    tops: dict[int, list[int]] = {}
    for i, ch in chains.items():
        top = ch[-2] if len(ch) >= 2 else ch[-1]
        tops.setdefault(top, []).append(i)
    if len(tops) > 1:
        keep = max(tops, key=lambda t: (len(tops[t]), -t))
        dropped = [nodes[t].name for t in tops if t != keep]
        warnings.warn(f"{len(tops)} separate bone trees; kept {nodes[keep].name!r} ({len(tops[keep])} bones), "
                      f"dropped {', '.join(dropped[:6])}", stacklevel=4)
        candidates = set(tops[keep])
    common = set(chains[next(iter(candidates))])
    for i in candidates:
        common &= set(chains[i])
    root = next(a for a in chains[next(iter(candidates))] if a in common)
    members: set[int] = set()
    for i in candidates:
        for a in chains[i]:
            members.add(a)
            if a == root:
                break
    order: list[int] = []
    stack = [root]
    while stack:
        i = stack.pop()
        order.append(i)
        stack.extend(reversed([c for c in children[i] if c in members]))
    index_of = {n: j for j, n in enumerate(order)}
    jparents = np.array([-1] + [index_of[int(parents[n])] for n in order[1:]], dtype=np.int64)

    static_world = np.stack([_matrix(n.node_to_world) for n in nodes])
    rest = np.empty((len(order), 4, 4))
    for j, n in enumerate(order):
        if n in bind:
            rest[j] = bind[n]
        elif j == 0:
            rest[j] = static_world[n]
        else:
            rest[j] = rest[jparents[j]] @ np.linalg.solve(static_world[parents[n]], static_world[n])
    g = rigid(rest)
    rot, offsets = local_from_world(g, jparents)
    skeleton = Skeleton(_unique_names([nodes[n].name for n in order], order), jparents, offsets, rot)
    chain_nodes: set[int] = set()
    for n in order:
        chain_nodes.update(ancestors(n))
    chain = tuple(sorted(chain_nodes, key=lambda i: (len(ancestors(i)), i)))
    return _Rig(skeleton, np.array(order, dtype=np.int64), chain, parents, static_world, rest)


def _unique_names(raw: list[str], ids: list[int]) -> tuple[str, ...]:
    taken: set[str] = set()
    out = []
    for name, i in zip(raw, ids):
        name = name or f"node{i}"
        if name in taken:
            k = 2
            while f"{name}_{k}" in taken:
                k += 1
            name = f"{name}_{k}"
        taken.add(name)
        out.append(name)
    return tuple(out)


def _clip_names(stacks: list) -> list[str]:
    return [s.name or f"clip{i}" for i, s in enumerate(stacks)]


def _select(names: list[str], clip: str | int | None) -> int:
    if not names:
        raise ClipNotFoundError("the file holds no animation stacks (takes)")
    if clip is None:
        return 0
    if isinstance(clip, str) and clip in names:
        return names.index(clip)
    if isinstance(clip, (int, np.integer)) and not isinstance(clip, bool) and 0 <= int(clip) < len(names):
        return int(clip)
    raise ClipNotFoundError(f"no clip {clip!r}; the file holds {len(names)}: {', '.join(names)}")


def _frame_rate(scene) -> float:
    fps = float(scene.settings.frames_per_second)
    return fps if np.isfinite(fps) and 0 < fps <= 1000 else DEFAULT_FPS


def _sample(nodes: list, rig: _Rig, anim, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations (T, J, 4) and translations (T, J, 3) of the joints at ``times``.

    ufbx evaluates each node's local transform (pre/post-rotation, order, pivots resolved); the world
    matrices are composed here for all frames at once, one node at a time.
    """
    count = len(times)
    chain = rig.chain
    trs = np.empty((len(chain), count, 10))
    for k, i in enumerate(chain):
        node = nodes[i]
        for f, t in enumerate(times):
            tr = node.evaluate_transform(anim, float(t))
            trs[k, f, 0:3] = tr.translation
            trs[k, f, 3:7] = tr.rotation
            trs[k, f, 7:10] = tr.scale
    if not np.all(np.isfinite(trs)):
        raise InvalidDataError("the animation evaluates to NaN or infinite transforms")
    local = trs_matrix(trs[..., 0:3], quat.from_xyzw(trs[..., 3:7]), trs[..., 7:10])
    world: dict[int, np.ndarray] = {}
    for k, i in enumerate(chain):
        p = int(rig.parents[i])
        world[i] = local[k] if p < 0 or p not in world else world[p] @ local[k]
    g = rigid(np.stack([world[int(n)] for n in rig.joint_ids], axis=1))
    return local_from_world(g, rig.skeleton.parents)


# -- clips ---------------------------------------------------------------------------------------------

def list_fbx_clips(path: str | Path) -> list[str]:
    """Names of the animation stacks (takes) of an FBX file (``clip{i}`` for unnamed ones)."""
    return _with_scene(path, lambda scene: _clip_names(list(scene.anim_stacks)), geometry=False, animation=True)


def read_fbx_motion(path: str | Path, clip: str | int | None = None, fps: float | None = None) -> Motion:
    """Sample an animation stack of an FBX file into a :class:`Motion` (metres, Y up).

    Args:
        path: the file.
        clip: the stack's name or index; the first by default.
        fps: sampling rate; default the file's frame rate (its time mode).

    Raises:
        ClipNotFoundError: no such stack, or none at all (the message lists the names).
        UnsupportedFormatError: no skeleton in the file, or an FBX version ufbx does not read.
        ParseError: a corrupt or truncated file.
    """
    if fps is not None and not (isinstance(fps, (int, float)) and np.isfinite(fps) and fps > 0):
        raise InvalidDataError(f"fps must be a positive number, got {fps!r}", path=path)

    def extract(scene) -> Motion:
        stacks = list(scene.anim_stacks)
        names = _clip_names(stacks)
        a = _select(names, clip)
        nodes = list(scene.nodes)
        rig = _build_rig(scene, nodes)
        rate = float(fps) if fps is not None else _frame_rate(scene)
        t0, t1 = float(stacks[a].time_begin), float(stacks[a].time_end)
        if not (np.isfinite(t0) and np.isfinite(t1)):
            raise ParseError(f"take {names[a]!r} has a non-finite time span")
        span = max(t1 - t0, 0.0) * rate
        if span > MAX_FRAMES:
            raise ParseError(f"take {names[a]!r} spans {t1 - t0:.4g} s, too long to sample at {rate:g} fps")
        count = int(np.floor(span + 1e-6)) + 1
        times = t0 + np.arange(count) / rate
        rot, trans = _sample(nodes, rig, stacks[a].anim, times)
        skeleton = rig.skeleton
        rot = continuous_quaternions(rot)
        deviation = np.abs(trans[:, 1:] - skeleton.rest_offsets[1:]).max(initial=0.0)
        translations = trans if deviation > TRANSLATION_TOLERANCE * skeleton_scale(skeleton) else None
        return Motion(skeleton, rot, trans[:, 0].copy(), rate, translations, names[a])

    return _with_scene(path, extract, geometry=False, animation=True)


# -- characters ----------------------------------------------------------------------------------------

def read_fbx_character(path: str | Path) -> Character:
    """Read a skinned FBX file into a :class:`Character` (skeleton, rest mesh in metres, skin weights).

    Raises:
        MissingSkinError: the file has no skinned mesh.
        UnsupportedFormatError, ParseError: no skeleton, an unsupported version, a corrupt file.
    """

    ufbx = _ufbx(path)

    def extract(scene):
        nodes = list(scene.nodes)
        if len(scene.skin_deformers) == 0:
            raise MissingSkinError("the file holds no skinned mesh, so it is not a character (export it with "
                                   "its mesh and skin weights)")
        rig = _build_rig(scene, nodes)
        return rig.skeleton, _read_mesh(nodes, rig, ufbx.ElementType.LOD_GROUP)

    skeleton, mesh = _with_scene(path, extract, geometry=True, animation=False)
    if mesh is None:
        raise MissingSkinError("no skinned mesh is bound to the skeleton", path=path)
    return Character(skeleton, *mesh, name=Path(path).stem, source_path=str(path))


def _hidden_lod_nodes(nodes: list, parents: np.ndarray, lod_group_type) -> set[int]:
    """Nodes below the second and later levels (children) of every LOD group node."""
    hidden_roots: set[int] = set()
    for g, n in enumerate(nodes):
        if n.attrib_type == lod_group_type:
            levels = [i for i, p in enumerate(parents) if p == g]
            hidden_roots.update(levels[1:])
    if not hidden_roots:
        return set()
    return {i for i in range(len(parents)) if hidden_roots.intersection(_ancestors(parents, i))}


def _triangles(faces: np.ndarray, vertex_indices: np.ndarray) -> np.ndarray:
    """Fan triangulation of polygons (F, 2: first index, count) into vertex triangles (T, 3)."""
    begin = faces[:, 0].astype(np.int64)
    n = faces[:, 1].astype(np.int64)
    keep = n >= 3
    begin, n = begin[keep], n[keep]
    per = n - 2
    face_of = np.repeat(np.arange(len(n)), per)
    k = np.arange(per.sum()) - np.repeat(np.cumsum(per) - per, per)
    b = begin[face_of]
    idx = np.stack([b, b + k + 1, b + k + 2], axis=1)
    return vertex_indices[idx]


def _read_mesh(nodes: list, rig: _Rig, lod_group_type):
    """Every skinned mesh (and rigid mesh under a joint) merged: vertices, faces, joints (V, K), weights."""
    joint_of = {int(n): j for j, n in enumerate(rig.joint_ids)}
    hidden = _hidden_lod_nodes(nodes, rig.parents, lod_group_type)
    instances_of: dict[int, list[int]] = {}
    meshes = {}
    for i, n in enumerate(nodes):  # node -> mesh through the property (see _with_scene on the bindings)
        m = n.mesh
        if m is not None and i not in hidden:
            meshes.setdefault(int(m.typed_id), m)
            instances_of.setdefault(int(m.typed_id), []).append(i)
    parts = []
    skipped, dead_total = [], 0
    for key, mesh in meshes.items():
        instances = instances_of[key]
        positions = np.array(mesh.vertices, dtype=np.float64).reshape(-1, 3)
        if len(positions) == 0:
            continue
        vertex_indices = np.array(mesh.vertex_indices, dtype=np.int64).reshape(-1)
        faces = _triangles(np.array(mesh.faces, dtype=np.int64).reshape(-1, 2), vertex_indices)
        deformers = list(mesh.skin_deformers)
        for inst in instances:
            attach = next((joint_of[a] for a in _ancestors(rig.parents, inst) if a in joint_of), None)
            geometry_to_world = _matrix(nodes[inst].geometry_to_world)
            if deformers:
                verts, sj, sw, dead = _skin(deformers[0], positions, rig, joint_of, geometry_to_world, attach)
                dead_total += dead
            elif attach is not None:
                # A rigid part: it follows its joint from the default pose into the rest pose.
                follow = rig.rest_world[attach] @ np.linalg.inv(rig.static_world[rig.joint_ids[attach]])
                m = follow @ geometry_to_world
                verts = positions @ m[:3, :3].T + m[:3, 3]
                sj = np.full((len(verts), 1), attach, dtype=np.int64)
                sw = np.ones((len(verts), 1))
            else:
                skipped.append(nodes[inst].name)
                continue
            parts.append((verts, faces, sj, sw))
    if skipped:
        warnings.warn(f"skipped {len(skipped)} mesh node(s) that are neither skinned nor under a joint: "
                      f"{', '.join(skipped[:8])}", stacklevel=4)
    if dead_total:
        warnings.warn(f"{dead_total} skinned vertices have no weight; bound rigidly to the mesh's joint",
                      stacklevel=4)
    if not parts:
        return None
    k = max(p[2].shape[1] for p in parts)
    verts, faces, joints, weights, base = [], [], [], [], 0
    for v, f, sj, sw in parts:
        pad = k - sj.shape[1]
        verts.append(v)
        faces.append(f + base)
        joints.append(np.pad(sj, ((0, 0), (0, pad)), mode="edge") if pad else sj)
        weights.append(np.pad(sw, ((0, 0), (0, pad))) if pad else sw)
        base += len(v)
    return (np.concatenate(verts), np.concatenate(faces).reshape(-1, 3), np.concatenate(joints),
            np.concatenate(weights))


def _ancestors(parents: np.ndarray, i: int) -> list[int]:
    out = []
    while i >= 0:
        out.append(i)
        i = int(parents[i])
    return out


def _skin(deformer, positions: np.ndarray, rig: _Rig, joint_of: dict[int, int], geometry_to_world: np.ndarray,
          attach: int | None):
    """Rest-pose vertices (V, 3), joints (V, K) and normalised weights (V, K) of one skinned mesh.

    ``v_rest = sum_k w_k * RestWorld(bone_k) @ GeometryToBone_k @ v``; in the bind pose that is the mesh as
    modelled.
    """
    clusters = list(deformer.clusters)
    cluster_joint = np.zeros(len(clusters), dtype=np.int64)
    bind = np.empty((len(clusters), 4, 4))
    valid = np.zeros(len(clusters), dtype=bool)
    for c, cl in enumerate(clusters):
        b = cl.bone_node
        j = joint_of.get(int(b.typed_id)) if b is not None else None
        if j is None:
            continue
        cluster_joint[c] = j
        bind[c] = rig.rest_world[j] @ _matrix(cl.geometry_to_bone)
        valid[c] = True
    sv = np.array(deformer.vertices, dtype=np.float64).reshape(-1, 3)
    table = np.array(deformer.weights, dtype=np.float64).reshape(-1, 2)
    nv = len(positions)
    if len(sv) != nv:
        raise ParseError(f"skin {deformer.name!r} has {len(sv)} vertices but its mesh has {nv}")
    begin, count = sv[:, 0].astype(np.int64), sv[:, 1].astype(np.int64)
    k = max(int(count.max(initial=0)), 1)
    slot = begin[:, None] + np.arange(k)
    inside = np.arange(k) < count[:, None]
    if np.any(inside & ((slot < 0) | (slot >= len(table)))):
        raise ParseError(f"skin {deformer.name!r} indexes past its {len(table)} weights")
    slot = np.where(inside, slot, 0)
    cluster = np.where(inside, table[slot, 0] if len(table) else 0, 0).astype(np.int64)
    if np.any(inside & ((cluster < 0) | (cluster >= len(clusters)))):
        raise ParseError(f"skin {deformer.name!r} names a cluster it does not have")
    weights = np.where(inside, table[slot, 1] if len(table) else 0.0, 0.0)
    weights = np.where(valid[cluster], np.maximum(weights, 0.0), 0.0)
    total = weights.sum(axis=1)
    dead = total <= 0
    weights = weights / np.where(dead, 1.0, total)[:, None]
    bind_safe = np.where(valid[:, None, None], bind, np.eye(4))
    blended = np.einsum("vk,vkij->vij", weights, bind_safe[cluster])
    verts = np.einsum("vij,vj->vi", blended[:, :3, :3], positions) + blended[:, :3, 3]
    joints = cluster_joint[cluster]
    if np.any(dead):
        j = attach if attach is not None else 0
        follow = rig.rest_world[j] @ np.linalg.inv(rig.static_world[rig.joint_ids[j]]) @ geometry_to_world
        verts[dead] = positions[dead] @ follow[:3, :3].T + follow[:3, 3]
        weights[dead] = 0.0
        weights[dead, 0] = 1.0
        joints[dead] = j
    order = np.argsort(-weights, axis=1, kind="stable")
    weights = np.take_along_axis(weights, order, axis=1)
    joints = np.take_along_axis(joints, order, axis=1)
    keep = max(int((weights > 0).sum(axis=1).max(initial=1)), 1)
    return verts, joints[:, :keep], weights[:, :keep], int(dead.sum())
