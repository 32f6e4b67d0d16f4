"""moma-rt's own lossless motion format: one ``.npz`` (numpy zip) holding the skeleton and the clip.

Keys (format version 1, key ``moma_rt_npz``):

| key               | shape, dtype        |
|-------------------|---------------------|
| moma_rt_npz       | () int, = 1         |
| names             | (J,) unicode        |
| parents           | (J,) int64          |
| rest_offsets      | (J, 3) float64      |
| rest_rotations    | (J, 4) float64      |
| end_site_parents  | (E,) int64          |
| end_site_offsets  | (E, 3) float64      |
| rotations         | (T, J, 4) float64   |
| root_positions    | (T, 3) float64      |
| translations      | (T, J, 3) float64, only when the motion has them |
| fps               | () float64          |
| name              | () unicode          |

Nothing is pickled: files load with ``allow_pickle=False``.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from .. import limits
from ..errors import InvalidDataError, MomaError, ParseError, UnsupportedFormatError
from ..motion import Motion
from ..skeleton import Skeleton
from .atomic import atomic_path

FORMAT_KEY = "moma_rt_npz"
FORMAT_VERSION = 1

_REQUIRED = ("names", "parents", "rest_offsets", "rest_rotations", "end_site_parents", "end_site_offsets",
             "rotations", "root_positions", "fps", "name")


def save_npz_motion(motion: Motion, path: str | Path) -> None:
    """Write ``motion`` losslessly to ``path`` (atomically; uncompressed, so saving is fast)."""
    sk = motion.skeleton
    arrays = {
        FORMAT_KEY: np.array(FORMAT_VERSION, dtype=np.int64),
        "names": np.array(sk.names, dtype=np.str_).reshape(-1),
        "parents": np.asarray(sk.parents, dtype=np.int64),
        "rest_offsets": np.asarray(sk.rest_offsets, dtype=np.float64),
        "rest_rotations": np.asarray(sk.rest_rotations, dtype=np.float64),
        "end_site_parents": np.asarray(sk.end_site_parents, dtype=np.int64),
        "end_site_offsets": np.asarray(sk.end_site_offsets, dtype=np.float64).reshape(-1, 3),
        "rotations": np.asarray(motion.rotations, dtype=np.float64),
        "root_positions": np.asarray(motion.root_positions, dtype=np.float64),
        "fps": np.array(motion.fps, dtype=np.float64),
        "name": np.array(motion.name, dtype=np.str_),
    }
    if motion.translations is not None:
        arrays["translations"] = np.asarray(motion.translations, dtype=np.float64)
    with atomic_path(path) as tmp:
        # A file object, not a name: np.savez would append ".npz" to the temporary name.
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)


def _get(data, key: str, path: Path, dtype_kind: str, ndim: int) -> np.ndarray:
    try:
        a = data[key]
    except KeyError:
        raise ParseError(f"missing key {key!r}", path=path) from None
    except ValueError as err:  # an object array that would need pickle
        raise ParseError(f"key {key!r} cannot be read without pickle: {err}", path=path) from None
    except (zipfile.BadZipFile, OSError, EOFError) as err:
        raise ParseError(f"key {key!r} is corrupt: {err}", path=path) from None
    if a.dtype.kind not in dtype_kind:
        raise ParseError(f"key {key!r} has dtype {a.dtype}, expected kind {dtype_kind!r}", path=path)
    if a.ndim != ndim:
        raise ParseError(f"key {key!r} has shape {a.shape}, expected {ndim} dimensions", path=path)
    return a


def _member_header(archive: zipfile.ZipFile, info: zipfile.ZipInfo) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype an ``.npy`` member declares, from its header alone."""
    with archive.open(info) as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
    return shape, dtype


def _check_sizes(path: Path) -> None:
    """Bound what the archive would make us allocate before any member is read: each member's inflated
    size (as the zip directory declares it; reading stops there) and its array header's shape and bytes,
    and the clip's frames and joints (see :mod:`moma_rt.limits`)."""
    limits.check_file_size(path)
    if not zipfile.is_zipfile(path):
        return  # np.load says what it is
    with zipfile.ZipFile(path) as archive:
        shapes, inflated = {}, 0
        for info in archive.infolist():
            key = info.filename.removesuffix(".npy")
            if key not in _REQUIRED + ("translations",):
                continue  # never read
            inflated += info.file_size
            limits.check("max_bytes", inflated, f"the members read inflate to {inflated} bytes or more", path)
            try:
                shape, dtype = _member_header(archive, info)
            except (ValueError, OSError, EOFError, zipfile.BadZipFile, RuntimeError) as err:
                raise ParseError(f"key {key!r} has no readable array header: {err}", path=path) from None
            nbytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
            limits.check("max_bytes", nbytes, f"key {key!r} declares shape {shape} ({nbytes} bytes)", path)
            shapes[key] = shape
    rot = shapes.get("rotations")
    if rot is not None and len(rot) == 3:
        limits.check_clip(int(rot[0]), int(rot[1]), path)
    names = shapes.get("names")
    if names is not None and len(names) == 1:
        limits.check("max_joints", int(names[0]), f"the skeleton has {int(names[0])} joints", path)


def load_npz_motion(path: str | Path) -> Motion:
    """Read a motion written by :func:`save_npz_motion`; arrays come back exactly as saved.

    Raises:
        ParseError: not a zip / npz, a corrupt member, a missing key, a wrong dtype or shape.
        UnsupportedFormatError: an npz that is not moma-rt's, or a newer format version.
        InvalidDataError: NaN or infinite values, or arrays that do not form a valid skeleton and motion.
        Each names the file.
    """
    path = Path(path)
    try:
        _check_sizes(path)
        data = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise MomaError("file not found", path=path) from None
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as err:
        raise ParseError(f"not a readable .npz file: {err}", path=path) from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise ParseError("holds a single .npy array, not a moma-rt motion archive", path=path)
    with data:
        if FORMAT_KEY not in data.files:
            raise UnsupportedFormatError(f"not a moma-rt motion file (no {FORMAT_KEY!r} key); keys: "
                                         f"{sorted(data.files)[:8]}", path=path)
        version = _get(data, FORMAT_KEY, path, "iu", 0)
        if int(version) != FORMAT_VERSION:
            raise UnsupportedFormatError(f"format version {int(version)} is not supported (this moma-rt "
                                         f"reads version {FORMAT_VERSION})", path=path)
        names = _get(data, "names", path, "U", 1)
        parents = _get(data, "parents", path, "iu", 1)
        rest_offsets = _get(data, "rest_offsets", path, "f", 2)
        rest_rotations = _get(data, "rest_rotations", path, "f", 2)
        end_parents = _get(data, "end_site_parents", path, "iu", 1)
        end_offsets = _get(data, "end_site_offsets", path, "f", 2)
        rotations = _get(data, "rotations", path, "f", 3)
        root_positions = _get(data, "root_positions", path, "f", 2)
        fps = _get(data, "fps", path, "f", 0)
        name = _get(data, "name", path, "U", 0)
        translations = _get(data, "translations", path, "f", 3) if "translations" in data.files else None
    j, t = names.shape[0], rotations.shape[0]
    expected = {"parents": (parents, (j,)), "rest_offsets": (rest_offsets, (j, 3)),
                "rest_rotations": (rest_rotations, (j, 4)), "rotations": (rotations, (t, j, 4)),
                "root_positions": (root_positions, (t, 3)),
                "end_site_offsets": (end_offsets, (end_parents.shape[0], 3))}
    if translations is not None:
        expected["translations"] = (translations, (t, j, 3))
    for key, (a, shape) in expected.items():
        if a.shape != shape:
            raise ParseError(f"key {key!r} has shape {a.shape}, expected {shape}", path=path)
    for key, a in (("rest_offsets", rest_offsets), ("rest_rotations", rest_rotations),
                   ("end_site_offsets", end_offsets), ("rotations", rotations),
                   ("root_positions", root_positions), ("fps", fps), ("translations", translations)):
        if a is not None and not np.all(np.isfinite(a)):
            raise InvalidDataError(f"key {key!r} holds NaN or infinite values", path=path)
    try:
        skeleton = Skeleton(tuple(str(n) for n in names), parents, rest_offsets, rest_rotations, end_parents,
                            end_offsets)
        motion = Motion(skeleton, rotations, root_positions, float(fps), translations, str(name))
    except MomaError as err:
        raise err.with_path(path) from None
    # The constructors renormalise quaternions, which can move the last bit of an already unit quaternion.
    # Where the saved values are unit to rounding, put them back so a round trip is exact.
    if _same_to_rounding(skeleton.rest_rotations, rest_rotations):
        frozen = np.ascontiguousarray(rest_rotations, dtype=np.float64)
        frozen.setflags(write=False)
        object.__setattr__(skeleton, "rest_rotations", frozen)
    if _same_to_rounding(motion.rotations, rotations):
        object.__setattr__(motion, "rotations", np.array(rotations, dtype=np.float64))
    return motion


def _same_to_rounding(normalised: np.ndarray, saved: np.ndarray) -> bool:
    return normalised.shape == saved.shape and bool(np.all(np.abs(normalised - saved) <= 1e-14))
