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
- the jerk ratio (mean joint jerk, third difference of joint positions, of the output over the input's) and
  the foot-skate ratio (``metrics.foot_skate`` of the output over the input's);
- milliseconds per frame of the optimisation, the wall time and the CPU time (process time, less disturbed
  by other load) of the whole call per frame, and collisions per
  frame; the machine's numpy fp32 matmul GFLOP/s measured beside every timing;
- frames the guard handed back as the best checked candidate or as the input.

Every case runs twice in the same run: the current solver, and the per-frame solver of commit
``OLD_SOLVER_REF`` (checked out with ``git archive`` into a temporary folder and run in a subprocess), so
the two are timed under the same conditions.

Usage::

    python3 benchmarks/bench_collision.py                # all cases, 60 frames each, sweep, plots
    python3 benchmarks/bench_collision.py --quick        # five cases, 12 frames, a 4-point sweep
    python3 benchmarks/bench_collision.py --out docs     # also write the markdown table and PNGs there
    python3 benchmarks/bench_collision.py --no-old       # the current solver only

Timings depend on what else runs on the machine: the load average is printed with every row.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

# A worker running the old solver puts that checkout first instead.
sys.path.insert(0, os.environ.get("MOMA_BENCH_CODE") or str(Path(__file__).resolve().parents[1]))

import moma_rt  # noqa: E402
from moma_rt.paths import data_dir  # noqa: E402
from moma_rt.runtime import retargeter as rtg  # noqa: E402
from moma_rt.runtime.collision import CollisionModel, optimize_collisions  # noqa: E402
from moma_rt.runtime.collision.parts import hand_groups  # noqa: E402
from moma_rt.runtime.metrics import foot_skate, jitter, mse  # noqa: E402

# The last commit of the per-frame solver (issue 11 replaced it by the window solver).
OLD_SOLVER_REF = "9be4057"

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
MOTIONS = {"Bandai": "motions/bandai-1/data/dataset-1_walk_normal_001.bvh", "CMU": "motions/cmu/01_01.bvh"}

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
    ("Xbot", "CMU", "01_01"),
]
QUICK_CASES = [("Xbot", "Ybot", "talk"), ("Soldier", "Ybot", "talk"), ("girl", "girl", "RunTrack"),
               ("Wizard", "Bandai", "walk_normal_001"), ("Xbot", "CMU", "01_01")]
SWEEP_CASE = ("Xbot", "Ybot", "talk")


def load(name: str, cache: dict):
    if name not in cache:
        cache[name] = moma_rt.load_character(data_dir() / CHARACTERS[name])
    return cache[name]


def make_input(target: str, source: str, clip: str, frames: int, cache: dict, given: str | None = None):
    """The unoptimised input on ``target`` (the Retargeter's copy rotation) and the source clip. ``given``:
    a saved input (.npz) to use instead, so that the old solver's worker solves the motion this code made
    (the retargeting itself changed since: stop 23's canonical frames of bones ending in an end site)."""
    if source in MOTIONS:
        src = moma_rt.load_motion(data_dir() / MOTIONS[source])
    else:
        src = moma_rt.load_motion(data_dir() / CHARACTERS[source], clip=clip)
    # A 120 fps source gets the same duration as a 30 fps one.
    n = frames * max(1, int(round(src.fps / 30.0)))
    src = src.slice(0, min(n, src.num_frames))
    if given is not None:
        return moma_rt.load_motion(given), src, f"copy {source} {clip}"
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


def product_anchor(source, character):
    """The source anchor the Retargeter gives the optimizer (its source budget) for ``source`` onto
    ``character``."""
    return rtg.source_anchor(source, rtg.canonical_rig(source.skeleton, None, motion=source),
                             rtg.canonical_rig(character.skeleton, None))


def mse_to_source(motion, character, source) -> float | None:
    """MSE against the source clip on joints mapped to the same slot, positions relative to the hips, each
    side divided by its rig's height (the canonical T-pose's, one definition for both sides; before stop 33
    the source skeleton's height against the character's mesh height, which differ by up to 45%: the
    Wizard's 2.10 against 3.06, so a clip on its own rig measured 7e-3 instead of 0)."""
    try:
        from moma_rt.slots import map_skeleton
    except ImportError:
        return None
    try:
        ms = map_skeleton(source.skeleton).joint_slots
        mt = map_skeleton(motion.skeleton).joint_slots
        heights = (rtg.canonical_rig(source.skeleton, None, motion=source).height,
                   rtg.canonical_rig(character.skeleton, None).height)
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
    ps = (ps[:n] - ps[:n, hs:hs + 1]) / heights[0]
    pt = (pt[:n] - pt[:n, ht:ht + 1]) / heights[1]
    d = ps[:, a] - pt[:, b]
    return float(np.mean(np.sum(d * d, axis=-1)))


def matmul_gflops(n: int = 512, repeats: int = 5) -> float:
    """numpy fp32 matmul GFLOP/s of this machine right now (best of ``repeats``)."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return 2.0 * n ** 3 / best / 1e9


def skate(motion, character) -> float:
    return foot_skate(motion, height=character.height())


def run_case(target, source, clip, frames, methods, cache, options, solver="new", given=None):
    character = load(target, cache)
    motion, src, label = make_input(target, source, clip, frames, cache, given)
    model, variable = product_model(character, cache)
    # The old solver's code (``--worker``) has no source budget.
    anchor = product_anchor(src, character) if motion.num_frames == src.num_frames and \
        hasattr(rtg, "source_anchor") else None
    extra = {} if anchor is None else {"source": anchor}
    mse_src_in = mse_to_source(motion, character, src)
    skate_in = skate(motion, character)
    rows = []
    for method in methods:
        gflops = matmul_gflops()
        start, cpu = time.perf_counter(), time.process_time()
        out, rep = optimize_collisions(motion, character, method=method, model=model, variable_joints=variable,
                                       **extra, **options)
        wall = (time.perf_counter() - start) * 1e3 / motion.num_frames
        cpu = (time.process_time() - cpu) * 1e3 / motion.num_frames
        s = rep.summary()
        mse_src_out = mse_to_source(out, character, src)
        skate_out = skate(out, character)
        row = dict(target=target, faces=character.num_faces, input=label, method=method, solver=solver,
                   frames=motion.num_frames, fps=round(motion.fps), gflops=gflops,
                   fie_before=s["fie_before"], fie_after=s["fie_after"],
                   removed=(100.0 * (1.0 - s["collisions_after"] / s["collisions_before"])
                            if s["collisions_before"] > 0 else 100.0),
                   mse_vs_input=mse(out, motion, character.height()),
                   mse_src_before=mse_src_in, mse_src_after=mse_src_out,
                   mse_src_change=(100.0 * (mse_src_out / mse_src_in - 1.0)
                                   if mse_src_in and mse_src_in > 1e-12 and mse_src_out is not None else None),
                   jerk=jitter(out, motion) if motion.num_frames >= 4 else float("nan"),
                   skate=skate_out / skate_in if skate_in > 0 else (1.0 if skate_out == 0 else float("inf")),
                   ms_per_frame=s["ms_per_frame"], ms_median=float(np.median(rep.ms_per_frame)),
                   wall_ms=wall, cpu_ms=cpu, kept=f"{s.get('frames_checked', '-')}/{s.get('frames_input', '-')}",
                   collisions_before=s["collisions_before"], collisions_after=s["collisions_after"],
                   iterations=s["iterations"], detections=s["detections"], load=os.getloadavg()[0],
                   unit=s.get("penalty_scale"), units_tried=s.get("units_tried"), source_capped=s.get("source_capped"),
                   per_frame=dict(ms=np.asarray(rep.ms_per_frame).tolist(),
                                  collisions=np.asarray(rep.collisions_before).tolist()))
        rows.append(row)
    return rows


def old_checkout(ref: str) -> Path:
    """``ref``'s moma_rt, archived into a temporary folder (once per run)."""
    import subprocess
    import tempfile

    root = Path(tempfile.mkdtemp(prefix="moma-old-solver-"))
    repo = Path(__file__).resolve().parents[1]
    archive = subprocess.run(["git", "-C", str(repo), "archive", ref, "moma_rt"], check=True, capture_output=True)
    subprocess.run(["tar", "-x", "-C", str(root)], input=archive.stdout, check=True)
    return root


def run_old_case(code: Path, case, frames, methods, options, cache: dict) -> list[dict]:
    """:func:`run_case` under the old solver's code, in a subprocess, on the input this code made."""
    import subprocess

    given = code / ("input_" + "_".join(case) + f"_{frames}.npz")
    if not given.is_file():
        moma_rt.save_motion(make_input(*case, frames, cache)[0], given)
    env = dict(os.environ, MOMA_BENCH_CODE=str(code), PYTHONPATH=str(code), MOMA_DATA=str(data_dir()))
    job = json.dumps(dict(case=list(case), frames=frames, methods=methods, options=options, given=str(given)))
    done = subprocess.run([sys.executable, __file__, "--worker", job], env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"old solver worker failed: {done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


HEADER = ("| target (faces) | input (fps) | method | solver | frames | coll./frame before -> after (removed) | "
          "FIE % before -> after | MSE vs source before -> after (change) | jerk ratio | foot-skate ratio | "
          "ms/frame mean, median | wall ms/frame | CPU ms/frame | GFLOP/s | new/old ms (CPU) | iters | det. | "
          "kept c/i | load |")
RULE = "|" + "---|" * 19


def format_row(r, old=None) -> str:
    src = "n/a"
    if r["mse_src_before"] is not None and r["mse_src_after"] is not None:
        src = f"{r['mse_src_before']:.2e} -> {r['mse_src_after']:.2e} ({r['mse_src_change']:+.1f}%)"
    ratio = f"{r['ms_per_frame'] / old['ms_per_frame']:.2f}" if old and old["ms_per_frame"] > 0 else ""
    if ratio and r.get("cpu_ms") and old.get("cpu_ms"):
        ratio += f" ({r['cpu_ms'] / old['cpu_ms']:.2f})"
    return (f"| {r['target']} ({r['faces']}) | {r['input']} ({r['fps']}) | {r['method']} | {r['solver']} | "
            f"{r['frames']} | {r['collisions_before']:.1f} -> {r['collisions_after']:.1f} ({r['removed']:.0f}%) | "
            f"{r['fie_before']:.3f} -> {r['fie_after']:.3f} | {src} | {r['jerk']:.2f} | {r['skate']:.2f} | "
            f"{r['ms_per_frame']:.1f}, {r['ms_median']:.1f} | {r['wall_ms']:.1f} | {r.get('cpu_ms', float('nan')):.1f} | "
            f"{r['gflops']:.1f} | {ratio} | "
            f"{r['iterations']:.1f} | {r['detections']:.2f} | {r['kept']} | {r['load']:.1f} |")


def lambda_sweep(lams, frames, cache, options, methods=("face", "vertex")):
    target, source, clip = SWEEP_CASE
    character = load(target, cache)
    motion, src, label = make_input(target, source, clip, frames, cache)
    model, variable = product_model(character, cache)
    points = []
    for method in methods:
        for lam in lams:
            out, rep = optimize_collisions(motion, character, method=method, model=model, lam=lam,
                                           variable_joints=variable, **options)
            s = rep.summary()
            p = dict(method=method, lam=lam, fie_before=s["fie_before"], fie_after=s["fie_after"],
                     mse_vs_input=mse(out, motion, character.height()),
                     mse_src=mse_to_source(out, character, src),
                     ms_per_frame=s["ms_per_frame"])
            points.append(p)
            print(f"sweep {method} lam={lam:.2f}: FIE {p['fie_before']:.3f} -> {p['fie_after']:.3f}, "
                  f"MSE vs input {p['mse_vs_input']:.2e}, ms/frame {p['ms_per_frame']:.1f}", flush=True)
    return dict(case=f"{target} <- {label}", points=points)


def plot(sweep, rows, out_dir: Path) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from moma_rt.evaluation.plots import place_labels

    written = []
    fig, ax = plt.subplots(figsize=(5.5, 4.0))
    labels = []
    for method, marker, side in (("face", "o", 1), ("vertex", "s", -1)):
        pts = [p for p in sweep["points"] if p["method"] == method]
        if not pts:
            continue
        ax.plot([p["fie_after"] for p in pts], [p["mse_vs_input"] for p in pts], marker=marker, label=method)
        labels += [((p["fie_after"], p["mse_vs_input"]), f"λ={p['lam']:.1f}", f"C{0 if side > 0 else 1}")
                   for p in pts]
    ax.set_xlabel("FIE after (% of faces)")
    ax.set_ylabel("MSE vs input (height-normalised)")
    ax.set_title(f"lambda sweep, {sweep['case']}", fontsize=9)
    ax.legend()
    fig.tight_layout()
    # Each label where it overlaps no other label and no marker (the plot moma-eval draws uses the same).
    place_labels(ax, labels, [xy for xy, _, _ in labels])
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


def _fastest(best, rows):
    """Per row, the run with the lower CPU time (rows of repeated runs of the same cases)."""
    if best is None:
        return rows
    return [b if r is None or (b is not None and b["cpu_ms"] <= r["cpu_ms"]) else r for b, r in zip(best, rows)]


def _settings_spec(spec: str) -> dict:
    """``--also`` NAME=VALUE[,NAME=VALUE]: JSON values, Python's True / False / None accepted too."""
    out = {}
    for item in spec.split(","):
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise SystemExit(f"--also {spec!r}: {item!r} is not NAME=VALUE")
        value = {"True": "true", "False": "false", "None": "null"}.get(value, value)
        try:
            out[name] = json.loads(value)
        except json.JSONDecodeError:
            raise SystemExit(f"--also {spec!r}: the value of {name} ({value!r}) is not a number, true, false "
                             "or null") from None
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="five cases, 12 frames, a 4-point sweep")
    ap.add_argument("--lams", default=None, help="comma-separated lambdas of the sweep")
    ap.add_argument("--frames", type=int, default=None, help="frames per case at 30 fps (default 60, quick 12)")
    ap.add_argument("--out", type=Path, default=None, help="write collision_results.md/.json and PNGs here")
    ap.add_argument("--no-sweep", action="store_true")
    ap.add_argument("--sweep-methods", default="face,vertex")
    ap.add_argument("--methods", default="face")
    ap.add_argument("--cases", default=None, help="comma-separated case numbers (0-based) of CASES")
    ap.add_argument("--low-lambda", type=float, default=None, help="also run the face method at this lambda")
    ap.add_argument("--no-old", action="store_true", help="skip the old per-frame solver")
    ap.add_argument("--per-frame", action="store_true",
                    help="also run the current solver with temporal=False (its per-frame mode)")
    ap.add_argument("--also", action="append", default=[], metavar="NAME=VALUE[,NAME=VALUE]",
                    help="also run the current solver with these settings (a row each; repeatable)")
    ap.add_argument("--old-ref", default=OLD_SOLVER_REF, help="git commit of the old solver")
    ap.add_argument("--repeats", type=int, default=1,
                    help="run every row this many times, the new and the old solver in turn, and keep each "
                         "one's fastest run (these machines are noisy; the numbers other than times are the same)")
    ap.add_argument("--detect", action="store_true", help="only compare detection algorithms")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        job = json.loads(args.worker)
        rows = run_case(*job["case"], job["frames"], job["methods"], {}, job["options"], solver="old",
                        given=job.get("given"))
        print(json.dumps(rows))
        return 0
    if not (data_dir() / "characters").is_dir():
        print(f"no real data at {data_dir()} (set MOMA_DATA)", file=sys.stderr)
        return 2
    frames = args.frames or (12 if args.quick else 60)
    cases = QUICK_CASES if args.quick else CASES
    if args.cases:
        cases = [CASES[int(i)] for i in args.cases.split(",")]
    methods = args.methods.split(",")
    cache: dict = {}
    options: dict = {}
    print(f"load average at start: {os.getloadavg()}; cores: {os.cpu_count()}; "
          f"numpy fp32 matmul {matmul_gflops():.0f} GFLOP/s")
    if args.detect:
        for r in compare_detection():
            print(json.dumps({k: (round(v, 2) if isinstance(v, float) else v) for k, v in r.items()}))
        print(f"load average at end: {os.getloadavg()}")
        return 0
    code = None if args.no_old else old_checkout(args.old_ref)
    print(HEADER)
    print(RULE)
    rows, lines = [], []
    start = time.perf_counter()
    variants = [(options, "", True)]
    if args.low_lambda is not None:
        variants.append((dict(options, lam=args.low_lambda), f", lam {args.low_lambda:g}", True))
    if args.per_frame:
        variants.append((dict(options, temporal=False), ", per-frame", False))
    for spec in args.also:
        variants.append((dict(options, **_settings_spec(spec)), f", {spec}", False))
    for case in cases:
        for opts, suffix, with_old in variants:
            new = old = None
            for _ in range(max(1, args.repeats)):
                new = _fastest(new, run_case(*case, frames, methods, cache, opts))
                old = _fastest(old, run_old_case(code, case, frames, methods, opts, cache) if code is not None and with_old
                               else [None] * len(new))
            for n, o in zip(new, old):
                for r in (n, o):
                    if r is None:
                        continue
                    r["method"] += suffix
                    rows.append(r)
                    lines.append(format_row(r, o if r is n else None))
                    print(lines[-1], flush=True)
    sweep = None
    if not args.no_sweep:
        lams = (0.3, 0.5, 0.7, 0.9) if args.quick else (0.1, 0.3, 0.5, 0.7, 0.9)
        if args.lams:
            lams = tuple(float(v) for v in args.lams.split(","))
        sweep = lambda_sweep(lams, frames, cache, options, methods=args.sweep_methods.split(","))
    print(f"total {time.perf_counter() - start:.1f} s; load average at end: {os.getloadavg()}; "
          f"numpy fp32 matmul {matmul_gflops():.0f} GFLOP/s")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        table = "\n".join([HEADER, RULE] + lines) + "\n"
        (args.out / "collision_results.md").write_text(table, encoding="utf-8")
        (args.out / "collision_results.json").write_text(json.dumps(dict(rows=rows, sweep=sweep), indent=1),
                                                         encoding="utf-8")
        if sweep is not None:
            for p in plot(sweep, rows, args.out):
                print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
