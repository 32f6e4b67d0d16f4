"""A skinned glTF/GLB file's mesh: :func:`read_gltf_character`.

All skinned meshes are merged onto the rig's skeleton (:mod:`moma_rt.io.gltf_rig`), skinned into its rest
pose with the glTF formula ``v = sum_k w_k * (JointWorld_k @ IBM_k) @ v_bind``. Non-skinned meshes under a
joint (rigid parts) are included, weighted 1 to their nearest joint. Other non-skinned meshes are skipped
with a warning. Morph targets are ignored (with a warning).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from ..character import Character
from ..errors import InvalidDataError
from .gltf_doc import GltfDoc, get, is_int
from .gltf_rig import GltfRig, load_rig, reading
from .meshes import merge_skinned_parts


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

