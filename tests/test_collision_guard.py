"""The optimizer never hands back a frame with more penalised collisions than it was given (beyond the guard's
slack of a few pairs; none with the slack off), and the pairs
that are not body contact (seam neighbours, blended skin) are never penalised. Real characters of
../shared/data (skipped without it)."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

import moma_rt
from moma_rt.runtime import retargeter as rtg
from moma_rt.runtime.collision import CollisionModel, frame_collisions, optimize_collisions
from moma_rt.runtime.collision.guard import within_slack
from moma_rt.runtime.collision.report import KEPT_INPUT

pytestmark = pytest.mark.real_data

GIRL = "characters/misc/girl.glb"


@lru_cache(maxsize=None)
def _girl_case(path: str):
    """girl.glb's own RunTrack copied onto girl by the retargeter (first 30 frames), its rig, and the
    collision model built as before the seam and blend rules (so the guard has collisions to work on)."""
    girl = moma_rt.load_character(path)
    run = moma_rt.load_motion(path, clip="RunTrack").slice(0, 30)
    copied = moma_rt.Retargeter().retarget(run, girl, method="copy", optimize=False).motion
    rig = rtg.canonical_rig(girl.skeleton, None)
    rest = [None, (rig.canonical_rest, rig.canonical_positions)]
    unfiltered = CollisionModel(girl, joint_groups=rtg.joint_groups(rig), rest_pose=rest, weld_tolerance=None,
                                max_weight_overlap=None)
    return girl, run, copied, rig, unfiltered


@lru_cache(maxsize=None)
def _girl_runs(path: str):
    girl, _, copied, rig, unfiltered = _girl_case(path)
    options = dict(model=unfiltered, variable_joints=rtg.variable_joints(rig))
    smoothed = optimize_collisions(copied, girl, **options)
    # Without smoothing, and with the strict guard (no slack).
    unsmoothed = optimize_collisions(copied, girl, smooth_frames=0, guard_slack=0, guard_share=0.0, **options)
    return smoothed, unsmoothed


def test_retargeted_girl_is_not_made_worse(data):
    # The lead's report: on girl's own RunTrack, collisions per frame went 7.5 -> 11.1 and FIE 1.75% -> 2.42%.
    girl, run, _, _, _ = _girl_case(str(data / GIRL))
    report = moma_rt.Retargeter().retarget(run, girl, method="copy").report["optimizer"]
    assert report["collisions_after"] <= report["collisions_before"]
    assert report["fie_after"] <= report["fie_before"]


def test_no_frame_comes_back_with_more_pairs_than_it_was_given(data):
    girl, _, copied, _, unfiltered = _girl_case(str(data / GIRL))
    for out, rep in _girl_runs(str(data / GIRL)):
        assert rep.collisions_before.sum() > 100  # the unfiltered model sees the hair and seam folds
        assert np.all(within_slack(rep.collisions_after, rep.collisions_before, rep.settings))
        if rep.settings.guard_slack == 0:
            assert np.all(rep.collisions_after <= rep.collisions_before)
        assert rep.collisions_after.sum() < rep.collisions_before.sum()
        # The report counts exactly the motion handed back.
        after, fie = frame_collisions(unfiltered, girl, out)
        assert np.array_equal(after, rep.collisions_after) and np.allclose(fie, rep.fie_after)
        # Frames given back as they came keep the input's rotations to the bit.
        back = rep.kept == KEPT_INPUT
        assert np.any(back) and np.array_equal(out.rotations[back], copied.rotations[back])
        assert np.any(rep.kept != KEPT_INPUT)


def test_root_stays_and_planted_feet_do_not_slide(data):
    """Issue 11's foot-skate goal on girl's RunTrack with the unfiltered model (round 3 missed it; it has
    held since the foot-contact term and the guard, so this is no longer an expected failure)."""
    from moma_rt.runtime.metrics import foot_skate

    girl, _, copied, _, _ = _girl_case(str(data / GIRL))
    for out, rep in _girl_runs(str(data / GIRL)):
        assert np.array_equal(out.root_positions, copied.root_positions)
        assert foot_skate(out, height=girl.height()) <= 1.05 * foot_skate(copied, height=girl.height()) + 1e-9


def _pairs(model, character, motion):
    wr, wp = motion.fk()
    return [model.colliding_pairs(x) for x in character.skin(wr, wp)]


def test_seam_neighbours_and_blended_skin_are_not_penalised(data):
    girl, _, copied, rig, unfiltered = _girl_case(str(data / GIRL))
    rest = [None, (rig.canonical_rest, rig.canonical_positions)]
    default = CollisionModel(girl, joint_groups=rtg.joint_groups(rig), rest_pose=rest)
    weld = default.welded_vertices()
    assert np.unique(weld).size < girl.num_vertices  # flat shading splits the vertices at every edge
    old = np.concatenate(_pairs(unfiltered, girl, copied))
    new = np.concatenate(_pairs(default, girl, copied))
    wf = weld[girl.faces]
    shares = np.array([np.intersect1d(wf[a], wf[b]).size > 0 for a, b in old])
    overlap = default.weight_overlap(old)
    # Before: most pairs were seam neighbours or faces of hair and dress skinned to the same joints.
    assert shares.mean() > 0.3 and np.mean(overlap >= default.max_weight_overlap) > 0.9
    assert new.shape[0] < 0.1 * old.shape[0]
    keys = set(map(tuple, old.tolist()))
    assert all(tuple(p) in keys for p in new.tolist())
    assert not any(np.intersect1d(wf[a], wf[b]).size for a, b in new)
    assert np.all(default.weight_overlap(new) < default.max_weight_overlap)


def test_the_new_rules_leave_a_clean_rig_alone(data):
    # Xbot's colliding pairs share no skin weights and no seam: the default model finds the same pairs.
    path = str(data / "characters/mixamo/Xbot.glb")
    xbot = moma_rt.load_character(path)
    walk = moma_rt.load_motion(path, clip="walk").slice(0, 3)
    plain = CollisionModel(xbot, weld_tolerance=None, max_weight_overlap=None)
    default = CollisionModel(xbot)
    for a, b in zip(_pairs(plain, xbot, walk), _pairs(default, xbot, walk)):
        assert a.shape[0] > 50 and np.array_equal(a, b)


def test_count_at_least_stops_early_and_counts_in_full_below_the_bar(data):
    path = str(data / "characters/mixamo/Xbot.glb")
    xbot = moma_rt.load_character(path)
    wr, wp = moma_rt.load_motion(path, clip="walk").fk()
    model = CollisionModel(xbot)
    x = xbot.skin(wr[1], wp[1])
    total = model.colliding_pairs(x).shape[0]
    assert total > 50
    n, full = model.count_at_least(x, 5)
    assert 5 <= n <= total and not full
    assert model.count_at_least(x, total + 1) == (total, True)
    assert model.count_at_least(x, total) == (total, False)
