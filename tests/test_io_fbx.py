"""FBX reading (moma_rt.io.fbx through ufbx): synthetic ASCII files for units, axes, pre-rotation, takes that
start above zero and namespaces; the real files in ../shared/data/fbx as motions, characters and retargets;
malformed files; a fuzz test like the other readers'."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("ufbx", reason='FBX tests need the ufbx package: pip install "moma-rt[fbx]"')

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from moma_rt.errors import ClipNotFoundError, MissingSkinError, MomaError, OptionalDependencyError  # noqa: E402
from moma_rt.io import list_clips, load_character, load_motion, save_motion  # noqa: E402
from moma_rt.slots import map_skeleton  # noqa: E402

from conftest import real_path  # noqa: E402
from fbx_synthetic import ascii_fbx  # noqa: E402

ANIMATED = ["amy_walk", "amy_wave", "mixamo_breathing_idle", "mixamo_jog_forward", "mixamo_running", "mixamo_tpose",
            "mixamo_walking", "mutant_punch", "mutant_walking", "ue_rifle_idle", "ue_rifle_jog_fwd",
            "ue_roll_forward_inplace"]
SKINNED = ["mixamo_tpose", "mixamo_model_skeleton_fbx2013", "ue_rifle_jog_fwd", "ue_roll_forward_inplace"]
# Not standing the whole clip: the hips go down to the floor and the feet over the hips.
NOT_STANDING = {"ue_roll_forward_inplace"}


def _write(tmp_path: Path, text: str, name: str = "rig.fbx") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _motion(path, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_motion(path, **kw)


# -- synthetic files ------------------------------------------------------------------------------------

def test_z_up_centimetres_become_y_up_metres(tmp_path):
    m = _motion(_write(tmp_path, ascii_fbx(z_up=True, unit_cm=1.0)))
    _, p = m.fk()
    assert m.skeleton.names == ("ns:Hips", "ns:Spine", "ns:Head")  # namespaces kept as in the file
    np.testing.assert_allclose(p[0], [[0, 1.0, 0], [0, 1.5, 0], [0, 1.8, 0]], atol=1e-6)


def test_y_up_file_reads_the_same(tmp_path):
    _, pz = _motion(_write(tmp_path, ascii_fbx(z_up=True), "z.fbx")).fk()
    _, py = _motion(_write(tmp_path, ascii_fbx(z_up=False), "y.fbx")).fk()
    np.testing.assert_allclose(py, pz, atol=1e-6)


def test_unit_scale_factor(tmp_path):
    """UnitScaleFactor is centimetres per file unit: 100 means the file is in metres."""
    _, p = _motion(_write(tmp_path, ascii_fbx(unit_cm=100.0))).fk()
    np.testing.assert_allclose(p[0, :, 1], [100.0, 150.0, 180.0], atol=1e-4)


def test_pre_rotation_turns_the_child(tmp_path):
    """The spine's PreRotation (90 degrees about X) turns the head's offset from the file's Y (Z-up) to up;
    without it the head sits beside the spine, not above it."""
    _, with_pre = _motion(_write(tmp_path, ascii_fbx(pre_rotation_x=90.0), "a.fbx")).fk()
    _, without = _motion(_write(tmp_path, ascii_fbx(pre_rotation_x=0.0), "b.fbx")).fk()
    np.testing.assert_allclose(with_pre[0, 2] - with_pre[0, 1], [0, 0.3, 0], atol=1e-6)
    assert abs(without[0, 2, 1] - without[0, 1, 1]) < 1e-6
    assert np.linalg.norm(without[0, 2] - without[0, 1]) == pytest.approx(0.3, abs=1e-6)


def test_take_starting_above_zero(tmp_path):
    """Frame 0 is the take's start (1 s): 31 frames at 30 fps over 1..2 s, hips keyed 1.0 -> 1.1 m."""
    m = _motion(_write(tmp_path, ascii_fbx(take=(1.0, 2.0))))
    assert m.fps == 30.0 and m.num_frames == 31 and m.name == "Take 001"
    np.testing.assert_allclose(m.root_positions[[0, 15, 30], 1], [1.0, 1.05, 1.1], atol=1e-6)


def test_helper_nulls_are_not_joints_and_separate_trees_keep_the_largest(tmp_path):
    with pytest.warns(UserWarning, match="separate bone trees"):
        m = load_motion(_write(tmp_path, ascii_fbx()))
    assert "ns:Helper" not in m.skeleton.names and "ik_foot_root" not in m.skeleton.names


def test_clips_by_name_and_index(tmp_path):
    p = _write(tmp_path, ascii_fbx())
    assert list_clips(p) == ["Take 001"]
    assert _motion(p, clip="Take 001").num_frames == _motion(p, clip=0).num_frames
    with pytest.raises(ClipNotFoundError, match="Take 001"):
        _motion(p, clip="walk")
    with pytest.raises(ClipNotFoundError):
        _motion(p, clip=3)


def test_fps_option_resamples(tmp_path):
    m = _motion(_write(tmp_path, ascii_fbx(take=(0.0, 1.0))), fps=60)
    assert m.fps == 60 and m.num_frames == 61


def test_not_a_character_without_skin(tmp_path):
    p = _write(tmp_path, ascii_fbx())
    with pytest.raises(MissingSkinError) as e:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            load_character(p)
    assert str(p) in str(e.value)


def test_fbx_output_needs_the_character(tmp_path):
    """FBX is written through Blender onto a character (tests/test_blender.py); a bare motion is refused."""
    m = _motion(_write(tmp_path, ascii_fbx()))
    with pytest.raises(MomaError, match="needs the character"):
        save_motion(m, tmp_path / "out.fbx")
    assert not (tmp_path / "out.fbx").exists()


def test_missing_ufbx_names_the_extra(tmp_path, monkeypatch):
    import importlib.util
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ufbx" else real(name, *a))
    with pytest.raises(OptionalDependencyError, match=r'pip install "moma-rt\[fbx\]"'):
        load_motion(_write(tmp_path, ascii_fbx()))


# -- malformed files ------------------------------------------------------------------------------------

@pytest.mark.parametrize("content", [
    b"", b"\x00" * 64, b"Kaydara FBX Binary  \x00\x1a\x00" + b"\xff" * 40, b"garbage, not an FBX file at all\n",
    b"Kaydara FBX Binary  \x00\x1a\x00" + (99999).to_bytes(4, "little") + b"\x00" * 200,  # wrong version
])
def test_malformed_bytes_raise_moma_error_naming_the_file(tmp_path, content):
    p = tmp_path / "bad.fbx"
    p.write_bytes(content)
    for read in (load_motion, load_character):
        with pytest.raises(MomaError) as e:
            read(p)
        assert str(p) in str(e.value)


def test_truncated_real_file(tmp_path):
    src = real_path("fbx", "mixamo_running.fbx").read_bytes()
    for cut in (0.1, 0.5, 0.9):
        p = tmp_path / f"cut{cut}.fbx"
        p.write_bytes(src[:int(len(src) * cut)])
        with pytest.raises(MomaError) as e:
            load_motion(p)
        assert str(p) in str(e.value)


FUZZ = settings(max_examples=25, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@FUZZ
@given(data=st.data())
def test_fuzz_mutated_fbx_reads_or_raises_moma_error(tmp_path, data):
    """Mutated ASCII and binary FBX bytes either read or raise MomaError; the reader never crashes."""
    binary = real_path("fbx", "mixamo_jog_forward.fbx").read_bytes()
    source = data.draw(st.sampled_from([ascii_fbx().encode(), binary]))
    buf = bytearray(source)
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(0, len(buf) - 1))
        action = data.draw(st.sampled_from(["byte", "cut", "zero"]))
        if action == "byte":
            buf[i] = data.draw(st.integers(0, 255))
        elif action == "cut":
            del buf[i:i + data.draw(st.integers(1, 64))]
        else:
            buf[i:i + 8] = b"\x00" * 8
    p = tmp_path / "fuzz.fbx"
    p.write_bytes(bytes(buf))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for read in (load_motion, load_character):
            try:
                read(p)
            except MomaError as e:
                assert str(p) in str(e)


# -- real files -----------------------------------------------------------------------------------------

@pytest.mark.real_data
@pytest.mark.parametrize("name", ANIMATED)
def test_real_files_load_as_motion(data, name):
    m = _motion(data / "fbx" / f"{name}.fbx")
    _, p = m.fk()
    assert m.num_frames >= 1 and m.fps in (30.0, 60.0)
    assert np.all(np.isfinite(p))
    assert 1.2 < m.skeleton.height() < 2.2, "metres, Y up"
    mapping = map_skeleton(m.skeleton)
    hips = m.skeleton.names[mapping.joint_for("hips")]
    assert hips.split(":")[-1].lower() in ("hips", "pelvis"), hips  # namespace stripped by the mapper


def test_real_file_without_takes(data):
    with pytest.raises(ClipNotFoundError, match="no animation"):
        load_motion(data / "fbx" / "mixamo_model_skeleton_fbx2013.fbx")


@pytest.mark.real_data
@pytest.mark.parametrize("name", SKINNED)
def test_real_skinned_files_load_as_characters(data, name):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = load_character(data / "fbx" / f"{name}.fbx")
    xbot = load_character(data / "characters" / "mixamo" / "Xbot.glb")
    assert c.has_mesh and c.num_faces > 1000
    assert abs(c.height() - xbot.height()) < 0.2 * xbot.height(), (c.height(), xbot.height())
    assert abs(c.vertices[:, 1].min()) < 0.05, "feet on the floor"
    np.testing.assert_allclose(c.skin_weights.sum(axis=1), 1.0, atol=1e-9)
    # The rest mesh, skinned with the rest pose, stays where it is.
    rot, pos = c.skeleton.rest_pose
    np.testing.assert_allclose(c.skin(rot[None], pos[None])[0], c.vertices, atol=1e-9)


def test_lod_group_keeps_lod0(data):
    """ue_rifle_jog_fwd holds an LOD group of 4 skinned meshes; the other mannequin file holds LOD0 alone."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lod = load_character(data / "fbx" / "ue_rifle_jog_fwd.fbx")
        single = load_character(data / "fbx" / "ue_roll_forward_inplace.fbx")
    assert lod.num_vertices == single.num_vertices and lod.num_faces == single.num_faces


def test_ue_ik_helpers_are_joints_left_unmapped(data):
    m = _motion(data / "fbx" / "ue_rifle_idle.fbx")
    names = m.skeleton.names
    assert "ik_foot_root" in names and "pelvis" in names
    mapping = map_skeleton(m.skeleton)
    assert mapping.joint_slots[names.index("ik_foot_root")] < 0


@pytest.fixture(scope="module")
def targets():
    from moma_rt.paths import data_dir, has_data
    if not has_data():
        pytest.skip("real data absent")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return {"xbot": load_character(data_dir() / "characters" / "mixamo" / "Xbot.glb"),
                "mannequin": load_character(data_dir() / "fbx" / "ue_roll_forward_inplace.fbx")}


@pytest.mark.real_data
@pytest.mark.slow
@pytest.mark.parametrize("name", ANIMATED)
@pytest.mark.parametrize("target", ["xbot", "mannequin"])
def test_real_files_retarget(data, targets, name, target):
    from moma_rt.runtime.retargeter import Retargeter
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = Retargeter().retarget(data / "fbx" / f"{name}.fbx", targets[target], method="copy", optimize=False)
    out = res.motion
    _, p = out.fk()
    assert np.all(np.isfinite(p))
    names = [n.lower() for n in out.skeleton.names]
    hips = next(i for i, n in enumerate(names) if n.endswith("hips") or n == "pelvis")
    feet = [i for i, n in enumerate(names) if n.endswith(("leftfoot", "rightfoot")) or n in ("foot_l", "foot_r")]
    assert len(feet) == 2
    assert p[:, hips, 1].max() < 1.5
    if name not in NOT_STANDING:
        assert p[:, hips, 1].min() > 0.5
        assert all(np.mean(p[:, hips, 1] > p[:, f, 1]) > 0.95 for f in feet)
    else:
        assert p[:, hips, 1].min() > 0.05


def test_fbx_clips_obey_the_frame_and_byte_limits():
    """An FBX take longer than the frame limit, or a file larger than the byte limit, is refused before the
    clip is built, with the limit's name and how to raise it."""
    from moma_rt import limits
    from moma_rt.errors import LimitError

    path = real_path("fbx", "amy_wave.fbx")  # 285 frames
    try:
        limits.set_limits(max_frames=100)
        with pytest.raises(LimitError, match="max_frames") as err:
            load_motion(path)
        assert str(path) in str(err.value) and "MOMA_MAX_FRAMES" in str(err.value)
        limits.set_limits(max_frames=None, max_bytes=1000)
        with pytest.raises(LimitError, match="max_bytes"):
            load_motion(path)
    finally:
        limits.set_limits(max_frames=None, max_bytes=None)
    assert load_motion(path).num_frames == 285
