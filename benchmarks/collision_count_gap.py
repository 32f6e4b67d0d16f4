"""Which part of the gap between an independent python-fcl collision count and the product's own is definition.

For a few benchmark cases (copy retarget, then ``optimize_collisions`` with the Retargeter's collision model),
every frame of the input and of the output is counted four ways (colliding triangle pairs):

1. python-fcl, a BVH per joint, every pair of joints that are not parent and child (no rest-pose knowledge:
   an independent counter);
2. python-fcl on the product's allowed joint pairs only (slot groups, joints within 2 hops never penalised);
3. the product's detector on the same pairs, rest-pose contacts (bind pose, canonical T-pose) included;
4. the product's penalised pairs (rest-pose contacts excluded): what the optimizer removes.

1 -> 2 is the joint-pair definition, 2 -> 3 the detector (should be ~0), 3 -> 4 the rest-pose contacts.

Usage::

    python benchmarks/collision_count_gap.py --cases 5,9 --frames 8
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_collision as bench  # noqa: E402
from moma_rt.runtime.collision import optimize_collisions  # noqa: E402


def fcl_pairs(model, x: np.ndarray, joint_pairs: np.ndarray) -> int:
    """Colliding triangle pairs between the joints of ``joint_pairs`` (J, J) bool, by python-fcl."""
    import fcl

    f = model.faces
    objs = {}
    for j in np.unique(model.face_joint):
        ids = np.flatnonzero((model.face_joint == j) & model.valid)
        if ids.size == 0:
            continue
        used, local = np.unique(f[ids], return_inverse=True)
        b = fcl.BVHModel()
        b.beginModel(len(used), len(ids))
        b.addSubModel(x[used], local.reshape(-1, 3))
        b.endModel()
        objs[int(j)] = fcl.CollisionObject(b)
    found = 0
    joints = sorted(objs)
    for i, a in enumerate(joints):
        for b in joints[i + 1:]:
            if not joint_pairs[a, b]:
                continue
            req = fcl.CollisionRequest(num_max_contacts=1_000_000, enable_contact=True)
            res = fcl.CollisionResult()
            if fcl.collide(objs[a], objs[b], req, res):
                found += len({(c.b1, c.b2) for c in res.contacts})
    return found


def counts(model, character, motion) -> np.ndarray:
    """(T, 4) counts of the four definitions (module docstring) per frame."""
    skel = character.skeleton
    nj = skel.num_joints
    adjacent = np.eye(nj, dtype=bool)
    for j in range(1, nj):
        p = int(skel.parents[j])
        if p >= 0:
            adjacent[j, p] = adjacent[p, j] = True
    independent = ~adjacent
    wr, wp = motion.fk()
    out = np.zeros((motion.num_frames, 4), dtype=np.int64)
    for t in range(motion.num_frames):
        x = character.skin(wr[t], wp[t])
        out[t, 0] = fcl_pairs(model, x, independent)
        out[t, 1] = fcl_pairs(model, x, model.allowed)
        out[t, 2] = int(np.count_nonzero(model.detect(x, filter_rest=False)[1]))
        out[t, 3] = int(np.count_nonzero(model.detect(x)[1]))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", default="5,9")
    ap.add_argument("--frames", type=int, default=8)
    args = ap.parse_args(argv)
    cache: dict = {}
    names = ("fcl, all non-adjacent joints", "fcl, product's joint pairs", "product, rest contacts included",
             "product, penalised")
    print(f"load {os.getloadavg()[0]:.1f}")
    print("| case | count | input pairs/frame | output pairs/frame | removed |")
    print("|---|---|---|---|---|")
    for c in [int(v) for v in args.cases.split(",")]:
        target, source, clip = bench.CASES[c]
        character = bench.load(target, cache)
        motion, _, label = bench.make_input(target, source, clip, args.frames, cache)
        model, variable = bench.product_model(character, cache)
        out, _ = optimize_collisions(motion, character, model=model, variable_joints=variable)
        before, after = counts(model, character, motion), counts(model, character, out)
        for i, name in enumerate(names):
            b, a = before[:, i].mean(), after[:, i].mean()
            removed = 100.0 * (1.0 - a / b) if b > 0 else float("nan")
            print(f"| {target} <- {label} | {name} | {b:.1f} | {a:.1f} | {removed:.0f}% |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
