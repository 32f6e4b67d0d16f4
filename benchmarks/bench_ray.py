"""The batch on Ray against the local engine: 100 real clips onto Xbot without the optimizer, 10 with it.

    python benchmarks/bench_ray.py [--clips 100] [--opt-clips 10] [--frames N] [--workers 2] [--model M.onnx]

Both engines run in the same process, taking turns: ``--jobs 2`` (two spawned worker processes, one
onnxruntime thread each) and ``--engine ray --workers 2`` on a local Ray cluster of 2 CPUs (two actors, one
thread each). Each run goes into a fresh folder (nothing skipped) and includes worker or actor start-up, model
and character loading and writing: what a farm sees. The local cluster itself is started once, before the
timed runs (on a farm it is already up); its start-up is printed apart.

Also measured: Ray's overhead per task (empty clips through the same actor pool and back-pressure), and from
it and the per-clip cost a scaling estimate for N nodes (assumptions printed with it). ``--frames N`` cuts
every clip to its first N frames (written to a temporary folder) for a loaded machine; say so when quoting.
The machine's numpy fp32 matmul rate is printed beside the timings (``benchmarks/machine.py``).
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from machine import describe, matmul_gflops  # noqa: E402
from moma_rt.paths import data_dir  # noqa: E402
from moma_rt.runtime.batch import BatchSettings, run_batch  # noqa: E402

TARGET = ("characters", "mixamo", "Xbot.glb")


def clip_folder(count: int, frames: int | None) -> Path:
    """``count`` Bandai clips (bandai-1 then bandai-2, sorted): links, or their first ``frames`` frames."""
    data = data_dir()
    files = sorted((data / "motions" / "bandai-1" / "data").glob("*.bvh")) + \
        sorted((data / "motions" / "bandai-2" / "data").glob("*.bvh"))
    if len(files) < count:
        raise SystemExit(f"only {len(files)} Bandai clips under {data}; asked for {count}")
    folder = Path(tempfile.mkdtemp(prefix="bench_ray_clips_"))
    for f in files[:count]:
        if frames is None:
            (folder / f.name).symlink_to(f)
        else:
            from moma_rt.io import load_motion, save_motion
            m = load_motion(f)
            save_motion(m.slice(0, min(frames, m.num_frames)), folder / f.name)
    return folder


def end_processes_under(folder: str) -> None:
    """End the processes a failed ``ray.init`` left behind (their command lines name its temp folder)."""
    import signal
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and folder in (proc / "cmdline").read_bytes().decode(errors="replace"):
                os.kill(int(proc.name), signal.SIGKILL)
        except OSError:
            pass


def empty_clip(job) -> dict:
    """A clip that costs nothing: what is left of a task is the scheduler's overhead."""
    return {"source": job.label, "output": job.output, "seconds": 0.0}


def task_overhead(ray, workers: int, tasks: int = 400) -> tuple[float, float]:
    """Seconds per task through the actor pool with nothing to do: (per task of the pool, per actor)."""
    from moma_rt.runtime.batch_plan import Job
    from moma_rt.runtime.batch_ray import RayStats, run_on_ray
    jobs = [Job(f"empty{i}.bvh", None, f"/nonexistent/empty{i}.bvh", f"empty{i}") for i in range(tasks)]
    settings = BatchSettings(target=None, out="/nonexistent", method="copy", optimize=False, threads=1)
    stats = RayStats()
    t = time.perf_counter()
    n = sum(1 for _ in run_on_ray(jobs, settings, work=empty_clip, workers=workers, threads=1, stats=stats))
    wall = time.perf_counter() - t - stats.startup_s
    assert n == tasks
    return wall / tasks, wall * workers / tasks


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=str(ROOT / "models" / "moma_default.onnx"))
    p.add_argument("--clips", type=int, default=100)
    p.add_argument("--opt-clips", type=int, default=10, help="clips for the optimizer rows (0: none)")
    p.add_argument("--frames", type=int, default=None, help="cut each clip to its first N frames")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--repeats", type=int, default=1)
    args = p.parse_args(argv)
    warnings.simplefilter("ignore")
    gflops = matmul_gflops()
    print(describe(gflops))
    target = str(data_dir().joinpath(*TARGET))
    folder = clip_folder(max(args.clips, args.opt_clips), args.frames)
    opt_folder = Path(tempfile.mkdtemp(prefix="bench_ray_opt_"))
    for f in sorted(folder.iterdir())[:args.opt_clips]:
        (opt_folder / f.name).symlink_to(f.resolve())
    few = Path(tempfile.mkdtemp(prefix="bench_ray_few_"))
    for f in sorted(folder.iterdir())[:args.clips]:
        (few / f.name).symlink_to(f.resolve())
    out_root = Path(tempfile.mkdtemp(prefix="bench_ray_out_"))
    print(f"{args.clips} Bandai clips (and {args.opt_clips} with the optimizer) -> Xbot GLB, "
          f"{'first ' + str(args.frames) + ' frames of each' if args.frames else 'whole clips'}, "
          f"{args.workers} workers x 1 thread, model {Path(args.model).name}")

    ray = None
    temp = tempfile.mkdtemp(prefix="moma-ray-")  # short: Ray's socket paths live under it
    try:
        import ray as ray_module
        t = time.perf_counter()
        ray_module.init(num_cpus=args.workers, include_dashboard=False, log_to_driver=False,
                        object_store_memory=200 * 1024 ** 2, _temp_dir=temp)
        ray = ray_module
        print(f"local Ray cluster ({args.workers} CPUs) started in {time.perf_counter() - t:.1f} s (not in the timings)")
    except Exception as exc:  # noqa: BLE001 - ImportError, or Ray's start-up timing out on a loaded machine
        end_processes_under(temp)
        print(f"Ray could not start here, so only the local engine is timed: {str(exc)[:200]}")

    rows = []
    try:
        cases = [(False, few, args.clips)] + ([(True, opt_folder, args.opt_clips)] if args.opt_clips else [])
        for optimize, src, count in cases:
            for turn in range(args.repeats):
                for engine in ("local", "ray") if ray is not None else ("local",):
                    out = out_root / f"{engine}_{int(optimize)}_{turn}"
                    s = BatchSettings(target=target, out=str(out), format="glb", model=args.model,
                                      optimize=optimize, jobs=args.workers, threads=1, force=True)
                    load = os.getloadavg()[0]
                    t = time.perf_counter()
                    rep = run_batch([str(src)], s, progress=False, engine=engine,
                                    workers=args.workers if engine == "ray" else None)
                    wall = time.perf_counter() - t
                    per_clip = statistics.median(d["seconds"] for d in rep.done) if rep.done else float("nan")
                    rows.append((optimize, engine, turn, count, wall, per_clip, len(rep.failed), load))
                    print(f"  optimizer {'on ' if optimize else 'off'} {engine:<5} turn {turn + 1}: {wall:7.1f} s, "
                          f"{count / wall:.3f} clips/s, {len(rep.done)} done, {len(rep.failed)} failed, "
                          f"median {per_clip:.3f} s per clip in a worker (load {load:.1f})")
                    shutil.rmtree(out, ignore_errors=True)
        overhead = task_overhead(ray, args.workers) if ray is not None else None
    finally:
        if ray is not None:
            ray.shutdown()
        for f in (folder, opt_folder, few, out_root, Path(temp)):
            shutil.rmtree(f, ignore_errors=True)

    print(f"\n{describe(gflops)}")
    per_case = {}
    for optimize in (False, True):
        for engine in ("local", "ray"):
            items = [r for r in rows if r[0] == optimize and r[1] == engine]
            if items:
                wall = statistics.median(r[4] for r in items)
                per_case[(optimize, engine)] = (items[0][3] / wall, statistics.median(r[5] for r in items))
    for optimize in (False, True):
        local, on_ray = per_case.get((optimize, "local")), per_case.get((optimize, "ray"))
        if local is None:
            continue
        line = (f"optimizer {'on ' if optimize else 'off'}: --jobs {args.workers} {local[0]:.3f} clips/s "
                f"({local[0] / args.workers:.3f} per worker)")
        if on_ray is not None:
            line += (f"; ray {on_ray[0]:.3f} clips/s ({on_ray[0] / args.workers:.3f} per worker); "
                     f"ray / local = {on_ray[0] / local[0]:.2f}x (goal >= 0.9x)")
        print(line)
    if overhead is not None:
        per_task, per_actor = overhead
        print(f"Ray overhead: {per_task * 1e3:.2f} ms per task through the pool ({args.workers} actors, "
              f"2 in flight each), i.e. {per_actor * 1e3:.2f} ms of each actor's time per clip")
        c = per_case.get((False, "ray"), per_case[(False, "local")])[1]
        print(f"\nScaling estimate, optimizer off (per-clip cost c = {c:.3f} s in a worker on this machine, "
              f"overhead o = {per_actor * 1e3:.2f} ms per clip per actor, driver dispatch d = {per_task * 1e3:.2f} ms "
              f"per clip):")
        print("  assumptions: nodes of 16 cores like this machine's cores, one actor per core (1 thread), the per-clip")
        print("  cost c unchanged (the network stage is per-core work), the shared filesystem keeps up, one driver")
        print("  dispatching every task (its cost per task d bounds the whole cluster), no stragglers or failures.")
        for nodes in (1, 4, 16, 64):
            actors = nodes * 16
            compute = actors / (c + per_actor)
            bound = 1.0 / per_task
            print(f"  {nodes:3d} nodes ({actors:5d} actors): min({compute:8.1f}, driver {bound:7.1f}) = "
                  f"{min(compute, bound):8.1f} clips/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
