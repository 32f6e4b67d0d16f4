"""Reporting a batch: the JSON report, and progress on the terminal (a ``rich`` bar) or in a log (lines).

Any engine feeds :meth:`BatchReport.record` one entry per finished job, in any order; :meth:`finish`
sorts them so the report does not depend on the order workers finished in.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..io.atomic import write_text_atomic
from .batch_plan import remove_stale_temporaries


@dataclass
class BatchReport:
    settings: dict
    inputs: int = 0
    shard: str = "0/1"
    done: list[dict] = field(default_factory=list)
    skipped: list[dict] = field(default_factory=list)
    failed: list[dict] = field(default_factory=list)
    cleaned: list[str] = field(default_factory=list)  # stale temporaries of earlier, killed runs removed
    retried: list[dict] = field(default_factory=list)  # clips tried again after their worker died (ray engine)
    engine: str = "local"
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)

    def record(self, entry: dict) -> None:
        """One finished job: an entry with ``error`` failed, any other is done."""
        (self.failed if "error" in entry else self.done).append(entry)

    def finish(self, started: float) -> "BatchReport":
        self.done.sort(key=lambda d: d["source"])
        self.failed.sort(key=lambda d: d["source"])
        self.retried.sort(key=lambda d: d["source"])
        self.seconds = round(time.time() - started, 3)
        return self


def write_report(report: BatchReport, path: str | Path) -> None:
    """The report as JSON at ``path``, atomically (a killed run's temporary beside it is removed first)."""
    remove_stale_temporaries([str(path)])
    write_text_atomic(path, json.dumps(report.to_dict(), indent=1, default=str))


class Progress:
    """A ``rich`` progress bar on a terminal; on anything else (CI logs, files) one plain line per clip,
    ``[3/10] ok path``."""

    def __init__(self, total: int, stream=None):
        # sys.stderr looked up now, not at import: a caller may have redirected it since.
        self.total, self.done, self.stream = total, 0, sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, "isatty", None) and self.stream.isatty())
        self._bar = None
        if self.tty and total:
            try:
                self._bar, self._task = _rich_bar(self.stream, total)
            except ImportError:  # rich is a dependency, but a stripped install still gets its lines
                self._bar = None

    def update(self, status: str, label: str) -> None:
        self.done += 1
        if self._bar is not None:
            if status != "ok":
                self._bar.console.print(f"{status}: {label}", markup=False, highlight=False)
            self._bar.update(self._task, advance=1, description=f"{status:<6} {label[-40:]}")
            if self.done >= self.total:
                self.close()
        else:
            self.stream.write(f"[{self.done}/{self.total}] {status} {label}\n")
            self.stream.flush()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None


def _rich_bar(stream, total: int):
    from rich.console import Console
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress as RichProgress, TaskProgressColumn,
                               TextColumn, TimeElapsedColumn, TimeRemainingColumn)
    bar = RichProgress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TaskProgressColumn(),
                       TimeElapsedColumn(), TimeRemainingColumn(), console=Console(file=stream), transient=False)
    bar.start()
    return bar, bar.add_task("retargeting", total=total)
