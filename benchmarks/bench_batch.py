"""End-to-end batch retargeting: seconds per clip and clips per second with 1 and 2 worker processes.

    python benchmarks/bench_batch.py [--quick] [--model M.onnx] [--clips 100] [--optimize] [--format glb]

A folder of links to real Bandai clips (100 by default; bandai-1 then bandai-2, sorted) is retargeted onto
Xbot through ``moma_rt.runtime.batch.run_batch``, the code behind ``moma-retarget``, with ``--jobs 1`` and
``--jobs 2`` taking turns (each run into a fresh folder, so nothing is skipped). Worker start-up, model and
character loading and writing the outputs are all inside the time: it is what a farm sees. The collision
optimizer is off unless ``--optimize`` (then the optimizer rows are added; slow, use fewer ``--clips``).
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
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import describe, matmul_gflops  # noqa: E402

from moma_rt.paths import data_dir  # noqa: E402
from moma_rt.runtime.batch import BatchSettings, run_batch  # noqa: E402
from moma_rt.runtime.session import default_threads  # noqa: E402

TARGET = ("characters", "mixamo", "Xbot.glb")


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} cores"


def clip_folder(count: int) -> tuple[Path, int]:
    """A temporary folder of ``count`` links to Bandai clips, and their total frame count."""
    data = data_dir()
    files = sorted((data / "motions" / "bandai-1" / "data").glob("*.bvh")) + \
        sorted((data / "motions" / "bandai-2" / "data").glob("*.bvh"))
    if len(files) < count:
        raise SystemExit(f"only {len(files)} Bandai clips under {data}; asked for {count}")
    folder = Path(tempfile.mkdtemp(prefix="bench_batch_clips_"))
    frames = 0
    for f in files[:count]:
        (folder / f.name).symlink_to(f)
        with open(f, encoding="utf-8", errors="replace") as fh:
            for line in fh:
                if line.startswith("Frames:"):
                    frames += int(line.split()[1])
                    break
    return folder, frames


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=str(ROOT / "models" / "moma_default.onnx"))
    p.add_argument("--target", default=None, help="target character (default: Xbot)")
    p.add_argument("--clips", type=int, default=None, help="clips in the folder (default 100, --quick 10)")
    p.add_argument("--format", default="glb", choices=("glb", "bvh", "npz"))
    p.add_argument("--optimize", action="store_true", help="also time the collision optimizer (slow)")
    p.add_argument("--repeats", type=int, default=None, help="turns per setting (default 2, --quick 1)")
    p.add_argument("--quick", action="store_true", help="10 clips, one turn: proves the script works")
    args = p.parse_args(argv)
    warnings.simplefilter("ignore")
    if not Path(args.model).is_file():
        print(f"model {args.model} not found; pass --model M.onnx", file=sys.stderr)
        return 2
    count = args.clips or (10 if args.quick else 100)
    repeats = args.repeats or (1 if args.quick else 2)
    target = args.target or str(data_dir().joinpath(*TARGET))
    folder, frames = clip_folder(count)
    out_root = Path(tempfile.mkdtemp(prefix="bench_batch_out_"))
    cores = default_threads()
    print(f"batch: {count} Bandai clips ({frames} frames) -> {Path(target).name}, format {args.format}, "
          f"model {args.model}; {cores} cores usable")
    print(describe())
    settings_list = [(False, 1), (False, 2)] + ([(True, 1), (True, 2)] if args.optimize else [])
    runs: dict[tuple[bool, int], list] = {k: [] for k in settings_list}
    try:
        for turn in range(repeats):
            for optimize, jobs in settings_list:
                out = out_root / f"o{int(optimize)}_j{jobs}_{turn}"
                s = BatchSettings(target=target, out=str(out), format=args.format, model=args.model,
                                  optimize=optimize, jobs=jobs, force=True)
                gflops = matmul_gflops(seconds=0.5)
                before = load()
                t = time.perf_counter()
                rep = run_batch([str(folder)], s, progress=False)
                wall = time.perf_counter() - t
                runs[(optimize, jobs)].append((wall, rep, before))
                print(f"  turn {turn + 1}: jobs {jobs}, optimizer {'on' if optimize else 'off'}: {wall:.1f} s, "
                      f"{len(rep.done)} done, {len(rep.failed)} failed ({before}; numpy fp32 matmul "
                      f"{gflops:.0f} GFLOP/s just before)")
                for f in rep.failed[:3]:
                    print(f"    failed: {f['source']}: {f['error'][:160]}")
                shutil.rmtree(out, ignore_errors=True)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
        shutil.rmtree(out_root, ignore_errors=True)

    print(f"\n[median over {repeats} turn(s)] {describe()}")
    header = ("jobs", "optimizer", "wall s", "clips/s", "frames/s", "s/clip (wall)", "s/clip (worker, median)",
              "network s", "optimize s", "optimize s (max)", "save s")
    rows = []
    throughput = {}
    for (optimize, jobs), items in runs.items():
        wall = statistics.median(w for w, _, _ in items)
        done = [d for _, r, _ in items for d in r.done]
        per_clip = statistics.median(d["seconds"] for d in done) if done else float("nan")
        net = statistics.median(d["stages"].get("network", 0.0) for d in done) if done else float("nan")
        opt = statistics.median(d["stages"].get("optimize", 0.0) for d in done) if done else float("nan")
        opt_max = max(d["stages"].get("optimize", 0.0) for d in done) if done else float("nan")
        # What the worker spends outside the library call: writing the output.
        io = statistics.median(d["seconds"] - d["stages"]["total"] for d in done) if done else float("nan")
        throughput[(optimize, jobs)] = count / wall
        rows.append((jobs, "on" if optimize else "off", f"{wall:.1f}", f"{count / wall:.2f}", f"{frames / wall:.0f}",
                     f"{wall / count:.3f}", f"{per_clip:.3f}", f"{net:.3f}", f"{opt:.3f}", f"{opt_max:.3f}",
                     f"{io:.3f}"))
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
    for r in (header, tuple("-" * w for w in widths), *rows):
        print("  " + "  ".join(str(x).rjust(w) for x, w in zip(r, widths)))
    for optimize in (False, True):
        if (optimize, 1) in throughput:
            print(f"  ratio jobs 2 / jobs 1 (clips/s), optimizer {'on' if optimize else 'off'}: "
                  f"{throughput[(optimize, 2)] / throughput[(optimize, 1)]:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
