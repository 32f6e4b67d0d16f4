"""The collision stage on the real skinned characters of ../shared/data (skipped without it)."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

import moma_rt
from moma_rt.runtime.collision import CollisionModel, optimize_collisions
from moma_rt.runtime.collision.guard import within_slack
from scipy.optimize import check_grad

from moma_rt.runtime.collision.optimizer import window_objective_at
from moma_rt.runtime.collision.parts import hand_groups
from moma_rt.runtime.metrics import mse

pytestmark = pytest.mark.real_data


@lru_cache(maxsize=None)
def _character(path: str):
    return moma_rt.load_character(path)


@lru_cache(maxsize=None)
def _motion(path: str, clip: str):
    return moma_rt.load_motion(path, clip=clip)


@lru_cache(maxsize=None)
def _model(path: str, hands: bool = False):
    c = _character(path)
    return CollisionModel(c, joint_groups=hand_groups(c.skeleton) if hands else None)


def _skinned(data: Path) -> list[Path]:
    files = sorted(p for p in (data / "characters").rglob("*") if p.suffix.lower() in (".glb", ".gltf"))
    return files


def _posed(character, motion, frames):
    wr, wp = motion.fk()
    return character.skin(wr[frames], wp[frames])


def test_rest_pose_of_every_skinned_character_has_no_penalised_collision(data):
    files = _skinned(data)
    assert len(files) >= 10
    raw_total = 0
    for path in files:
        c = _character(str(path))
        if not c.has_mesh:
            continue
        model = _model(str(path))
        assert model.colliding_pairs(c.vertices).shape[0] == 0, path.name
        # Not vacuous: the filter has real work on some rigs (touching parts, shared vertices).
        raw_total += model.rest_pairs.size
    assert raw_total > 0


def test_detection_matches_brute_force_on_real_frames(data):
    # CesiumMan: every face, real walk frames.
    path = str(data / "characters/khronos/CesiumMan.gltf")
    c = _character(path)
    m = _motion(path, "clip0")
    model = _model(path)
    x = _posed(c, m, [5, 20])
    for k in range(2):
        assert np.array_equal(model.colliding_pairs(x[k]), model.brute_force_pairs(x[k]))
    # Xbot (49k faces): the faces of the joints that collide in its walk, against all of each other.
    path = str(data / "characters/mixamo/Xbot.glb")
    c = _character(path)
    m = _motion(path, "walk")
    model = _model(path)
    x = _posed(c, m, [1])[0]
    fast = model.colliding_pairs(x)
    assert fast.shape[0] > 100
    joints = np.unique(model.face_joint[fast])
    subset = np.flatnonzero(np.isin(model.face_joint, joints))
    ref = model.brute_force_pairs(x, faces_subset=subset)
    assert np.array_equal(fast, ref)


def test_detected_pairs_agree_with_fcl(data):
    fcl = pytest.importorskip("fcl")
    path = str(data / "characters/mixamo/Xbot.glb")
    c = _character(path)
    model = _model(path)
    x = _posed(c, _motion(path, "walk"), [1])[0]
    cand, hit = model.detect(x)
    rng = np.random.default_rng(0)
    picks = np.concatenate([rng.choice(np.flatnonzero(hit), 40, replace=False),
                            rng.choice(np.flatnonzero(~hit), 40, replace=False)])

    def obj(tri):
        b = fcl.BVHModel()
        b.beginModel(3, 1)
        b.addSubModel(tri, np.array([[0, 1, 2]]))
        b.endModel()
        return fcl.CollisionObject(b)

    f = model.faces
    for i in picks:
        a, b = cand[i]
        got = fcl.collide(obj(x[f[a]]), obj(x[f[b]]), fcl.CollisionRequest(), fcl.CollisionResult()) > 0
        assert got == bool(hit[i])


@pytest.mark.parametrize("rel,clip,frame", [("mixamo/Xbot.glb", "walk", 1), ("mixamo/Soldier.glb", "Walk", 3),
                                            ("khronos/CesiumMan.gltf", "clip0", 13)])
def test_objective_gradient_central_differences(data, rel, clip, frame):
    # One frame with a history of two committed corrections: penalty, MSE, foot, velocity and acceleration.
    path = str(data / "characters" / rel)
    c = _character(path)
    m = _motion(path, clip)
    model = _model(path)
    history = np.random.default_rng(1).normal(0, 0.01, (2, c.skeleton.num_joints, 3))
    fun, n, pairs = window_objective_at(m, c, frame, model=model, history=history)
    assert pairs[0].shape[0] > 0
    rng = np.random.default_rng(2)
    x0 = rng.normal(0, 0.02, 3 * n)
    f0, g = fun(x0)
    eps = 1e-6
    num = np.array([(fun(x0 + eps * e)[0] - fun(x0 - eps * e)[0]) / (2 * eps) for e in np.eye(3 * n)])
    assert np.linalg.norm(num - g) / np.linalg.norm(num) < 1e-4


def test_window_objective_gradient_check_grad(data):
    # A window of three frames solved jointly: the temporal terms couple the frames' increments.
    path = str(data / "characters/mixamo/Xbot.glb")
    c = _character(path)
    m = _motion(path, "walk")
    history = np.random.default_rng(4).normal(0, 0.01, (1, c.skeleton.num_joints, 3))
    fun, n, pairs = window_objective_at(m, c, 1, 3, model=_model(path), history=history,
                                        velocity_weight=3.0, acceleration_weight=30.0)
    assert any(p is not None and p.shape[0] > 0 for p in pairs)
    x0 = np.random.default_rng(5).normal(0, 0.02, 9 * n)
    err = check_grad(lambda x: fun(x)[0], lambda x: fun(x)[1], x0, epsilon=1e-7)
    assert err / np.linalg.norm(fun(x0)[1]) < 1e-4
    # The temporal terms do couple the frames: moving frame 0 changes the gradient of frame 2.
    g = fun(x0)[1].reshape(3, -1)
    x1 = x0.copy()
    x1[:3] += 0.05
    assert not np.allclose(fun(x1)[1].reshape(3, -1)[2], g[2])


def test_vertex_objective_gradient(data):
    path = str(data / "characters/mixamo/Xbot.glb")
    c = _character(path)
    fun, n, pairs = window_objective_at(_motion(path, "walk"), c, 1, model=_model(path), method="vertex")
    rng = np.random.default_rng(3)
    x0 = rng.normal(0, 0.01, 3 * n)
    _, g = fun(x0)
    eps = 1e-6
    d = rng.normal(size=3 * n)
    num = (fun(x0 + eps * d)[0] - fun(x0 - eps * d)[0]) / (2 * eps)
    assert abs(num - g @ d) / abs(num) < 1e-4


def test_optimizer_removes_most_collisions_on_a_real_walk(data):
    path = str(data / "characters/mixamo/Xbot.glb")
    c = _character(path)
    m = _motion(path, "walk").slice(0, 6)
    model = _model(path, hands=True)
    # The default keeps the motion first (round 10: 26% of the FIE removed here at 1.4e-6 displacement)...
    out, rep = optimize_collisions(m, c, model=model)
    assert out.num_frames == 6 and out.skeleton is m.skeleton
    assert np.array_equal(out.root_positions, m.root_positions)
    assert rep.collisions_before.mean() > 50
    assert rep.fie_after.mean() < 0.9 * rep.fie_before.mean()
    assert mse(out, m, c.height()) < 1e-4
    # ... and round 9's stronger unit removes most of it (80%) at a larger move.
    strong, srep = optimize_collisions(m, c, model=model, penalty_scale=0.2)
    assert srep.fie_after.mean() < 0.5 * srep.fie_before.mean()
    assert mse(out, m, c.height()) < mse(strong, m, c.height()) < 1.5e-3
    # Joints that are not variable keep their input rotations (fingers, leaves).
    fingers = [j for j, n in enumerate(c.skeleton.names) if "Index" in n]
    assert np.allclose(out.rotations[:, fingers], m.rotations[:, fingers])
    vout, vrep = optimize_collisions(m, c, model=model, method="vertex", redetect=1)
    assert vrep.method == "vertex" and vout.rotations.shape == m.rotations.shape


def test_a_solve_that_makes_things_worse_is_undone(data):
    # RobotExpressive's rigid parts: an unchecked first solve here went from 12 colliding pairs to over 180.
    path = str(data / "characters/quaternius/RobotExpressive.glb")
    c = _character(path)
    m = _motion(path, "Dance").slice(0, 2)
    out, rep = optimize_collisions(m, c, model=_model(path), smooth_frames=0)
    # Exactly: a frame left as it was keeps the input's rotations to the bit.
    assert np.all(within_slack(rep.collisions_after, rep.collisions_before, rep.settings))


def test_feet_named_by_slot_keep_their_contacts_on_a_rig_of_node_names(data):
    """CesiumMan's joints are node0..node21: by name it has no feet, so until stop 13 the optimizer kept no
    foot contact there (P3: Xbot *agree* onto CesiumMan slid 6.2x). The Retargeter passes the rig's foot slots."""
    from moma_rt.canonical import canonical_rig
    from moma_rt.runtime import metrics
    from moma_rt.runtime.retargeter import build_collision_model, foot_joints, variable_joints

    path = str(data / "characters/khronos/CesiumMan.gltf")
    c = _character(path)
    rig = canonical_rig(c.skeleton, deform_joints=c)
    feet = foot_joints(rig)
    assert c.skeleton.foot_joints().size == 0 and feet.size == 2
    agree = _motion(str(data / "characters/mixamo/Xbot.glb"), "agree")
    base = moma_rt.Retargeter().retarget(agree, c, optimize=False).motion
    model = build_collision_model(c, rig)
    skate = metrics.foot_skate(base, feet=feet)
    # The stronger penalty of rounds 3-8 (penalty_scale 1) moves the legs most, so the control shows the slide.
    kept, _ = optimize_collisions(base, c, model=model, variable_joints=variable_joints(rig), foot_joints=feet,
                                  penalty_scale=1.0)
    by_name, _ = optimize_collisions(base, c, model=model, variable_joints=variable_joints(rig), penalty_scale=1.0)
    assert metrics.foot_skate(kept, feet=feet) <= 1.05 * skate
    assert metrics.foot_skate(by_name, feet=feet) > 1.5 * skate
    # The Retargeter passes them itself.
    served = moma_rt.Retargeter().retarget(agree, c).motion
    assert metrics.foot_skate(served, feet=feet) <= 1.05 * skate
    with pytest.raises(moma_rt.MomaError, match="foot_joints"):
        optimize_collisions(base.slice(0, 4), c, model=model, foot_joints=["no such joint"])


def test_smoothing_over_time_does_not_slide_a_planted_foot(data):
    """The Gaussian over time carried the legs' corrections into frames where the foot is planted (P3, round
    7 before the plant ramp: Fox *Run* onto CesiumMan 1.10x foot skate). The legs now come back to the input
    in planted frames over a smooth ramp: there, the leg joints keep the input's rotations."""
    from moma_rt.canonical import canonical_rig
    from moma_rt.runtime import metrics
    from moma_rt.runtime.collision.optimizer import planted_feet
    from moma_rt.runtime.retargeter import foot_joints, variable_joints

    path = str(data / "characters/khronos/CesiumMan.gltf")
    c = _character(path)
    rig = canonical_rig(c.skeleton, deform_joints=c)
    feet = foot_joints(rig)
    run = _motion(str(data / "characters/khronos/Fox.glb"), "Run")
    rt = moma_rt.Retargeter()
    base = rt.retarget(run, c, optimize=False).motion
    served = rt.retarget(run, c).motion
    assert not np.allclose(served.rotations, base.rotations)
    assert metrics.foot_skate(served, feet=feet) <= 1.02 * metrics.foot_skate(base, feet=feet)
    planted = planted_feet(base, c.skeleton.height(), 0.03, feet)
    variable = set(variable_joints(rig).tolist())
    checked = 0
    for f in feet.tolist():
        leg = [j for j in c.skeleton.ancestors(f) if j in variable]
        frames = np.flatnonzero(planted[:, f])
        assert leg and frames.size
        assert np.allclose(np.abs(np.sum(served.rotations[frames][:, leg] * base.rotations[frames][:, leg], -1)), 1.0)
        checked += frames.size
    assert checked >= 6


@pytest.mark.parametrize("method", ["face", "vertex"])
def test_the_stacked_window_is_its_frames_one_by_one(data, method):
    # batch.WindowBatch evaluates a window's frames at once; each frame's FramePose and PointSets are the
    # reference for its positions, penalty and gradients.
    from moma_rt.runtime.collision import OptimizerSettings
    from moma_rt.runtime.collision.batch import WindowBatch
    from moma_rt.runtime.collision.optimizer import _solver, resolve_variable_joints

    path = str(data / "characters/mixamo/Xbot.glb")
    c = _character(path)
    m = _motion(path, "walk")
    settings = OptimizerSettings(method=method)
    variable = resolve_variable_joints(c.skeleton, None)
    solver = _solver(m, c, m, settings, _model(path), variable, np.arange(0, 4))
    for k in range(4):
        solver.detect(k)
    frames = solver.prepare(np.arange(4))
    assert sum(f.plan is not None for f in frames) >= 2
    batch = WindowBatch(frames, solver.objective)
    rng = np.random.default_rng(7)
    x = rng.normal(0, 0.02, (4, variable.shape[0], 3))
    state = batch.forward(x)
    p = batch.joint_positions(state)
    g = rng.normal(size=p.shape)
    xi, t_pen = batch.penalty(state, 0.5)
    grad = batch.delta_gradient(state, batch.joint_torque_of(state, p, g) + t_pen)
    ref_xi = 0.0
    for i, f in enumerate(frames):
        st = f.pose.forward(x[i])
        pi, yj = f.joints.positions(st)
        assert np.allclose(pi, p[i], rtol=0, atol=1e-12)
        torque = f.joints.torque(st, yj, g[i])
        if f.plan is not None:
            xv, yv = f.verts.positions(st)
            v, gx = solver.objective.evaluate(f.plan, xv)
            ref_xi += 0.5 * v
            torque = torque + f.verts.torque(st, yv, 0.5 * gx)
        assert np.allclose(f.pose.delta_gradient(st, torque), grad[i], rtol=1e-10, atol=1e-12)
    assert ref_xi > 0 and np.isclose(xi, ref_xi, rtol=1e-12)
