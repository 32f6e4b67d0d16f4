"""The batch on Ray (issue 13): the same files as ``--engine local``, an actor killed mid-batch (its clip
retried and named in the report), a bad clip isolated, a manifest with two targets; and, without a
cluster, manifests, the engine options and Ray imported only when asked for.

The Ray tests share one local cluster (``ray.init(num_cpus=2)``, started once for the module) and skip with
a reason when Ray is not installed (``pip install "moma-rt[ray]"``) or cannot start a cluster here.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import tempfile
import textwrap
from pathlib import Path

import pytest

from moma_rt.demo import demo_motion
from moma_rt.errors import MomaError
from moma_rt.io import save_motion
from moma_rt.motion import Motion, remove_joints
from moma_rt.paths import REPO_ROOT
from moma_rt.runtime.batch import BatchSettings, run_batch
from moma_rt.runtime.batch_manifest import ManifestError, read_manifest
from moma_rt.runtime.batch_work import run_job
from moma_rt.runtime.cli import main as retarget_main
from tests.conftest import real_path
from tests.runtime_fixtures import run

XBOT = ("characters", "mixamo", "Xbot.glb")
BANDAI = ("dash_normal_001", "walk_normal_001", "kick_normal_001")


# -- synthetic clips ----------------------------------------------------------------------------------------

def _clip(path: Path, turn: float = 0.0, frames: int = 12, drop: tuple[str, ...] = ()) -> Path:
    m = demo_motion().slice(0, frames)
    rot = m.rotations.copy()
    rot[:, 1:, 0] += turn  # a different motion (renormalised by Motion)
    m = Motion(m.skeleton, rot, m.root_positions, m.fps)
    save_motion(remove_joints(m, drop) if drop else m, path)
    return path


def _settings(target, out, **kw) -> BatchSettings:
    kw = {"format": "bvh", "method": "copy", "optimize": False, "threads": 1} | kw
    return BatchSettings(target=str(target) if target else None, out=str(out), **kw)


def _files(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (the hidden records too) with its bytes."""
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def crash_work(marks: Path):
    """A per-clip function whose Ray actor dies (SIGKILL, as the OOM killer does) on ``crash_once*`` clips the
    first time only and on ``crash_always*`` clips every time. A closure: Ray pickles it by value."""
    def work(job):
        name = Path(job.source).name
        if name.startswith("crash_always") or (name.startswith("crash_once") and not (marks / name).exists()):
            (marks / name).touch()
            os.kill(os.getpid(), signal.SIGKILL)
        return run_job(job)
    return work


# -- the cluster --------------------------------------------------------------------------------------------

def _end_processes_under(folder: str) -> None:
    """End the processes a failed ``ray.init`` left behind (their command lines name its temp folder)."""
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and folder in (proc / "cmdline").read_bytes().decode(errors="replace"):
                os.kill(int(proc.name), signal.SIGKILL)
        except (OSError, ProcessLookupError):
            pass


@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray", reason="Ray is not installed: pip install \"moma-rt[ray]\"")
    if ray.is_initialized():
        yield ray
        return
    # The actors import this worktree's moma_rt and the tests package, as the driver does.
    path = os.pathsep.join(p for p in (str(REPO_ROOT), os.environ.get("PYTHONPATH", "")) if p)
    temp = tempfile.mkdtemp(prefix="moma-ray-")  # short: Ray's socket paths live under it
    try:
        ray.init(num_cpus=2, include_dashboard=False, object_store_memory=200 * 1024 ** 2, log_to_driver=False,
                 runtime_env={"env_vars": {"PYTHONPATH": path}}, _temp_dir=temp)
    except Exception as exc:  # noqa: BLE001 - Ray's start-up raises plain Exception on a timeout
        _end_processes_under(temp)
        shutil.rmtree(temp, ignore_errors=True)
        pytest.skip(f"Ray could not start a local cluster on this machine (its raylet gives its agents 15 s "
                    f"to start; a CPU-starved machine misses that): {str(exc)[:160]}")
    yield ray
    ray.shutdown()
    shutil.rmtree(temp, ignore_errors=True)


# -- on Ray -------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def real_clips(tmp_path_factory) -> Path:
    """Three real Bandai clips (links) and a truncated BVH."""
    folder = tmp_path_factory.mktemp("real_clips")
    for name in BANDAI:
        (folder / f"{name}.bvh").symlink_to(real_path("motions", "bandai-1", "data", f"dataset-1_{name}.bvh"))
    whole = real_path("motions", "bandai-1", "data", "dataset-1_walk_normal_001.bvh").read_bytes()
    (folder / "broken.bvh").write_bytes(whole[:20000])
    return folder


def test_ray_writes_the_same_files_as_local_and_isolates_a_bad_clip(ray_cluster, real_clips, tmp_path, capsys):
    base = [str(real_clips), "--target", str(real_path(*XBOT)), "--no-optimize", "--format", "glb", "--quiet"]
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    assert retarget_main(base + ["--out", str(local), "--jobs", "1"]) == 1  # the broken clip fails
    report = tmp_path / "ray.json"
    rc = retarget_main(base + ["--out", str(on_ray), "--engine", "ray", "--workers", "2", "--threads", "1",
                               "--report", str(report)])
    assert rc == 1
    rep = json.loads(report.read_text())
    assert rep["engine"] == "ray" and not rep["retried"]
    assert [Path(f["source"]).name for f in rep["failed"]] == ["broken.bvh"]
    assert "truncated" in rep["failed"][0]["error"] and "traceback" not in rep["failed"][0]
    assert sorted(Path(d["source"]).name for d in rep["done"]) == sorted(f"{n}.bvh" for n in BANDAI)
    # The same files, byte for byte (outputs and their records), and nothing else: no temporaries.
    files = _files(on_ray)
    assert files.keys() == _files(local).keys() == {f"{n}.glb" for n in BANDAI} | {f".{n}.glb.moma.json" for n in BANDAI}
    for name, data in _files(local).items():
        assert files[name] == data, name
    # A rerun on Ray skips what is done (the up-to-date rule is the local engine's).
    capsys.readouterr()
    assert retarget_main(base + ["--out", str(on_ray), "--engine", "ray", "--workers", "2"]) == 1
    assert "0 retargeted, 3 up to date, 1 failed" in capsys.readouterr().out


def test_a_killed_actor_costs_one_retry_of_its_clip(ray_cluster, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    names = ("a_walk", "b_walk", "crash_once", "crash_always", "e_walk", "f_walk")
    for i, name in enumerate(names):
        _clip(src / f"{name}.bvh", turn=0.1 * i)
    target, out = _clip(tmp_path / "target.bvh"), tmp_path / "out"
    (tmp_path / "marks").mkdir()
    report = run_batch([str(src)], _settings(target, out), progress=False, work=crash_work(tmp_path / "marks"),
                       engine="ray", workers=2)
    assert sorted(Path(d["source"]).name for d in report.done) == [
        f"{n}.bvh" for n in sorted(set(names) - {"crash_always"})]
    assert [Path(f["source"]).name for f in report.failed] == ["crash_always.bvh"]
    assert "died on this clip on both tries" in report.failed[0]["error"]
    retried = {Path(r["source"]).name: r for r in report.retried}
    assert retried.keys() == {"crash_once.bvh", "crash_always.bvh"}  # not the clips queued behind them
    assert retried["crash_once.bvh"]["outcome"] == "done" and "died" in retried["crash_once.bvh"]["reason"]
    assert retried["crash_always.bvh"]["outcome"] == "failed"
    # No partial output of the clip that never finished; the rest are there.
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == [
        f"{n}.bvh" for n in sorted(set(names) - {"crash_always"})]
    # A rerun skips what is done and redoes only the clip that failed (here with the plain work function).
    again = run_batch([str(src)], _settings(target, out), progress=False, engine="ray", workers=2)
    assert [Path(d["source"]).name for d in again.done] == ["crash_always.bvh"] and len(again.skipped) == 5


def _two_target_manifest(tmp_path: Path) -> tuple[Path, list[str]]:
    src = tmp_path / "src"
    src.mkdir()
    for i, name in enumerate(("walk", "turn")):
        _clip(src / f"{name}.bvh", turn=0.2 * i)
    _clip(tmp_path / "full.bvh")  # two targets: the full skeleton and a poorer one
    _clip(tmp_path / "poor.bvh", drop=("LeftToeBase", "LeftToe_End", "RightToeBase", "RightToe_End"))
    lines = [json.dumps({"source": "src/walk.bvh", "target": "full.bvh", "out": "out/full"}),
             json.dumps({"source": "src/turn.bvh", "target": "full.bvh", "out": "out/full"}),
             "",
             "# the poorer character, as npz",
             json.dumps({"source": "src", "target": "poor.bvh", "out": "out/poor", "format": "npz",
                         "options": {"method": "copy"}})]
    manifest = tmp_path / "jobs.jsonl"
    manifest.write_text("\n".join(lines) + "\n")
    return manifest, ["full/turn.bvh", "full/walk.bvh", "poor/turn.npz", "poor/walk.npz"]


def test_a_manifest_with_two_targets_on_ray_matches_local(ray_cluster, tmp_path, capsys):
    manifest, expected = _two_target_manifest(tmp_path)
    argv = ["--manifest", str(manifest), "--method", "copy", "--no-optimize", "--format", "bvh", "--quiet",
            "--threads", "1"]
    report = tmp_path / "r.json"
    assert retarget_main(argv + ["--engine", "ray", "--workers", "2", "--report", str(report)]) == 0
    rep = json.loads(report.read_text())
    assert sorted(Path(d["output"]).relative_to(tmp_path / "out").as_posix() for d in rep["done"]) == expected
    on_ray = _files(tmp_path / "out")
    for name in on_ray:
        (tmp_path / "out" / name).unlink()
    assert retarget_main(argv) == 0  # the local engine, the same manifest
    assert _files(tmp_path / "out") == on_ray


# -- without a cluster --------------------------------------------------------------------------------------

def test_a_manifest_with_two_targets_on_the_local_engine(tmp_path):
    manifest, expected = _two_target_manifest(tmp_path)
    report = run_batch([], _settings(None, tmp_path / "unused"), progress=False, manifest=str(manifest))
    got = sorted(Path(d["output"]).relative_to(tmp_path / "out").as_posix() for d in report.done)
    assert got == expected and not report.failed
    assert not (tmp_path / "unused").exists()  # no line writes there
    # Each target's outputs are those of a plain run onto that target alone.
    alone = run_batch([str(tmp_path / "src")], _settings(tmp_path / "poor.bvh", tmp_path / "alone", format="npz"),
                      progress=False)
    assert len(alone.done) == 2
    for name in ("walk.npz", "turn.npz"):
        assert (tmp_path / "alone" / name).read_bytes() == (tmp_path / "out" / "poor" / name).read_bytes()
    again = run_batch([], _settings(None, tmp_path / "unused"), progress=False, manifest=str(manifest))
    assert len(again.skipped) == 4 and not again.done


def test_a_manifest_clip_and_collisions(tmp_path):
    src = tmp_path / "a"
    src.mkdir()
    _clip(src / "walk.bvh")
    target = _clip(tmp_path / "t.bvh")
    lines = [{"source": "a/walk.bvh"}, {"source": "a/walk.bvh", "options": {"optimize": False}},
             {"source": "missing.bvh"}]
    manifest = tmp_path / "m.jsonl"
    manifest.write_text("\n".join(json.dumps(x) for x in lines))
    report = run_batch([], _settings(target, tmp_path / "out"), progress=False, manifest=str(manifest))
    assert len(report.done) == 1
    errors = sorted(f["error"] for f in report.failed)
    assert len(errors) == 2 and "collides with" in errors[1] and "missing.bvh" in errors[0], errors


@pytest.mark.parametrize("line,words", [
    ("not json", "not a JSON object"),
    ('["a list"]', "must be a JSON object"),
    ('{"target": "t.bvh"}', "'source' is missing"),
    ('{"source": "a.bvh", "speed": 2}', "unknown key(s) 'speed'"),
    ('{"source": "a.bvh", "format": "usd"}', "'format' must be one of"),
    ('{"source": "a.bvh", "options": {"lambda": 1.5}}', "'lambda' must be a number in (0, 1)"),
    ('{"source": "a.bvh", "options": {"optimize": "no"}}', "'optimize' must be true or false"),
    ('{"source": "a.bvh", "options": {"method": "magic"}}', "'method' must be one of"),
    ('{"source": "a.bvh", "options": {"fast": true}}', "unknown option(s) 'fast'"),
    ('{"source": "a.bvh", "target": "nobody.glb"}', "nobody.glb not found"),
    ('{"source": "a.bvh", "clip": "Run"}', "'clip' names an animation of one glTF/GLB/FBX file"),
    ('{"source": 3}', "'source' must be a non-empty string"),
])
def test_manifest_errors_name_the_file_and_line(tmp_path, line, words):
    target = _clip(tmp_path / "t.bvh")
    manifest = tmp_path / "jobs.jsonl"
    manifest.write_text(json.dumps({"source": "a.bvh"}) + "\n\n" + line + "\n")
    with pytest.raises(ManifestError) as err:
        read_manifest(manifest, _settings(target, tmp_path / "out"))
    assert str(err.value).startswith(f"{manifest}:3: ") and words in str(err.value), str(err.value)


def test_manifest_without_target_or_jobs(tmp_path, capsys):
    manifest = tmp_path / "jobs.jsonl"
    manifest.write_text('{"source": "a.bvh"}\n')
    rc = retarget_main(["--manifest", str(manifest), "--out", str(tmp_path / "o"), "--quiet"])
    assert rc == 1 and f"{manifest}:1: no 'target' on this line and no --target" in capsys.readouterr().err
    manifest.write_text("# nothing\n\n")
    assert retarget_main(["--manifest", str(manifest), "--quiet"]) == 1
    assert "holds no jobs" in capsys.readouterr().err
    assert retarget_main(["--manifest", str(tmp_path / "none.jsonl"), "--quiet"]) == 1
    assert "manifest not found" in capsys.readouterr().err


@pytest.mark.parametrize("argv,words", [
    (["a.bvh", "--target", "t.bvh", "--workers", "2"], "--address and --workers are for --engine ray"),
    (["a.bvh", "--target", "t.bvh", "--address", "auto"], "--address and --workers are for --engine ray"),
])
def test_ray_options_need_the_ray_engine(argv, words, capsys):
    assert retarget_main(argv) == 2 and words in capsys.readouterr().err


def test_without_ray_the_error_says_how_to_install_it(tmp_path):
    # A subprocess where importing ray fails, as on an install without the extra.
    code = textwrap.dedent(f'''
        import sys
        sys.modules["ray"] = None  # import ray -> ImportError
        from moma_rt.runtime.cli import main
        sys.exit(main([{str(tmp_path / "a.bvh")!r}, "--target", {str(_clip(tmp_path / "t.bvh"))!r},
                       "--out", {str(tmp_path / "o")!r}, "--engine", "ray"]))
    ''')
    proc = run([sys.executable, "-c", code], cwd=tmp_path)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert 'pip install "moma-rt[ray]"' in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "o").exists()  # said before any work


def test_ray_is_not_imported_by_the_runtime():
    code = textwrap.dedent('''
        import sys
        import moma_rt, moma_rt.runtime, moma_rt.runtime.batch, moma_rt.runtime.batch_ray, moma_rt.runtime.cli
        import moma_rt.cli
        bad = [m for m in sys.modules if m == "ray" or m.startswith("ray.")]
        assert not bad, bad
        print("ok")
    ''')
    proc = run([sys.executable, "-c", code])
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stdout + proc.stderr


def test_engine_must_be_known(tmp_path):
    with pytest.raises(MomaError, match="engine must be one of"):
        run_batch([], _settings(tmp_path / "t.bvh", tmp_path / "o"), engine="dask")


# -- the pool's bookkeeping, on a stand-in for Ray ------------------------------------------------------------

class _Died(Exception):
    """What the stand-in's work raises to play an actor process that dies on a clip."""


class FakeRay:
    """Enough of Ray's semantics for :func:`moma_rt.runtime.batch_ray._drive`, in this process: each actor
    runs the calls sent to it in order, one at a time; an actor that dies fails every call still queued on
    it (``RayActorError``) and is restarted. ``wait`` runs one call (the oldest of the least recently served
    busy actor) and returns it."""

    class exceptions:
        class RayActorError(Exception):
            pass

        class ActorUnavailableError(Exception):
            pass

    def __init__(self, work):
        self.work, self.queues, self.results, self.turn, self.most_in_flight = work, {}, {}, 0, 0

    def actor(self, index: int):
        ray, queue = self, self.queues.setdefault(index, [])

        class Method:
            def remote(self, job):
                ref = object()
                queue.append((ref, job))
                ray.most_in_flight = max(ray.most_in_flight, sum(len(q) for q in ray.queues.values()))
                return ref

        class Probe:  # a restarted actor answers at once
            def remote(self):
                ref = object()
                ray.results[ref] = ("ok", index)
                return ref

        return type("Actor", (), {"run": Method(), "pid": Probe()})()

    def wait(self, refs, num_returns=1, timeout=None):
        done = [r for r in refs if r in self.results]
        if done or timeout == 0:
            return done[:num_returns], [r for r in refs if r not in done[:num_returns]]
        busy = sorted(i for i, q in self.queues.items() if q)
        index = busy[self.turn % len(busy)]
        self.turn += 1
        ref, job = self.queues[index].pop(0)
        try:
            self.results[ref] = ("ok", self.work(index, job))
        except _Died:
            for r, _ in [(ref, job)] + self.queues[index]:
                self.results[r] = ("died", self.exceptions.RayActorError(f"actor {index} killed by SIGKILL"))
            self.queues[index].clear()
        return self.wait(refs, num_returns)

    def get(self, ref):
        kind, value = self.results[ref]
        if kind == "died":
            raise value
        return value


def _jobs(*names):
    from moma_rt.runtime.batch_plan import Job
    return [Job(f"{n}.bvh", None, f"out/{n}.bvh", n) for n in names]


def test_the_pool_retries_the_held_clip_once_and_resends_those_behind_it():
    from moma_rt.runtime.batch_ray import IN_FLIGHT_PER_ACTOR, RayStats, _drive
    tries: dict[str, int] = {}

    def work(actor, job):
        tries[job.key] = tries.get(job.key, 0) + 1
        if job.key == "always" or (job.key == "once" and tries[job.key] == 1):
            raise _Died
        return {"source": job.label, "output": job.output}

    ray = FakeRay(work)
    stats = RayStats()
    names = ["a", "always", "b", "c", "once", "d", "e", "f", "g", "h"]
    entries = list(_drive(ray, [ray.actor(0), ray.actor(1)], _jobs(*names), stats))
    assert sorted(e["source"] for e in entries) == sorted(f"{n}.bvh" for n in names)  # one entry each
    failed = [e for e in entries if "error" in e]
    assert [e["source"] for e in failed] == ["always.bvh"] and "both tries" in failed[0]["error"]
    assert {r["source"]: r["outcome"] for r in stats.retried} == {"always.bvh": "failed", "once.bvh": "done"}
    assert tries["always"] == 2 and tries["once"] == 2
    assert all(tries[n] == 1 for n in names if n not in ("always", "once"))  # queued behind: not a try lost
    assert stats.deaths == 3
    assert ray.most_in_flight <= 2 * IN_FLIGHT_PER_ACTOR  # back-pressure: never the whole list at once


def test_the_pool_reports_clips_not_run_when_every_actor_is_gone():
    from moma_rt.runtime.batch_ray import MAX_RESTARTS, RayStats, _drive

    def work(actor, job):
        raise _Died

    ray = FakeRay(work)
    names = [f"c{i}" for i in range(12)]
    entries = list(_drive(ray, [ray.actor(0)], _jobs(*names), RayStats()))
    assert len(entries) == 12 and all("error" in e for e in entries)
    assert sum("not run" in e["error"] for e in entries) >= 12 - (MAX_RESTARTS + 1)
