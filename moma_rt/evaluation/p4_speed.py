"""Protocol P4, speed: the network stage (onnxruntime, and torch eager on the same weights when torch and
the checkpoint are there) and end-to-end seconds per clip."""

from __future__ import annotations

import os
import statistics
import time
from pathlib import Path

import numpy as np

from .. import features
from ..canonical import canonical_rig
from ..runtime.session import ModelSession
from .context import EvalContext, prepare_clip
from .selection import CharacterRef, ClipRef


def find_checkpoint(model_path: Path, checkpoint: Path | None) -> Path | None:
    """The torch checkpoint of a model: given, else ``<model>.pt``, ``best.pt`` or ``checkpoint.pt`` beside it."""
    if checkpoint is not None:
        return Path(checkpoint)
    for c in (model_path.with_suffix(".pt"), model_path.parent / "best.pt", model_path.parent / "checkpoint.pt"):
        if c.is_file():
            return c
    return None


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(max(1, repeats)):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def run_p4(clip: ClipRef, target: CharacterRef | None, ctx: EvalContext, frames: int, repeats: int,
           checkpoint: Path | None = None, e2e_frames: int | None = None) -> dict:
    """Protocol P4: network frames per second (pipeline and raw batches, onnxruntime and torch eager) and
    end-to-end seconds per clip.

    The clip's frames are repeated up to ``frames`` frames so the timing covers many windows.
    """
    from ..runtime.network import predict_slot_rotations

    session = ctx.retargeter.session
    slots = session.info.slots
    hips = slots.index("hips")
    motion = prepare_clip(clip.load(), session.fps, None)
    rig = canonical_rig(motion.skeleton, motion=motion)
    rot = rig.slot_rotations(motion)
    rot = rot[np.arange(frames) % rot.shape[0]]
    static = features.target_static(rig)
    out: dict = {"clip": clip.key, "frames": frames, "window": session.window, "batch_size": ctx.batch_size,
                 "threads": session.threads, "load_average": list(os.getloadavg())}
    predict_slot_rotations(session, rot[: session.window * 2], rig.present, static, batch_size=ctx.batch_size)
    t = _median_time(lambda: predict_slot_rotations(session, rot, rig.present, static,
                                                    batch_size=ctx.batch_size), repeats)
    out["pipeline_fps"] = frames / t
    # Raw model: the very batches the pipeline feeds, through onnxruntime and through torch.
    net_rot, mask, _ = features.network_input(rot, rig.present, hips)
    plan = features.WindowPlan.for_clip(frames, session.window)
    idx = plan.starts[:, None] + np.arange(plan.length)[None]
    batches = []
    for first in range(0, len(plan.starts), ctx.batch_size):
        sl = idx[first:first + ctx.batch_size]
        batches.append((np.ascontiguousarray(net_rot[sl]), np.ascontiguousarray(mask[sl]),
                        np.ascontiguousarray(np.broadcast_to(static, (sl.shape[0],) + static.shape))))
    out["windows"] = int(len(plan.starts))

    def ort_speed(sess) -> tuple[float, np.ndarray]:
        first = sess.run(*batches[0])
        return frames / _median_time(lambda: [sess.run(*b) for b in batches], repeats), first

    out["onnxruntime_fps"], ort_first = ort_speed(session)
    # One thread as well: on a shared CPU, multi-threaded timings swing with the neighbours' load.
    single = session if session.threads == 1 else ModelSession(session.path, threads=1)
    out["onnxruntime_fps_1thread"] = ort_speed(single)[0]
    ckpt = find_checkpoint(session.path, checkpoint)
    out["torch"] = _torch_speed(batches, ort_first, frames, repeats, ckpt, str(session.path), session.threads)
    if out["torch"].get("fps"):
        out["onnxruntime_over_torch"] = out["onnxruntime_fps"] / out["torch"]["fps"]
    if target is not None:
        out["end_to_end"] = _end_to_end(clip, target, ctx, e2e_frames)
    return out


def _torch_speed(batches, ort_first, frames: int, repeats: int, checkpoint: Path | None,
                 model_path: str, threads: int | None = None) -> dict:
    """Torch eager on the same weights and batches, when torch and the checkpoint are there.

    The eval never imports torch itself (tests/test_torch_free.py): ``moma_rt.export.speed``, in the one
    package that does, runs the checkpoint, imported here lazily, with the onnxruntime session's threads.
    """
    import importlib.util

    if importlib.util.find_spec("torch") is None:
        return {"skipped": "torch is not installed"}
    if checkpoint is None or not checkpoint.is_file():
        return {"skipped": f"no checkpoint beside {model_path} (give --checkpoint)"}
    from ..export.speed import eager_runner

    try:
        run_one = eager_runner(checkpoint, threads)
    except Exception as exc:  # torch raises its own types for unreadable files
        return {"skipped": f"cannot load {checkpoint}: {str(exc).splitlines()[0][:200]}"}
    first = run_one(*batches[0])
    diff = float(np.abs(first - ort_first).max())
    if not diff <= 1e-3:
        return {"skipped": f"{checkpoint} is not the model's weights (max |difference| {diff:.3g})",
                "checkpoint": str(checkpoint)}

    def run():
        for b in batches:
            run_one(*b)

    seconds = _median_time(run, repeats)
    return {"fps": frames / seconds, "checkpoint": str(checkpoint), "max_abs_difference": diff,
            "threads": threads}


def _end_to_end(clip: ClipRef, target: CharacterRef, ctx: EvalContext, max_frames: int | None) -> dict:
    """One Retargeter call from a clip to the character file, optimizer on: seconds and their breakdown."""
    motion = prepare_clip(clip.load(), ctx.fps, max_frames)
    t = time.perf_counter()
    res = ctx.retargeter.retarget(motion, target.path, optimize=True)
    seconds = time.perf_counter() - t
    return {"source": clip.key, "target": target.key, "frames": motion.num_frames, "seconds": seconds,
            "seconds_per_frame": seconds / max(motion.num_frames, 1), "stages": res.report["seconds"]}
