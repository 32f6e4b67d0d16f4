"""Write a motion baked onto a character as one binary GLB.

- A character read from a glTF/GLB (``character.source_path``) keeps its file: materials, textures, meshes
  and other animations stay, and one animation is added first (viewers play the first) whose channels
  drive ``character.source_nodes``.
  For every joint and frame the node-local TRS is the one whose world matrix is the motion's rigid world
  transform times the joint's constant remainder ``S`` (the inverse of the reader's extraction); the root
  also undoes the non-joint ancestors that the reader baked into it.
- A generated character (no source file) gets a GLB built from scratch: one node per joint with the rest
  local TRS, one skinned mesh (top four influences), inverse bind matrices of the rest pose, a plain
  material and the animation.

Buffers are merged into the GLB's BIN chunk (data URIs and external files decoded), and the file is written
through :func:`~moma_rt.io.atomic.atomic_path`.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from .. import quat
from ..character import Character
from ..errors import InvalidDataError, MomaError, ParseError
from ..motion import Motion
from .atomic import atomic_path
from .glb import pack_glb
from .gltf_rig import clip_names, load_rig, reading
from .gltf_doc import ACCESSOR_SHAPES, COMPONENT_DTYPES, GltfDoc, data_uri_mime, decode_data_uri, get
from .transforms import decompose, rigid_inverse

FLOAT, UINT8, UINT16, UINT32 = 5126, 5121, 5123, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
SCALE_TOLERANCE = 1e-6
GENERATOR = "moma-rt"


def write_glb(character: Character, motion: Motion, path: str | Path, clip_name: str | None = None) -> None:
    """Write ``motion`` on ``character`` as a GLB at ``path`` (atomically).

    Args:
        character: the skinned character the motion animates; its ``source_path`` (a .glb/.gltf) is kept.
        motion: a clip on ``character.skeleton`` (same joint names, in order).
        path: output file.
        clip_name: the new animation's name; default ``motion.name`` or ``"retargeted"``. A name that the
            source file already uses gets a suffix (``walk`` -> ``walk_2``).

    Raises:
        InvalidDataError: the motion does not fit the character, or holds non-finite values.
        MomaError: the character's source file cannot be read.
    """
    path = Path(path)
    if motion.skeleton.names != character.skeleton.names:
        raise InvalidDataError(f"the motion's {motion.skeleton.num_joints} joints do not match the character "
                               f"{character.name!r} ({character.skeleton.num_joints} joints)", path=path)
    if motion.num_frames == 0:
        raise InvalidDataError("the motion has no frames", path=path)
    name = clip_name or motion.name or "retargeted"
    source = character.source_path
    try:
        if source and Path(source).suffix.lower() in (".glb", ".gltf"):
            with reading(source):
                doc, blob = _from_source(character, motion, name)
        else:
            doc, blob = _from_scratch(character, motion, name)
        data = pack_glb(doc, blob)
    except MomaError as e:
        raise e.with_path(path)
    except ValueError as e:  # json refuses NaN
        raise InvalidDataError(f"cannot write non-finite values ({e})", path=path) from None
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


class _Blob:
    """The BIN chunk being built, with the document's bufferViews and accessors it appends to."""

    def __init__(self, views: list, accessors: list):
        self.parts: list[bytes] = []
        self.size = 0
        self.views = views
        self.accessors = accessors

    def append(self, data: bytes) -> int:
        """Append ``data`` 4-byte aligned; returns its offset."""
        pad = -self.size % 4
        if pad:
            self.parts.append(b"\0" * pad)
            self.size += pad
        offset = self.size
        self.parts.append(bytes(data))
        self.size += len(data)
        return offset

    def view(self, data: bytes, target: int | None = None) -> int:
        v = {"buffer": 0, "byteOffset": self.append(data), "byteLength": len(data)}
        if target is not None:
            v["target"] = target
        self.views.append(v)
        return len(self.views) - 1

    def accessor(self, values: np.ndarray, ctype: int, atype: str, target: int | None = None,
                 bounds: bool = False) -> int:
        dtype = {FLOAT: "<f4", UINT8: "<u1", UINT16: "<u2", UINT32: "<u4"}[ctype]
        arr = np.ascontiguousarray(values, dtype=dtype)
        if ctype == FLOAT and not np.all(np.isfinite(arr)):
            raise InvalidDataError("cannot write NaN or infinite values")
        flat = arr.reshape(len(arr), -1)
        acc = {"bufferView": self.view(arr.tobytes(), target), "componentType": ctype, "count": len(arr),
               "type": atype}
        if bounds:
            cast = float if ctype == FLOAT else int
            acc["min"] = [cast(x) for x in flat.min(axis=0)]
            acc["max"] = [cast(x) for x in flat.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def bytes(self) -> bytes:
        return b"".join(self.parts)


def _animation(blob: _Blob, name: str, fps: float, nodes: list[int], translations: np.ndarray,
               rotations: np.ndarray, scales: np.ndarray | None) -> dict:
    """A LINEAR animation driving ``nodes``: translations (T, J, 3), rotations wxyz (T, J, 4), scales."""
    t = translations.shape[0]
    times = blob.accessor(np.arange(t) / fps, FLOAT, "SCALAR", bounds=True)
    rot = quat.to_xyzw(quat.continuous(quat.normalize(rotations)))  # LINEAR keys slerp
    samplers, channels = [], []
    for j, node in enumerate(nodes):
        tracks = [("translation", translations[:, j], "VEC3"), ("rotation", rot[:, j], "VEC4")]
        if scales is not None and np.any(np.abs(scales[:, j] - 1.0) > SCALE_TOLERANCE):
            tracks.append(("scale", scales[:, j], "VEC3"))
        for target, values, atype in tracks:
            out = blob.accessor(values, FLOAT, atype)
            samplers.append({"input": times, "interpolation": "LINEAR", "output": out})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": target}})
    return {"name": name, "samplers": samplers, "channels": channels}


def _world_matrices(motion: Motion) -> np.ndarray:
    """Rigid world 4x4 transforms of the motion's joints. (T, J, 4, 4)"""
    wr, wp = motion.fk()
    g = np.zeros(wr.shape[:-1] + (4, 4))
    g[..., :3, :3] = quat.to_matrix(wr)
    g[..., :3, 3] = wp
    g[..., 3, 3] = 1.0
    return g


# -- a character with a source file --------------------------------------------------------------------

def _from_source(character: Character, motion: Motion, name: str) -> tuple[dict, bytes]:
    doc = GltfDoc(character.source_path)
    rig = load_rig(doc)
    nodes = tuple(character.source_nodes) if character.source_nodes is not None else rig.joint_nodes
    if nodes != rig.joint_nodes or rig.skeleton.names != character.skeleton.names:
        raise InvalidDataError("the character's joints no longer match its source file "
                               f"({len(nodes)} joints against {len(rig.joint_nodes)}); write it without "
                               "source_path to build a new GLB", path=doc.path)
    g = _world_matrices(motion)
    world = g @ rig.stretch
    try:
        stretch_inv = np.linalg.inv(rig.stretch)
        root_parent_inv = np.linalg.inv(rig.root_parent_world)
    except np.linalg.LinAlgError:
        raise InvalidDataError("a joint or its ancestors has zero scale, so its animation cannot be written",
                               path=doc.path) from None
    parents = rig.skeleton.parents
    local = np.empty_like(world)
    local[:, 0] = root_parent_inv @ world[:, 0]
    # parent node world = G_parent @ S_parent, whose inverse is S_parent^-1 @ G_parent^-1.
    local[:, 1:] = stretch_inv[parents[1:]] @ rigid_inverse(g[:, parents[1:]]) @ world[:, 1:]
    translations, rotations, scales = decompose(local)

    gltf = doc.gltf
    views = []
    gltf["accessors"] = list(doc.accessors)
    blob = _Blob(views, gltf["accessors"])
    for i, bv in enumerate(doc.buffer_views):
        data, offset, length, _ = doc.buffer_view(i, f"bufferViews[{i}]")
        merged = dict(bv, buffer=0, byteOffset=blob.append(data[offset:offset + length]))
        views.append(merged)
    gltf["bufferViews"] = views
    _drop_redundant_strides(doc, views)
    _embed_images(doc, gltf, blob)
    for n in nodes:
        node = doc.nodes[n]
        if "matrix" in node:  # animated nodes must use TRS
            t, r, s = doc.node_trs(n)
            del node["matrix"]
            node.update(translation=t.tolist(), rotation=quat.to_xyzw(r).tolist(), scale=s.tolist())
    taken = set(clip_names(doc))
    unique, k = name, 2
    while unique in taken:  # keep the file's clips readable by name: "walk" becomes "walk_2"
        unique, k = f"{name}_{k}", k + 1
    animation = _animation(blob, unique, motion.fps, list(nodes), translations, rotations, scales)
    # First, so viewers (which play animation 0) and readers (default clip) show the retargeted clip.
    gltf["animations"] = [animation] + list(doc.animations)
    data = blob.bytes()
    if data:
        gltf["buffers"] = [{"byteLength": len(data)}]
    else:
        gltf.pop("buffers", None)
    return gltf, data


def _drop_redundant_strides(doc: GltfDoc, views: list[dict]) -> None:
    """Remove a byteStride equal to the element size from views that animation samplers or inverse bind
    matrices read (the spec forbids byteStride there; some exporters write it anyway). Lossless."""
    banned: set[int] = set()
    for anim in doc.animations:
        for sampler in get(anim, "samplers", []):
            banned.update(a for a in (get(sampler, "input"), get(sampler, "output")) if isinstance(a, int))
    banned.update(get(s, "inverseBindMatrices") for s in doc.skins if isinstance(get(s, "inverseBindMatrices"), int))
    sizes: dict[int, set[int]] = {}
    users: dict[int, set[int]] = {}
    for i, acc in enumerate(doc.accessors):
        bv = get(acc, "bufferView")
        if isinstance(bv, int) and 0 <= bv < len(views):
            cols, rows = ACCESSOR_SHAPES.get(get(acc, "type"), (0, 0))
            size = COMPONENT_DTYPES[get(acc, "componentType")].itemsize if get(acc, "componentType") in \
                COMPONENT_DTYPES else 0
            sizes.setdefault(bv, set()).add(cols * rows * size)
            users.setdefault(bv, set()).add(i)
    for bv, used_by in users.items():
        if used_by & banned and "byteStride" in views[bv] and sizes[bv] == {views[bv]["byteStride"]}:
            del views[bv]["byteStride"]


def _embed_images(doc: GltfDoc, gltf: dict, blob: _Blob) -> None:
    """Move images given by URI (data URIs, files beside the source) into the BIN chunk."""
    images = get(gltf, "images", [])
    if not isinstance(images, list):
        return
    for i, image in enumerate(images):
        uri = get(image, "uri")
        if not isinstance(uri, str):
            continue
        if uri.startswith("data:"):
            data = decode_data_uri(uri, doc, f"images[{i}].uri")
            mime = get(image, "mimeType") or data_uri_mime(uri)
        else:
            try:
                data = doc.read_uri(uri, f"images[{i}].uri")  # refuses URIs that leave the file's folder
            except ParseError:
                warnings.warn(f"{doc.path}: images[{i}] ({uri}) not found; the GLB keeps its URI", stacklevel=4)
                continue
            mime = get(image, "mimeType")
        mime = mime or _sniff_mime(data)
        if mime is None:
            warnings.warn(f"{doc.path}: images[{i}] is neither PNG nor JPEG; the GLB keeps its URI", stacklevel=4)
            continue
        del image["uri"]
        image["bufferView"] = blob.view(data)
        image["mimeType"] = mime


def _sniff_mime(data: bytes) -> str | None:
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "image/png"
    if data[:3] == b"\xff\xd8\xff":
        return "image/jpeg"
    return None


# -- a generated character -----------------------------------------------------------------------------

def _from_scratch(character: Character, motion: Motion, name: str) -> tuple[dict, bytes]:
    sk = character.skeleton
    j = sk.num_joints
    gltf: dict = {"asset": {"version": "2.0", "generator": GENERATOR}, "scene": 0}
    blob = _Blob([], [])
    nodes = []
    for k in range(j):
        node = {"name": sk.names[k], "translation": sk.rest_offsets[k].tolist(),
                "rotation": quat.to_xyzw(quat.normalize(sk.rest_rotations[k])).tolist()}
        kids = [int(c) for c in sk.children[k]]
        if kids:
            node["children"] = kids
        nodes.append(node)
    rest_rot, rest_pos = sk.rest_pose
    rest = np.zeros((j, 4, 4))
    rest[:, :3, :3] = quat.to_matrix(rest_rot)
    rest[:, :3, 3] = rest_pos
    rest[:, 3, 3] = 1.0
    ibm = np.swapaxes(rigid_inverse(rest), -1, -2).reshape(j, 16)  # column-major
    skin = {"joints": list(range(j)), "skeleton": 0,
            "inverseBindMatrices": blob.accessor(ibm, FLOAT, "MAT4")}
    scene_nodes = [0]
    if character.has_mesh:
        gltf["meshes"] = [_mesh(character, blob)]
        gltf["materials"] = [{"name": "moma-rt grey", "pbrMetallicRoughness": {
            "baseColorFactor": [0.72, 0.72, 0.75, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.8}}]
        nodes.append({"name": f"{character.name or 'character'}_mesh", "mesh": 0, "skin": 0})
        scene_nodes.append(j)
    tr = motion.translations if motion.translations is not None else np.broadcast_to(
        sk.rest_offsets, (motion.num_frames, j, 3))
    tr = np.array(tr, dtype=np.float64)
    tr[:, 0] = motion.root_positions
    animation = _animation(blob, name, motion.fps, list(range(j)), tr, motion.rotations, None)
    gltf.update(nodes=nodes, skins=[skin], scenes=[{"name": character.name or "scene", "nodes": scene_nodes}],
                animations=[animation], accessors=blob.accessors, bufferViews=blob.views)
    data = blob.bytes()
    gltf["buffers"] = [{"byteLength": len(data)}]
    return gltf, data


def _mesh(character: Character, blob: _Blob) -> dict:
    """The mesh with POSITION, NORMAL, JOINTS_0/WEIGHTS_0 (top four influences) and indices."""
    v = character.vertices
    f = character.faces
    joints4, weights4 = top_influences(character.skin_joints, character.skin_weights, 4)
    attrs = {
        "POSITION": blob.accessor(v, FLOAT, "VEC3", ARRAY_BUFFER, bounds=True),
        "NORMAL": blob.accessor(vertex_normals(v, f), FLOAT, "VEC3", ARRAY_BUFFER),
        "JOINTS_0": blob.accessor(joints4, UINT8 if character.skeleton.num_joints <= 256 else UINT16, "VEC4",
                                  ARRAY_BUFFER),
        "WEIGHTS_0": blob.accessor(weights4, FLOAT, "VEC4", ARRAY_BUFFER),
    }
    index_type = UINT16 if len(v) <= 65535 else UINT32
    indices = blob.accessor(f.reshape(-1), index_type, "SCALAR", ELEMENT_ARRAY_BUFFER)
    return {"name": character.name or "mesh",
            "primitives": [{"attributes": attrs, "indices": indices, "material": 0, "mode": 4}]}


def top_influences(joints: np.ndarray, weights: np.ndarray, k: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` strongest influences per vertex, renormalised in float32. (V, K) x2 -> (V, k) int, float32

    Unused slots get joint 0 and weight 0.
    """
    order = np.argsort(-weights, axis=1, kind="stable")[:, :k]
    w = np.take_along_axis(weights, order, axis=1)
    jj = np.take_along_axis(joints, order, axis=1)
    if w.shape[1] < k:
        pad = k - w.shape[1]
        w = np.pad(w, ((0, 0), (0, pad)))
        jj = np.pad(jj, ((0, 0), (0, pad)))
    w = (w / w.sum(axis=1, keepdims=True)).astype(np.float32)
    # Put the float32 rounding into the largest weight so that each row sums to 1 as closely as float32 can.
    w[:, 0] = np.float32(1.0) - w[:, 1:].sum(axis=1, dtype=np.float32)
    jj = np.where(w > 0, jj, 0)
    return jj, w


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals; (0, 1, 0) where a vertex has no faces. (V, 3)"""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = np.zeros_like(vertices)
    for c in range(3):
        np.add.at(n, faces[:, c], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(length > 1e-20, n / np.maximum(length, 1e-30), np.array([0.0, 1.0, 0.0]))


__all__ = ["write_glb", "pack_glb", "top_influences", "vertex_normals"]
