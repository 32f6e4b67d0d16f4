"""Metric definitions: MSE root-aligned and height-normalised, FIE, SCE, jitter as a jerk ratio, foot skate."""

from __future__ import annotations

import numpy as np
import pytest

from moma_rt.errors import InvalidDataError
from moma_rt.runtime import metrics
from moma_rt.runtime.collision.synthetic import bend_motion, capsule_chain
from moma_rt.skeleton import Skeleton


def _positions(t=10, j=3, seed=0):
    return np.random.default_rng(seed).normal(size=(t, j, 3))


def test_mse_is_root_aligned_and_height_normalised():
    p = _positions()
    shifted = p + np.array([3.0, -1.0, 2.0])  # a different root trajectory, same pose
    assert metrics.mse(shifted, p, height=2.0) == pytest.approx(0.0, abs=1e-24)
    q = p.copy()
    q[:, 2] += np.array([0.0, 0.2, 0.0])  # one of three joints off by 0.2
    assert metrics.mse(q, p, height=2.0) == pytest.approx((0.2 ** 2 / 3) / 4.0)
    assert metrics.mse(q, p, height=1.0, joints=[2]) == pytest.approx(0.04)
    with pytest.raises(InvalidDataError):
        metrics.mse(p, p[:, :2], height=1.0)
    with pytest.raises(InvalidDataError):
        metrics.mse(p, p)  # arrays need a height


def test_mse_of_motions_uses_the_skeleton_height():
    ch = capsule_chain()
    a = bend_motion(ch, [0.0, 10.0, 20.0])
    b = bend_motion(ch, [0.0, 10.0, 20.0])
    assert metrics.mse(a, b) == 0.0
    c = bend_motion(ch, [5.0, 10.0, 20.0])
    h = ch.skeleton.height()
    pa, pc = a.fk()[1], c.fk()[1]
    expect = np.mean(np.sum(((pc - pc[:, :1]) - (pa - pa[:, :1])) ** 2, -1)) / h ** 2
    assert metrics.mse(c, a) == pytest.approx(expect)


def test_jitter_is_a_jerk_ratio():
    t = np.arange(20, dtype=float)[:, None, None]
    smooth = np.concatenate([t ** 3, t * 0, t * 0], axis=-1) * np.ones((1, 2, 1))
    assert metrics.jitter(smooth, smooth, fps=30) == 1.0
    # Constant third difference of t^3 is 6 per frame^3.
    assert metrics.mean_jerk(smooth, fps=1.0) == pytest.approx(6.0)
    noisy = smooth + np.random.default_rng(0).normal(0, 5.0, smooth.shape)
    assert metrics.jitter(noisy, smooth, fps=30) > 1.5
    with pytest.raises(InvalidDataError):
        metrics.mean_jerk(smooth[:3], fps=30)


def test_foot_skate_counts_only_contact_frames():
    names = ("Hips", "LeftFoot", "LeftToeBase")
    sk = Skeleton(names, np.array([-1, 0, 1]), np.array([[0, 1, 0], [0.1, -0.9, 0], [0, -0.05, 0.1]]))
    n = 30
    pos = np.zeros((n, 3, 3))
    pos[:, 0] = [0, 1, 0]
    pos[:, 2, 0] = np.arange(n) * 0.01           # toe slides 0.01 per frame along x
    pos[:, 2, 1] = np.where(np.arange(n) < 15, 0.0, 0.5)  # on the ground for the first half only
    speed = metrics.foot_skate(pos, height=2.0, feet=[2], fps=30.0)
    assert speed == pytest.approx(0.01 * 30 / 2.0)
    assert metrics.foot_joints(sk).tolist() == [2]
    assert metrics.foot_skate(pos[:, :, :] * [1, 0, 1] + [0, 5, 0], height=2.0, feet=[2], fps=30) > 0


def test_sce_and_fie_on_a_synthetic_character():
    ch = capsule_chain(num_bones=6, rings_per_bone=8, ring_vertices=16)
    straight = bend_motion(ch, [0.0, 0.0])
    assert metrics.fie(straight, ch) == 0.0
    bent = bend_motion(ch, [0.0, 75.0])
    per = metrics.fie_per_frame(bent, ch)
    assert per[0] == 0.0 and 5.0 < per[1] < 60.0
    assert metrics.fie(bent, ch) == pytest.approx(per.mean())
    assert metrics.sce(0.01, 2.5) == pytest.approx(0.025)
