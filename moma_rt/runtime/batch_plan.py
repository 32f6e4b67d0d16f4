"""Planning a batch: what to retarget, where it goes, what is already done, and what cannot work at all.

Everything here runs in the calling process before any clip is retargeted, and is engine-agnostic: the
worker pool of :mod:`moma_rt.runtime.batch` and any other engine take a :class:`Plan` and run its jobs
with :func:`moma_rt.runtime.batch_work.run_job`.

- Inputs: files, folders (searched recursively) and globs; a glTF/GLB source gives one job per clip. Files
  inside the output folder are never inputs (an ``--out`` inside the input folder would otherwise feed the
  previous run's outputs back in).
- ``shard I/N`` keeps the jobs whose key (the output's relative name) hashes to I modulo N: stable across
  runs and machines, wherever each machine mounts the inputs, and disjoint across I. A source that cannot
  even be listed is reported by the one shard its key hashes to.
- Up to date: the output exists, is newer than its source, the target, the model and the mapping file, and
  its record (a hidden ``.<name>.moma.json`` beside it) says it was made with the same settings from the
  same source: the same clip of a file with the same SHA-256. An output made from another file of the same
  name (``a/walk.bvh`` then ``b/walk.bvh`` into one ``--out``) is never up to date.
- Stale temporaries of this shard's outputs (``.<name>.*.tmp``, left by a killed run) are removed.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import MomaError
from ..io import list_clips
from ..version import __version__

MOTION_SUFFIXES = (".bvh", ".npz", ".glb", ".gltf", ".fbx", ".txt", ".json")
FORMATS = ("bvh", "glb", "npz", "fbx")  # fbx: through Blender (moma_rt.io.blender)


@dataclass
class BatchSettings:
    target: str | None  # None only for a manifest whose every line names its target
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
    mirror: bool = False  # test-time mirroring of the network (Retargeter(mirror=True))


@dataclass(frozen=True)
class Job:
    """One clip to retarget."""

    source: str           # the file
    clip: str | None      # the animation inside a glTF/GLB, else None
    output: str           # where the result goes
    key: str              # stable identity used for sharding
    # A manifest's job carries its own settings (target, out, format, mapping, options); None: the batch's.
    settings: BatchSettings | None = field(default=None, compare=False, repr=False)

    @property
    def label(self) -> str:
        return self.source + (f"#{self.clip}" if self.clip is not None else "")


@dataclass
class Plan:
    """A shard's work: jobs to run, outputs already up to date, inputs that failed while planning."""

    todo: list[Job] = field(default_factory=list)
    skipped: list[dict] = field(default_factory=list)
    failed: list[dict] = field(default_factory=list)
    cleaned: list[str] = field(default_factory=list)  # stale temporaries removed
    inputs: int = 0


# -- inputs ----------------------------------------------------------------------------------------------

def _is_deepmimic(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError:
        return False
    return head.lstrip().startswith(b"{") and b'"Frames"' in head


def _inside(path: Path, folder: Path | None) -> bool:
    if folder is None:
        return False
    try:
        return path.resolve().is_relative_to(folder)
    except OSError:
        return False


def expand_sources(sources: list[str], exclude: str | Path | None = None) -> list[tuple[Path, Path]]:
    """Files named by ``sources`` (files, folders, globs), each with the folder its output path is relative
    to. Sorted, no duplicates, nothing inside ``exclude`` (the output folder). Unmatched names are returned
    as they are, so they fail visibly."""
    skip = Path(exclude).resolve() if exclude is not None else None
    found: dict[Path, Path] = {}
    for s in sources:
        p = Path(s)
        if p.is_dir():
            for f in sorted(p.rglob("*")):
                if f.is_file() and f.suffix.lower() in MOTION_SUFFIXES and not f.name.startswith("."):
                    if f.suffix.lower() in (".txt", ".json") and not _is_deepmimic(f):
                        continue
                    if not _inside(f, skip):
                        found.setdefault(f, p)
        elif any(c in s for c in "*?["):
            for f in sorted(glob.glob(s, recursive=True)):
                fp = Path(f)
                if fp.is_file() and not _inside(fp, skip):
                    found.setdefault(fp, fp.parent)
        else:
            found.setdefault(p, p.parent)
    return sorted(found.items(), key=lambda kv: str(kv[0]))


def shard_of(key: str, count: int) -> int:
    """The shard a job key belongs to: SHA-1 of the key modulo ``count``."""
    return int(hashlib.sha1(key.encode("utf-8")).hexdigest()[:12], 16) % count


def _clean(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def plan_jobs(sources: list[str], out: str | Path, fmt: str, shard: tuple[int, int] = (0, 1)
              ) -> tuple[list[Job], list[dict]]:
    """The jobs of this shard, and this shard's inputs that could not even be listed (with reasons)."""
    index, count = shard
    jobs, bad = [], []
    seen: dict[str, str] = {}
    for path, root in expand_sources(sources, exclude=out):
        try:
            rel = path.relative_to(root)
        except ValueError:
            rel = Path(path.name)
        stem = rel.with_suffix("").as_posix()
        clips: list[str | None] = [None]
        if path.suffix.lower() in (".glb", ".gltf", ".fbx"):
            error = None
            try:
                clips = list(list_clips(path))
            except MomaError as exc:
                error = str(exc)
            if not clips and error is None:
                error = f"{path}: holds no animation clips"
            if error is not None:
                # Keyed like its jobs would be: one shard reports it, not all of them.
                if shard_of(stem, count) == index:
                    bad.append({"source": str(path), "error": error})
                continue
        for clip in clips:
            key = stem + ("__" + _clean(clip) if clip is not None else "")
            output = Path(out) / f"{key}.{fmt}"
            label = path.as_posix() + (f"#{clip}" if clip is not None else "")
            # The shard key is the output's relative name, not the input path: farm machines that mount the
            # clips at different places still split the same jobs the same way.
            mine = shard_of(key, count) == index
            if str(output) in seen:
                if mine:
                    bad.append({"source": label, "error": f"output name {output} collides with {seen[str(output)]}"})
                continue
            seen[str(output)] = label
            if mine:
                jobs.append(Job(str(path), clip, str(output), key))
    return jobs, bad


# -- up to date -------------------------------------------------------------------------------------------

def settings_fingerprint(settings: BatchSettings) -> str:
    """What decides an output besides its source: changing any of it makes outputs out of date."""
    keys = {k: getattr(settings, k) for k in ("target", "format", "model", "optimize", "lam", "method", "mapping")}
    keys["version"] = __version__
    if settings.mirror:  # only when on, so outputs made before the option existed stay up to date
        keys["mirror"] = True
    return hashlib.sha1(json.dumps(keys, sort_keys=True, default=str).encode()).hexdigest()[:16]


def sidecar(output: str | Path) -> Path:
    """The hidden file beside an output that records the settings and the source that made it."""
    out = Path(output)
    return out.with_name(f".{out.name}.moma.json")


_HASHES: dict[tuple[str, int, int], str] = {}


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file's bytes (cached while its size and mtime stay the same: one per multi-clip GLB)."""
    st = os.stat(path)
    key = (str(Path(path).resolve()), st.st_size, st.st_mtime_ns)
    if key not in _HASHES:
        _HASHES[key] = _sha256(path)
    return _HASHES[key]


def _sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def output_record(job: Job, fingerprint: str, source_sha256: str) -> dict:
    """What the sidecar of ``job``'s output holds."""
    return {"settings": fingerprint, "source": job.label, "clip": job.clip, "source_sha256": source_sha256}


def up_to_date(job: Job, dependencies: list[str | None], fingerprint: str | None = None) -> bool:
    """The output exists, is newer than its source and dependencies, and its record names these settings
    and this very source (same clip, same content)."""
    out = Path(job.output)
    if not out.is_file():
        return False
    try:
        record = json.loads(sidecar(out).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    if not isinstance(record, dict):
        return False
    if fingerprint is not None and record.get("settings") != fingerprint:
        return False
    try:
        if record.get("clip") != job.clip or record.get("source_sha256") != file_sha256(job.source):
            return False  # made from another file (or clip) that has the same output name
    except OSError:
        return False
    newest = max((Path(d).stat().st_mtime for d in [job.source, *dependencies] if d and Path(d).exists()),
                 default=0.0)
    return out.stat().st_mtime >= newest


# -- temporaries and operator mistakes ---------------------------------------------------------------------

def stale_temporaries(output: str | Path) -> list[Path]:
    """Temporaries :func:`moma_rt.io.atomic.atomic_path` leaves beside ``output`` and its record when the
    writing process is killed (``.<name>.XXXXXXXX.tmp``)."""
    out = Path(output)
    folder = glob.escape(str(out.parent))
    found = []
    for name in (out.name, sidecar(out).name):
        found += [Path(p) for p in glob.glob(os.path.join(folder, glob.escape(f".{name}.") + "*.tmp"))]
    return sorted(found)


def remove_stale_temporaries(outputs: list[str]) -> list[str]:
    """Remove the stale temporaries of ``outputs`` (this shard owns them: shards split outputs)."""
    removed = []
    for output in outputs:
        for tmp in stale_temporaries(output):
            try:
                tmp.unlink()
                removed.append(str(tmp))
            except OSError:
                pass
    return removed


def check_writable_folder(folder: str | Path, what: str = "--out") -> None:
    """Create ``folder`` if needed and prove a file can be written in it, before any work is done."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise MomaError(f"{what} is a file, not a folder", path=folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".moma-write-check.", suffix=".tmp", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise MomaError(f"{what}: cannot write there: {exc.strerror or exc}", path=folder) from None


def check_writable_file(path: str | Path, what: str = "--report") -> None:
    """``path`` can be written (atomically: a temporary beside it, then a rename), before any work."""
    path = Path(path)
    if path.is_dir():
        raise MomaError(f"{what} is a folder, not a file", path=path)
    try:
        check_writable_folder(path.parent, "its folder")
    except MomaError as exc:
        raise MomaError(f"{what}: cannot write the file: {exc}", path=path) from None


def plan_batch(sources: list[str], settings: BatchSettings, shard: tuple[int, int] = (0, 1),
               dependencies: list[str | None] = (), fingerprint: str | None = None) -> Plan:
    """Jobs of this shard split into to-do and up to date (unless ``settings.force``), planning failures,
    and this shard's stale temporaries removed."""
    jobs, bad = plan_jobs(sources, settings.out, settings.format, shard)
    plan = Plan(failed=list(bad), inputs=len(jobs) + len(bad))
    plan.cleaned = remove_stale_temporaries([j.output for j in jobs])
    for job in jobs:
        if not settings.force and up_to_date(job, list(dependencies), fingerprint):
            plan.skipped.append({"source": job.label, "output": job.output, "reason": "up to date"})
        else:
            plan.todo.append(job)
    return plan
