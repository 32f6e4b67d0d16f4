"""FBX scene digest: run as a child process by :mod:`moma_rt.io.fbx`, it loads one file with ufbx and
writes plain numpy arrays (pickled) to stdout, then leaves without tearing the scene down.

Why a child process: the ufbx bindings (0.0.5) count references wrongly when a list hands out an element
whose wrapper already exists, and freeing a scene can then crash the interpreter. Here every list is read
once, every wrapper is kept alive until ``os._exit``, and a crash costs only this process, which the parent
reports as a :class:`~moma_rt.errors.ParseError` naming the file. This file imports neither moma_rt nor
numpy, so the child starts fast: arrays travel as ``(bytes, format, shape)`` from the bindings' buffers,
matrices as 12 floats (four columns), and the parent turns them into numpy (:func:`moma_rt.io.fbx._array`).

    python [-I -S] fbx_scene.py FILE clips|motion|character [CLIP_JSON] [FPS] [MAX_FRAMES] [UFBX_FOLDER]
"""

from __future__ import annotations

import json
import math
import os
import pickle
import sys
from array import array

KEEP: list = []  # every wrapper the bindings hand out lives until os._exit


def _keep(x):
    KEEP.append(x)
    return x


def _items(lst) -> list:
    return [_keep(x) for x in list(_keep(lst))]


def _matrix(m) -> tuple:
    """An affine ufbx matrix (a named tuple of four Vec3 columns) as 12 floats, column after column."""
    c0, c1, c2, c3 = m
    return (*c0, *c1, *c2, *c3)


def _buffer(lst) -> tuple:
    """A bindings' list (vertices, indices, skin weights) as (bytes, struct format, shape): straight from its
    buffer where it has one, else as int64 for a list of integers (``Uint32List`` has no buffer), else row
    by row (lists of tuples)."""
    _keep(lst)
    try:
        view = memoryview(lst)
    except TypeError:
        try:
            ints = array("q", lst)  # a C loop over the list's integers
        except TypeError:
            pass
        else:
            return ints.tobytes(), "q", (len(ints),)
        rows = list(lst)
        if rows and isinstance(rows[0], (int, float)):
            return array("d", rows).tobytes(), "d", (len(rows),)
        flat = array("d", (float(x) for r in rows for x in r))
        return flat.tobytes(), "d", (len(rows), len(rows[0]) if rows else 0)
    return bytes(view), view.format, tuple(view.shape)


def _cluster_weights(clusters: list) -> tuple:
    """Every cluster's (vertex, weight) pairs, concatenated: vertex indices (int64), weights (float64) and the
    count per cluster. From the clusters' own lists (weights have a buffer), not the deformer's per-vertex
    tables, which the bindings hand out one tuple at a time (5x slower on a 23k-vertex mesh)."""
    vertices, weights, counts = array("q"), array("d"), []
    for c in clusters:
        v = array("q", _keep(c.vertices))
        w = memoryview(_keep(c.weights))
        if w.format == "d":
            weights.frombytes(w.cast("B"))
        else:
            weights.extend(float(x) for x in w.tolist())
        vertices.extend(v)
        counts.append(len(v))
    if len(vertices) != len(weights):
        raise ValueError("skin cluster vertex and weight counts differ")
    return ((vertices.tobytes(), "q", (len(vertices),)), (weights.tobytes(), "d", (len(weights),)), counts)


def _load(ufbx, path: str, geometry: bool, animation: bool):
    axes = ufbx.CoordinateAxes(right=ufbx.CoordinateAxis.POSITIVE_X, up=ufbx.CoordinateAxis.POSITIVE_Y,
                               front=ufbx.CoordinateAxis.POSITIVE_Z)
    return _keep(ufbx.load_file(
        path, target_axes=axes, target_unit_meters=1.0, space_conversion=ufbx.SpaceConversion.MODIFY_GEOMETRY,
        inherit_mode_handling=ufbx.InheritModeHandling.COMPENSATE,
        geometry_transform_handling=ufbx.GeometryTransformHandling.PRESERVE, file_format=ufbx.FileFormat.FBX,
        ignore_geometry=not geometry, ignore_animation=not animation, load_external_files=False))


def digest(path: str, mode: str, clip=None, fps: float | None = None, max_frames: int = 200_000) -> dict:
    """What :mod:`moma_rt.io.fbx` needs of the file, as plain data (see the keys below)."""
    import ufbx

    geometry = mode == "character"
    scene = _load(ufbx, path, geometry=geometry, animation=mode != "character")
    stacks = _items(scene.anim_stacks)
    out: dict = {"clips": [s.name or f"clip{i}" for i, s in enumerate(stacks)]}
    if mode == "clips":
        return out
    fps_file = float(scene.settings.frames_per_second)
    out["fps"] = fps_file
    nodes = _items(scene.nodes)
    out["names"] = [n.name for n in nodes]
    out["parents"] = [-1 if (p := _keep(n.parent)) is None else int(p.typed_id) for n in nodes]
    out["is_bone"] = [_keep(n.bone) is not None for n in nodes]
    out["static_world"] = [_matrix(n.node_to_world) for n in nodes]
    is_lod_group = [geometry and n.attrib_type == ufbx.ElementType.LOD_GROUP for n in nodes]
    hidden = _hidden(out["parents"], is_lod_group)
    deformers = _items(scene.skin_deformers)
    deformer_index = {int(d.typed_id): k for k, d in enumerate(deformers)}
    meshes: dict = {}
    mesh_of = [-1] * len(nodes)
    if geometry:  # meshes first: skin weights are read only for the meshes kept (LOD0 of an LOD group)
        for i, n in enumerate(nodes):
            m = _keep(n.mesh) if i not in hidden else None
            if m is None:
                continue
            key = int(m.typed_id)
            if key not in meshes:
                ds = _items(m.skin_deformers)
                meshes[key] = {
                    "vertices": _buffer(m.vertices),
                    "vertex_indices": _buffer(m.vertex_indices),
                    "faces": _buffer(m.faces),
                    "skin": deformer_index.get(int(ds[0].typed_id), -1) if ds else -1,
                }
            mesh_of[i] = key
    used = {m["skin"] for m in meshes.values()}
    # Skin clusters: the bones they bind (with bind matrices), per deformer.
    skins = []
    for k, d in enumerate(deformers):
        clusters = _items(d.clusters)
        bones = [_keep(c.bone_node) for c in clusters]
        skins.append({
            "name": d.name,
            "bone": [-1 if b is None else int(b.typed_id) for b in bones],
            "bind_to_world": [_matrix(c.bind_to_world) for c in clusters],
            "geometry_to_bone": [_matrix(c.geometry_to_bone) for c in clusters],
            "weights": _cluster_weights(clusters) if k in used else None,
        })
    out["skins"] = skins
    if geometry:
        out["is_lod_group"] = is_lod_group
        out["geometry_to_world"] = [_matrix(n.geometry_to_world) for n in nodes]
        out["meshes"] = meshes
        out["mesh_of"] = mesh_of
        return out
    # A clip: every node's local transform, evaluated by ufbx, at the frame times of the chosen take.
    names = out["clips"]
    if not names:
        out["clip_error"] = "none"
        return out
    if clip is None:
        a = 0
    elif isinstance(clip, str) and clip in names:
        a = names.index(clip)
    elif isinstance(clip, int) and not isinstance(clip, bool) and 0 <= clip < len(names):
        a = clip
    else:
        out["clip_error"] = "missing"
        return out
    rate = float(fps) if fps else (fps_file if math.isfinite(fps_file) and 0 < fps_file <= 1000 else 30.0)
    t0, t1 = float(stacks[a].time_begin), float(stacks[a].time_end)
    out.update(clip=a, rate=rate, t0=t0, t1=t1)
    if not (math.isfinite(t0) and math.isfinite(t1)) or max(t1 - t0, 0.0) * rate > max_frames:
        out["clip_error"] = "span"
        return out
    count = int(math.floor(max(t1 - t0, 0.0) * rate + 1e-6)) + 1
    times = [t0 + f / rate for f in range(count)]
    anim = _keep(stacks[a].anim)
    wanted = _wanted(out["parents"], out["is_bone"], skins)
    trs = array("d")  # (wanted, frames, 10): translation, rotation xyzw, scale
    for i in wanted:
        evaluate = nodes[i].evaluate_transform
        for t in times:
            tr = evaluate(anim, t)
            trs.extend(tr.translation)
            trs.extend(tr.rotation)
            trs.extend(tr.scale)
    out.update(frames=count, wanted=wanted, trs=(trs.tobytes(), "d", (len(wanted), count, 10)))
    return out


def _hidden(parents: list[int], is_lod_group: list[bool]) -> set[int]:
    """Nodes below the second and later levels (children) of every LOD group node."""
    roots: set[int] = set()
    for g, lod in enumerate(is_lod_group):
        if lod:
            roots.update([i for i, p in enumerate(parents) if p == g][1:])
    hidden = set()
    for i in range(len(parents)):
        a = i
        while a >= 0:
            if a in roots:
                hidden.add(i)
                break
            a = parents[a]
    return hidden


def _wanted(parents: list[int], is_bone: list[bool], skins: list) -> list[int]:
    """Bones, cluster bones and all their ancestors: the nodes whose transforms a clip needs."""
    seeds = {i for i, b in enumerate(is_bone) if b}
    for s in skins:
        seeds.update(int(b) for b in s["bone"] if b >= 0)
    wanted: set[int] = set()
    for i in seeds:
        while i >= 0 and i not in wanted:
            wanted.add(i)
            i = parents[i]
    return sorted(wanted)


def main() -> None:
    path, mode = sys.argv[1], sys.argv[2]
    clip = json.loads(sys.argv[3]) if len(sys.argv) > 3 else None
    fps = float(sys.argv[4]) if len(sys.argv) > 4 and sys.argv[4] else None
    max_frames = int(float(sys.argv[5])) if len(sys.argv) > 5 else 200_000
    if len(sys.argv) > 6 and sys.argv[6]:  # started with -I -S: ufbx's folder, after the standard library
        sys.path.append(sys.argv[6])
    try:
        import ufbx  # noqa: F401
    except ImportError:
        result = {"error": ("missing", "ufbx is not installed")}
    else:
        try:
            result = digest(path, mode, clip, fps, max_frames)
        except Exception as e:  # noqa: BLE001 - reported to the parent, which names the file
            result = {"error": (type(e).__name__, str(e))}
    data = pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL)
    sys.stdout.buffer.write(data)
    sys.stdout.buffer.flush()
    os._exit(0)  # no teardown: the scene and its wrappers are never freed


if __name__ == "__main__":
    main()
