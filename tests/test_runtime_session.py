"""ModelSession: the model's metadata is read and validated, the session is built explicitly, and a model that
is not a moma-rt model of a contract this runtime knows is refused with a ModelError naming the file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from moma_rt import ModelError, MomaError, quat
from moma_rt.contract import (INPUT_SOURCE_MASK, KEY_CONTRACT, KEY_FEATURES, KEY_FINGER_COUPLING, KEY_FPS,
                              KEY_QUAT_ORDER, KEY_REST_DEVIATION, KEY_SLOTS, KEY_TRAINING, KEY_WINDOW, REQUIRED_KEYS)
from moma_rt.runtime.session import ModelSession, default_threads
from moma_rt.slots import default_slots
from tests.runtime_fixtures import tiny_checkpoint, tiny_model  # noqa: F401  (fixtures)

onnx = pytest.importorskip("onnx", reason="the onnx package is needed to make broken models")


def test_metadata_is_read(tiny_model, tiny_checkpoint):
    import torch
    s = ModelSession(tiny_model, threads=1)
    info = s.info
    slots = default_slots()
    assert info.contract_version == "2" and info.fills_input  # model v2: the heuristic fill goes in
    assert info.mean_local_array().shape == (slots.num_slots, 4) and info.flops_per_frame > 0
    assert info.slots.names == slots.names and np.array_equal(info.slots.parents, slots.parents)
    assert (s.window, s.fps, info.attention) == (8, 30.0, "factorized")  # tests/data/tiny_config.json
    assert info.keep_observed is True
    # The exported model is the run's best validation, step 3 or 4 of 4 (which one depends on the data).
    assert info.training["steps"] == torch.load(tiny_checkpoint, map_location="cpu", weights_only=False)["step"]
    assert info.training["steps"] in (3, 4)
    assert info.training["data"]["clips_train"] > 0 and info.training["non_commercial"] is True
    assert s.path == Path(tiny_model)


def test_session_is_built_explicitly(tiny_model):
    s = ModelSession(tiny_model, threads=1)
    assert s.session.get_providers() == ["CPUExecutionProvider"]
    opts = s.session.get_session_options()
    assert opts.intra_op_num_threads == 1 and opts.inter_op_num_threads == 1
    assert s.threads == 1
    assert ModelSession(tiny_model).threads == default_threads() >= 1


def test_run_gives_unit_quaternions_for_any_batch_and_short_windows(tiny_model):
    s = ModelSession(tiny_model, threads=1)
    n = s.info.slots.num_slots
    rng = np.random.default_rng(0)
    for b, w in ((1, s.window), (3, s.window), (2, 3), (1, 1)):
        q = quat.normalize(rng.normal(size=(b, w, n, 4)))  # float64 in: the session casts
        mask = (rng.random((b, w, n)) > 0.3).astype(np.float32)
        static = np.concatenate([rng.normal(scale=0.1, size=(b, n, 3)), np.ones((b, n, 1))], axis=-1)
        # Contract 2: every token carries a unit quaternion (the fill where unobserved).
        out = s.run(q if s.info.fills_input else q * mask[..., None], mask, static)
        assert out.shape == (b, w, n, 4) and out.dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0, atol=1e-5)


# ---------------------------------------------------------------------------------------------------------
# Broken models, made by editing the tiny one with the onnx package

def _edited(tiny: Path, out: Path, edit) -> Path:
    proto = onnx.load(str(tiny))
    meta = {p.key: p.value for p in proto.metadata_props}
    edit(proto, meta)
    del proto.metadata_props[:]
    for k, v in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save(proto, str(out))
    return out


def _drop_last_slot(proto, meta):
    doc = json.loads(meta[KEY_SLOTS])
    gone = doc["slots"].pop()["name"]
    for row in doc["slots"]:
        row["aim"] = [a for a in row.get("aim", []) if a != gone]
        row["twist"] = [t for t in row.get("twist", []) if gone not in t[1:4]]
    meta[KEY_SLOTS] = json.dumps(doc)
    if KEY_REST_DEVIATION in meta:  # one quaternion per slot of the model's own list
        meta[KEY_REST_DEVIATION] = json.dumps(json.loads(meta[KEY_REST_DEVIATION])[:-1])


def _rename_slot(proto, meta):
    # Same count, one name different everywhere it appears (a later slot list, say).
    name = json.loads(meta[KEY_SLOTS])["slots"][-1]["name"]
    meta[KEY_SLOTS] = meta[KEY_SLOTS].replace(json.dumps(name), json.dumps(name + "_renamed"))


def _rename_input(proto, meta):
    for node in proto.graph.node:
        for i, name in enumerate(node.input):
            if name == INPUT_SOURCE_MASK:
                node.input[i] = "mask"
    for inp in proto.graph.input:
        if inp.name == INPUT_SOURCE_MASK:
            inp.name = "mask"


BROKEN = {
    "contract-99": (lambda p, m: m.update({KEY_CONTRACT: "99"}), "contract version '99' is not supported"),
    "no-metadata": (lambda p, m: m.clear(), "not a moma-rt model: metadata lacks " + REQUIRED_KEYS[0]),
    "no-window": (lambda p, m: m.pop(KEY_WINDOW), f"metadata lacks {KEY_WINDOW}"),
    "xyzw": (lambda p, m: m.update({KEY_QUAT_ORDER: "xyzw"}), "quaternion order"),
    "features-v0": (lambda p, m: m.update({KEY_FEATURES: "v0"}), "feature convention"),
    "bad-fps": (lambda p, m: m.update({KEY_FPS: "-30"}), "bad window"),
    "bad-window": (lambda p, m: m.update({KEY_WINDOW: "eight"}), "malformed model metadata"),
    "bad-training-json": (lambda p, m: m.update({KEY_TRAINING: "{not json"}), "malformed model metadata"),
    "bad-slot-json": (lambda p, m: m.update({KEY_SLOTS: "[]"}), "malformed slot list"),
    "61-slots": (_drop_last_slot, "61 slots) differs from this moma-rt's"),
    "renamed-slot": (_rename_slot, "62 slots) differs from this moma-rt's"),
    "renamed-input": (_rename_input, "do not follow the contract"),
    "bad-coupling-json": (lambda p, m: m.update({KEY_FINGER_COUPLING: "{not json"}), "malformed model metadata"),
    "coupling-unknown-slot": (lambda p, m: m.update({KEY_FINGER_COUPLING: json.dumps(
        {"index9_l<index1_l": [[0.0] * 3] * 4})}), "finger coupling 'index9_l<index1_l'"),
    "coupling-bad-matrix": (lambda p, m: m.update({KEY_FINGER_COUPLING: json.dumps(
        {"index2_l<index1_l": [[0.0] * 3] * 2})}), "4 x 3 matrix"),
    "rest-deviation-json": (lambda p, m: m.update({KEY_REST_DEVIATION: "[[1, 0"}), "malformed model metadata"),
    "rest-deviation-61": (lambda p, m: m.update({KEY_REST_DEVIATION: json.dumps([[1.0, 0.0, 0.0, 0.0]] * 61)}),
                          "not one quaternion per slot"),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_broken_model_is_refused_naming_the_file(tiny_model, tmp_path, case):
    edit, words = BROKEN[case]
    path = _edited(tiny_model, tmp_path / f"{case}.onnx", edit)
    with pytest.raises(ModelError) as err:
        ModelSession(path, threads=1)
    assert str(err.value).startswith(str(path)), str(err.value)
    assert words in str(err.value)


def test_an_unedited_copy_still_loads(tiny_model, tmp_path):
    # The editing round trip itself does not break a model: the refusals above are the edits' doing.
    path = _edited(tiny_model, tmp_path / "same.onnx", lambda p, m: None)
    assert ModelSession(path, threads=1).info.attention == ModelSession(tiny_model, threads=1).info.attention


@pytest.mark.parametrize("content", [b"", b"this is not an onnx file\n", b"\x08\x07\x12\x05hello\xff\xff"],
                         ids=["empty", "text", "garbage"])
def test_not_onnx_at_all_is_refused(tmp_path, content):
    path = tmp_path / "model.onnx"
    path.write_bytes(content)
    with pytest.raises(ModelError) as err:
        ModelSession(path, threads=1)
    assert str(err.value).startswith(str(path))


def test_truncated_model_is_refused(tiny_model, tmp_path):
    data = Path(tiny_model).read_bytes()
    path = tmp_path / "half.onnx"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelError) as err:
        ModelSession(path, threads=1)
    assert str(err.value).startswith(str(path))


def test_missing_model_file_is_refused(tmp_path):
    path = tmp_path / "nowhere.onnx"
    with pytest.raises(ModelError, match="model file not found") as err:
        ModelSession(path)
    assert str(path) in str(err.value)
    with pytest.raises(ModelError, match="not found"):
        ModelSession(tmp_path)  # a folder is not a model file


def test_retargeter_loads_its_model_lazily_and_refuses_a_bad_one(tiny_model, tmp_path):
    from moma_rt import Retargeter
    from moma_rt.demo import demo_character, demo_motion

    bad = _edited(tiny_model, tmp_path / "old.onnx", lambda p, m: m.update({KEY_CONTRACT: "0"}))
    r = Retargeter(bad, threads=1)
    clip, character = demo_motion(0.5), demo_character()
    out = r.retarget(clip, character, method="copy", optimize=False)  # the copy baseline needs no model
    assert out.motion.num_frames == clip.num_frames
    with pytest.raises(ModelError) as err:
        r.retarget(clip, character, optimize=False)
    assert str(err.value).startswith(str(bad))
    assert isinstance(err.value, MomaError)


def test_the_served_finger_links_follow_the_models_finger_coupling(tiny_model, tmp_path):
    """A model carrying ``moma.finger_coupling``: a source with the first link of each finger and not the
    others gets links 2 and 3 served as the coupling predicts from the observed first link (relative to it,
    in every frame), not as rule 2's half bend; the same model without the entry serves rule 2."""
    from moma_rt.fills import chain_fill, coupling_from_json, local_rotvecs
    from moma_rt.runtime.network import predict_slot_rotations

    slots = default_slots()
    i1, i2, i3 = (slots.index(f"index{k}_l") for k in (1, 2, 3))
    law = {"index2_l<index1_l": [[0.8, 0.0, 0.0], [0.0, 0.8, 0.0], [0.0, 0.0, 0.8], [0.0, 0.0, 0.4]],
           "index3_l<index1_l": [[0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 0.5], [0.0, 0.0, 0.2]]}
    coupled = ModelSession(_edited(tiny_model, tmp_path / "coupled.onnx",
                                   lambda p, m: m.update({KEY_FINGER_COUPLING: json.dumps(law)})), threads=1)
    plain = ModelSession(tiny_model, threads=1)
    assert coupled.info.coupling().keys() == coupling_from_json(law, slots).keys() and plain.info.coupling() is None
    rng = np.random.default_rng(0)
    t = 12
    rot = quat.from_rotvec(rng.normal(scale=0.3, size=(t, slots.num_slots, 3)))
    present = np.ones(slots.num_slots, dtype=bool)
    present[[slots.index(n) for n in slots.names if slots.kinds[slots.index(n)] == "finger" and n[-3] in "23"]] = False
    static = np.concatenate([slots.offsets, np.ones((slots.num_slots, 1))], axis=-1)
    served = predict_slot_rotations(coupled, rot, present, static)
    x1 = local_rotvecs(served, slots, i1)
    np.testing.assert_allclose(x1, local_rotvecs(rot, slots, i1), atol=1e-5)  # observed: as given
    m2, m3 = (np.asarray(law[k]) for k in ("index2_l<index1_l", "index3_l<index1_l"))
    np.testing.assert_allclose(local_rotvecs(served, slots, i2), x1 @ m2[:3] + m2[3], atol=1e-4)
    np.testing.assert_allclose(local_rotvecs(served, slots, i3), x1 @ m3[:3] + m3[3], atol=1e-4)
    rule2 = predict_slot_rotations(plain, rot, present, static)
    want = chain_fill(rule2, present, slots, plain.info.mean_local_array())
    np.testing.assert_allclose(np.abs(np.sum(rule2[:, i3] * want[:, i3], axis=-1)), 1.0, atol=1e-5)
    assert np.abs(local_rotvecs(rule2, slots, i2) - (x1 @ m2[:3] + m2[3])).max() > 0.05


def test_a_finger_the_source_lacks_is_served_with_its_neighbours_bends(tiny_model):
    """A CMU-like source (thumb1 and middle1 of each hand, no other finger link): the served index, ring and
    pinky take the served middle finger's local rotations link by link (rule 5 of the fill), while the
    network's input keeps the mean pose there, as it was trained."""
    from moma_rt.fills import heuristic_fill
    from moma_rt.runtime.network import predict_slot_rotations

    slots = default_slots()
    s = ModelSession(tiny_model, threads=1)
    rng = np.random.default_rng(1)
    rot = quat.from_rotvec(rng.normal(scale=0.3, size=(10, slots.num_slots, 3)))
    present = np.array([k != "finger" or n[:-2] in ("thumb1", "middle1") for n, k in zip(slots.names, slots.kinds)])
    static = np.concatenate([slots.offsets, np.ones((slots.num_slots, 1))], axis=-1)
    served = predict_slot_rotations(s, rot, present, static)

    def local(q, name):
        i = slots.index(name)
        return quat.mul(quat.conj(q[:, slots.parents[i]]), q[:, i])

    for side in "lr":
        for f in ("index", "ring", "pinky"):
            for k in (1, 2, 3):
                d = np.abs(np.sum(local(served, f"{f}{k}_{side}") * local(served, f"middle{k}_{side}"), axis=-1))
                np.testing.assert_allclose(d, 1.0, atol=1e-5)
    given = heuristic_fill(rot, present, slots, s.info.mean_local_array(), s.info.coupling())
    d = np.abs(np.sum(local(given, "index1_l") * s.info.mean_local_array()[slots.index("index1_l")], axis=-1))
    np.testing.assert_allclose(d, 1.0, atol=1e-6)
