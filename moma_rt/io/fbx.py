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

ufbx runs in a short child process (:mod:`moma_rt.io.fbx_scene`) that hands back plain arrays: the
bindings (0.0.5) miscount references and can crash the interpreter, so a crash there costs only the child
and surfaces as a :class:`~moma_rt.errors.ParseError` naming the file.

Clips are animation stacks (takes), by name. Each is sampled at the file's frame rate (its time mode) over
the stack's time span, and frame 0 of the :class:`~moma_rt.motion.Motion` is the span's start, also when a
take starts above zero. A character's mesh is every skinned mesh merged (an LOD group keeps its first level
only), skinned into the rest pose; non-skinned meshes under a joint ride rigidly on it.
"""

from __future__ import annotations

import importlib.util
import json
import pickle
import subprocess
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import quat
from ..character import Character
from ..errors import (ClipNotFoundError, InvalidDataError, MissingSkinError, MomaError, OptionalDependencyError,
                      ParseError, UnsupportedFormatError)
from .. import limits
from ..motion import Motion
from .meshes import merge_skinned_parts
from ..skeleton import Skeleton
from .gltf_rig import local_from_world, skeleton_scale
from .transforms import rigid, trs_matrix

__all__ = ["read_fbx_motion", "read_fbx_character", "list_fbx_clips", "INSTALL_HINT"]

INSTALL_HINT = 'pip install "moma-rt[fbx]"'
TRANSLATION_TOLERANCE = 1e-5  # of the skeleton's height: below it, joint translations count as rest
WORKER = Path(__file__).with_name("fbx_scene.py")
WORKER_TIMEOUT = 600.0  # seconds; a file that takes longer is treated as broken


def _digest(path: str | Path, mode: str, clip: str | int | None = None, fps: float | None = None) -> dict:
    """Run :mod:`moma_rt.io.fbx_scene` on ``path`` and return its plain-data digest of the scene."""
    spec = importlib.util.find_spec("ufbx")
    if spec is None:
        raise OptionalDependencyError(f"reading FBX needs the ufbx package: {INSTALL_HINT}", path=path)
    if isinstance(clip, np.integer):
        clip = int(clip)
    if clip is not None and not isinstance(clip, (str, int)):
        raise ClipNotFoundError(f"a clip is a name or an index, got {clip!r}", path=path)
    if Path(path).exists():
        limits.check_file_size(path, "FBX file")  # before a child process reads it
    args = [sys.executable, *_child_flags(spec), str(WORKER), str(path), mode, json.dumps(clip),
            "" if fps is None else repr(float(fps)), repr(float(limits.limits().max_frames)), _ufbx_folder(spec)]
    try:
        proc = subprocess.run(args, capture_output=True, timeout=WORKER_TIMEOUT, check=False)
    except subprocess.TimeoutExpired:
        raise ParseError(f"the FBX reader gave no answer in {WORKER_TIMEOUT:g} s", path=path) from None
    except OSError as e:
        raise MomaError(f"cannot start the FBX reader ({e})", path=path) from None
    if proc.returncode != 0:
        raise ParseError(f"the FBX reader (ufbx) crashed on this file (exit status {proc.returncode})", path=path)
    try:
        out = pickle.loads(proc.stdout)
    except Exception:  # noqa: BLE001 - a half-written answer is a crash too
        raise ParseError("the FBX reader (ufbx) stopped without an answer", path=path) from None
    if "error" in out:
        raise _load_error(*out["error"], path=path)
    try:
        return _arrays(out)
    except (ValueError, TypeError, KeyError) as e:
        raise ParseError(f"the FBX reader gave an inconsistent answer ({e})", path=path) from None


def _ufbx_folder(spec) -> str:
    """The folder to import ufbx from (its package's parent), or "" when the spec does not say."""
    if spec.submodule_search_locations:
        return str(Path(list(spec.submodule_search_locations)[0]).parent)
    return str(Path(spec.origin).parent) if spec.origin else ""


def _child_flags(spec) -> list[str]:
    """``-I -S`` (isolated, no ``site``): the child skips the site-packages' ``.pth`` processing (about a third
    of its start) and imports ufbx from the folder it is given; plain start when that folder is unknown."""
    return ["-I", "-S"] if _ufbx_folder(spec) else []


def _array(packed) -> np.ndarray:
    """``(bytes, struct format, shape)`` from :mod:`moma_rt.io.fbx_scene` as a float64/int64 array."""
    data, fmt, shape = packed
    a = np.frombuffer(data, dtype=np.dtype(fmt)).reshape(shape)
    return a.astype(np.int64 if a.dtype.kind in "iu" else np.float64)


def _matrices(columns: list) -> np.ndarray:
    """Affine matrices given as 12 floats (four columns) -> (N, 4, 4)."""
    m = np.zeros((len(columns), 4, 4))
    if columns:
        m[:, :3, :] = np.swapaxes(np.array(columns, dtype=np.float64).reshape(-1, 4, 3), 1, 2)
    m[:, 3, 3] = 1.0
    return m


def _arrays(d: dict) -> dict:
    """The digest with numpy arrays in place of its lists and buffers."""
    if "parents" not in d:
        return d
    d["parents"] = np.array(d["parents"], dtype=np.int64)
    d["is_bone"] = np.array(d["is_bone"], dtype=bool)
    d["static_world"] = _matrices(d["static_world"])
    for skin in d["skins"]:
        skin["bone"] = np.array(skin["bone"], dtype=np.int64)
        skin["bind_to_world"] = _matrices(skin["bind_to_world"])
        skin["geometry_to_bone"] = _matrices(skin["geometry_to_bone"])
        if skin["weights"] is not None:  # per cluster: vertex indices, weights, count per cluster
            vertex, weight, counts = skin["weights"]
            skin["weights"] = (_array(vertex).reshape(-1), _array(weight).reshape(-1),
                               np.array(counts, dtype=np.int64).reshape(-1))
    if "meshes" in d:
        d["is_lod_group"] = np.array(d["is_lod_group"], dtype=bool)
        d["geometry_to_world"] = _matrices(d["geometry_to_world"])
        d["mesh_of"] = np.array(d["mesh_of"], dtype=np.int64)
        for mesh in d["meshes"].values():
            mesh["vertices"] = _array(mesh["vertices"]).reshape(-1, 3)
            mesh["vertex_indices"] = _array(mesh["vertex_indices"]).reshape(-1)
            mesh["faces"] = _array(mesh["faces"]).reshape(-1, 2)
    if "trs" in d:
        wanted = np.array(d["wanted"], dtype=np.int64)
        trs = np.zeros((len(d["parents"]), d["frames"], 10))
        trs[..., 6] = 1.0
        trs[..., 7:] = 1.0
        trs[wanted] = _array(d["trs"])
        d["trs"] = trs
    return d


def _load_error(kind: str, text: str, path) -> MomaError:
    text = text.strip() or kind
    if kind == "missing":
        return OptionalDependencyError(f"reading FBX needs the ufbx package: {INSTALL_HINT}", path=path)
    if kind == "UnsupportedVersionError":
        return UnsupportedFormatError(f"unsupported FBX version ({text})", path=path)
    if kind == "TruncatedFileError":
        return ParseError(f"truncated FBX file ({text})", path=path)
    if kind in ("UnrecognizedFileFormatError", "EmptyFileError"):
        return ParseError(f"not an FBX file ({text})", path=path)
    if kind == "FileNotFoundError":
        return MomaError("file not found", path=path)
    return ParseError(f"malformed FBX ({kind}: {text})", path=path)


# -- the rig -------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Rig:
    """The joints of a scene, with what sampling and skinning need.

    Attributes:
        skeleton: scale-free skeleton in metres, rest = bind pose (else default pose).
        joint_ids: scene node index of each joint. (J,)
        parents: scene parent index of every node (-1 for the scene root). (N,)
        static_world: default world matrix of every node, with scale. (N, 4, 4)
        rest_world: world matrix of each joint in the rest pose, with scale. (J, 4, 4)
    """

    skeleton: Skeleton
    joint_ids: np.ndarray
    parents: np.ndarray
    static_world: np.ndarray
    rest_world: np.ndarray


def _ancestors(parents: np.ndarray, i: int) -> list[int]:
    out = []
    while i >= 0:
        out.append(i)
        i = int(parents[i])
    return out


def _build_rig(d: dict) -> _Rig:
    """Joints, their order and the rest pose from a digest (see the module docstring)."""
    parents = d["parents"]
    n_nodes = len(parents)
    if not np.all((parents >= -1) & (parents < n_nodes)):
        raise ParseError("the node hierarchy is inconsistent")
    children: list[list[int]] = [[] for _ in range(n_nodes)]
    for i, p in enumerate(parents):
        if p >= 0:
            children[p].append(i)
    candidates = set(np.flatnonzero(d["is_bone"]).tolist())
    bind: dict[int, np.ndarray] = {}
    for skin in d["skins"]:
        for b, m in zip(skin["bone"], skin["bind_to_world"]):
            if b >= 0:
                candidates.add(int(b))
                bind.setdefault(int(b), m)
    candidates.discard(0)  # the scene root is never a joint
    if not candidates:
        raise UnsupportedFormatError("the file holds no skeleton (no bones / LimbNodes and no skin clusters)")
    chains = {i: _ancestors(parents, i) for i in candidates}
    # Separate trees under the scene root: keep the one with the most bones.
    tops: dict[int, list[int]] = {}
    for i, ch in chains.items():
        tops.setdefault(ch[-2] if len(ch) >= 2 else ch[-1], []).append(i)
    if len(tops) > 1:
        keep = max(tops, key=lambda t: (len(tops[t]), -t))
        dropped = [d["names"][t] for t in tops if t != keep]
        warnings.warn(f"{len(tops)} separate bone trees; kept {d['names'][keep]!r} ({len(tops[keep])} bones), "
                      f"dropped {', '.join(dropped[:6])}", stacklevel=4)
        candidates = set(tops[keep])
    first = chains[min(candidates)]
    common = set(first)
    for i in candidates:
        common &= set(chains[i])
    root = next(a for a in first if a in common)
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
    static_world = d["static_world"]
    rest = np.empty((len(order), 4, 4))
    for j, n in enumerate(order):
        if n in bind:
            rest[j] = bind[n]
        elif j == 0:
            rest[j] = static_world[n]
        else:
            rest[j] = rest[jparents[j]] @ np.linalg.solve(static_world[parents[n]], static_world[n])
    if not np.all(np.isfinite(rest)):
        raise InvalidDataError("the rest pose holds NaN or infinite transforms")
    rot, offsets = local_from_world(rigid(rest), jparents)
    skeleton = Skeleton(_unique_names([d["names"][n] for n in order], order), jparents, offsets, rot)
    return _Rig(skeleton, np.array(order, dtype=np.int64), parents, static_world, rest)


def _unique_names(raw: list[str], ids: list[int]) -> tuple[str, ...]:
    """Names as in the file; an empty one becomes ``node{i}``, a repeated one ``name_2``."""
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


# -- clips ---------------------------------------------------------------------------------------------

def list_fbx_clips(path: str | Path) -> list[str]:
    """Names of the animation stacks (takes) of an FBX file (``clip{i}`` for unnamed ones)."""
    return list(_digest(path, "clips")["clips"])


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
    d = _digest(path, "motion", clip, fps)
    names = d["clips"]
    problem = d.get("clip_error")
    if problem == "none":
        raise ClipNotFoundError("the file holds no animation stacks (takes)", path=path)
    if problem == "missing":
        raise ClipNotFoundError(f"no clip {clip!r}; the file holds {len(names)}: {', '.join(names)}", path=path)
    if problem == "span":
        span = d["t1"] - d["t0"]
        if np.isfinite(span):  # the frame limit: a LimitError saying how to raise it
            limits.check_clip(int(span * d["rate"]) + 1, 1, path, what=f"take {names[d['clip']]!r}")
        raise ParseError(f"take {names[d['clip']]!r} spans {d['t0']:.4g} to {d['t1']:.4g} s, which cannot be "
                         f"sampled at {d['rate']:g} fps", path=path)
    try:
        rig = _build_rig(d)
        rot, trans = _sample(d["trs"], rig)
        skeleton = rig.skeleton
        rot = quat.continuous(rot)
        deviation = np.abs(trans[:, 1:] - skeleton.rest_offsets[1:]).max(initial=0.0)
        translations = trans if deviation > TRANSLATION_TOLERANCE * skeleton_scale(skeleton) else None
        limits.check_clip(rot.shape[0], skeleton.num_joints, path, fps=d["rate"])
        return Motion(skeleton, rot, trans[:, 0].copy(), d["rate"], translations, names[d["clip"]])
    except MomaError as e:
        raise e.with_path(path)


def _sample(trs: np.ndarray, rig: _Rig) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations (T, J, 4) and translations (T, J, 3) of the joints from every node's evaluated local
    transform (N, T, 10: translation, rotation xyzw, scale), composed down the hierarchy for all frames at
    once, one node at a time."""
    if not np.all(np.isfinite(trs)):
        raise InvalidDataError("the animation evaluates to NaN or infinite transforms")
    needed = sorted({a for n in rig.joint_ids for a in _ancestors(rig.parents, int(n))},
                    key=lambda i: len(_ancestors(rig.parents, i)))
    world: dict[int, np.ndarray] = {}
    for i in needed:
        local = trs_matrix(trs[i, :, 0:3], quat.from_xyzw(trs[i, :, 3:7]), trs[i, :, 7:10])
        p = int(rig.parents[i])
        world[i] = local if p < 0 else world[p] @ local
    g = rigid(np.stack([world[int(n)] for n in rig.joint_ids], axis=1))
    return local_from_world(g, rig.skeleton.parents)


# -- characters ----------------------------------------------------------------------------------------

def read_fbx_character(path: str | Path) -> Character:
    """Read a skinned FBX file into a :class:`Character` (skeleton, rest mesh in metres, skin weights).

    Raises:
        MissingSkinError: the file has no skinned mesh.
        UnsupportedFormatError, ParseError: no skeleton, an unsupported version, a corrupt file.
    """
    d = _digest(path, "character")
    try:
        if not d["skins"]:
            raise MissingSkinError("the file holds no skinned mesh, so it is not a character (export it with "
                                   "its mesh and skin weights)")
        rig = _build_rig(d)
        mesh = _read_mesh(d, rig)
        if mesh is None:
            raise MissingSkinError("no skinned mesh is bound to the skeleton")
        return Character(rig.skeleton, *mesh, name=Path(path).stem, source_path=str(path))
    except MomaError as e:
        raise e.with_path(path)


def _hidden_lod_nodes(is_lod_group: np.ndarray, parents: np.ndarray) -> set[int]:
    """Nodes below the second and later levels (children) of every LOD group node."""
    hidden_roots: set[int] = set()
    for g in np.flatnonzero(is_lod_group):
        hidden_roots.update(np.flatnonzero(parents == g)[1:].tolist())
    if not hidden_roots:
        return set()
    return {i for i in range(len(parents)) if hidden_roots.intersection(_ancestors(parents, i))}


def _triangles(faces: np.ndarray, vertex_indices: np.ndarray, num_vertices: int) -> np.ndarray:
    """Fan triangulation of polygons (F, 2: first index, count) into vertex triangles (T, 3)."""
    begin, n = faces[:, 0], faces[:, 1]
    keep = n >= 3
    begin, n = begin[keep], n[keep]
    if np.any(begin < 0) or np.any(begin + n > len(vertex_indices)):
        raise ParseError("mesh faces index past the mesh's indices")
    per = n - 2
    face_of = np.repeat(np.arange(len(n)), per)
    k = np.arange(per.sum()) - np.repeat(np.cumsum(per) - per, per)
    b = begin[face_of]
    tri = vertex_indices[np.stack([b, b + k + 1, b + k + 2], axis=1)]
    if tri.size and (tri.min() < 0 or tri.max() >= num_vertices):
        raise ParseError(f"mesh indices point past its {num_vertices} vertices")
    return tri.reshape(-1, 3)


def _read_mesh(d: dict, rig: _Rig):
    """Every skinned mesh (and rigid mesh under a joint) merged: vertices, faces, joints (V, K), weights."""
    joint_of = {int(n): j for j, n in enumerate(rig.joint_ids)}
    hidden = _hidden_lod_nodes(d["is_lod_group"], rig.parents)
    parts = []
    skipped, dead_total = [], 0
    for inst, key in enumerate(d["mesh_of"]):
        if key < 0 or inst in hidden:
            continue
        mesh = d["meshes"][int(key)]
        positions = mesh["vertices"]
        if len(positions) == 0:
            continue
        faces = _triangles(mesh["faces"], mesh["vertex_indices"], len(positions))
        attach = next((joint_of[a] for a in _ancestors(rig.parents, inst) if a in joint_of), None)
        geometry_to_world = d["geometry_to_world"][inst]
        if mesh["skin"] >= 0:
            verts, sj, sw, dead = _skin(d["skins"][mesh["skin"]], positions, rig, joint_of, geometry_to_world,
                                        attach)
            dead_total += dead
        elif attach is not None:
            # A rigid part: it follows its joint from the default pose into the rest pose.
            m = _follow(rig, attach) @ geometry_to_world
            verts = positions @ m[:3, :3].T + m[:3, 3]
            sj = np.full((len(verts), 1), attach, dtype=np.int64)
            sw = np.ones((len(verts), 1))
        else:
            skipped.append(d["names"][inst])
            continue
        parts.append((verts, faces, sj, sw))
    if skipped:
        warnings.warn(f"skipped {len(skipped)} mesh node(s) that are neither skinned nor under a joint: "
                      f"{', '.join(skipped[:8])}", stacklevel=3)
    if dead_total:
        warnings.warn(f"{dead_total} skinned vertices have no weight; bound rigidly to the mesh's joint",
                      stacklevel=3)
    return merge_skinned_parts(parts)


def _follow(rig: _Rig, j: int) -> np.ndarray:
    """What carries joint ``j``'s default world transform onto its rest one. (4, 4)"""
    return rig.rest_world[j] @ np.linalg.inv(rig.static_world[rig.joint_ids[j]])


def _weight_table(skin: dict, nv: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The clusters' (vertex, weight) lists as per-vertex runs: first row (V,), row count (V,) and the rows
    (W, 2: cluster, weight), rows grouped by vertex in cluster order."""
    vertex, weight, counts = skin["weights"]
    if len(vertex) != len(weight) or counts.sum() != len(vertex) or len(counts) != len(skin["bone"]):
        raise ParseError(f"skin {skin['name']!r} has inconsistent cluster weights")
    if len(vertex) and (vertex.min() < 0 or vertex.max() >= nv):
        raise ParseError(f"skin {skin['name']!r} weights vertices past its mesh's {nv}")
    cluster = np.repeat(np.arange(len(counts)), counts)
    order = np.argsort(vertex, kind="stable")
    count = np.bincount(vertex, minlength=nv)
    begin = np.cumsum(count) - count
    return begin, count, np.stack([cluster[order], weight[order]], axis=1)


def _skin(skin: dict, positions: np.ndarray, rig: _Rig, joint_of: dict[int, int], geometry_to_world: np.ndarray,
          attach: int | None):
    """Rest-pose vertices (V, 3), joints (V, K) and normalised weights (V, K) of one skinned mesh.

    ``v_rest = sum_k w_k * RestWorld(bone_k) @ GeometryToBone_k @ v``; in the bind pose that is the mesh as
    modelled. Vertices without weight ride rigidly on the mesh's joint.
    """
    n_clusters = len(skin["bone"])
    cluster_joint = np.array([joint_of.get(int(b), -1) for b in skin["bone"]], dtype=np.int64).reshape(-1)
    valid = cluster_joint >= 0
    bind = np.broadcast_to(np.eye(4), (n_clusters, 4, 4)).copy()
    if np.any(valid):
        bind[valid] = rig.rest_world[cluster_joint[valid]] @ skin["geometry_to_bone"][valid]
    nv = len(positions)
    begin, count, table = _weight_table(skin, nv)
    k = max(int(count.max(initial=0)), 1)
    slot = begin[:, None] + np.arange(k)
    inside = np.arange(k) < count[:, None]
    if np.any(inside & ((slot < 0) | (slot >= len(table)))):
        raise ParseError(f"skin {skin['name']!r} indexes past its {len(table)} weights")
    slot = np.where(inside, slot, 0)
    cluster = np.where(inside, table[slot, 0] if len(table) else 0, 0).astype(np.int64)
    if np.any(inside & ((cluster < 0) | (cluster >= n_clusters))):
        raise ParseError(f"skin {skin['name']!r} names a cluster it does not have")
    weights = np.where(inside, table[slot, 1] if len(table) else 0.0, 0.0)
    if not np.all(np.isfinite(weights)):
        raise InvalidDataError(f"skin {skin['name']!r} holds NaN or infinite weights")
    weights = np.where(valid[cluster] if n_clusters else False, np.maximum(weights, 0.0), 0.0)
    total = weights.sum(axis=1)
    dead = total <= 0
    weights = weights / np.where(dead, 1.0, total)[:, None]
    blended = np.einsum("vk,vkij->vij", weights, bind[cluster]) if n_clusters else np.zeros((nv, 4, 4))
    verts = np.einsum("vij,vj->vi", blended[:, :3, :3], positions) + blended[:, :3, 3]
    joints = np.where(valid[cluster], cluster_joint[cluster], 0) if n_clusters else np.zeros((nv, k), np.int64)
    if np.any(dead):
        j = attach if attach is not None else 0
        m = _follow(rig, j) @ geometry_to_world
        verts[dead] = positions[dead] @ m[:3, :3].T + m[:3, 3]
        weights[dead] = 0.0
        weights[dead, 0] = 1.0
        joints[dead] = j
    order = np.argsort(-weights, axis=1, kind="stable")
    weights = np.take_along_axis(weights, order, axis=1)
    joints = np.take_along_axis(joints, order, axis=1)
    keep = max(int((weights > 0).sum(axis=1).max(initial=1)), 1)
    return verts, joints[:, :keep], weights[:, :keep], int(dead.sum())
