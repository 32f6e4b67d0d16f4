"""The per-clip work of a batch, as any engine runs it: set a process up once, then one job at a time.

``init_worker`` loads the model session and the target character into this process (pinned to its own
cores when asked); ``run_job`` retargets one clip, writes its output and its record atomically, and returns
the report entry (a job from a manifest carries its own settings: its target is read on first use and kept,
the last few targets at a time): ``{"source", "output", "frames", "seconds", ...}`` on success, ``{"source", "error"}`` on a
failure. It never raises for a bad clip, so an engine only has to deal with processes that die.
"""

from __future__ import annotations

import json
import os
import time
import traceback
from dataclasses import asdict

from .. import limits as _limits
from ..errors import MomaError
from ..io.atomic import write_text_atomic
from .batch_plan import BatchSettings, Job, file_sha256, output_record, settings_fingerprint, sidecar

_WORKER: dict = {}
MAX_TARGETS_HELD = 4  # characters kept per process for manifests with many targets (jobs come grouped by target)


def init_worker(index: int, settings: BatchSettings, threads: int, core_slices: list[list[int]] | None = None,
                limits: dict | None = None) -> None:
    """Prepare this process for :func:`run_job`: worker ``index`` of an engine, ``threads`` onnxruntime
    threads on core slice ``index`` (when given), and the caller's limits (a :class:`moma_rt.limits.Limits`
    as a dict; the environment carries the rest)."""
    if core_slices:
        try:
            os.sched_setaffinity(0, core_slices[index % len(core_slices)])
        except (AttributeError, OSError):
            pass
    if limits:
        _limits.set_limits(**limits)
    _WORKER.clear()
    _WORKER["settings"] = settings
    _WORKER["targets"] = {}
    from .retargeter import Retargeter
    _WORKER["retargeter"] = Retargeter(settings.model, threads=threads, mirror=settings.mirror)
    if settings.target:
        _target(settings.target)  # loaded now, once; an error is kept and reported on each clip


def _target(path: str):
    """The character at ``path`` (read once while held), or the :class:`MomaError` reading it raised."""
    held: dict = _WORKER["targets"]
    if path not in held:
        from ..io import load_character
        while len(held) >= MAX_TARGETS_HELD:
            held.pop(next(iter(held)))
        try:
            held[path] = load_character(path)
        except MomaError as exc:
            held[path] = exc
    else:
        held[path] = held.pop(path)  # most recently used last
    return held[path]


def current_limits() -> dict:
    """This process's limits, to hand to :func:`init_worker` in another."""
    return asdict(_limits.limits())


def run_job(job: Job) -> dict:
    """Retarget one clip in a process set up by :func:`init_worker`; the report entry (never raises for a
    bad clip or an unwritable output)."""
    s: BatchSettings = job.settings or _WORKER["settings"]
    t = time.perf_counter()
    target = _target(s.target)
    if isinstance(target, MomaError):
        return {"source": job.label, "error": str(target)}
    try:
        digest = file_sha256(job.source)  # before reading: the record names the bytes that were read
        result = _WORKER["retargeter"].retarget(job.source, target, optimize=s.optimize, lam=s.lam,
                                                method=s.method, mapping=s.mapping, clip=job.clip)
        try:
            result.save(job.output)
            write_text_atomic(sidecar(job.output), json.dumps(output_record(job, settings_fingerprint(s), digest)))
        except OSError as exc:
            where = exc.filename or job.output
            return {"source": job.label, "error": f"cannot write {where}: {exc.strerror or exc}"}
        rep = result.report
        entry = {"source": job.label, "output": job.output, "frames": rep["frames"],
                 "seconds": round(time.perf_counter() - t, 3), "stages": rep["seconds"],
                 "source_coverage": rep["source_mapping"]["coverage"]}
        if isinstance(rep.get("optimizer"), dict):
            o = rep["optimizer"]
            entry["fie_before"], entry["fie_after"] = o["fie_before"], o["fie_after"]
            entry["jerk_capped"] = o.get("jerk_capped", "")
            # The source budget (stop 33): the unit the ladder chose and how far the motion moved.
            entry["penalty_scale"] = o.get("penalty_scale")
            entry["source_mse_change"] = o.get("source_mse_change")
            entry["source_capped"] = o.get("source_capped", "")
        return entry
    except MomaError as exc:
        return {"source": job.label, "error": str(exc)}
    except FileNotFoundError as exc:
        return {"source": job.label, "error": f"{exc.filename or job.source}: file not found"}
    except MemoryError:
        return {"source": job.label, "error": "out of memory while retargeting this clip (see moma_rt.limits)"}
    except Exception as exc:  # a bug, not bad input: keep the traceback for the report
        return {"source": job.label, "error": f"internal error: {exc!r}",
                "traceback": traceback.format_exc(limit=8)}
