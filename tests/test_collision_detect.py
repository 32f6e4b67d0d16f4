"""Face parts, the pairs never penalised, and detection against the brute-force reference (synthetic)."""

from __future__ import annotations

import numpy as np
import pytest

from moma_rt.errors import InvalidDataError
from moma_rt.runtime.collision import CollisionModel, default_variable_joints
from moma_rt.runtime.collision.parts import (allowed_joint_pairs, hand_groups, joint_distances,
                                             looks_like_finger, normalise_groups)
from moma_rt.runtime.collision.synthetic import bend_motion, capsule_chain
from moma_rt.skeleton import Skeleton


@pytest.fixture(scope="module")
def chain():
    return capsule_chain(num_bones=6, rings_per_bone=8, ring_vertices=16)


def _posed(character, angle_deg):
    m = bend_motion(character, [angle_deg])
    wr, wp = m.fk()
    return character.skin(wr, wp)[0]


def test_straight_chain_has_no_collisions_and_bent_chain_matches_brute_force(chain):
    model = CollisionModel(chain)
    assert model.colliding_pairs(chain.vertices).shape == (0, 2)
    counts = []
    for angle in (30, 55, 65, 75):
        x = _posed(chain, angle)
        fast = model.colliding_pairs(x)
        ref = model.brute_force_pairs(x)
        assert np.array_equal(fast, ref)
        counts.append(fast.shape[0])
    assert counts[0] == 0 and counts[-1] > 100 and counts == sorted(counts)


def test_penalised_pairs_respect_the_exclusions(chain):
    model = CollisionModel(chain)
    x = _posed(chain, 75)
    pairs = model.colliding_pairs(x)
    j = model.face_joint[pairs]
    dist = joint_distances(chain.skeleton)[j[:, 0], j[:, 1]]
    assert np.all(dist > 2)
    assert np.all(pairs[:, 0] < pairs[:, 1])
    # Excluding the colliding joints by name removes exactly their pairs.
    a, b = (chain.skeleton.names[k] for k in j[0])
    model2 = CollisionModel(chain, excluded_pairs=[(a, b)])
    left = model2.colliding_pairs(x)
    jl = model2.face_joint[left]
    assert not np.any(((jl[:, 0] == j[0, 0]) & (jl[:, 1] == j[0, 1])) | ((jl[:, 0] == j[0, 1]) & (jl[:, 1] == j[0, 0])))
    assert left.shape[0] < pairs.shape[0]


def test_rest_contact_filter_uses_the_given_rest_pose(chain):
    m = bend_motion(chain, [75])
    wr, wp = m.fk()
    model = CollisionModel(chain, rest_pose=(wr[0], wp[0]))
    assert model.colliding_pairs(chain.skin(wr[0], wp[0])).shape[0] == 0
    assert model.rest_pairs.size > 100


def test_wider_neighbourhood_removes_more(chain):
    x = _posed(chain, 75)
    n = [CollisionModel(chain, neighbour_hops=h).colliding_pairs(x).shape[0] for h in (1, 3, 4, 5)]
    # Here the colliding joints are 4 and 5 apart: hops 4 keep only the farthest pair, 5 none.
    assert n[0] == n[1] > n[2] > n[3] == 0


def test_joint_distances_and_allowed_pairs():
    names = ("hips", "spine", "chest", "arm", "hand", "index1", "leg")
    parents = np.array([-1, 0, 1, 2, 3, 4, 0])
    sk = Skeleton(names, parents, np.ones((7, 3)))
    d = joint_distances(sk)
    assert d[3, 6] == 4 and d[5, 0] == 5 and d[2, 2] == 0 and np.array_equal(d, d.T)
    groups = normalise_groups(sk, None)
    allowed = allowed_joint_pairs(sk, groups, neighbour_hops=2)
    assert allowed[3, 0] and not allowed[3, 1] and not allowed[4, 2] and allowed[4, 6]
    # Coarse parts: a whole-arm part is still penalised against the torso part beyond two hops.
    coarse = normalise_groups(sk, [0, 0, 0, 1, 1, 1, 2])
    allowed = allowed_joint_pairs(sk, coarse, neighbour_hops=2)
    assert allowed[4, 0] and allowed[4, 1] and not allowed[3, 2] and not allowed[4, 3]
    assert not allowed_joint_pairs(sk, groups, 2, excluded_pairs=[("hand", "leg")])[4, 6]
    with pytest.raises(InvalidDataError):
        allowed_joint_pairs(sk, groups, 2, excluded_pairs=[("nope", "leg")])


def test_default_variables_and_finger_groups():
    names = ("Hips", "Spine", "LeftHand", "LeftHandIndex1", "LeftHandIndex2", "LeftHandThumb1", "Head",
             "HeadTop_End")
    parents = np.array([-1, 0, 1, 2, 3, 2, 1, 6])
    sk = Skeleton(names, parents, np.ones((8, 3)))
    var = default_variable_joints(sk)
    assert [sk.names[v] for v in var] == ["Hips", "Spine", "LeftHand", "Head"]
    assert looks_like_finger("mixamorig:RightHandPinky2") and not looks_like_finger("mixamorig:RightHand")
    g = hand_groups(sk)
    assert g[3] == g[4] == g[5] == g[2] and len(set(g.tolist())) == 5


def test_model_requires_a_mesh():
    sk = Skeleton(("a",), np.array([-1]), np.zeros((1, 3)))
    from moma_rt.character import Character
    with pytest.raises(InvalidDataError):
        CollisionModel(Character(sk))


def test_degenerate_faces_never_collide(chain):
    # Collapse a face that collides when bent: it disappears from the pairs, the rest stays.
    x = _posed(chain, 75)
    model = CollisionModel(chain)
    pairs = model.colliding_pairs(x)
    f = int(pairs[0, 0])
    faces = chain.faces.copy()
    faces[f] = [faces[f, 0], faces[f, 0], faces[f, 1]]
    from dataclasses import replace
    flat = replace(chain, faces=faces)
    got = CollisionModel(flat).colliding_pairs(x)
    assert not np.any(got == f) and got.shape[0] > 0
