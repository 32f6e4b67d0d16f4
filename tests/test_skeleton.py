import numpy as np
import pytest

from moma_rt import InvalidDataError, Motion, Skeleton, quat


def chain():
    # root -> a -> b, bones along +X of length 1, and a branch c under root along +Y.
    return Skeleton(("root", "a", "b", "c"), [-1, 0, 1, 0],
                    [[0, 0, 0], [1, 0, 0], [1, 0, 0], [0, 1, 0]],
                    end_site_parents=[2], end_site_offsets=[[0.5, 0, 0]])


def test_fk_rotates_children():
    sk = chain()
    rot = quat.identity((2, 4))
    rot[1, 1] = quat.from_axis_angle(np.array([0, 0, 1.0]), np.pi / 2)  # a turns +X to +Y
    wr, wp = sk.fk(rot, np.zeros((2, 3)))
    np.testing.assert_allclose(wp[0], [[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(wp[1], [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(sk.end_site_positions(wr, wp)[1], [[1, 1.5, 0]], atol=1e-12)


def test_fk_matches_per_joint_loop():
    rng = np.random.default_rng(1)
    parents = [-1, 0, 1, 2, 1, 4, 0, 6, 7]
    sk = Skeleton(tuple(f"j{i}" for i in range(9)), parents, rng.normal(size=(9, 3)),
                  quat.normalize(rng.normal(size=(9, 4))))
    rot = quat.normalize(rng.normal(size=(5, 9, 4)))
    root = rng.normal(size=(5, 3))
    wr, wp = sk.fk(rot, root)
    for t in range(5):
        r = [None] * 9
        p = [None] * 9
        for j, par in enumerate(parents):
            if par < 0:
                r[j], p[j] = rot[t, j], root[t]
            else:
                r[j] = quat.mul(r[par], rot[t, j])
                p[j] = p[par] + quat.rotate(r[par], sk.rest_offsets[j])
        np.testing.assert_allclose(wp[t], np.array(p), atol=1e-12)
        np.testing.assert_allclose(np.abs(np.sum(wr[t] * np.array(r), -1)), 1, atol=1e-12)


def test_skeleton_is_frozen_and_validated():
    sk = chain()
    with pytest.raises(ValueError):
        sk.rest_offsets[0, 0] = 1.0
    with pytest.raises(InvalidDataError):
        Skeleton(("a", "a"), [-1, 0], np.zeros((2, 3)))
    with pytest.raises(InvalidDataError):
        Skeleton(("a", "b"), [-1, 1], np.zeros((2, 3)))
    with pytest.raises(InvalidDataError):
        Skeleton(("a", "b"), [-1, 0], [[0, 0, 0], [np.nan, 0, 0]])


def test_height_chain_length_and_ancestors():
    sk = chain()
    assert sk.height() == pytest.approx(1.0)
    assert sk.chain_length(0, 2) == pytest.approx(2.0)
    assert sk.ancestor_matrix[0, 2] and sk.ancestor_matrix[1, 2] and not sk.ancestor_matrix[3, 2]


def test_motion_rejects_nan_and_bad_shapes():
    sk = chain()
    rot = quat.identity((3, 4))
    rot[1, 2, 0] = np.nan
    with pytest.raises(InvalidDataError):
        Motion(sk, rot, np.zeros((3, 3)), 30)
    with pytest.raises(InvalidDataError):
        Motion(sk, quat.identity((3, 4)), np.zeros((2, 3)), 30)
    with pytest.raises(InvalidDataError):
        Motion(sk, quat.identity((3, 4)), np.zeros((3, 3)), 0)


def test_resample_keeps_endpoints_and_interpolates():
    sk = chain()
    n = 31
    angles = np.linspace(0, np.pi / 2, n)
    rot = quat.identity((n, 4))
    rot[:, 1] = quat.from_axis_angle(np.array([0, 0, 1.0]), angles)
    pos = np.stack([np.linspace(0, 3, n), np.zeros(n), np.zeros(n)], axis=1)
    m = Motion(sk, rot, pos, 30.0)
    r = m.resample(60.0)
    assert r.num_frames == 61 and r.fps == 60.0
    np.testing.assert_allclose(quat.angle(r.rotations[:, 1]), np.linspace(0, np.pi / 2, 61), atol=1e-9)
    np.testing.assert_allclose(r.root_positions[:, 0], np.linspace(0, 3, 61), atol=1e-12)
    back = r.resample(30.0)
    np.testing.assert_allclose(back.root_positions, m.root_positions, atol=1e-12)
    assert m.resample(24.0).num_frames == 25


# -- tree walks ----------------------------------------------------------------------------------------

def _walk(parents, mask, j, include_self=True):
    """The nearest masked node at or above j, by the plain loop the helpers replace."""
    j = j if include_self else parents[j]
    while j >= 0 and not mask[j]:
        j = parents[j]
    return j


def test_nearest_ancestor_matches_the_plain_walk_on_random_trees():
    from moma_rt.skeleton import nearest_ancestor

    rng = np.random.default_rng(7)
    for n in (1, 2, 5, 40, 300):
        parents = np.array([-1] + [int(rng.integers(0, j)) for j in range(1, n)])
        for density in (0.0, 0.2, 0.7, 1.0):
            mask = rng.random(n) < density
            for include_self in (True, False):
                expect = [_walk(parents, mask, j, include_self) for j in range(n)]
                assert nearest_ancestor(parents, mask, include_self).tolist() == expect
    # A forest in any order (the slot tree has one root, but the function does not need it).
    parents = np.array([2, -1, -1, 1, 3])
    mask = np.array([False, True, False, False, False])
    assert nearest_ancestor(parents, mask).tolist() == [-1, 1, -1, 1, 1]


def test_skeleton_walks_on_a_small_rig():
    sk = chain()  # root -> a -> b, root -> c
    assert sk.nearest_ancestor([False, True, False, False]).tolist() == [-1, 1, 1, -1]
    assert sk.nearest_ancestor([True, True, False, False], include_self=False).tolist() == [-1, 0, 1, 0]
    groups = sk.inherit(np.array([7, -1, 3, -1]), np.array([True, False, True, False]))
    assert groups.tolist() == [7, 7, 3, 7]
    assert sk.inherit(np.array([0, 5, 0, 0]), [False, True, False, False], default=-9).tolist() == [-9, 5, 5, -9]
    with pytest.raises(InvalidDataError, match="no default"):
        sk.inherit(np.zeros(4), [False, True, False, False])
    with pytest.raises(InvalidDataError, match="4 entries"):
        sk.nearest_ancestor([True, False])
    assert sk.ancestors(2) == [1, 0] and sk.ancestors(0) == [] and sk.ancestors(3) == [0]
    vectors = sk.inherit(np.eye(4)[:, :3], [True, False, True, False])  # rows propagate whole
    np.testing.assert_array_equal(vectors, [[1, 0, 0], [1, 0, 0], [0, 0, 1], [1, 0, 0]])


def test_nearest_ancestor_on_a_10000_deep_chain():
    n = 10_000
    sk = Skeleton(tuple(f"j{i}" for i in range(n)), np.arange(n) - 1, np.tile([0.0, 1.0, 0.0], (n, 1)))
    mask = np.zeros(n, dtype=bool)
    mask[[0, 5000]] = True
    found = sk.nearest_ancestor(mask)
    assert found[4999] == 0 and found[5000] == 5000 and found[-1] == 5000
    assert sk.nearest_ancestor(mask, include_self=False)[5000] == 0
    assert len(sk.ancestors(n - 1)) == n - 1
    assert sk.chain_length(0, n - 1) == pytest.approx(n - 1)


def test_foot_joints_by_name():
    names = ("Hips", "LeftUpLeg", "LeftFoot", "LeftToeBase", "LeftToe_End", "RightFoot", "RightToeBase")
    sk = Skeleton(names, [-1, 0, 1, 2, 3, 0, 5], np.ones((7, 3)))
    assert sk.foot_joints().tolist() == [3, 6]  # toes win; a toe end is no foot
    no_toes = Skeleton(("hips", "l_ankle", "r_foot"), [-1, 0, 0], np.ones((3, 3)))
    assert no_toes.foot_joints().tolist() == [1, 2]
    assert chain().foot_joints().size == 0
