"""The build-farm CLI on real clips: failures isolated and reported, atomic outputs with deterministic names,
up-to-date outputs skipped, shards disjoint and covering, --jobs 2 equal to --jobs 1, usage errors; and
``moma-rt map`` / ``moma-rt info``."""

from __future__ import annotations

import json
import os
import re
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from moma_rt import load_motion
from moma_rt.cli import main as moma_rt_main
from moma_rt.runtime.batch import plan_jobs
from moma_rt.runtime.cli import main as retarget_main
from tests.conftest import real_path
from tests.runtime_fixtures import run, tiny_checkpoint, tiny_model  # noqa: F401  (fixtures)

warnings.filterwarnings("ignore", category=UserWarning)

BANDAI = ("dash_normal_001", "run_normal_001", "walk-back_normal_001", "walk_normal_001", "bow_active_001",
          "kick_normal_001")
XBOT = ("characters", "mixamo", "Xbot.glb")
SOLDIER_CLIPS = ("Idle", "Run", "TPose", "Walk")
EXPECTED = ({f"dataset-1_{n}.glb" for n in BANDAI} | {f"soldier__{c}.glb" for c in SOLDIER_CLIPS}
            | {"sub/01_01.glb"})


def _files(folder: Path) -> set[str]:
    """Output files, without the hidden settings records beside them (checked to exist for each)."""
    out = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file() and not p.name.startswith(".")}
    for name in out:
        if not name.endswith(".json"):
            assert (folder / name).with_name(f".{Path(name).name}.moma.json").is_file(), name
    return out


@pytest.fixture(scope="module")
def clips(tmp_path_factory) -> Path:
    """6 Bandai clips and CMU 01_01 (in a subfolder) as links, a truncated BVH, and Soldier.glb's 4 clips."""
    folder = tmp_path_factory.mktemp("clips")
    (folder / "sub").mkdir()
    for name in BANDAI:
        (folder / f"dataset-1_{name}.bvh").symlink_to(real_path("motions", "bandai-1", "data", f"dataset-1_{name}.bvh"))
    (folder / "sub" / "01_01.bvh").symlink_to(real_path("motions", "cmu", "01_01.bvh"))
    (folder / "soldier.glb").symlink_to(real_path("characters", "mixamo", "Soldier.glb"))
    whole = real_path("motions", "bandai-1", "data", "dataset-1_walk_normal_001.bvh").read_bytes()
    (folder / "broken.bvh").write_bytes(whole[:20000])
    (folder / "notes.json").write_text('{"label": "not a motion"}')  # ignored: not a DeepMimic file
    return folder


def _retarget(args: list[str], capsys) -> tuple[int, str, str]:
    rc = retarget_main(args)
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="module")
def first_run(clips, tiny_model, tmp_path_factory):
    """One full run over the folder; later tests read its outputs and report."""
    out = tmp_path_factory.mktemp("out")
    report = out.parent / (out.name + "_report.json")
    args = [str(clips), "--target", str(real_path(*XBOT)), "--out", str(out), "--model", str(tiny_model),
            "--no-optimize", "--report", str(report)]
    rc = retarget_main(args)
    return SimpleRun(rc, out, json.loads(report.read_text()), args, report)


class SimpleRun:
    def __init__(self, rc, out, report, args, report_path):
        self.rc, self.out, self.report, self.args, self.report_path = rc, out, report, args, report_path


def test_good_clips_finish_and_the_bad_one_is_reported(first_run, clips):
    assert first_run.rc == 1
    rep = first_run.report
    assert [f["source"] for f in rep["failed"]] == [str(clips / "broken.bvh")]
    reason = rep["failed"][0]["error"]
    assert str(clips / "broken.bvh") in reason and "truncated" in reason and re.search(r"\.bvh:\d+:", reason)
    assert "traceback" not in rep["failed"][0]  # a user error, not an internal one
    assert len(rep["done"]) == len(EXPECTED) and rep["inputs"] == len(EXPECTED) + 1 and not rep["skipped"]
    for d in rep["done"]:
        assert d["frames"] > 0 and Path(d["output"]).is_file()
    # Deterministic names, and nothing else in the folder: no partial or temporary files.
    assert _files(first_run.out) == EXPECTED
    soldier = load_motion(first_run.out / "soldier__Walk.glb", clip="Walk")
    assert soldier.skeleton.names[0].startswith("mixamorig")


def test_outputs_match_the_library(first_run, clips, tiny_model):
    from moma_rt import Retargeter
    result = Retargeter(tiny_model).retarget(clips / "dataset-1_run_normal_001.bvh", real_path(*XBOT), optimize=False)
    back = load_motion(first_run.out / "dataset-1_run_normal_001.glb", clip=result.motion.name)
    assert back.num_frames == result.motion.num_frames
    np.testing.assert_allclose(back.fk()[1], result.motion.fk()[1], atol=1e-4)


def test_rerun_skips_up_to_date_outputs_and_force_redoes_them(first_run, clips, capsys):
    before = {p: (first_run.out / p).stat().st_mtime_ns for p in EXPECTED}
    stale = first_run.out / "dataset-1_dash_normal_001.glb"
    os.utime(stale, ns=(0, 0))  # older than its source: must be redone
    rc, out, err = _retarget(first_run.args, capsys)
    assert rc == 1  # the broken clip still fails
    rep = json.loads(first_run.report_path.read_text())
    assert [d["output"] for d in rep["done"]] == [str(stale)]
    assert len(rep["skipped"]) == len(EXPECTED) - 1 and all(s["reason"] == "up to date" for s in rep["skipped"])
    assert f"1 retargeted, {len(EXPECTED) - 1} up to date, 1 failed" in out
    for p in EXPECTED - {stale.name}:
        assert (first_run.out / p).stat().st_mtime_ns == before[p]

    rc, out, err = _retarget(first_run.args + ["--force"], capsys)
    rep = json.loads(first_run.report_path.read_text())
    assert rc == 1 and len(rep["done"]) == len(EXPECTED) and not rep["skipped"]
    assert _files(first_run.out) == EXPECTED


def test_a_newer_model_redoes_outputs(clips, tiny_model, tmp_path, capsys, monkeypatch):
    # The bundled model (found through $MOMA_MODEL here) is a dependency like --model is.
    model = tmp_path / "model.onnx"
    model.write_bytes(Path(tiny_model).read_bytes())
    monkeypatch.setenv("MOMA_MODEL", str(model))
    args = [str(clips / "dataset-1_walk_normal_001.bvh"), "--target", str(real_path(*XBOT)), "--out",
            str(tmp_path / "o"), "--no-optimize", "--quiet"]
    assert _retarget(args, capsys)[0] == 0
    assert "0 retargeted, 1 up to date" in _retarget(args, capsys)[1]
    out = tmp_path / "o" / "dataset-1_walk_normal_001.glb"
    os.utime(model, ns=(out.stat().st_mtime_ns + 10**9,) * 2)
    assert "1 retargeted, 0 up to date" in _retarget(args, capsys)[1]


def test_plain_progress_lines_off_a_terminal(clips, tiny_model, tmp_path, capsys):
    args = [str(clips / "sub"), str(clips / "dataset-1_bow_active_001.bvh"), "--target", str(real_path(*XBOT)),
            "--out", str(tmp_path), "--model", str(tiny_model), "--no-optimize", "--format", "npz"]
    rc, out, err = _retarget(args, capsys)
    assert rc == 0, err
    assert re.search(r"^\[1/2\] ok .*dataset-1_bow_active_001\.bvh$", err, re.M)
    assert re.search(r"^\[2/2\] ok .*01_01\.bvh$", err, re.M)
    assert "\r" not in err
    # Inputs named one by one are placed by their own names.
    assert _files(tmp_path) == {"dataset-1_bow_active_001.npz", "01_01.npz"}


def test_shards_are_disjoint_and_cover_all_jobs(first_run, clips, tmp_path, capsys):
    args = [a for a in first_run.args if a != str(first_run.report_path) and a != "--report"]
    seen: list[str] = []
    failed = 0
    for i in range(3):
        out = tmp_path / f"shard{i}"
        report = tmp_path / f"shard{i}.json"
        argv = [args[0], *args[1:]]
        argv[argv.index("--out") + 1] = str(out)
        _retarget(argv + ["--shard", f"{i}/3", "--report", str(report), "--quiet"], capsys)
        rep = json.loads(report.read_text())
        assert rep["shard"] == f"{i}/3"
        seen += [Path(d["output"]).relative_to(out).as_posix() for d in rep["done"]]
        failed += len(rep["failed"])
        assert _files(out) == {Path(d["output"]).relative_to(out).as_posix() for d in rep["done"]}
    assert sorted(seen) == sorted(EXPECTED)  # disjoint (no repeats) and covering
    assert failed == 1
    sizes = [len(plan_jobs([str(clips)], tmp_path, "glb", (i, 3))[0]) for i in range(3)]
    assert sum(sizes) == len(EXPECTED) + 1 and max(sizes) < len(EXPECTED) + 1  # each shard has a part


def test_shards_do_not_depend_on_where_the_inputs_are_mounted(clips, tmp_path):
    elsewhere = tmp_path / "mounted" / "here"
    elsewhere.parent.mkdir(parents=True)
    elsewhere.symlink_to(clips, target_is_directory=True)
    for i in range(3):
        a = plan_jobs([str(clips)], "out", "glb", (i, 3))[0]
        b = plan_jobs([str(elsewhere)], "out", "glb", (i, 3))[0]
        assert [j.output for j in a] == [j.output for j in b]


def test_two_jobs_give_the_same_files_as_one(first_run, clips, tiny_model, tmp_path, capsys):
    names = ["dataset-1_walk_normal_001.bvh", "dataset-1_run_normal_001.bvh", "dataset-1_bow_active_001.bvh",
             "dataset-1_kick_normal_001.bvh"]
    base = [*(str(clips / n) for n in names), "--target", str(real_path(*XBOT)), "--model", str(tiny_model),
            "--no-optimize", "--quiet"]
    one, two = tmp_path / "one", tmp_path / "two"
    assert _retarget(base + ["--out", str(one), "--jobs", "1"], capsys)[0] == 0
    rc, out, err = _retarget(base + ["--out", str(two), "--jobs", "2"], capsys)
    assert rc == 0, err
    assert _files(one) == _files(two) == {n.replace(".bvh", ".glb") for n in names}
    for name in _files(one):
        assert (one / name).read_bytes() == (two / name).read_bytes(), name
        # And the first run's file, byte for byte: the same inputs give the same files.
        assert (one / name).read_bytes() == (first_run.out / name).read_bytes(), name


def test_the_entry_point_exits_with_the_status(clips, tiny_model, tmp_path):
    proc = run([sys.executable, "-m", "moma_rt.runtime.cli", str(clips / "broken.bvh"), "--target",
                str(real_path(*XBOT)), "--out", str(tmp_path), "--model", str(tiny_model), "--no-optimize"])
    assert proc.returncode == 1 and "0 retargeted, 0 up to date, 1 failed" in proc.stdout
    assert "failed:" in proc.stderr and "broken.bvh" in proc.stderr
    assert _files(tmp_path) == set()


@pytest.mark.parametrize("argv,words", [
    (["clip.bvh", "--out", "o"], "give SOURCES and --target"),
    (["--target", "x.glb"], "give SOURCES and --target"),
    (["clip.bvh", "--target", "/no/such/hero.glb"], "target character not found"),
])
def test_usage_errors_exit_2(argv, words, capsys):
    rc, out, err = _retarget(argv, capsys)
    assert rc == 2 and words in err


@pytest.mark.parametrize("argv,words", [
    (["--shard", "3/3"], "0 <= I < N"), (["--shard", "1/0"], "0 <= I < N"), (["--shard", "a/b"], "I/N"),
    (["--shard", "1"], "I/N"), (["--lambda", "1.5"], "lambda must lie in (0, 1)"),
    (["--lambda", "0"], "lambda must lie in (0, 1)"), (["--lambda", "abc"], "--lambda"),
    (["--format", "usd"], "--format"), (["--jobs", "two"], "--jobs"),
])
def test_bad_options_exit_2(argv, words, capsys):
    with pytest.raises(SystemExit) as stop:
        retarget_main(["clip.bvh", "--target", "hero.glb", *argv])
    assert stop.value.code == 2
    assert words in capsys.readouterr().err


def test_nothing_to_do_exits_2(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    (tmp_path / "hero.glb").symlink_to(real_path(*XBOT))
    rc, out, err = _retarget([str(empty), "--target", str(tmp_path / "hero.glb"), "--out", str(tmp_path / "o")],
                             capsys)
    assert rc == 2 and "no inputs matched" in err


def test_map_prints_coverage_for_a_real_character(capsys):
    assert moma_rt_main(["map", str(real_path(*XBOT))]) == 0
    out = capsys.readouterr().out
    assert f"{real_path(*XBOT)}: 67 joints" in out
    assert re.search(r"^coverage: 5\d/67 joints mapped \(\d+%\), \d+/62 slots filled$", out, re.M)
    assert re.search(r"^mixamorig:LeftUpLeg\s+upper_leg_l\s+name \(alias 'upleg'\)$", out, re.M)
    assert "body slots not filled (0)" in out and "canonical T-pose: height" in out


def test_map_on_a_clip_and_on_a_missing_file(tmp_path, capsys):
    assert moma_rt_main(["map", str(real_path("motions", "cmu", "01_01.bvh"))]) == 0
    assert re.search(r"^coverage: \d+/31 joints mapped", capsys.readouterr().out, re.M)
    assert moma_rt_main(["map", str(tmp_path / "none.glb")]) == 1
    assert "file not found" in capsys.readouterr().err


def test_info_prints_the_models_metadata(tiny_model, tiny_checkpoint, tmp_path, capsys, monkeypatch):
    import torch
    assert moma_rt_main(["info", str(tiny_model)]) == 0
    out = capsys.readouterr().out
    assert "contract 2, slots v1 (62), window 8, 30 fps, attention factorized" in out
    # The model is the run's best validation (step 3 or 4 of 4): its own step, as the checkpoint says.
    step = torch.load(tiny_checkpoint, map_location="cpu", weights_only=False)["step"]
    assert step in (3, 4)
    assert f"trained {step} steps" in out and "non-commercial use only" in out
    assert "finger links take half the bend above" in out  # the tiny run fits no coupling
    monkeypatch.setenv("MOMA_MODEL", str(tmp_path / "absent.onnx"))
    assert moma_rt_main(["info"]) == 1
    assert "model file not found" in capsys.readouterr().err


def test_changed_settings_make_outputs_out_of_date(tmp_path, data, tiny_model):
    """A different --lambda, --method or --mirror redoes the clip, the same settings skip it."""
    from moma_rt.runtime.batch import BatchSettings, run_batch
    src = tmp_path / "in"
    src.mkdir()
    clip = real_path("motions", "bandai-1", "data", "dataset-1_walk_normal_001.bvh")
    (src / "walk.bvh").write_bytes(clip.read_bytes())
    target = str(real_path("characters", "khronos", "CesiumMan.gltf"))
    base = dict(target=target, out=str(tmp_path / "out"), format="npz", model=str(tiny_model), optimize=False)
    first = run_batch([str(src)], BatchSettings(**base), progress=False)
    assert len(first.done) == 1
    same = run_batch([str(src)], BatchSettings(**base), progress=False)
    assert len(same.skipped) == 1 and not same.done
    other = run_batch([str(src)], BatchSettings(**base, method="copy"), progress=False)
    assert len(other.done) == 1 and not other.skipped
    mirrored = run_batch([str(src)], BatchSettings(**base, mirror=True), progress=False)
    assert len(mirrored.done) == 1 and not mirrored.skipped


def test_an_optimised_clip_reports_its_collisions_and_what_the_jerk_cap_did(tiny_model, tmp_path):
    # CesiumMan's own clip onto itself with the shape stage on: a short real case for the per-clip entry.
    cesium = str(real_path("characters", "khronos", "CesiumMan.gltf"))
    report = tmp_path / "report.json"
    rc = retarget_main([cesium, "--target", cesium, "--out", str(tmp_path / "o"), "--model", str(tiny_model),
                        "--method", "copy", "--report", str(report), "--quiet"])
    done = json.loads(report.read_text())["done"]
    assert rc == 0 and len(done) == 1
    entry = done[0]
    assert entry["fie_before"] > 0 and entry["fie_after"] <= entry["fie_before"]
    assert entry["jerk_capped"] in ("", "input") or entry["jerk_capped"].split()[0] in ("closed", "scaled")
    # The source budget: a clip on its own rig comes back exactly, so the repair may not move it further.
    assert entry["source_mse_change"] is not None and entry["source_mse_change"] <= 15.0 + 1e-6
    assert entry["penalty_scale"] > 0 and (entry["source_capped"] in ("", "input")
                                           or entry["source_capped"].startswith("scaled "))
