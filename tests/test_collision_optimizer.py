"""The optimizer's contract on a generated character: it removes collisions, keeps what it must, refuses bad input."""

from __future__ import annotations

import numpy as np
import pytest

from moma_rt.errors import InvalidDataError
from moma_rt.runtime import optimize_collisions as lazy_entry
from moma_rt.runtime.collision import CollisionModel, optimize_collisions
from moma_rt.runtime.collision.guard import within_slack
from moma_rt.runtime.collision.synthetic import bend_motion, capsule_chain
from moma_rt.runtime.metrics import mse

# The capsule chain bent into itself collides deeply (FIE 10-18%); the default unit (penalty_scale 0.001,
# calibrated on P3's real characters, docs/collision.md round 10) keeps the motion first and leaves most of
# it, so the tests of what the solver can do run at round 9's stronger unit.
DEEP = 0.2


@pytest.fixture(scope="module")
def chain():
    return capsule_chain(num_bones=6, rings_per_bone=8, ring_vertices=16)


def test_lazy_runtime_entry_point_is_the_optimizer():
    assert lazy_entry is optimize_collisions


def test_bent_chain_collisions_are_mostly_removed(chain):
    m = bend_motion(chain, np.linspace(58, 72, 6))
    out, rep = optimize_collisions(m, chain, penalty_scale=DEEP)
    assert rep.collisions_before.min() > 0
    assert rep.fie_after.mean() < 0.35 * rep.fie_before.mean()
    assert out.num_frames == m.num_frames and np.array_equal(out.root_positions, m.root_positions)
    assert rep.ms_per_frame.shape == (6,) and np.all(rep.detections >= 1) and np.all(rep.iterations > 0)
    assert mse(out, m) > 0
    s = rep.summary()
    assert s["fie_after"] < s["fie_before"] and s["frames"] == 6


def test_frames_without_collisions_are_left_alone(chain):
    m = bend_motion(chain, [0.0, 5.0, 10.0])
    out, rep = optimize_collisions(m, chain)
    assert np.array_equal(out.rotations, m.rotations)
    assert np.all(rep.iterations == 0) and np.all(rep.collisions_after == 0)


def test_deterministic(chain):
    m = bend_motion(chain, [60.0, 65.0])
    a, _ = optimize_collisions(m, chain)
    b, _ = optimize_collisions(m, chain)
    assert np.array_equal(a.rotations, b.rotations)


def test_only_variable_joints_move(chain):
    m = bend_motion(chain, [65.0])
    out, _ = optimize_collisions(m, chain, variable_joints=["j2", 3])
    moved = np.any(np.abs(out.rotations[0] - m.rotations[0]) > 0, axis=-1)
    assert moved.tolist() == [False, False, True, True, False, False, False]


def test_vertex_variant_and_literal_pair_set(chain):
    m = bend_motion(chain, [60.0, 65.0])
    model = CollisionModel(chain)
    out, rep = optimize_collisions(m, chain, method="vertex", model=model)
    assert rep.method == "vertex" and rep.fie_after.mean() < rep.fie_before.mean()
    out, rep = optimize_collisions(m, chain, pair_set="colliding", model=model)
    assert rep.fie_after.mean() < rep.fie_before.mean()


def test_bad_arguments(chain):
    m = bend_motion(chain, [60.0])
    with pytest.raises(InvalidDataError):
        optimize_collisions(m, chain, lam=1.0)
    with pytest.raises(InvalidDataError):
        optimize_collisions(m, chain, method="magic")
    with pytest.raises(InvalidDataError):
        optimize_collisions(m, chain, reference=bend_motion(chain, [1.0, 2.0]))
    with pytest.raises(InvalidDataError):
        optimize_collisions(m, chain, pair_set="all")
    from moma_rt.character import Character
    with pytest.raises(InvalidDataError):
        optimize_collisions(m, Character(chain.skeleton))


def test_no_variable_joints_leaves_the_motion_as_it_is(chain):
    m = bend_motion(chain, [65.0, 66.0])
    out, rep = optimize_collisions(m, chain, variable_joints=[])
    assert np.array_equal(out.rotations, m.rotations)
    assert np.array_equal(rep.collisions_after, rep.collisions_before) and rep.collisions_before.min() > 0
    with pytest.raises(InvalidDataError):
        optimize_collisions(m, chain, variable_joints=["no_such_joint"])
    with pytest.raises(InvalidDataError):
        optimize_collisions(m, chain, variable_joints=[99])


def test_one_settings_object_owns_lambda(chain):
    from moma_rt.runtime.collision import DEFAULT_LAMBDA, OptimizerSettings
    from moma_rt.runtime.collision.settings import UNIT_WITHOUT_SOURCE

    m = bend_motion(chain, [60.0, 65.0])
    _, rep = optimize_collisions(m, chain, lam=0.4)
    assert rep.lam == 0.4 and rep.settings.lam == 0.4 and rep.summary()["lam"] == 0.4
    assert rep.summary()["penalty_scale"] == UNIT_WITHOUT_SOURCE  # no source: no budget, round 10's unit
    _, rep = optimize_collisions(m, chain, settings=OptimizerSettings(lam=0.3), window=4, overlap=1)
    assert rep.lam == 0.3 and rep.settings.window == 4
    assert OptimizerSettings().lam == DEFAULT_LAMBDA
    for bad in (dict(lam=0.0), dict(window=0), dict(overlap=8), dict(sigma=-1.0), dict(no_such=1)):
        with pytest.raises(InvalidDataError):
            optimize_collisions(m, chain, **bad)


def test_penalty_scale_weighs_only_the_penalty(chain):
    # The objective is lam * s * xi / F + (1 - lam) * (position terms): linear in s, the rest unchanged.
    from moma_rt.runtime.collision.optimizer import window_objective_at

    m = bend_motion(chain, [60.0, 65.0])
    x = np.random.default_rng(0).normal(0.0, 0.05, 3 * (chain.skeleton.num_joints - 1))
    funs = {s: window_objective_at(m, chain, 1, penalty_scale=s)[0] for s in (0.5, 1.0, 2.0)}
    (f05, g05), (f1, g1), (f2, g2) = (funs[s](x) for s in (0.5, 1.0, 2.0))
    penalty, grad_penalty = f2 - f1, g2 - g1
    assert penalty > 0 and np.linalg.norm(grad_penalty) > 0
    assert np.isclose(f05, f1 - 0.5 * penalty, rtol=1e-9)
    assert np.allclose(g05, g1 - 0.5 * grad_penalty, rtol=1e-7, atol=1e-12)
    for bad in (0.0, -1.0):
        with pytest.raises(InvalidDataError):
            optimize_collisions(m, chain, penalty_scale=bad)


def test_a_smaller_penalty_scale_keeps_the_motion_closer(chain):
    # Less weight on the penalty: the solver stops nearer the reference (and still removes collisions).
    m = bend_motion(chain, [62.0, 64.0, 66.0, 68.0])
    out_hi, rep_hi = optimize_collisions(m, chain, penalty_scale=1.0)
    out_lo, rep_lo = optimize_collisions(m, chain, penalty_scale=0.05)
    h = chain.height()
    assert mse(out_lo, m, h) < mse(out_hi, m, h)
    assert rep_lo.collisions_after.sum() < rep_lo.collisions_before.sum()


def test_pair_tolerance_share_stops_a_window_after_its_first_solve(chain):
    # With a share of half the frame's first count, the second solve of each window is skipped.
    m = bend_motion(chain, [62.0, 64.0, 66.0, 68.0])
    _, full = optimize_collisions(m, chain, pair_tolerance_share=0.0, penalty_scale=DEEP)
    _, early = optimize_collisions(m, chain, pair_tolerance_share=0.5, penalty_scale=DEEP)
    assert early.iterations.sum() < full.iterations.sum()
    assert early.collisions_after.sum() < early.collisions_before.sum()
    for bad in (-0.1, 1.0):
        with pytest.raises(InvalidDataError):
            optimize_collisions(m, chain, pair_tolerance_share=bad)


def test_min_progress_stops_a_window_whose_solve_removed_little(chain):
    # A window solves again only if its last solve removed min_progress of its pairs: asking for all of them
    # stops every window after one solve; 0 turns the stop off.
    m = bend_motion(chain, [62.0, 64.0, 66.0, 68.0])
    _, off = optimize_collisions(m, chain, min_progress=0.0, pair_tolerance_share=0.0, penalty_scale=DEEP)
    _, strict = optimize_collisions(m, chain, min_progress=0.999, pair_tolerance_share=0.0, penalty_scale=DEEP)
    assert strict.iterations.sum() < off.iterations.sum()
    assert strict.collisions_after.sum() < strict.collisions_before.sum()
    assert np.all(within_slack(strict.collisions_after, strict.collisions_before, strict.settings))
    for bad in (-0.1, 1.0):
        with pytest.raises(InvalidDataError):
            optimize_collisions(m, chain, min_progress=bad)


def test_a_solve_that_kept_most_of_its_penalty_ends_the_window_without_a_detection(chain, monkeypatch):
    # The penalty after a solve over the penalty before tells the min_progress stop first: a solve that kept
    # more than 1 - min_progress of it ends its window at once, with no detection of the frames it moved.
    from moma_rt.runtime.collision import window as W

    events = []
    for name in ("run_window", "solve", "detect"):
        orig = getattr(W.WindowSolver, name)

        def spy(self, *a, _orig=orig, _name=name):
            out = _orig(self, *a)
            events.append((_name, out[2] if _name == "solve" else None))
            return out
        monkeypatch.setattr(W.WindowSolver, name, spy)
    m = bend_motion(chain, [62.0, 64.0, 66.0, 68.0, 70.0, 71.0, 72.0, 70.0, 68.0, 66.0])
    for progress in (0.999, 0.0):
        events.clear()
        optimize_collisions(m, chain, min_progress=progress, pair_tolerance_share=0.0, penalty_scale=DEEP)
        # Calls are recorded as they return: a window's own detections and solves come before its entry.
        after_solve = [events[i + 1][0] for i, e in enumerate(events[:-1]) if e[0] == "solve"]
        ratios = [e[1] for e in events if e[0] == "solve"]
        assert ratios and all(r >= 0 or np.isnan(r) for r in ratios)
        if progress:
            stopped = [nxt for nxt, r in zip(after_solve, ratios) if r > 1.0 - progress]
            assert stopped and all(nxt == "run_window" for nxt in stopped)
        else:
            assert "detect" in after_solve


def test_window_penalty_is_the_objective_penalty_term(chain):
    from moma_rt.runtime.collision.optimizer import window_objective_at

    m = bend_motion(chain, [66.0, 68.0])
    fun, n, _ = window_objective_at(m, chain, 0, 2, penalty_scale=0.5)
    x0 = np.zeros(2 * n * 3)
    xi = fun.penalty(x0)
    # At zero increments the motion terms vanish: the objective is lam * scale * xi / F.
    assert xi > 0
    assert np.isclose(fun(x0)[0], 0.7 * 0.5 * xi / chain.num_faces, rtol=1e-12)
    x1 = np.full_like(x0, 0.05)
    assert fun.penalty(x1) != xi


def test_retargeter_optimizer_options_cannot_override_lambda():
    import moma_rt
    from moma_rt.errors import MomaError

    with pytest.raises(MomaError):
        moma_rt.Retargeter().retarget(bend_motion(capsule_chain(num_bones=3), [10.0]), capsule_chain(num_bones=3),
                                      method="copy", lam=0.7, optimizer_options={"lam": 0.2})


def test_fast_source_is_solved_at_the_model_rate_and_interpolated(chain):
    from dataclasses import replace

    angles = np.concatenate([np.linspace(50, 72, 12), np.linspace(72, 50, 12)])
    m = replace(bend_motion(chain, angles), fps=120.0)
    out, rep = optimize_collisions(m, chain)
    assert rep.settings.step(m.fps) == 4
    assert np.all(within_slack(rep.collisions_after, rep.collisions_before, rep.settings))
    assert rep.collisions_after.sum() < rep.collisions_before.sum()
    # Frames between the solved ones were interpolated (every frame moved, not only every 4th).
    moved = np.any(np.abs(out.rotations - m.rotations) > 1e-9, axis=(1, 2))
    assert moved[1:4].any() and np.array_equal(out.root_positions, m.root_positions)


def test_per_frame_mode_is_the_window_solver_without_temporal_terms(chain):
    from moma_rt.runtime.collision import OptimizerSettings

    s = OptimizerSettings(temporal=False).solved()
    assert (s.window, s.overlap, s.smooth_frames) == (1, 0, 0.0) and s.acceleration_weight > 0
    assert OptimizerSettings().solved() == OptimizerSettings()
    m = bend_motion(chain, np.linspace(55.0, 70.0, 6))
    out, rep = optimize_collisions(m, chain, temporal=False)
    assert rep.settings.temporal is False
    assert np.all(within_slack(rep.collisions_after, rep.collisions_before, rep.settings))
    assert rep.collisions_after.sum() < rep.collisions_before.sum()


def _smoothing_case(chain, noise: float):
    """A slow bend of the chain and a solver stub whose solved increments wobble by ``noise`` radians."""
    from types import SimpleNamespace

    from moma_rt.runtime.collision.report import FrameCounter

    m = bend_motion(chain, np.linspace(50.0, 56.0, 40))
    variable = np.array([1, 2])
    counter = FrameCounter(CollisionModel(chain), chain, m, variable)
    rng = np.random.default_rng(3)
    solved = 0.1 + noise * rng.standard_normal((40, 2, 3))
    return SimpleNamespace(counter=counter, keys=np.arange(40), solved=solved, base_pos=m.fk()[1] * counter.scale,
                           frozen=np.zeros((40, 2), dtype=bool))


def test_the_smoothing_widens_until_the_correction_adds_no_more_than_the_jerk_budget(chain):
    from moma_rt.runtime.collision import OptimizerSettings
    from moma_rt.runtime.collision.guard import smooth_increments
    from moma_rt.runtime.collision.clip import _smoothing_choice
    from moma_rt.runtime.metrics import mean_jerk

    solver = _smoothing_case(chain, 0.02)
    narrow = smooth_increments(solver.solved, 3.0)
    # A budget any correction meets: the narrowest width, as with one width.
    loose = _smoothing_choice(solver, 40, OptimizerSettings(jerk_budget=1e9))[0]
    assert np.allclose(loose, narrow)
    assert np.allclose(_smoothing_choice(solver, 40, OptimizerSettings(max_smooth_frames=3.0))[0], narrow)
    # The default budget on a slow clip: a wider Gaussian, so a smoother correction.
    tight, narrowest, _ = _smoothing_choice(solver, 40, OptimizerSettings())
    assert np.allclose(narrowest, narrow)
    assert mean_jerk(tight, 1.0) < 0.7 * mean_jerk(narrow, 1.0)
    assert np.allclose(tight, smooth_increments(solver.solved, 9.0)) or np.allclose(
        tight, smooth_increments(solver.solved, 6.0)) or np.allclose(tight, smooth_increments(solver.solved, 4.5))


def test_settings_reject_a_jerk_budget_below_one_and_a_bad_share():
    from moma_rt.runtime.collision import OptimizerSettings

    with pytest.raises(InvalidDataError, match="jerk_budget"):
        OptimizerSettings(jerk_budget=0.9)
    with pytest.raises(InvalidDataError, match="guard_share"):
        OptimizerSettings(guard_share=1.0)
    with pytest.raises(InvalidDataError, match="guard_slack"):
        OptimizerSettings(guard_slack=-1)
    assert OptimizerSettings(temporal=False).solved().smoothing_widths() == (0.0,)
    assert OptimizerSettings().smoothing_widths() == (3.0, 4.5, 6.0, 9.0)


def test_the_legs_of_planted_feet_get_no_correction_after_the_smoothing(chain):
    from moma_rt.runtime.collision import OptimizerSettings
    from moma_rt.runtime.collision.clip import _smoothing_choice

    solver = _smoothing_case(chain, 0.0)
    solver.frozen = np.zeros((40, 2), dtype=bool)
    solver.frozen[15:25, 0] = True  # joint 1 is a leg whose foot is planted in frames 15-24
    increments = _smoothing_choice(solver, 40, OptimizerSettings())[0]
    assert np.all(increments[15:25, 0] == 0.0)
    assert np.allclose(increments[:, 1], 0.1) and np.allclose(increments[:5, 0], 0.1)
    # Into the plant over a ramp without a step: the third difference stays small.
    leg = increments[:, 0, 0]
    assert np.all(np.diff(leg[5:16]) <= 1e-12) and np.abs(np.diff(leg, 3)).max() < 0.05
    assert OptimizerSettings(temporal=False).solved().plant_ramp_frames == 0.0


def test_the_jerk_cap_scales_the_whole_correction_down_and_gives_the_input_back_at_one(chain):
    from moma_rt.runtime.collision.report import KEPT_CHECKED, KEPT_INPUT
    from moma_rt.runtime.metrics import jitter

    m = bend_motion(chain, 65 + 7 * np.sin(np.linspace(0, 3 * np.pi, 16)))
    free, free_rep = optimize_collisions(m, chain, jerk_cap=None, penalty_scale=DEEP)
    assert jitter(free, m) > 1.03  # the uncapped correction adds jerk on this clip
    capped, rep = optimize_collisions(m, chain, jerk_cap=1.02, penalty_scale=DEEP)
    assert jitter(capped, m) <= 1.02
    # Part of the correction is kept, and the guard's promise still holds on every frame.
    assert free_rep.collisions_after.sum() < rep.collisions_after.sum() < rep.collisions_before.sum()
    assert np.all(rep.kept == KEPT_CHECKED)
    assert np.all(within_slack(rep.collisions_after, rep.collisions_before, rep.settings))
    # A cap no correction can meet gives the input back, to the bit.
    same, rep = optimize_collisions(m, chain, jerk_cap=1.0, penalty_scale=DEEP)
    assert np.array_equal(same.rotations, m.rotations) and np.all(rep.kept == KEPT_INPUT)


def test_settings_reject_a_jerk_cap_below_one():
    from moma_rt.runtime.collision import OptimizerSettings

    with pytest.raises(InvalidDataError, match="jerk_cap"):
        OptimizerSettings(jerk_cap=0.95)
    assert OptimizerSettings(jerk_cap=None).jerk_cap is None


def test_the_report_says_what_the_jerk_cap_did(chain):
    m = bend_motion(chain, 65 + 7 * np.sin(np.linspace(0, 3 * np.pi, 16)))
    assert optimize_collisions(m, chain, jerk_cap=None, penalty_scale=DEEP)[1].jerk_capped == ""
    rep = optimize_collisions(m, chain, jerk_cap=1.02, penalty_scale=DEEP)[1]
    assert rep.jerk_capped.startswith("scaled ") and 0.0 < float(rep.jerk_capped.split()[1]) < 1.0
    assert rep.summary()["jerk_capped"] == rep.jerk_capped
    assert optimize_collisions(m, chain, jerk_cap=1.0, penalty_scale=DEEP)[1].jerk_capped == "input"
