"""moma-eval: pair classes, the written-down plan against the split, the slot-space baselines, and the quick
smoke run (tiny model, real data) producing every table, finite, and the plots."""

from __future__ import annotations

import json
import sys
import types
import warnings

import numpy as np
import pytest

from moma_rt import quat
from moma_rt.errors import ClipNotFoundError, MomaError
from moma_rt.slots import default_slots
from moma_rt.evaluation import protocols, selection
from moma_rt.evaluation.cli import main
from moma_rt.evaluation.selection import (DEFAULT_PLAN, QUICK_PLAN, HeldOutSplit, classify_pair, limbs,
                                            resolve_characters, resolve_clips)
from tests.runtime_fixtures import tiny_checkpoint, tiny_model  # noqa: F401  (fixtures)

SLOTS = default_slots()


def present(*names, without=()) -> np.ndarray:
    """A slot set: the given slot names (or "all"), minus ``without``."""
    p = np.zeros(SLOTS.num_slots, dtype=bool)
    for n in names:
        if n == "all":
            p[:] = True
        else:
            p[SLOTS.index(n)] = True
    for n in without:
        p[SLOTS.index(n)] = False
    return p


HUMAN = ("hips", "spine", "spine1", "spine2", "neck", "head", "head_end", "clavicle_l", "upper_arm_l", "lower_arm_l",
         "hand_l", "clavicle_r", "upper_arm_r", "lower_arm_r", "hand_r", "upper_leg_l", "lower_leg_l", "foot_l",
         "toe_l", "upper_leg_r", "lower_leg_r", "foot_r", "toe_r")


# ---------------------------------------------------------------------------------------------------------
# Pair classes

def test_identical_slot_sets_are_isomorphic():
    assert classify_pair(SLOTS, present(*HUMAN), present(*HUMAN)) == "isomorphic"


@pytest.mark.parametrize("missing", [("spine1",), ("neck", "clavicle_l", "clavicle_r"), ("head_end", "toe_l", "toe_r"),
                                     ("hand_l", "hand_r"), ("spine", "spine1")])
def test_missing_intermediate_or_end_slots_keep_the_pair_homeomorphic(missing):
    assert classify_pair(SLOTS, present(*HUMAN), present(*HUMAN, without=missing)) == "homeomorphic"
    assert classify_pair(SLOTS, present(*HUMAN, without=missing), present(*HUMAN)) == "homeomorphic"


def test_face_leaves_and_finger_tips_keep_the_pair_homeomorphic():
    a = present(*HUMAN, "index1_l", "index2_l", "index3_l")
    b = present(*HUMAN, "index1_l", "eye_l", "eye_r", "jaw")
    assert classify_pair(SLOTS, a, b) == "homeomorphic"


@pytest.mark.parametrize("extra", [("index1_l",), ("thumb1_r", "thumb2_r"), ("tail1", "tail2")])
def test_a_limb_on_one_side_only_is_non_homeomorphic(extra):
    assert classify_pair(SLOTS, present(*HUMAN), present(*HUMAN, *extra)) == "non-homeomorphic"


def test_losing_a_whole_arm_or_the_trunk_is_non_homeomorphic():
    arm = ("clavicle_l", "upper_arm_l", "lower_arm_l", "hand_l")
    assert classify_pair(SLOTS, present(*HUMAN), present(*HUMAN, without=arm)) == "non-homeomorphic"
    assert classify_pair(SLOTS, present(*HUMAN), present(*HUMAN, without=("spine", "spine1", "spine2"))) \
        == "non-homeomorphic"


def test_limbs_name_fingers_per_side_and_skip_leaves():
    got = limbs(SLOTS, present(*HUMAN, "index2_l", "pinky1_r", "eye_l", "toe_end_l", "tail1"))
    assert got == {"torso", "head", "arm_l", "arm_r", "leg_l", "leg_r", "index_l", "pinky_r", "tail"}


def test_real_rigs_fall_in_the_documented_classes(data):
    from moma_rt.canonical import canonical_rig
    from moma_rt.io import load_character, load_motion

    warnings.simplefilter("ignore", UserWarning)

    def slots_of(key):
        if key.endswith((".glb", ".gltf")):
            return canonical_rig(load_character(data / key).skeleton).present
        m = load_motion(data / key)
        return canonical_rig(m.skeleton, motion=m).present

    xbot, ybot = slots_of("characters/mixamo/Xbot.glb"), slots_of("characters/mixamo/Ybot.glb")
    cesium, figure = slots_of("characters/khronos/CesiumMan.gltf"), slots_of("characters/khronos/RiggedFigure.glb")
    bandai = slots_of("motions/bandai-1/data/dataset-1_walk_happy_001.bvh")
    fox = slots_of("characters/khronos/Fox.glb")
    assert classify_pair(SLOTS, cesium, figure) == "isomorphic"
    assert classify_pair(SLOTS, xbot, ybot) == "homeomorphic"  # eyes only
    assert classify_pair(SLOTS, bandai, cesium) == "homeomorphic"  # clavicles, toes
    assert classify_pair(SLOTS, bandai, ybot) == "non-homeomorphic"  # fingers
    assert classify_pair(SLOTS, fox, cesium) == "non-homeomorphic"  # the tail


# ---------------------------------------------------------------------------------------------------------
# The plan and the split

def test_the_written_down_plan_is_held_out():
    split = HeldOutSplit.load()
    for plan in (DEFAULT_PLAN, QUICK_PLAN):
        for key in plan["p1_clips"] + plan["p3_clips"] + (plan["p2_clips"] or []):
            assert split.is_held_out_clip(key), key
        for key in plan["p3_characters"]:
            assert split.is_held_out_character(key), key
    # A training clip is not held out: the check can fail.
    assert not split.is_held_out_clip("motions/bandai-1/data/dataset-1_walk_normal_001.bvh")
    assert not split.is_held_out_clip("characters/mixamo/Xbot.glb#walk")


def test_the_plan_resolves_in_the_data_folder(data):
    split = HeldOutSplit.load()
    for plan in (DEFAULT_PLAN, QUICK_PLAN):
        assert len(resolve_clips(plan["p1_clips"], data)) == len(plan["p1_clips"])
        assert len(resolve_clips(plan["p3_clips"], data)) == len(plan["p3_clips"])
        assert len(resolve_characters(plan["p3_characters"], data)) == len(plan["p3_characters"])
    unmatched = []
    every = resolve_clips(split.clip_patterns(), data, unmatched)
    assert len(every) > 50
    assert len(unmatched) <= 1, unmatched  # a stale split entry is reported, not fatal (see the report)
    assert all(split.is_held_out_clip(c.key) for c in every)
    assert not any(c.path.suffix == ".json" for c in every)  # Bandai's label files are not clips


def test_clip_patterns_expand_globs_and_gltf_clip_names(data):
    got = resolve_clips(["characters/quaternius/Wizard.glb#Idle*", "motions/bandai-1/data/*_walk_happy_00*.bvh"], data)
    keys = [c.key for c in got]
    assert keys[:2] == ["characters/quaternius/Wizard.glb#Idle", "characters/quaternius/Wizard.glb#Idle_Weapon"]
    assert all(k.endswith(".bvh") for k in keys[2:]) and len(keys) >= 4
    first = resolve_clips(["characters/mixamo/Xbot.glb"], data)
    assert [c.clip for c in first] == ["agree"]  # a glTF without a clip name: its first clip
    absolute = resolve_clips([str(data / "motions/cmu/01_01.bvh")], data)
    assert absolute[0].key == "motions/cmu/01_01.bvh"
    with pytest.raises(ClipNotFoundError, match="no clip matches"):
        resolve_clips(["motions/nothing_*.bvh"], data)
    with pytest.raises(MomaError, match="no character matches"):
        resolve_characters(["characters/none.glb"], data)


# ---------------------------------------------------------------------------------------------------------
# Slot-space baselines

def _rotations(t, seed=0):
    rng = np.random.default_rng(seed)
    return quat.normalize(rng.normal(size=(t, SLOTS.num_slots, 4)))


def test_rest_pose_fill_holds_the_parents_rotation():
    rot = _rotations(5)
    masked = np.zeros((5, SLOTS.num_slots), dtype=bool)
    hand, lower = SLOTS.index("hand_l"), SLOTS.index("lower_arm_l")
    masked[2, [hand, lower]] = True
    out = protocols.rest_pose_fill(rot, masked, SLOTS)
    upper = SLOTS.index("upper_arm_l")
    assert np.allclose(out[2, lower], rot[2, upper]) and np.allclose(out[2, hand], rot[2, upper])
    keep = ~masked
    assert np.allclose(out[keep], rot[keep])


def test_temporal_fill_slerps_between_observed_neighbours_and_holds_at_the_ends():
    t = 7
    rot = np.tile(quat.identity(), (t, SLOTS.num_slots, 1))
    knee = SLOTS.index("lower_leg_l")
    axis = np.array([1.0, 0.0, 0.0])
    rot[:, knee] = quat.from_axis_angle(axis, np.linspace(0.0, 0.6, t))
    masked = np.zeros((t, SLOTS.num_slots), dtype=bool)
    masked[[0, 1, 3, 6], knee] = True
    out = protocols.temporal_fill(rot, masked, SLOTS.index("hips"))
    same = lambda a, b: np.allclose(np.abs(np.sum(a * b, -1)), 1.0)  # noqa: E731
    assert same(out[3, knee], rot[3, knee])  # the angle is linear in time: slerp of 2 and 4 gives 3 exactly
    assert same(out[0, knee], rot[2, knee]) and same(out[1, knee], rot[2, knee])  # held from the first seen
    assert same(out[6, knee], rot[5, knee])  # held from the last seen
    assert not same(out[0, knee], rot[0, knee])  # the check can fail
    keep = ~masked
    assert np.allclose(np.abs(np.sum(out[keep] * rot[keep], -1)), 1.0)


def test_nearest_parent_fill_copies_the_chain_neighbours_local_rotation():
    rot = _rotations(4, seed=3)
    pres = np.ones(SLOTS.num_slots, dtype=bool)
    for n in ("index2_l", "index3_l", "spine1", "thumb1_l", "thumb2_l", "thumb3_l"):
        pres[SLOTS.index(n)] = False
    out = protocols.nearest_parent_fill(rot, pres, SLOTS)
    i = {n: SLOTS.index(n) for n in ("hand_l", "index1_l", "index2_l", "index3_l", "spine", "spine1", "hips",
                                      "thumb1_l")}
    local = lambda a, b: quat.mul(quat.conj(out[:, a]), out[:, b])  # noqa: E731
    index1_local = quat.mul(quat.conj(rot[:, i["hand_l"]]), rot[:, i["index1_l"]])
    assert np.allclose(np.abs(np.sum(local(i["index1_l"], i["index2_l"]) * index1_local, -1)), 1.0)
    assert np.allclose(np.abs(np.sum(local(i["index2_l"], i["index3_l"]) * index1_local, -1)), 1.0)
    spine_local = quat.mul(quat.conj(rot[:, i["hips"]]), rot[:, i["spine"]])
    assert np.allclose(np.abs(np.sum(local(i["spine"], i["spine1"]) * spine_local, -1)), 1.0)
    # A whole finger missing: nothing on its chain, so it holds its rest relative to the hand.
    assert np.allclose(np.abs(np.sum(out[:, i["thumb1_l"]] * out[:, i["hand_l"]], -1)), 1.0)
    assert np.allclose(out[:, pres], rot[:, pres])


def test_random_masks_draw_k_maskable_slots_per_frame_reproducibly():
    maskable = np.array([3, 5, 8, 13, 20, 30, 40])
    a = protocols.random_masks(50, maskable, 4, SLOTS.num_slots, [0, 4])
    b = protocols.random_masks(50, maskable, 4, SLOTS.num_slots, [0, 4])
    c = protocols.random_masks(50, maskable, 4, SLOTS.num_slots, [1, 4])
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.all(a.sum(axis=1) == 4)
    assert not np.any(np.delete(a, maskable, axis=1))
    assert len({tuple(np.flatnonzero(r)) for r in a}) > 10  # masks differ between frames


def test_p1_removes_distal_links_with_their_unmapped_tips(data):
    from moma_rt.canonical import canonical_rig
    from moma_rt.io import load_character

    warnings.simplefilter("ignore", UserWarning)
    rig = canonical_rig(load_character(data / "characters/mixamo/Xbot.glb").skeleton)
    names = {rig.skeleton.names[j] for j in protocols.p1_removed_joints(rig, protocols.P1_VARIANTS["distal links"])}
    assert {"mixamorig:LeftHandIndex2", "mixamorig:LeftHandIndex3", "mixamorig:LeftHandIndex4", "mixamorig:Spine1",
            "mixamorig:LeftToeBase", "mixamorig:HeadTop_End"} <= names
    assert not names & {"mixamorig:LeftHandIndex1", "mixamorig:Spine2", "mixamorig:LeftFoot", "mixamorig:Head"}
    everything = {rig.skeleton.names[j] for j in protocols.p1_removed_joints(rig, protocols.P1_VARIANTS["no fingers"])}
    assert "mixamorig:LeftHandIndex1" in everything and names < everything


# ---------------------------------------------------------------------------------------------------------
# The command

def _numbers(x):
    if isinstance(x, dict):
        for v in x.values():
            yield from _numbers(v)
    elif isinstance(x, list):
        for v in x:
            yield from _numbers(v)
    elif isinstance(x, (int, float)) and not isinstance(x, bool):
        yield x


@pytest.fixture(scope="module")
def quick_run(tiny_model, tiny_checkpoint, tmp_path_factory, data):
    out = tmp_path_factory.mktemp("eval_quick")
    rc = main(["--quick", "--model", str(tiny_model), "--checkpoint", str(tiny_checkpoint), "--out", str(out),
               "--quiet"])
    assert rc == 0
    return out, json.loads((out / "results.json").read_text())


def test_quick_run_writes_every_table_and_plot(quick_run):
    out, res = quick_run
    text = (out / "tables.md").read_text()
    for title in ("Table 1/2, isomorphic", "Table 1/2, homeomorphic", "Table 1/2, non-homeomorphic", "P1,",
                  "Table 4 (per-frame)", "Table 4 (whole-clip)", "Table 5", "Lambda trade-off", "Speed (P4)"):
        assert title in text, title
    for png in ("lambda_tradeoff.png", "collisions_per_frame.png", "contact_sheet.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
    assert "No isomorphic pairs" not in text and "No homeomorphic pairs" not in text
    # Timings are printed beside the machine's matmul rate, measured in the same run (Table 5 and P4).
    assert res["matmul_gflops_start"] > 0 and res["matmul_gflops_end"] > 0
    assert text.count(f"numpy fp32 matmul {res['matmul_gflops_start']:.0f} GFLOP/s at the start") == 2


def test_quick_run_numbers_are_finite_and_complete(quick_run):
    _, res = quick_run
    assert all(np.isfinite(v) for v in _numbers(res))
    means = res["p3"]["class_means"]
    assert set(means) == set(selection.CLASSES)
    for c in means.values():
        assert set(c["rows"]) == set(protocols.ROWS)
        assert all(c["rows"][r][m] is not None for r in protocols.ROWS for m in ("mse", "fie", "sce", "foot_skate"))
    assert {r["masked"] for r in res["p2"]["rows"]} == set(protocols.MASK_COUNTS)
    # Both forms of Table 4, each with every heuristic beside MoMa (interpolation only where frames help).
    p2_methods = {f: {r["method"] for r in res["p2"]["rows"] if r["form"] == f} for f in protocols.P2_FORMS}
    heuristics = {"Rest-pose fill", "Mean-pose fill", "Nearest-parent fill", "MoMa's input (heuristic fill)"}
    moma = {"MoMa", "MoMa (network output)"}
    assert p2_methods["per-frame"] == heuristics | moma | {"Temporal interpolation", "MoMa (network on the gaps)"}
    assert p2_methods["whole-clip"] == heuristics | moma | {"MoMa (test-time mirroring)"}
    assert {r["method"] for r in res["p1"]["rows"]} == {"Copy (missing at rest)", "Nearest-parent fill", "Mean-pose fill",
                                                       "MoMa's input (heuristic fill)", "MoMa", "MoMa (network output)",
                                                       "MoMa (test-time mirroring)"}
    assert {r["variant"] for r in res["p1"]["rows"]} == set(protocols.P1_VARIANTS)
    speed = res["p4"]
    # Speeds are reported, not judged here (benchmarks/ measures them): present and finite numbers.
    reported = (speed["pipeline_fps"], speed["onnxruntime_fps"], speed["torch"]["fps"], speed["end_to_end"]["seconds"])
    assert all(isinstance(v, float) and np.isfinite(v) for v in reported)
    assert speed["torch"]["max_abs_difference"] < 1e-3  # the same weights
    assert res["p3"]["table5_bins"] and res["p3"]["table5_by_target"]
    assert len(res["p3"]["lambda_sweep"]["points"]) == len(QUICK_PLAN["lambdas"])


def test_quick_run_records_what_it_ran(quick_run):
    _, res = quick_run
    assert res["plan"]["p3_characters"] == QUICK_PLAN["p3_characters"]
    assert res["split"].endswith("(version 1)")
    pairs = {(p["source"], p["target"]): p["class"] for p in res["p3"]["pairs"]}
    assert pairs[("characters/khronos/CesiumMan.gltf#clip0", "characters/khronos/CesiumMan.gltf")] == "isomorphic"
    assert pairs[("motions/bandai-1/data/dataset-1_walk_happy_001.bvh", "characters/khronos/CesiumMan.gltf")] \
        == "homeomorphic"
    self_pair = [p for p in res["p3"]["pairs"] if p["self"]]
    assert self_pair and all(p["reference"] == "the clip itself" for p in self_pair)
    # The copy row is the reference of a cross-character pair: its MSE is zero by construction.
    cross = [p for p in res["p3"]["pairs"] if not p["self"]]
    assert all(p["rows"]["Copy"]["mse"] == 0.0 for p in cross)


def test_unknown_clip_is_an_error_naming_the_pattern(tiny_model, tmp_path, data, capsys):
    rc = main(["--model", str(tiny_model), "--clips", "motions/none_*.bvh", "--no-plots", "--quiet"])
    assert rc == 1
    assert "none_*.bvh" in capsys.readouterr().err


def test_missing_matplotlib_is_a_clear_error(monkeypatch):
    from moma_rt import figures

    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(MomaError, match="matplotlib"):
        figures.pyplot()


def test_p1_spine_links_fill_continues_the_spine_bend_on_a_real_clip(data):
    """Xbot's idle (a training clip) without spine1 and spine2: the input fill bends spine1 as spine bends
    (so its removed-joint error is nearest-parent's), and it beats stop 14's fill there (both links on the
    slerp from spine to the neck, which turns with the head) and nearest-parent on all joints."""
    from moma_rt.canonical import canonical_rig
    from moma_rt.evaluation.context import copy_hips, joint_positions, position_mse
    from moma_rt.evaluation.slot_fills import model_input_fill, nearest_parent_fill
    from moma_rt.io import load_motion
    from moma_rt.motion import remove_joints
    from moma_rt.slots import SlotMapping

    warnings.simplefilter("ignore", UserWarning)
    full = load_motion(data / "characters/mixamo/Xbot.glb", clip="idle").resample(30.0)
    rig = canonical_rig(full.skeleton, motion=full)
    removed = protocols.p1_removed_joints(rig, protocols.P1_VARIANTS["spine links"])
    kept = [j for j in range(full.skeleton.num_joints) if j not in set(removed)]
    poor = remove_joints(full, [full.skeleton.names[j] for j in removed])
    oracle = SlotMapping(poor.skeleton, SLOTS, rig.mapping.joint_slots[kept].copy(), ("oracle",) * len(kept))
    poor_rig = canonical_rig(poor.skeleton, oracle, motion=poor)
    rot = poor_rig.slot_rotations(poor)
    hips = copy_hips(poor, poor_rig, rig)
    masked = np.broadcast_to(~poor_rig.present, rot.shape[:2])
    spine, neck = rot[:, SLOTS.index("spine")], rot[:, SLOTS.index("neck")]
    before = model_input_fill(rot, masked, SLOTS, None, SLOTS.index("hips"))
    for k, name in enumerate(("spine1", "spine2")):
        before[:, SLOTS.index(name)] = quat.slerp(spine, neck, np.full((len(rot), 1), (k + 1) / 3.0))
    fills = {"input": model_input_fill(rot, masked, SLOTS, None, SLOTS.index("hips")),
             "nearest-parent": nearest_parent_fill(rot, poor_rig.present, SLOTS), "stop 14": before}
    truth = joint_positions(full)
    err = {}
    for name, r in fills.items():
        p = joint_positions(rig.to_motion(r, hips, full.fps))
        err[name] = (position_mse(p, truth, rig.height, joints=removed), position_mse(p, truth, rig.height))
    assert err["input"][0] == pytest.approx(err["nearest-parent"][0], rel=1e-9)
    assert err["input"][0] < err["stop 14"][0]
    assert err["input"][1] < err["nearest-parent"][1]


def test_p3_mse_aligns_on_the_hips_not_on_a_ground_root(data):
    """The Wizard's joint 0 is a ground control (``Root``) its own clips keep still; the Retargeter moves it
    with the hips. Aligned on joint 0, copying its *Punch* onto itself read as a large error on every joint;
    aligned on the hips only the right shoulder's animated translation is left."""
    import moma_rt
    from moma_rt.canonical import canonical_rig
    from moma_rt.evaluation.context import position_mse
    from moma_rt.evaluation.p3_shape import _row_metrics

    path = data / "characters/quaternius/Wizard.glb"
    c = moma_rt.load_character(path)
    punch = moma_rt.load_motion(path, clip="Punch")
    rig = canonical_rig(c.skeleton, deform_joints=c)
    copy = moma_rt.Retargeter().retarget(punch, c, method="copy", optimize=False).motion
    from moma_rt.runtime.retargeter import foot_joints

    row = _row_metrics(copy, punch, rig, np.zeros(punch.num_frames), foot_joints(rig))
    body = np.union1d([0], np.flatnonzero(rig.mapping.joint_slots >= 0))
    on_root = position_mse(copy.fk()[1][:, body], punch.fk()[1][:, body], rig.height)
    assert c.skeleton.names[0] == "Root" and rig.mapping.joint_for("hips") != 0
    assert row["mse"] < 0.25 * on_root and row["mse"] < 1e-3


def test_p1_aligns_on_the_hips_not_on_a_ground_root(data):
    """The UE mannequin's joint 0 is ``root``, a ground control its clip keeps still; retargeted back it
    follows the hips. Aligned on joint 0, copy's error on the two removed spine links read 0.038 (every
    joint off by the root's drift); aligned on the hips it is the links' own error."""
    from moma_rt.evaluation.context import EvalContext
    from moma_rt.evaluation.selection import resolve_clips

    warnings.simplefilter("ignore", UserWarning)
    clips = resolve_clips(["fbx/ue_roll_forward_inplace.fbx"], data)
    res = protocols.run_p1(clips, EvalContext(data=data, threads=1), 60)
    assert clips[0].load().skeleton.names[0] == "root"
    rows = {(r["variant"], r["method"]): r for r in res["rows"]}
    copy = rows[("spine links", "Copy (missing at rest)")]
    assert 0 < copy["mse_removed"] < 2e-3
    assert rows[("spine links", "Nearest-parent fill")]["mse_removed"] < 2e-3


def test_p1_bone_ends_add_the_kept_children_of_removed_joints():
    """Removing a chain's middle (spine1, spine2 of a 5-joint spine with two arms) scores the removed joints
    and the kept joints hanging from them (neck and both clavicles), nothing else."""
    from moma_rt.evaluation.p1_cross_skeleton import p1_bone_ends
    from moma_rt.skeleton import Skeleton

    names = ["hips", "spine", "spine1", "spine2", "neck", "head", "clav_l", "arm_l", "clav_r", "arm_r"]
    parents = np.array([-1, 0, 1, 2, 3, 4, 3, 6, 3, 8])
    offsets = np.tile([0.0, 0.1, 0.0], (len(names), 1))
    rig = types.SimpleNamespace(skeleton=Skeleton(names=tuple(names), parents=parents, rest_offsets=offsets))
    got = p1_bone_ends(rig, [2, 3])
    assert [names[j] for j in got] == ["spine1", "spine2", "neck", "clav_l", "clav_r"]
    assert p1_bone_ends(rig, [5]) == [5]  # a leaf's bone end is itself


def test_p1_scores_a_pose_clip_too_short_for_jitter(data):
    """Soldier's *TPose* has 2 frames: P1 scores its MSE and leaves jitter (a third difference) empty
    instead of failing the whole run on "jerk needs at least 4 frames"."""
    from moma_rt.evaluation.context import EvalContext
    from moma_rt.evaluation.selection import resolve_clips

    warnings.simplefilter("ignore", UserWarning)
    clips = resolve_clips(["characters/mixamo/Soldier.glb#TPose"], data)
    res = protocols.run_p1(clips, EvalContext(data=data, threads=1), 60)
    assert res["rows"] and all(r["frames"] < 4 for r in res["rows"])
    assert all(r["jitter"] is None for r in res["rows"])
    assert all(np.isfinite(r["mse"]) for r in res["rows"])
