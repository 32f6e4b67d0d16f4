"""BVH reading and writing: semantics on small synthetic files, every real file, round trips, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from moma_rt import InvalidDataError, MomaError, Motion, ParseError, Skeleton, UnsupportedFormatError, quat
from moma_rt.frames import rotate_world
from moma_rt.io import load_motion, save_motion
from moma_rt.io.bvh import read_bvh
from moma_rt.io.bvh_write import write_bvh
from moma_rt.paths import data_dir, has_data

from conftest import DATA_MISSING, real_path

# -- helpers --------------------------------------------------------------------------------------------------


def write(tmp_path: Path, text: str, name: str = "clip.bvh") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def two_joint_bvh(frames: str, channels: str = "3 Zrotation Xrotation Yrotation", count: int | None = None,
                  frame_time: str = "0.04") -> str:
    """Root (6 channels) with one child; ``frames`` is the MOTION data block."""
    n = len([line for line in frames.splitlines() if line.strip()]) if count is None else count
    return (
        "HIERARCHY\n"
        "ROOT Hips\n"
        "{\n"
        "  OFFSET 0 1 0\n"
        "  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"
        "  JOINT Spine\n"
        "  {\n"
        "    OFFSET 0 2 0\n"
        f"    CHANNELS {channels}\n"
        "    End Site\n"
        "    {\n"
        "      OFFSET 0 0.5 0\n"
        "    }\n"
        "  }\n"
        "}\n"
        "MOTION\n"
        f"Frames: {n}\n"
        f"Frame Time: {frame_time}\n"
        f"{frames}"
    )


GOOD = two_joint_bvh("1 2 3 0 0 0 0 0 0\n4 5 6 10 20 30 40 50 60\n")


def clip_height(positions: np.ndarray) -> float:
    """Largest extent of the joint positions over a clip (not the rest pose: Bandai's lies flat)."""
    return float(np.ptp(positions.reshape(-1, 3), axis=0).max())


# -- semantics on synthetic files ---------------------------------------------------------------------------


def test_reads_structure_fps_and_end_sites(tmp_path):
    m = read_bvh(write(tmp_path, GOOD), up_axis="y")
    assert m.skeleton.names == ("Hips", "Spine")
    assert list(m.skeleton.parents) == [-1, 0]
    np.testing.assert_allclose(m.skeleton.rest_offsets, [[0, 1, 0], [0, 2, 0]])
    assert m.fps == pytest.approx(25.0)
    assert m.name == "clip"
    assert list(m.skeleton.end_site_parents) == [1]
    np.testing.assert_allclose(m.skeleton.end_site_offsets, [[0, 0.5, 0]])
    np.testing.assert_allclose(m.root_positions, [[1, 2, 3], [4, 5, 6]])
    assert m.translations is None


@pytest.mark.parametrize("order", ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"])
def test_any_rotation_channel_order(tmp_path, order):
    channels = "3 " + " ".join(f"{a}rotation" for a in order)
    m = read_bvh(write(tmp_path, two_joint_bvh("0 0 0 0 0 0 10 -35 80\n", channels)), up_axis="y")
    expected = quat.from_euler(np.array([10.0, -35.0, 80.0]), order, degrees=True)
    assert abs(np.dot(m.rotations[0, 1], expected)) == pytest.approx(1.0, abs=1e-12)


def test_fewer_rotation_channels(tmp_path):
    m = read_bvh(write(tmp_path, two_joint_bvh("0 0 0 0 0 0 30 45\n", "2 Yrotation Xrotation")), up_axis="y")
    y = quat.from_axis_angle(np.array([0, 1.0, 0]), np.deg2rad(30))
    x = quat.from_axis_angle(np.array([1.0, 0, 0]), np.deg2rad(45))
    assert abs(np.dot(m.rotations[0, 1], quat.mul(y, x))) == pytest.approx(1.0, abs=1e-12)
    m0 = read_bvh(write(tmp_path, two_joint_bvh("0 0 0 0 0 0\n", "0")), up_axis="y")
    np.testing.assert_allclose(m0.rotations[0, 1], [1, 0, 0, 0])


def test_position_channels_replace_offset_axis_by_axis(tmp_path):
    # Spine: Yposition only -> X and Z keep the OFFSET's (0, ., 0); Y is replaced (2 -> 7).
    text = two_joint_bvh("0 0 0 0 0 0 7 0 0 0\n", "4 Yposition Zrotation Xrotation Yrotation")
    m = read_bvh(write(tmp_path, text), up_axis="y")
    assert m.translations is not None
    np.testing.assert_allclose(m.translations[0, 1], [0, 7, 0])
    _, p = m.fk()
    np.testing.assert_allclose(p[0, 1], [0, 7, 0])


def test_translations_none_when_positions_repeat_offsets(tmp_path):
    # Bandai style: every joint has position channels, the child's repeat its OFFSET.
    text = two_joint_bvh("5 1 2 0 0 0 0 2 0 0 0 0\n",
                         "6 Xposition Yposition Zposition Zrotation Xrotation Yrotation")
    m = read_bvh(write(tmp_path, text), up_axis="y")
    assert m.translations is None
    np.testing.assert_allclose(m.root_positions, [[5, 1, 2]])


def test_root_without_position_channels_stays_at_offset(tmp_path):
    text = GOOD.replace("CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation",
                        "CHANNELS 3 Zrotation Xrotation Yrotation").replace(
        "1 2 3 0 0 0 0 0 0\n4 5 6 10 20 30 40 50 60\n", "0 0 0 0 0 0\n10 20 30 40 50 60\n")
    m = read_bvh(write(tmp_path, text), up_axis="y")
    np.testing.assert_allclose(m.root_positions, [[0, 1, 0], [0, 1, 0]])


def test_duplicate_names_get_suffix_and_crlf_and_blank_trailing_lines(tmp_path):
    text = GOOD.replace("JOINT Spine", "JOINT Hips").replace("\n", "\r\n") + "\r\n\r\n   \r\n"
    m = read_bvh(write(tmp_path, text), up_axis="y")
    assert m.skeleton.names == ("Hips", "Hips_1")
    assert m.num_frames == 2


def test_names_with_spaces_and_latin1(tmp_path):
    text = GOOD.replace("JOINT Spine", "JOINT Spine Bone \xe9")
    p = tmp_path / "latin.bvh"
    p.write_bytes(text.encode("latin-1"))
    m = read_bvh(p, up_axis="y")
    assert m.skeleton.names[1] == "Spine Bone \xe9"


def test_utf8_byte_order_mark(tmp_path):
    p = tmp_path / "bom.bvh"
    p.write_bytes(b"\xef\xbb\xbf" + GOOD.encode())
    assert read_bvh(p, up_axis="y").num_frames == 2


def test_zero_frames(tmp_path):
    m = read_bvh(write(tmp_path, two_joint_bvh("", count=0)), up_axis="y")
    assert m.num_frames == 0 and m.skeleton.num_joints == 2


def test_unknown_up_axis_is_a_moma_error(tmp_path):
    with pytest.raises(MomaError, match="up_axis"):
        read_bvh(write(tmp_path, GOOD), up_axis="sideways")


# -- malformed inputs: each a specific error naming the file and the line ----------------------------------

ERROR_CASES = {
    # name: (text, error class, line, message fragment)
    "truncated_mid_line": (GOOD[:-12], ParseError, 20, "truncated"),
    "truncated_frames": (GOOD[:GOOD.rindex("4 5 6")], ParseError, 19, "truncated"),
    "wrong_channel_count": (two_joint_bvh("1 2 3 0 0 0 0 0 0\n4 5 6 0 0 0 0 0\n"), ParseError, 20, "8 values"),
    "nan_value": (two_joint_bvh("1 2 3 0 0 0 0 0 0\n4 5 nan 0 0 0 0 0 0\n"), InvalidDataError, 20, "NaN"),
    "inf_value": (two_joint_bvh("1 2 3 0 0 0 0 0 1e999\n"), InvalidDataError, 19, "infinite"),
    "missing_frame_time": (GOOD.replace("Frame Time: 0.04\n", ""), ParseError, 18, "Frame Time"),
    "bad_brace": (GOOD.replace("  JOINT Spine\n  {\n", "  JOINT Spine\n"), ParseError, 7, "expected '{'"),
    "unmatched_brace": (GOOD.replace("MOTION", "}\nMOTION"), ParseError, 16, "unmatched"),
    "unclosed_block": (GOOD.replace("    }\n  }\n}\n", "    }\n  }\n"), ParseError, 15, "not closed"),
    "empty_file": ("", ParseError, 1, "empty"),
    "whitespace_only": ("  \n\n", ParseError, 1, "empty"),
    "unknown_channel": (GOOD.replace("Zrotation Xrotation Yrotation\n    End",
                                     "Zrotation Wrotation Yrotation\n    End"), ParseError, 9, "Wrotation"),
    "non_numeric": (two_joint_bvh("1 2 3 0 0 0 0 0 0\n4 5 6 0 0 abc 0 0 0\n"), ParseError, 20, "abc"),
    "missing_motion": (GOOD[:GOOD.index("MOTION")], ParseError, 15, "MOTION"),
    "missing_frames": (GOOD.replace("Frames: 2\n", ""), ParseError, 17, "Frames"),
    "negative_frames": (GOOD.replace("Frames: 2", "Frames: -2"), ParseError, 17, "negative"),
    "zero_frame_time": (GOOD.replace("Frame Time: 0.04", "Frame Time: 0"), ParseError, 18, "positive"),
    "extra_frames": (GOOD + "7 8 9 0 0 0 0 0 0\n", ParseError, 21, "more frame lines"),
    "negative_channel_count": (GOOD.replace("CHANNELS 3", "CHANNELS -3"), ParseError, 9, "0 to 6"),
    "offset_not_a_number": (GOOD.replace("OFFSET 0 2 0", "OFFSET 0 x 0"), ParseError, 8, "OFFSET"),
    "two_roots": (GOOD.replace("MOTION", "ROOT Other\n{\n OFFSET 0 0 0\n}\nMOTION"), UnsupportedFormatError, 16,
                  "more than one ROOT"),
    "no_hierarchy": ("MOTION\nFrames: 0\nFrame Time: 0.1\n", ParseError, 1, "no ROOT"),
}


@pytest.mark.parametrize("case", sorted(ERROR_CASES))
def test_malformed_input_names_file_and_line(tmp_path, case):
    text, error, line, fragment = ERROR_CASES[case]
    p = write(tmp_path, text, f"{case}.bvh")
    with pytest.raises(error) as info:
        read_bvh(p)
    err = info.value
    assert err.path == str(p)
    assert err.line == line, str(err)
    assert fragment.lower() in err.message.lower()
    assert str(err).startswith(f"{p}:{line}: ")


def test_binary_garbage_and_utf16(tmp_path):
    p = tmp_path / "garbage.bvh"
    p.write_bytes(bytes(range(256)) * 8)
    with pytest.raises(ParseError, match="binary") as info:
        read_bvh(p)
    assert info.value.path == str(p) and info.value.line == 1
    p16 = tmp_path / "utf16.bvh"
    p16.write_bytes(GOOD.encode("utf-16"))
    with pytest.raises(UnsupportedFormatError, match="UTF-16"):
        read_bvh(p16)


def test_missing_file(tmp_path):
    with pytest.raises(MomaError, match="not found"):
        read_bvh(tmp_path / "nope.bvh")


# -- writer -------------------------------------------------------------------------------------------------


def _synthetic_motion(translate_child: bool) -> Motion:
    rng = np.random.default_rng(3)
    sk = Skeleton(("root bone", "a", "b", "c"), [-1, 0, 1, 0],
                  [[0, 1, 0], [0, 1, 0], [0, 1, 0], [0.5, 0, 0]],
                  end_site_parents=[2], end_site_offsets=[[0, 0.3, 0]])
    t = 5
    rot = quat.normalize(rng.normal(size=(t, 4, 4)))
    pos = rng.normal(size=(t, 3))
    tr = None
    if translate_child:
        tr = np.broadcast_to(sk.rest_offsets, (t, 4, 3)).copy()
        tr[:, 2] += rng.normal(size=(t, 3)) * 0.1
    return Motion(sk, rot, pos, 24.0, tr, "synthetic")


@pytest.mark.parametrize("order", ["ZXY", "XYZ", "YZX"])
def test_writer_round_trip_and_channel_layout(tmp_path, order):
    m = _synthetic_motion(translate_child=True)
    p = tmp_path / "out.bvh"
    write_bvh(m, p, rotation_order=order)
    text = p.read_text()
    rot = " ".join(f"{a}rotation" for a in order)
    assert "ROOT root_bone" in text
    # 6 channels on the root and the translated joint "b", 3 elsewhere; one End Site (on "b", not on leaf "c").
    assert text.count(f"CHANNELS 6 Xposition Yposition Zposition {rot}") == 2
    assert text.count(f"CHANNELS 3 {rot}") == 2
    assert text.count("End Site") == 1
    back = read_bvh(p, up_axis="y")
    assert back.skeleton.names == ("root_bone", "a", "b", "c")
    assert back.fps == pytest.approx(24.0)
    _, p0 = m.fk()
    _, p1 = back.fk()
    np.testing.assert_allclose(p1, p0, atol=1e-7)
    np.testing.assert_allclose(back.skeleton.end_site_offsets, [[0, 0.3, 0]])


def test_writer_three_channels_without_translations(tmp_path):
    m = _synthetic_motion(translate_child=False)
    p = tmp_path / "out.bvh"
    save_motion(m, p)
    assert p.read_text().count("CHANNELS 6") == 1
    back = load_motion(p, up_axis="y")
    assert back.translations is None
    np.testing.assert_allclose(back.fk()[1], m.fk()[1], atol=1e-7)


def test_writer_rejects_bad_order_and_leaves_no_file(tmp_path):
    p = tmp_path / "out.bvh"
    with pytest.raises(MomaError, match="rotation_order"):
        write_bvh(_synthetic_motion(False), p, rotation_order="XXY")
    assert not p.exists()
    assert list(tmp_path.iterdir()) == []


# -- every real BVH ----------------------------------------------------------------------------------------

def _real_bvh_files() -> list:
    if not has_data():
        return [pytest.param(None, marks=pytest.mark.skip(reason=DATA_MISSING), id="no-data")]
    root = data_dir()
    files = sorted(root.rglob("*.bvh"))
    return [pytest.param(f, id=str(f.relative_to(root))) for f in files]


REAL_BVH = _real_bvh_files()


def _round_trip_sample(path: Path) -> bool:
    """All non-Bandai files, and every 12th Bandai file (by name): the writer is the same for all of them."""
    if "bandai" not in str(path):
        return True
    return sum(path.name.encode()) % 12 == 0


@pytest.mark.real_data
@pytest.mark.parametrize("path", REAL_BVH)
def test_every_real_bvh_reads_and_round_trips(data, path, tmp_path):
    m = read_bvh(path)
    assert m.num_frames > 0 and m.skeleton.num_joints > 1
    assert np.all(np.isfinite(m.rotations)) and np.all(np.isfinite(m.root_positions))
    _, pos = m.fk()
    h = clip_height(pos)
    assert h > 0
    # Every file here is Y-up or gets rotated to it: the head is above the feet on average.
    names = m.skeleton.names
    heads = [i for i, n in enumerate(names) if "head" in n.lower()]
    feet = [i for i, n in enumerate(names) if "foot" in n.lower()]
    if heads and feet:
        assert pos[:, heads, 1].mean() > pos[:, feet, 1].mean()
    if not _round_trip_sample(path):
        return
    out = tmp_path / path.name
    write_bvh(m, out)
    back = read_bvh(out)
    assert back.skeleton.names == m.skeleton.names
    assert back.fps == pytest.approx(m.fps, rel=1e-8)
    _, pos2 = back.fk()
    assert np.abs(pos2 - pos).max() <= 1e-5 * h


@pytest.mark.real_data
def test_bandai_semantics(data):
    m = read_bvh(real_path("motions", "bandai-1", "data", "dataset-1_walk_normal_001.bvh"))
    sk = m.skeleton
    assert sk.num_joints == 22 and sk.names[:2] == ("joint_Root", "Hips")
    assert abs(m.fps - 30.0) < 1e-3
    # The trajectory is in Hips' position channels, so translations are kept; joint_Root stays put.
    assert m.translations is not None
    hips = m.translations[:, 1]
    assert np.ptp(hips[:, [0, 2]], axis=0).max() > 50.0  # walks more than half a metre (cm)
    np.testing.assert_allclose(m.root_positions, m.root_positions[:1].repeat(m.num_frames, 0))
    _, p = m.fk()
    assert 120.0 < np.ptp(p[:, :, 1], axis=1).max() < 200.0  # feet to head joint, in cm, Y up


@pytest.mark.real_data
def test_cmu_semantics(data):
    m = read_bvh(real_path("motions", "cmu", "01_01.bvh"))
    assert m.skeleton.num_joints == 31
    assert abs(m.fps - 120.0) < 1e-2
    assert m.translations is None
    assert len(m.skeleton.end_site_parents) == 7  # the file has 7 End Sites
    assert m.skeleton.names[0] == "Hips"


@pytest.mark.real_data
def test_z_up_file_comes_back_y_up(data, tmp_path):
    m = read_bvh(real_path("motions", "cmu", "01_01.bvh")).slice(0, 300)
    # Turn the Y-up clip into a Z-up one (Y -> Z, a quarter turn about X), write it, read it with "auto".
    y_to_z = quat.between(np.array([0, 1.0, 0]), np.array([0, 0, 1.0]))
    z_up = rotate_world(m, y_to_z)
    _, pz = z_up.fk()
    assert np.ptp(pz[..., 2]) > np.ptp(pz[..., 1])  # really Z-up now
    p = tmp_path / "zup.bvh"
    write_bvh(z_up, p)
    back = read_bvh(p)
    _, pos = back.fk()
    _, ref = m.fk()
    np.testing.assert_allclose(pos, ref, atol=1e-5 * clip_height(ref))
    # And the override: read as if Y were up leaves it Z-up.
    _, raw = read_bvh(p, up_axis="y").fk()
    np.testing.assert_allclose(raw, pz, atol=1e-5 * clip_height(ref))
