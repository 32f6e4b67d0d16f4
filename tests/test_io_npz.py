"""The lossless NPZ motion format: exact round trips and clear errors on bad files."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest

from moma_rt import InvalidDataError, MomaError, Motion, ParseError, Skeleton, UnsupportedFormatError, quat
from moma_rt.io import load_motion, save_motion
from moma_rt.io.bvh import read_bvh
from moma_rt.io.npz import load_npz_motion, save_npz_motion

from conftest import real_path


def assert_same(a: Motion, b: Motion) -> None:
    sa, sb = a.skeleton, b.skeleton
    assert sa.names == sb.names
    for key in ("parents", "rest_offsets", "rest_rotations", "end_site_parents", "end_site_offsets"):
        assert np.array_equal(getattr(sa, key), getattr(sb, key)), key
    assert np.array_equal(a.rotations, b.rotations)
    assert np.array_equal(a.root_positions, b.root_positions)
    assert (a.translations is None) == (b.translations is None)
    if a.translations is not None:
        assert np.array_equal(a.translations, b.translations)
    assert a.fps == b.fps and a.name == b.name


def synthetic(translations: bool = False) -> Motion:
    rng = np.random.default_rng(7)
    sk = Skeleton(("hips", "spine", "hand ü"), [-1, 0, 1], rng.normal(size=(3, 3)),
                  quat.normalize(rng.normal(size=(3, 4))), [2], [[0, 0.1, 0]])
    tr = rng.normal(size=(6, 3, 3)) if translations else None
    return Motion(sk, quat.normalize(rng.normal(size=(6, 3, 4))), rng.normal(size=(6, 3)), 29.97, tr, "walk ü")


@pytest.mark.parametrize("translations", [False, True])
def test_synthetic_round_trip_is_exact(tmp_path, translations):
    m = synthetic(translations)
    p = tmp_path / "m.npz"
    save_npz_motion(m, p)
    assert_same(m, load_npz_motion(p))
    assert [f.name for f in tmp_path.iterdir()] == ["m.npz"]  # nothing left beside it


@pytest.mark.real_data
def test_real_bvh_round_trip_is_exact(data, tmp_path):
    for parts in (("motions", "bandai-1", "data", "dataset-1_dance-short_normal_001.bvh"),
                  ("motions", "cmu", "01_01.bvh")):
        m = read_bvh(real_path(*parts))
        p = tmp_path / "clip.npz"
        save_motion(m, p)
        back = load_motion(p)
        assert_same(m, back)
        np.testing.assert_array_equal(back.fk()[1], m.fk()[1])


def _saved(tmp_path, **changes):
    """Save a good file, then rewrite it with some keys changed (None deletes the key)."""
    p = tmp_path / "m.npz"
    save_npz_motion(synthetic(), p)
    with np.load(p) as f:
        arrays = {k: f[k] for k in f.files}
    for k, v in changes.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    bad = tmp_path / "bad.npz"
    with open(bad, "wb") as f:
        np.savez(f, **arrays)
    return bad


def test_missing_key(tmp_path):
    with pytest.raises(ParseError, match="missing key 'rotations'") as info:
        load_npz_motion(_saved(tmp_path, rotations=None))
    assert info.value.path.endswith("bad.npz")


def test_wrong_shape(tmp_path):
    with pytest.raises(ParseError, match="root_positions"):
        load_npz_motion(_saved(tmp_path, root_positions=np.zeros((5, 3))))


def test_nan(tmp_path):
    rot = quat.normalize(np.random.default_rng(0).normal(size=(6, 3, 4)))
    rot[2, 1, 0] = np.nan
    with pytest.raises(InvalidDataError, match="NaN"):
        load_npz_motion(_saved(tmp_path, rotations=rot))


def test_not_ours_and_newer_version(tmp_path):
    with pytest.raises(UnsupportedFormatError, match="not a moma-rt"):
        load_npz_motion(_saved(tmp_path, moma_rt_npz=None))
    with pytest.raises(UnsupportedFormatError, match="version 2"):
        load_npz_motion(_saved(tmp_path, moma_rt_npz=np.array(2)))


def test_invalid_skeleton_is_named(tmp_path):
    with pytest.raises(InvalidDataError) as info:
        load_npz_motion(_saved(tmp_path, parents=np.array([-1, 2, 0])))
    assert info.value.path.endswith("bad.npz")


def test_corrupt_and_garbage_files(tmp_path):
    p = tmp_path / "m.npz"
    save_npz_motion(synthetic(), p)
    raw = p.read_bytes()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ParseError) as info:
        load_npz_motion(cut)
    assert info.value.path == str(cut)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"this is not a zip file at all")
    with pytest.raises(ParseError):
        load_npz_motion(junk)
    # A member whose bytes are damaged inside an intact zip directory.
    flipped = bytearray(raw)
    with zipfile.ZipFile(p) as z:
        info_rot = z.getinfo("rotations.npy")
    start = info_rot.header_offset + 30 + len(info_rot.filename) + 200
    flipped[start:start + 64] = b"\xff" * 64
    damaged = tmp_path / "damaged.npz"
    damaged.write_bytes(bytes(flipped))
    with pytest.raises(MomaError):
        load_npz_motion(damaged)


def test_pickled_object_array_is_refused(tmp_path):
    with pytest.raises(ParseError, match="pickle"):
        load_npz_motion(_saved(tmp_path, names=np.array(["a", 1, None], dtype=object)))
