"""Build-farm faults in ``moma-retarget`` (issue 12): a worker killed mid-batch, two sources of one name,
``--out`` inside the inputs, unwritable paths found before any work, stale temporaries, shard accounting
of planning failures, and the progress bar. Synthetic clips (the demo walk) with the copy method, so no
model and no data folder are needed."""

from __future__ import annotations

import io
import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from moma_rt import load_motion
from moma_rt.demo import demo_motion
from moma_rt.io import save_motion
from moma_rt.motion import Motion
from moma_rt.runtime.batch import BatchSettings, Progress, plan_jobs, run_batch, write_report
from moma_rt.runtime.batch_work import run_job
from moma_rt.runtime.cli import main as retarget_main


def kill_on_crash(job):
    """A per-clip work function whose worker dies (SIGKILL, like the OOM killer) on clips named crash*."""
    if Path(job.source).name.startswith("crash"):
        os.kill(os.getpid(), signal.SIGKILL)
    return run_job(job)


def _clip(path: Path, turn: float = 0.0, frames: int = 12) -> Path:
    m = demo_motion().slice(0, frames)
    rot = m.rotations.copy()
    rot[:, 1:, 0] += turn  # a different motion (renormalised by Motion)
    save_motion(Motion(m.skeleton, rot, m.root_positions, m.fps), path)
    return path


@pytest.fixture()
def farm(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for name in ("a_walk", "b_walk", "crash_me", "d_walk"):
        _clip(src / f"{name}.bvh", turn=0.1 * len(name))
    target = _clip(tmp_path / "target.bvh")
    return src, target, tmp_path / "out"


def _settings(target, out, **kw) -> BatchSettings:
    return BatchSettings(target=str(target), out=str(out), format="bvh", method="copy", optimize=False,
                         threads=1, **kw)


def test_a_killed_worker_costs_only_its_clip(farm, tmp_path):
    src, target, out = farm
    report = run_batch([str(src)], _settings(target, out, jobs=2), progress=False, work=kill_on_crash)
    assert [Path(f["source"]).name for f in report.failed] == ["crash_me.bvh"]
    assert "SIGKILL" in report.failed[0]["error"] and "worker process died" in report.failed[0]["error"]
    assert sorted(Path(d["source"]).name for d in report.done) == ["a_walk.bvh", "b_walk.bvh", "d_walk.bvh"]
    for name in ("a_walk", "b_walk", "d_walk"):
        assert load_motion(out / f"{name}.bvh").num_frames == 12
    assert not (out / "crash_me.bvh").exists()
    write_report(report, tmp_path / "report.json")
    rep = json.loads((tmp_path / "report.json").read_text())
    assert [Path(f["source"]).name for f in rep["failed"]] == ["crash_me.bvh"] and len(rep["done"]) == 3
    # A rerun redoes only the clip that died (its output was never written).
    again = run_batch([str(src)], _settings(target, out, jobs=2), progress=False)
    assert [Path(d["source"]).name for d in again.done] == ["crash_me.bvh"] and len(again.skipped) == 3


def test_every_worker_dying_still_finishes_with_a_report(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for i in range(3):
        _clip(src / f"crash{i}.bvh")
    report = run_batch([str(src)], _settings(_clip(tmp_path / "t.bvh"), tmp_path / "out", jobs=2),
                       progress=False, work=kill_on_crash)
    assert len(report.failed) == 3 and not report.done


def test_a_source_of_the_same_name_from_another_folder_is_never_up_to_date(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    _clip(a / "walk.bvh", turn=0.0)
    _clip(b / "walk.bvh", turn=0.5)
    target, out = _clip(tmp_path / "target.bvh"), tmp_path / "out"
    first = run_batch([str(a)], _settings(target, out), progress=False)
    assert len(first.done) == 1
    second = run_batch([str(b)], _settings(target, out), progress=False)
    assert len(second.done) == 1 and not second.skipped  # b's motion, not a's kept
    from moma_rt.runtime.retargeter import Retargeter
    want = Retargeter().retarget(b / "walk.bvh", target, method="copy", optimize=False).motion
    np.testing.assert_allclose(load_motion(out / "walk.bvh").fk()[1], want.fk()[1], atol=1e-5)
    # The same bytes under another folder are the same source: up to date.
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "walk.bvh").write_bytes((b / "walk.bvh").read_bytes())
    st = (b / "walk.bvh").stat()
    os.utime(tmp_path / "c" / "walk.bvh", ns=(st.st_atime_ns, st.st_mtime_ns))  # copied like cp -p
    third = run_batch([str(tmp_path / "c")], _settings(target, out), progress=False)
    assert len(third.skipped) == 1 and not third.done


def test_an_out_inside_the_inputs_is_not_read_back(farm):
    src, target, _ = farm
    out = src / "out"
    first = run_batch([str(src)], _settings(target, out), progress=False)
    assert len(first.done) == 4
    second = run_batch([str(src)], _settings(target, out), progress=False)
    assert second.inputs == 4 and len(second.skipped) == 4 and not second.done
    assert not (out / "out").exists()
    assert all(not j.source.startswith(str(out)) for j in plan_jobs([str(src)], out, "bvh")[0])


@pytest.mark.parametrize("where", ["out-is-a-file", "out-under-a-file", "report-under-a-file", "report-is-a-folder",
                                   "out-unwritable"])
def test_unwritable_paths_are_refused_before_any_work(farm, tmp_path, capsys, monkeypatch, where):
    src, target, out = farm
    blocker = tmp_path / "blocker"
    blocker.write_text("a file")
    report = tmp_path / "report.json"
    if where == "out-is-a-file":
        out = blocker
    elif where == "out-under-a-file":
        out = blocker / "sub"
    elif where == "report-under-a-file":
        report = blocker / "report.json"
    elif where == "report-is-a-folder":
        report = tmp_path
    else:
        out = Path("/proc/moma-out")  # unwritable even for root
    calls = []
    monkeypatch.setattr("moma_rt.runtime.batch.plan_batch", lambda *a, **k: calls.append(a))  # no work
    rc = retarget_main([str(src), "--target", str(target), "--out", str(out), "--method", "copy",
                        "--no-optimize", "--format", "bvh", "--report", str(report), "--quiet"])
    err = capsys.readouterr().err
    named = str(report) if where.startswith("report") else str(out)
    assert rc == 1 and named in err and "internal error" not in err, err
    assert not calls


def test_stale_temporaries_of_our_outputs_are_removed(farm):
    src, target, out = farm
    run_batch([str(src)], _settings(target, out), progress=False)
    stale = [out / ".a_walk.bvh.k3j2h1g0.tmp", out / "..a_walk.bvh.moma.json.zz99yy88.tmp"]
    foreign = out / ".someone_else.txt.abcdefgh.tmp"
    for p in stale + [foreign]:
        p.write_bytes(b"partial")
    report = run_batch([str(src)], _settings(target, out), progress=False)
    assert sorted(report.cleaned) == sorted(str(p) for p in stale)
    assert not any(p.exists() for p in stale) and foreign.exists()


def test_a_source_that_fails_while_planning_is_counted_by_one_shard(farm, tmp_path):
    src, target, out = farm
    (src / "broken.glb").write_bytes(b"glTF not really")
    counts = []
    for i in range(4):
        _, bad = plan_jobs([str(src)], out, "bvh", (i, 4))
        counts.append(len(bad))
    assert sum(counts) == 1


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_progress_bar_shows_on_a_terminal_and_lines_elsewhere():
    tty = _Terminal()
    bar = Progress(2, stream=tty)
    assert bar.tty and bar._bar is not None  # the bar is rich's
    bar.update("ok", "a.bvh")
    bar.update("failed", "b.bvh")
    text = tty.getvalue()
    assert "2/2" in text and "failed: b.bvh" in text
    log = io.StringIO()
    plain = Progress(2, stream=log)
    plain.update("ok", "a.bvh")
    plain.update("failed", "b.bvh")
    assert log.getvalue() == "[1/2] ok a.bvh\n[2/2] failed b.bvh\n"
