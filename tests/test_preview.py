"""Contact sheets: the z-buffer rasterizer, the front view, red colliding faces, and ``moma-rt preview``."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from moma_rt import quat
from moma_rt.cli import main as moma_rt_main
from moma_rt.motion import Motion
from moma_rt import preview

pytest.importorskip("matplotlib")


def _read_png(path):
    import matplotlib.image as mpimg

    return mpimg.imread(str(path))[..., :3]


def _red(img) -> np.ndarray:
    """Red or red-tinted pixels (the grey skin and white background have r = g = b roughly)."""
    return img[..., 0] - np.maximum(img[..., 1], img[..., 2]) > 0.25


# ---------------------------------------------------------------------------------------------------------
# Rasterizer

def test_a_triangle_covers_its_area_in_either_winding():
    pts = np.array([[2.0, 2.0, 0.0], [42.0, 2.0, 0.0], [2.0, 32.0, 0.0]])
    for faces in (np.array([[0, 1, 2]]), np.array([[0, 2, 1]])):
        fbuf, _ = preview.rasterize(pts, faces, 50, 40)
        assert abs(np.count_nonzero(fbuf == 0) - 0.5 * 40 * 30) < 40
        assert fbuf[5, 5] == 0 and fbuf[35, 45] == -1


def test_the_nearest_face_wins_whatever_the_order():
    square = np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 20.0], [0.0, 20.0]])
    near = np.concatenate([square, np.full((4, 1), 1.0)], axis=1)
    far = np.concatenate([square + 5.0, np.full((4, 1), -1.0)], axis=1)
    pts = np.concatenate([far, near])
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    for order in (faces, faces[::-1]):
        fbuf, zbuf = preview.rasterize(pts, order, 30, 30)
        ids = np.flatnonzero((order == 4).any(axis=1) | (order == 5).any(axis=1))  # the near square's faces
        assert np.isin(fbuf[10, 10], ids) and zbuf[10, 10] == 1.0
        assert np.isin(fbuf[22, 22], np.setdiff1d(np.arange(4), ids)) and zbuf[22, 22] == -1.0


def test_big_meshes_rasterize_in_chunks_with_the_same_result(monkeypatch):
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform(0, 64, size=(300, 2)), rng.normal(size=(300, 1))], axis=1)
    faces = rng.integers(0, 300, size=(400, 3))
    whole, _ = preview.rasterize(pts, faces, 64, 64)
    monkeypatch.setattr(preview, "_CANDIDATES_PER_CHUNK", 500)
    chunked, _ = preview.rasterize(pts, faces, 64, 64)
    assert np.array_equal(whole, chunked) and np.count_nonzero(whole >= 0) > 1000


def test_colliding_faces_are_red_even_when_hidden():
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    front = np.concatenate([square, np.full((4, 1), 1.0)], axis=1)
    back = np.concatenate([square * 0.5 + 0.25, np.full((4, 1), -1.0)], axis=1)
    verts = np.concatenate([front, back])
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    extent = (-0.1, 1.1, -0.1, 1.1)
    plain = preview.render_mesh(verts, faces, extent, 0.01, np.zeros(4, dtype=bool))
    assert not _red(plain).any()
    hidden = preview.render_mesh(verts, faces, extent, 0.01, np.array([False, False, True, True]))
    red = _red(hidden)
    assert red[60, 60] and not red[10, 10]  # the hidden square shows through the front one, only there
    assert abs(red.mean() - 0.25 / 1.44) < 0.02  # the back square: 0.5 x 0.5 of a 1.2 x 1.2 image


def test_pick_frames():
    assert preview.pick_frames(100, 4).tolist() == [20, 40, 59, 79]
    assert preview.pick_frames(3, 10).tolist() == [0, 1, 2]
    assert preview.pick_frames(30, [0, 29]).tolist() == [0, 29]
    with pytest.raises(Exception, match="frames must lie"):
        preview.pick_frames(30, [30])


# ---------------------------------------------------------------------------------------------------------
# Views and sheets on real characters

def _turned(motion: Motion, angle: float) -> Motion:
    """The clip turned about +Y (root rotation and position)."""
    q = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), angle)
    rot = motion.rotations.copy()
    rot[:, 0] = quat.mul(q, rot[:, 0])
    return Motion(motion.skeleton, rot, quat.rotate(np.broadcast_to(q, motion.root_positions.shape[:-1] + (4,)),
                                                    motion.root_positions), motion.fps, motion.translations)


def test_the_view_faces_the_character(data):
    from moma_rt.io import load_character

    warnings.simplefilter("ignore", UserWarning)
    xbot = load_character(data / "characters/mixamo/Xbot.glb")
    rest = Motion.rest(xbot.skeleton, 2)
    assert abs(preview._yaw_angle(rest, np.array([0, 1]))) < 1e-3  # Mixamo faces +Z
    assert abs(preview._yaw_angle(_turned(rest, 1.0), np.array([0, 1])) - 1.0) < 1e-3
    cesium = load_character(data / "characters/khronos/CesiumMan.gltf")
    assert abs(abs(preview._yaw_angle(Motion.rest(cesium.skeleton, 1), np.array([0]))) - np.pi / 2) < 0.05
    # In the view the character's left (+X at rest) is on the image's right, and a turned clip is turned back.
    left = xbot.skeleton.index("mixamorig:LeftHand")
    right = xbot.skeleton.index("mixamorig:RightHand")
    for angle in (0.0, 2.0, -2.5):
        m = _turned(rest, angle)
        p = m.fk()[1][0]
        view = preview._to_view(p, preview._yaw_angle(m, np.array([0])))
        assert view[left, 0] - view[right, 0] > 1.0  # the arms span more than a metre
        assert abs(view[left, 2] - view[right, 2]) < 0.05


def test_contact_sheet_of_a_colliding_clip_on_xbot(data, tmp_path):
    from moma_rt.baseline import retarget_copy
    from moma_rt.io import load_character, load_motion

    warnings.simplefilter("ignore", UserWarning)
    xbot = load_character(data / "characters/mixamo/Xbot.glb")
    src = load_motion(data / "motions/bandai-1/data/dataset-1_bow_happy_001.bvh").resample(30).slice(40, 70)
    copied = retarget_copy(src, xbot)
    still = Motion.rest(xbot.skeleton, copied.num_frames, copied.fps)
    info = preview.render_contact_sheet(tmp_path / "sheet.png", xbot, {"copy": copied, "rest": still},
                                        source=src, frames=3, panel_pixels=200)
    assert len(info["frames"]) == 3
    assert sum(info["collisions"]["copy"]) > 0 and sum(info["collisions"]["rest"]) == 0
    img = _read_png(tmp_path / "sheet.png")
    h = img.shape[0]
    # Three rows: skeleton, copy (red), rest (no red).
    assert _red(img[h // 3: 2 * h // 3]).sum() > 20
    assert _red(img[2 * h // 3:]).sum() == 0


def test_preview_command_on_a_retargeted_glb(data, tmp_path, capsys):
    from moma_rt import Retargeter

    warnings.simplefilter("ignore", UserWarning)
    source = data / "motions/bandai-1/data/dataset-1_bow_happy_001.bvh"
    target = data / "characters/khronos/CesiumMan.gltf"
    result = Retargeter().retarget(source, target, method="copy", optimize=True,
                                   optimizer_options={"max_iter": 3})
    glb = result.save(tmp_path / "bow.glb")
    png = tmp_path / "bow.png"
    rc = moma_rt_main(["preview", str(glb), "--png", str(png), "--source", str(source), "--method", "copy",
                       "--frames", "10,60"])
    assert rc == 0, capsys.readouterr().err
    assert "without optimization" in capsys.readouterr().out
    assert png.read_bytes()[:4] == b"\x89PNG"
    bvh = result.save(tmp_path / "bow.bvh")
    assert moma_rt_main(["preview", str(bvh), "--png", str(tmp_path / "x.png")]) == 1
    assert "--target" in capsys.readouterr().err
    assert moma_rt_main(["preview", str(bvh), "--png", str(tmp_path / "y.png"), "--target", str(target)]) == 0
