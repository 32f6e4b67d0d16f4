"""Manifests: one JSON object per line, one job per line, so that one batch covers many targets.

    {"source": "clips/walk.bvh", "target": "chars/hero.glb"}
    {"source": "clips/soldier.glb", "clip": "Run", "target": "chars/ogre.glb", "out": "out/ogre",
     "format": "bvh", "mapping": "ogre_map.json", "options": {"optimize": false, "lambda": 0.5, "method": "copy"}}

``source`` is required; every other key falls back to the run's own settings (``--target``, ``--out``,
``--format``, ``--mapping``, ``--no-optimize``, ``--lambda``, ``--method``). A source is a file, folder or glob
as on the command line; ``clip`` picks one animation of a glTF/GLB/FBX source (without it, every clip).
Relative paths are relative to the manifest's folder, so a manifest travels with the files it names. Blank
lines and lines starting with ``#`` are skipped. A malformed line stops the run before any work, with the
manifest's path and the line number; a source that cannot be read fails on its own, as on the command line.

:func:`plan_requests` plans any list of :class:`Request` (the command line's sources are one request) with
the same rules as :func:`moma_rt.runtime.batch_plan.plan_batch`: shards, the up-to-date rule with each
job's own settings and dependencies, output-name collisions across the whole run, stale temporaries.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

from ..errors import MomaError
from ..io import list_clips
from .batch_plan import (FORMATS, BatchSettings, Job, Plan, _clean, plan_jobs, remove_stale_temporaries,
                         settings_fingerprint, shard_of, up_to_date)

KEYS = ("source", "target", "out", "clip", "mapping", "format", "options")
OPTIONS = ("optimize", "lambda", "method")
METHODS = ("moma", "copy")
MULTI_CLIP_SUFFIXES = (".glb", ".gltf", ".fbx")


class ManifestError(MomaError):
    """A manifest line that is not a job: bad JSON, unknown or missing keys, wrong types or values."""


@dataclass(frozen=True)
class Request:
    """Sources to retarget with one set of settings (a manifest line, or the command line's sources)."""

    sources: tuple[str, ...]
    settings: BatchSettings
    clip: str | None = None   # only this animation of the source
    where: str = ""           # "jobs.jsonl:12" for a manifest line


def _resolve(folder: Path, value: str) -> str:
    p = Path(value).expanduser()
    return str(p if p.is_absolute() else folder / p)


def _text(obj: dict, key: str, fail: Callable[[str], ManifestError]) -> str | None:
    value = obj.get(key)
    if value is None:
        return None
    if not isinstance(value, str) or not value:
        raise fail(f"{key!r} must be a non-empty string, got {value!r}")
    return value


def parse_line(obj, defaults: BatchSettings, folder: Path, fail: Callable[[str], ManifestError]) -> Request:
    """One manifest line (already JSON-decoded) as a :class:`Request`; ``fail(message)`` makes the error."""
    if not isinstance(obj, dict):
        raise fail(f"a line must be a JSON object, got {type(obj).__name__}")
    unknown = sorted(set(obj) - set(KEYS))
    if unknown:
        raise fail(f"unknown key(s) {', '.join(map(repr, unknown))}; a line may hold {', '.join(KEYS)}")
    source = _text(obj, "source", fail)
    if source is None:
        raise fail("'source' is missing")
    changes: dict = {}
    for key in ("target", "out", "mapping"):
        value = _text(obj, key, fail)
        if value is not None:
            changes[key] = _resolve(folder, value)
    fmt = _text(obj, "format", fail)
    if fmt is not None:
        if fmt not in FORMATS:
            raise fail(f"'format' must be one of {', '.join(FORMATS)}, got {fmt!r}")
        changes["format"] = fmt
    options = obj.get("options", {})
    if not isinstance(options, dict):
        raise fail(f"'options' must be an object, got {options!r}")
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        raise fail(f"unknown option(s) {', '.join(map(repr, unknown))}; options are {', '.join(OPTIONS)}")
    if "optimize" in options:
        if not isinstance(options["optimize"], bool):
            raise fail(f"option 'optimize' must be true or false, got {options['optimize']!r}")
        changes["optimize"] = options["optimize"]
    if "lambda" in options:
        lam = options["lambda"]
        if isinstance(lam, bool) or not isinstance(lam, (int, float)) or not 0.0 < lam < 1.0:
            raise fail(f"option 'lambda' must be a number in (0, 1), got {lam!r}")
        changes["lam"] = float(lam)
    if "method" in options:
        if options["method"] not in METHODS:
            raise fail(f"option 'method' must be one of {', '.join(METHODS)}, got {options['method']!r}")
        changes["method"] = options["method"]
    settings = replace(defaults, **changes)
    if not settings.target:
        raise fail("no 'target' on this line and no --target for the run")
    if not Path(settings.target).is_file():
        raise fail(f"target character {settings.target} not found")
    clip = obj.get("clip")
    if clip is not None and (not isinstance(clip, str) or not clip):
        raise fail(f"'clip' must be a non-empty string, got {clip!r}")
    source = _resolve(folder, source)
    if clip is not None and (Path(source).suffix.lower() not in MULTI_CLIP_SUFFIXES or any(c in source for c in "*?[")):
        raise fail(f"'clip' names an animation of one glTF/GLB/FBX file; {source} is not one")
    return Request((source,), settings, clip)


def read_manifest(path: str | Path, defaults: BatchSettings) -> list[Request]:
    """The jobs of a JSON-lines manifest, each line's settings filled in from ``defaults``.

    Raises :class:`ManifestError` naming the manifest and the line for the first line that is not a job.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ManifestError("manifest not found", path=path) from None
    except UnicodeDecodeError as exc:
        raise ManifestError(f"not UTF-8 text ({exc.reason})", path=path) from None
    except OSError as exc:
        raise ManifestError(f"cannot read the manifest: {exc.strerror or exc}", path=path) from None
    requests = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue

        def fail(message: str, number=number) -> ManifestError:
            return ManifestError(message, path=path, line=number)

        try:
            obj = json.loads(line)
        except ValueError as exc:
            raise fail(f"not a JSON object: {exc}") from None
        requests.append(replace(parse_line(obj, defaults, path.parent, fail), where=f"{path}:{number}"))
    if not requests:
        raise ManifestError("the manifest holds no jobs", path=path)
    return requests


def plan_requests(requests: list[Request], shard: tuple[int, int],
                  dependencies: Callable[[BatchSettings], list[str | None]], force: bool = False) -> Plan:
    """The shard's work over every request: jobs (each carrying its request's settings) grouped by target,
    outputs already up to date, failures while planning (an input that cannot be listed, a clip a file does
    not hold, two jobs writing one output), and this shard's stale temporaries removed."""
    index, count = shard
    plan = Plan()
    jobs: list[Job] = []
    owner: dict[str, str] = {}  # output -> the label of the job writing it
    deps: dict[int, tuple[list, str]] = {}
    for req in requests:
        s = req.settings
        listed, bad = plan_jobs(list(req.sources), s.out, s.format, shard)
        if req.clip is not None:
            wanted = [j for j in listed if j.clip == req.clip]
            key = Path(req.sources[0]).stem + "__" + _clean(req.clip)  # as plan_jobs keys it
            if not wanted and not bad and shard_of(key, count) == index:
                held = list_clips(req.sources[0]) if Path(req.sources[0]).is_file() else []
                bad = [{"source": f"{req.sources[0]}#{req.clip}",
                        "error": f"{req.sources[0]}: holds no clip named {req.clip!r} "
                                 f"(it holds {', '.join(map(repr, held)) or 'none'})"}]
            listed = wanted
        plan.failed += [entry | ({"line": req.where} if req.where else {}) for entry in bad]
        for job in listed:
            where = os.path.abspath(job.output)
            if where in owner:
                plan.failed.append({"source": job.label, "error": f"output name {job.output} collides with "
                                                                  f"{owner[where]}"})
                continue
            owner[where] = job.label
            jobs.append(replace(job, settings=s))
            if id(s) not in deps:
                deps[id(s)] = (dependencies(s), settings_fingerprint(s))
    plan.inputs = len(jobs) + len(plan.failed)
    plan.cleaned = remove_stale_temporaries([j.output for j in jobs])
    for job in jobs:
        dep, fingerprint = deps[id(job.settings)]
        if not force and up_to_date(job, dep, fingerprint):
            plan.skipped.append({"source": job.label, "output": job.output, "reason": "up to date"})
        else:
            plan.todo.append(job)
    plan.todo.sort(key=lambda j: j.settings.target)  # stable: each worker mostly keeps one target loaded
    return plan
