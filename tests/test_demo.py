"""The generated demo character and walk: shapes, skinning, the walk itself, and a GLB round trip."""

from __future__ import annotations

import numpy as np
import pygltflib
import pytest
import trimesh

from moma_rt import quat
from moma_rt.demo import _capsule_table, demo_character, demo_motion
from moma_rt.io.gltf import list_gltf_clips, read_gltf_character, read_gltf_motion
from moma_rt.io.gltf_write import write_glb

EXPECTED_NAMES = (
    ["Hips", "Spine", "Spine1", "Spine2", "Neck", "Head", "HeadTop_End"]
    + [f"{s}{n}" for s in ("Left", "Right")
       for n in ("Shoulder", "Arm", "ForeArm", "Hand", "HandIndex1", "HandIndex2")]
    + [f"{s}{n}" for s in ("Left", "Right") for n in ("UpLeg", "Leg", "Foot", "ToeBase", "Toe_End")]
)


def test_character_shapes_and_rest_pose():
    c = demo_character()
    sk = c.skeleton
    assert sorted(sk.names) == sorted(EXPECTED_NAMES) and sk.names[0] == "Hips"
    assert 4000 <= c.num_faces <= 10000
    assert c.vertices.shape == (c.num_vertices, 3) and c.faces.shape == (c.num_faces, 3)
    assert c.skin_joints.shape == c.skin_weights.shape == (c.num_vertices, 2)
    assert c.height() == pytest.approx(1.75, abs=0.03)
    np.testing.assert_allclose(c.skin_weights.sum(axis=1), 1.0)
    rr, rp = sk.rest_pose
    idx = sk.index
    # Y up, facing +Z, left on +X, T-pose: hands level with the shoulders.
    assert rp[idx("Head"), 1] > rp[idx("Hips"), 1] > rp[idx("LeftFoot"), 1]
    assert rp[idx("LeftToe_End"), 2] > rp[idx("LeftFoot"), 2]
    assert rp[idx("LeftHand"), 0] > 0.5 > -0.5 > rp[idx("RightHand"), 0]
    assert rp[idx("LeftHand"), 1] == pytest.approx(rp[idx("LeftArm"), 1])
    # Every joint with a bone drives some vertices; end joints drive none.
    counts = np.bincount(c.dominant_joints(), minlength=sk.num_joints)
    for end in ("HeadTop_End", "LeftToe_End", "RightToe_End"):
        assert counts[idx(end)] == 0
    assert np.all(counts[[idx(n) for n in ("Hips", "LeftForeArm", "RightLeg", "Head", "LeftHandIndex2")]] > 0)
    # Faces point outward: the mesh (a union of closed capsules) has a positive signed volume.
    tri = c.vertices[c.faces]
    volume = np.einsum("fi,fi->f", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
    assert volume > 0.02


def test_deterministic():
    a, b = demo_motion(2.0, 30), demo_motion(2.0, 30)
    np.testing.assert_array_equal(a.rotations, b.rotations)
    np.testing.assert_array_equal(a.root_positions, b.root_positions)
    demo_character.cache_clear()
    c = demo_character()
    np.testing.assert_array_equal(c.vertices, demo_character().vertices)


def test_motion_walks_and_skins():
    c = demo_character()
    m = demo_motion(4.0, 30)
    assert m.num_frames == 120 and m.fps == 30 and m.skeleton is c.skeleton
    wr, wp = m.fk()
    verts = c.skin(wr, wp)
    assert verts.shape == (120, c.num_vertices, 3) and np.all(np.isfinite(verts))
    idx = c.skeleton.index
    for foot in ("LeftFoot", "RightFoot"):
        y = wp[:, idx(foot), 1]
        assert np.ptp(y) > 0.1  # the feet lift
        assert np.ptp(wp[:, idx(foot), 2]) > 3.0  # and travel forward with the body
    # Feet alternate: the left is ahead when the right is behind.
    ahead = wp[:, idx("LeftFoot"), 2] - wp[:, idx("RightFoot"), 2]
    assert ahead.max() > 0.3 and ahead.min() < -0.3
    assert verts[..., 1].min() > -0.05  # stays roughly on the ground


def _inside_torso_counts(c, m) -> np.ndarray:
    """Per frame, how many forearm/hand vertices lie inside the posed torso capsules."""
    sk = c.skeleton
    wr, wp = m.fk()
    rr, rp = sk.rest_pose
    verts = c.skin(wr, wp)
    arm_joints = [sk.index(f"{s}{n}") for s in ("Left", "Right") for n in ("ForeArm", "Hand", "HandIndex1")]
    arm = np.isin(c.dominant_joints(), arm_joints)
    pts = verts[:, arm]
    counts = np.zeros(m.num_frames, dtype=int)
    for joint, a, b, r0, r1, *_ in _capsule_table():
        if joint not in ("Hips", "Spine", "Spine1", "Spine2"):
            continue
        j = sk.index(joint)
        rot = quat.to_matrix(quat.mul(wr[:, j], quat.conj(rr[j])))
        pa = np.einsum("tij,j->ti", rot, a - rp[j]) + wp[:, j]
        pb = np.einsum("tij,j->ti", rot, b - rp[j]) + wp[:, j]
        ab = pb - pa
        t = np.clip(np.einsum("tvi,ti->tv", pts - pa[:, None], ab) / np.sum(ab * ab, axis=1)[:, None], 0, 1)
        dist = np.linalg.norm(pts - (pa[:, None] + t[..., None] * ab[:, None]), axis=-1)
        counts += np.sum(dist < r0 + (r1 - r0) * t - 0.005, axis=1)
    return counts


def test_arms_pass_into_torso_at_swing_extremes():
    from moma_rt.motion import Motion
    c = demo_character()
    m = demo_motion(2.0, 30)
    counts = _inside_torso_counts(c, m)
    assert _inside_torso_counts(c, Motion.rest(c.skeleton, 1))[0] == 0
    hit = counts > 0
    assert 0.1 < hit.mean() < 0.6, counts
    # The hits come at the front of the swing: the right arm at a quarter cycle, the left at three quarters.
    assert hit[7] and hit[22] and not hit[0] and not hit[15]


def test_demo_round_trips_through_glb(tmp_path):
    c = demo_character()
    m = demo_motion(2.0, 30)
    out = tmp_path / "demo.glb"
    write_glb(c, m, out)
    assert list_gltf_clips(out) == ["demo_walk"]
    assert len(pygltflib.GLTF2().load(str(out)).nodes) == c.skeleton.num_joints + 1
    scene = trimesh.load(str(out), force="scene")
    assert sum(len(g.faces) for g in scene.geometry.values()) == c.num_faces
    c2 = read_gltf_character(out)
    m2 = read_gltf_motion(out)
    assert c2.skeleton.names == c.skeleton.names and m2.fps == 30 and m2.num_frames == m.num_frames
    h = c.height()
    np.testing.assert_allclose(c2.vertices, c.vertices, atol=1e-6 * h)
    wr, wp = m.fk()
    wr2, wp2 = m2.fk()
    np.testing.assert_allclose(wp2, wp, atol=1e-5 * h)
    np.testing.assert_allclose(c2.skin(wr2, wp2), c.skin(wr, wp), atol=1e-5 * h)
