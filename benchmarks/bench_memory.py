"""Peak memory of retargeting a long clip: 1, 5 and 10 minutes at 30 fps onto Xbot, optimizer off.

    python benchmarks/bench_memory.py [--quick] [--model M.onnx] [--minutes 1 5 10]

The long clips are real Bandai clips with one joint hierarchy (Bandai animates every joint's translation, so
each keeps its own bone lengths) concatenated into one Motion, saved as NPZ in a temporary folder. Each length is retargeted in its own
subprocess: after imports, loading the clip and the target and a warm-up retarget of the clip's first two
batches of windows (so the onnxruntime session and its arena are in the baseline), the peak RSS (``resource.getrusage``,
the high-water mark) is taken around ``Retargeter.retarget``; a second run under ``tracemalloc`` (which numpy
reports its buffers to) gives the peak of live arrays.
The output Motion's own size is printed beside them: memory that is flat in clip length beyond the output
shows as a growth per minute close to the output's own growth per minute.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TARGET = ("characters", "mixamo", "Xbot.glb")
FPS = 30.0


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} cores"


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux


def long_clip(frames: int):
    """Bandai clips with the first clip's joints, concatenated to ``frames`` frames at 30 fps. Bandai files
    animate every joint's translation, so each clip keeps its own bone lengths on the shared skeleton."""
    from moma_rt import Motion, load_motion
    from moma_rt.paths import data_dir

    data = data_dir()
    files = sorted((data / "motions" / "bandai-1" / "data").glob("*.bvh")) + \
        sorted((data / "motions" / "bandai-2" / "data").glob("*.bvh"))
    first = load_motion(files[0])
    sk = first.skeleton
    rot, pos, tr, total, used = [], [], [], 0, 0
    for f in files:
        m = first if f == files[0] else load_motion(f)
        if m.skeleton.names != sk.names or not np.array_equal(m.skeleton.parents, sk.parents):
            continue
        tr_m = m.translations if m.translations is not None else np.broadcast_to(sk.rest_offsets, m.rotations.shape[:2] + (3,))
        # Each clip continues where the last one stopped on the ground plane.
        shift = np.zeros(3) if not pos else pos[-1][-1] - m.root_positions[0]
        shift[1] = 0.0
        rot.append(m.rotations)
        pos.append(m.root_positions + shift)
        tr.append(tr_m)
        total += m.num_frames
        used += 1
        if total >= frames:
            break
    if total < frames:
        raise SystemExit(f"only {total} frames of Bandai clips with one joint hierarchy; asked for {frames}")
    cat = lambda parts: np.concatenate(parts)[:frames]  # noqa: E731
    return Motion(sk, cat(rot), cat(pos), FPS, cat(tr), f"bandai_{frames}_frames"), used


def child(npz: str, target: str, model: str) -> None:
    """Runs in the subprocess: prints one JSON line."""
    import time
    import tracemalloc

    warnings.simplefilter("ignore")
    from moma_rt import Retargeter, load_character, load_motion

    motion = load_motion(npz)
    character = load_character(target)
    r = Retargeter(model)
    # Warm-up on two full batches of windows: session, arena and caches are in the baseline.
    w = r.session.window
    r.retarget(motion.slice(0, min(motion.num_frames, 2 * r.batch_size * (w // 2) + w)), character, optimize=False)
    base = rss_mb()
    t = time.perf_counter()
    result = r.retarget(motion, character, optimize=False)
    seconds = time.perf_counter() - t
    peak = rss_mb()
    del result
    # A second run under tracemalloc (numpy reports its buffers to it): the peak of live arrays.
    tracemalloc.start()
    result = r.retarget(motion, character, optimize=False)
    _, traced_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    out = result.motion
    out_bytes = out.rotations.nbytes + out.root_positions.nbytes + (0 if out.translations is None else out.translations.nbytes)
    print(json.dumps({"frames": motion.num_frames, "baseline_mb": base, "peak_mb": peak,
                      "traced_peak_mb": traced_peak / 2**20, "output_mb": out_bytes / 2**20,
                      "input_mb": (motion.rotations.nbytes + motion.root_positions.nbytes
                                   + (0 if motion.translations is None else motion.translations.nbytes)) / 2**20,
                      "seconds": seconds, "network_s": result.report["seconds"].get("network")}))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=str(ROOT / "models" / "moma_default.onnx"))
    p.add_argument("--target", default=None, help="target character (default: Xbot)")
    p.add_argument("--minutes", type=float, nargs="+", default=None, help="clip lengths (default 1 5 10)")
    p.add_argument("--quick", action="store_true", help="0.5, 1 and 2 minutes: proves the script works")
    p.add_argument("--child", nargs=3, metavar=("NPZ", "TARGET", "MODEL"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        child(*args.child)
        return 0
    warnings.simplefilter("ignore")
    from moma_rt.io import save_motion
    from moma_rt.paths import data_dir

    if not Path(args.model).is_file():
        print(f"model {args.model} not found; pass --model M.onnx", file=sys.stderr)
        return 2
    minutes = args.minutes or ([0.5, 1.0, 2.0] if args.quick else [1.0, 5.0, 10.0])
    target = args.target or str(data_dir().joinpath(*TARGET))
    scratch = tempfile.TemporaryDirectory(prefix="bench_memory_")  # removed at exit, also on failure
    tmp = Path(scratch.name)
    longest, used = long_clip(int(round(max(minutes) * 60 * FPS)))
    print(f"memory: Bandai clips concatenated ({used} clips, {longest.skeleton.num_joints} joints) -> "
          f"{Path(target).name}, optimizer off, model {args.model}")
    rows = []
    for m in minutes:
        frames = int(round(m * 60 * FPS))
        npz = tmp / f"clip_{frames}.npz"
        save_motion(longest.slice(0, frames), npz)
        before = load()
        proc = subprocess.run([sys.executable, __file__, "--child", str(npz), target, args.model],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            print(proc.stdout + proc.stderr, file=sys.stderr)
            return 1
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        r["minutes"], r["load"] = m, before
        rows.append(r)
        print(f"  {m:g} min: done in {r['seconds']:.1f} s ({before})")
        npz.unlink()

    header = ("minutes", "frames", "input MB", "output MB", "baseline RSS MB", "peak RSS MB", "RSS growth MB",
              "traced peak MB", "traced / output")
    table = [(f"{r['minutes']:g}", r["frames"], f"{r['input_mb']:.1f}", f"{r['output_mb']:.1f}",
              f"{r['baseline_mb']:.0f}", f"{r['peak_mb']:.0f}", f"{r['peak_mb'] - r['baseline_mb']:.0f}",
              f"{r['traced_peak_mb']:.0f}", f"{r['traced_peak_mb'] / r['output_mb']:.1f}") for r in rows]
    print(f"\n[peak memory of Retargeter.retarget] {load()}")
    widths = [max(len(str(x)) for x in col) for col in zip(header, *table)]
    for r in (header, tuple("-" * w for w in widths), *table):
        print("  " + "  ".join(str(x).rjust(w) for x, w in zip(r, widths)))
    if len(rows) >= 2:
        a, b = rows[0], rows[-1]
        dm = b["minutes"] - a["minutes"]
        print(f"  per extra minute: traced peak +{(b['traced_peak_mb'] - a['traced_peak_mb']) / dm:.1f} MB, RSS "
              f"+{((b['peak_mb'] - b['baseline_mb']) - (a['peak_mb'] - a['baseline_mb'])) / dm:.1f} MB, "
              f"output +{(b['output_mb'] - a['output_mb']) / dm:.1f} MB, input +{(b['input_mb'] - a['input_mb']) / dm:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
