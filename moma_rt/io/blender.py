"""Blender as a separate program: FBX output (:func:`write_fbx`, :func:`glb_to_fbx`) and any script run in it
(:func:`run_blender`).

Blender (GPL-3.0) is never imported into this process: it runs as a child process, either a ``blender``
executable (``blender -b --factory-startup --python-exit-code 1 --python SCRIPT -- ARGS``) or a Python
interpreter that has the ``bpy`` module (``python SCRIPT ARGS``; ``pip install bpy`` needs Python 3.11 and
numpy < 2, so it lives in a venv of its own). That keeps moma-rt's licence and its numpy apart from
Blender's, and a Blender crash costs only the child.

Which Blender: the ``MOMA_BLENDER`` environment variable (a path or a command name; a name that starts with
``python`` is an interpreter with bpy, anything else a Blender executable), else ``blender`` on ``PATH``.
Without one, :class:`~moma_rt.errors.OptionalDependencyError` says how to get one.

FBX is written through moma-rt's own GLB: the motion baked on the character is written as a GLB to a
temporary folder, Blender imports it (``import_scene.gltf``) and exports FBX (``export_scene.fbx``, options
in :mod:`moma_rt.io.blender_fbx`), and the file is moved into place atomically: on any failure no file (or
the old one) is left at the output path.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

from ..errors import MomaError, OptionalDependencyError
from .atomic import atomic_path

__all__ = ["Blender", "BlenderError", "find_blender", "run_blender", "glb_to_fbx", "write_fbx", "ENV",
           "INSTALL_HINT", "FBX_SCRIPT"]

ENV = "MOMA_BLENDER"
INSTALL_HINT = ("install Blender (4.2 or later, https://www.blender.org/download/) and put `blender` on PATH, "
                "or make a Python 3.11 venv with `pip install bpy`; then set MOMA_BLENDER to the blender "
                "executable or to that venv's python. Blender is GPL-3.0 and installed separately; "
                "moma-rt does not bundle it")
FBX_SCRIPT = Path(__file__).with_name("blender_fbx.py")
DEFAULT_TIMEOUT = 600.0  # seconds for one Blender run
STDERR_TAIL_LINES = 12
STDERR_TAIL_CHARS = 1500
FBX_MAGIC = b"Kaydara FBX Binary"


class BlenderError(MomaError):
    """Blender was found but the run failed: it crashed, timed out, or its script raised."""


@dataclass(frozen=True)
class Blender:
    """A way to run Blender: ``kind`` is ``"blender"`` (the application) or ``"python"`` (an interpreter
    with the ``bpy`` module); ``executable`` is its resolved path."""

    executable: str
    kind: str

    def command(self, script: str | Path, args: Sequence[str]) -> list[str]:
        """The command line that runs ``script`` with ``args`` in this Blender."""
        if self.kind == "python":
            return [self.executable, str(script), *map(str, args)]
        return [self.executable, "-b", "--factory-startup", "--python-exit-code", "1", "--python", str(script),
                "--", *map(str, args)]


def fbx_fps(fps: float) -> float:
    """The frame rate the FBX gets: a rate within 1e-4 (relative) of a whole number is that number (a BVH
    frame time of 0.0333333 s is 30 fps, which FBX stores as a standard time mode), others stay as they are
    (29.97 is a custom rate)."""
    whole = round(float(fps))
    return float(whole) if whole >= 1 and abs(fps - whole) <= 1e-4 * fps else float(fps)


def _kind_of(executable: str) -> str:
    return "python" if Path(executable).name.lower().startswith("python") else "blender"


def find_blender(env: Mapping[str, str] | None = None) -> Blender:
    """The Blender to run: ``MOMA_BLENDER`` (path or command name), else ``blender`` on ``PATH``.

    Raises:
        OptionalDependencyError: none found, or ``MOMA_BLENDER`` names nothing runnable (says how to get one).
    """
    env = os.environ if env is None else env
    given = env.get(ENV, "").strip()
    if given:
        found = shutil.which(given, path=env.get("PATH"))
        if found is None:
            what = "is not an executable file" if Path(given).exists() else "does not exist"
            raise OptionalDependencyError(f"{ENV}={given} {what}; {INSTALL_HINT}")
        return Blender(found, _kind_of(given))
    found = shutil.which("blender", path=env.get("PATH"))
    if found is None:
        raise OptionalDependencyError(f"writing FBX needs Blender, and none was found ({ENV} is not set and "
                                      f"`blender` is not on PATH): {INSTALL_HINT}")
    return Blender(found, "blender")


def _tail(text: bytes) -> str:
    lines = text.decode("utf-8", "replace").strip().splitlines()
    tail = "\n".join(lines[-STDERR_TAIL_LINES:])
    return tail[-STDERR_TAIL_CHARS:]


def run_blender(script: str | Path, args: Sequence[str], *, path: str | Path | None = None,
                timeout: float = DEFAULT_TIMEOUT, blender: Blender | None = None) -> subprocess.CompletedProcess:
    """Run ``script`` in Blender with ``args`` and wait for it (at most ``timeout`` seconds).

    ``path`` is the file the run is about; errors name it.

    Raises:
        OptionalDependencyError: no Blender (see :func:`find_blender`).
        BlenderError: the run timed out, could not start, or exited non-zero (its stderr's last lines are in
            the message).
    """
    blender = blender or find_blender()
    cmd = blender.command(script, args)
    try:
        proc = subprocess.run(cmd, capture_output=True, timeout=timeout, check=False, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired as e:
        tail = _tail(e.stderr or e.stdout or b"")
        raise BlenderError(f"Blender ({blender.executable}) gave no answer in {timeout:g} s"
                           + (f"; its last output:\n{tail}" if tail else ""), path=path) from None
    except OSError as e:
        raise BlenderError(f"cannot start Blender ({blender.executable}): {e.strerror or e}", path=path) from None
    if proc.returncode != 0:
        tail = _tail(proc.stderr) or _tail(proc.stdout)
        how = (f"was killed by signal {-proc.returncode}" if proc.returncode < 0
               else f"failed (exit status {proc.returncode})")
        raise BlenderError(f"Blender ({blender.executable}) {how}" + (f":\n{tail}" if tail else ""), path=path)
    return proc


def glb_to_fbx(glb: str | Path, fbx: str | Path, *, fps: float, clip_name: str | None = None,
               timeout: float = DEFAULT_TIMEOUT, blender: Blender | None = None) -> dict:
    """Convert a GLB with a skinned character and its first animation into FBX through Blender (atomic).

    Args:
        glb: a GLB moma-rt wrote (the animation to export is its first).
        fbx: output path; written only when Blender succeeded and the file is an FBX.
        fps: the animation's frame rate (Blender keys frames, so the scene is set to it before the import;
            a rate within 1e-4 of a whole number is rounded to it, :func:`fbx_fps`).
        clip_name: the FBX take's name (default: the GLB's first animation's name).

    Returns:
        What the Blender side reports: bones, meshes, frames, the take's name, Blender's version.

    Raises:
        OptionalDependencyError: no Blender. BlenderError: Blender failed (naming ``fbx``).
    """
    fbx = Path(fbx)
    blender = blender or find_blender()
    with tempfile.TemporaryDirectory(prefix="moma-fbx-") as tmp:
        out = Path(tmp) / "out.fbx"
        result = Path(tmp) / "result.json"
        options = {"fps": fbx_fps(fps), "clip_name": clip_name}
        run_blender(FBX_SCRIPT, [str(glb), str(out), str(result), json.dumps(options)], path=fbx, timeout=timeout,
                    blender=blender)
        try:
            info = json.loads(result.read_text(encoding="utf-8"))
            with out.open("rb") as f:
                magic = f.read(len(FBX_MAGIC))
        except (OSError, ValueError):
            raise BlenderError("Blender exited without writing the FBX", path=fbx) from None
        if magic != FBX_MAGIC:
            raise BlenderError("Blender wrote something that is not a binary FBX", path=fbx)
        with atomic_path(fbx) as final:
            shutil.copyfile(out, final)
    return info


def write_fbx(character, motion, path: str | Path, clip_name: str | None = None,
              timeout: float = DEFAULT_TIMEOUT) -> dict:
    """Write ``motion`` on the skinned ``character`` as FBX at ``path`` (atomically), through Blender.

    The GLB :func:`moma_rt.io.gltf.write_glb` would write is what Blender converts, so the FBX holds the same
    character (mesh, skin, materials of a source GLB) and the clip as its one take, keyed on every frame.

    Raises:
        OptionalDependencyError: no Blender found (checked before any work).
        InvalidDataError: the motion does not fit the character. BlenderError: Blender failed.
    """
    from .gltf_write import write_glb

    path = Path(path)
    blender = find_blender()
    name = clip_name or motion.name or "retargeted"
    with tempfile.TemporaryDirectory(prefix="moma-fbx-") as tmp:
        glb = Path(tmp) / f"{path.stem or 'clip'}.glb"
        try:
            write_glb(character, motion, glb, clip_name=name)
        except MomaError as e:  # name the output the caller asked for, not our temporary file
            e.path = None
            raise e.with_path(path)
        return glb_to_fbx(glb, path, fps=motion.fps, clip_name=name, timeout=timeout, blender=blender)
