"""Pathological but legal input: a joint chain thousands of joints deep (issue 12).

    python benchmarks/bench_deep_chain.py [--sizes 1000,2500,5000,10000] [--frames 8]

For each chain length: forward kinematics by pointer jumping (``Skeleton._fk_deep``, log2(depth) vectorised
steps) beside the level loop it replaced (one Python step per level, measured in the same run), then the
whole copy retarget of a BVH with that chain hanging from the demo rig's head (write, read, map, canonical
rig, copy, FK check). The last column divides the time per joint by that of the smallest chain: about 1
means linear. Prints the machine's numpy fp32 matmul GFLOP/s and the load average beside the timings.
Goal: the 10,000-joint chain (the ``max_joints`` limit) copy-retargets in well under 20 s on an idle machine.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from machine import describe, matmul_gflops  # noqa: E402
from moma_rt import quat  # noqa: E402
from moma_rt.demo import demo_motion  # noqa: E402
from moma_rt.io import save_motion  # noqa: E402
from moma_rt.motion import Motion  # noqa: E402
from moma_rt.skeleton import Skeleton  # noqa: E402


def level_loop_fk(sk: Skeleton, rotations: np.ndarray, root: np.ndarray) -> np.ndarray:
    """The replaced algorithm, for the side-by-side: one step per level of the hierarchy. -> (T, J, 3)"""
    world_r = np.empty_like(rotations)
    world_p = np.empty(rotations.shape[:-1] + (3,))
    world_r[:, 0], world_p[:, 0] = rotations[:, 0], root
    for level in sk._levels:
        par = sk.parents[level]
        world_r[:, level] = quat.mul(world_r[:, par], rotations[:, level])
        world_p[:, level] = world_p[:, par] + quat.rotate(world_r[:, par], sk.rest_offsets[level])
    return world_p


def deep_clip(n_tail: int, frames: int) -> Motion:
    m = demo_motion().slice(0, frames)
    base = m.skeleton
    head = base.names.index("Head")
    names = base.names + tuple(f"tail{i}" for i in range(n_tail))
    parents = list(base.parents) + [head] + list(range(base.num_joints, base.num_joints + n_tail - 1))
    offsets = np.concatenate([base.rest_offsets, np.tile([0.0, 0.001, 0.0], (n_tail, 1))])
    rot = np.concatenate([m.rotations, np.tile([1.0, 0, 0, 0], (m.num_frames, n_tail, 1))], axis=1)
    return Motion(Skeleton(names, parents, offsets), rot, m.root_positions, m.fps)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="1000,2500,5000,10000")
    ap.add_argument("--frames", type=int, default=8)
    args = ap.parse_args(argv)
    from moma_rt.runtime.retargeter import Retargeter

    gflops = matmul_gflops()
    print(describe(gflops))
    print("| joints | FK pointer jumping ms | FK level loop ms | speed-up | copy retarget s | s per 1k joints | "
          "per-joint cost vs smallest |")
    print("|---|---|---|---|---|---|---|")
    first = None
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        for n in [int(s) for s in args.sizes.split(",")]:
            chain = Skeleton(tuple(f"j{i}" for i in range(n)), [-1] + list(range(n - 1)),
                             np.tile([0.0, 0.1, 0.0], (n, 1)))
            rot = quat.normalize(rng.normal(size=(args.frames, n, 4)))
            root = np.zeros((args.frames, 3))
            chain._levels  # built once, outside both timings
            t = time.perf_counter()
            fast = chain.fk(rot, root)[1]
            t_fast = time.perf_counter() - t
            t = time.perf_counter()
            slow = level_loop_fk(chain, rot, root)
            t_slow = time.perf_counter() - t
            assert np.allclose(fast, slow, atol=1e-8)
            motion = deep_clip(n - demo_motion().skeleton.num_joints, args.frames)
            path = Path(tmp) / f"deep{n}.bvh"
            t = time.perf_counter()
            save_motion(motion, path)
            Retargeter().retarget(path, path, method="copy", optimize=False)
            t_all = time.perf_counter() - t
            per = t_all / n
            first = per if first is None else first
            print(f"| {n} | {t_fast * 1e3:.1f} | {t_slow * 1e3:.1f} | {t_slow / t_fast:.1f}x | {t_all:.2f} | "
                  f"{per * 1e3:.2f} | {per / first:.2f} |")
    print(describe())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
