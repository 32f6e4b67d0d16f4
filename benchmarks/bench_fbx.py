"""FBX load time: the UE4 mannequin with its mesh (ue_rifle_jog_fwd.fbx, 2.5 MB, an LOD group of 4 skinned
meshes) as a character and as a clip, and the Mixamo T-pose character, with the fixed cost of the ufbx child
process (a take listing of a tiny file) beside them.

    python benchmarks/bench_fbx.py [--quick] [--repeats 5]

Prints the machine's numpy float32 matmul GFLOP/s and the load average, so numbers from different machines
and moments can be compared, and beside the wall times the CPU seconds of each load (this process plus the
ufbx child), which a busy machine inflates far less than wall time. Goal (issue 10): a 3 MB skinned file loads in <= 0.5 s.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from machine import matmul_gflops  # noqa: E402


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} cores"


def cpu_seconds() -> float:
    """CPU time (user + system) of this process and its finished children (the ufbx child process)."""
    import resource
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + c.ru_utime + c.ru_stime


def timed(fn, repeats: int) -> tuple[float, float, float]:
    """Median and best wall seconds, and median CPU seconds (parent + child: what a load costs when no
    other process competes for the cores; on a busy machine wall time is mostly waiting)."""
    times, cpus = [], []
    for _ in range(repeats):
        c = cpu_seconds()
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
        cpus.append(cpu_seconds() - c)
    return statistics.median(times), min(times), statistics.median(cpus)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="one repeat (a smoke run, not a measurement)")
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    repeats = 1 if args.quick else args.repeats

    from fbx_synthetic import ascii_fbx
    from moma_rt.io import list_clips, load_character, load_motion
    from moma_rt.paths import data_dir

    warnings.simplefilter("ignore")
    fbx = data_dir() / "fbx"
    with tempfile.TemporaryDirectory() as tmp:
        tiny = Path(tmp) / "tiny.fbx"
        tiny.write_text(ascii_fbx())
        rows = [
            ("child process + ufbx import (list takes, tiny ASCII file)", lambda: list_clips(tiny)),
            ("ue_rifle_jog_fwd.fbx (2.5 MB) as character", lambda: load_character(fbx / "ue_rifle_jog_fwd.fbx")),
            ("ue_rifle_jog_fwd.fbx (2.5 MB) as motion, 52 frames", lambda: load_motion(fbx / "ue_rifle_jog_fwd.fbx")),
            ("mixamo_tpose.fbx (0.75 MB) as character", lambda: load_character(fbx / "mixamo_tpose.fbx")),
            ("amy_wave.fbx (0.9 MB) as motion, 285 frames x 65 joints", lambda: load_motion(fbx / "amy_wave.fbx")),
        ]
        print(f"numpy float32 matmul: {matmul_gflops():.1f} GFLOP/s; {load()}")
        print(f"{'what':<62} {'median s':>9} {'min s':>7} {'CPU s':>6}")
        for label, fn in rows:
            fn()  # warm the page cache
            med, best, cpu = timed(fn, repeats)
            print(f"{label:<62} {med:9.3f} {best:7.3f} {cpu:6.3f}")
        print(load())


if __name__ == "__main__":
    main()
