"""Hostile and pathological inputs (issue 12): glTF URIs that leave the file's folder or name a FIFO or a
device, allocation bombs (zero-filled accessors, far-apart keys, NPZ headers and members, BVH frame
times), a 10,000-deep joint chain, JSON nested 100k deep, and models with a wrong output shape or NaN
output. Each gives a result or a MomaError naming the file, never a raw traceback or an allocation.
Synthetic files (the demo character and walk), so no data folder is needed."""

from __future__ import annotations

import json
import os
import struct
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from moma_rt import limits
from moma_rt.demo import demo_character, demo_motion
from moma_rt.errors import LimitError, ModelError, MomaError
from moma_rt.io import load_character, load_motion, save_motion
from moma_rt.io.gltf import read_gltf_character, read_gltf_motion
from moma_rt.skeleton import DEEP_LEVELS, Skeleton
from moma_rt import quat

HYP = settings(max_examples=25, deadline=None, derandomize=True, database=None)


# -- glTF helpers ----------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def glb(tmp_path_factory) -> tuple[dict, bytes]:
    """The demo character with a 10-frame walk, as (JSON document, BIN chunk)."""
    path = tmp_path_factory.mktemp("glb") / "demo.glb"
    save_motion(demo_motion().slice(0, 10), path, character=demo_character())
    data = path.read_bytes()
    n = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + n])
    m = struct.unpack_from("<I", data, 20 + n)[0]
    return doc, data[28 + n:28 + n + m]


def _pack(doc: dict, blob: bytes) -> bytes:
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    blob += b"\0" * (-len(blob) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(blob), 0x004E4942) + blob
    return b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body


def _gltf(folder: Path, doc: dict, blob: bytes, uri: str) -> Path:
    """A .gltf whose one buffer is at ``uri``; the real bytes sit in ``folder/demo.bin``."""
    (folder / "demo.bin").write_bytes(blob)
    doc = json.loads(json.dumps(doc))
    doc["buffers"] = [{"byteLength": len(blob), "uri": uri}]
    path = folder / "demo.gltf"
    path.write_text(json.dumps(doc))
    return path


def test_a_buffer_beside_the_file_and_a_data_uri_are_read(glb, tmp_path):
    doc, blob = glb
    assert read_gltf_character(_gltf(tmp_path, doc, blob, "demo.bin")).num_faces > 0
    import base64
    data = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
    assert read_gltf_character(_gltf(tmp_path, doc, blob, data)).num_faces > 0


@pytest.mark.parametrize("uri", ["/dev/zero", "../../etc/passwd", "/etc/passwd", "file:///etc/passwd",
                                 "%2e%2e/%2e%2e/etc/passwd", "http://example.com/x.bin", "fifo.bin", "sub",
                                 "link.bin"])
def test_buffer_uris_outside_the_folder_or_not_regular_files_are_refused(glb, tmp_path, uri):
    doc, blob = glb
    folder = tmp_path / "model"
    folder.mkdir()
    os.mkfifo(folder / "fifo.bin")  # reading it would block forever
    (folder / "sub").mkdir()
    outside = tmp_path / "secret.bin"
    outside.write_bytes(blob)
    (folder / "link.bin").symlink_to(outside)  # a link that leaves the folder
    path = _gltf(folder, doc, blob, uri)
    with pytest.raises(MomaError) as err:
        read_gltf_character(path)
    assert str(err.value).startswith(str(path))


def test_an_image_uri_outside_the_folder_is_not_copied_into_the_output(glb, tmp_path):
    from moma_rt.io.gltf_doc import GltfDoc
    doc, blob = glb
    path = _gltf(tmp_path, doc, blob, "demo.bin")
    with pytest.raises(MomaError):
        GltfDoc(path).read_uri("../../../../etc/passwd", "images[0].uri")


@given(count=st.integers(1 << 20, 1 << 26))
@HYP
def test_zero_filled_accessors_are_bounded_by_what_the_file_holds(glb, tmp_path_factory, count):
    doc, blob = glb
    doc = json.loads(json.dumps(doc))
    for acc in doc["accessors"]:
        acc.pop("bufferView", None)
        acc.pop("byteOffset", None)
        acc["count"] = count
    path = tmp_path_factory.mktemp("bomb") / "bomb.glb"
    path.write_bytes(_pack(doc, blob))
    for read in (read_gltf_character, read_gltf_motion):
        with pytest.raises(LimitError) as err:
            read(path)
        assert str(err.value).startswith(str(path))


def test_keys_far_apart_are_refused_before_sampling(glb, tmp_path):
    doc, blob = glb
    sampler = doc["animations"][0]["samplers"][0]
    acc = doc["accessors"][sampler["input"]]
    view = doc["bufferViews"][acc["bufferView"]]
    at = view.get("byteOffset", 0) + acc.get("byteOffset", 0) + 4 * (acc["count"] - 1)
    blob = blob[:at] + struct.pack("<f", 6000.0) + blob[at + 4:]
    path = tmp_path / "long.glb"
    path.write_bytes(_pack(doc, blob))
    with pytest.raises(LimitError, match="max_duration") as err:
        read_gltf_motion(path)
    assert str(err.value).startswith(str(path))
    limits.set_limits(max_duration=7200, max_frames=200_000, max_frame_joints=10**8)
    try:
        assert read_gltf_motion(path).num_frames == 180_001  # a user who means it
    finally:
        limits.set_limits(max_duration=None, max_frames=None, max_frame_joints=None)


# -- NPZ ---------------------------------------------------------------------------------------------------

def _npz_with(tmp_path: Path, member: str, header_shape: tuple, payload: bytes = b"", compress=False) -> Path:
    good = tmp_path / "good.npz"
    save_motion(demo_motion().slice(0, 5), good)
    path = tmp_path / "bomb.npz"
    with zipfile.ZipFile(good) as src, zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED if compress else
                                                       zipfile.ZIP_STORED) as dst:
        for info in src.infolist():
            if info.filename == member + ".npy":
                import io
                head = io.BytesIO()
                np.lib.format.write_array_header_1_0(head, {"descr": "<f8", "fortran_order": False,
                                                            "shape": header_shape})
                dst.writestr(info.filename, head.getvalue() + payload)
            else:
                dst.writestr(info.filename, src.read(info))
    return path


@given(shape=st.tuples(st.integers(10**5, 10**9), st.integers(1, 10**4), st.just(4)))
@HYP
def test_an_npz_header_that_claims_too_much_is_refused(tmp_path_factory, shape):
    path = _npz_with(tmp_path_factory.mktemp("npz"), "rotations", shape)
    over = shape[0] > limits.limits().max_frames or shape[0] * shape[1] > limits.limits().max_frame_joints
    with pytest.raises(LimitError if over else MomaError) as err:  # within the limits: truncated data
        load_motion(path)
    assert str(err.value).startswith(str(path))


def test_an_npz_that_inflates_past_max_bytes_is_refused(tmp_path):
    zeros = np.zeros(2_000_000).tobytes()  # 16 MB of zeros deflate to a few kB
    path = _npz_with(tmp_path, "rest_offsets", (len(zeros) // 24, 3), zeros, compress=True)
    assert path.stat().st_size < 200_000
    limits.set_limits(max_bytes=4 << 20)
    try:
        with pytest.raises(LimitError, match="max_bytes"):
            load_motion(path)
    finally:
        limits.set_limits(max_bytes=None)


# -- BVH ---------------------------------------------------------------------------------------------------

def _bvh(tmp_path: Path, frame_time: str, frames: int) -> Path:
    text = ("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition Zrotation "
            "Xrotation Yrotation\n JOINT Leg\n {\n  OFFSET 0 -1 0\n  CHANNELS 3 Zrotation Xrotation Yrotation\n"
            "  End Site\n  {\n   OFFSET 0 -1 0\n  }\n }\n}\nMOTION\n"
            f"Frames: {frames}\nFrame Time: {frame_time}\n" + "0 1 0 0 0 0 5 0 0\n" * frames)
    path = tmp_path / "clip.bvh"
    path.write_text(text)
    return path


@pytest.mark.parametrize("frame_time", ["10", "1000", "1e6", "1e300"])
def test_a_huge_frame_time_is_refused_or_resamples_within_the_limits(tmp_path, frame_time):
    path = _bvh(tmp_path, frame_time, 500)
    with pytest.raises(LimitError) as err:
        load_motion(path)
    assert str(err.value).startswith(str(path)) and "MOMA_MAX_DURATION" in str(err.value)


@given(frame_time=st.floats(1e-4, 1e300), frames=st.integers(1, 40))
@HYP
def test_any_frame_time_gives_a_clip_within_the_limits_or_a_limit_error(tmp_path_factory, frame_time, frames):
    path = _bvh(tmp_path_factory.mktemp("bvh"), repr(frame_time), frames)
    try:
        m = load_motion(path).resample(30.0)
    except LimitError as err:
        assert str(err).startswith(str(path)) or "limit" in str(err)
        return
    assert m.num_frames <= limits.limits().max_frames


def test_limits_come_from_the_environment(monkeypatch):
    monkeypatch.setenv("MOMA_MAX_FRAMES", "123")
    assert limits.limits().max_frames == 123
    monkeypatch.setenv("MOMA_MAX_FRAMES", "lots")
    with pytest.raises(LimitError, match="MOMA_MAX_FRAMES"):
        limits.limits()


# -- deep chains -------------------------------------------------------------------------------------------

def _chain_skeleton(n: int) -> Skeleton:
    return Skeleton(tuple(f"j{i}" for i in range(n)), [-1] + list(range(n - 1)), np.tile([0.0, 0.1, 0.0], (n, 1)))


def test_the_deep_fk_gives_the_same_numbers_as_the_general_one():
    rng = np.random.default_rng(3)
    n = 3 * DEEP_LEVELS
    parents = [-1] + [max(0, j - 1 - int(rng.integers(0, 2))) for j in range(1, n)]
    sk = Skeleton(tuple(f"j{i}" for i in range(n)), parents, rng.normal(size=(n, 3)))
    assert len(sk._levels) > DEEP_LEVELS
    rot, pos = quat.normalize(rng.normal(size=(5, n, 4))), rng.normal(size=(5, 3))
    world_r, world_p = sk.fk(rot, pos)
    ref_r, ref_p = np.empty_like(world_r), np.empty_like(world_p)  # the definition, joint by joint
    ref_r[:, 0], ref_p[:, 0] = rot[:, 0], pos
    for j in range(1, n):
        p = parents[j]
        ref_r[:, j] = quat.mul(ref_r[:, p], rot[:, j])
        ref_p[:, j] = ref_p[:, p] + quat.rotate(ref_r[:, p], sk.rest_offsets[j])
    # Pointer jumping groups the same products differently: equal to rounding, not to the bit.
    np.testing.assert_allclose(world_r, ref_r, rtol=0, atol=1e-11)
    np.testing.assert_allclose(world_p, ref_p, rtol=1e-11, atol=1e-10)
    moved = rng.normal(size=(5, n, 3))  # explicit local translations take the rest offsets' place
    ref_t = np.empty_like(world_p)
    ref_t[:, 0] = pos
    for j in range(1, n):
        ref_t[:, j] = ref_t[:, parents[j]] + quat.rotate(ref_r[:, parents[j]], moved[:, j])
    np.testing.assert_allclose(sk.fk(rot, pos, moved)[1], ref_t, rtol=1e-11, atol=1e-10)


def test_a_10000_deep_chain_reads_and_copy_retargets(tmp_path):
    from moma_rt.runtime.retargeter import Retargeter
    sk = _chain_skeleton(10_000)
    assert sk.ancestor_matrix[0].all() and sk.ancestor_matrix[:, -1].all() and sk.ancestor_matrix.sum() == 10_000 * 10_001 // 2
    m = demo_motion().slice(0, 8)
    base = m.skeleton
    head = base.names.index("Head")
    n = limits.limits().max_joints - base.num_joints  # 10,000 joints in all, the limit
    names = base.names + tuple(f"tail{i}" for i in range(n))
    parents = list(base.parents) + [head] + list(range(base.num_joints, base.num_joints + n - 1))
    offsets = np.concatenate([base.rest_offsets, np.tile([0.0, 0.001, 0.0], (n, 1))])
    rot = np.concatenate([m.rotations, np.tile([1.0, 0, 0, 0], (m.num_frames, n, 1))], axis=1)
    from moma_rt.motion import Motion
    path = tmp_path / "deep.bvh"
    save_motion(Motion(Skeleton(names, parents, offsets), rot, m.root_positions, m.fps), path)
    back = load_motion(path)
    assert back.skeleton.num_joints == base.num_joints + n
    out = Retargeter().retarget(path, path, method="copy", optimize=False).motion
    np.testing.assert_allclose(out.fk()[1][:, :base.num_joints], back.fk()[1][:, :base.num_joints], atol=1e-6)


# -- nested JSON -------------------------------------------------------------------------------------------

def test_a_mapping_file_nested_100k_deep_is_refused_naming_it(tmp_path, capsys):
    from moma_rt.cli import main
    mapping = tmp_path / "mapping.json"
    mapping.write_text("[" * 100_000 + "]" * 100_000)
    character = tmp_path / "walk.bvh"
    save_motion(demo_motion().slice(0, 3), character)
    assert main(["map", str(character), "--mapping", str(mapping)]) == 1
    err = capsys.readouterr().err
    assert str(mapping) in err and "max_json_depth" in err and "Traceback" not in err


def test_json_depth_skips_strings():
    assert limits.json_depth('{"a": "[[[[{{{{", "b": [1, [2, "\\"]]]"]]}') == 3
    assert limits.json_depth(b"[" * 5 + b"]" * 5) == 5


def test_a_gltf_nested_deep_is_refused(tmp_path):
    path = tmp_path / "deep.gltf"
    path.write_text('{"asset": {"version": "2.0"}, "extras": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(LimitError) as err:
        load_character(path)
    assert str(err.value).startswith(str(path))


# -- models ------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def default_model() -> Path:
    from tests.runtime_fixtures import DEFAULT_MODEL, NO_DEFAULT_MODEL
    pytest.importorskip("onnx", reason="the onnx package edits the model")
    if not DEFAULT_MODEL.is_file():
        pytest.skip(NO_DEFAULT_MODEL)
    return DEFAULT_MODEL


def test_a_model_with_the_wrong_output_shape_is_refused_when_loaded(default_model, tmp_path):
    import onnx
    from moma_rt.runtime.session import ModelSession
    from onnx import helper
    proto = onnx.load(str(default_model))
    out = proto.graph.output[0].name
    for node in proto.graph.node:  # the real output, cut to [B, W, 62, 3]
        node.output[:] = [o + "_raw" if o == out else o for o in node.output]
    for name, value in (("s0", 0), ("s3", 3), ("ax", 3)):
        proto.graph.initializer.append(helper.make_tensor(name, onnx.TensorProto.INT64, [1], [value]))
    proto.graph.node.append(helper.make_node("Slice", [out + "_raw", "s0", "s3", "ax"], [out]))
    dims = proto.graph.output[0].type.tensor_type.shape.dim
    dims[3].dim_value = 3
    path = tmp_path / "wrong_shape.onnx"
    onnx.save(proto, str(path))
    with pytest.raises(ModelError, match=r"expected \[B, W, 62, 4\]") as err:
        ModelSession(path, threads=1)
    assert str(err.value).startswith(str(path))


def test_a_model_that_outputs_nan_names_its_file(default_model, tmp_path):
    import onnx
    from onnx import helper
    from moma_rt.runtime.session import ModelSession
    proto = onnx.load(str(default_model))
    out = proto.graph.output[0].name
    for node in proto.graph.node:
        node.output[:] = [o + "_raw" if o == out else o for o in node.output]
    proto.graph.initializer.append(helper.make_tensor("nan_const", onnx.TensorProto.FLOAT, [], [float("nan")]))
    proto.graph.node.append(helper.make_node("Mul", [out + "_raw", "nan_const"], [out]))
    path = tmp_path / "nan.onnx"
    onnx.save(proto, str(path))
    session = ModelSession(path, threads=1)
    w, s = session.window, session.info.slots.num_slots
    with pytest.raises(ModelError, match="NaN") as err:
        session.run(np.tile([1.0, 0, 0, 0], (1, w, s, 1)), np.ones((1, w, s)), np.zeros((1, s, 4)))
    assert str(err.value).startswith(str(path))
