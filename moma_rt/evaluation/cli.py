"""``moma-eval``: the paper's tables on real data, side by side with the baselines, with pictures.

    moma-eval --model models/moma_default.onnx --out eval_out/            # the held-out split, all protocols
    moma-eval --model tiny.onnx --quick --out /tmp/eval                     # the CI smoke subset
    moma-eval --clips 'motions/bandai-1/data/*_happy_001.bvh' --characters characters/misc/girl.glb

Prints the Markdown tables and writes ``results.json``, ``tables.md`` and the plots (``lambda_tradeoff.png``,
``collisions_per_frame.png``, ``contact_sheet.png``) into ``--out``. Definitions: docs/evaluation.md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from ..errors import MomaError
from ..io.atomic import write_text_atomic
from ..paths import REPO_ROOT, data_dir
from .protocols import EvalContext, EvalPlan, run_all
from .selection import DEFAULT_PLAN, QUICK_PLAN, HeldOutSplit, resolve_characters, resolve_clips
from .tables import all_tables

PROTOCOLS = ("p1", "p2", "p3", "p4")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="moma-eval", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=None, help="data folder laid out like ../shared/data (default: $MOMA_DATA)")
    p.add_argument("--model", default=None, help="exported .onnx model (default: the bundled model)")
    p.add_argument("--checkpoint", default=None,
                   help="the model's torch checkpoint for the torch eager speed row (default: beside the model)")
    p.add_argument("--characters", nargs="+", default=None,
                   help="P3 targets: keys or globs relative to --data, or paths (default: the written-down plan)")
    p.add_argument("--clips", nargs="+", default=None,
                   help="source clips for every protocol: keys (path or path#clip), globs or paths "
                        "(default: the written-down plan on the held-out split)")
    p.add_argument("--out", default=None, help="folder for results.json, tables.md and the plots")
    p.add_argument("--quick", action="store_true", help="a small subset that runs in a few minutes (CI)")
    p.add_argument("--protocols", nargs="+", choices=PROTOCOLS, default=list(PROTOCOLS), help="which to run")
    p.add_argument("--frames", type=int, default=None, help="frames per clip for every protocol (override)")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime threads (default: all cores)")
    p.add_argument("--seed", type=int, default=0, help="seed of the P2 masks (default 0)")
    p.add_argument("--no-plots", action="store_true", help="tables and JSON only (no matplotlib needed)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    return p


def build_plan(args, data: Path, split: HeldOutSplit, unmatched: list[str] | None = None) -> EvalPlan:
    """The written-down plan (or --quick's), with --clips / --characters / --frames applied. Split patterns
    that match no clip in ``data`` are appended to ``unmatched``."""
    base = dict(QUICK_PLAN if args.quick else DEFAULT_PLAN)
    unmatched = [] if unmatched is None else unmatched
    if args.clips:
        clips = resolve_clips(args.clips, data)
        p1 = p2 = p3 = clips  # P1 takes the clips with fingers among them (run_p1 skips the others)
    else:
        p1 = resolve_clips(base["p1_clips"], data)
        p2 = resolve_clips(base["p2_clips"], data) if base["p2_clips"] else \
            resolve_clips(split.clip_patterns(), data, unmatched)
        p3 = resolve_clips(base["p3_clips"], data)
    characters = resolve_characters(args.characters or base["p3_characters"], data)
    frames = {k: (args.frames if args.frames else base[k]) for k in ("p1_frames", "p2_frames", "p3_frames")}
    return EvalPlan(p1, p2, p3, characters, lambdas=list(base["lambdas"]), lambda_methods=list(base["lambda_methods"]),
                    speed_frames=base["speed_frames"], speed_repeats=base["speed_repeats"],
                    focus_pair=tuple(base["focus_pair"]), **frames)


def _git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=5)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items() if not k.startswith("_")}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def write_plots(results: dict, out: Path) -> list[str]:
    """The lambda trade-off, the per-frame collision plot and a contact sheet of the P3 pair they use."""
    from ..preview import render_contact_sheet
    from .plots import collision_plot, lambda_plot

    written = []
    p3 = results.get("p3") or {}
    sweep = p3.get("lambda_sweep")
    if sweep and sweep.get("points"):
        written.append(str(lambda_plot(sweep, out / "lambda_tradeoff.png")))
    keep = p3.get("_keep")
    if keep:
        pair = f"{keep['pair']['source']} -> {keep['pair']['target']}"
        series = {k: keep["counts"][k] for k in ("MoMa (no opt)", "MoMa + face opt", "MoMa + vertex opt")}
        written.append(str(collision_plot(series, f"colliding face pairs per frame: {pair}",
                                          out / "collisions_per_frame.png", fps=keep["moma"].fps)))
        info = render_contact_sheet(out / "contact_sheet.png", keep["character"],
                                    {"MoMa, no optimizer": keep["moma"],
                                     "MoMa + face optimizer": keep["outs"]["MoMa + face opt"]},
                                    source=keep["source"], frames=4,
                                    collision_model=None, title=pair)
        written.append(info["path"])
    return written


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    data = Path(args.data).expanduser().resolve() if args.data else data_dir()
    log = None if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    try:
        if not args.no_plots:
            from ..figures import pyplot
            pyplot()  # fail now, not after the protocols, when matplotlib is missing
        if not data.is_dir():
            raise MomaError("data folder not found (set MOMA_DATA or pass --data)", path=data)
        split = HeldOutSplit.load()
        unmatched: list[str] = []
        plan = build_plan(args, data, split, unmatched)
        ctx = EvalContext(data=data, model=Path(args.model) if args.model else None, threads=args.threads,
                          seed=args.seed, log=log)
        results = run_all(plan, ctx, tuple(args.protocols), Path(args.checkpoint) if args.checkpoint else None)
        results.update({"data": str(data), "split": f"{split.path} (version {split.version})",
                        "plan": plan.describe(), "split_patterns_unmatched": unmatched, "quick": args.quick,
                        "commit": _git_commit(), "date": time.strftime("%Y-%m-%d %H:%M:%S"),
                        "command": "moma-eval " + " ".join(argv if argv is not None else sys.argv[1:])})
        text = all_tables(results)
        print(text)
        if args.out:
            out = Path(args.out)
            out.mkdir(parents=True, exist_ok=True)
            plots = [] if args.no_plots else write_plots(results, out)
            results["plots"] = plots
            write_text_atomic(out / "tables.md", text + "\n")
            write_text_atomic(out / "results.json", json.dumps(_jsonable(results), indent=1))
            if log:
                log(f"wrote {out / 'results.json'}, {out / 'tables.md'}" + (f" and {len(plots)} pictures" if plots else ""))
    except MomaError as exc:
        print(f"moma-eval: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
