import numpy as np
import pytest

from moma_rt import quat

rng = np.random.default_rng(0)


def random_quats(n):
    return quat.normalize(rng.normal(size=(n, 4)))


def test_mul_matches_matrix_product():
    a, b = random_quats(50), random_quats(50)
    np.testing.assert_allclose(quat.to_matrix(quat.mul(a, b)), quat.to_matrix(a) @ quat.to_matrix(b), atol=1e-12)


def test_rotate_matches_matrix():
    q, v = random_quats(50), rng.normal(size=(50, 3))
    np.testing.assert_allclose(quat.rotate(q, v), np.einsum("nij,nj->ni", quat.to_matrix(q), v), atol=1e-12)


def test_matrix_round_trip_covers_all_pivots():
    q = quat.standardize(random_quats(2000))
    q[:4] = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    np.testing.assert_allclose(quat.from_matrix(quat.to_matrix(q)), quat.standardize(q), atol=1e-10)


def test_inverse():
    q = random_quats(20)
    np.testing.assert_allclose(quat.mul(q, quat.conj(q)), quat.identity((20,)), atol=1e-12)


@pytest.mark.parametrize("order", ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"])
def test_euler_round_trip_every_order(order):
    q = random_quats(500)
    e = quat.to_euler(q, order)
    back = quat.from_euler(e, order)
    assert np.all(np.abs(np.abs(np.sum(back * q, axis=-1)) - 1) < 1e-9)


@pytest.mark.parametrize("order", ["XYZ", "ZXY", "ZYX", "YZX"])
def test_euler_gimbal_lock(order):
    e = np.array([[30.0, 90.0, 20.0], [10.0, -90.0, 40.0]])
    q = quat.from_euler(e, order, degrees=True)
    back = quat.from_euler(quat.to_euler(q, order, degrees=True), order, degrees=True)
    np.testing.assert_allclose(np.abs(np.sum(back * q, -1)), 1.0, atol=1e-9)


def test_euler_is_bvh_reading():
    # "Zrotation Xrotation Yrotation" means R = Rz Rx Ry.
    a = np.deg2rad([10.0, 20.0, 30.0])
    rz = quat.from_axis_angle(np.array([0, 0, 1.0]), a[0])
    rx = quat.from_axis_angle(np.array([1.0, 0, 0]), a[1])
    ry = quat.from_axis_angle(np.array([0, 1.0, 0]), a[2])
    np.testing.assert_allclose(quat.from_euler(a, "ZXY"), quat.mul(quat.mul(rz, rx), ry), atol=1e-12)


def test_rotvec_round_trip_and_small_angles():
    rv = rng.normal(size=(100, 3))
    rv /= np.maximum(1.0, np.linalg.norm(rv, axis=1, keepdims=True) / 3.0)
    rv[:3] = [[0, 0, 0], [1e-9, 0, 0], [0, 2e-7, 0]]
    np.testing.assert_allclose(quat.to_rotvec(quat.from_rotvec(rv)), rv, atol=1e-9)


def test_slerp_endpoints_and_midpoint():
    a, b = random_quats(10), random_quats(10)
    np.testing.assert_allclose(np.abs(np.sum(quat.slerp(a, b, 0.0) * a, -1)), 1, atol=1e-9)
    np.testing.assert_allclose(np.abs(np.sum(quat.slerp(a, b, 1.0) * b, -1)), 1, atol=1e-9)
    m = quat.slerp(a, b, 0.5)
    np.testing.assert_allclose(quat.angle(quat.mul(quat.conj(a), m)), quat.angle(quat.mul(quat.conj(m), b)),
                               atol=1e-9)


def test_between_and_opposite():
    u = rng.normal(size=(30, 3))
    v = rng.normal(size=(30, 3))
    v[0] = -u[0]
    q = quat.between(u, v)
    out = quat.rotate(q, u / np.linalg.norm(u, axis=1, keepdims=True))
    np.testing.assert_allclose(out, v / np.linalg.norm(v, axis=1, keepdims=True), atol=1e-9)


def test_align_frames():
    r = random_quats(20)
    p, s = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    q = quat.align_frames(p, s, quat.rotate(r, p), quat.rotate(r, s))
    np.testing.assert_allclose(np.abs(np.sum(q * r, -1)), 1.0, atol=1e-9)


def test_xyzw_conversion():
    q = random_quats(5)
    np.testing.assert_array_equal(quat.from_xyzw(quat.to_xyzw(q)), q)


def test_continuous_removes_sign_jumps_and_keeps_rotations():
    # A slow turn about Y (T, J=2, 4) with random signs per frame and joint.
    angles = np.linspace(0.0, 5.0, 40)
    track = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), angles)
    q = np.stack([track, quat.conj(track)], axis=1)
    signs = rng.choice([-1.0, 1.0], size=q.shape[:2])
    signs[0] = 1.0
    flipped = q * signs[..., None]
    out = quat.continuous(flipped)
    assert np.all(np.sum(out[1:] * out[:-1], axis=-1) > 0)  # no sign jump between consecutive frames
    np.testing.assert_allclose(out, q, atol=1e-12)  # the first frame's sign kept, the rest follow it
    np.testing.assert_array_equal(quat.continuity_signs(flipped), signs)
    # Same rotations: every frame is +-1 times its input.
    np.testing.assert_allclose(np.abs(np.sum(out * flipped, axis=-1)), 1.0, atol=1e-12)


def test_continuous_on_short_tracks():
    one = random_quats(1)[None]  # (1, 1, 4)
    np.testing.assert_array_equal(quat.continuous(one), one)
    assert quat.continuous(np.zeros((0, 3, 4))).shape == (0, 3, 4)
    assert quat.continuity_signs(np.zeros((0, 3, 4))).shape == (0, 3)


def test_vector_helpers_match_numpy():
    from moma_rt import vectors

    a, b = rng.normal(size=(7, 5, 3)), rng.normal(size=(5, 3))
    np.testing.assert_allclose(vectors.cross(a, b), np.cross(a, b), atol=1e-12)
    np.testing.assert_allclose(vectors.dot(a, b), np.sum(a * b, axis=-1), atol=1e-12)
    u = vectors.unit(a)
    np.testing.assert_allclose(np.linalg.norm(u, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(vectors.unit(np.zeros((2, 3))), np.zeros((2, 3)))
