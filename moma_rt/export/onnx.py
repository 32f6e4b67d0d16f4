"""ONNX export with a parity check, and the ``moma-export-onnx`` CLI.

    moma-export-onnx runs/default/best.pt -o models/moma_default.onnx

The file follows ``moma_rt.contract``: inputs ``rotations``, ``source_mask``, ``target_static``, output
``rotations_out``, B dynamic, W dynamic up to the window, and the metadata the runtime reads. Before
anything is written, onnxruntime's output is compared with torch's on real windows (held-out clips of the
data folder); a difference above the tolerance (1e-4) writes nothing and exits non-zero.
"""

from __future__ import annotations

import argparse
import warnings
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from ..contract import (CONTRACT_VERSION, INPUT_NAMES, INPUT_ROTATIONS, INPUT_SOURCE_MASK, INPUT_TARGET_STATIC,
                        OUTPUT_ROTATIONS, ModelInfo)
from ..errors import ModelError, MomaError
from ..io.atomic import atomic_path
from ..paths import data_dir, has_data
from ..slots import SlotSet
from .train import load_checkpoint

TOLERANCE = 1e-4

LICENCES = {
    "bandai": "CC BY-NC 4.0, (c) 2022 Bandai Namco Research Inc. (non-commercial)",
    "reactidle": "MIT, (c) 2025 RSAIT",
    "cmu": "CMU Graphics Lab Motion Capture Database (free for research; not resold as data)",
    "deepmimic": "MIT, (c) 2018 Xue Bin Peng",
    "creatures": "Truebones free pack via GANimator (no explicit licence; research and tests only)",
    "gltf": "Mixamo characters (Adobe/Mixamo terms), Quaternius (CC0), Khronos Fox (CC0 + CC BY 4.0), "
            "Cesium (CC BY 4.0), girl/greenman (CC0)",
}


class ParityError(ModelError):
    """onnxruntime and torch disagree on the exported model."""


def parity_windows(window: int, slots: SlotSet, count: int = 16, seed: int = 0,
                   data: Path | None = None, mean_local: np.ndarray | None = None,
                   fill: bool = False, coupling=None) -> tuple[dict[str, np.ndarray], str]:
    """Inputs for the parity check: real held-out windows when the data folder exists, else synthetic.
    ``fill``: unobserved tokens carry the heuristic fill (contract 2), as the runtime gives them.

    Returns the feed dict and a word saying which ("real" or "synthetic").
    """
    rng = np.random.default_rng(seed)
    if data is not None or has_data():
        from .batches import MaskConfig, Sampler
        from .data import build_dataset
        ds = build_dataset(data or data_dir(), limit_per_group=3, log=lambda *_: None)
        if ds.held_out_clips():
            b = Sampler(ds, window, MaskConfig(), True, None, seed, fill, mean_local, coupling).sample(count)
            return {INPUT_ROTATIONS: b.rotations, INPUT_SOURCE_MASK: b.source_mask,
                    INPUT_TARGET_STATIC: b.target_static}, "real"
    q = rng.normal(size=(count, window, slots.num_slots, 4)).astype(np.float32)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    mask = (rng.random((count, window, slots.num_slots)) > 0.3).astype(np.float32)
    static = np.concatenate([rng.normal(scale=0.1, size=(count, slots.num_slots, 3)),
                             np.ones((count, slots.num_slots, 1))], axis=-1).astype(np.float32)
    rotations = q if fill else q * mask[..., None]
    return {INPUT_ROTATIONS: rotations, INPUT_SOURCE_MASK: mask, INPUT_TARGET_STATIC: static}, "synthetic"


def flops_per_frame(model, slots: SlotSet, hop: int | None = None) -> float:
    """Floating-point operations (2 x multiply-adds, as torch's FLOP counter counts them) of the network per
    output frame at the runtime's window and hop (default: half a window, ``features.WindowPlan``)."""
    from torch.utils.flop_counter import FlopCounterMode

    w = model.cfg.window
    hop = hop or max(1, w // 2)
    q = torch.zeros(1, w, slots.num_slots, 4)
    q[..., 0] = 1.0
    feeds = (q, torch.ones(1, w, slots.num_slots), torch.zeros(1, slots.num_slots, 4))
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(*feeds)
    return float(counter.get_total_flops()) / hop


def export_onnx(checkpoint: str | Path, out: str | Path, *, data: Path | None = None, opset: int = 17,
                tolerance: float = TOLERANCE, log=print) -> dict:
    """Export ``checkpoint`` to ``out`` after checking parity; returns a report dict.

    Raises ParityError (and writes nothing) when onnxruntime and torch differ by more than ``tolerance``.
    """
    import onnx
    import onnxruntime as ort

    model, ck = load_checkpoint(checkpoint)
    cfg = model.cfg
    slots = SlotSet.from_json(ck["slots"], "checkpoint slot list")
    training = {"data": ck.get("data_summary", {}), "split": ck.get("split", {}), "steps": ck.get("step"),
                "validation": ck.get("validation"), "train_seconds": ck.get("train_seconds"),
                "config": ck.get("config", {}), "init_from": ck.get("init_from"),
                "licences": {g: LICENCES[g] for g, n in ck.get("data_summary", {}).get("frames_by_group", {}).items()
                             if g in LICENCES and n > 0},
                "non_commercial": "bandai" in ck.get("data_summary", {}).get("frames_by_group", {})}
    residual = bool(getattr(cfg, "residual", False))
    mean_local = None
    if residual:  # a checkpoint without one (made by hand) fills with the rest pose
        mean_local = np.asarray(ck.get("mean_local") or [[1.0, 0.0, 0.0, 0.0]] * slots.num_slots, dtype=np.float64)
    coupling = ck.get("finger_coupling") if residual else None
    deviation = ck.get("rest_deviation") if residual else None
    flops = flops_per_frame(model, slots)
    info = ModelInfo(CONTRACT_VERSION if residual else "1", slots, cfg.window, float(ck["config"].get("fps", 30.0)),
                     cfg.attention, bool(ck.get("keep_observed", True)), training,
                     None if mean_local is None else tuple(map(tuple, mean_local.tolist())), flops,
                     coupling or None, None if deviation is None else tuple(map(tuple, deviation)))
    feeds, kind = parity_windows(cfg.window, slots, data=data, mean_local=mean_local, fill=residual,
                                 coupling=info.coupling())
    example = tuple(torch.from_numpy(feeds[k][:2]) for k in INPUT_NAMES)
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "raw.onnx"
        with warnings.catch_warnings():
            # The TorchScript exporter gives a faster graph than the dynamo one here (docs/design.md).
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.onnx.export(model, example, str(raw), input_names=list(INPUT_NAMES), output_names=[OUTPUT_ROTATIONS],
                              dynamic_axes={INPUT_ROTATIONS: {0: "batch", 1: "window"},
                                            INPUT_SOURCE_MASK: {0: "batch", 1: "window"},
                                            INPUT_TARGET_STATIC: {0: "batch"},
                                            OUTPUT_ROTATIONS: {0: "batch", 1: "window"}},
                              opset_version=opset, dynamo=False)
        proto = onnx.load(str(raw))
        for k, v in info.to_metadata().items():
            entry = proto.metadata_props.add()
            entry.key, entry.value = k, v
        proto.producer_name = "moma-rt"
        onnx.checker.check_model(proto)
        data_bytes = proto.SerializeToString()
    sess = ort.InferenceSession(data_bytes, providers=["CPUExecutionProvider"])
    worst = 0.0
    with torch.no_grad():
        for w in sorted({cfg.window, max(1, cfg.window // 2), 1}):
            sub = {k: v[:, :w] if k != INPUT_TARGET_STATIC else v for k, v in feeds.items()}
            ref = model(*(torch.from_numpy(sub[k]) for k in INPUT_NAMES)).numpy()
            got = sess.run([OUTPUT_ROTATIONS], sub)[0]
            worst = max(worst, float(np.abs(ref - got).max()))
    report = {"max_abs_difference": worst, "parity_inputs": kind, "windows": int(feeds[INPUT_ROTATIONS].shape[0]),
              "tolerance": tolerance, "bytes": len(data_bytes), "parameters": model.num_parameters(),
              "flops_per_frame": flops, "contract": info.contract_version}
    if not worst <= tolerance:
        raise ParityError(f"onnxruntime differs from torch by {worst:.3g} (> {tolerance:g}) on {kind} windows; "
                          "nothing written", path=out)
    with atomic_path(out) as tmp:
        tmp.write_bytes(data_bytes)
    log(f"wrote {out}: {len(data_bytes) / 1e6:.2f} MB, {model.num_parameters()} parameters, "
        f"{flops / 1e6:.1f} MFLOP per frame, parity max |diff| {worst:.2e} on {report['windows']} {kind} windows")
    return report


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="moma-export-onnx", description="Export a moma-train checkpoint to ONNX.")
    p.add_argument("checkpoint", help="checkpoint .pt written by moma-train")
    p.add_argument("-o", "--out", default=None, help="output .onnx (default: beside the checkpoint)")
    p.add_argument("--data", default=None, help="data folder for the parity windows (default: $MOMA_DATA)")
    p.add_argument("--tolerance", type=float, default=TOLERANCE)
    args = p.parse_args(argv)
    ckpt = Path(args.checkpoint)
    out = Path(args.out) if args.out else ckpt.with_suffix(".onnx")
    if not ckpt.is_file():
        print(f"moma-export-onnx: {ckpt}: checkpoint not found", file=sys.stderr)
        return 2
    try:
        export_onnx(ckpt, out, data=Path(args.data) if args.data else None, tolerance=args.tolerance)
    except MomaError as exc:
        print(f"moma-export-onnx: {exc}", file=sys.stderr)
        return 1
    except (RuntimeError, KeyError, ValueError) as exc:
        print(f"moma-export-onnx: {ckpt}: cannot export: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
