"""Network-stage throughput: onnxruntime against torch eager on the same weights, measured side by side.

    python benchmarks/bench_network.py [--quick] [--model M.onnx] [--checkpoint C.pt] [--threads N]

The network stage is ``moma_rt.runtime.network.predict_slot_rotations``: the clip cut into windows of the
model's W frames (half overlap), batched, run, cross-faded. Both backends go through that very function on
the same windows and batch size; only the ``run`` call differs. Repeats are interleaved (ORT, torch, ORT,
...) and the median is reported, because the machine may be busy (the load average is printed with every
section). Also: per-call latency at batch 1 and 16, onnxruntime session options (graph optimisation level,
intra-op threads, spinning), and whether onnxruntime's transformer optimizer fuses anything in this graph.

Clip: the longest Bandai clip (dataset-1_dance-short_normal_001, 1901 frames at 30 fps), target Xbot.
Torch runs only with a checkpoint: ``--checkpoint``, else ``M.pt`` or ``best.pt`` beside the model.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
import warnings
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from moma_rt import load_character, load_motion  # noqa: E402
from moma_rt.canonical import canonical_rig  # noqa: E402
from moma_rt.features import WindowPlan, network_input  # noqa: E402
from moma_rt.paths import data_dir  # noqa: E402
from moma_rt.runtime.network import predict_slot_rotations  # noqa: E402
from moma_rt.runtime.session import ModelSession, default_threads  # noqa: E402
from machine import describe, matmul_gflops  # noqa: E402

CLIP = ("motions", "bandai-1", "data", "dataset-1_dance-short_normal_001.bvh")
TARGET = ("characters", "mixamo", "Xbot.glb")


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} cores"


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def interleaved(fns: dict, repeats: int) -> dict[str, float]:
    """Median seconds of each callable, the callables taking turns within every repeat."""
    for fn in fns.values():  # warm-up
        fn()
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t)
    return {k: statistics.median(v) for k, v in times.items()}


def ort_session(path: Path, threads: int, level: str = "ORT_ENABLE_ALL", spinning: bool = True):
    import onnxruntime as ort
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = getattr(ort.GraphOptimizationLevel, level)
    opts.log_severity_level = 3
    if not spinning:
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


class Backend:
    """What predict_slot_rotations needs of a session: ``info``, ``window`` and ``run``."""

    def __init__(self, info, run):
        self.info, self.window, self.run = info, info.window, run


def ort_backend(info, sess) -> Backend:
    def run(rotations, source_mask, target_static):
        feeds = {"rotations": np.ascontiguousarray(rotations, dtype=np.float32),
                 "source_mask": np.ascontiguousarray(source_mask, dtype=np.float32),
                 "target_static": np.ascontiguousarray(target_static, dtype=np.float32)}
        return sess.run(["rotations_out"], feeds)[0]
    return Backend(info, run)


def torch_backend(info, model, threads: int) -> Backend:
    import torch

    def run(rotations, source_mask, target_static):
        torch.set_num_threads(threads)  # process-wide: set on every call, since variants take turns
        with torch.inference_mode():
            return model(torch.from_numpy(np.ascontiguousarray(rotations, dtype=np.float32)),
                         torch.from_numpy(np.ascontiguousarray(source_mask, dtype=np.float32)),
                         torch.from_numpy(np.ascontiguousarray(target_static, dtype=np.float32))).numpy()
    return Backend(info, run)


def find_checkpoint(model: Path, given: str | None) -> Path | None:
    if given:
        return Path(given)
    for c in (model.with_suffix(".pt"), model.parent / "best.pt"):
        if c.is_file():
            return c
    return None


def op_counts(path: Path) -> Counter:
    import onnx
    return Counter(n.op_type for n in onnx.load(str(path)).graph.node)


def table(rows: list[tuple], header: tuple) -> None:
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
    for r in (header, tuple("-" * w for w in widths), *rows):
        print("  " + "  ".join(str(x).rjust(w) if i else str(x).ljust(w) for i, (x, w) in enumerate(zip(r, widths))))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=str(ROOT / "models" / "moma_default.onnx"))
    p.add_argument("--checkpoint", default=None, help="torch checkpoint of the same weights")
    p.add_argument("--clip", default=None, help="source clip (default: the longest Bandai clip)")
    p.add_argument("--target", default=None, help="target character (default: Xbot)")
    p.add_argument("--threads", type=int, default=None, help="threads for both backends (default: all cores)")
    p.add_argument("--batch", type=int, default=16, help="windows per call")
    p.add_argument("--quick", action="store_true", help="240 frames, 2 repeats, fewer variants: proves the script works")
    args = p.parse_args(argv)
    warnings.simplefilter("ignore")
    model_path = Path(args.model)
    ckpt = find_checkpoint(model_path, args.checkpoint)
    scratch = tempfile.TemporaryDirectory(prefix="bench_network_")  # removed at exit
    if not model_path.is_file():
        if ckpt is None or not ckpt.is_file():
            print(f"model {model_path} not found (and no --checkpoint to export one from)", file=sys.stderr)
            return 2
        from moma_rt.export.onnx import export_onnx
        model_path = Path(scratch.name) / "model.onnx"
        print(f"model not found: exporting {ckpt} to {model_path}")
        export_onnx(ckpt, model_path, log=lambda *_: None)
    threads = args.threads or default_threads()
    repeats = 2 if args.quick else 9
    calls = 5 if args.quick else 50

    data = data_dir()
    motion = load_motion(args.clip or data.joinpath(*CLIP))
    if args.quick:
        motion = motion.slice(0, 240)
    target = load_character(args.target or data.joinpath(*TARGET))
    session = ModelSession(model_path, threads=threads)
    info = session.info
    at_rate = motion.resample(info.fps)
    src = canonical_rig(motion.skeleton, motion=motion)
    tgt = canonical_rig(target.skeleton)
    slot_rot = src.slot_rotations(at_rate)
    static = tgt.static_token()
    plan = WindowPlan.for_clip(at_rate.num_frames, info.window)
    frames = at_rate.num_frames
    cfg = info.training.get("config", {}).get("model", {})
    print(f"network stage: {motion.name}, {frames} frames at {info.fps:g} fps -> {target.name}; "
          f"{len(plan.starts)} windows of {info.window} (hop {plan.hop}), batch {args.batch}")
    print(f"model {model_path}: attention {info.attention}, d {cfg.get('d_model')}, layers {cfg.get('layers')}, "
          f"heads {cfg.get('heads')}, {len(info.slots.names)} slots")

    import onnxruntime as ort
    backends = {"onnxruntime": ort_backend(info, session.session),
                "onnxruntime no spinning": ort_backend(info, ort_session(model_path, threads, spinning=False))}
    if threads > 1:
        backends["onnxruntime 1 thread"] = ort_backend(info, ort_session(model_path, 1))
    torch_model = None
    if ckpt is not None and ckpt.is_file():
        try:
            import torch
            from moma_rt.export.train import load_checkpoint
            torch.set_num_threads(threads)
            torch_model, _ = load_checkpoint(ckpt)
            backends["torch eager"] = torch_backend(info, torch_model, threads)
            if threads > 1:
                backends["torch eager 1 thread"] = torch_backend(info, torch_model, 1)
            print(f"torch {torch.__version__} eager from {ckpt}, {torch.get_num_threads()} threads; "
                  f"onnxruntime {ort.__version__}, {session.session.get_session_options().intra_op_num_threads} "
                  "intra-op threads")
        except ImportError:
            print("torch is not installed: onnxruntime only")
    else:
        print(f"no checkpoint beside {model_path} (pass --checkpoint C.pt): onnxruntime only, no torch comparison")

    # ---- throughput, interleaved ----
    peak = matmul_gflops()
    print(f"\n[throughput] {load()}")
    print(f"  {describe(peak)}")
    flops = info.flops_per_frame
    if flops is None and torch_model is not None:
        from moma_rt.export.onnx import flops_per_frame
        flops = flops_per_frame(torch_model, info.slots)
    print(f"  network: {flops / 1e6:.1f} MFLOP per output frame at window {info.window}, hop {plan.hop}"
          if flops else "  network: the model records no flops_per_frame (re-export it)")

    def stage(backend):
        return lambda: predict_slot_rotations(backend, slot_rot, src.present, static, keep_observed=False,
                                              batch_size=args.batch)
    outs = {k: stage(b)() for k, b in backends.items()}
    med = interleaved({k: stage(b) for k, b in backends.items()}, repeats)
    window_frames = len(plan.starts) * plan.length
    def share(k):
        if not flops:
            return ("n/a", "n/a")
        achieved = flops * frames / med[k] / 1e9
        return (f"{achieved:.1f}", f"{100 * achieved / peak:.0f}%")
    rows = [(k, f"{med[k] * 1e3:.1f}", f"{frames / med[k]:.0f}", f"{window_frames / med[k]:.0f}", *share(k))
            for k in med]
    table(rows, ("backend", "ms / clip", "clip frames/s", "window frames/s", "GFLOP/s", "of matmul"))
    if "torch eager" in med:
        print(f"  ratio onnxruntime / torch (frames/s), {threads} threads: {med['torch eager'] / med['onnxruntime']:.2f}x "
              f"(onnxruntime without spinning {med['torch eager'] / med['onnxruntime no spinning']:.2f}x)"
              + (f"; 1 thread: {med['torch eager 1 thread'] / med['onnxruntime 1 thread']:.2f}x" if threads > 1 else ""))
        print(f"  outputs differ by at most {np.abs(outs['onnxruntime'] - outs['torch eager']).max():.1e}")

    # ---- latency per call ----
    print(f"\n[latency per call, median of {calls}] {load()}")
    rot, mask, _ = network_input(slot_rot, src.present, info.slots.index("hips"))
    rows = []
    for b in (1, 16):
        idx = plan.starts[np.arange(b) % len(plan.starts)][:, None] + np.arange(plan.length)[None]
        feeds = (rot[idx], mask[idx], np.broadcast_to(static.astype(np.float32), (b,) + static.shape))
        for k, backend in backends.items():
            backend.run(*feeds)
            t = median_time(lambda: backend.run(*feeds), calls)
            rows.append((k, b, f"{t * 1e3:.2f}", f"{t * 1e3 / b:.2f}", f"{b * plan.length / t:.0f}"))
    table(rows, ("backend", "batch", "ms / call", "ms / window", "window frames/s"))

    # ---- onnxruntime session options ----
    print(f"\n[onnxruntime session options, network stage] {load()}")
    variants = {}
    levels = ("ORT_ENABLE_ALL", "ORT_DISABLE_ALL") if args.quick else \
        ("ORT_ENABLE_ALL", "ORT_ENABLE_EXTENDED", "ORT_ENABLE_BASIC", "ORT_DISABLE_ALL")
    for level in levels:
        for n in sorted({1, threads}):
            variants[f"{level} threads {n}"] = ort_session(model_path, n, level)
    variants[f"ORT_ENABLE_ALL threads {threads} no spinning"] = ort_session(model_path, threads, spinning=False)
    med = interleaved({k: stage(ort_backend(info, s)) for k, s in variants.items()}, repeats)
    base = med[f"ORT_ENABLE_ALL threads {threads}"]
    table([(k, f"{v * 1e3:.1f}", f"{frames / v:.0f}", f"{base / v:.2f}") for k, v in med.items()],
          ("options", "ms / clip", "clip frames/s", "vs ALL"))

    # ---- transformer optimizer ----
    print(f"\n[onnxruntime.transformers optimizer] {load()}")
    try:
        import logging
        logging.getLogger("onnxruntime.transformers").setLevel(logging.ERROR)
        from onnxruntime.transformers import optimizer as tx
        before = op_counts(model_path)
        tmp = Path(scratch.name) / "optimized.onnx"
        opt = tx.optimize_model(str(model_path), model_type="bert", num_heads=int(cfg.get("heads") or 0),
                                hidden_size=int(cfg.get("d_model") or 0), opt_level=1)
        opt.save_model_to_file(str(tmp))
        after = op_counts(tmp)
        fused = dict(after - before)
        print(f"  nodes in the file {sum(before.values())} -> {sum(after.values())}; op types added: {fused or 'none'}")
        kinds = ("Attention", "MultiHeadAttention", "SkipLayerNormalization", "LayerNormalization", "BiasGelu",
                 "FastGelu")
        print("  fused kernels after: " + ", ".join(f"{k} {after.get(k, 0)}" for k in kinds))
        sess = ort_session(tmp, threads)
        got = stage(ort_backend(info, sess))()
        diff = float(np.abs(got - outs["onnxruntime"]).max())
        med = interleaved({"plain": stage(ort_backend(info, session.session)),
                           "transformer-optimized": stage(ort_backend(info, sess))}, repeats)
        print(f"  max |difference| {diff:.1e}; plain {frames / med['plain']:.0f} frames/s, optimized "
              f"{frames / med['transformer-optimized']:.0f} frames/s "
              f"({med['plain'] / med['transformer-optimized']:.2f}x)")
        if not after.get("Attention") and not after.get("MultiHeadAttention"):
            print("  no attention fused: the factorized attention is not a pattern the optimizer knows; what it "
                  "fuses, ORT_ENABLE_ALL already fuses at load")
    except Exception as exc:  # the optimizer is an experiment: report, do not fail the benchmark
        print(f"  not applicable: {type(exc).__name__}: {str(exc).splitlines()[0][:200]}")
    print(f"\ndone; {load()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
