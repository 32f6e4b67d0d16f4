"""Batch retargeting for build farms: many clips onto one character, in worker processes.

- Inputs: files, folders (searched recursively) and globs; a glTF/GLB source gives one job per clip.
- ``--shard I/N`` keeps the jobs whose key (the output's relative name) hashes to I modulo N: stable across
  runs and machines, wherever each machine mounts the inputs, and disjoint across I.
- Output names are deterministic: ``OUT/<relative folder>/<stem>[__<clip>].<format>``. An output newer
  than its source, the target, the model and the mapping file, and made with the same settings (recorded in
  a hidden ``.<name>.moma.json`` beside it), is skipped unless ``force``.
- Each worker process holds one onnxruntime session with ``threads`` threads, pinned to its own cores
  when the machine has enough, so workers x threads fits the cores.
- A failing clip is recorded with its reason; the others go on.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path

from ..errors import MomaError
from ..io import list_clips
from ..io.atomic import write_text_atomic

MOTION_SUFFIXES = (".bvh", ".npz", ".glb", ".gltf", ".fbx", ".txt", ".json")
FORMATS = ("bvh", "glb", "npz")


@dataclass(frozen=True)
class Job:
    """One clip to retarget."""

    source: str           # the file
    clip: str | None      # the animation inside a glTF/GLB, else None
    output: str           # where the result goes
    key: str              # stable identity used for sharding

    @property
    def label(self) -> str:
        return self.source + (f"#{self.clip}" if self.clip is not None else "")


@dataclass
class BatchSettings:
    target: str
    out: str
    format: str = "glb"
    model: str | None = None
    optimize: bool = True
    lam: float = 0.7
    method: str = "moma"
    mapping: str | None = None
    jobs: int = 1
    threads: int | None = None
    force: bool = False


@dataclass
class BatchReport:
    settings: dict
    inputs: int = 0
    shard: str = "0/1"
    done: list[dict] = field(default_factory=list)
    skipped: list[dict] = field(default_factory=list)
    failed: list[dict] = field(default_factory=list)
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


def _is_deepmimic(path: Path) -> bool:
    try:
        head = path.read_bytes()[:4096]
    except OSError:
        return False
    return head.lstrip().startswith(b"{") and b'"Frames"' in head


def expand_sources(sources: list[str]) -> list[tuple[Path, Path]]:
    """Files named by ``sources`` (files, folders, globs), each with the folder its output path is relative
    to. Sorted, no duplicates. Unmatched names are returned as they are, so they fail visibly."""
    found: dict[Path, Path] = {}
    for s in sources:
        p = Path(s)
        if p.is_dir():
            for f in sorted(p.rglob("*")):
                if f.is_file() and f.suffix.lower() in MOTION_SUFFIXES and not f.name.startswith("."):
                    if f.suffix.lower() in (".txt", ".json") and not _is_deepmimic(f):
                        continue
                    found.setdefault(f, p)
        elif any(c in s for c in "*?["):
            for f in sorted(glob.glob(s, recursive=True)):
                fp = Path(f)
                if fp.is_file():
                    found.setdefault(fp, fp.parent)
        else:
            found.setdefault(p, p.parent)
    return sorted(found.items(), key=lambda kv: str(kv[0]))


def plan_jobs(sources: list[str], out: str | Path, fmt: str, shard: tuple[int, int] = (0, 1)
              ) -> tuple[list[Job], list[dict]]:
    """The jobs of this shard, and the inputs that could not even be listed (with reasons)."""
    index, count = shard
    jobs, bad = [], []
    seen: dict[str, str] = {}
    for path, root in expand_sources(sources):
        clips: list[str | None] = [None]
        if path.suffix.lower() in (".glb", ".gltf", ".fbx"):
            try:
                clips = list(list_clips(path))
            except MomaError as exc:
                bad.append({"source": str(path), "error": str(exc)})
                continue
            if not clips:
                bad.append({"source": str(path), "error": f"{path}: holds no animation clips"})
                continue
        try:
            rel = path.relative_to(root)
        except ValueError:
            rel = Path(path.name)
        for clip in clips:
            stem = rel.with_suffix("").as_posix()
            if clip is not None:
                stem += "__" + "".join(c if c.isalnum() or c in "-_." else "_" for c in clip)
            output = Path(out) / f"{stem}.{fmt}"
            label = path.as_posix() + (f"#{clip}" if clip is not None else "")
            if str(output) in seen:
                bad.append({"source": label, "error": f"output name {output} collides with {seen[str(output)]}"})
                continue
            seen[str(output)] = label
            # The shard key is the output's relative name, not the input path: farm machines that mount the
            # clips at different places still split the same jobs the same way.
            key = stem
            digest = int(hashlib.sha1(key.encode("utf-8")).hexdigest()[:12], 16)
            if digest % count == index:
                jobs.append(Job(str(path), clip, str(output), key))
    return jobs, bad


def settings_fingerprint(settings: BatchSettings) -> str:
    """What decides an output besides its source: changing any of it makes outputs out of date."""
    from .. import __version__
    keys = {k: getattr(settings, k) for k in ("target", "format", "model", "optimize", "lam", "method", "mapping")}
    keys["version"] = __version__
    return hashlib.sha1(json.dumps(keys, sort_keys=True, default=str).encode()).hexdigest()[:16]


def sidecar(output: str | Path) -> Path:
    """The hidden file beside an output that records the settings that made it."""
    out = Path(output)
    return out.with_name(f".{out.name}.moma.json")


def up_to_date(job: Job, dependencies: list[str | None], fingerprint: str | None = None) -> bool:
    """The output exists, is newer than its source and dependencies, and was made with these settings."""
    out = Path(job.output)
    if not out.is_file():
        return False
    if fingerprint is not None:
        try:
            if json.loads(sidecar(out).read_text(encoding="utf-8")).get("settings") != fingerprint:
                return False
        except (OSError, ValueError):
            return False
    newest = max((Path(d).stat().st_mtime for d in [job.source, *dependencies] if d and Path(d).exists()),
                 default=0.0)
    return out.stat().st_mtime >= newest


# ---------------------------------------------------------------------------------------------------------
# Workers

_WORKER: dict = {}


def _init_worker(settings: BatchSettings, threads: int, core_slices: list[list[int]] | None, counter) -> None:
    if core_slices:
        with counter.get_lock():
            i = counter.value
            counter.value += 1
        try:
            os.sched_setaffinity(0, core_slices[i % len(core_slices)])
        except (AttributeError, OSError):
            pass
    from ..io import load_character
    from .retargeter import Retargeter
    _WORKER["retargeter"] = Retargeter(settings.model, threads=threads)
    _WORKER["settings"] = settings
    try:
        _WORKER["target"] = load_character(settings.target)
    except MomaError as exc:
        _WORKER["target_error"] = str(exc)


def _run_job(job: Job) -> dict:
    s: BatchSettings = _WORKER["settings"]
    t = time.perf_counter()
    if "target_error" in _WORKER:
        return {"source": job.label, "error": _WORKER["target_error"]}
    try:
        result = _WORKER["retargeter"].retarget(job.source, _WORKER["target"], optimize=s.optimize, lam=s.lam,
                                                method=s.method, mapping=s.mapping, clip=job.clip)
        result.save(job.output)
        write_text_atomic(sidecar(job.output), json.dumps({"settings": settings_fingerprint(s), "source": job.label}))
        rep = result.report
        entry = {"source": job.label, "output": job.output, "frames": rep["frames"],
                 "seconds": round(time.perf_counter() - t, 3), "stages": rep["seconds"],
                 "source_coverage": rep["source_mapping"]["coverage"]}
        if isinstance(rep.get("optimizer"), dict):
            o = rep["optimizer"]
            entry["fie_before"], entry["fie_after"] = o["fie_before"], o["fie_after"]
        return entry
    except MomaError as exc:
        return {"source": job.label, "error": str(exc)}
    except Exception as exc:  # a bug, not bad input: keep the traceback for the report
        return {"source": job.label, "error": f"internal error: {exc!r}",
                "traceback": traceback.format_exc(limit=8)}


def _core_slices(jobs: int, threads: int) -> list[list[int]] | None:
    try:
        cores = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None
    if jobs * threads > len(cores) or jobs < 2:
        return None
    return [cores[i * threads:(i + 1) * threads] for i in range(jobs)]


class Progress:
    """A bar on a terminal, plain lines otherwise (CI logs)."""

    def __init__(self, total: int, stream=None):
        # sys.stderr looked up now, not at import: a caller may have redirected it since.
        self.total, self.done, self.stream = total, 0, sys.stderr if stream is None else stream
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self.start = time.time()

    def update(self, status: str, label: str) -> None:
        self.done += 1
        if self.tty:
            width = 30
            filled = int(width * self.done / max(self.total, 1))
            rate = self.done / max(time.time() - self.start, 1e-9)
            self.stream.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} "
                              f"{rate:.2f} clips/s {status:<7} {label[-40:]:<40}")
            if self.done == self.total:
                self.stream.write("\n")
        else:
            self.stream.write(f"[{self.done}/{self.total}] {status} {label}\n")
        self.stream.flush()


def run_batch(sources: list[str], settings: BatchSettings, shard: tuple[int, int] = (0, 1),
              progress: bool = True) -> BatchReport:
    """Retarget every clip of this shard; see the module docstring."""
    if settings.format not in FORMATS:
        raise MomaError(f"format must be one of {FORMATS}, got {settings.format!r}")
    t0 = time.time()
    jobs, bad = plan_jobs(sources, settings.out, settings.format, shard)
    report = BatchReport(settings=asdict(settings), shard=f"{shard[0]}/{shard[1]}")
    report.failed.extend(bad)
    model = settings.model
    if model is None and settings.method == "moma":
        # The bundled model is a dependency too: a new default model redoes the outputs.
        from .session import default_model_path
        try:
            model = str(default_model_path())
        except MomaError:
            model = None  # every job will say so
    deps = [settings.target, model, settings.mapping]
    fingerprint = settings_fingerprint(settings)
    todo = []
    for job in jobs:
        if not settings.force and up_to_date(job, deps, fingerprint):
            report.skipped.append({"source": job.label, "output": job.output, "reason": "up to date"})
        else:
            todo.append(job)
    report.inputs = len(jobs) + len(bad)
    n_jobs = max(1, min(settings.jobs, len(todo))) if todo else 1
    from .session import default_threads
    cores = default_threads()
    threads = settings.threads or max(1, cores // n_jobs)
    bar = Progress(len(todo)) if progress else None
    if todo:
        if n_jobs == 1:
            _init_worker(settings, threads, None, None)
            results = (_run_job(j) for j in todo)
            for r in results:
                _record(report, r, bar)
        else:
            ctx = get_context("spawn")
            counter = ctx.Value("i", 0)
            with ProcessPoolExecutor(n_jobs, mp_context=ctx, initializer=_init_worker,
                                     initargs=(settings, threads, _core_slices(n_jobs, threads), counter)) as pool:
                futures = [pool.submit(_run_job, j) for j in todo]
                for fut in as_completed(futures):
                    _record(report, fut.result(), bar)
    report.done.sort(key=lambda d: d["source"])
    report.failed.sort(key=lambda d: d["source"])
    report.seconds = round(time.time() - t0, 3)
    return report


def _record(report: BatchReport, result: dict, bar: Progress | None) -> None:
    if "error" in result:
        report.failed.append(result)
    else:
        report.done.append(result)
    if bar is not None:
        bar.update("failed" if "error" in result else "ok", result["source"])
