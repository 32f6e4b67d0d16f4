"""FK and LBS under rotation increments, and their exact gradients (synthetic chain)."""

from __future__ import annotations

import numpy as np
import pytest

from moma_rt import quat
from moma_rt.runtime.collision.kinematics import FramePose, exp_and_right_jacobian
from moma_rt.runtime.collision.synthetic import bend_motion, capsule_chain


@pytest.fixture(scope="module")
def setup():
    ch = capsule_chain()
    m = bend_motion(ch, [40.0])
    rng = np.random.default_rng(1)
    rot = quat.normalize(m.rotations[0] + rng.normal(0, 0.1, m.rotations[0].shape))
    return ch, rot, m.root_positions[0]


def test_exp_and_right_jacobian():
    rng = np.random.default_rng(0)
    delta = np.concatenate([rng.normal(0, 0.7, (5, 3)), np.full((1, 3), 1e-9)])
    rot, jac = exp_and_right_jacobian(delta)
    ref = quat.to_matrix(quat.from_rotvec(delta))
    assert np.allclose(rot, ref, atol=1e-12)
    # exp(d + e) ~= exp(d) exp(J_r e)
    e = rng.normal(0, 1e-6, (6, 3))
    lhs = quat.to_matrix(quat.from_rotvec(delta + e))
    rhs = rot @ quat.to_matrix(quat.from_rotvec(np.einsum("nij,nj->ni", jac, e)))
    assert np.abs(lhs - rhs).max() < 1e-10


@pytest.mark.parametrize("variable", [[0, 1, 2, 3, 4], [1, 3], [2]])
def test_points_match_fk_and_skin(setup, variable):
    ch, rot, root = setup
    scale = 0.5
    pose = FramePose(ch.skeleton, rot, root, None, np.array(variable), scale)
    rr, rp = ch.skeleton.rest_pose
    verts = pose.vertex_points(ch, np.arange(ch.num_vertices))
    joints = pose.joint_points()
    delta = np.random.default_rng(2).normal(0, 0.4, (len(variable), 3))
    state = pose.forward(delta)
    wr, wp = ch.skeleton.fk(pose.rotations_with(delta), root)
    assert np.allclose(verts.positions(state)[0], ch.skin(wr, wp) * scale, atol=1e-12)
    assert np.allclose(joints.positions(state)[0], wp * scale, atol=1e-12)
    rot_all, pos_all = pose.all_joints(state)
    assert np.allclose(rot_all, quat.to_matrix(wr), atol=1e-12)
    assert np.allclose(pos_all, wp * scale, atol=1e-12)


def test_torque_gradient_matches_central_differences(setup):
    ch, rot, root = setup
    variable = np.array([0, 1, 2, 3, 4])
    scale = 0.5
    pose = FramePose(ch.skeleton, rot, root, None, variable, scale)
    rr, rp = ch.skeleton.rest_pose
    verts = pose.vertex_points(ch, np.arange(ch.num_vertices))
    joints = pose.joint_points()
    rng = np.random.default_rng(3)
    gv = rng.normal(size=(ch.num_vertices, 3))
    gj = rng.normal(size=(ch.skeleton.num_joints, 3))

    def f(d):
        st = pose.forward(d.reshape(-1, 3))
        x, yv = verts.positions(st)
        p, yj = joints.positions(st)
        grad = pose.delta_gradient(st, verts.torque(st, yv, gv) + joints.torque(st, yj, gj))
        return float(np.sum(x * gv) + np.sum(p * gj)), grad.ravel()

    d0 = rng.normal(0, 0.5, 15)
    _, g = f(d0)
    eps = 1e-6
    num = np.array([(f(d0 + eps * e)[0] - f(d0 - eps * e)[0]) / (2 * eps) for e in np.eye(15)])
    assert np.linalg.norm(num - g) / np.linalg.norm(num) < 1e-7
