"""``moma-retarget``: retarget clips onto a character from the command line, one clip or a build farm's worth.

    moma-retarget --demo                                   # the generated demo, default model, no data needed
    moma-retarget walk.bvh --target hero.glb --out out/
    moma-retarget clips/ --target hero.glb --out out/ --jobs 2 --shard 0/4 --report report.json
    moma-retarget --manifest jobs.jsonl --out out/ --engine ray --address auto --report report.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..errors import MomaError
from ..io.atomic import write_text_atomic
from .batch import ENGINES, FORMATS, BatchSettings, check_writable_file, run_batch, write_report

DEMO_REMOVED = ("Spine1", "LeftHandIndex1", "LeftHandIndex2", "RightHandIndex1", "RightHandIndex2",
                "LeftToeBase", "LeftToe_End", "RightToeBase", "RightToe_End", "HeadTop_End")


def _shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"shard must look like I/N, got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"shard {text!r}: need 0 <= I < N")
    return i, n


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"need a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"need at least 1, got {v}")
    return v


def _lambda(text: str) -> float:
    v = float(text)
    if not 0.0 < v < 1.0:
        raise argparse.ArgumentTypeError("lambda must lie in (0, 1)")
    return v


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="moma-retarget", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="Files above the reader limits (frames, seconds, joints, bytes, JSON nesting) fail\n"
                                       "with a message naming the limit; raise them with MOMA_MAX_FRAMES, MOMA_MAX_DURATION,\n"
                                       "MOMA_MAX_JOINTS, MOMA_MAX_FRAME_JOINTS, MOMA_MAX_BYTES, MOMA_MAX_JSON_DEPTH\n"
                                       "(see docs/build_farm.md).")
    p.add_argument("sources", nargs="*", help="motion files, folders or globs (BVH, GLB/glTF, NPZ, DeepMimic)")
    p.add_argument("--target", help="target character (skinned GLB/glTF, or a BVH skeleton)")
    p.add_argument("--out", default=None, help="output folder (default: out/, or moma_demo/ with --demo)")
    p.add_argument("--format", choices=FORMATS, default="glb",
                   help="output format (default glb; fbx needs Blender, see docs/fbx.md)")
    p.add_argument("--model", default=None, help="exported .onnx model (default: the bundled model)")
    p.add_argument("--method", choices=("moma", "copy"), default="moma", help="network or copy baseline")
    p.add_argument("--no-optimize", action="store_true", help="skip the collision optimizer")
    p.add_argument("--lambda", dest="lam", type=_lambda, default=0.7, help="collision weight in (0,1), default 0.7")
    p.add_argument("--mirror", action="store_true",
                   help="test-time mirroring: the network also runs mirrored and the two are averaged "
                        "(1-3%% lower error on missing joints, twice the network's time)")
    p.add_argument("--jobs", type=int, default=1, help="worker processes of the local engine (default 1)")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime threads per worker (default cores/jobs)")
    p.add_argument("--shard", type=_shard, default=(0, 1), help="take shard I of N (stable, disjoint): I/N")
    p.add_argument("--manifest", default=None, help="JSON lines, one job per line: source, target, optional out, "
                                                    "clip, mapping, format, options (see docs/build_farm.md)")
    p.add_argument("--engine", choices=ENGINES, default="local",
                   help="local worker processes (default) or Ray actors (pip install \"moma-rt[ray]\")")
    p.add_argument("--address", default=None, help="Ray cluster: auto, HOST:6379 or ray://HOST:10001 "
                                                   "(default: a local cluster on this machine)")
    p.add_argument("--workers", type=_positive, default=None,
                   help="Ray actors (default: the cluster's CPUs / --threads)")
    p.add_argument("--report", default=None, help="write the JSON report here")
    p.add_argument("--mapping", default=None, help="target joint-to-slot override (JSON or TOML)")
    p.add_argument("--force", action="store_true", help="redo clips whose outputs are up to date")
    p.add_argument("--demo", action="store_true", help="run on the generated demo character and clip")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def run_demo(args) -> int:
    """Generate the demo character and a walk on a poorer skeleton, and retarget with the default model."""
    from ..demo import demo_character, demo_motion
    from ..io import save_motion
    from ..motion import remove_joints
    from .retargeter import Retargeter

    if args.format == "fbx":
        from ..io.blender import find_blender
        find_blender()  # no Blender: say so before any work
    out = Path(args.out or "moma_demo")
    character = demo_character()
    source = remove_joints(demo_motion(), DEMO_REMOVED)
    out.mkdir(parents=True, exist_ok=True)
    save_motion(source, out / "demo_source.bvh")
    result = Retargeter(args.model, threads=args.threads, mirror=args.mirror).retarget(
        source, character, optimize=not args.no_optimize, lam=args.lam, method=args.method)
    written = result.save(out / f"demo_retargeted.{args.format}")
    write_text_atomic(out / "demo_report.json", json.dumps(result.report, indent=1, default=str))
    rep = result.report
    print(f"source: generated walk, {rep['frames']} frames, {len(source.skeleton.names)} joints "
          f"(without {', '.join(DEMO_REMOVED[:3])}, ...) -> {out / 'demo_source.bvh'}")
    print(f"target: generated character, {character.num_faces} triangles, {character.skeleton.num_joints} joints")
    print(f"method: {rep['method']}" + (f" ({rep['model']})" if "model" in rep else ""))
    if isinstance(rep.get("optimizer"), dict):
        o = rep["optimizer"]
        print(f"collisions: FIE {o['fie_before']:.2f}% -> {o['fie_after']:.2f}% "
              f"({o['collisions_before']:.1f} -> {o['collisions_after']:.1f} pairs per frame, "
              f"{o['ms_per_frame']:.1f} ms per frame)")
        if o.get("source_mse_change") is not None:
            print(f"motion: MSE against the source {o['source_mse_change']:+.1f}% (budget "
                  f"+{100 * o['source_budget']:g}%), penalty unit "
                  f"{o['penalty_scale']:g} of {', '.join(f'{u:g}' for u in o['units_tried'])} tried"
                  + (f", correction {o['source_capped']}" if o.get("source_capped") else ""))
    print("seconds: " + ", ".join(f"{k} {v:.3f}" for k, v in rep["seconds"].items()))
    print(f"wrote {written} and {out / 'demo_report.json'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        if args.demo:
            return run_demo(args)
        if args.manifest is None and (not args.sources or not args.target):
            print("moma-retarget: give SOURCES and --target, or --manifest (or --demo); see --help", file=sys.stderr)
            return 2
        if args.sources and not args.target:
            print("moma-retarget: SOURCES need --target (a manifest's lines may name their own)", file=sys.stderr)
            return 2
        if (args.address or args.workers) and args.engine != "ray":
            print("moma-retarget: --address and --workers are for --engine ray (the local engine takes --jobs)",
                  file=sys.stderr)
            return 2
        if args.target and not Path(args.target).is_file():
            print(f"moma-retarget: {args.target}: target character not found", file=sys.stderr)
            return 2
        if args.report:
            check_writable_file(args.report)  # before any work: a lost report after hours of compute is worse
        settings = BatchSettings(target=args.target, out=args.out or "out", format=args.format, model=args.model,
                                 optimize=not args.no_optimize, lam=args.lam, method=args.method,
                                 mapping=args.mapping, jobs=max(1, args.jobs), threads=args.threads,
                                 force=args.force, mirror=args.mirror)
        report = run_batch(args.sources, settings, args.shard, progress=not args.quiet, manifest=args.manifest,
                           engine=args.engine, address=args.address, workers=args.workers)
    except MomaError as exc:
        print(f"moma-retarget: {exc}", file=sys.stderr)
        return 1
    if args.report:
        try:
            write_report(report, args.report)
        except OSError as exc:
            print(f"moma-retarget: {args.report}: cannot write the report: {exc.strerror or exc}", file=sys.stderr)
            return 1
    n_ok, n_skip, n_bad = len(report.done), len(report.skipped), len(report.failed)
    print(f"{n_ok} retargeted, {n_skip} up to date, {n_bad} failed, {report.seconds:.1f} s"
          + (f", {len(report.retried)} retried after a worker died" if report.retried else "")
          + (f"; report: {args.report}" if args.report else ""))
    for f in report.failed:
        print(f"  failed: {f['error']}" if f["error"].startswith(f["source"]) else
              f"  failed: {f['source']}: {f['error']}", file=sys.stderr)
    if not report.done and not report.skipped and not report.failed:
        print("moma-retarget: no inputs matched", file=sys.stderr)
        return 2
    return 1 if n_bad else 0


if __name__ == "__main__":
    sys.exit(main())
