"""Worker processes that survive their own deaths: a dead worker costs the one task it was on.

``concurrent.futures.ProcessPoolExecutor`` breaks as a whole when one worker dies (the OOM killer, a
segfault in a native library, ``kill -9``): every pending future fails with ``BrokenProcessPool``. Here
each worker is a spawned process with its own pipe; the parent hands out one task at a time and waits on
the pipes and the process sentinels together. When a worker dies, its task comes back as an
:class:`Outcome` with ``died`` set (and no result), a fresh worker takes its place (same index, so the same
cores), and the remaining tasks go on.
"""

from __future__ import annotations

import signal
import traceback
from collections import deque
from dataclasses import dataclass
from multiprocessing import get_context
from multiprocessing.connection import wait
from typing import Any, Callable, Iterator

# A worker that dies this many times in a row before finishing a task means the setup itself kills it.
MAX_DEATHS_IN_A_ROW = 3


@dataclass
class Outcome:
    """What became of one task: ``result`` when ``work`` returned, else why not (``error``, ``died``)."""

    task: Any
    result: Any = None
    error: str | None = None       # work raised: its repr
    traceback: str | None = None
    died: str | None = None        # the worker process died on this task: how


def describe_exit(exitcode: int | None) -> str:
    """``'killed by signal 9 (SIGKILL)'`` and the like for a dead process's exit code."""
    if exitcode is None:
        return "vanished"
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = "unknown signal"
        hint = {"SIGKILL": ", e.g. by the OOM killer", "SIGSEGV": ": a crash in native code"}.get(name, "")
        return f"killed by signal {-exitcode} ({name}{hint})"
    return f"exited with status {exitcode}"


def _worker_main(conn, index: int, init: Callable | None, initargs: tuple, work: Callable) -> None:
    try:
        if init is not None:
            init(index, *initargs)
        while True:
            try:
                msg = conn.recv()
            except EOFError:
                return
            if msg is None:
                return
            key, task = msg
            try:
                conn.send((key, True, work(task), None))
            except Exception as exc:  # noqa: BLE001 - reported with the task; the worker goes on
                conn.send((key, False, repr(exc), traceback.format_exc(limit=8)))
    except KeyboardInterrupt:
        return


class _Worker:
    def __init__(self, ctx, index: int, init, initargs, work):
        self.index = index
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_worker_main, args=(child, index, init, initargs, work), daemon=True,
                                name=f"moma-worker-{index}")
        self.proc.start()
        child.close()
        self.key: int | None = None  # the task it is on

    def stop(self, timeout: float = 5.0) -> None:
        try:
            self.conn.send(None)
        except (OSError, ValueError):
            pass
        self.proc.join(timeout)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(timeout)
        self.conn.close()


def run_in_workers(tasks: list, work: Callable, workers: int, init: Callable | None = None,
                   initargs: tuple = ()) -> Iterator[Outcome]:
    """Run ``work(task)`` for every task in ``workers`` spawned processes, yielding outcomes as they come.

    ``init(index, *initargs)`` runs once in each new process (index 0..workers-1; a replacement keeps the
    index of the worker it replaces). ``work`` and ``init`` must be importable top-level functions.
    Every task yields exactly one :class:`Outcome`, whatever happens to the processes.
    """
    ctx = get_context("spawn")
    queue = deque(enumerate(tasks))
    pool: list[_Worker] = []
    deaths_in_a_row = 0
    give_up = MAX_DEATHS_IN_A_ROW * max(workers, 1)
    try:
        pool = [_Worker(ctx, i, init, initargs, work) for i in range(min(workers, len(tasks)))]
        while True:
            for w in pool:
                if w.key is None and queue and isinstance(w, _Worker):
                    key, task = queue.popleft()
                    w.key = key
                    try:
                        w.conn.send((key, task))
                    except (OSError, ValueError):
                        pass  # dead already: its sentinel says so below
            busy = [w for w in pool if w.key is not None]
            if not busy:
                return
            ready = set(wait([w.conn for w in busy] + [w.proc.sentinel for w in busy]))
            for w in busy:
                if w.conn not in ready and w.proc.sentinel not in ready:
                    continue
                task = tasks[w.key]
                try:
                    got = w.conn.recv() if w.conn.poll() else None
                except (EOFError, OSError):
                    got = None
                if got is not None:
                    key, ok, value, tb = got
                    w.key = None
                    deaths_in_a_row = 0
                    yield Outcome(task, result=value) if ok else Outcome(task, error=value, traceback=tb)
                    continue
                if w.proc.is_alive() and w.proc.sentinel not in ready:
                    continue  # woken for nothing
                w.proc.join(1.0)
                how = describe_exit(w.proc.exitcode)
                w.conn.close()
                deaths_in_a_row += 1
                yield Outcome(task, died=f"the worker process died ({how}) while on this clip")
                if queue and deaths_in_a_row < give_up:
                    pool[pool.index(w)] = _Worker(ctx, w.index, init, initargs, work)
                else:
                    pool[pool.index(w)] = _DeadWorker(w.index, w.proc)
            if deaths_in_a_row >= give_up and queue:
                while queue:
                    _, task = queue.popleft()
                    yield Outcome(task, died="not run: the worker processes kept dying before finishing a task")
    finally:
        for w in pool:
            if isinstance(w, _Worker):
                w.stop()


class _DeadWorker:
    """Stands in for a worker that is not replaced (no work left): never busy."""

    def __init__(self, index: int, proc):
        self.index, self.proc, self.key = index, proc, None

    def stop(self, timeout: float = 0.0) -> None:
        pass

