"""The source budget (stop 33): the output's MSE against the source clip stays within 15% of the input's, the
penalty's unit chosen per clip on a ladder; on the generated chain and on a real retarget."""

from __future__ import annotations

import numpy as np
import pytest

from moma_rt.errors import InvalidDataError
from moma_rt.runtime.collision import optimize_collisions
from moma_rt.runtime.collision.budget import SourceAnchor, source_anchor
from moma_rt.runtime.collision.guard import within_slack
from moma_rt.runtime.collision.settings import LADDER_START, UNIT_WITHOUT_SOURCE, OptimizerSettings
from moma_rt.runtime.collision.synthetic import bend_motion, capsule_chain

ANGLES = np.array([60.0, 64.0, 68.0, 70.0, 68.0, 64.0, 60.0, 58.0])


@pytest.fixture(scope="module")
def chain():
    return capsule_chain(num_bones=6, rings_per_bone=8, ring_vertices=16)


def _anchor(chain, angles) -> SourceAnchor:
    """The chain bent by ``angles`` as the source, every joint its own slot."""
    nj = chain.skeleton.num_joints
    src = bend_motion(chain, angles)
    return source_anchor(src.fk()[1], np.arange(nj), 0, chain.height(), np.arange(nj), 0, chain.height())


def _source_mse(motion, chain, angles) -> float:
    """The bench's measure, written out: hips-relative positions over the height, against the source's."""
    def rel(m):
        p = m.fk()[1] / chain.height()
        return p - p[:, :1]
    d = rel(motion) - rel(bend_motion(chain, angles))
    return float(np.mean(np.sum(d * d, axis=-1)))


def test_source_anchor_pairs_joints_by_slot_and_measures_relative_to_the_hips():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(3, 4, 3))
    # Target joint 0 is slot 5 (source joint 1), joint 1 slot 2 (source 3), joint 2 no slot, joint 3 slot 7
    # (source 0, the hips).
    anchor = source_anchor(src, np.array([7, 5, -1, 2]), 0, 2.0, np.array([5, 2, -1, 7]), 3, 0.5)
    assert anchor.shared.tolist() == [True, True, False, True] and anchor.origin == 3
    assert np.allclose(anchor.positions[:, 0], (src[:, 1] - src[:, 0]) / 2.0)
    assert np.allclose(anchor.positions[:, 1], (src[:, 3] - src[:, 0]) / 2.0)
    assert np.all(np.isnan(anchor.positions[:, 2]))
    tgt = rng.normal(size=(3, 4, 3))
    want = np.mean(np.sum(((tgt[:, [0, 1, 3]] - tgt[:, 3:4]) / 0.5 - anchor.positions[:, [0, 1, 3]]) ** 2, axis=-1))
    assert anchor.mse(tgt) == pytest.approx(want)
    # The target placed exactly on the source (any hips position) is at 0.
    on = np.zeros_like(tgt)
    on[:, [0, 1, 3]] = 0.5 * anchor.positions[:, [0, 1, 3]] + np.array([1.0, 2.0, 3.0])
    assert anchor.mse(on) == pytest.approx(0.0, abs=1e-24)
    # Too few shared joints: no anchor.
    assert source_anchor(src, np.array([7, 5, -1, 2]), 0, 2.0, np.array([5, -1, -1, 9]), 0, 1.0) is None


def test_bad_anchors_are_refused(chain):
    with pytest.raises(InvalidDataError, match="anchor"):
        SourceAnchor(np.zeros((2, 3)), 0)
    with pytest.raises(InvalidDataError, match="origin"):
        SourceAnchor(np.zeros((2, 3, 3)), 5)
    with pytest.raises(InvalidDataError, match="target_height"):
        SourceAnchor(np.zeros((2, 3, 3)), 0, 0.0)
    m = bend_motion(chain, ANGLES)
    with pytest.raises(InvalidDataError, match="source anchor"):
        optimize_collisions(m, chain, source=_anchor(chain, ANGLES[:4]))
    with pytest.raises(InvalidDataError, match="source_budget"):
        OptimizerSettings(source_budget=-0.1)
    with pytest.raises(InvalidDataError, match="ladder_down"):
        OptimizerSettings(ladder_down=(0.5, 2.0))
    with pytest.raises(InvalidDataError, match="ladder_up"):
        OptimizerSettings(ladder_up=(1.0,))


def test_the_default_unit_depends_on_whether_a_budget_holds_the_motion(chain):
    m = bend_motion(chain, ANGLES[:2])
    assert optimize_collisions(m, chain)[1].ladder[0][0] == UNIT_WITHOUT_SOURCE
    rep = optimize_collisions(m, chain, source=_anchor(chain, ANGLES[:2] - 10.0))[1]
    assert rep.ladder[0][0] == LADDER_START
    # No budget: the source changes nothing, to the bit.
    a, _ = optimize_collisions(m, chain, penalty_scale=0.05, source_budget=None, source=_anchor(chain, ANGLES[:2]))
    b, _ = optimize_collisions(m, chain, penalty_scale=0.05)
    assert np.array_equal(a.rotations, b.rotations)


def test_a_repair_away_from_the_source_stays_within_the_budget(chain):
    # The source bends further than the input: unbending (the repair) moves away from it.
    m = bend_motion(chain, ANGLES)
    away = ANGLES + 6.0
    base = _source_mse(m, chain, away)
    free, free_rep = optimize_collisions(m, chain, penalty_scale=0.05, source_budget=None)
    assert _source_mse(free, chain, away) > 1.15 * base  # unbudgeted, this repair is over it
    out, rep = optimize_collisions(m, chain, penalty_scale=0.05, source=_anchor(chain, away),
                                   ladder_down=(0.25, 0.0625))
    assert _source_mse(out, chain, away) <= 1.15 * base * (1 + 1e-9)
    assert rep.source_mse[0] == pytest.approx(base) and rep.source_mse[1] == pytest.approx(_source_mse(out, chain, away))
    assert rep.summary()["source_mse_change"] <= 15.0 + 1e-6
    # Lower rungs were tried in turn, and part of the repair is kept.
    units = [u for u, _, _ in rep.ladder]
    assert units[0] == 0.05 and len(units) >= 2 and np.allclose(units, [0.05, 0.0125, 0.003125][:len(units)])
    assert rep.ladder[0][2]  # the first rung was over the budget
    assert rep.collisions_after.sum() < rep.collisions_before.sum()
    assert free_rep.collisions_after.sum() <= rep.collisions_after.sum()
    assert np.all(within_slack(rep.collisions_after, rep.collisions_before, rep.settings))
    # A budget of 0 keeps it at the input's distance or nearer.
    zero, zrep = optimize_collisions(m, chain, penalty_scale=0.05, source=_anchor(chain, away), source_budget=0.0)
    assert _source_mse(zero, chain, away) <= base * (1 + 1e-9)


def test_a_repair_toward_the_source_climbs_the_ladder_while_pairs_remain(chain):
    # The source bends less: the repair moves toward it, and a stronger unit removes more.
    m = bend_motion(chain, ANGLES)
    toward = ANGLES - 25.0
    weak = optimize_collisions(m, chain, penalty_scale=0.0005, source_budget=None)[1]
    out, rep = optimize_collisions(m, chain, penalty_scale=0.0005, source=_anchor(chain, toward),
                                   ladder_up=(4.0, 16.0))
    units = [u for u, _, _ in rep.ladder]
    assert len(units) >= 2 and np.allclose(units, [0.0005, 0.002, 0.008][:len(units)])
    assert not any(over for _, _, over in rep.ladder[:-1])
    assert rep.collisions_after.sum() < weak.collisions_after.sum()
    assert rep.settings.penalty_scale > 0.0005  # the chosen rung, as the report says
    assert rep.summary()["penalty_scale"] == rep.settings.penalty_scale
    assert _source_mse(out, chain, toward) <= 1.15 * _source_mse(m, chain, toward)


def test_the_retargeter_holds_a_real_clip_within_the_budget(data):
    """Soldier's hands inside its hips (the *talk* clip of Ybot): every unit that removes the contacts moves
    the arms, +83% to +510% against the source before stop 33; the budget keeps it within +15%."""
    import moma_rt
    from moma_rt.canonical import canonical_rig
    from moma_rt.slots import map_skeleton

    src = moma_rt.load_motion(data / "characters/mixamo/Ybot.glb", clip="talk").slice(0, 24)
    soldier = moma_rt.load_character(data / "characters/mixamo/Soldier.glb")
    rtg = moma_rt.Retargeter()
    plain = rtg.retarget(src, soldier, method="copy", optimize=False).motion
    res = rtg.retarget(src, soldier, method="copy")
    rep = res.report["optimizer"]

    heights = canonical_rig(src.skeleton, motion=src).height, canonical_rig(soldier.skeleton).height

    def source_mse(motion):  # the bench's measure (benchmarks/bench_collision.py), written out
        ms, mt = map_skeleton(src.skeleton).joint_slots, map_skeleton(motion.skeleton).joint_slots
        pairs = [(i, int(np.flatnonzero(mt == s)[0])) for i, s in enumerate(ms) if s >= 0 and np.any(mt == s)]
        a, b = (np.array(x) for x in zip(*pairs))
        ps, pt = src.fk()[1], motion.fk()[1]
        ps = (ps - ps[:, int(np.flatnonzero(ms == 0)[0])][:, None]) / heights[0]
        pt = (pt - pt[:, int(np.flatnonzero(mt == 0)[0])][:, None]) / heights[1]
        return float(np.mean(np.sum((ps[:, a] - pt[:, b]) ** 2, axis=-1)))

    before, after = source_mse(plain), source_mse(res.motion)
    assert after <= 1.15 * before * (1 + 1e-6)
    assert rep["source_mse_change"] == pytest.approx(100.0 * (after / before - 1.0), abs=0.5)
    assert rep["collisions_after"] < rep["collisions_before"]
    assert len(rep["units_tried"]) >= 2 and rep["units_tried"][0] == LADDER_START


def test_the_budget_bounds_the_displacement_from_the_input_too(chain):
    # Toward the source, the MSE against it falls: only the displacement bound holds the repair back.
    m = bend_motion(chain, ANGLES)
    toward = ANGLES - 25.0
    free, _ = optimize_collisions(m, chain, source=_anchor(chain, toward), max_displacement=None)

    def moved(out):  # the MSE of the output against the input over the height, written out
        d = (out.fk()[1] - m.fk()[1]) / chain.height()
        return float(np.mean(np.sum(d * d, axis=-1)))

    bound = 0.25 * moved(free)
    assert bound > 0
    out, rep = optimize_collisions(m, chain, source=_anchor(chain, toward), max_displacement=bound)
    assert moved(out) <= bound * (1 + 1e-9)
    assert rep.collisions_after.sum() < rep.collisions_before.sum()  # part of the repair is kept
    with pytest.raises(InvalidDataError, match="max_displacement"):
        OptimizerSettings(max_displacement=0.0)


def test_a_clip_the_retarget_returns_exactly_is_given_back_without_a_solve(chain):
    # The source is the input itself (a clip on its own rig, copied exactly): the budget has no room.
    m = bend_motion(chain, ANGLES)
    out, rep = optimize_collisions(m, chain, source=_anchor(chain, ANGLES))
    assert np.array_equal(out.rotations, m.rotations)
    assert np.all(rep.iterations == 0) and rep.source_capped == "input" and len(rep.ladder) == 1
    assert rep.collisions_before.sum() > 0 and np.array_equal(rep.collisions_after, rep.collisions_before)
