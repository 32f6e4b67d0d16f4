"""DeepMimic motions: every real clip reads and is plausible; kinematics conventions; errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from moma_rt import InvalidDataError, MomaError, ParseError, quat
from moma_rt.io import load_motion
from moma_rt.io.deepmimic import find_character_file, read_deepmimic
from moma_rt.paths import data_dir, has_data

from conftest import DATA_MISSING, real_path


def _motion_files() -> list:
    folder = data_dir() / "motions" / "deepmimic" / "motions"
    if not has_data() or not folder.is_dir():
        return [pytest.param(None, marks=pytest.mark.skip(reason=DATA_MISSING), id="no-data")]
    return [pytest.param(p, id=p.name) for p in sorted(folder.glob("*.txt"))]


MOTIONS = _motion_files()


@pytest.mark.real_data
def test_all_24_clips_present(data):
    assert len(MOTIONS) == 24


@pytest.mark.real_data
@pytest.mark.parametrize("path", MOTIONS)
def test_real_clip_is_plausible(data, path):
    m = load_motion(path)
    humanoid = path.name.startswith("humanoid3d")
    assert m.skeleton.num_joints == (15 if humanoid else 23)
    assert m.translations is None
    assert m.fps in (pytest.approx(16.0), pytest.approx(24.0, rel=1e-4), pytest.approx(30.0, rel=1e-4),
                     pytest.approx(60.0, rel=1e-4), pytest.approx(120.0, rel=1e-3))
    _, pos = m.fk()
    # Feet near the ground (metres, Y up): the lowest joint over the clip.
    assert -0.1 <= pos[..., 1].min() <= 0.15
    if humanoid:
        assert 1.2 <= m.skeleton.height() <= 2.0
    else:
        assert 0.4 <= m.skeleton.height() <= 1.0


@pytest.mark.real_data
def test_walk_frame_zero_matches_hand_computed_fk(data):
    """Check joints against the DeepMimic formulas evaluated by hand from the file's numbers."""
    path = real_path("motions", "deepmimic", "motions", "humanoid3d_walk.txt")
    frame = np.array(json.loads(path.read_text())["Frames"][0])
    m = read_deepmimic(path)
    _, pos = m.fk()
    # Layout: dt, root position (3), root quaternion (4), chest (4), neck (4), right_hip (4), right_knee (1),
    # right_ankle (4), ... The file's quaternions carry 6 digits; the reader normalises them.
    root_p, root_q = frame[1:4], quat.normalize(frame[4:8])
    hip_q = quat.normalize(frame[16:20])
    knee = frame[20]
    np.testing.assert_allclose(pos[0, 0], root_p)
    right_hip = root_p + quat.rotate(root_q, np.array([0, 0, 0.084887]))
    np.testing.assert_allclose(pos[0, 3], right_hip, atol=1e-9)
    hip_world = quat.mul(root_q, hip_q)
    right_knee = right_hip + quat.rotate(hip_world, np.array([0, -0.421546, 0]))
    np.testing.assert_allclose(pos[0, 4], right_knee, atol=1e-9)
    # Revolute knee: a rotation about the joint's local Z axis.
    knee_world = quat.mul(hip_world, quat.from_axis_angle(np.array([0, 0, 1.0]), knee))
    ankle = right_knee + quat.rotate(knee_world, np.array([0, -0.40987, 0]))
    np.testing.assert_allclose(pos[0, 5], ankle, atol=1e-9)
    assert m.fps == pytest.approx(1 / 0.033332)


@pytest.mark.real_data
def test_dog_root_attach_is_ignored_and_end_sites(data):
    m = read_deepmimic(real_path("motions", "deepmimic", "motions", "dog3d_trot.txt"))
    _, pos = m.fk()
    # The dog's root has AttachZ 50 in its file; DeepMimic zeroes root attachments, so must we.
    assert np.abs(pos[..., 2]).max() < 5.0
    names = m.skeleton.names
    tips = {names[j] for j in m.skeleton.end_site_parents}
    assert {"head", "left_finger", "right_finger", "left_toe", "right_toe", "tail1"} <= tips


@pytest.mark.real_data
def test_character_lookup(data, tmp_path):
    path = real_path("motions", "deepmimic", "motions", "humanoid3d_run.txt")
    assert find_character_file(path).name == "humanoid3d.txt"
    explicit = read_deepmimic(path, character="humanoid3d")
    assert explicit.skeleton.num_joints == 15
    renamed = tmp_path / "run.txt"
    renamed.write_text(path.read_text())
    with pytest.raises(MomaError, match="no DeepMimic character 'run'"):
        read_deepmimic(renamed)
    char = real_path("motions", "deepmimic", "characters", "humanoid3d.txt")
    assert read_deepmimic(renamed, character=char).num_frames == explicit.num_frames


# -- errors on synthetic files beside a real character ----------------------------------------------------


@pytest.fixture
def humanoid_dir(data, tmp_path):
    chars = tmp_path / "characters"
    chars.mkdir()
    src = real_path("motions", "deepmimic", "characters", "humanoid3d.txt")
    (chars / "humanoid3d.txt").write_text(src.read_text())
    motions = tmp_path / "motions"
    motions.mkdir()
    return motions


def _frame(n: int = 44) -> list[float]:
    f = [0.0] * n
    f[0], f[2], f[4] = 1 / 30, 0.9, 1.0
    for k in (8, 12, 16, 21, 25, 30, 35, 39):  # the spherical joints' w
        f[k] = 1.0
    return f


def test_json_error_has_line(humanoid_dir):
    p = humanoid_dir / "humanoid3d_bad.txt"
    p.write_text('{\n"Loop": "wrap",\n"Frames": [\n[1, 2,\n]\n}')
    with pytest.raises(ParseError) as info:
        read_deepmimic(p)
    assert info.value.line == 5 and info.value.path == str(p)


def test_wrong_frame_length_names_frame(humanoid_dir):
    p = humanoid_dir / "humanoid3d_short.txt"
    p.write_text(json.dumps({"Loop": "none", "Frames": [_frame(), _frame(), _frame(43)]}))
    with pytest.raises(ParseError, match="frame 2 has 43 values"):
        read_deepmimic(p)


def test_nan_and_no_frames_key(humanoid_dir):
    bad = _frame()
    bad[10] = float("nan")
    p = humanoid_dir / "humanoid3d_nan.txt"
    p.write_text(json.dumps({"Frames": [_frame(), bad]}))
    with pytest.raises(InvalidDataError, match="frame 1"):
        read_deepmimic(p)
    q = humanoid_dir / "humanoid3d_nokey.txt"
    q.write_text(json.dumps({"Loop": "wrap"}))
    with pytest.raises(ParseError, match="Frames"):
        read_deepmimic(q)


def test_synthetic_zero_pose_stands_on_ground(humanoid_dir):
    p = humanoid_dir / "humanoid3d_still.txt"
    p.write_text(json.dumps({"Frames": [_frame(), _frame()]}))
    m = read_deepmimic(p)
    assert m.fps == pytest.approx(30.0)
    _, pos = m.fk()
    # Zero pose: everything hangs straight; the ankles sit 0.9 - 0.421546 - 0.40987 above y = 0.
    np.testing.assert_allclose(pos[0, 5], [0, 0.9 - 0.421546 - 0.40987, 0.084887], atol=1e-9)
    # The rest pose's lowest point (the foot tip) is on the ground.
    r, rp = m.skeleton.rest_pose
    low = min(rp[:, 1].min(), m.skeleton.end_site_positions(r, rp)[:, 1].min())
    assert low == pytest.approx(0.0, abs=1e-12)
