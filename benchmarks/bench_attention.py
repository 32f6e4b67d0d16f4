"""Full against factorized attention, side by side: validation error at an equal training budget, and
inference time per window on onnxruntime.

    python benchmarks/bench_attention.py --minutes 12 --window 16 --out runs/attention

Both variants train from the same seed, data and configuration (models/train_config.json, with the window
and budget given here: full attention over W x S tokens is too slow to train at the shipped window on two
cores), each for the same compute budget. Then each is exported and timed with onnxruntime on the same
held-out windows, interleaved. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--minutes", type=float, default=12.0, help="compute budget per variant")
    p.add_argument("--window", type=int, default=16)
    p.add_argument("--out", default="runs/attention")
    p.add_argument("--repeats", type=int, default=7)
    args = p.parse_args()

    import onnxruntime as ort
    import torch

    from moma_rt.export.batches import MaskConfig, Sampler
    from moma_rt.export.onnx import export_onnx
    from moma_rt.export.train import TrainConfig, load_checkpoint, losses, to_torch, train, prepare_dataset
    from moma_rt.paths import data_dir

    out = Path(args.out)
    rows = {}
    for mode in ("factorized", "full"):
        cfg = TrainConfig.load(ROOT / "models" / "train_config.json")
        cfg.model.attention = mode
        cfg.model.window = args.window
        cfg.max_minutes = args.minutes
        cfg.validate_every = 100
        run = out / mode
        t = time.time()
        ckpt = train(cfg, run, data_dir(), log=lambda *a: print(f"[{mode}]", *a, flush=True))
        wall = time.time() - t
        ck = torch.load(ckpt, map_location="cpu", weights_only=False)
        rows[mode] = {"steps": ck["step"], "budget_minutes": ck["train_seconds"] / 60, "wall_minutes": wall / 60,
                      "checkpoint": str(ckpt)}
    # The same held-out windows for both: validation loss, masked-slot error, and speed.
    cfg = TrainConfig.load(ROOT / "models" / "train_config.json")
    cfg.model.window = args.window
    ds = prepare_dataset(cfg, data_dir(), out / "factorized" / "cache", lambda *a: None)
    sampler = Sampler(ds, args.window, MaskConfig(), True, None, 777)
    batches = [sampler.sample(16) for _ in range(16)]
    for mode, row in rows.items():
        model, _ = load_checkpoint(row["checkpoint"])
        acc = {}
        with torch.no_grad():
            for b in batches:
                tb = to_torch(b)
                pred = model(tb["rotations"], tb["source_mask"], tb["target_static"])
                for k, v in losses(pred, tb, cfg.rotation_weight).items():
                    acc[k] = acc.get(k, 0.0) + float(v) / len(batches)
        row.update({f"validation_{k}": v for k, v in acc.items()})
        onnx_path = out / f"{mode}.onnx"
        export_onnx(row["checkpoint"], onnx_path, log=lambda *a: None)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 2
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        row["session"] = ort.InferenceSession(str(onnx_path), opts, providers=["CPUExecutionProvider"])
    feeds = [{"rotations": b.rotations, "source_mask": b.source_mask, "target_static": b.target_static} for b in batches[:4]]
    times = {m: [] for m in rows}
    for _ in range(args.repeats):
        for mode, row in rows.items():
            t = time.perf_counter()
            for f in feeds:
                row["session"].run(None, f)
            times[mode].append((time.perf_counter() - t) / sum(f["rotations"].shape[0] for f in feeds))
    for mode, row in rows.items():
        row["ms_per_window"] = 1000 * statistics.median(times[mode])
        del row["session"]
    print(f"\nload average {os.getloadavg()}; window {args.window}, budget {args.minutes} min each\n")
    print("| attention | steps | validation position MSE | validation rotation | ms per window (ORT, 2 threads) |")
    print("|---|---|---|---|---|")
    for mode, row in rows.items():
        print(f"| {mode} | {row['steps']} | {row['validation_position']:.5f} | {row['validation_rotation']:.5f} | "
              f"{row['ms_per_window']:.2f} |")
    f, u = rows["factorized"], rows["full"]
    print(f"\nfull / factorized: {u['ms_per_window'] / f['ms_per_window']:.1f}x the time per window")
    (out / "results.json").write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
