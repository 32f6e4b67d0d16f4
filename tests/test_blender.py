"""The Blender bridge (moma_rt.io.blender) and FBX output.

Without Blender (CI): finding Blender, its error messages, timeouts, the stderr tail, atomic output and the
CLI's ``--format fbx`` plumbing, with a plain Python standing in for Blender (tests/fake_blender.py).

With Blender (``MOMA_BLENDER`` or ``blender`` on PATH; skipped otherwise): a real retarget (a Bandai clip on
the Mixamo Soldier, two skinned meshes) written as GLB imports into Blender with its armature, action, meshes
and vertex groups, and Blender's evaluated pose matches our FK and our skinning; the FBX written through
Blender reads back with our ufbx reader with the same joints, frames, fps and world positions.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from moma_rt import quat
from moma_rt.demo import demo_character, demo_motion
from moma_rt.errors import InvalidDataError, MomaError, OptionalDependencyError
from moma_rt.io import blender as bridge
from moma_rt.io import load_character, load_motion, save_motion
from moma_rt.io.blender import BlenderError, find_blender, run_blender

from conftest import real_path

HERE = Path(__file__).parent
FAKE = HERE / "fake_blender.py"
PROBE = HERE / "blender_probe.py"
FRAMES = 24  # a second of the clip: Blender's startup dominates anyway

# Tolerances, in metres on a 1.8 m character. Every number on the way is float32 at least once (GLB
# accessors, Blender's matrices, FBX curve keys), i.e. a relative error of 6e-8 per step; a joint 20 steps
# down the chain, 2 m from the origin, is then within about 20 * 6e-8 * 2 m = 2.4e-6 m. 1e-4 m (0.1 mm)
# leaves a margin of 40 for Blender's own matrix products, and is 1000x below any real mistake (a wrong
# axis, unit or frame offset moves joints by centimetres or more).
# Measured (Soldier, 24 frames): Blender's bone heads 4.6e-6 m, the FBX read back 4.3e-6 m, skinned meshes
# 4.0e-6 m (Blender) and 2.5e-6 m (FBX) off ours. Rotations: float32 quaternions, 1e-7 rad a step.
POSITION_TOL = 1e-4
SKIN_TOL = 1e-4
ROTATION_TOL = 1e-4  # radians


def _blender_or_skip():
    try:
        return find_blender()
    except OptionalDependencyError as e:
        pytest.skip(f"no Blender: {e.message} (run with MOMA_BLENDER=/work/venv-blender/bin/python)")


# -- without Blender ------------------------------------------------------------------------------------

def test_no_blender_says_how_to_get_one(tmp_path):
    with pytest.raises(OptionalDependencyError) as e:
        find_blender({"PATH": str(tmp_path)})
    msg = str(e.value)
    assert "MOMA_BLENDER" in msg and "pip install bpy" in msg and "blender.org" in msg and "GPL" in msg


def test_moma_blender_that_does_not_exist(tmp_path):
    missing = tmp_path / "nowhere" / "blender"
    with pytest.raises(OptionalDependencyError, match=f"MOMA_BLENDER={missing} does not exist"):
        find_blender({"MOMA_BLENDER": str(missing), "PATH": ""})
    plain = tmp_path / "blender"
    plain.write_text("not executable")
    with pytest.raises(OptionalDependencyError, match="not an executable file"):
        find_blender({"MOMA_BLENDER": str(plain), "PATH": ""})


def test_kinds_and_command_lines(tmp_path):
    exe = tmp_path / "blender"
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    b = find_blender({"PATH": str(tmp_path)})
    assert b.kind == "blender" and b.executable == str(exe)
    assert b.command("s.py", ["a", "b"]) == [str(exe), "-b", "--factory-startup", "--python-exit-code", "1",
                                             "--python", "s.py", "--", "a", "b"]
    py = find_blender({"MOMA_BLENDER": sys.executable, "PATH": ""})
    assert py.kind == "python" and py.command("s.py", ["a"]) == [py.executable, "s.py", "a"]


def test_run_failure_names_the_file_and_shows_stderr_tail(tmp_path):
    script = tmp_path / "boom.py"
    script.write_text("import sys\nfor i in range(100): print('noise', i, file=sys.stderr)\n"
                      "raise RuntimeError('the real reason')\n")
    py = bridge.Blender(sys.executable, "python")
    with pytest.raises(BlenderError) as e:
        run_blender(script, [], path=tmp_path / "out.fbx", blender=py)
    msg = str(e.value)
    assert msg.startswith(str(tmp_path / "out.fbx")) and "exit status 1" in msg
    assert "RuntimeError: the real reason" in msg and "noise 50" not in msg  # the tail, not the whole log


def test_run_timeout(tmp_path):
    script = tmp_path / "slow.py"
    script.write_text("import time\ntime.sleep(30)\n")
    with pytest.raises(BlenderError, match="no answer in 0.5 s"):
        run_blender(script, [], path="x.fbx", timeout=0.5, blender=bridge.Blender(sys.executable, "python"))


@pytest.fixture
def fake_blender(monkeypatch):
    """Blender replaced by tests/fake_blender.py run by this Python; FAKE_BLENDER picks its behaviour."""
    monkeypatch.setenv("MOMA_BLENDER", sys.executable)
    monkeypatch.setattr(bridge, "FBX_SCRIPT", FAKE)
    return monkeypatch


def _demo():
    c = demo_character()
    return c, demo_motion().slice(0, 5)


def test_save_fbx_goes_through_our_glb(tmp_path, fake_blender):
    c, m = _demo()
    out = tmp_path / "sub" / "walk.fbx"
    info = bridge.write_fbx(c, m, out, clip_name="walk")
    assert out.read_bytes().startswith(bridge.FBX_MAGIC)
    assert info["glb_bytes"] > 1000 and info["options"] == {"fps": bridge.fbx_fps(m.fps), "clip_name": "walk"}
    assert save_motion(m, tmp_path / "b.fbx", character=c) == tmp_path / "b.fbx"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporaries left


@pytest.mark.parametrize("mode, match", [("fail", "(?s)exit status 3.*0 armatures"), ("garbage", "not a binary FBX"),
                                         ("silent", "without writing")])
def test_failed_conversion_leaves_no_file_and_keeps_the_old_one(tmp_path, fake_blender, mode, match):
    c, m = _demo()
    fake_blender.setenv("FAKE_BLENDER", mode)
    new, old = tmp_path / "new.fbx", tmp_path / "old.fbx"
    old.write_bytes(b"previous")
    for out in (new, old):
        with pytest.raises(BlenderError, match=match) as e:
            save_motion(m, out, character=c)
        assert str(out) in str(e.value)
    assert not new.exists() and old.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.fbx"]


def test_save_fbx_needs_a_character_and_blender(tmp_path, monkeypatch):
    c, m = _demo()
    with pytest.raises(MomaError, match="needs the character"):
        save_motion(m, tmp_path / "a.fbx")
    monkeypatch.setenv("MOMA_BLENDER", str(tmp_path / "no-blender"))
    with pytest.raises(OptionalDependencyError, match="MOMA_BLENDER"):
        save_motion(m, tmp_path / "a.fbx", character=c)
    assert not (tmp_path / "a.fbx").exists()


def test_bad_motion_names_the_fbx_not_the_temporary_glb(tmp_path, fake_blender):
    c, m = _demo()
    with pytest.raises(InvalidDataError) as e:
        save_motion(m.slice(0, 0), tmp_path / "empty.fbx", character=c)
    assert str(e.value).startswith(str(tmp_path / "empty.fbx"))


def test_cli_format_fbx(tmp_path, fake_blender, capsys):
    from moma_rt.runtime.cli import main
    out = tmp_path / "demo"
    assert main(["--demo", "--format", "fbx", "--method", "copy", "--no-optimize", "--out", str(out)]) == 0
    assert (out / "demo_retargeted.fbx").read_bytes().startswith(bridge.FBX_MAGIC)
    # A batch without Blender stops before any work, saying why.
    fake_blender.setenv("MOMA_BLENDER", str(tmp_path / "missing-blender"))
    src = out / "demo_source.bvh"
    assert main([str(src), "--target", str(src), "--format", "fbx", "--out", str(tmp_path / "o"), "--quiet"]) == 1
    assert "MOMA_BLENDER" in capsys.readouterr().err and not (tmp_path / "o").exists()


# -- with Blender: a real retarget through a real client ------------------------------------------------

@pytest.fixture(scope="module")
def blender():
    return _blender_or_skip()


@pytest.fixture(scope="module")
def retarget(blender, tmp_path_factory):
    """A Bandai clip (first FRAMES frames) retargeted onto the Mixamo Soldier (copy, no optimizer), written
    as GLB; with our FK of the written motion."""
    from moma_rt.runtime.retargeter import Retargeter
    src = real_path("motions", "bandai-1", "data", "dataset-1_walk_normal_001.bvh")
    target = real_path("characters", "mixamo", "Soldier.glb")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = Retargeter().retarget(load_motion(src).slice(0, FRAMES), target, method="copy", optimize=False)
    tmp = tmp_path_factory.mktemp("blender")
    glb = result.save(tmp / "soldier_walk.glb")
    return result, glb, tmp


@pytest.fixture(scope="module")
def probe(blender, retarget):
    """What Blender made of our GLB (tests/blender_probe.py)."""
    result, glb, tmp = retarget
    out = tmp / "probe.npz"
    run_blender(PROBE, [str(glb), str(out), repr(result.motion.fps)], path=glb, blender=blender)
    return dict(np.load(out))


def _blender_to_gltf(p: np.ndarray) -> np.ndarray:
    """Blender's glTF importer turns glTF's Y up into Blender's Z up: glTF (x, y, z) is Blender (x, -z, y)."""
    return np.stack([p[..., 0], p[..., 2], -p[..., 1]], axis=-1)


def test_glb_imports_into_blender_with_armature_and_action(retarget, probe):
    result, _, _ = retarget
    names = list(result.motion.skeleton.names)
    bones = [str(b) for b in probe["bones"]]
    assert sorted(bones) == sorted(names)
    start, end = probe["frame_range"]
    assert end - start + 1 == result.motion.num_frames
    assert str(probe["action"]).startswith(result.motion.name)  # our clip is the active action
    _, ours = result.motion.fk()
    theirs = _blender_to_gltf(probe["heads"])[:, [bones.index(n) for n in names]]
    err = np.linalg.norm(theirs - ours, axis=-1)
    assert err.max() < POSITION_TOL, f"Blender's bone heads are {err.max():.2e} m off our FK"
    assert np.ptp(ours[:, 0], axis=0).max() > 0.05  # the hips really move: the comparison is not of a still pose


def test_glb_mesh_and_skin_come_through_blender(retarget, probe):
    from scipy.spatial import cKDTree
    result, _, _ = retarget
    c = result.character
    skinned = probe["armature_modifier"] == 1
    assert skinned.sum() == 2  # Soldier: two skinned meshes (and an unskinned icosphere, which we skip too)
    assert probe["mesh_vertices"][skinned].sum() == c.num_vertices
    assert probe["weighted"][skinned].sum() == c.num_vertices
    groups = set("\n".join(str(g) for g in probe["mesh_groups"][skinned]).split("\n"))
    used = {c.skeleton.names[j] for j in np.unique(c.skin_joints[c.skin_weights > 0])}
    assert used <= groups <= set(c.skeleton.names)
    wr, wp = result.motion.fk()
    start = 0
    mid = (result.motion.num_frames - 1) // 2
    for f in (start, mid):
        ours = c.skin(wr[f], wp[f])
        theirs = _blender_to_gltf(probe[f"skinned_{f}"])
        # Blender keeps the GLB's vertices but may reorder them per mesh: compare as point sets, both ways.
        d1, _ = cKDTree(ours).query(theirs)
        d2, _ = cKDTree(theirs).query(ours)
        assert max(d1.max(), d2.max()) < SKIN_TOL, f"frame {f}: skinned vertices {max(d1.max(), d2.max()):.2e} m off"


@pytest.fixture(scope="module")
def fbx(retarget):
    result, _, tmp = retarget
    out = tmp / "soldier_walk.fbx"
    result.save(out)
    return out


def test_fbx_reads_back_with_our_reader(retarget, fbx):
    pytest.importorskip("ufbx", reason='reading the FBX back needs ufbx: pip install "moma-rt[fbx]"')
    result, _, _ = retarget
    ours_motion = result.motion
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        back = load_motion(fbx)
    names = list(ours_motion.skeleton.names)
    assert sorted(back.skeleton.names) == sorted(names)
    assert back.num_frames == ours_motion.num_frames
    assert back.fps == pytest.approx(ours_motion.fps, rel=1e-4)  # 30.00003 (BVH 0.0333333 s) is written as 30
    assert back.name == ours_motion.name
    order = [back.skeleton.names.index(n) for n in names]
    ours_rot, ours = ours_motion.fk()
    theirs_rot, theirs = (x[:, order] for x in back.fk())
    err = np.linalg.norm(theirs - ours, axis=-1)
    assert err.max() < POSITION_TOL, f"the FBX's joints are {err.max():.2e} m off our FK"
    # Blender gives bones its own axes (each points at its child), so world rotations differ from ours by a
    # constant per joint: ours^-1 * theirs is the same on every frame. This catches a twist about a bone,
    # which moves no joint.
    offset = quat.mul(quat.conj(ours_rot), theirs_rot)
    drift = quat.angle(quat.mul(quat.conj(offset[:1]), offset))
    assert drift.max() < ROTATION_TOL, f"a joint's rotation drifts {drift.max():.2e} rad from ours"


def test_fbx_character_reads_back_and_skins_like_ours(retarget, fbx):
    """The FBX's skinned mesh, posed by the FBX's own take, is our skinned mesh (as point sets: the FBX's
    vertex order is Blender's)."""
    pytest.importorskip("ufbx", reason='reading the FBX back needs ufbx: pip install "moma-rt[fbx]"')
    from scipy.spatial import cKDTree
    result, _, _ = retarget
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = load_character(fbx)
        back = load_motion(fbx)
    assert c.skeleton.names == back.skeleton.names
    assert sorted(c.skeleton.names) == sorted(result.character.skeleton.names)
    assert c.num_vertices == result.character.num_vertices and c.num_faces == result.character.num_faces
    f = result.motion.num_frames // 2
    theirs = c.skin(*(x[f] for x in back.fk()))
    ours = result.character.skin(*(x[f] for x in result.motion.fk()))
    d = max(cKDTree(ours).query(theirs)[0].max(), cKDTree(theirs).query(ours)[0].max())
    assert d < SKIN_TOL, f"the FBX's skinned mesh is {d:.2e} m off ours"
