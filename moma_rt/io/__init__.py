"""Reading and writing motion and characters. Formats are chosen by file extension.

| extension            | read                    | write              |
|----------------------|-------------------------|--------------------|
| .bvh                 | Motion                  | Motion             |
| .glb, .gltf          | Character, Motion (clip)| GLB: character + clip |
| .npz                 | Motion (lossless)       | Motion             |
| .txt, .json          | Motion (DeepMimic)      |                    |
| .fbx                 | Character, Motion (take)| through Blender: character + clip |

I/O knows nothing of the network or the optimizer.
"""

from __future__ import annotations

from pathlib import Path

from ..character import Character
from ..errors import MomaError, UnsupportedFormatError
from ..motion import Motion

MOTION_EXTENSIONS = (".bvh", ".glb", ".gltf", ".fbx", ".npz", ".txt", ".json")
CHARACTER_EXTENSIONS = (".glb", ".gltf", ".fbx", ".bvh", ".npz")


def _suffix(path: Path) -> str:
    return path.suffix.lower()


def _check_exists(path: Path) -> None:
    if not path.exists():
        raise MomaError("file not found", path=path)
    if not path.is_file():
        raise MomaError("not a file", path=path)


def load_motion(path: str | Path, clip: str | int | None = None, **options) -> Motion:
    """Read a clip from BVH, glTF/GLB or FBX (``clip`` by name or index, first by default), NPZ or DeepMimic."""
    path = Path(path)
    _check_exists(path)
    ext = _suffix(path)
    if ext == ".bvh":
        from .bvh import read_bvh
        return read_bvh(path, **options)
    if ext in (".glb", ".gltf"):
        from .gltf import read_gltf_motion
        return read_gltf_motion(path, clip=clip, **options)
    if ext == ".fbx":
        from .fbx import read_fbx_motion
        return read_fbx_motion(path, clip=clip, **options)
    if ext == ".npz":
        from .npz import load_npz_motion
        return load_npz_motion(path)
    if ext in (".txt", ".json"):
        from .deepmimic import read_deepmimic
        return read_deepmimic(path, **options)
    raise UnsupportedFormatError(f"unknown motion file type {ext!r}; expected one of {MOTION_EXTENSIONS}",
                                 path=path)


def load_character(path: str | Path, **options) -> Character:
    """Read a character: a skinned glTF/GLB or FBX, or a BVH/NPZ skeleton (no mesh, so no shape stage)."""
    path = Path(path)
    _check_exists(path)
    ext = _suffix(path)
    if ext in (".glb", ".gltf"):
        from .gltf import read_gltf_character
        return read_gltf_character(path, **options)
    if ext == ".fbx":
        from .fbx import read_fbx_character
        return read_fbx_character(path, **options)
    if ext in (".bvh", ".npz"):
        m = load_motion(path, **options)
        return Character(m.skeleton, name=path.stem, source_path=str(path))
    if ext in (".txt", ".json"):
        m = load_motion(path, **options)
        return Character(m.skeleton, name=path.stem)
    raise UnsupportedFormatError(f"unknown character file type {ext!r}; expected one of "
                                 f"{CHARACTER_EXTENSIONS}", path=path)


def list_clips(path: str | Path) -> list[str]:
    """Names of the animation clips in a file (one entry for single-clip formats)."""
    path = Path(path)
    _check_exists(path)
    if _suffix(path) in (".glb", ".gltf"):
        from .gltf import list_gltf_clips
        return list_gltf_clips(path)
    if _suffix(path) == ".fbx":
        from .fbx import list_fbx_clips
        return list_fbx_clips(path)
    return [path.stem]


def save_motion(motion: Motion, path: str | Path, character: Character | None = None, **options) -> Path:
    """Write ``motion`` as BVH, NPZ, GLB or FBX (GLB and FBX need the skinned ``character`` it animates; FBX
    needs Blender, see :mod:`moma_rt.io.blender`).

    Writes are atomic: on any failure no file (or the old one) is left at ``path``.
    """
    path = Path(path)
    ext = _suffix(path)
    if ext == ".bvh":
        from .bvh_write import write_bvh
        write_bvh(motion, path, **options)
    elif ext == ".npz":
        from .npz import save_npz_motion
        save_npz_motion(motion, path)
    elif ext == ".glb":
        if character is None:
            raise UnsupportedFormatError("writing a GLB needs the character the motion animates", path=path)
        from .gltf_write import write_glb
        write_glb(character, motion, path, **options)
    elif ext == ".fbx":
        if character is None:
            raise UnsupportedFormatError("writing an FBX needs the character the motion animates", path=path)
        from .blender import write_fbx
        write_fbx(character, motion, path, **options)
    else:
        raise UnsupportedFormatError(f"cannot write {ext!r}; use .bvh, .glb, .fbx or .npz", path=path)
    return path
