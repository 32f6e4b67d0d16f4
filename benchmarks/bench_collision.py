"""Benchmark of the shape-aware stage in the form of the paper's Table 5, and its lambda sweep (Fig. 9).

Real clips are retargeted by copy rotation (``moma_rt.Retargeter().retarget(..., method="copy",
optimize=False)``) onto Xbot, Ybot, Soldier, robot.glb, CesiumMan, girl.glb and the Wizard, then repaired by
the face-based and the vertex-based optimizer with the collision model, parts and variable joints the
Retargeter uses (``Retargeter.collision_model``: slot-group parts, contacts of the bind pose and of the
canonical T-pose filtered). Per case and method it reports:

- FIE before and after (percent of faces in penalised collisions, full mesh, mean over frames);
- MSE of the output against the input (height-normalised, root-aligned), and the MSE against the source
  clip on the joints both skeletons map to the same slot, before and after, with its relative change (the
  paper's "MSE to the ground truth rises" measure);
- jitter (mean joint jerk of the output over the input's);
- milliseconds per frame of the optimisation (detections, solves and the guard's final pass), the wall
  time of the whole call per frame (with the report's untimed counting), and collisions per frame;
- frames the guard handed back unsmoothed, as the best checked candidate, or as the input.

Usage::

    python3 benchmarks/bench_collision.py                # full: all cases, 60 frames each, sweep, plots
    python3 benchmarks/bench_collision.py --quick        # five cases, 12 frames, a 4-point sweep
    python3 benchmarks/bench_collision.py --out docs     # also write the markdown table and PNGs there

Timings depend on what else runs on the machine: the load average is printed with every row.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import moma_rt  # noqa: E402
from moma_rt.paths import data_dir  # noqa: E402
from moma_rt.runtime import retargeter as rtg  # noqa: E402
from moma_rt.runtime.collision import CollisionModel, optimize_collisions  # noqa: E402
from moma_rt.runtime.collision.parts import hand_groups  # noqa: E402
from moma_rt.runtime.metrics import jitter, mse  # noqa: E402

CHARACTERS = {
    "Xbot": "characters/mixamo/Xbot.glb",
    "Ybot": "characters/mixamo/Ybot.glb",
    "Soldier": "characters/mixamo/Soldier.glb",
    "robot": "characters/quaternius/robot.glb",
    "CesiumMan": "characters/khronos/CesiumMan.gltf",
    "girl": "characters/misc/girl.glb",
    "Wizard": "characters/quaternius/Wizard.glb",
}
# Motion files used as sources (no character).
MOTIONS = {"Bandai": "motions/bandai-1/data/dataset-1_walk_normal_001.bvh"}

# (target, source character, source clip): clips with arm-body contact (talk, walk, run, dance).
CASES = [
    ("Xbot", "Ybot", "talk"),
    ("Xbot", "Soldier", "Walk"),
    ("Ybot", "Soldier", "Walk"),
    ("Ybot", "Xbot", "run"),
    ("Soldier", "Ybot", "talk"),
    ("robot", "Xbot", "walk"),
    ("CesiumMan", "Ybot", "talk"),
    ("girl", "girl", "RunTrack"),
    ("girl", "Bandai", "walk_normal_001"),
    ("Wizard", "Bandai", "walk_normal_001"),
]
QUICK_CASES = [("Xbot", "Ybot", "talk"), ("Soldier", "Ybot", "talk"), ("girl", "girl", "RunTrack"),
               ("girl", "Bandai", "walk_normal_001"), ("Wizard", "Bandai", "walk_normal_001")]
SWEEP_CASE = ("Xbot", "Ybot", "talk")


def load(name: str, cache: dict):
    if name not in cache:
        cache[name] = moma_rt.load_character(data_dir() / CHARACTERS[name])
    return cache[name]


def make_input(target: str, source: str, clip: str, frames: int, cache: dict):
    """The unoptimised input on ``target`` (the Retargeter's copy rotation) and the source clip."""
    if source in MOTIONS:
        src = moma_rt.load_motion(data_dir() / MOTIONS[source])
    else:
        src = moma_rt.load_motion(data_dir() / CHARACTERS[source], clip=clip)
    src = src.slice(0, min(frames, src.num_frames))
    out = rtg_instance(cache).retarget(src, load(target, cache), method="copy", optimize=False).motion
    return out, src, f"copy {source} {clip}"


def rtg_instance(cache: dict):
    if "_retargeter" not in cache:
        cache["_retargeter"] = moma_rt.Retargeter()
    return cache["_retargeter"]


def product_model(character, cache: dict):
    """The collision model and variable joints the Retargeter uses for ``character``."""
    rig = rtg.canonical_rig(character.skeleton, None)
    return rtg_instance(cache).collision_model(character, rig), rtg.variable_joints(rig)


def mse_to_source(motion, character, source, source_height: float) -> float | None:
    """MSE against the source clip on joints mapped to the same slot, positions relative to the hips, each
    side divided by its height."""
    try:
        from moma_rt.slots import map_skeleton
    except ImportError:
        return None
    try:
        ms = map_skeleton(source.skeleton).joint_slots
        mt = map_skeleton(motion.skeleton).joint_slots
    except Exception:  # noqa: BLE001 - a mapping failure just drops this column
        return None
    pairs = [(i, int(np.flatnonzero(mt == s)[0])) for i, s in enumerate(ms) if s >= 0 and np.any(mt == s)]
    if len(pairs) < 3:
        return None
    a = np.array([i for i, _ in pairs])
    b = np.array([j for _, j in pairs])
    ps = source.fk()[1]
    pt = motion.fk()[1]
    n = min(ps.shape[0], pt.shape[0])
    # Aligned on the hips (slot 0) of each side: a BVH root can be a floor joint.
    hs = int(np.flatnonzero(ms == 0)[0]) if np.any(ms == 0) else 0
    ht = int(np.flatnonzero(mt == 0)[0]) if np.any(mt == 0) else 0
    ps = (ps[:n] - ps[:n, hs:hs + 1]) / source_height
    pt = (pt[:n] - pt[:n, ht:ht + 1]) / character.height()
    d = ps[:, a] - pt[:, b]
    return float(np.mean(np.sum(d * d, axis=-1)))


def run_case(target, source, clip, frames, methods, cache, options):
    character = load(target, cache)
    motion, src, label = make_input(target, source, clip, frames, cache)
    model, variable = product_model(character, cache)
    src_height = src.skeleton.height()
    mse_src_in = mse_to_source(motion, character, src, src_height)
    rows = []
    for method in methods:
        start = time.perf_counter()
        out, rep = optimize_collisions(motion, character, method=method, model=model, variable_joints=variable,
                                       **options)
        wall = (time.perf_counter() - start) * 1e3 / motion.num_frames
        s = rep.summary()
        mse_src_out = mse_to_source(out, character, src, src_height)
        row = dict(target=target, faces=character.num_faces, input=label, method=method, frames=motion.num_frames,
                   fie_before=s["fie_before"], fie_after=s["fie_after"],
                   fie_change=100.0 * (s["fie_after"] / s["fie_before"] - 1.0) if s["fie_before"] > 0 else 0.0,
                   mse_vs_input=mse(out, motion, character.height()),
                   mse_src_before=mse_src_in, mse_src_after=mse_src_out,
                   mse_src_change=(100.0 * (mse_src_out / mse_src_in - 1.0)
                                   if mse_src_in and mse_src_in > 1e-12 and mse_src_out is not None else None),
                   jitter=jitter(out, motion) if motion.num_frames >= 4 else float("nan"),
                   ms_per_frame=s["ms_per_frame"], ms_median=float(np.median(rep.ms_per_frame)),
                   ms_steady=float(np.mean(rep.ms_per_frame[1:])) if motion.num_frames > 1 else s["ms_per_frame"],
                   wall_ms=wall, kept=f"{s.get('frames_unsmoothed', '-')}/{s.get('frames_checked', '-')}/{s.get('frames_input', '-')}",
                   collisions_before=s["collisions_before"], collisions_after=s["collisions_after"],
                   iterations=s["iterations"], detections=s["detections"], load=os.getloadavg()[0],
                   per_frame=dict(ms=rep.ms_per_frame.tolist(), collisions=rep.collisions_before.tolist()))
        rows.append(row)
        print(format_row(row), flush=True)
    return rows


HEADER = ("| target (faces) | input | method | frames | coll./frame before -> after | FIE % before -> after "
          "(change) | MSE vs input | MSE vs source before -> after (change) | jitter | ms/frame: mean, median, "
          "mean without the cold first frame | wall ms/frame | iters | det. | kept u/c/i | load |")
RULE = "|" + "---|" * 15


def format_row(r) -> str:
    src = "n/a"
    if r["mse_src_before"] is not None and r["mse_src_after"] is not None:
        src = f"{r['mse_src_before']:.2e} -> {r['mse_src_after']:.2e} ({r['mse_src_change']:+.1f}%)"
    return (f"| {r['target']} ({r['faces']}) | {r['input']} | {r['method']} | {r['frames']} | "
            f"{r['collisions_before']:.0f} -> {r['collisions_after']:.1f} | "
            f"{r['fie_before']:.3f} -> {r['fie_after']:.3f} ({r['fie_change']:+.0f}%) | {r['mse_vs_input']:.2e} | "
            f"{src} | {r['jitter']:.2f} | {r['ms_per_frame']:.1f}, {r['ms_median']:.1f}, {r['ms_steady']:.1f} | "
            f"{r['wall_ms']:.1f} | {r['iterations']:.1f} | "
            f"{r['detections']:.2f} | {r['kept']} | {r['load']:.1f} |")


def lambda_sweep(lams, frames, cache, options):
    target, source, clip = SWEEP_CASE
    character = load(target, cache)
    motion, src, label = make_input(target, source, clip, frames, cache)
    model, variable = product_model(character, cache)
    points = []
    for method in ("face", "vertex"):
        for lam in lams:
            out, rep = optimize_collisions(motion, character, method=method, model=model, lam=lam,
                                           variable_joints=variable, **options)
            s = rep.summary()
            p = dict(method=method, lam=lam, fie_before=s["fie_before"], fie_after=s["fie_after"],
                     mse_vs_input=mse(out, motion, character.height()),
                     mse_src=mse_to_source(out, character, src, src.skeleton.height()),
                     ms_per_frame=s["ms_per_frame"])
            points.append(p)
            print(f"sweep {method} lam={lam:.2f}: FIE {p['fie_before']:.3f} -> {p['fie_after']:.3f}, "
                  f"MSE vs input {p['mse_vs_input']:.2e}, ms/frame {p['ms_per_frame']:.1f}", flush=True)
    return dict(case=f"{target} <- {label}", points=points)


def plot(sweep, rows, out_dir: Path) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    fig, ax = plt.subplots(figsize=(5.5, 4.0))
    for method, marker in (("face", "o"), ("vertex", "s")):
        pts = [p for p in sweep["points"] if p["method"] == method]
        ax.plot([p["fie_after"] for p in pts], [p["mse_vs_input"] for p in pts], marker=marker, label=method)
        for p in pts:
            ax.annotate(f"{p['lam']:.1f}", (p["fie_after"], p["mse_vs_input"]), textcoords="offset points",
                        xytext=(4, 4), fontsize=8)
    ax.set_xlabel("FIE after (% of faces)")
    ax.set_ylabel("MSE vs input (height-normalised)")
    ax.set_title(f"lambda sweep, {sweep['case']}", fontsize=9)
    ax.legend()
    fig.tight_layout()
    path = out_dir / "collision_lambda.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    written.append(path)
    fig, ax = plt.subplots(figsize=(5.5, 4.0))
    for r in rows:
        if r["method"] != "face":
            continue
        pf = r["per_frame"]
        ax.scatter(pf["collisions"], pf["ms"], s=8, label=f"{r['target']} <- {r['input']}")
    ax.set_xlabel("colliding face pairs in the input frame")
    ax.set_ylabel("ms per frame (face-based)")
    ax.set_xscale("symlog")
    ax.set_yscale("log")
    ax.legend(fontsize=6)
    fig.tight_layout()
    path = out_dir / "collision_time.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    written.append(path)
    return written


def compare_detection(frames=(0, 10, 20), repeats: int = 5, cache=None) -> list[dict]:
    """Broad and narrow phase alternatives on real Xbot frames (copy of Ybot talk): ours against a global
    sort-and-sweep over all faces and python-fcl BVHs per joint. Returns one dict per method and frame."""
    from moma_rt.runtime.collision.geometry import face_boxes, triangles_intersect

    cache = {} if cache is None else cache
    character = load("Xbot", cache)
    motion, _, _ = make_input("Xbot", "Ybot", "talk", max(frames) + 1, cache)
    model = CollisionModel(character, joint_groups=hand_groups(character.skeleton))
    wr, wp = motion.fk()
    out = []
    for t in frames:
        x = character.skin(wr[t], wp[t])
        # ours
        best = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            cand, hit = model.detect(x)
            best = min(best, time.perf_counter() - t0)
        t0 = time.perf_counter()
        cand2 = model.candidate_pairs(x)
        broad = time.perf_counter() - t0
        f = model.faces
        t0 = time.perf_counter()
        triangles_intersect(x[f[cand[:, 0]]], x[f[cand[:, 1]]])
        narrow = time.perf_counter() - t0
        out.append(dict(frame=t, method="ours (joint-pair prune + bipartite sweep + exact test)",
                        ms=best * 1e3, broad_ms=broad * 1e3, narrow_us_per_pair=narrow / max(len(cand), 1) * 1e6,
                        candidates=int(len(cand2)), colliding=int(hit.sum())))
        # global sort-and-sweep over all faces on the longest axis of the mesh
        t0 = time.perf_counter()
        lo, hi = face_boxes(x, f)
        axis = int(np.argmax(np.ptp(x, axis=0)))
        order = np.argsort(lo[:, axis])
        ls = lo[order, axis]
        last = np.searchsorted(ls, hi[order, axis], side="right")
        overlaps = int(np.sum(last - np.arange(len(ls)) - 1))
        sweep_ms = (time.perf_counter() - t0) * 1e3
        out.append(dict(frame=t, method="global sort-and-sweep, all faces (before any pair filter)",
                        ms=sweep_ms, candidates=overlaps, note="one-axis overlaps to expand and filter"))
        try:
            import fcl
        except ImportError:
            continue
        t0 = time.perf_counter()
        objs = {}
        for j in np.unique(model.face_joint):
            ids = np.flatnonzero((model.face_joint == j) & model.valid)
            used, local = np.unique(f[ids], return_inverse=True)
            b = fcl.BVHModel()
            b.beginModel(len(used), len(ids))
            b.addSubModel(x[used], local.reshape(-1, 3))
            b.endModel()
            objs[int(j)] = (fcl.CollisionObject(b), ids)
        build = time.perf_counter() - t0
        t0 = time.perf_counter()
        found = 0
        joints = sorted(objs)
        for i, a in enumerate(joints):
            for b in joints[i + 1:]:
                if not model.allowed[a, b]:
                    continue
                req = fcl.CollisionRequest(num_max_contacts=100000, enable_contact=True)
                res = fcl.CollisionResult()
                if fcl.collide(objs[a][0], objs[b][0], req, res):
                    found += len(res.contacts)
        query = time.perf_counter() - t0
        out.append(dict(frame=t, method="python-fcl: a BVH per joint, rebuilt per frame, allowed pairs",
                        ms=(build + query) * 1e3, build_ms=build * 1e3, query_ms=query * 1e3,
                        colliding=found, note="before the rest-contact filter"))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="five cases, 12 frames, a 4-point sweep")
    ap.add_argument("--lams", default=None, help="comma-separated lambdas of the sweep")
    ap.add_argument("--frames", type=int, default=None, help="frames per case (default 60, quick 12)")
    ap.add_argument("--out", type=Path, default=None, help="write collision_results.md/.json and PNGs here")
    ap.add_argument("--no-sweep", action="store_true")
    ap.add_argument("--methods", default="face,vertex")
    ap.add_argument("--low-lambda", type=float, default=None,
                    help="also run the face method at this lambda on every case (full mode default 0.1)")
    ap.add_argument("--detect", action="store_true", help="only compare detection algorithms")
    args = ap.parse_args(argv)
    if not (data_dir() / "characters").is_dir():
        print(f"no real data at {data_dir()} (set MOMA_DATA)", file=sys.stderr)
        return 2
    frames = args.frames or (12 if args.quick else 60)
    cases = QUICK_CASES if args.quick else CASES
    methods = args.methods.split(",")
    cache: dict = {}
    options: dict = {}
    print(f"load average at start: {os.getloadavg()}; cores: {os.cpu_count()}")
    if args.detect:
        for r in compare_detection():
            print(json.dumps({k: (round(v, 2) if isinstance(v, float) else v) for k, v in r.items()}))
        print(f"load average at end: {os.getloadavg()}")
        return 0
    print(HEADER)
    print(RULE)
    rows = []
    start = time.perf_counter()
    low = args.low_lambda if args.low_lambda is not None else (None if args.quick else 0.1)
    for case in cases:
        rows.extend(run_case(*case, frames, methods, cache, options))
        if low is not None and "face" in methods:
            extra = run_case(*case, frames, ["face"], cache, dict(options, lam=low))
            for r in extra:
                r["method"] = f"face, lam {low:g}"
            rows.extend(extra)
    sweep = None
    if not args.no_sweep:
        lams = (0.3, 0.5, 0.7, 0.9) if args.quick else (0.1, 0.2, 0.3, 0.5, 0.7, 0.9)
        if args.lams:
            lams = tuple(float(v) for v in args.lams.split(","))
        sweep = lambda_sweep(lams, frames, cache, options)
    print(f"total {time.perf_counter() - start:.1f} s; load average at end: {os.getloadavg()}")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        table = "\n".join([HEADER, RULE] + [format_row(r) for r in rows]) + "\n"
        (args.out / "collision_results.md").write_text(table, encoding="utf-8")
        (args.out / "collision_results.json").write_text(json.dumps(dict(rows=rows, sweep=sweep), indent=1),
                                                         encoding="utf-8")
        if sweep is not None:
            for p in plot(sweep, rows, args.out):
                print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
