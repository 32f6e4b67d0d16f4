"""moma_rt.Retargeter on real pairs: output on the target rig at the source's length and rate, feet on the floor,
hips scaled by the leg ratio, observed slots kept, windows cross-faded, short and 120 fps clips, the optimizer
stage, saving, and errors a user can cause."""

from __future__ import annotations

import warnings
from types import SimpleNamespace

import numpy as np
import pytest

from moma_rt import (ClipNotFoundError, InvalidDataError, MappingError, MomaError, Motion, ParseError, Retargeter,
                     list_clips, load_character, load_motion, quat)
from moma_rt.baseline import ground_offset
from moma_rt.canonical import canonical_rig, paired_rig
from moma_rt.features import WindowPlan
from moma_rt.runtime.network import predict_slot_rotations
from moma_rt.slots import default_slots
from tests.conftest import real_path
from tests.runtime_fixtures import default_model, tiny_model  # noqa: F401  (fixtures)

warnings.filterwarnings("ignore", category=UserWarning)

BANDAI_WALK = ("motions", "bandai-1", "data", "dataset-1_walk_normal_001.bvh")
CMU = ("motions", "cmu", "01_01.bvh")
XBOT = ("characters", "mixamo", "Xbot.glb")
PAIRS = {
    "bandai-xbot": (BANDAI_WALK, None, XBOT),
    "cmu-cesiumman": (CMU, None, ("characters", "khronos", "CesiumMan.gltf")),
    "xbot-robot": (XBOT, "walk", ("characters", "quaternius", "robot.glb")),
    "deepmimic-soldier": (("motions", "deepmimic", "motions", "humanoid3d_run.txt"), None,
                          ("characters", "mixamo", "Soldier.glb")),
}
FLOOR_TOLERANCE = 0.05  # of the target's height


_CACHE: dict = {}


def _load(kind: str, parts: tuple, clip=None):
    key = (kind, parts, clip)
    if key not in _CACHE:
        _CACHE[key] = load_motion(real_path(*parts), clip=clip) if kind == "motion" else load_character(real_path(*parts))
    return _CACHE[key]


def _pair(name: str, max_frames: int = 600):
    src, clip, tgt = PAIRS[name]
    motion = _load("motion", src, clip)
    return (motion.slice(0, max_frames) if motion.num_frames > max_frames else motion), _load("character", tgt)


@pytest.fixture(scope="module")
def tiny(tiny_model) -> Retargeter:
    return Retargeter(tiny_model, threads=1)


@pytest.fixture(params=["tiny", "default"])
def model_retargeter(request) -> Retargeter:
    """The tiny model, and the shipped one once it exists."""
    path = request.getfixturevalue("tiny_model" if request.param == "tiny" else "default_model")
    return Retargeter(path, threads=1)


def _slot_angles(src_motion, out_motion, slots_mask=None):
    """Angle between source and output canonical slot rotations, per frame and compared slot, in the frames
    observed slots are served in (paired between the two rigs: canonical.paired_rig). (T, K)"""
    src = canonical_rig(src_motion.skeleton, motion=src_motion)
    tgt = canonical_rig(out_motion.skeleton)
    both = src.present & tgt.present if slots_mask is None else slots_mask
    src, tgt = (paired_rig(src, tgt.present, tgt.rest_pose_leaves),
                paired_rig(tgt, src.present, src.rest_pose_leaves))
    a, b = src.slot_rotations(src_motion)[:, both], tgt.slot_rotations(out_motion)[:, both]
    return quat.angle(quat.mul(quat.conj(a), b))


@pytest.mark.parametrize("method", ["copy", "moma"])
@pytest.mark.parametrize("pair", sorted(PAIRS))
def test_real_pair(tiny, pair, method):
    motion, target = _pair(pair)
    result = tiny.retarget(motion, target, method=method, optimize=False)
    out = result.motion
    assert out.skeleton is target.skeleton and result.character is target
    assert out.num_frames == motion.num_frames and out.fps == motion.fps
    wr, wp = out.fk()
    assert np.all(np.isfinite(wr)) and np.all(np.isfinite(wp))
    src_rig = canonical_rig(motion.skeleton, motion=motion)
    tgt_rig = canonical_rig(target.skeleton)
    h = tgt_rig.height

    # Feet (ankles and toes) stay on or above the floor, to a few percent of the height.
    feet = [j for s in ("foot_l", "foot_r", "toe_l", "toe_r") if (j := tgt_rig.mapping.joint_for(s)) >= 0]
    assert len(feet) >= 2
    lowest = wp[:, feet, 1].min(axis=1)
    assert lowest.min() > -FLOOR_TOLERANCE * h, f"feet {-lowest.min() / h:.1%} of the height below the floor"
    assert np.percentile(lowest, 5) < 0.25 * h  # and they do come down to it

    # The hips trajectory is the source's (grounded), scaled by the ratio of leg lengths.
    scale = tgt_rig.leg_length / src_rig.leg_length
    assert result.report["leg_scale"] == pytest.approx(scale)
    _, swp = motion.fk()
    hs = swp[:, src_rig.mapping.joint_for("hips")] - [0.0, ground_offset(swp, src_rig.height), 0.0]
    ht = wp[:, tgt_rig.mapping.joint_for("hips")]
    # Then the mesh is stood on the floor: one constant vertical shift.
    shift = result.report["floor_shift"]
    assert abs(shift) <= 0.15 * h
    np.testing.assert_allclose(ht, scale * hs + [0.0, shift, 0.0], atol=1e-6 * h)
    if target.has_mesh:
        idx = np.linspace(0, out.num_frames - 1, 24).astype(int)
        low = target.skin(wr[idx], wp[idx])[:, :, 1].min(axis=1)
        assert abs(np.percentile(low, 5)) < 0.01 * h, "the mesh does not stand on the floor"

    rep = result.report
    assert rep["method"] == method and rep["frames"] == motion.num_frames and rep["optimizer"] is None
    assert rep["target_mapping"]["coverage"] > 0.5 and rep["source_mapping"]["slots_filled"] >= 15
    if method == "moma":
        assert rep["keep_observed"] is True  # what the model's metadata says


def test_moma_fills_slots_the_source_lacks(tiny):
    # Bandai has no fingers, Xbot has: copy leaves them at rest, the network gives them rotations.
    motion, target = _pair("bandai-xbot")
    copy = tiny.retarget(motion, target, method="copy", optimize=False).motion
    moma = tiny.retarget(motion, target, optimize=False).motion
    src = canonical_rig(motion.skeleton, motion=motion)
    tgt = canonical_rig(target.skeleton)
    filled = tgt.present & ~src.present
    assert filled.sum() >= 20
    a = tgt.slot_rotations(copy)[:, filled]
    b = tgt.slot_rotations(moma)[:, filled]
    assert quat.angle(quat.mul(quat.conj(a), b)).max() > 1e-2


@pytest.mark.parametrize("pair", ["bandai-xbot", "cmu-cesiumman"])
def test_keep_observed_keeps_observed_slots_exactly(tiny, pair):
    # CMU is at 120 fps: the kept slots must be the source's own frames, not a 30 fps resampling of them.
    motion, target = _pair(pair, 300)
    kept = tiny.retarget(motion, target, optimize=False, keep_observed=True)
    assert kept.report["keep_observed"] is True
    assert _slot_angles(motion, kept.motion).max() < 1e-6
    free = tiny.retarget(motion, target, optimize=False, keep_observed=False)
    assert free.report["keep_observed"] is False
    assert _slot_angles(motion, free.motion).max() > 1e-2


@pytest.mark.parametrize("gone", [("mixamorig:Spine1", "mixamorig:Spine2"), ("mixamorig:Neck",)])
def test_a_joint_both_rigs_have_keeps_its_world_rotation_on_the_same_character(tiny, gone):
    """Xbot's walk on Xbot's rig without spine links (or without its neck), retargeted onto the full rig and
    back: every joint both rigs have turns in the world exactly as in the source (the frames of the slots
    both have are paired: canonical.paired_rig). With each rig's own frames the hips turned 10.8 degrees off
    without the spine links (aimed at the spine on one rig and at spine2 on the other)."""
    from moma_rt import Character
    from moma_rt.motion import remove_joints
    from moma_rt.slots import SlotMapping

    full = _load("motion", XBOT, "walk").slice(0, 60)
    xbot = _load("character", XBOT)
    rig = canonical_rig(full.skeleton, motion=full)
    poor = remove_joints(full, list(gone), end_sites=True)
    kept = [full.skeleton.names.index(n) for n in poor.skeleton.names]
    # The slots the joints had (a lone spine under the neck would otherwise be mapped as the chest).
    oracle = SlotMapping(poor.skeleton, rig.slots, rig.mapping.joint_slots[kept].copy(), ("oracle",) * len(kept))
    onto_full = tiny.retarget(poor, xbot, optimize=False, source_mapping=oracle).motion
    onto_poor = tiny.retarget(full, Character(poor.skeleton, name="poor xbot"), optimize=False, mapping=oracle).motion
    for src, out in ((poor, onto_full), (full, onto_poor)):
        a, b = src.fk()[0], out.fk()[0]
        names = [n for n in poor.skeleton.names if rig.mapping.joint_slots[full.skeleton.names.index(n)] >= 0]
        worst = max(float(quat.angle(quat.mul(quat.conj(a[:, src.skeleton.names.index(n)]),
                                              b[:, out.skeleton.names.index(n)])).max()) for n in names)
        assert worst < 1e-6


def test_the_network_reads_a_poorer_source_in_the_target_rigs_own_frames(tiny, monkeypatch):
    """Without spine1 a rig's spine frame aims at spine2; the network was trained on full rigs, whose spine
    aims at spine1. So it is given the source's rotations turned by the target's paired frame against its
    own (canonical.frame_turns), and a source with the target's slots exactly as measured."""
    import moma_rt.runtime.network as network
    from moma_rt.canonical import frame_turns
    from moma_rt.motion import remove_joints
    from moma_rt.slots import SlotMapping

    seen = []
    real = network.predict_slot_rotations
    monkeypatch.setattr(network, "predict_slot_rotations",
                        lambda session, rot, *a, **k: seen.append(
                            rot if k.get("input_turns") is None else quat.mul(rot, k["input_turns"]))
                        or real(session, rot, *a, **k))
    full = _load("motion", XBOT, "walk").slice(0, 40)
    xbot = _load("character", XBOT)
    rig = canonical_rig(full.skeleton, motion=full)
    poor = remove_joints(full, ["mixamorig:Spine1"], end_sites=True)
    kept = [full.skeleton.names.index(n) for n in poor.skeleton.names]
    oracle = SlotMapping(poor.skeleton, rig.slots, rig.mapping.joint_slots[kept].copy(), ("oracle",) * len(kept))
    poor_rig = canonical_rig(poor.skeleton, oracle, motion=poor)
    tgt = canonical_rig(xbot.skeleton, deform_joints=xbot)
    turns = frame_turns(paired_rig(tgt, poor_rig.present, poor_rig.rest_pose_leaves), tgt)
    spine = rig.slots.index("spine")
    assert quat.angle(turns[spine]) > 0.01  # the spine's frame is one that pairing turns
    tiny.retarget(poor, xbot, optimize=False, source_mapping=oracle)
    want = quat.mul(poor_rig.slot_rotations(poor.resample(tiny.session.fps)), turns[None])
    np.testing.assert_allclose(quat.standardize(seen[-1][:, spine]), quat.standardize(want[:, spine]), atol=1e-9)
    tiny.retarget(full, xbot, optimize=False)
    np.testing.assert_allclose(seen[-1], rig.slot_rotations(full.resample(tiny.session.fps)), atol=1e-12)


def test_120_fps_clip_comes_back_at_120_fps(tiny):
    motion, target = _pair("cmu-cesiumman", 240)
    assert motion.fps == pytest.approx(120, rel=1e-4)
    out = tiny.retarget(motion, target, optimize=False, keep_observed=False).motion
    assert out.fps == motion.fps and out.num_frames == motion.num_frames
    # The network ran at 30 fps; its frames are slerped back, not held: no run of identical frames.
    tgt = canonical_rig(target.skeleton)
    rot = tgt.slot_rotations(out)[:, tgt.present]
    step = quat.angle(quat.mul(quat.conj(rot[:-1]), rot[1:])).max(axis=1)
    assert np.mean(step[20:] < 1e-9) < 0.05


@pytest.mark.parametrize("frames", [1, 2, 5, 7, 20])
def test_clip_shorter_than_a_window(model_retargeter, frames):
    motion, target = _pair("bandai-xbot")
    short = motion.slice(40, 40 + frames)
    result = model_retargeter.retarget(short, target, optimize=False)
    out = result.motion
    assert out.num_frames == frames and np.all(np.isfinite(out.rotations))
    window = model_retargeter.session.window
    if frames < window:
        assert _slot_angles(short, out).max() < 1e-6  # observed slots kept on a partial window too


def _boundary_steps(pred: np.ndarray, window: int) -> tuple[float, float]:
    """Largest frame-to-frame rotation change (over slots) into frames where a window starts or ends, and
    into all other frames. (T, S, 4) -> (float, float)"""
    plan = WindowPlan.for_clip(pred.shape[0], window)
    edges = {int(s) for s in plan.starts} | {int(s) + plan.length for s in plan.starts}
    step = quat.angle(quat.mul(quat.conj(pred[:-1]), pred[1:])).max(axis=1)
    at_edge = np.isin(np.arange(1, pred.shape[0]), sorted(edges))
    return float(step[at_edge].max()), float(step[~at_edge].max())


def test_windows_cross_fade_without_jumps_on_real_data(model_retargeter):
    motion, target = _pair("bandai-xbot")
    session = model_retargeter.session
    src = canonical_rig(motion.skeleton, motion=motion)
    tgt = canonical_rig(target.skeleton)
    pred = predict_slot_rotations(session, src.slot_rotations(motion), src.present, tgt.static_token(),
                                  keep_observed=False)
    assert pred.shape == (motion.num_frames, src.slots.num_slots, 4)
    at_edge, elsewhere = _boundary_steps(pred, session.window)
    assert at_edge <= 1.5 * elsewhere, (at_edge, elsewhere)


class _DriftingModel:
    """A stand-in session whose output turns by ``drift`` radians per frame of the window, so windows
    disagree by ``drift * hop`` where they overlap: a hard cut between windows would show that jump."""

    def __init__(self, window: int, drift: float):
        self.window, self.drift = window, drift
        # A contract-1 stand-in: zeros in unobserved tokens, no fill.
        self.info = SimpleNamespace(slots=default_slots(), fills_input=False, mean_local_array=lambda: None, coupling=lambda: None,
                                rest_deviation_array=lambda: None)

    def run(self, rotations, source_mask, target_static):
        q = np.where(source_mask[..., None] > 0, rotations, np.array([1.0, 0.0, 0.0, 0.0], dtype=np.float32))
        w = rotations.shape[1]
        turn = quat.from_axis_angle(np.broadcast_to([0.0, 1.0, 0.0], (w, 3)), self.drift * np.arange(w))
        return quat.mul(turn[None, :, None], q).astype(np.float32)


def _hard_cut_weights(plan: WindowPlan) -> np.ndarray:
    w = np.zeros((len(plan.starts), plan.length))
    for i, start in enumerate(plan.starts):
        stop = plan.starts[i + 1] if i + 1 < len(plan.starts) else plan.num_frames
        w[i, : stop - start] = 1.0
    return w


def test_cross_fade_hides_disagreeing_windows(monkeypatch):
    skeleton = load_motion(real_path(*BANDAI_WALK)).skeleton
    still = Motion.rest(skeleton, 150)
    src = canonical_rig(skeleton)
    rot = src.slot_rotations(still)
    drift, window = 0.05, 16
    fake = _DriftingModel(window, drift)
    static = np.zeros((src.slots.num_slots, 4))

    def largest_step():
        pred = predict_slot_rotations(fake, rot, src.present, static, keep_observed=False, smooth_frames=0)
        return float(quat.angle(quat.mul(quat.conj(pred[:-1]), pred[1:])).max())

    assert largest_step() <= 1.05 * drift  # never more than one window's own per-frame change
    # The same measure on hard cuts sees the windows' disagreement: the check above can fail.
    monkeypatch.setattr(WindowPlan, "weights", _hard_cut_weights)
    assert largest_step() > 3 * drift


def test_optimizer_runs_on_a_skinned_target(tiny):
    motion, target = _pair("bandai-xbot")
    clip = motion.slice(60, 80)
    result = tiny.retarget(clip, target, optimize=True, lam=0.6)
    o = result.report["optimizer"]
    assert isinstance(o, dict), o
    assert o["frames"] == 20 and o["lambda"] == 0.6 and o["method"] == "face"
    assert o["collisions_before"] > 0 and o["collisions_after"] < o["collisions_before"]
    assert 0 <= o["fie_after"] < o["fie_before"]
    assert result.motion.num_frames == 20 and np.all(np.isfinite(result.motion.rotations))
    # The optimizer moves the pose: it is not the network output handed through.
    plain = tiny.retarget(clip, target, optimize=False).motion
    assert not np.allclose(plain.rotations, result.motion.rotations)


def test_a_target_file_is_read_once_until_it_changes(tiny_model, tmp_path, monkeypatch):
    import shutil

    from moma_rt.runtime import retargeter

    reads = []
    real_load = retargeter.load_character
    monkeypatch.setattr(retargeter, "load_character", lambda p, **kw: reads.append(p) or real_load(p, **kw))
    motion, _ = _pair("bandai-xbot")
    clip = motion.slice(0, 10)
    target = tmp_path / "hero.glb"
    shutil.copyfile(real_path(*XBOT), target)
    rt = Retargeter(tiny_model, threads=1)
    first = rt.retarget(clip, target, optimize=True)
    second = rt.retarget(clip, target, optimize=True)
    assert len(reads) == 1 and first.character is second.character  # and its rig and collision model
    np.testing.assert_array_equal(first.motion.rotations, second.motion.rotations)
    assert first.report["floor_shift"] == second.report["floor_shift"]
    # A changed file (other size) is read again.
    shutil.copyfile(real_path("characters", "mixamo", "Ybot.glb"), target)
    third = rt.retarget(clip, target, optimize=False)
    assert len(reads) == 2 and third.character.name != "" and third.character is not first.character
    assert third.character.vertices.shape != first.character.vertices.shape


def test_optimizer_is_skipped_for_a_skeleton_only_target(tiny):
    motion, _ = _pair("bandai-xbot")
    skeleton_target = load_character(real_path(*CMU))  # a BVH target: a skeleton, no mesh
    result = tiny.retarget(motion.slice(0, 20), skeleton_target, optimize=True)
    assert result.report["optimizer"] == "skipped: the target has no mesh"
    assert result.motion.skeleton is skeleton_target.skeleton


@pytest.mark.parametrize("fmt", ["bvh", "glb", "npz"])
def test_save_and_read_back(tiny, tmp_path, fmt):
    motion, target = _pair("bandai-xbot")
    result = tiny.retarget(motion.slice(0, 45), target, optimize=False)
    path = result.save(tmp_path / f"out.{fmt}")
    assert path.is_file() and [p.name for p in tmp_path.iterdir()] == [f"out.{fmt}"]
    out = result.motion
    clip = None
    if fmt == "glb":
        # The clip is added to the character's own file, whose other animations stay: read it by name.
        clip = out.name
        assert clip in list_clips(path)
    back = load_motion(path, clip=clip)
    assert back.skeleton.names == out.skeleton.names
    assert back.num_frames == out.num_frames and back.fps == pytest.approx(out.fps, rel=1e-4)
    h = canonical_rig(target.skeleton).height
    np.testing.assert_allclose(back.fk()[1], out.fk()[1], atol=1e-3 * h)
    if fmt == "glb":
        again = load_character(path)
        assert again.num_faces == target.num_faces and again.skeleton.names == target.skeleton.names


def test_user_errors_are_moma_errors(tiny, tmp_path):
    motion, target = _pair("bandai-xbot")
    missing = tmp_path / "nope.bvh"
    with pytest.raises(MomaError) as err:
        tiny.retarget(missing, target)
    assert str(missing) in str(err.value)

    truncated = tmp_path / "cut.bvh"
    truncated.write_bytes(real_path(*BANDAI_WALK).read_bytes()[:30000])
    with pytest.raises(ParseError) as err:
        tiny.retarget(truncated, target, optimize=False)
    assert str(err.value).startswith(f"{truncated}:") and err.value.line is not None

    with pytest.raises(ClipNotFoundError) as err:
        tiny.retarget(real_path(*XBOT), target, clip="moonwalk", optimize=False)
    assert str(real_path(*XBOT)) in str(err.value)
    with pytest.raises(ClipNotFoundError):
        tiny.retarget(real_path(*XBOT), target, clip=99, optimize=False)

    with pytest.raises(MappingError):
        tiny.retarget(motion, real_path("characters", "khronos", "SimpleSkin.gltf"), optimize=False)
    with pytest.raises(MomaError, match="method"):
        tiny.retarget(motion, target, method="ik")
    for lam in (0.0, 1.0, -0.5, 2.0):
        with pytest.raises(MomaError, match="lambda"):
            tiny.retarget(motion, target, lam=lam)
    with pytest.raises(MomaError, match="no frames"):
        tiny.retarget(motion.slice(0, 0), target, optimize=False)
    with pytest.raises(InvalidDataError):
        bad = motion.rotations.copy()
        bad[3, 2] = np.nan
        tiny.retarget(Motion(motion.skeleton, bad, motion.root_positions, motion.fps), target)


def test_blocks_do_not_change_the_result(tiny, monkeypatch):
    from moma_rt.runtime import network, retargeter

    motion, target = _pair("bandai-xbot")
    src = canonical_rig(motion.skeleton, motion=motion)
    tgt = canonical_rig(target.skeleton)
    rot = src.slot_rotations(motion)
    whole = predict_slot_rotations(tiny.session, rot, src.present, tgt.static_token())
    monkeypatch.setattr(network, "FINISH_BLOCK", 7)
    blocked = predict_slot_rotations(tiny.session, rot, src.present, tgt.static_token())
    np.testing.assert_allclose(blocked, whole, atol=1e-12)
    # A per-frame mask (masked reconstruction) that repeats the slot mask gives the same result.
    per_frame = np.broadcast_to(src.present, rot.shape[:2]).copy()
    np.testing.assert_allclose(predict_slot_rotations(tiny.session, rot, per_frame, tgt.static_token()), whole,
                               atol=1e-12)
    per_frame[10:20, src.slots.index("hand_l")] = False  # and one that differs changes those frames only
    masked = predict_slot_rotations(tiny.session, rot, per_frame, tgt.static_token())
    changed = np.flatnonzero(np.abs(masked - whole).max(axis=(1, 2)) > 0)
    reach = tiny.session.window + int(4 * network.SMOOTH_FRAMES + 0.5)  # a window, and the smoothing's halo
    assert changed.size and changed.min() >= 10 - reach and changed.max() < 20 + reach
    hips = np.zeros((rot.shape[0], 3))
    one = retargeter._to_motion_in_blocks(tgt, whole, hips, motion.fps, "x", block=10**9)
    many = retargeter._to_motion_in_blocks(tgt, whole, hips, motion.fps, "x", block=50)
    assert many.num_frames == one.num_frames == motion.num_frames
    np.testing.assert_allclose(many.rotations, one.rotations, atol=1e-14)
    np.testing.assert_allclose(many.root_positions, one.root_positions, atol=1e-12)


def test_temporal_smoothing_of_the_network_output():
    from moma_rt.runtime.network import smooth_over_time

    rng = np.random.default_rng(0)
    t = 200
    angle = np.linspace(0, 2.0, t)[:, None]  # a smooth turn about x for 3 slots, plus noise
    axis = np.array([1.0, 0.0, 0.0])
    clean = quat.from_rotvec(np.broadcast_to(axis, (t, 3, 3)) * angle[..., None])
    noisy = quat.normalize(clean + rng.normal(scale=0.02, size=clean.shape))
    flipped = noisy * np.where(rng.random((t, 3, 1)) < 0.5, -1.0, 1.0)  # random signs: the same rotations
    out = smooth_over_time(flipped, 1.0)
    assert np.allclose(np.linalg.norm(out, axis=-1), 1.0)
    assert np.all(np.sum(out * flipped, axis=-1) > 0)  # each frame keeps its input's sign

    def err(q):
        return np.mean(1.0 - np.abs(np.sum(q * clean, axis=-1)))

    def jerk(q):
        q = q * np.sign(np.sum(q * clean, axis=-1, keepdims=True))
        return np.mean(np.abs(np.diff(q, n=3, axis=0)))

    assert err(out) < 0.5 * err(noisy) and jerk(out) < 0.2 * jerk(noisy)
    np.testing.assert_allclose(smooth_over_time(clean[:1].repeat(9, 0), 1.0), clean[:1].repeat(9, 0), atol=1e-12)
    # Cut anywhere, with the halo the runtime gives, the interior is the same.
    whole = smooth_over_time(flipped, 1.0)
    part = smooth_over_time(flipped[50:120], 1.0)
    np.testing.assert_allclose(part[4:-4], whole[54:116], atol=1e-12)


def test_network_stage_memory_is_the_output_plus_a_constant(tiny):
    import tracemalloc

    motion, target = _pair("bandai-xbot")
    src = canonical_rig(motion.skeleton, motion=motion)
    static = canonical_rig(target.skeleton).static_token()
    clip = src.slot_rotations(motion)
    extra = {}
    for frames in (2000, 8000):
        rot = np.concatenate([clip] * (frames // clip.shape[0] + 1))[:frames]
        tracemalloc.start()
        pred = predict_slot_rotations(tiny.session, rot, src.present, static)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        extra[frames] = peak - pred.nbytes
    # Four times the frames, not more working memory beside the output (windows and blocks are bounded).
    assert extra[8000] < 1.25 * extra[2000] + 2**20, extra


class _ObservedNoiseModel(_DriftingModel):
    """A stand-in whose output is the input on unobserved slots and noise on observed ones."""

    def run(self, rotations, source_mask, target_static):
        noise = quat.normalize(np.random.default_rng(int(source_mask.sum())).normal(size=rotations.shape))
        return np.where(source_mask[..., None] > 0, noise, rotations).astype(np.float32)


def test_observed_outputs_of_the_network_never_reach_the_served_motion():
    """keep_observed: what the network says on observed slots is not served, and neither the cross-fade
    nor the smoothing carries it into the neighbouring masked frames."""
    motion = load_motion(real_path(*BANDAI_WALK)).slice(0, 90)
    src = canonical_rig(motion.skeleton, motion=motion)
    rot = src.slot_rotations(motion)
    observed = np.broadcast_to(src.present, rot.shape[:2]).copy()
    observed[::3, default_slots().index("hand_l")] = False  # per-frame gaps
    static = np.zeros((src.slots.num_slots, 4))
    noisy = _ObservedNoiseModel(16, 0.0)
    clean = _DriftingModel(16, 0.0)  # the input everywhere it is observed
    clean.run = lambda r, m, s: r  # the identity: the served motion is the input's fill
    a = predict_slot_rotations(noisy, rot, observed, static)
    b = predict_slot_rotations(clean, rot, observed, static)
    np.testing.assert_allclose(a, b, atol=1e-6)
    # Without keep_observed the noise is served, so the check above can fail.
    c = predict_slot_rotations(noisy, rot, observed, static, keep_observed=False)
    assert np.abs(c - b).max() > 0.1


def test_per_frame_gaps_are_served_interpolated_and_absent_slots_by_the_network():
    """gaps="interpolate": a slot the clip has in other frames is served as the heuristic fill's temporal
    interpolation wherever it is missing; a slot missing from every frame is the network's."""
    from moma_rt.fills import heuristic_fill
    from moma_rt import features
    motion = load_motion(real_path(*BANDAI_WALK)).slice(0, 60)
    src = canonical_rig(motion.skeleton, motion=motion)
    rot = src.slot_rotations(motion)
    slots = default_slots()
    # lower_arm_r: a slot the network serves when absent (feet, since stop 24, are served as the fill).
    hand, foot = slots.index("hand_l"), slots.index("lower_arm_r")
    observed = np.broadcast_to(src.present, rot.shape[:2]).copy()
    observed[::3, hand] = False  # per-frame gaps
    observed[:, foot] = False  # absent from the whole clip
    static = np.zeros((slots.num_slots, 4))
    noisy = _ObservedNoiseModel(16, 0.0)
    noisy.run = lambda r, m, s: quat.normalize(np.random.default_rng(1).normal(size=r.shape)).astype(np.float32)
    noisy.info = SimpleNamespace(slots=slots, fills_input=True, mean_local_array=lambda: None, coupling=lambda: None,
                                rest_deviation_array=lambda: None)
    out = predict_slot_rotations(noisy, rot, observed, static, smooth_frames=0)
    yaw = features.heading(rot[:, slots.index("hips")])
    given = features.remove_heading(rot, yaw).astype(np.float32)
    fill = heuristic_fill(np.where(observed[..., None], given, 0.0).astype(np.float32), observed, slots, None)
    expect = features.add_heading(fill.astype(np.float64), yaw)
    np.testing.assert_allclose(quat.angle(quat.mul(quat.conj(out[:, hand]), expect[:, hand])), 0, atol=1e-5)
    # The absent slot is the (noisy) network's: far from the fill. With gaps="network" the gaps are too.
    assert quat.angle(quat.mul(quat.conj(out[:, foot]), expect[:, foot])).mean() > 0.3
    net = predict_slot_rotations(noisy, rot, observed, static, smooth_frames=0, gaps="network")
    assert quat.angle(quat.mul(quat.conj(net[::3, hand]), expect[::3, hand])).mean() > 0.3


class _LeftHandedModel:
    """A stand-in session that turns the left hand by ``angle`` about +y and leaves every other slot as
    given: not mirror-symmetric, so test-time mirroring has something to average."""

    def __init__(self, window: int, angle: float):
        self.window, self.angle = window, angle
        self.info = SimpleNamespace(slots=default_slots(), fills_input=False, mean_local_array=lambda: None, coupling=lambda: None,
                                rest_deviation_array=lambda: None)
        self.hand = self.info.slots.index("hand_l")
        self.batches = []

    def run(self, rotations, source_mask, target_static):
        self.batches.append(rotations.shape[0])
        out = rotations.astype(np.float64).copy()
        turn = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), self.angle)
        out[:, :, self.hand] = quat.mul(turn, out[:, :, self.hand])
        return out.astype(np.float32)


def test_test_time_mirroring_averages_the_mirrored_prediction():
    """mirror=True: each window also runs mirrored (sides swapped, one call for both), and the un-mirrored
    prediction is averaged with the direct one, so a one-sided correction is halved and shows on the
    other side mirrored; a model that returns its input is unchanged by it."""
    slots = default_slots()
    t, s = 40, slots.num_slots
    rot = quat.identity((t, s))
    observed = np.ones(s, dtype=bool)
    static = np.zeros((s, 4))
    angle = 0.4
    model = _LeftHandedModel(16, angle)
    plain = predict_slot_rotations(model, rot, observed, static, keep_observed=False, smooth_frames=0)
    calls_plain = list(model.batches)
    model.batches.clear()
    both = predict_slot_rotations(model, rot, observed, static, keep_observed=False, smooth_frames=0,
                                  mirror=True)
    assert sum(model.batches) == 2 * sum(calls_plain) and len(model.batches) == len(calls_plain)
    left, right = slots.index("hand_l"), slots.index("hand_r")
    y = np.array([0.0, 1.0, 0.0])
    np.testing.assert_allclose(quat.standardize(plain[:, left]),
                               np.broadcast_to(quat.from_axis_angle(y, angle), (t, 4)), atol=1e-6)
    np.testing.assert_allclose(quat.standardize(both[:, left]),
                               np.broadcast_to(quat.from_axis_angle(y, angle / 2), (t, 4)), atol=1e-6)
    np.testing.assert_allclose(quat.standardize(both[:, right]),
                               np.broadcast_to(quat.from_axis_angle(y, -angle / 2), (t, 4)), atol=1e-6)
    others = np.setdiff1d(np.arange(s), [left, right])
    np.testing.assert_allclose(quat.standardize(both[:, others]), quat.identity((t, len(others))), atol=1e-6)
    # An identity model: mirroring and un-mirroring give the input back exactly.
    model.angle = 0.0
    np.testing.assert_allclose(
        quat.standardize(predict_slot_rotations(model, rot, observed, static, keep_observed=False,
                                                smooth_frames=0, mirror=True)),
        quat.identity((t, s)), atol=1e-6)


class _TurningModel:
    """A contract-2 stand-in: every slot it returns is its input turned by ``angle`` about its own +x."""

    def __init__(self, window: int, angle: float, mean_local: np.ndarray, rest_deviation: np.ndarray | None = None):
        self.window, self.angle = window, angle
        self.info = SimpleNamespace(slots=default_slots(), fills_input=True, mean_local_array=lambda: mean_local,
                                    coupling=lambda: None, rest_deviation_array=lambda: rest_deviation)

    def run(self, rotations, source_mask, target_static):
        turn = quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), self.angle)
        return quat.mul(rotations.astype(np.float64), turn).astype(np.float32)


def test_finger_links_the_source_lacks_get_the_mean_pose_not_the_network():
    """A hand whose fingers the source has none of is served the heuristic fill (the mean local rotation
    relative to the served hand); since stop 24 so are a hand's missing links when one finger link is
    observed (the network's were worse on training clips too), and the observed link keeps the source's
    rotation; fill_leaves=False serves the network everywhere."""
    from moma_rt.fills import unsupported_leaves
    slots = default_slots()
    t, s = 24, slots.num_slots
    rng = np.random.default_rng(2)
    rot = quat.normalize(quat.identity((t, s)) + 0.2 * rng.normal(size=(t, s, 4)))
    mean_local = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.full(s, 0.3))
    finger = np.array([k == "finger" for k in slots.kinds])
    left = np.array([g == "hand_l" for g in slots.groups]) & finger
    observed = ~finger
    observed[slots.index("index1_r")] = True  # the right hand has one finger link
    leaves = unsupported_leaves(observed, slots)
    assert np.array_equal(leaves, left)  # face and tail are observed here
    model = _TurningModel(16, 0.5, mean_local)
    out = predict_slot_rotations(model, rot, observed, np.zeros((s, 4)), smooth_frames=0)
    # Heading-free comparisons: the stand-in's input has the clip's heading taken out.
    from moma_rt import features
    yaw = features.heading(rot[:, slots.index("hips")])
    free = features.remove_heading(out, yaw)
    for name in ("index1_l", "index3_l", "thumb2_l"):
        i = slots.index(name)
        p = int(slots.parents[i])
        np.testing.assert_allclose(quat.standardize(free[:, i]),
                                   quat.standardize(quat.mul(free[:, p], np.broadcast_to(mean_local[i], (t, 4)))),
                                   atol=1e-6)
    # The right hand's unobserved links are the fill too: the thumb (nothing on its chain) the mean pose; the
    # other long fingers, since stop 29, the bends of the index, the one long finger the source has (rule 5).
    i = slots.index("thumb1_r")
    np.testing.assert_allclose(quat.standardize(free[:, i]),
                               quat.standardize(quat.mul(free[:, slots.parents[i]],
                                                         np.broadcast_to(mean_local[i], (t, 4)))), atol=1e-6)
    for name in ("middle1_r", "middle2_r", "pinky3_r"):
        i, j = slots.index(name), slots.index("index" + name[-3:])
        np.testing.assert_allclose(quat.standardize(quat.mul(quat.conj(free[:, slots.parents[i]]), free[:, i])),
                                   quat.standardize(quat.mul(quat.conj(free[:, slots.parents[j]]), free[:, j])),
                                   atol=1e-6)
    i = slots.index("index1_r")
    np.testing.assert_allclose(quat.standardize(out[:, i]), quat.standardize(rot[:, i]), atol=1e-5)
    network = predict_slot_rotations(model, rot, observed, np.zeros((s, 4)), smooth_frames=0, fill_leaves=False)
    i = slots.index("index2_l")
    assert np.min(quat.angle(quat.mul(quat.conj(network[:, i]), out[:, i]))) > 0.1
    # A model with the mean pose about each rig's rest (moma.rest_deviation), given the target's rest: the
    # hand it has no finger of gets that, about the target's rest; the right hand's links keep their fill.
    deviation = quat.normalize(quat.identity((s,)) + 0.2 * rng.normal(size=(s, 4)))
    target_rest = quat.normalize(quat.identity((s,)) + 0.2 * rng.normal(size=(s, 4)))
    static = np.zeros((s, 4))
    static[:, 3] = 1.0  # a target with every slot (the rule serves only slots the target has)
    about_rest = predict_slot_rotations(_TurningModel(16, 0.5, mean_local, deviation), rot, observed,
                                        static, smooth_frames=0, target_rest=target_rest)
    free_rest = features.remove_heading(about_rest, yaw)
    for name in ("index1_l", "index3_l", "thumb2_l"):
        i = slots.index(name)
        p = int(slots.parents[i])
        local = quat.mul(quat.mul(quat.conj(target_rest[p]), target_rest[i]), deviation[i])
        np.testing.assert_allclose(quat.standardize(free_rest[:, i]),
                                   quat.standardize(quat.mul(free_rest[:, p], np.broadcast_to(local, (t, 4)))),
                                   atol=1e-6)
    right = [slots.index(n) for n in ("thumb1_r", "middle2_r", "index1_r")]
    np.testing.assert_allclose(about_rest[:, right], out[:, right], atol=1e-6)


def test_toes_the_source_lacks_get_the_fill_not_the_network():
    """A source without the left toes: they are served as the mean local rotation relative to the served
    foot (the network's toes were worse on Mixamo rigs, ``fills.served_as_fill``); the right toes, observed,
    keep the source's rotation."""
    slots = default_slots()
    t, s = 24, slots.num_slots
    rng = np.random.default_rng(3)
    rot = quat.normalize(quat.identity((t, s)) + 0.2 * rng.normal(size=(t, s, 4)))
    mean_local = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.full(s, 0.3))
    observed = np.ones(s, dtype=bool)
    observed[[slots.index("toe_l"), slots.index("toe_end_l")]] = False
    out = predict_slot_rotations(_TurningModel(16, 0.5, mean_local), rot, observed, np.zeros((s, 4)),
                                 smooth_frames=0)
    from moma_rt import features
    free = features.remove_heading(out, features.heading(rot[:, slots.index("hips")]))
    for name in ("toe_l", "toe_end_l"):
        i = slots.index(name)
        p = int(slots.parents[i])
        np.testing.assert_allclose(quat.standardize(free[:, i]),
                                   quat.standardize(quat.mul(free[:, p], np.broadcast_to(mean_local[i], (t, 4)))),
                                   atol=1e-6)
    i = slots.index("toe_r")
    np.testing.assert_allclose(quat.standardize(out[:, i]), quat.standardize(rot[:, i]), atol=1e-5)


def test_spine1_and_spine2_a_source_lacks_are_served_between_its_spine_and_neck():
    """A source without spine1 and spine2 (P1's spine links): both are served from the observed spine, neck
    and clavicles about the target's rest (fills.spine_links_between; without clavicles a third and two
    thirds of the way on the slerp from the spine to the neck), not the network's correction nor the chain
    fill the network reads; the observed spine, neck and head keep the source's rotations."""
    from moma_rt.fills import spine_links_between
    from moma_rt.fills import heuristic_fill
    slots = default_slots()
    t, s = 24, slots.num_slots
    rng = np.random.default_rng(4)
    rot = quat.normalize(quat.identity((t, s)) + 0.2 * rng.normal(size=(t, s, 4)))
    mean_local = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.full(s, 0.3))
    observed = np.ones(s, dtype=bool)
    observed[[slots.index("spine1"), slots.index("spine2")]] = False
    model = _TurningModel(16, 0.5, mean_local)
    static = np.zeros((s, 4))
    static[:, 3] = 1.0  # a target with every slot: the links at a third and two thirds
    rest = quat.normalize(quat.identity((s,)) + 0.2 * rng.normal(size=(s, 4)))
    served = predict_slot_rotations(model, rot, observed, static, smooth_frames=0, target_rest=rest)
    network = predict_slot_rotations(model, rot, observed, static, smooth_frames=0, fill_leaves=False)
    fill = heuristic_fill(rot, observed, slots, mean_local)
    want = spine_links_between(rot, observed, slots, target_rest=rest)
    no_clavicles = observed.copy()
    no_clavicles[slots.index("clavicle_r")] = False
    without = predict_slot_rotations(model, rot, no_clavicles, static, smooth_frames=0)
    spine, neck = rot[:, slots.index("spine")], rot[:, slots.index("neck")]
    for name, share in (("spine1", 1 / 3), ("spine2", 2 / 3)):
        i = slots.index(name)
        np.testing.assert_allclose(quat.standardize(served[:, i]), quat.standardize(want[:, i]), atol=1e-5)
        np.testing.assert_allclose(quat.standardize(without[:, i]),
                                   quat.standardize(quat.slerp(spine, neck, share)), atol=1e-5)
        assert np.min(quat.angle(quat.mul(quat.conj(without[:, i]), served[:, i]))) > 1e-3, name
        assert np.min(quat.angle(quat.mul(quat.conj(network[:, i]), served[:, i]))) > 0.05, name
        assert np.min(quat.angle(quat.mul(quat.conj(fill[:, i]), served[:, i]))) > 0.01, name
    for name in ("neck", "spine", "head"):
        i = slots.index(name)
        np.testing.assert_allclose(quat.standardize(served[:, i]), quat.standardize(rot[:, i]), atol=1e-5)
    # A target without spine1 keeps the chain fill for its spine2.
    static[slots.index("spine1"), 3] = 0.0
    lean = predict_slot_rotations(model, rot, observed, static, smooth_frames=0)
    i = slots.index("spine2")
    np.testing.assert_allclose(quat.standardize(lean[:, i]), quat.standardize(fill[:, i]), atol=1e-5)


def test_a_neck_the_source_never_has_is_served_at_rest_under_its_served_parent():
    """A source without a neck (P1's neck pattern): the neck is served at rest under the served spine2 (the
    same canonical rotation, as a copy retarget leaves it), not the network's correction, and the observed
    head keeps its own rotation (fills.served_at_rest)."""
    slots = default_slots()
    t, s = 24, slots.num_slots
    rng = np.random.default_rng(5)
    rot = quat.normalize(quat.identity((t, s)) + 0.2 * rng.normal(size=(t, s, 4)))
    mean_local = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.full(s, 0.3))
    observed = np.ones(s, dtype=bool)
    neck, spine2, head = slots.index("neck"), slots.index("spine2"), slots.index("head")
    observed[neck] = False
    model = _TurningModel(16, 0.5, mean_local)
    served = predict_slot_rotations(model, rot, observed, np.zeros((s, 4)), smooth_frames=0)
    network = predict_slot_rotations(model, rot, observed, np.zeros((s, 4)), smooth_frames=0, fill_leaves=False)
    # About the target's own rest: the neck turns from its rest as the served spine2 turns from its own.
    target_rest = quat.normalize(quat.identity((s,)) + 0.2 * rng.normal(size=(s, 4)))
    rested = predict_slot_rotations(model, rot, observed, np.zeros((s, 4)), smooth_frames=0,
                                    target_rest=target_rest)
    want = quat.mul(rot[:, spine2], quat.mul(quat.conj(target_rest[spine2]), target_rest[neck]))
    np.testing.assert_allclose(quat.standardize(rested[:, neck]), quat.standardize(want), atol=1e-5)
    np.testing.assert_allclose(quat.standardize(served[:, neck]), quat.standardize(served[:, spine2]), atol=1e-6)
    np.testing.assert_allclose(quat.standardize(served[:, head]), quat.standardize(rot[:, head]), atol=1e-5)
    assert np.min(quat.angle(quat.mul(quat.conj(network[:, neck]), served[:, neck]))) > 0.05


def test_a_clip_shorter_than_the_window_is_served_as_training_fills_it(tiny):
    """Training fills a short clip's window by holding its last frame; the runtime does the same, so a pose
    (1-3 frames) is never a window the network has not seen."""
    motion, target = _pair("bandai-xbot")
    src = canonical_rig(motion.skeleton, motion=motion)
    tgt = canonical_rig(target.skeleton)
    session = tiny.session
    rot = src.slot_rotations(motion.slice(100, 103))
    observed = src.present.copy()
    observed[[src.slots.index("spine1"), src.slots.index("lower_arm_l")]] = False
    held = np.concatenate([rot, np.repeat(rot[-1:], session.window - 3, axis=0)])
    for keep in (True, False):
        short = predict_slot_rotations(session, rot, observed, tgt.static_token(), keep_observed=keep)
        assert short.shape == rot.shape
        full = predict_slot_rotations(session, held, observed, tgt.static_token(), keep_observed=keep)
        np.testing.assert_allclose(short, full[:3], atol=1e-12)
    # A per-frame mask is held with the frames; a single frame works too.
    per_frame = np.broadcast_to(observed, rot.shape[:2]).copy()
    per_frame[1, src.slots.index("hand_r")] = False
    short = predict_slot_rotations(session, rot, per_frame, tgt.static_token())
    full = predict_slot_rotations(session, held, np.concatenate([per_frame, np.repeat(per_frame[-1:],
                                  session.window - 3, axis=0)]), tgt.static_token())
    np.testing.assert_allclose(short, full[:3], atol=1e-12)
    one = predict_slot_rotations(session, rot[:1], observed, tgt.static_token())
    assert one.shape == (1,) + rot.shape[1:] and np.all(np.isfinite(one))
    # Not what a window of the clip's own 3 frames gives (before stop 28): the output depends on the window.
    three = SimpleNamespace(window=3, info=session.info, run=session.run)
    own = predict_slot_rotations(three, rot, observed, tgt.static_token(), keep_observed=False)
    assert not np.allclose(own, predict_slot_rotations(session, rot, observed, tgt.static_token(),
                                                       keep_observed=False), atol=1e-6)


@pytest.mark.parametrize("pattern, clip", [("spine links", ("Soldier.glb", "Run")), ("neck", ("Xbot.glb", "headShake"))])
def test_torso_links_a_source_lacks_are_better_than_copy_on_real_clips(default_model, pattern, clip):  # noqa: F811
    """P1's spine links on Soldier's own run and its neck on Xbot's head shake (training clips), through the
    Retargeter. Spine1 and
    spine2 are served from the spine, neck and clavicles about the rig's rest curve
    (fills.spine_links_between); a missing neck at the rig's rest under spine2 (fills.rest_under_parent).
    Both put the joints and the bone ends above them nearer the truth than copy, which holds missing links
    at their parent's canonical rotation (stop 30's slerp to the neck: 2x copy on spine2's position).
    Measured on these 60 frames, removed joints / bone ends over copy's: spine links 0.11x / 0.55x; neck
    exact for both / 0.56x (on Soldier's run the rig's rest neck is worse, 6.3e-7 against 2.2e-7: the
    training clips split on it, docs/model.md "Stop 31")."""
    from moma_rt.baseline import retarget_copy
    from moma_rt.evaluation.p1_cross_skeleton import P1_VARIANTS, p1_bone_ends, p1_removed_joints
    from moma_rt.motion import remove_joints
    from moma_rt.slots import SlotMapping

    path = ("characters", "mixamo", clip[0])
    character = _load("character", path)
    retargeter = Retargeter(default_model, threads=1)
    full = _load("motion", path, clip[1]).resample(retargeter.session.fps).slice(0, 60)
    rig = canonical_rig(full.skeleton, motion=full)
    removed = p1_removed_joints(rig, P1_VARIANTS[pattern])
    poor = remove_joints(full, [full.skeleton.names[j] for j in removed], end_sites=True)
    kept = [full.skeleton.names.index(n) for n in poor.skeleton.names]
    oracle = SlotMapping(poor.skeleton, rig.slots, rig.mapping.joint_slots[kept].copy(), ("oracle",) * len(kept))
    poor_rig = canonical_rig(poor.skeleton, oracle, motion=poor)
    hips = rig.mapping.joint_for("hips")
    truth = full.fk()[1]
    truth = truth - truth[:, hips:hips + 1]

    def errors(out):
        p = out.fk()[1]
        p = p - p[:, hips:hips + 1]
        return [float(np.mean(np.sum((p[:, js] - truth[:, js]) ** 2, axis=-1))) / rig.height ** 2
                for js in (removed, p1_bone_ends(rig, removed))]

    moma = errors(retargeter.retarget(poor, character, optimize=False, source_mapping=oracle).motion)
    copy = errors(retarget_copy(poor, character, source_rig=poor_rig, target_rig=rig))
    if pattern == "spine links":
        assert moma[0] < 0.3 * copy[0] and moma[1] < 0.75 * copy[1], (moma, copy)
    else:
        assert moma[0] < 1e-12 and copy[0] < 1e-12  # the neck's own position follows spine2
        assert moma[1] < 0.75 * copy[1], (moma, copy)
