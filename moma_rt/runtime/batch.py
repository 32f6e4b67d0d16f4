"""Batch retargeting for build farms: many clips onto one character, in worker processes.

The pieces, each usable by another engine (a cluster scheduler, Ray actors):

- :mod:`.batch_plan`: inputs, output names, shards, the up-to-date rule, stale temporaries, and the checks
  of ``--out`` made before any work (:func:`plan_batch`, :func:`check_writable_folder`);
- :mod:`.batch_work`: the per-clip work, :func:`init_worker` once per process then :func:`run_job` per clip;
- :mod:`.batch_pool`: worker processes where a dead worker (OOM killer, segfault, ``kill -9``) costs only
  the clip it was on: that clip is reported failed, a new worker takes over, the rest finish;
- :mod:`.batch_report`: the JSON report and the progress bar;
- :mod:`.batch_manifest`: ``--manifest jobs.jsonl``, one job per line (many targets in one run);
- :mod:`.batch_ray`: the ``ray`` engine, actors on a Ray cluster instead of local worker processes.

:func:`run_batch` puts them together, with either engine. Each worker process holds one onnxruntime session with ``threads``
threads, pinned to its own cores when the machine has enough, so workers x threads fits the cores. With
``jobs == 1`` the clips run in the calling process (no worker to lose: a crash there ends the batch).
A failing clip is recorded with its reason; the others go on.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict
from typing import Callable

from ..errors import MomaError
from .batch_plan import (FORMATS, MOTION_SUFFIXES, BatchSettings, Job, Plan, check_writable_file,  # noqa: F401
                         check_writable_folder, expand_sources, plan_batch, plan_jobs, settings_fingerprint,
                         sidecar, stale_temporaries, up_to_date)
from .batch_manifest import Request, plan_requests, read_manifest
from .batch_pool import Outcome, run_in_workers
from .batch_report import BatchReport, Progress, write_report  # noqa: F401
from .batch_work import current_limits, init_worker, run_job

ENGINES = ("local", "ray")


def _core_slices(jobs: int, threads: int) -> list[list[int]] | None:
    try:
        cores = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None
    if jobs * threads > len(cores) or jobs < 2:
        return None
    return [cores[i * threads:(i + 1) * threads] for i in range(jobs)]


def dependencies(settings: BatchSettings) -> list[str | None]:
    """Files besides the source that an output depends on: target, model (the bundled one when none is
    given: a new default model redoes the outputs), mapping."""
    model = settings.model
    if model is None and settings.method == "moma":
        from .session import default_model_path
        try:
            model = str(default_model_path())
        except MomaError:
            model = None  # every job will say so
    return [settings.target, model, settings.mapping]


def entry_of(outcome: Outcome) -> dict:
    """The report entry of a pool outcome: the job's own entry, or why it has none."""
    if outcome.result is not None:
        return outcome.result
    label = outcome.task.label
    if outcome.died is not None:
        return {"source": label, "error": outcome.died}
    return {"source": label, "error": f"internal error: {outcome.error}", "traceback": outcome.traceback}


def _check_blender(settings_list) -> None:
    """FBX output needs Blender: without one, say so before any work (and before making --out)."""
    if any(st.format == "fbx" for st in settings_list):
        from ..io.blender import find_blender
        find_blender()


def run_batch(sources: list[str], settings: BatchSettings, shard: tuple[int, int] = (0, 1),
              progress: bool = True, work: Callable[[Job], dict] = run_job, *, manifest: str | None = None,
              engine: str = "local", address: str | None = None, workers: int | None = None) -> BatchReport:
    """Retarget every clip of this shard; see the module docstring.

    ``manifest`` adds the jobs of a JSON-lines file (see :mod:`.batch_manifest`; ``settings`` fill in what a
    line leaves out). ``engine="ray"`` runs the clips on Ray actors (see :mod:`.batch_ray`): ``address`` of
    the cluster (None: the one this process joined, else a new local one), ``workers`` actors (None: the
    cluster's CPUs / threads). ``settings.jobs`` is the local engine's worker count.
    ``work`` is the per-clip function the workers call (a top-level, importable function; tests pass one
    that crashes its worker).
    """
    if settings.format not in FORMATS:
        raise MomaError(f"format must be one of {FORMATS}, got {settings.format!r}")
    if engine not in ENGINES:
        raise MomaError(f"engine must be one of {ENGINES}, got {engine!r}")
    if engine == "ray":
        from .batch_ray import import_ray
        import_ray()  # a missing extra is said before any work
    t0 = time.time()
    if manifest is None:
        _check_blender([settings])
        check_writable_folder(settings.out)  # before any work: not after an hour of compute
        plan = plan_batch(sources, settings, shard, dependencies(settings), settings_fingerprint(settings))
    else:
        requests = read_manifest(manifest, settings)
        if sources:
            requests.insert(0, Request(tuple(sources), settings))
        _check_blender([r.settings for r in requests])
        for out in dict.fromkeys(r.settings.out for r in requests):
            check_writable_folder(out)
        plan = plan_requests(requests, shard, dependencies, force=settings.force)
    report = BatchReport(settings=asdict(settings), shard=f"{shard[0]}/{shard[1]}", inputs=plan.inputs,
                         skipped=plan.skipped, failed=plan.failed, cleaned=plan.cleaned, engine=engine)
    todo = plan.todo
    bar = Progress(len(todo)) if progress else None
    try:
        for entry in _entries(todo, settings, work, engine, address, workers, report):
            report.record(entry)
            if bar is not None:
                bar.update("failed" if "error" in entry else "ok", entry["source"])
    finally:
        if bar is not None:
            bar.close()
    return report.finish(t0)


def _entries(todo: list[Job], settings: BatchSettings, work: Callable[[Job], dict], engine: str,
             address: str | None, workers: int | None, report: BatchReport):
    """One report entry per job, from the engine asked for."""
    from .session import default_threads
    if engine == "ray":
        from .batch_ray import RayStats, run_on_ray
        stats = RayStats()
        yield from run_on_ray(todo, settings, work=work, address=address, workers=workers,
                              threads=settings.threads, limits=current_limits(), stats=stats)
        report.retried = stats.retried
        return
    n_jobs = max(1, min(settings.jobs, len(todo))) if todo else 1
    threads = settings.threads or max(1, default_threads() // n_jobs)
    if n_jobs == 1:
        if todo:
            init_worker(0, settings, threads)
        yield from (work(j) for j in todo)
    else:
        outcomes = run_in_workers(todo, work, n_jobs, init=init_worker,
                                  initargs=(settings, threads, _core_slices(n_jobs, threads), current_limits()))
        yield from (entry_of(o) for o in outcomes)
