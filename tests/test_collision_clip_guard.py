"""The guard over the whole clip (collision/guard.py): scales that never exceed what a frame passes at, ramps
instead of pops, and no frame with more pairs than its input, on a stub solver whose counts are known."""

from __future__ import annotations

import numpy as np

from moma_rt.runtime.collision.guard import (ClipGuard, frame_increments, smooth_increments, smooth_scales,
                                             smootherstep)
from moma_rt.runtime.collision.report import KEPT_CHECKED, KEPT_INPUT, KEPT_SOLVED
from moma_rt.runtime.metrics import mean_jerk


class _Counter:
    """Frame ``t`` under increments ``d`` (the stub's "rotations") has ``pairs(t, |d| / |C_t|)`` pairs."""

    def __init__(self, pairs, increments):
        self.pairs, self.increments = pairs, increments

    def rotations(self, t, d):
        return d

    def count(self, t, d):
        base = np.linalg.norm(self.increments[t])
        return self.pairs(t, float(np.linalg.norm(d) / base) if base else 0.0), 0.0


class _Solver:
    def __init__(self, pairs, inputs, increments):
        self.counter = _Counter(pairs, increments)
        self.inputs = inputs
        self.detections = np.zeros(len(inputs))

    def input_has_at_least(self, t, k):
        return self.inputs[t] >= k


def _run(pairs, inputs, increments, width, slack=0, share=0.0):
    solver = _Solver(pairs, inputs, increments)
    delta, kept, count, _ = ClipGuard(solver, increments, width, slack=slack, share=share).run()
    scale = np.linalg.norm(delta.reshape(len(inputs), -1), axis=1) / np.linalg.norm(
        increments.reshape(len(inputs), -1), axis=1)
    return scale, kept, count, solver


def test_smooth_scales_stay_below_the_admissible_ones_and_ramp():
    a = np.ones(21)
    a[10] = 0.25
    s = smooth_scales(a, 6)
    assert np.all(s <= a + 1e-12) and s[10] == 0.25
    assert np.max(np.abs(np.diff(s))) < 0.3      # a ramp, not a step of 0.75
    assert s[0] == 1.0 and s[-1] == 1.0          # far frames keep all of it
    assert np.all(np.diff(s[10:]) >= 0) and np.all(np.diff(s[:11]) <= 0)
    assert np.array_equal(smooth_scales(a, 0), a)


def test_the_ramp_has_no_kink_where_a_frame_must_come_back_to_the_input():
    # The smootherstep leaves a frame given back with zero slope; a linear ramp meets it at a corner (the jerk).
    assert np.allclose(smootherstep(np.array([0.0, 0.5, 1.0])), [0.0, 0.5, 1.0])
    a = np.ones(41)
    a[20] = 0.0
    s = smooth_scales(a, 10)
    linear = np.minimum(1.0, np.abs(np.arange(41) - 20) / 10.0)
    assert np.all(s <= a) and np.isclose(s[21], smootherstep(np.float64(0.1)))
    assert np.abs(np.diff(s, 3)).max() < 0.5 * np.abs(np.diff(linear, 3)).max()
    assert s[21] < 0.02 and s[30] == 1.0


def test_a_frame_that_cannot_keep_its_correction_takes_its_neighbours_down_smoothly():
    nt = 24
    inc = np.ones((nt, 2, 3)) * 0.1
    inputs = np.full(nt, 10)
    # Frame 12 has more pairs than its input unless scaled to a quarter; every other frame is fine at any scale.
    pairs = lambda t, a: 3 if t != 12 or a <= 0.25 + 1e-9 else 30   # noqa: E731
    scale, kept, count, solver = _run(pairs, inputs, inc, width=10)
    assert np.all(count <= inputs)
    assert np.isclose(scale[12], 0.25) and kept[12] == KEPT_CHECKED
    assert kept[0] == KEPT_SOLVED and kept[-1] == KEPT_SOLVED
    assert np.max(np.abs(np.diff(scale))) < 0.3
    # Against each frame on its own (the pop), the motion of the scale is far smoother.
    alone, _, _, _ = _run(pairs, inputs, inc, width=0)
    assert np.isclose(alone[11], 1.0) and np.isclose(alone[12], 0.25)
    assert mean_jerk(scale[:, None, None], 1.0) < 0.5 * mean_jerk(alone[:, None, None], 1.0)


def test_neighbours_that_fail_at_their_smooth_scale_drop_a_level_and_no_frame_gets_worse():
    nt = 16
    inc = np.ones((nt, 1, 3))
    inputs = np.full(nt, 5)
    # Frame 8 passes only at 0 (the input); frames 6, 7 fail at every scale strictly between 0.3 and 1.
    def pairs(t, a):
        if t == 8:
            return 9 if a > 0 else 5
        if t in (6, 7) and 0.3 < a < 1.0 - 1e-9:
            return 9
        return 1
    scale, kept, count, solver = _run(pairs, inputs, inc, width=8)
    assert kept[8] == KEPT_INPUT and scale[8] == 0.0
    assert np.all(count[kept != KEPT_INPUT] <= inputs[kept != KEPT_INPUT])
    for t in (6, 7):
        assert scale[t] <= 0.3 or np.isclose(scale[t], 1.0)
    assert np.all(solver.detections >= 1)


def test_increments_are_smoothed_on_key_frames_and_interpolated_between():
    rng = np.random.default_rng(0)
    solved = rng.standard_normal((10, 2, 3))
    soft = smooth_increments(solved, 2.0)
    assert soft.shape == solved.shape
    assert mean_jerk(soft, 1.0) < 0.2 * mean_jerk(solved, 1.0)
    assert np.array_equal(smooth_increments(solved, 0.0), solved)
    keys = np.arange(0, 37, 4)
    full = frame_increments(keys, solved[:keys.shape[0]], 37)
    assert np.array_equal(full[keys], solved[:keys.shape[0]])
    assert full.shape == (37, 2, 3)


def _hump(t, a):
    """Frame 0 is worse than its input at every scale; every frame is worse at every scale strictly between
    0 and 1 (the limb passes through another part on its way out) and better at 1."""
    if t == 0:
        return 9 if a > 0 else 5
    return 9 if 1e-9 < a < 1.0 - 1e-9 else 1


def _run_breaks(breaks, width=3, nt=12):
    inc = np.ones((nt, 1, 3))
    inputs = np.full(nt, 5)
    solver = _Solver(_hump, inputs, inc)
    delta, kept, count, _ = ClipGuard(solver, inc, width, breaks=breaks).run()
    return np.linalg.norm(delta.reshape(nt, -1), axis=1) / np.linalg.norm(inc.reshape(nt, -1), axis=1), kept, count


def test_a_ramp_that_cannot_pass_is_cut_instead_of_giving_the_clip_back():
    # Without cuts, each frame the ramp gives back forces its neighbour down: the whole clip comes back.
    scale, kept, _ = _run_breaks(False)
    assert np.all(kept == KEPT_INPUT)
    # With them, frame 0 takes at most its ramp's width (3 frames) with it; the rest keep their correction.
    scale, kept, count = _run_breaks(True)
    assert np.all(kept[:4] == KEPT_INPUT) and np.all(scale[:4] == 0.0)
    assert np.all(kept[4:] == KEPT_SOLVED) and np.allclose(scale[4:], 1.0)
    assert np.all(count[4:] <= 5)


def test_the_slack_lets_a_frame_keep_a_correction_that_grazes_a_few_more_faces():
    nt = 20
    inc = np.ones((nt, 1, 3))
    inputs = np.full(nt, 20)
    # Frame 10's correction touches two more pairs than its input at every scale; the rest remove most.
    pairs = lambda t, a: 22 if t == 10 and a > 0 else (2 if a > 0 else 20)   # noqa: E731
    strict, kept, count, _ = _run(pairs, inputs, inc, width=6)
    assert kept[10] == KEPT_INPUT and strict[10] == 0.0 and np.all(count[kept != KEPT_INPUT] <= 20)
    loose, kept, count, _ = _run(pairs, inputs, inc, width=6, slack=2)
    assert np.all(kept == KEPT_SOLVED) and np.allclose(loose, 1.0) and count[10] == 22
    # The share: 10% of a frame's own pairs (22 -> 2) is the same slack; 1 pair is not enough.
    share, kept, _, _ = _run(pairs, inputs, inc, width=6, share=0.1)
    assert np.all(kept == KEPT_SOLVED)
    tight, kept, _, _ = _run(pairs, inputs, inc, width=6, slack=1)
    assert kept[10] == KEPT_INPUT


def test_a_clip_the_slack_would_make_worse_is_guarded_again_without_it():
    from moma_rt.runtime.collision import OptimizerSettings
    from moma_rt.runtime.collision.clip import _guarded

    nt = 20
    inc = np.ones((nt, 1, 3))

    def case(clean_gets):
        inputs = np.where(np.arange(nt) == 10, 3, 0)
        # Frame 10 collides (3 pairs) and its correction removes one; the clean frames near it graze ``clean_gets``.
        pairs = lambda t, a: (2 if a > 0 else 3) if t == 10 else (clean_gets if a > 0 and 6 <= t <= 14 else 0)  # noqa: E731
        solver = _Solver(pairs, inputs, inc)
        solver.keys = np.arange(nt)
        solver.input_pairs = lambda t: int(inputs[t])
        solver.input_pairs_at_least = lambda t: 0  # nothing known: the full counts decide
        return _guarded(solver, inc, OptimizerSettings())

    # The grazes (8 frames x 1 pair) outweigh the one pair removed: guarded again strictly.
    delta, kept, count, _ = case(1)
    assert np.all(count[kept != KEPT_INPUT] <= 3) and count.sum() <= 3
    assert np.all(count[np.arange(nt) != 10] == 0)
    # Without grazes the slack's pass stands.
    delta, kept, count, _ = case(0)
    assert kept[10] == KEPT_SOLVED and count[10] == 2


def test_within_slack_states_the_guards_promise():
    from moma_rt.runtime.collision import OptimizerSettings
    from moma_rt.runtime.collision.guard import within_slack

    after, before = np.array([0, 1, 22, 23, 55, 56]), np.array([0, 0, 20, 20, 50, 50])
    assert within_slack(after, before, OptimizerSettings()).tolist() == [True, True, True, False, True, False]
    strict = OptimizerSettings(guard_slack=0, guard_share=0.0)
    assert within_slack(after, before, strict).tolist() == [True, False, False, False, False, False]


def test_closing_gives_back_the_frames_between_two_close_given_back_frames_without_a_bump():
    from moma_rt.runtime.collision.guard import close_gaps

    top = np.ones(40)
    top[[15, 19]] = 0.0  # two frames given back, 4 apart, ramp width 10
    top[32] = 0.5
    open_curve = smooth_scales(top, 10.0)
    assert 0.0 < open_curve[17] < 0.1  # the bump between them
    closed = smooth_scales(top, 10.0, close=True)
    assert np.all(closed[15:20] == 0.0) and np.all(closed <= open_curve + 1e-12)
    # Outside the gap the curve is the same ramp; a wider gap and a frame above 0 are left as they were.
    assert np.allclose(closed[20:], open_curve[20:]) and np.allclose(closed[:15], open_curve[:15])
    wide = np.ones(40)
    wide[[5, 25]] = 0.0
    assert np.array_equal(close_gaps(wide, 10.0), wide)


def test_guards_over_the_same_increments_share_their_counts():
    nt = 20
    inc = np.ones((nt, 1, 3))
    inputs = np.zeros(nt, dtype=int)
    # Frame 10 is worse than its input at every scale but 0; its neighbours are checked on the ramp.
    pairs = lambda t, a: 5 if t == 10 and a > 0 else 0  # noqa: E731
    solver = _Solver(pairs, inputs, inc)
    counts: dict = {}
    first = ClipGuard(solver, inc, 6.0, counts=counts).run()
    detected = solver.detections.sum()
    assert detected > nt and len(counts) == detected
    # Another slack and a wider ramp: only the new scales on the wider ramp are detected.
    again = ClipGuard(solver, inc, 6.0, slack=2, counts=counts).run()
    assert solver.detections.sum() == detected and np.array_equal(again[1], first[1])
    wide = ClipGuard(solver, inc, 12.0, counts=counts).run()
    new = solver.detections.sum() - detected
    assert 0 < new < nt and np.all(wide[0][10] == 0.0)
