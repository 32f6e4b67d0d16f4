"""The optimizer's contract on a generated character: it removes collisions, keeps what it must, refuses bad input."""

from __future__ import annotations

import numpy as np
import pytest

from moma_rt.errors import InvalidDataError
from moma_rt.runtime import optimize_collisions as lazy_entry
from moma_rt.runtime.collision import CollisionModel, optimize_collisions
from moma_rt.runtime.collision.synthetic import bend_motion, capsule_chain
from moma_rt.runtime.metrics import mse


@pytest.fixture(scope="module")
def chain():
    return capsule_chain(num_bones=6, rings_per_bone=8, ring_vertices=16)


def test_lazy_runtime_entry_point_is_the_optimizer():
    assert lazy_entry is optimize_collisions


def test_bent_chain_collisions_are_mostly_removed(chain):
    m = bend_motion(chain, np.linspace(58, 72, 6))
    out, rep = optimize_collisions(m, chain)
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
