"""The batch on Ray: a pool of actors, each holding one set-up worker (model session, target cache), fed clips
with back-pressure, where an actor that dies costs one retry of the clip it held.

Only the execution differs from the local engine: the plan, the up-to-date rule, the per-clip work
(:func:`moma_rt.runtime.batch_work.run_job`, atomic writes included) and the report are the same code.

- **Actors.** ``workers`` actors, each reserving ``threads`` CPUs and running :func:`init_worker` once (an
  onnxruntime session with ``threads`` intra-op threads, the run's target read once). Actors are spread over
  the cluster's nodes. Ray restarts a dead actor (``max_restarts``), which sets itself up again.
- **Back-pressure.** At most ``IN_FLIGHT_PER_ACTOR`` clips are sent to an actor (1), so a 50,000-clip
  batch holds one task per worker in Ray at a time.
- **Deaths.** An actor executes its clips in order, so when it dies the oldest unfinished clip sent to it is
  the one it held: that clip is retried once (on whichever actor is free) and named in the report's
  ``retried``; the clips queued behind it are sent again without counting as a try. A clip whose actor dies
  on both tries fails ("the Ray actor died on this clip on both tries"). An actor that died more than
  ``max_restarts`` times is dropped; with no actor left, the remaining clips are reported as not run.
- **Ray is imported here only**, when the ray engine is asked for; without it :class:`MomaError` says
  ``pip install "moma-rt[ray]"``.
"""

from __future__ import annotations

import os
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Iterator

from ..errors import MomaError
from .batch_plan import BatchSettings, Job

# One clip per actor at a time: when an actor dies, the clip it held is then known for certain. (With two
# queued, Ray's errors did not say which one was running: a clip queued behind a crash was sometimes
# blamed.) The cost is one scheduler round trip per clip, small beside a clip's retarget.
IN_FLIGHT_PER_ACTOR = 1
MAX_RESTARTS = 3      # per actor; Ray restarts it this many times after a death
TRIES = 2             # a clip whose actor dies is tried once more
PROBE_WAIT_S = 0.2    # between probes of an actor Ray is restarting
SETTLE_S = 10.0       # for the calls to a dead actor to resolve


def import_ray():
    """The ``ray`` module, or a :class:`MomaError` that says how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise MomaError(f"--engine ray needs Ray, which is not installed ({exc.msg}): "
                        "pip install \"moma-rt[ray]\"") from None
    return ray


class ClipWorker:
    """One actor's state: a process set up by :func:`init_worker`, then one clip per call."""

    def __init__(self, index: int, settings: BatchSettings, threads: int, limits: dict | None, work: Callable):
        from .batch_work import init_worker
        init_worker(index, settings, threads, None, limits)
        self.work = work

    def run(self, job: Job) -> dict:
        return self.work(job)

    def pid(self) -> int:
        return os.getpid()


@dataclass
class Attempt:
    """A clip sent to an actor."""

    job: Job
    actor: int
    sent: int                      # order of sending (an actor runs its clips in this order)
    tries: int                     # 1 on the first try
    first_death: str | None = None


@dataclass
class RayStats:
    """What the pool saw, for the report and the benchmark."""

    actors: int = 0
    deaths: int = 0
    retried: list[dict] = field(default_factory=list)
    startup_s: float = 0.0         # connecting (or starting a local cluster) and creating the actors


def connect(address: str | None):
    """``ray`` connected to ``address`` (``auto``, ``ray://host:10001``, ``host:6379``), to the cluster this
    process already joined, or to a new local one (the machine's cores). Returns (ray, started_here)."""
    ray = import_ray()
    if ray.is_initialized():
        return ray, False
    try:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(include_dashboard=False, log_to_driver=False)
    except Exception as exc:  # noqa: BLE001 - Ray raises ConnectionError, RuntimeError, plain Exception
        raise MomaError(f"--engine ray: cannot {'connect to ' + address if address else 'start a local Ray cluster'}: "
                        f"{exc}") from None
    return ray, True


def default_workers(ray, threads: int) -> int:
    """As many actors as the cluster's CPUs hold, ``threads`` CPUs each."""
    return max(1, int(ray.cluster_resources().get("CPU", 1)) // max(1, threads))


def _is_death(ray, exc: BaseException) -> bool:
    return isinstance(exc, (ray.exceptions.RayActorError, ray.exceptions.ActorUnavailableError))


def run_on_ray(todo: list[Job], settings: BatchSettings, *, work: Callable, address: str | None = None,
               workers: int | None = None, threads: int | None = None, limits: dict | None = None,
               stats: RayStats | None = None) -> Iterator[dict]:
    """Run ``work(job)`` for every job on a pool of Ray actors; yields one report entry per job, in the order
    they finish. ``work`` must be picklable (a top-level function, or a closure: Ray pickles it by value)."""
    stats = stats if stats is not None else RayStats()
    if not todo:
        return
    t0 = time.perf_counter()
    ray, started_here = connect(address)
    try:
        threads = threads or 1
        n = max(1, min(workers or default_workers(ray, threads), len(todo)))
        remote = ray.remote(num_cpus=threads, max_restarts=MAX_RESTARTS, max_task_retries=0)(ClipWorker)
        actors = [remote.options(scheduling_strategy="SPREAD").remote(i, settings, threads, limits, work)
                  for i in range(n)]
        stats.actors, stats.startup_s = n, time.perf_counter() - t0
        yield from _drive(ray, actors, todo, stats)
    finally:
        if started_here:
            ray.shutdown()


def _is_restarting(ray, exc: BaseException) -> bool:
    """Ray refused the call because the actor is being restarted: the clip never ran there."""
    return isinstance(exc, ray.exceptions.ActorUnavailableError) and "restarting" in str(exc)


def _drive(ray, actors: list, todo: list[Job], stats: RayStats) -> Iterator[dict]:
    queue: deque[Attempt] = deque(Attempt(job, -1, 0, 1) for job in todo)
    alive = [True] * len(actors)
    deaths = [0] * len(actors)
    pending: dict = {}                      # ObjectRef -> Attempt
    on_actor: list[list] = [[] for _ in actors]  # refs sent to each actor, oldest first
    # After a death an actor gets no clip until it answers a probe: while Ray restarts it, calls to it are
    # refused ("the actor is restarting"), which must not count as the queued clips' tries.
    probes: dict = {}                       # ObjectRef -> actor index
    counter = 0
    while queue or pending or probes:
        for i, actor in enumerate(actors):  # fill every live, ready actor up to its depth
            if i in probes.values():
                continue
            while alive[i] and queue and len(on_actor[i]) < IN_FLIGHT_PER_ACTOR:
                attempt = queue.popleft()
                counter += 1
                attempt.actor, attempt.sent = i, counter
                ref = actor.run.remote(attempt.job)
                pending[ref] = attempt
                on_actor[i].append(ref)
        if not pending and not probes:  # clips left and no actor to run them
            while queue:
                attempt = queue.popleft()
                yield {"source": attempt.job.label,
                       "error": "not run: every Ray actor died more often than it may be restarted"}
            return
        ready, _ = ray.wait(list(pending) + list(probes), num_returns=1)
        ref = ready[0]
        if ref in probes:
            index = probes.pop(ref)
            try:
                ray.get(ref)
            except Exception as exc:  # noqa: BLE001 - still restarting, or dead for good
                if _is_restarting(ray, exc):
                    time.sleep(PROBE_WAIT_S)
                    probes[actors[index].pid.remote()] = index
                else:
                    alive[index] = False
            continue
        attempt = pending[ref]
        try:
            entry = ray.get(ref)
        except Exception as exc:  # noqa: BLE001 - sorted below
            if not _is_death(ray, exc):
                pending.pop(ref)
                on_actor[attempt.actor].remove(ref)
                yield {"source": attempt.job.label, "error": f"internal error: {exc!r}"}
                continue
            index = attempt.actor
            if _is_restarting(ray, exc) and on_actor[index] and on_actor[index][0] == ref:
                # Refused, not run: the clips sent to the restarting actor go back, no try counted.
                back = [pending.pop(r) for r in on_actor[index]]
                on_actor[index].clear()
                queue.extendleft(reversed([Attempt(a.job, -1, 0, a.tries, a.first_death) for a in back]))
            else:
                yield from _actor_died(ray, index, pending, on_actor, queue, alive, deaths, stats, exc)
            if alive[index]:
                probes[actors[index].pid.remote()] = index
            continue
        pending.pop(ref)
        on_actor[attempt.actor].remove(ref)
        if attempt.first_death is not None:
            stats.retried.append({"source": attempt.job.label, "reason": attempt.first_death, "outcome":
                                  "failed" if "error" in entry else "done"})
        yield entry


def _actor_died(ray, index: int, pending: dict, on_actor: list[list], queue: deque, alive: list, deaths: list,
                stats: RayStats, exc: BaseException) -> Iterator[dict]:
    """Actor ``index`` died: settle every clip sent to it. Clips it finished are reported; the oldest
    unfinished one is the clip it held (retried once); the ones queued behind it go back to the queue."""
    deaths[index] += 1
    stats.deaths += 1
    if deaths[index] > MAX_RESTARTS:
        alive[index] = False
    how = _describe_death(exc)
    again: list[Attempt] = []  # the held clip first, then those queued behind it, in their order
    refs = list(on_actor[index])
    # Every call to a dead actor resolves soon (a value or an error); a result still in transit when the
    # death was seen would otherwise be taken for the held clip.
    settled = set(ray.wait(refs, num_returns=len(refs), timeout=SETTLE_S)[0])
    for ref in refs:  # oldest first
        attempt = pending.pop(ref)
        entry = None
        if ref in settled:
            try:
                entry = ray.get(ref)  # finished before the actor died
            except Exception:  # noqa: BLE001 - died with the actor
                entry = None
        if entry is not None:
            yield entry
        elif again:
            again.append(Attempt(attempt.job, -1, 0, attempt.tries, attempt.first_death))
        elif attempt.tries >= TRIES:
            stats.retried.append({"source": attempt.job.label, "reason": attempt.first_death, "outcome": "failed"})
            yield {"source": attempt.job.label,
                   "error": f"the Ray actor died on this clip on both tries ({attempt.first_death}; then {how})"}
            again.append(None)  # the held clip is settled; the rest are queued behind it
        else:
            again.append(Attempt(attempt.job, -1, 0, attempt.tries + 1, how))
    on_actor[index].clear()
    queue.extendleft(reversed([a for a in again if a is not None]))


def _describe_death(exc: BaseException) -> str:
    """A one-line cause of an actor's death (Ray's message is long)."""
    text = str(exc).strip().splitlines()
    first = next((line.strip() for line in text if line.strip()), type(exc).__name__)
    if "SIGKILL" in str(exc) or "killed" in str(exc).lower():
        return "the Ray actor process died (killed, e.g. by the OOM killer or kill -9)"
    return f"the Ray actor died ({type(exc).__name__}: {first[:160]})"
