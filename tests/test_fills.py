"""The heuristic fills (moma_rt.fills): each is exact on the synthetic cases it should be exact on."""

from __future__ import annotations

import numpy as np
import pytest

from moma_rt import quat
from moma_rt.fills import (BETWEEN_CHILD_SHARE, FINGER_BEND_SHARE, between_child_share, chain_children, chain_fill,
                           coupling_from_json, coupling_to_json, fit_finger_coupling, heuristic_fill,
                           mean_local_rotations, same_chain_as_parent, temporal_fill, whole_fingers)
from moma_rt.slots import default_slots

SLOTS = default_slots()
S = SLOTS.num_slots


def idx(name: str) -> int:
    return SLOTS.index(name)


def random_rotations(shape, seed=0, scale=0.6):
    rng = np.random.default_rng(seed)
    return quat.from_rotvec(rng.normal(scale=scale, size=tuple(shape) + (3,)))


def same_rotation(a, b, atol=1e-9):
    """Equal as rotations (q and -q alike)."""
    d = np.abs(np.sum(np.asarray(a) * np.asarray(b), axis=-1))
    np.testing.assert_allclose(d, 1.0, atol=atol)


# --------------------------------------------------------------------------------------------------------
# temporal_fill

def test_temporal_fill_is_exact_on_a_constant_speed_rotation():
    """A slot turning at constant angular speed about one axis: the slerp over a gap is the truth."""
    t = 40
    angles = np.linspace(0.0, 2.0, t)
    track = quat.from_axis_angle(np.broadcast_to([0.0, 0.0, 1.0], (t, 3)), angles)
    rot = np.broadcast_to(quat.identity(), (t, S, 4)).copy()
    rot[:, idx("lower_arm_l")] = track
    observed = np.ones((t, S), dtype=bool)
    observed[5:17, idx("lower_arm_l")] = False
    observed[30:33, idx("lower_arm_l")] = False
    filled, seen = temporal_fill(np.where(observed[..., None], rot, 0.0), observed)
    same_rotation(filled, rot)
    assert seen.all()


def test_temporal_fill_holds_the_nearest_frame_at_the_ends_and_keeps_observed_entries():
    t = 12
    rot = random_rotations((t, S))
    observed = np.ones((t, S), dtype=bool)
    observed[:4, idx("hand_r")] = False   # before the first observation: held at frame 4
    observed[9:, idx("hand_r")] = False   # after the last: held at frame 8
    filled, _ = temporal_fill(rot, observed)
    same_rotation(filled[:4, idx("hand_r")], np.broadcast_to(rot[4, idx("hand_r")], (4, 4)))
    same_rotation(filled[9:, idx("hand_r")], np.broadcast_to(rot[8, idx("hand_r")], (3, 4)))
    np.testing.assert_array_equal(filled[observed], rot[observed])


def test_temporal_fill_leaves_never_observed_slots_and_says_so():
    rot = random_rotations((10, S))
    observed = np.ones((10, S), dtype=bool)
    observed[:, idx("tail1")] = False
    filled, seen = temporal_fill(rot, observed)
    assert not seen[idx("tail1")] and seen.sum() == S - 1
    np.testing.assert_array_equal(filled[:, idx("tail1")], rot[:, idx("tail1")])


def test_temporal_fill_works_on_batches_like_one_by_one():
    rot = random_rotations((3, 16, S), seed=2)
    rng = np.random.default_rng(3)
    observed = rng.random((3, 16, S)) > 0.4
    batched, seen = temporal_fill(rot, observed)
    for b in range(3):
        one, one_seen = temporal_fill(rot[b], observed[b])
        np.testing.assert_allclose(batched[b], one, atol=1e-12)
        np.testing.assert_array_equal(seen[b], one_seen)


# --------------------------------------------------------------------------------------------------------
# chain_fill

def test_chain_structure():
    below = chain_children(SLOTS)
    assert [SLOTS.names[c] for c in below[idx("spine")] if c >= 0] == ["spine1", "spine2", "neck", "head"]
    assert [SLOTS.names[c] for c in below[idx("index1_l")] if c >= 0] == ["index2_l", "index3_l"]
    same = same_chain_as_parent(SLOTS)
    assert same[idx("index3_l")] and same[idx("spine1")] and same[idx("tail2")]
    assert not same[idx("index1_l")] and not same[idx("neck")] and not same[idx("spine")]


def test_nearest_parent_copies_the_bend_of_the_last_link_down_a_chain():
    """index2 and index3 missing: each bends relative to its parent as index1 bends relative to the hand."""
    t = 5
    rot = random_rotations((t, S), seed=4)
    seen = np.ones(S, dtype=bool)
    seen[[idx("index2_l"), idx("index3_l")]] = False
    out = chain_fill(rot, seen, SLOTS)
    local1 = quat.mul(quat.conj(rot[:, idx("hand_l")]), rot[:, idx("index1_l")])
    same_rotation(out[:, idx("index2_l")], quat.mul(rot[:, idx("index1_l")], local1))
    same_rotation(out[:, idx("index3_l")], quat.mul(out[:, idx("index2_l")], local1))
    # Seen slots are untouched.
    np.testing.assert_array_equal(out[:, seen], rot[:, seen])


def test_with_a_mean_pose_a_copied_finger_bend_is_shrunk_half_way_toward_it():
    """index2 and index3 missing, a mean pose given: each takes the slerp from its mean local rotation to
    the bend of the link above, at FINGER_BEND_SHARE; exact for a finger curled evenly at the mean pose."""
    t = 4
    rot = random_rotations((t, S), seed=10)
    mean = random_rotations((S,), seed=11, scale=0.3)
    seen = np.ones(S, dtype=bool)
    seen[[idx("index2_l"), idx("index3_l")]] = False
    out = chain_fill(rot, seen, SLOTS, mean)
    hand, index1 = rot[:, idx("hand_l")], rot[:, idx("index1_l")]
    local1 = quat.mul(quat.conj(hand), index1)
    share = np.full((t, 1), FINGER_BEND_SHARE)
    index2 = quat.mul(index1, quat.slerp(np.broadcast_to(mean[idx("index2_l")], (t, 4)), local1, share))
    same_rotation(out[:, idx("index2_l")], index2)
    local2 = quat.mul(quat.conj(index1), index2)
    same_rotation(out[:, idx("index3_l")],
                  quat.mul(index2, quat.slerp(np.broadcast_to(mean[idx("index3_l")], (t, 4)), local2, share)))
    # A finger curled evenly, at the mean pose: the fill is the truth.
    even = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), 0.4)
    mean[[idx("index2_l"), idx("index3_l")]] = even
    rot[:, idx("index1_l")] = quat.mul(hand, np.broadcast_to(even, (t, 4)))
    out = chain_fill(rot, seen, SLOTS, mean)
    same_rotation(out[:, idx("index2_l")], quat.mul(rot[:, idx("index1_l")], np.broadcast_to(even, (t, 4))))
    same_rotation(out[:, idx("index3_l")], quat.mul(out[:, idx("index2_l")], np.broadcast_to(even, (t, 4))))
    # The spine keeps its whole bend with a mean pose too.
    seen = np.ones(S, dtype=bool)
    seen[[idx("spine1"), idx("spine2")]] = False
    out = chain_fill(rot, seen, SLOTS, mean)
    spine, hips = rot[:, idx("spine")], rot[:, idx("hips")]
    same_rotation(out[:, idx("spine1")], quat.mul(spine, quat.mul(quat.conj(hips), spine)))


def even_spine(t: int, bend_per_link: np.ndarray) -> np.ndarray:
    """Identity everywhere but the spine, bending by the same angle at every link from the hips up. (T, S, 4)"""
    axis = np.broadcast_to([1.0, 0.0, 0.0], (t, 3))
    rot = np.broadcast_to(quat.identity(), (t, S, 4)).copy()
    for k, name in enumerate(("spine", "spine1", "spine2", "neck")):
        rot[:, idx(name)] = quat.from_axis_angle(axis, bend_per_link * (k + 1))
    return rot


def test_a_missing_link_with_the_next_one_seen_lies_half_way():
    """spine1 missing, spine2 seen: half way on the slerp, exact for a spine bending evenly."""
    t = 4
    rot = even_spine(t, np.linspace(0.1, 0.5, t))
    seen = np.ones(S, dtype=bool)
    seen[idx("spine1")] = False
    out = chain_fill(np.where(seen[None, :, None], rot, 0.0), seen, SLOTS)
    same_rotation(out[:, idx("spine1")], rot[:, idx("spine1")])


def test_with_a_mean_pose_a_missing_link_lies_between_what_its_parent_and_its_child_say():
    """spine1 missing, spine2 seen, a mean pose given: spine1 is on the slerp from spine times spine1's mean
    local rotation to spine2 times the inverse of spine2's, at spine1's share; exact for a spine at its mean
    pose, whatever the hips do."""
    t = 4
    mean = random_rotations((S,), seed=14, scale=0.3)
    rot = random_rotations((t, S), seed=15)
    seen = np.ones(S, dtype=bool)
    seen[idx("spine1")] = False
    out = chain_fill(rot, seen, SLOTS, mean)
    spine, spine2 = rot[:, idx("spine")], rot[:, idx("spine2")]
    from_parent = quat.mul(spine, np.broadcast_to(mean[idx("spine1")], (t, 4)))
    from_child = quat.mul(spine2, np.broadcast_to(quat.conj(mean[idx("spine2")]), (t, 4)))
    same_rotation(out[:, idx("spine1")], quat.slerp(from_parent, from_child,
                                                    np.full((t, 1), between_child_share("spine1"))))
    # At the mean pose both estimates are the truth.
    rot[:, idx("spine1")] = quat.mul(spine, np.broadcast_to(mean[idx("spine1")], (t, 4)))
    rot[:, idx("spine2")] = quat.mul(rot[:, idx("spine1")], np.broadcast_to(mean[idx("spine2")], (t, 4)))
    out = chain_fill(np.where(seen[None, :, None], rot, 0.0), seen, SLOTS, mean)
    same_rotation(out[:, idx("spine1")], rot[:, idx("spine1")])


@pytest.mark.parametrize("name", ["clavicle_l", "lower_arm_r", "upper_leg_l", "tail2"])
def test_each_missing_link_lies_at_its_own_share_between_its_parent_and_child(name, monkeypatch):
    """Rule 1's share can be set per slot (``BETWEEN_CHILD_SHARES``, stop 27): with the shares stop 27 fitted,
    a clavicle sits near what its parent says (0.4 toward the upper arm's estimate), a forearm at what its
    hand says (1.0); a slot not listed (a tail link) keeps the common 0.7."""
    import moma_rt.fills as fills_module
    fitted = {"clavicle_l": 0.4, "lower_arm_r": 1.0, "upper_leg_l": 0.4}
    monkeypatch.setattr(fills_module, "BETWEEN_CHILD_SHARES", fitted)
    t = 3
    mean = random_rotations((S,), seed=24, scale=0.3)
    rot = random_rotations((t, S), seed=25)
    s = idx(name)
    child = int(chain_children(SLOTS)[s, 0])
    seen = np.ones(S, dtype=bool)
    seen[s] = False
    out = chain_fill(rot, seen, SLOTS, mean)
    parent = rot[:, int(SLOTS.parents[s])]
    from_parent = quat.mul(parent, np.broadcast_to(mean[s], (t, 4)))
    from_child = quat.mul(rot[:, child], np.broadcast_to(quat.conj(mean[child]), (t, 4)))
    share = fitted.get(name, BETWEEN_CHILD_SHARE)
    assert between_child_share(name) == share
    same_rotation(out[:, s], quat.slerp(from_parent, from_child, np.full((t, 1), share)))
    if share == 1.0:
        same_rotation(out[:, s], from_child)


def test_two_missing_spine_links_take_the_spine_bend_then_lie_half_way_to_the_neck():
    """spine1 and spine2 missing, neck seen: spine1 bends as spine does, spine2 lies half way from it to the
    neck; both exact for a spine bending evenly."""
    t = 5
    rot = even_spine(t, np.linspace(0.1, 0.4, t))
    seen = np.ones(S, dtype=bool)
    seen[[idx("spine1"), idx("spine2")]] = False
    out = chain_fill(np.where(seen[None, :, None], rot, 0.0), seen, SLOTS)
    same_rotation(out[:, idx("spine1")], rot[:, idx("spine1")])
    same_rotation(out[:, idx("spine2")], rot[:, idx("spine2")])
    # Any pose: spine1 continues spine's bend, not the slerp toward the neck two links up.
    rot = random_rotations((t, S), seed=9)
    out = chain_fill(np.where(seen[None, :, None], rot, 0.0), seen, SLOTS)
    hips, spine, neck = (rot[:, idx(n)] for n in ("hips", "spine", "neck"))
    spine1 = quat.mul(spine, quat.mul(quat.conj(hips), spine))
    same_rotation(out[:, idx("spine1")], spine1)
    same_rotation(out[:, idx("spine2")], quat.slerp(spine1, neck, np.full((t, 1), 0.5)))


def test_a_gap_with_no_bend_above_it_lies_on_the_slerp_to_the_next_seen_link():
    """spine, spine1 and spine2 missing: spine has no bend to copy (the hips have no parent), so it lies 1/4
    of the way from the hips to the neck; spine1 then continues its bend and spine2 lies half way to the
    neck. Exact for a spine bending evenly."""
    t = 3
    rot = even_spine(t, np.linspace(0.1, 0.3, t))
    seen = np.ones(S, dtype=bool)
    seen[[idx("spine"), idx("spine1"), idx("spine2")]] = False
    out = chain_fill(np.where(seen[None, :, None], rot, 0.0), seen, SLOTS)
    for name in ("spine", "spine1", "spine2"):
        same_rotation(out[:, idx(name)], rot[:, idx(name)])


def test_a_link_left_at_its_fallback_is_where_the_slerp_below_it_starts():
    """upper_arm .. middle2 missing, middle3 seen: upper_arm (nothing seen within four links) takes the
    fallback; lower_arm is 1/5 of the way from that fallback to middle3, not from the clavicle."""
    t = 3
    rot = random_rotations((t, S), seed=12)
    mean = random_rotations((S,), seed=13, scale=0.3)
    gone = ["upper_arm_r", "lower_arm_r", "hand_r", "middle1_r", "middle2_r"]
    seen = np.ones(S, dtype=bool)
    seen[[idx(n) for n in gone]] = False
    out = chain_fill(rot, seen, SLOTS, mean)
    upper = quat.mul(rot[:, idx("clavicle_r")], np.broadcast_to(mean[idx("upper_arm_r")], (t, 4)))
    same_rotation(out[:, idx("upper_arm_r")], upper)
    same_rotation(out[:, idx("lower_arm_r")], quat.slerp(upper, rot[:, idx("middle3_r")], np.full((t, 1), 0.2)))


def test_nothing_on_the_chain_falls_back_to_rest_or_to_the_given_mean_pose():
    t = 3
    rot = random_rotations((t, S), seed=5)
    fingers = [i for i, k in enumerate(SLOTS.kinds) if k == "finger"]
    seen = np.ones(S, dtype=bool)
    seen[fingers] = False
    rest = chain_fill(rot, seen, SLOTS)
    for f in fingers:  # at rest, every finger link turns with the hand
        same_rotation(rest[:, f], rot[:, idx("hand_l" if f < idx("clavicle_r") else "hand_r")])
    mean = random_rotations((S,), seed=6, scale=0.3)
    posed = chain_fill(rot, seen, SLOTS, mean)
    for f in fingers:
        same_rotation(posed[:, f], quat.mul(posed[:, SLOTS.parents[f]], mean[f]))


def test_heuristic_fill_keeps_observed_entries_and_fills_everything_with_unit_quaternions():
    rot = random_rotations((2, 20, S), seed=7)
    rng = np.random.default_rng(8)
    observed = rng.random((2, 20, S)) > 0.3
    observed[..., idx("hips")] = True
    observed[0, :, idx("thumb1_r")] = False  # absent for the whole clip in the first sample only
    junk = np.where(observed[..., None], rot, 7.0)  # what the unobserved entries hold must not matter
    out = heuristic_fill(junk, observed, SLOTS)
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0, atol=1e-9)
    np.testing.assert_allclose(out[observed], rot[observed], atol=1e-12)
    again = heuristic_fill(np.where(observed[..., None], rot, -3.0), observed, SLOTS)
    np.testing.assert_allclose(out, again, atol=1e-12)


def test_heuristic_fill_takes_a_per_slot_mask_for_the_whole_clip():
    rot = random_rotations((6, S), seed=9)
    present = np.ones(S, dtype=bool)
    present[idx("toe_l")] = False
    a = heuristic_fill(rot, present, SLOTS)
    b = heuristic_fill(rot, np.broadcast_to(present, (6, S)), SLOTS)
    np.testing.assert_allclose(a, b, atol=1e-12)


def test_mean_local_rotations_recovers_a_constant_pose():
    """Clips holding one local pose give that pose as the mean; slots no clip has stay at the identity."""
    local = random_rotations((S,), seed=10, scale=0.4)
    world = np.zeros((S, 4))
    for s in range(S):
        p = SLOTS.parents[s]
        world[s] = local[s] if p < 0 else quat.mul(world[p], local[s])
    clip = np.broadcast_to(world, (8, S, 4))
    present = np.ones(S, dtype=bool)
    present[idx("tail1"):] = False
    mean = mean_local_rotations([clip, clip[:3]], [present, present], SLOTS)
    has = present & (SLOTS.parents >= 0)
    same_rotation(mean[has], local[has], atol=1e-9)
    np.testing.assert_allclose(mean[~present], quat.identity((int((~present).sum()),)))


@pytest.mark.parametrize("lead", [(), (3,)])
def test_fills_are_shaped_like_their_input(lead):
    rot = random_rotations(lead + (7, S))
    observed = np.ones(lead + (7, S), dtype=bool)
    assert heuristic_fill(rot, observed, SLOTS).shape == rot.shape


def test_unsupported_leaves_are_groups_the_source_has_nothing_of():
    """One hand's fingers, the face (jaw, eyes) and the tail count as a group: a group with any slot seen
    is supported; body and end slots never count."""
    from moma_rt.fills import unsupported_leaves
    from moma_rt.slots import default_slots
    slots = default_slots()
    kinds, groups = np.array(slots.kinds), np.array(slots.groups)
    seen = kinds == "body"
    seen[slots.index("eye_l")] = True
    seen[slots.index("pinky3_r")] = True
    out = unsupported_leaves(seen, slots)
    assert np.array_equal(out, ((groups == "hand_l") & (kinds == "finger")) | (kinds == "tail"))
    assert not unsupported_leaves(np.ones(slots.num_slots, dtype=bool), slots).any()
    assert np.array_equal(unsupported_leaves(np.zeros(slots.num_slots, dtype=bool), slots),
                          np.isin(kinds, ["finger", "face", "tail"]))


def test_served_as_fill_adds_the_toes_the_source_never_has():
    """Toes and toe ends absent from the source are served as the fill (the network's were worse on Mixamo
    rigs); a toe the source has is the source's, and a foot is never on the list."""
    from moma_rt.fills import served_as_fill, unsupported_leaves
    from moma_rt.slots import default_slots
    slots = default_slots()
    kinds = np.array(slots.kinds)
    seen = kinds == "body"
    seen[[slots.index("toe_l"), slots.index("toe_r"), slots.index("toe_end_r")]] = False
    seen[slots.index("toe_r")] = True
    out = served_as_fill(seen, slots)
    toes = {slots.names[s] for s in np.flatnonzero(out & ~unsupported_leaves(seen, slots))}
    assert toes == {"toe_l", "toe_end_l", "toe_end_r"}
    assert not out[slots.index("foot_l")] and not out[slots.index("toe_r")]  # seen
    seen[[slots.index("head"), slots.index("foot_r")]] = False
    assert served_as_fill(seen, slots)[[slots.index("head"), slots.index("foot_r")]].all()
    assert not served_as_fill(np.ones(slots.num_slots, dtype=bool), slots).any()


def test_served_as_fill_adds_the_finger_links_under_a_seen_one():
    """P1's distal links: a hand whose first finger links the source has, and not links 2 and 3. The missing
    links are served as the fill (the network's were worse on training clips too); the seen first links,
    the hand and the other hand's complete fingers are not on the list."""
    from moma_rt.fills import served_as_fill
    from moma_rt.slots import default_slots
    slots = default_slots()
    names = np.array(slots.names)
    seen = np.ones(slots.num_slots, dtype=bool)
    distal_l = np.array([n.endswith("_l") and n[:-2].rstrip("123") in ("thumb", "index", "middle", "ring", "pinky")
                         and n[-3] in "23" for n in names])
    seen[distal_l] = False
    out = served_as_fill(seen, slots)
    assert set(names[out]) == set(names[distal_l]) and len(names[out]) == 10
    assert not out[slots.index("index1_l")] and not out[slots.index("hand_l")] and not out[slots.index("index3_r")]


def test_spine1_and_spine2_both_missing_are_served_between_the_spine_and_neck():
    """P1's spine links (spine1 and spine2 missing, spine and neck seen): both are served on the spine-to-neck
    slerp (served_between), not as the chain fill; with the neck missing too they are the fill; spine1
    missing alone (a Bandai skeleton) is served between the spine and spine2 (since stop 31), on a target that
    has it; spine2 missing alone is neither, and a seen spine2 is the source's."""
    from moma_rt.fills import served_as_fill, served_between
    from moma_rt.slots import default_slots
    slots = default_slots()
    body = np.array(slots.kinds) != "tail"
    i1, i2, neck = slots.index("spine1"), slots.index("spine2"), slots.index("neck")
    both = body.copy()
    both[[i1, i2]] = False
    assert list(np.flatnonzero(served_between(both, slots))) == [i1, i2]
    assert not (served_as_fill(both, slots) & body).any()
    no_neck = both.copy()
    no_neck[neck] = False
    assert not served_between(no_neck, slots).any()
    assert served_as_fill(no_neck, slots)[[i1, i2]].all()
    for alone in (i1, i2):
        one = body.copy()
        one[alone] = False
        assert not served_as_fill(one, slots)[[i1, i2]].any()
        assert list(np.flatnonzero(served_between(one, slots))) == ([i1] if alone == i1 else [])
    one = body.copy()
    one[i1] = False
    no_spine1 = np.ones(len(body), dtype=bool)
    no_spine1[i1] = False
    assert not served_between(one, slots, no_spine1).any()


def test_spine1_alone_is_served_half_way_between_the_spine_and_spine2_turns_from_rest():
    """Spine1 missing, spine and spine2 seen: spine1 turns from its rest half way between the spine's turn and
    spine2's (exact on a rig with a rest curve), whatever the neck and clavicles do, in a batch and alone."""
    from moma_rt.fills import spine_links_between
    rng = np.random.default_rng(41)
    rest = quat.normalize(quat.identity((S,)) + 0.3 * rng.normal(size=(S, 4)))
    rot = quat.normalize(rng.normal(size=(2, 5, S, 4)))
    seen = np.ones((2, 1, S), dtype=bool)
    seen[:, 0, idx("spine1")] = False
    out = spine_links_between(rot, seen, SLOTS, target_rest=rest[None, None])
    turn = quat.mul(rot, quat.conj(rest))
    want = quat.mul(quat.slerp(turn[..., idx("spine"), :], turn[..., idx("spine2"), :], 0.5), rest[idx("spine1")])
    np.testing.assert_allclose(quat.standardize(out[..., idx("spine1"), :]), quat.standardize(want), atol=1e-10)
    others = np.ones(S, dtype=bool)
    others[idx("spine1")] = False
    np.testing.assert_array_equal(out[..., others, :], rot[..., others, :])
    np.testing.assert_allclose(spine_links_between(rot[0], seen[0, 0], SLOTS, target_rest=rest), out[0])


def test_spine_links_between_without_clavicles_are_a_third_and_two_thirds_of_the_way_from_spine_to_neck():
    """Without the clavicles (and the target's rest at the canonical T-pose) the links are stop 30's slerp.
    Exact on a batch of windows ((B, 1, S) masks, as training serves them) and on one clip ((S,)): rows
    whose source has spine1 get nothing new, and no slot other than spine1 and spine2 changes."""
    from moma_rt.fills import spine_links_between
    rng = np.random.default_rng(7)
    rot = quat.normalize(rng.normal(size=(3, 5, S, 4)))
    seen = np.ones((3, 1, S), dtype=bool)
    seen[[0, 2], 0, idx("spine1")] = seen[[0, 2], 0, idx("spine2")] = False
    seen[:, 0, idx("clavicle_l")] = False
    seen[1, 0, idx("spine2")] = False
    out = spine_links_between(rot, seen, SLOTS)
    spine, neck = rot[..., idx("spine"), :], rot[..., idx("neck"), :]
    for name, share in (("spine1", 1 / 3), ("spine2", 2 / 3)):
        want = quat.slerp(spine[[0, 2]], neck[[0, 2]], share)
        np.testing.assert_allclose(quat.standardize(out[[0, 2], :, idx(name)]), quat.standardize(want), atol=1e-12)
    others = np.ones(S, dtype=bool)
    others[[idx("spine1"), idx("spine2")]] = False
    np.testing.assert_array_equal(out[:, :, others], rot[:, :, others])
    np.testing.assert_array_equal(out[1], rot[1])
    np.testing.assert_allclose(spine_links_between(rot[0], seen[0, 0], SLOTS), out[0])
    full = np.ones(S, dtype=bool)
    one = rot[0]
    assert spine_links_between(one, full, SLOTS) is one
    # A target without spine1 (a Bandai rig) keeps the chain fill for its one link: nothing served between,
    # and served_as_fill names spine2 again.
    from moma_rt.fills import served_as_fill, served_between
    target = np.ones(S, dtype=bool)
    target[idx("spine1")] = False
    assert spine_links_between(one, seen[0, 0], SLOTS, target) is one
    assert not served_between(seen[0, 0], SLOTS, target).any()
    assert served_as_fill(seen[0, 0], SLOTS, target)[idx("spine2")]
    assert not served_as_fill(seen[0, 0], SLOTS)[idx("spine2")]
    batch_target = np.broadcast_to(target, seen.shape)
    np.testing.assert_array_equal(spine_links_between(rot, seen, SLOTS, batch_target), rot)


def _bent_spine(rng, t: int = 6, bend_deg: float = 40.0):
    """Slot rotations of a spine bent evenly over spine1 and spine2 on a rig with a random rest curve:
    every joint's world turn from its rest (``R P^-1``) is the spine's, times half the bend for spine1 and
    the whole bend for spine2, the neck and both clavicles (rigid on spine2). Returns (rotations, rest, bend
    as a world rotation vector per frame)."""
    rest = quat.normalize(quat.identity((S,)) + 0.3 * rng.normal(size=(S, 4)))
    spine_turn = quat.normalize(rng.normal(size=(t, 4)))
    axis = rng.normal(size=(t, 3))
    bend = np.radians(bend_deg) * axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    turns = np.repeat(spine_turn[:, None], S, axis=1)
    for name, share in (("spine1", 0.5), ("spine2", 1.0), ("neck", 1.0), ("clavicle_l", 1.0), ("clavicle_r", 1.0)):
        turns[:, idx(name)] = quat.mul(quat.from_rotvec(share * bend), spine_turn)
    return quat.mul(turns, rest), rest, bend


def test_spine_links_between_recover_a_bend_the_neck_and_clavicles_agree_on():
    """Exact where the rule's model holds: a spine bent evenly, the neck and clavicles rigid on spine2, on a
    rig with its own rest curve: spine2 takes the whole bend and spine1 half, faded in by
    |b|^2 / (|b|^2 + SPINE_BEND_SOFT^2) (documented), and the result does not depend on the heading."""
    from moma_rt.fills import SPINE_BEND_SOFT, spine_links_between
    rng = np.random.default_rng(11)
    rot, rest, bend = _bent_spine(rng)
    seen = np.ones(S, dtype=bool)
    seen[[idx("spine1"), idx("spine2")]] = False
    given = rot.copy()
    given[:, [idx("spine1"), idx("spine2")]] = quat.identity()  # what the source does not say
    out = spine_links_between(given, seen, SLOTS, target_rest=rest)
    size = np.linalg.norm(bend, axis=-1, keepdims=True)
    fade = size ** 2 / (size ** 2 + SPINE_BEND_SOFT ** 2)
    spine_turn = quat.mul(rot[:, idx("spine")], quat.conj(rest[idx("spine")]))
    for name, share in (("spine1", 0.5), ("spine2", 1.0)):
        want = quat.mul(quat.mul(quat.from_rotvec(share * fade * bend), spine_turn), rest[idx(name)])
        np.testing.assert_allclose(quat.standardize(out[:, idx(name)]), quat.standardize(want), atol=1e-10)
    # Without the fade the truth itself: at a large bend the fade is near 1.
    np.testing.assert_allclose(quat.angle(quat.mul(quat.conj(out[:, idx("spine2")]), rot[:, idx("spine2")])),
                               (1 - fade[:, 0]) * np.radians(40.0), atol=1e-9)
    # Heading: turning every slot about the vertical turns the result the same way.
    yaw = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.full((len(rot), 1), 0.7))
    turned = spine_links_between(quat.mul(yaw, given), seen, SLOTS, target_rest=rest)
    np.testing.assert_allclose(quat.standardize(turned), quat.standardize(quat.mul(yaw, out)), atol=1e-10)


def test_spine_links_between_ignore_shrugs_and_head_turns():
    """A shrug (the clavicles turned opposite ways, symmetrically) and a head turn (the neck alone) are not a
    bent spine: with the spine straight over its rest curve, spine1 and spine2 keep the spine's turn from
    rest exactly, whatever the shrug; on a bent spine a shrug changes nothing."""
    from moma_rt.fills import spine_links_between
    rng = np.random.default_rng(12)
    rot, rest, bend = _bent_spine(rng, bend_deg=0.0)
    seen = np.ones(S, dtype=bool)
    seen[[idx("spine1"), idx("spine2")]] = False
    spine_turn = quat.mul(rot[:, idx("spine")], quat.conj(rest[idx("spine")]))
    shrug = quat.from_rotvec(np.radians(25.0) * np.array([0.0, 0.0, 1.0]) * np.ones((len(rot), 1)))
    head = quat.from_rotvec(np.radians(50.0) * np.array([0.3, 0.9, 0.1]) * np.ones((len(rot), 1)))
    moved = rot.copy()
    for name, turn in (("clavicle_l", shrug), ("clavicle_r", quat.conj(shrug)), ("neck", head)):
        moved[:, idx(name)] = quat.mul(turn, moved[:, idx(name)])
    out = spine_links_between(moved, seen, SLOTS, target_rest=rest)
    for name in ("spine1", "spine2"):
        np.testing.assert_allclose(quat.standardize(out[:, idx(name)]),
                                   quat.standardize(quat.mul(spine_turn, rest[idx(name)])), atol=1e-10)
    rot, rest, bend = _bent_spine(rng)
    shrugged = rot.copy()
    for name, turn in (("clavicle_l", shrug), ("clavicle_r", quat.conj(shrug))):
        # the shrug about the bent chest's own forward axis
        chest = quat.mul(quat.from_rotvec(bend), quat.mul(rot[:, idx("spine")], quat.conj(rest[idx("spine")])))
        local = quat.mul(quat.mul(chest, turn), quat.conj(chest))
        shrugged[:, idx(name)] = quat.mul(local, shrugged[:, idx(name)])
    links = [idx("spine1"), idx("spine2")]
    np.testing.assert_allclose(
        quat.standardize(spine_links_between(shrugged, seen, SLOTS, target_rest=rest)[:, links]),
        quat.standardize(spine_links_between(rot, seen, SLOTS, target_rest=rest)[:, links]), atol=1e-10)


def test_served_as_fill_on_a_batch_is_row_by_row():
    """Training scores a batch of windows at once ((B, 1, S) masks): the same slots as one call per row."""
    from moma_rt.fills import served_as_fill
    rng = np.random.default_rng(2)
    seen = rng.random((6, 1, S)) > 0.4
    seen[0] = True
    seen[1, 0, [idx("spine1"), idx("spine2")]] = False
    batch = served_as_fill(seen, SLOTS)
    assert batch.shape == seen.shape
    for row in range(6):
        np.testing.assert_array_equal(batch[row, 0], served_as_fill(seen[row, 0], SLOTS))
    assert not batch[0].any() and batch[1, 0, [idx("spine1"), idx("spine2")]].all()


def test_a_missing_neck_is_served_at_rest_only_between_an_observed_spine2_and_head():
    """fills.served_at_rest: the neck, only when the source has it in no frame but has spine2 and the head
    (a rig without a neck); with either of them missing too it stays the network's. served_as_fill never
    claims it, so the two rules never both claim a slot."""
    from moma_rt.fills import served_as_fill, served_at_rest
    body = np.array(SLOTS.kinds) != "tail"
    assert not served_at_rest(body, SLOTS).any()
    no_neck = body.copy()
    no_neck[idx("neck")] = False
    rest = served_at_rest(no_neck, SLOTS)
    assert list(np.flatnonzero(rest)) == [idx("neck")]
    assert not (served_as_fill(no_neck, SLOTS) & rest).any()
    for also in ("head", "spine2"):
        fewer = no_neck.copy()
        fewer[idx(also)] = False
        assert not served_at_rest(fewer, SLOTS).any(), also
        assert not served_as_fill(fewer, SLOTS)[idx("neck")], also
    assert not served_at_rest(np.zeros(S, dtype=bool), SLOTS).any()
    assert served_at_rest(np.stack([body, no_neck]), SLOTS)[:, idx("neck")].tolist() == [False, True]


# --------------------------------------------------------------------------------------------------------
# finger coupling (fit_finger_coupling)

def _coupled_hand(frames: int, seed: int, a2: np.ndarray, b2: np.ndarray, a3: np.ndarray, b3: np.ndarray):
    """Canonical rotations whose index finger follows an exact linear law in rotation vectors:
    rotvec(local index2) = rotvec(local index1) @ a2 + b2, rotvec(local index3) = ... @ a3 + b3.
    Everything else random. (T, S, 4)"""
    rng = np.random.default_rng(seed)
    rot = random_rotations((frames, S), seed)
    x1 = rng.normal(scale=0.4, size=(frames, 3))
    hand = rot[:, idx("hand_l")]
    rot[:, idx("index1_l")] = quat.mul(hand, quat.from_rotvec(x1))
    rot[:, idx("index2_l")] = quat.mul(rot[:, idx("index1_l")], quat.from_rotvec(x1 @ a2 + b2))
    rot[:, idx("index3_l")] = quat.mul(rot[:, idx("index2_l")], quat.from_rotvec(x1 @ a3 + b3))
    return rot


def _finger_law(seed=3):
    rng = np.random.default_rng(seed)
    return (0.7 * np.eye(3) + rng.normal(scale=0.1, size=(3, 3)), np.array([0.0, 0.0, 0.3]),
            0.4 * np.eye(3) + rng.normal(scale=0.1, size=(3, 3)), np.array([0.1, 0.0, 0.2]))


def test_the_finger_coupling_is_exact_on_fingers_that_follow_a_linear_law():
    """Links 2 and 3 of the index follow an exact linear law of link 1's bend (rotation vectors); fitted with
    no ridge on some clips, the coupled fill reproduces both links on another clip where they are absent, and
    rule 2 alone does not."""
    law = _finger_law()
    clips = [_coupled_hand(120, seed, *law) for seed in (1, 2)]
    present = [np.ones(S, dtype=bool)] * 2
    mean = quat.identity((S,))
    coupling = fit_finger_coupling(clips, present, SLOTS, mean, ridge=0.0, mirrored=False)
    assert {(idx("index2_l"), idx("index1_l")), (idx("index3_l"), idx("index1_l")),
            (idx("index3_l"), idx("index2_l"))} <= set(coupling)
    truth = _coupled_hand(30, 9, *law)
    seen = np.ones(S, dtype=bool)
    seen[[idx("index2_l"), idx("index3_l")]] = False
    coupled = chain_fill(truth, seen, SLOTS, mean, coupling)
    same_rotation(coupled[:, idx("index2_l")], truth[:, idx("index2_l")], atol=1e-9)
    same_rotation(coupled[:, idx("index3_l")], truth[:, idx("index3_l")], atol=1e-9)
    plain = chain_fill(truth, seen, SLOTS, mean)
    assert quat.angle(quat.mul(quat.conj(plain[:, idx("index3_l")]), truth[:, idx("index3_l")])).mean() > 0.05
    # Link 3 alone absent: it follows the law through its seen parent (the pair index3 < index2).
    seen3 = np.ones(S, dtype=bool)
    seen3[idx("index3_l")] = False
    same_rotation(chain_fill(truth, seen3, SLOTS, mean, coupling)[:, idx("index3_l")], truth[:, idx("index3_l")],
                  atol=1e-9)


def test_a_heavy_ridge_leaves_rule_two_as_written():
    """The ridge pulls the fit toward rule 2 linearised; with the identity as the mean pose rule 2 takes half
    the parent's rotation vector, exactly linear, so a huge ridge gives rule 2's fill."""
    law = _finger_law()
    clips = [_coupled_hand(60, 1, *law)]
    mean = quat.identity((S,))
    coupling = fit_finger_coupling(clips, [np.ones(S, dtype=bool)], SLOTS, mean, ridge=1e9)
    truth = _coupled_hand(20, 4, *law)
    seen = np.ones(S, dtype=bool)
    seen[[idx("index2_l"), idx("index3_l")]] = False
    same_rotation(chain_fill(truth, seen, SLOTS, mean, coupling), chain_fill(truth, seen, SLOTS, mean), atol=1e-6)


def test_the_coupling_is_fitted_on_whole_fingers_only():
    """A rig with two links of a finger (a stylised robot) gives that finger no data."""
    law = _finger_law()
    present = np.ones(S, dtype=bool)
    present[idx("index3_l")] = False
    coupling = fit_finger_coupling([_coupled_hand(40, 1, *law)], [present], SLOTS, quat.identity((S,)), 0.0,
                                   mirrored=False)
    assert not any(s in (idx("index2_l"), idx("index3_l")) for s, _ in coupling)
    assert (idx("middle2_l"), idx("middle1_l")) in coupling
    assert whole_fingers(present, SLOTS)[idx("middle3_l")] and not whole_fingers(present, SLOTS)[idx("index1_l")]


def test_the_mirrored_fit_gives_one_hand_the_other_hands_law():
    """With ``mirrored`` (the default) each clip also counts mirrored left to right: a rig whose right index
    is missing still gives the right index a coupling, the left one's law mirrored, exact on a mirrored clip."""
    from moma_rt.features import mirror_rotations, mirror_slots

    law = _finger_law()
    present = np.ones(S, dtype=bool)
    present[[idx(f"index{k}_r") for k in (1, 2, 3)]] = False
    clips = [_coupled_hand(120, seed, *law) for seed in (1, 2)]
    coupling = fit_finger_coupling(clips, [present] * 2, SLOTS, quat.identity((S,)), ridge=0.0)
    assert (idx("index2_r"), idx("index1_r")) in coupling
    assert (idx("index2_r"), idx("index1_r")) not in fit_finger_coupling(clips, [present] * 2, SLOTS,
                                                                         quat.identity((S,)), 0.0, mirrored=False)
    truth = mirror_rotations(_coupled_hand(30, 9, *law), mirror_slots(SLOTS))  # the law on the right hand
    seen = np.ones(S, dtype=bool)
    seen[[idx("index2_r"), idx("index3_r")]] = False
    filled = chain_fill(truth, seen, SLOTS, quat.identity((S,)), coupling)
    same_rotation(filled[:, idx("index2_r")], truth[:, idx("index2_r")], atol=1e-9)
    same_rotation(filled[:, idx("index3_r")], truth[:, idx("index3_r")], atol=1e-9)


def test_the_coupling_round_trips_through_json_and_refuses_bad_entries():
    coupling = fit_finger_coupling([_coupled_hand(40, 1, *_finger_law())], [np.ones(S, dtype=bool)], SLOTS,
                                   quat.identity((S,)))
    back = coupling_from_json(coupling_to_json(coupling, SLOTS), SLOTS)
    assert set(back) == set(coupling)
    for key in coupling:
        np.testing.assert_allclose(back[key], coupling[key], atol=1e-8)
    with pytest.raises(ValueError, match="index9_l"):
        coupling_from_json({"index9_l<index1_l": [[0.0] * 3] * 4}, SLOTS)
    with pytest.raises(ValueError, match="4 x 3"):
        coupling_from_json({"index2_l<index1_l": [[0.0] * 3] * 3}, SLOTS)


# --------------------------------------------------------------------------------------------------------
# rule 5: a long finger the source has no link of takes the nearest seen finger's bends

def _local(rot, s):
    return quat.mul(quat.conj(rot[..., SLOTS.parents[s], :]), rot[..., s, :])


def test_a_hand_with_only_the_middle_finger_gives_its_bends_to_the_other_long_fingers():
    """A CMU-like hand (thumb1 and middle1 only): index, ring and pinky take, link by link, the middle
    finger's local rotations as filled (its links 2-3 from rule 2); the thumb's missing links stay rule 2's,
    the other hand (no finger at all) stays at the mean pose."""
    t = 6
    rot = random_rotations((t, S), seed=5)
    mean = random_rotations((S,), seed=6, scale=0.2)
    seen = np.ones(S, dtype=bool)
    for n in SLOTS.names:
        if SLOTS.kinds[idx(n)] == "finger" and n not in ("thumb1_l", "middle1_l"):
            seen[idx(n)] = False
    out = chain_fill(rot, seen, SLOTS, mean, neighbour_fingers=True)
    for f in ("index", "ring", "pinky"):
        for k in (1, 2, 3):
            same_rotation(_local(out, idx(f"{f}{k}_l")), _local(out, idx(f"middle{k}_l")))
    # Without rule 5 (the default, the network's input) the index holds the mean pose.
    assert quat.angle(quat.mul(quat.conj(_local(out, idx("index1_l"))), np.broadcast_to(mean[idx("index1_l")],
                                                                                         (t, 4)))).min() > 1e-3
    same_rotation(_local(chain_fill(rot, seen, SLOTS, mean), idx("index1_l")),
                  np.broadcast_to(mean[idx("index1_l")], (t, 4)))
    for f in ("thumb", "index", "middle", "ring", "pinky"):
        same_rotation(_local(out, idx(f"{f}1_r")), np.broadcast_to(mean[idx(f"{f}1_r")], (t, 4)))
    # The thumb is neither a source nor a target: its link 2 follows its own link 1 (rule 2), not the middle.
    assert quat.angle(quat.mul(quat.conj(_local(out, idx("thumb2_l"))), _local(out, idx("middle2_l")))).min() > 1e-3


def test_rule_five_takes_the_nearest_seen_finger_and_spares_a_finger_with_a_link_seen():
    """Ring missing with middle and pinky seen: it takes the middle's (the tie goes toward the middle); pinky
    missing with ring and index seen: the ring's; a finger whose link 2 is seen is left to rules 1-4."""
    rot = random_rotations((4, S), seed=7)
    seen = np.ones(S, dtype=bool)
    seen[[idx(f"ring{k}_l") for k in (1, 2, 3)]] = False
    out = chain_fill(rot, seen, SLOTS, neighbour_fingers=True)
    for k in (1, 2, 3):
        same_rotation(_local(out, idx(f"ring{k}_l")), _local(rot, idx(f"middle{k}_l")))
    seen = np.ones(S, dtype=bool)
    seen[[idx(f"pinky{k}_r") for k in (1, 2, 3)] + [idx(f"middle{k}_r") for k in (1, 2, 3)]] = False
    out = chain_fill(rot, seen, SLOTS, neighbour_fingers=True)
    for k in (1, 2, 3):
        same_rotation(_local(out, idx(f"pinky{k}_r")), _local(rot, idx(f"ring{k}_r")))
        same_rotation(_local(out, idx(f"middle{k}_r")), _local(rot, idx(f"index{k}_r")))  # index and ring tie: index
    seen = np.ones(S, dtype=bool)
    seen[[idx("index1_l"), idx("index3_l")]] = False  # index2 seen: rule 1 puts index1 between hand and index2
    out = chain_fill(rot, seen, SLOTS, neighbour_fingers=True)
    assert quat.angle(quat.mul(quat.conj(_local(out, idx("index1_l"))), _local(rot, idx("middle1_l")))).min() > 1e-3


def test_rest_under_parent_keeps_the_rigs_rest_bend_to_the_parent():
    """A neck held at rest under spine2: with the target's rest pose it turns from its rest exactly as spine2
    does (the truth when the rig's neck keeps its rest local rotation), with none the T-pose's canonical
    rotation of spine2; a batch mask ((B, 1, S)) serves row by row, and other slots never change."""
    from moma_rt.fills import rest_under_parent
    rng = np.random.default_rng(21)
    rest = quat.normalize(quat.identity((S,)) + 0.3 * rng.normal(size=(S, 4)))
    turns = quat.normalize(rng.normal(size=(2, 5, S, 4)))
    neck, spine2 = idx("neck"), idx("spine2")
    turns[..., neck, :] = turns[..., spine2, :]  # the neck holds its rest relative to spine2
    truth = quat.mul(turns, rest)
    given = truth.copy()
    given[..., neck, :] = quat.identity()
    mask = np.zeros((2, 1, S), dtype=bool)
    mask[0, 0, neck] = True
    out = rest_under_parent(given, mask, SLOTS, rest[None, None])
    np.testing.assert_allclose(quat.standardize(out[0, :, neck]), quat.standardize(truth[0, :, neck]), atol=1e-12)
    np.testing.assert_array_equal(out[1], given[1])
    others = np.ones(S, dtype=bool)
    others[neck] = False
    np.testing.assert_array_equal(out[..., others, :], given[..., others, :])
    canonical = rest_under_parent(given[0], mask[0, 0], SLOTS)
    np.testing.assert_allclose(canonical[:, neck], given[0, :, spine2])
    assert quat.angle(quat.mul(quat.conj(canonical[:, neck]), truth[0, :, neck])).min() > 1e-3
    assert rest_under_parent(given, np.zeros(S, dtype=bool), SLOTS, rest) is given


def test_rest_deviation_is_the_mean_pose_about_each_rigs_own_rest():
    """Two rigs with different rest poses, each clip turning every slot by the same local deviation from its
    rig's rest: the fitted deviation is that deviation exactly (the canonical mean pose is not: it mixes the
    two rests); slots no clip has keep the identity. Serving it about a third rig's rest
    (rest_under_parent with the deviation) gives that rig's rest bend times the deviation."""
    from moma_rt.fills import mean_local_rotations, rest_deviation_rotations, rest_under_parent
    rng = np.random.default_rng(31)
    parents = SLOTS.parents
    deviation = quat.normalize(quat.identity((S,)) + 0.2 * rng.normal(size=(S, 4)))
    present = np.ones(S, dtype=bool)
    present[idx("tail1") if "tail1" in SLOTS.names else idx("eye_l")] = False
    clips, rests = [], []
    for seed in (1, 2):
        rest = quat.normalize(quat.identity((S,)) + 0.3 * np.random.default_rng(seed).normal(size=(S, 4)))
        rot = np.empty((4, S, 4))
        rot[:, 0] = quat.normalize(rng.normal(size=(4, 4)))
        for s in range(1, S):  # parents come first
            rest_local = quat.mul(quat.conj(rest[parents[s]]), rest[s])
            rot[:, s] = quat.mul(rot[:, parents[s]], quat.mul(rest_local, deviation[s]))
        clips.append(rot)
        rests.append(rest)
    fitted = rest_deviation_rotations(clips, [present, present], rests, SLOTS)
    has = present & present[np.maximum(parents, 0)] & (parents >= 0)
    np.testing.assert_allclose(quat.standardize(fitted[has]), quat.standardize(deviation[has]), atol=1e-10)
    np.testing.assert_array_equal(fitted[~has], quat.identity((int((~has).sum()),)))
    canonical = mean_local_rotations(clips, [present, present], SLOTS)
    assert quat.angle(quat.mul(quat.conj(canonical[has]), fitted[has])).max() > 0.05
    target = quat.normalize(quat.identity((S,)) + 0.3 * rng.normal(size=(S, 4)))
    given = quat.normalize(rng.normal(size=(3, S, 4)))
    mask = np.zeros(S, dtype=bool)
    mask[[idx("index1_l"), idx("index2_l")]] = True
    out = rest_under_parent(given, mask, SLOTS, target, fitted)
    for name in ("index1_l", "index2_l"):
        i, p = idx(name), parents[idx(name)]
        want = quat.mul(out[:, p], quat.mul(quat.mul(quat.conj(target[p]), target[i]), fitted[i]))
        np.testing.assert_allclose(quat.standardize(out[:, i]), quat.standardize(want), atol=1e-12)
