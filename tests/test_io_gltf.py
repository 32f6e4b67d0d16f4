"""glTF/GLB reading and GLB writing, on the real characters and on small synthetic files."""

from __future__ import annotations

import base64
import dataclasses
import json
import struct
import time
import warnings
from pathlib import Path

import numpy as np
import pygltflib
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from moma_rt import quat
from moma_rt.character import Character
from moma_rt.errors import ClipNotFoundError, InvalidDataError, MissingSkinError, MomaError, ParseError
from moma_rt.io import list_clips, load_character, load_motion, save_motion
from moma_rt.io.gltf import list_gltf_clips, read_gltf_character, read_gltf_motion
from moma_rt.io.gltf_write import write_glb
from moma_rt.motion import Motion

from conftest import real_path

# file, skin joints, vertices, triangles (the data README's table)
CHARACTERS = [
    ("mixamo/Xbot.glb", 67, 28_000, 49_000),
    ("mixamo/Soldier.glb", 49, 7_400, 11_000),
    ("mixamo/Ybot.glb", 65, 35_000, 55_000),
    ("mixamo/Mannequin.glb", 65, 16_000, 29_000),
    ("quaternius/robot.glb", 43, 7_200, 3_200),
    ("quaternius/RobotExpressive.glb", 43, 7_200, 3_200),
    ("quaternius/Wizard.glb", 32, 5_400, 5_400),
    ("khronos/CesiumMan.gltf", 19, 3_300, 4_700),
    ("khronos/RiggedFigure.glb", 19, 370, 256),
    ("khronos/Fox.glb", 24, 1_700, 576),
    ("khronos/SimpleSkin.gltf", 2, 10, 8),
    ("misc/girl.glb", 23, 496, 561),
    ("misc/greenman.glb", 12, 196, 356),
]
IDS = [c[0].split("/")[1] for c in CHARACTERS]


def character_path(rel: str) -> Path:
    return real_path("characters", *rel.split("/"))


def read_quietly(path, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return read_gltf_character(path, **kw)


# -- every real character and clip ---------------------------------------------------------------------

@pytest.mark.parametrize("rel,skin_joints,verts,tris", CHARACTERS, ids=IDS)
def test_real_character_loads(data, rel, skin_joints, verts, tris):
    path = character_path(rel)
    c = read_quietly(path)
    j = c.skeleton.num_joints
    print(f"{rel}: {j} joints ({skin_joints} skin joints), {c.num_vertices} vertices, {c.num_faces} triangles, "
          f"K={c.skin_joints.shape[1]}, height {c.height():.3f}")
    assert skin_joints <= j <= skin_joints + 2  # plus at most the connector nodes
    assert 0.85 * verts <= c.num_vertices <= 1.15 * verts
    assert 0.85 * tris <= c.num_faces <= 1.15 * tris
    assert c.name == path.stem and c.source_path == str(path)
    assert len(c.source_nodes) == j and len(set(c.source_nodes)) == j
    assert len(set(c.skeleton.names)) == j
    assert np.all(c.skeleton.parents[1:] < np.arange(1, j))
    np.testing.assert_allclose(c.skin_weights.sum(axis=1), 1.0, atol=1e-9)
    assert np.all(np.diff(c.skin_weights, axis=1) <= 1e-12)  # strongest influence first, zeros last
    # Skeleton and mesh share one frame and unit: every rest joint lies in the mesh's (grown) bounds.
    _, rest_positions = c.skeleton.rest_pose
    margin = 0.1 * c.height()
    assert np.all(rest_positions >= c.vertices.min(axis=0) - margin)
    assert np.all(rest_positions <= c.vertices.max(axis=0) + margin)


@pytest.mark.parametrize("rel", [c[0] for c in CHARACTERS], ids=IDS)
def test_every_real_clip_reads(data, rel):
    path = character_path(rel)
    clips = list_gltf_clips(path)
    assert clips and list_clips(path) == clips
    c = read_quietly(path)
    for name in clips:
        m = read_gltf_motion(path, name)
        assert m.name == name and m.skeleton.names == c.skeleton.names
        assert m.num_frames >= 1 and m.fps > 0
        wr, wp = m.fk()
        assert np.all(np.isfinite(wp)) and np.all(np.isfinite(wr))
    by_index = read_gltf_motion(path, len(clips) - 1)
    assert by_index.name == clips[-1]


def test_clip_rates_and_translations(data):
    xbot = read_gltf_motion(character_path("mixamo/Xbot.glb"), "walk")
    assert xbot.fps == 30 and xbot.num_frames == 30 and xbot.translations is None
    robot = read_gltf_motion(character_path("quaternius/robot.glb"), "Robot_Walking")
    assert robot.fps == 24 and robot.translations is not None  # IK feet move their own translation
    fox_run = read_gltf_motion(character_path("khronos/Fox.glb"), "Run")  # one irregular last gap
    assert fox_run.fps == 24
    assert read_gltf_motion(character_path("khronos/Fox.glb"), "Run", fps=60).fps == 60


def test_rigid_parts_of_robot_expressive(data):
    c = read_quietly(character_path("quaternius/RobotExpressive.glb"))
    # Most of this robot is rigid meshes under bones; only the hands are skinned.
    head = c.skeleton.index("Head")
    assert np.sum(c.dominant_joints() == head) > 100
    assert c.height() > 1.0


def test_load_times(data):
    """Prints load times for the largest GLB (by vertices) and for CesiumMan.gltf (no assertion on time)."""
    for rel in ("mixamo/Ybot.glb", "khronos/CesiumMan.gltf"):
        path = character_path(rel)
        t = time.perf_counter()
        c = read_quietly(path)
        dt = time.perf_counter() - t
        t = time.perf_counter()
        m = read_gltf_motion(path)
        dm = time.perf_counter() - t
        print(f"{rel}: character {dt * 1000:.0f} ms ({c.num_vertices} vertices), first clip {dm * 1000:.0f} ms "
              f"({m.num_frames} frames)")
        assert c.num_vertices > 0


# -- the key test: our skinning against an independent evaluation of the raw file ---------------------

def _raw_buffers(g: pygltflib.GLTF2, path: Path) -> list[bytes]:
    out = []
    for b in g.buffers:
        if b.uri is None:
            out.append(g.binary_blob())
        elif b.uri.startswith("data:"):
            out.append(base64.b64decode(b.uri.split(",", 1)[1]))
        else:
            out.append((path.parent / b.uri).read_bytes())
    return out


def _raw_accessor(g, buffers, i) -> np.ndarray:
    a = g.accessors[i]
    bv = g.bufferViews[a.bufferView]
    dt = np.dtype({5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}[a.componentType])
    n = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}[a.type]
    stride = bv.byteStride or n * dt.itemsize
    arr = np.ndarray((a.count, n), dtype=dt, buffer=buffers[bv.buffer],
                     offset=(bv.byteOffset or 0) + (a.byteOffset or 0), strides=(stride, dt.itemsize))
    arr = arr.astype(np.float64)
    if a.normalized:
        arr = arr / np.iinfo(dt).max
    return arr


def independent_skinning(path: Path, clip: str, key_indices) -> tuple[list[float], list[np.ndarray]]:
    """Skin the raw file at exact key times: raw channels -> local TRS -> raw hierarchy -> world @ IBM."""
    g = pygltflib.GLTF2().load(str(path))
    buffers = _raw_buffers(g, path)
    anim = next(a for a in g.animations if a.name == clip)
    longest = max(anim.samplers, key=lambda s: g.accessors[s.input].count)
    key_times = _raw_accessor(g, buffers, longest.input)[:, 0]
    parent = {c: i for i, n in enumerate(g.nodes) for c in (n.children or [])}
    results = []
    for k in key_indices:
        t = key_times[k]
        trs = {i: [np.array(n.translation or [0, 0, 0], float), np.array(n.rotation or [0, 0, 0, 1], float),
                   np.array(n.scale or [1, 1, 1], float)] for i, n in enumerate(g.nodes)}
        for ch in anim.channels:
            if ch.target.path not in ("translation", "rotation", "scale"):
                continue
            s = anim.samplers[ch.sampler]
            times = _raw_accessor(g, buffers, s.input)[:, 0]
            key = int(np.argmin(np.abs(times - t)))
            assert abs(times[key] - t) < 1e-6, "the test samples only exact key times"
            value = _raw_accessor(g, buffers, s.output)[key]
            trs[ch.target.node][("translation", "rotation", "scale").index(ch.target.path)] = value
        local = {}
        for i, n in enumerate(g.nodes):
            if n.matrix:
                local[i] = np.array(n.matrix, float).reshape(4, 4).T
            else:
                m = np.eye(4)
                m[:3, :3] = Rotation.from_quat(trs[i][1]).as_matrix() @ np.diag(trs[i][2])
                m[:3, 3] = trs[i][0]
                local[i] = m
        world = {}

        def world_of(i):
            if i not in world:
                world[i] = local[i] if i not in parent else world_of(parent[i]) @ local[i]
            return world[i]

        verts = []
        for i, n in enumerate(g.nodes):
            if n.mesh is None or n.skin is None:
                continue
            skin = g.skins[n.skin]
            ibm = _raw_accessor(g, buffers, skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
            joint_mats = np.stack([world_of(j) for j in skin.joints]) @ ibm
            for prim in g.meshes[n.mesh].primitives:
                pos = _raw_accessor(g, buffers, prim.attributes.POSITION)
                js = _raw_accessor(g, buffers, prim.attributes.JOINTS_0).astype(int)
                ws = _raw_accessor(g, buffers, prim.attributes.WEIGHTS_0)
                hom = np.concatenate([pos, np.ones((len(pos), 1))], axis=1)
                v = np.zeros((len(pos), 4))
                for c in range(4):
                    v += ws[:, c:c + 1] * np.einsum("vij,vj->vi", joint_mats[js[:, c]], hom)
                verts.append(v[:, :3])
        results.append(np.concatenate(verts))
    return [float(key_times[k]) for k in key_indices], results


@pytest.mark.parametrize("rel,clip", [("mixamo/Xbot.glb", "walk"), ("quaternius/robot.glb", "Robot_Walking"),
                                      ("khronos/Fox.glb", "Walk")], ids=["Xbot-walk", "robot-Walking", "Fox-Walk"])
def test_skinning_matches_independent_evaluation(data, rel, clip):
    path = character_path(rel)
    c = read_quietly(path)
    m = read_gltf_motion(path, clip)
    keys = [0, 5, 11, -1]
    times, expected = independent_skinning(path, clip, keys)
    t0 = min(times)
    wr, wp = m.fk()
    h = c.height()
    worst = 0.0
    for t, ref in zip(times, expected):
        f = int(round((t - t0) * m.fps))
        assert abs(t0 + f / m.fps - t) < 1e-5
        ours = c.skin(wr[f], wp[f])
        assert ours.shape == ref.shape
        worst = max(worst, float(np.abs(ours - ref).max() / h))
    print(f"{rel} {clip}: worst vertex error {worst:.2e} of height over key frames {keys}")
    assert worst < 1e-5
    # The pose really moves, so the comparison is not a rest-pose tautology.
    assert np.abs(expected[1] - expected[2]).max() > 1e-2 * h
    # Batched skinning, and the heights-only variant the floor planting uses, give the same vertices.
    frames = [int(round((t - t0) * m.fps)) for t in times]
    batch = c.skin(wr[frames], wp[frames])
    for f, ref in zip(range(len(frames)), expected):
        assert np.abs(batch[f] - ref).max() < 1e-5 * h
    np.testing.assert_allclose(c.skin_heights(wr[frames], wp[frames]), batch[..., 1], rtol=0, atol=1e-12 * h)


# -- malformed inputs ----------------------------------------------------------------------------------

def _simple_skin(data) -> dict:
    return json.loads(character_path("khronos/SimpleSkin.gltf").read_text())


def _write_json(tmp_path: Path, doc: dict, name: str = "broken.gltf") -> Path:
    p = tmp_path / name
    p.write_text(json.dumps(doc))
    return p


def test_no_skin_is_missing_skin_error(data, tmp_path):
    doc = _simple_skin(data)
    del doc["skins"]
    del doc["nodes"][0]["skin"]
    p = _write_json(tmp_path, doc, "noskin.gltf")
    with pytest.raises(MissingSkinError, match="noskin.gltf"):
        read_gltf_character(p)
    with pytest.raises(MissingSkinError):
        read_gltf_motion(p)


def test_unknown_clip_lists_names(data):
    path = character_path("mixamo/Xbot.glb")
    with pytest.raises(ClipNotFoundError, match="walk") as err:
        read_gltf_motion(path, "moonwalk")
    assert "Xbot.glb" in str(err.value) and "sneak_pose" in str(err.value)
    with pytest.raises(ClipNotFoundError):
        read_gltf_motion(path, 99)


def test_no_animations_is_clip_not_found(data, tmp_path):
    doc = _simple_skin(data)
    del doc["animations"]
    p = _write_json(tmp_path, doc)
    assert read_gltf_character(p).num_vertices == 10
    with pytest.raises(ClipNotFoundError, match="no animations"):
        read_gltf_motion(p)


@pytest.mark.parametrize("cut", [5, 16, 30, 400, 0.5, 0.9, -1])
def test_truncated_glb(data, tmp_path, cut):
    raw = character_path("khronos/RiggedFigure.glb").read_bytes()
    n = int(len(raw) * cut) if isinstance(cut, float) else (len(raw) + cut if cut < 0 else cut)
    p = tmp_path / "cut.glb"
    p.write_bytes(raw[:n])
    with pytest.raises(ParseError, match="cut.glb"):
        read_gltf_character(p)


def test_bad_accessor_index(data, tmp_path):
    doc = _simple_skin(data)
    doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"] = 99
    with pytest.raises(ParseError, match=r"POSITION.*99"):
        read_gltf_character(_write_json(tmp_path, doc))
    doc = _simple_skin(data)
    doc["accessors"][1]["count"] = 1000  # reads past its bufferView
    with pytest.raises(ParseError, match=r"accessors\[1\]"):
        read_gltf_character(_write_json(tmp_path, doc))
    doc = _simple_skin(data)
    doc["nodes"][1]["children"] = [7]
    with pytest.raises(ParseError, match=r"nodes\[1\]\.children"):
        read_gltf_character(_write_json(tmp_path, doc))


def test_out_of_range_vertex_index(data, tmp_path):
    doc = _simple_skin(data)
    doc["accessors"][1]["count"] = 5  # the indices now point past the 5 remaining vertices
    with pytest.raises(ParseError, match=r"indices.*accessors\[0\]"):
        read_gltf_character(_write_json(tmp_path, doc))


def test_nan_position(data, tmp_path):
    doc = _simple_skin(data)
    uri = doc["buffers"][0]["uri"]
    raw = bytearray(base64.b64decode(uri.split(",", 1)[1]))
    struct.pack_into("<f", raw, 48 + 4, float("nan"))  # vertex 0, y
    doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(bytes(raw)).decode()
    with pytest.raises(InvalidDataError, match=r"accessors\[1\].*POSITION.*NaN"):
        read_gltf_character(_write_json(tmp_path, doc))


def test_not_gltf_at_all(tmp_path):
    p = tmp_path / "x.glb"
    p.write_bytes(b"hello, this is not a GLB")
    with pytest.raises(ParseError, match="x.glb"):
        read_gltf_character(p)
    q = tmp_path / "x.gltf"
    q.write_text('{"nodes": [1, 2')
    with pytest.raises(ParseError, match="x.gltf:1"):
        read_gltf_motion(q)
    with pytest.raises(MomaError):
        read_gltf_character(tmp_path / "missing.glb")


# -- synthetic files: samplers, hierarchy rules, primitives ---------------------------------------------

class TinyGltf:
    """Builds small glTF files with one data-URI buffer, for unit tests."""

    def __init__(self):
        self.doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": []}], "nodes": [],
                    "meshes": [], "skins": [], "accessors": [], "bufferViews": [], "animations": []}
        self.data = bytearray()

    def accessor(self, values, ctype=5126, atype=None, normalized=False) -> int:
        arr = np.asarray(values)
        dt = {5126: "<f4", 5121: "<u1", 5123: "<u2", 5125: "<u4"}[ctype]
        arr = arr.astype(dt)
        width = 1 if arr.ndim == 1 else arr.shape[1]
        atype = atype or {1: "SCALAR", 3: "VEC3", 4: "VEC4", 16: "MAT4"}[width]
        while len(self.data) % 4:
            self.data.append(0)
        self.doc["bufferViews"].append({"buffer": 0, "byteOffset": len(self.data), "byteLength": arr.nbytes})
        self.data += arr.tobytes()
        acc = {"bufferView": len(self.doc["bufferViews"]) - 1, "componentType": ctype, "count": len(arr),
               "type": atype}
        if normalized:
            acc["normalized"] = True
        self.doc["accessors"].append(acc)
        return len(self.doc["accessors"]) - 1

    def node(self, parent=None, **props) -> int:
        self.doc["nodes"].append(props)
        i = len(self.doc["nodes"]) - 1
        if parent is None:
            self.doc["scenes"][0]["nodes"].append(i)
        else:
            self.doc["nodes"][parent].setdefault("children", []).append(i)
        return i

    def save(self, path: Path) -> Path:
        doc = dict(self.doc)
        doc["buffers"] = [{"byteLength": len(self.data),
                           "uri": "data:application/octet-stream;base64," + base64.b64encode(self.data).decode()}]
        doc = {k: v for k, v in doc.items() if v != []}
        path.write_text(json.dumps(doc))
        return path


def _box(tiny: TinyGltf, joints: list[int], skin_joint_nodes: list[int], center=(0, 0, 0)):
    """A skinned quad (two triangles) weighted to ``joints`` (indices into the skin)."""
    pos = np.array([[-0.1, 0, 0], [0.1, 0, 0], [0.1, 1, 0], [-0.1, 1, 0]]) + np.asarray(center)
    js = np.zeros((4, 4), int)
    js[:, 0] = joints
    ws = np.zeros((4, 4))
    ws[:, 0] = 1
    tiny.doc["skins"].append({"joints": skin_joint_nodes})
    prim = {"attributes": {"POSITION": tiny.accessor(pos), "JOINTS_0": tiny.accessor(js, 5123),
                           "WEIGHTS_0": tiny.accessor(ws)},
            "indices": tiny.accessor(np.array([0, 1, 2, 0, 2, 3]), 5123)}
    tiny.doc["meshes"].append({"primitives": [prim]})
    return len(tiny.doc["meshes"]) - 1, len(tiny.doc["skins"]) - 1


def test_armature_is_baked_into_root(tmp_path):
    tiny = TinyGltf()
    arm = tiny.node(name="Armature", rotation=[0.7071068, 0, 0, 0.7071068], scale=[0.01, 0.01, 0.01],
                    translation=[1, 0, 0])
    hips = tiny.node(arm, name="Hips", translation=[0, 0, 100])
    spine = tiny.node(hips, name="Spine", translation=[0, 0, 50])
    mesh, skin = _box(tiny, [0, 1, 1, 0], [hips, spine])
    tiny.node(name="body", mesh=mesh, skin=skin)
    tiny.node(name="prop", mesh=mesh)  # no skin, no joint ancestor: skipped with a warning
    p = tiny.save(tmp_path / "arm.gltf")
    with pytest.warns(UserWarning, match="skipped 1 mesh"):
        c = read_gltf_character(p)
    assert c.skeleton.names == ("Hips", "Spine")
    rr, rp = c.skeleton.rest_pose
    # The Armature's +90 deg about X takes local +Z to world -Y, and its 0.01 scale turns cm into m.
    np.testing.assert_allclose(rp, [[1, -1.0, 0], [1, -1.5, 0]], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(c.skeleton.rest_offsets[1]), 0.5, atol=1e-6)
    assert quat.angle(rr[0]) == pytest.approx(np.pi / 2, abs=1e-6)


def test_connector_root_names_and_rigid_parts(tmp_path):
    tiny = TinyGltf()
    top = tiny.node(name="Rig", translation=[0, 1, 0])
    left = tiny.node(top, translation=[0.2, 0, 0])  # no name
    right = tiny.node(top, name="Leg", translation=[-0.2, 0, 0])
    dup = tiny.node(right, name="Leg", translation=[0, -0.5, 0])  # a repeated name
    rigid = tiny.node(dup, name="boot", translation=[0, -0.1, 0], scale=[2, 2, 2])
    mesh, skin = _box(tiny, [0, 1, 2, 0], [left, right, dup])
    tiny.doc["meshes"][0]["primitives"][0]["targets"] = [{"POSITION": 0}]
    tiny.node(name="skinned", mesh=mesh, skin=skin)
    tiny.doc["nodes"][rigid]["mesh"] = mesh  # the same quad, rigidly under the second "Leg"
    p = tiny.save(tmp_path / "conn.gltf")
    with pytest.warns(UserWarning, match="morph targets"):
        c = read_gltf_character(p)
    # The two legs hang from the non-joint "Rig": it becomes the root.
    assert c.skeleton.names == ("Rig", f"node{left}", "Leg", f"node{dup}")
    assert c.source_nodes == (top, left, right, dup)
    assert c.num_vertices == 8 and c.num_faces == 4
    rigid_verts = c.vertices[:4]  # meshes come in node order: "boot" before "skinned"
    np.testing.assert_array_equal(c.skin_joints[:4, 0], 3)
    np.testing.assert_array_equal(c.skin_joints[4:, 0], [1, 2, 3, 1])
    # boot's world = Rig + Leg + Leg + boot offsets, scaled by 2.
    np.testing.assert_allclose(rigid_verts[0], [-0.2 - 0.2, 1 - 0.5 - 0.1, 0], atol=1e-6)
    np.testing.assert_allclose(rigid_verts[2], [-0.2 + 0.2, 1 - 0.5 - 0.1 + 2, 0], atol=1e-6)


def _two_joint_file(tmp_path, interpolation, times, values, path="rotation") -> Path:
    tiny = TinyGltf()
    root = tiny.node(name="Root")
    tip = tiny.node(root, name="Tip", translation=[0, 1, 0])
    mesh, skin = _box(tiny, [0, 1, 1, 0], [root, tip])
    tiny.node(name="m", mesh=mesh, skin=skin)
    s = {"input": tiny.accessor(np.asarray(times)), "output": tiny.accessor(np.asarray(values)),
         "interpolation": interpolation}
    tiny.doc["animations"].append({"name": "a", "samplers": [s],
                                   "channels": [{"sampler": 0, "target": {"node": tip, "path": path}}]})
    return tiny.save(tmp_path / f"{interpolation}.gltf")


def test_linear_step_and_cubic_samplers(tmp_path):
    q0 = [0, 0, 0, 1]
    q1 = [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)]  # 90 deg about Z
    lin = read_gltf_motion(_two_joint_file(tmp_path, "LINEAR", [0, 1], [q0, q1]), fps=4)
    assert lin.num_frames == 5
    np.testing.assert_allclose(quat.angle(lin.rotations[:, 1]), np.linspace(0, np.pi / 2, 5), atol=1e-6)
    step = read_gltf_motion(_two_joint_file(tmp_path, "STEP", [0, 1], [q0, q1]), fps=4)
    np.testing.assert_allclose(quat.angle(step.rotations[:, 1]), [0, 0, 0, 0, np.pi / 2], atol=1e-6)
    # Cubic translation: values 0 -> 1 with tangents 0 (smoothstep), then with tangent 3 at the start.
    keys = [[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [1, 0, 0], [0, 0, 0]]
    cub = read_gltf_motion(_two_joint_file(tmp_path, "CUBICSPLINE", [0, 2], keys, "translation"), fps=2)
    assert cub.translations is not None
    u = np.array([0, 0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(cub.translations[:, 1, 0], 3 * u**2 - 2 * u**3, atol=1e-6)
    keys[2] = [1.5, 0, 0]  # out-tangent of key 0, per second: scaled by the 2 s interval
    cub = read_gltf_motion(_two_joint_file(tmp_path, "CUBICSPLINE", [0, 2], keys, "translation"), fps=2)
    expected = 3 * u**2 - 2 * u**3 + (u**3 - 2 * u**2 + u) * 2 * 1.5
    np.testing.assert_allclose(cub.translations[:, 1, 0], expected, atol=1e-6)


def test_clip_holding_default_trs_is_rest(tmp_path):
    rest = [0, 0, np.sin(0.3), np.cos(0.3)]
    tiny_path = _two_joint_file(tmp_path, "LINEAR", [0, 0.5, 1], [rest, rest, rest])
    doc = json.loads(tiny_path.read_text())
    doc["nodes"][1]["rotation"] = rest
    tiny_path.write_text(json.dumps(doc))
    c = read_gltf_character(tiny_path)
    m = read_gltf_motion(tiny_path)
    assert m.fps == 2 and m.translations is None
    np.testing.assert_allclose(m.rotations, np.broadcast_to(c.skeleton.rest_rotations, m.rotations.shape),
                               atol=1e-12)
    np.testing.assert_allclose(m.root_positions, np.broadcast_to(c.skeleton.rest_offsets[0], (3, 3)), atol=1e-12)


def test_strips_fans_points_sparse_normalized_and_strides(tmp_path):
    tiny = TinyGltf()
    root = tiny.node(name="Root")
    tip = tiny.node(root, name="Tip", translation=[0, 1, 0])
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0, 2, 0]], float)
    # Interleave POSITION with a dummy float so the view has a byteStride of 16.
    inter = np.concatenate([pos, np.zeros((5, 1))], axis=1).astype("<f4")
    tiny.data += inter.tobytes()
    tiny.doc["bufferViews"].append({"buffer": 0, "byteOffset": 0, "byteLength": inter.nbytes, "byteStride": 16})
    tiny.doc["accessors"].append({"bufferView": 0, "componentType": 5126, "count": 5, "type": "VEC3"})
    js = tiny.accessor(np.tile([0, 1, 0, 0], (5, 1)), 5121)
    ws = tiny.accessor(np.tile([255, 0, 0, 0], (5, 1)), 5121, normalized=True)
    # Sparse: vertices 3 and 4 move to joint Tip's weight through a sparse override of WEIGHTS_0.
    sp_idx = tiny.accessor(np.array([3, 4]), 5123)
    sp_val = tiny.accessor(np.array([[0, 255, 0, 0], [128, 127, 0, 0]]), 5121)
    tiny.doc["accessors"][ws]["sparse"] = {
        "count": 2, "indices": {"bufferView": tiny.doc["accessors"][sp_idx]["bufferView"], "componentType": 5123},
        "values": {"bufferView": tiny.doc["accessors"][sp_val]["bufferView"]}}
    attrs = {"POSITION": 0, "JOINTS_0": js, "WEIGHTS_0": ws}
    prims = [{"attributes": attrs, "mode": 5}, {"attributes": attrs, "mode": 6},
             {"attributes": attrs, "mode": 0}, {"attributes": attrs, "mode": 1}]
    tiny.doc["meshes"].append({"primitives": prims})
    ibm = np.stack([np.eye(4), np.eye(4)])
    ibm[1, 1, 3] = -1.0  # the inverse of Tip's rest world matrix
    tiny.doc["skins"].append({"joints": [root, tip],
                              "inverseBindMatrices": tiny.accessor(ibm.transpose(0, 2, 1).reshape(2, 16))})
    tiny.node(name="m", mesh=0, skin=0)
    c = read_gltf_character(tiny.save(tmp_path / "prims.gltf"))
    assert c.num_vertices == 10  # two triangle primitives; points and lines skipped
    np.testing.assert_array_equal(c.faces[:3], [[0, 1, 2], [1, 3, 2], [2, 3, 4]])  # strip, winding kept
    np.testing.assert_array_equal(c.faces[3:], [[6, 7, 5], [7, 8, 5], [8, 9, 5]])  # fan around vertex 0
    np.testing.assert_allclose(c.vertices[:5], pos, atol=1e-6)
    wm = c.weight_matrix.toarray()
    np.testing.assert_allclose(wm[:5], [[1, 0], [1, 0], [1, 0], [0, 1], [128 / 255, 127 / 255]], atol=1e-9)


# -- writing -------------------------------------------------------------------------------------------

def _assert_loads_elsewhere(path: Path):
    g = pygltflib.GLTF2().load(str(path))
    assert g.animations and len(g.buffers) == 1 and g.buffers[0].uri is None
    scene = trimesh.load(str(path), force="scene")
    assert len(scene.geometry) > 0


def _assert_same_motion(c, m, c2, m2, tol=1e-5):
    h = c.height()
    assert c2.skeleton.names == c.skeleton.names
    assert m2.num_frames == m.num_frames
    wr, wp = m.fk()
    wr2, wp2 = m2.fk()
    fk_err = np.abs(wp - wp2).max() / h
    vert_err = np.abs(c.skin(wr, wp) - c2.skin(wr2, wp2)).max() / h
    assert fk_err < tol and vert_err < tol, (fk_err, vert_err)
    return fk_err, vert_err


@pytest.mark.parametrize("rel,clip", [("mixamo/Xbot.glb", "walk"), ("quaternius/robot.glb", "Robot_Walking"),
                                      ("quaternius/RobotExpressive.glb", "Dance"),
                                      ("khronos/CesiumMan.gltf", None), ("misc/girl.glb", "RunTrack")],
                         ids=["Xbot", "robot", "RobotExpressive", "CesiumMan", "girl"])
def test_write_onto_source_file(data, tmp_path, rel, clip):
    path = character_path(rel)
    c = read_quietly(path)
    m = read_gltf_motion(path, clip)
    # A different pose so the written clip is not the file's own: bend every joint a little.
    bend = quat.from_rotvec(np.full((m.num_frames, c.skeleton.num_joints, 3), 0.05))
    m = dataclasses.replace(m, rotations=quat.mul(m.rotations, bend), name="")
    out = tmp_path / "out.glb"
    write_glb(c, m, out)
    _assert_loads_elsewhere(out)
    clips = list_gltf_clips(out)
    # The new clip comes first (viewers play it); unnamed clips are named by their index, so they shift.
    assert clips[0] == "retargeted" and len(clips) == len(list_gltf_clips(path)) + 1
    c2 = read_quietly(out)
    np.testing.assert_allclose(c2.vertices, c.vertices, atol=1e-9)
    m2 = read_gltf_motion(out, "retargeted", fps=m.fps)
    fk_err, vert_err = _assert_same_motion(c, m, c2, m2)
    print(f"{rel}: round trip through GLB: FK {fk_err:.1e}, vertices {vert_err:.1e} of height")
    if rel.endswith(".gltf"):  # data URIs (buffers and the texture) are now in the BIN chunk
        g = pygltflib.GLTF2().load(str(out))
        assert all(im.uri is None and im.bufferView is not None for im in g.images)


def test_write_from_scratch_and_through_save_motion(data, tmp_path):
    path = character_path("khronos/Fox.glb")
    c = dataclasses.replace(read_quietly(path), source_path=None, source_nodes=None)
    m = read_gltf_motion(path, "Run")
    out = tmp_path / "fox.glb"
    save_motion(m, out, character=c, clip_name="fox run")
    _assert_loads_elsewhere(out)
    assert list_gltf_clips(out) == ["fox run"]
    c2 = load_character(out)
    m2 = load_motion(out, "fox run")
    assert m2.translations is not None
    np.testing.assert_allclose(c2.vertices, c.vertices, atol=1e-6 * c.height())
    _assert_same_motion(c, m, c2, m2)


def test_write_mismatched_motion_leaves_no_file(data, tmp_path):
    c = read_quietly(character_path("khronos/Fox.glb"))
    other = read_gltf_motion(character_path("khronos/CesiumMan.gltf"))
    out = tmp_path / "bad.glb"
    with pytest.raises(InvalidDataError, match="do not match"):
        write_glb(c, other, out)
    assert not out.exists() and not list(tmp_path.iterdir())


def test_write_skeleton_only_character(tmp_path):
    from moma_rt.skeleton import Skeleton
    sk = Skeleton(("a", "b"), [-1, 0], [[0, 1, 0], [0, 0.5, 0]])
    m = Motion.rest(sk, 3, fps=10, name="hold")
    out = tmp_path / "bones.glb"
    write_glb(Character(sk, name="bones"), m, out)
    c2 = read_gltf_character(out)
    assert not c2.has_mesh and c2.skeleton.names == ("a", "b")
    np.testing.assert_allclose(read_gltf_motion(out).fk()[1], m.fk()[1], atol=1e-6)
