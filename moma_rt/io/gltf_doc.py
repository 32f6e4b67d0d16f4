"""Low-level glTF 2.0 access with validation: the container, buffers, accessors and the node hierarchy.

The JSON (of a ``.gltf`` or of a GLB's JSON chunk) is used as parsed, plain dicts and lists, and every value
is validated before use. (pygltflib's dataclass decoding took about 2 s for robot.glb's 1,900 accessors
against 20 ms for ``json.loads``; the tests load every written file with pygltflib and trimesh.)
Problems raise :class:`~moma_rt.errors.MomaError` subclasses that name the file and a JSON-pointer-like
location such as ``accessors[12]``.
"""

from __future__ import annotations

import base64
import binascii
import json
import os
import re
import stat
from functools import cached_property
from pathlib import Path
from urllib.parse import unquote

import numpy as np

from .. import limits, quat
from ..errors import InvalidDataError, LimitError, MomaError, ParseError, UnsupportedFormatError
from .glb import GLB_MAGIC, split_glb
from .transforms import decompose, trs_matrix

# componentType -> little-endian numpy dtype.
COMPONENT_DTYPES = {5120: np.dtype("<i1"), 5121: np.dtype("<u1"), 5122: np.dtype("<i2"),
                    5123: np.dtype("<u2"), 5125: np.dtype("<u4"), 5126: np.dtype("<f4")}
# accessor type -> (columns, rows); matrices store columns, each padded to 4 bytes.
ACCESSOR_SHAPES = {"SCALAR": (1, 1), "VEC2": (1, 2), "VEC3": (1, 3), "VEC4": (1, 4),
                   "MAT2": (2, 2), "MAT3": (3, 3), "MAT4": (4, 4)}
INTEGER_COMPONENTS = (5121, 5123, 5125)
# Accessors with no bufferView are zero-filled; cap what such a file can make us allocate.
MAX_ZERO_FILL_VALUES = 1 << 26
ZERO_FILL_FACTOR = 4  # zero-filled accessors may total 4x the bytes the file holds ...
ZERO_FILL_FLOOR = 1 << 20  # ... and always 1 MiB
_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")  # file:, http:, C: ... (a relative path has none)
UNSUPPORTED_EXTENSIONS = ("KHR_draco_mesh_compression", "EXT_meshopt_compression", "KHR_meshopt_compression")


def get(obj, name: str, default=None):
    """``obj[name]`` of a JSON object, ``default`` when absent, null, or when ``obj`` is not an object."""
    if not isinstance(obj, dict):
        return default
    value = obj.get(name)
    return default if value is None else value


def is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _pad4(n: int) -> int:
    return (n + 3) & ~3


class GltfDoc:
    """A loaded glTF document plus validated access to its binary data.

    Attributes:
        path: the file.
        gltf: the JSON document (dicts and lists).
        blob: the GLB binary chunk (None for .gltf or a GLB without one).
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.gltf, self.blob = _load(self.path)
        self._buffers: dict[int, bytes] = {}
        self._zero_filled = 0  # bytes of accessors without a bufferView, so far
        self._accessors: dict[int, np.ndarray] = {}
        self.nodes = self.list_of("nodes")
        self.accessors = self.list_of("accessors")
        self.buffer_views = self.list_of("bufferViews")
        self.buffers = self.list_of("buffers")
        self.skins = self.list_of("skins")
        self.meshes = self.list_of("meshes")
        self.animations = self.list_of("animations")
        self._check_asset()
        self.node_parents, self.node_order = self._hierarchy()
        self.node_children = [self.index_list(get(n, "children", []), len(self.nodes), f"nodes[{i}].children")
                              for i, n in enumerate(self.nodes)]

    # -- errors and validated values ---------------------------------------------------------------------

    def error(self, message: str, cls: type[MomaError] = ParseError) -> MomaError:
        return cls(message, path=self.path)

    def list_of(self, name: str) -> list:
        value = get(self.gltf, name, [])
        if not isinstance(value, list):
            raise self.error(f"'{name}' must be an array")
        for i, item in enumerate(value):
            if not isinstance(item, dict):
                raise self.error(f"{name}[{i}] must be an object")
        return value

    def index(self, value, count: int, where: str, *, optional: bool = False) -> int | None:
        """A validated index into an array of ``count`` items; None when optional and absent."""
        if value is None:
            if optional:
                return None
            raise self.error(f"{where} is missing")
        if not is_int(value) or not 0 <= int(value) < count:
            raise self.error(f"{where} = {value!r} is not a valid index (0..{count - 1})")
        return int(value)

    def index_list(self, value, count: int, where: str) -> list[int]:
        if not isinstance(value, (list, tuple)):
            raise self.error(f"{where} must be an array of indices")
        return [self.index(v, count, f"{where}[{k}]") for k, v in enumerate(value)]

    def floats(self, value, n: int, where: str) -> np.ndarray:
        """A finite float vector of length ``n``."""
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise self.error(f"{where} must be {n} numbers") from None
        if arr.shape != (n,) or any(isinstance(v, (bool, str)) for v in value):
            raise self.error(f"{where} must be {n} numbers")
        if not np.all(np.isfinite(arr)):
            raise self.error(f"{where} holds NaN or infinite values", InvalidDataError)
        return arr

    def name_of(self, obj) -> str | None:
        name = get(obj, "name")
        return name if isinstance(name, str) and name else None

    def _check_asset(self) -> None:
        asset = get(self.gltf, "asset")
        version = get(asset, "version")
        if isinstance(version, str) and not version.startswith("2"):
            raise self.error(f"glTF version {version!r} is not supported (need 2.x)", UnsupportedFormatError)
        required = get(self.gltf, "extensionsRequired", [])
        if isinstance(required, list):
            bad = [e for e in required if e in UNSUPPORTED_EXTENSIONS]
            if bad:
                raise self.error(f"compressed meshes ({', '.join(bad)}) are not supported; "
                                 "decompress the file first (e.g. gltf-transform)", UnsupportedFormatError)

    # -- node hierarchy ----------------------------------------------------------------------------------

    def _hierarchy(self) -> tuple[np.ndarray, list[int]]:
        """Parent of each node (-1 for roots) and an order with parents before children."""
        n = len(self.nodes)
        parents = np.full(n, -1, dtype=np.int64)
        children: list[list[int]] = []
        for i, node in enumerate(self.nodes):
            kids = self.index_list(get(node, "children", []), n, f"nodes[{i}].children")
            for c in kids:
                if parents[c] != -1 or c == i:
                    raise self.error(f"nodes[{c}] has more than one parent (nodes[{i}].children)")
                parents[c] = i
            children.append(kids)
        order: list[int] = []
        stack = [i for i in range(n - 1, -1, -1) if parents[i] == -1]
        while stack:
            i = stack.pop()
            order.append(i)
            stack.extend(reversed(children[i]))
        if len(order) != n:
            missing = sorted(set(range(n)) - set(order))
            raise self.error(f"the node hierarchy has a cycle through nodes[{missing[0]}]")
        return parents, order

    def ancestors(self, node: int) -> list[int]:
        """``node`` and its ancestors, nearest first."""
        chain = [node]
        while self.node_parents[chain[-1]] != -1:
            chain.append(int(self.node_parents[chain[-1]]))
        return chain

    def with_ancestors(self, nodes) -> set[int]:
        """``nodes`` and all their ancestors; linear in the nodes visited, however deep the hierarchy."""
        out: set[int] = set()
        for n in nodes:
            while n >= 0 and n not in out:
                out.add(n)
                n = int(self.node_parents[n])
        return out

    def node_trs(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Default translation (3,), rotation (w, x, y, z) and scale (3,) of ``nodes[i]``.

        A node given by ``matrix`` is decomposed (polar rotation, scale from the stretch's diagonal),
        which is exact for the TRS matrices that glTF allows.
        """
        node = self.nodes[i]
        matrix = get(node, "matrix")
        if matrix is not None:
            t, r, s = decompose(self.node_matrix(i)[None])
            return t[0], r[0], s[0]
        t = self.floats(get(node, "translation", [0.0, 0.0, 0.0]), 3, f"nodes[{i}].translation")
        r = self.floats(get(node, "rotation", [0.0, 0.0, 0.0, 1.0]), 4, f"nodes[{i}].rotation")
        s = self.floats(get(node, "scale", [1.0, 1.0, 1.0]), 3, f"nodes[{i}].scale")
        if np.linalg.norm(r) < 1e-6:
            raise self.error(f"nodes[{i}].rotation is a zero quaternion", InvalidDataError)
        return t, quat.normalize(quat.from_xyzw(r)), s

    def node_matrix(self, i: int) -> np.ndarray:
        """Default local 4x4 matrix of ``nodes[i]``."""
        node = self.nodes[i]
        matrix = get(node, "matrix")
        if matrix is not None:
            return self.floats(matrix, 16, f"nodes[{i}].matrix").reshape(4, 4).T.copy()
        t, r, s = self.node_trs(i)
        return trs_matrix(t[None], r[None], s[None])[0]

    def world_matrices(self) -> np.ndarray:
        """Default world 4x4 matrix of every node. (N, 4, 4)"""
        world = np.zeros((len(self.nodes), 4, 4))
        for i in self.node_order:
            local = self.node_matrix(i)
            p = self.node_parents[i]
            world[i] = local if p < 0 else world[p] @ local
        return world

    # -- binary data -------------------------------------------------------------------------------------

    @cached_property
    def held_bytes(self) -> int:
        """Bytes the file really holds: the document, its binary chunk, and each buffer's data URI or file
        (as much of it as byteLength declares), without reading any of them."""
        total = self.path.stat().st_size
        base = self.path.resolve().parent
        for buf in self.buffers:
            uri, length = get(buf, "uri"), get(buf, "byteLength")
            length = int(length) if is_int(length) and length > 0 else 0
            if isinstance(uri, str) and not uri.startswith("data:"):
                try:
                    total += min(length, (base / unquote(uri)).stat().st_size)
                except (OSError, ValueError):
                    pass
        return total

    def buffer(self, i: int) -> bytes:
        """The bytes of ``buffers[i]``: the GLB chunk, a decoded data URI or a file beside the document."""
        if i in self._buffers:
            return self._buffers[i]
        where = f"buffers[{i}]"
        buf = self.buffers[i]
        uri = get(buf, "uri")
        length = get(buf, "byteLength")
        if not is_int(length) or length < 0:
            raise self.error(f"{where}.byteLength is missing or invalid")
        limits.check("max_bytes", length, f"{where}.byteLength {length}", self.path)
        if uri is None:
            if self.blob is None:
                raise self.error(f"{where} has no uri and the file has no binary chunk")
            data = self.blob
        elif not isinstance(uri, str):
            raise self.error(f"{where}.uri must be a string")
        else:
            data = self.read_uri(uri, f"{where}.uri", int(length))
        if len(data) < length:
            raise self.error(f"{where} is truncated: {len(data)} bytes, byteLength says {length}")
        self._buffers[i] = data
        return data

    def read_uri(self, uri: str, where: str, length: int | None = None) -> bytes:
        """The bytes a buffer or image URI names: a base64 ``data:`` URI, or a regular file inside this
        document's own folder (after following links), of at most ``length`` bytes (all of it when None).

        Absolute paths, ``..`` escapes, other schemes (``file:``, ``http:``) and anything that is not a
        regular file (a FIFO, a device such as ``/dev/zero``) are refused, so a hostile file can neither
        read nor leak other files nor block the reader.
        """
        if uri.startswith("data:"):
            limits.check("max_bytes", len(uri) * 3 // 4, f"{where} (a data URI)", self.path)
            return decode_data_uri(uri, self, where)
        name = unquote(uri)
        if _SCHEME.match(uri) or Path(name).is_absolute() or name.startswith(("/", "\\")) or "\0" in name:
            raise self.error(f"{where} = {uri[:80]!r}: only data: URIs and relative paths inside the file's "
                             "folder are read", UnsupportedFormatError)
        base = self.path.resolve().parent
        file = (base / name).resolve()
        if not file.is_relative_to(base):
            raise self.error(f"{where} = {uri[:80]!r} points outside the file's folder; refused",
                             UnsupportedFormatError)
        try:
            st = os.stat(file)
            if not stat.S_ISREG(st.st_mode):
                raise self.error(f"{where}: {file} is not a regular file; refused")
            if length is None:
                length = st.st_size
                limits.check("max_bytes", length, f"{where} ({file}) holds {length} bytes", self.path)
            if st.st_size < length:
                raise self.error(f"{where}: {file} is truncated: {st.st_size} bytes, byteLength says {length}")
            with open(file, "rb") as f:
                return f.read(length)
        except OSError as e:
            raise self.error(f"{where}: cannot read {file}: {e.strerror or e}") from None

    def buffer_view(self, i: int, where: str) -> tuple[bytes, int, int, int | None]:
        """(buffer bytes, byte offset, byte length, byte stride or None) of ``bufferViews[i]``."""
        i = self.index(i, len(self.buffer_views), where)
        bv = self.buffer_views[i]
        bw = f"bufferViews[{i}]"
        b = self.index(get(bv, "buffer"), len(self.buffers), f"{bw}.buffer")
        data = self.buffer(b)
        offset = get(bv, "byteOffset", 0)
        length = get(bv, "byteLength")
        stride = get(bv, "byteStride")
        if not is_int(offset) or offset < 0:
            raise self.error(f"{bw}.byteOffset is invalid")
        if not is_int(length) or length < 0:
            raise self.error(f"{bw}.byteLength is missing or invalid")
        if stride is not None and (not is_int(stride) or not 1 <= stride <= 252):
            raise self.error(f"{bw}.byteStride = {stride!r} is invalid")
        if offset + length > len(data):
            raise self.error(f"{bw} (bytes {offset}..{offset + length}) runs past the end of buffers[{b}] "
                             f"({len(data)} bytes): the file is truncated or corrupt")
        return data, int(offset), int(length), None if stride is None else int(stride)

    def accessor(self, i, where: str) -> np.ndarray:
        """Values of an accessor as a (count, components) array, read-only.

        Floats and normalized integers come back as float64 (checked finite); other integers as int64.
        Matrices come back flattened column-major, as stored. ``where`` names the referring property.
        """
        i = self.index(i, len(self.accessors), where)
        if i in self._accessors:
            return self._accessors[i]
        aw = f"accessors[{i}]"
        acc = self.accessors[i]
        ctype = get(acc, "componentType")
        atype = get(acc, "type")
        count = get(acc, "count")
        if not is_int(ctype) or int(ctype) not in COMPONENT_DTYPES:
            raise self.error(f"{aw}.componentType = {ctype!r} is invalid")
        if not isinstance(atype, str) or atype not in ACCESSOR_SHAPES:
            raise self.error(f"{aw}.type = {atype!r} is invalid")
        if not is_int(count) or count < 0:
            raise self.error(f"{aw}.count = {count!r} is invalid")
        ctype, count = int(ctype), int(count)
        dtype = COMPONENT_DTYPES[ctype]
        cols, rows = ACCESSOR_SHAPES[atype]
        ncomp = cols * rows
        col_bytes = rows * dtype.itemsize if cols == 1 else _pad4(rows * dtype.itemsize)
        elem_bytes = cols * col_bytes
        bv = get(acc, "bufferView")
        if bv is None:
            # Zero-filled (usually with sparse values on top): nothing in the file bounds the count, so all
            # such accessors together may not exceed what the file holds, a few times over.
            self._zero_filled += count * elem_bytes
            budget = max(ZERO_FILL_FLOOR, ZERO_FILL_FACTOR * self.held_bytes)
            if count * ncomp > MAX_ZERO_FILL_VALUES or self._zero_filled > budget:
                raise self.error(f"{aw}.count = {count} has no bufferView and asks for more than the file could "
                                 f"hold ({self._zero_filled} bytes of zero-filled accessors, the file holds "
                                 f"{self.held_bytes})", LimitError)
            values = np.zeros((count, ncomp), dtype=dtype)
        else:
            data, bv_off, bv_len, stride = self.buffer_view(bv, f"{aw}.bufferView")
            stride = elem_bytes if stride is None else stride
            off = get(acc, "byteOffset", 0)
            if not is_int(off) or off < 0:
                raise self.error(f"{aw}.byteOffset is invalid")
            if stride < elem_bytes:
                raise self.error(f"{aw}: byteStride {stride} is smaller than one element ({elem_bytes} bytes)")
            need = off + (stride * (count - 1) + elem_bytes if count else 0)
            if need > bv_len:
                raise self.error(f"{aw} needs {need} bytes but bufferViews[{bv}] holds {bv_len}")
            values = _gather(data, bv_off + off, count, stride, elem_bytes, dtype, cols, rows, col_bytes)
        sparse = get(acc, "sparse")
        if sparse is not None:
            values = values.copy()
            self._apply_sparse(sparse, values, count, dtype, cols, rows, col_bytes, aw)
        if get(acc, "normalized", False) is True and ctype != 5126:
            values = normalized_to_float(values, dtype)
        elif ctype == 5126:
            values = values.astype(np.float64)
            if not np.all(np.isfinite(values)):
                raise self.error(f"{aw} ({where}) holds NaN or infinite values", InvalidDataError)
        else:
            values = values.astype(np.int64)
        values.setflags(write=False)
        self._accessors[i] = values
        return values

    def _apply_sparse(self, sparse, values, count, dtype, cols, rows, col_bytes, aw) -> None:
        n = get(sparse, "count")
        if not is_int(n) or not 1 <= n <= count:
            raise self.error(f"{aw}.sparse.count = {n!r} is invalid")
        ind, val = get(sparse, "indices"), get(sparse, "values")
        if ind is None or val is None:
            raise self.error(f"{aw}.sparse needs indices and values")
        ictype = get(ind, "componentType")
        if not is_int(ictype) or int(ictype) not in INTEGER_COMPONENTS:
            raise self.error(f"{aw}.sparse.indices.componentType = {ictype!r} is invalid")
        idtype = COMPONENT_DTYPES[int(ictype)]
        parts = []
        for part, elem_dtype, c, r, cb in ((ind, idtype, 1, 1, idtype.itemsize), (val, dtype, cols, rows, col_bytes)):
            name = "indices" if part is ind else "values"
            data, bv_off, bv_len, _ = self.buffer_view(get(part, "bufferView"), f"{aw}.sparse.{name}.bufferView")
            off = get(part, "byteOffset", 0)
            if not is_int(off) or off < 0:
                raise self.error(f"{aw}.sparse.{name}.byteOffset is invalid")
            elem = c * cb
            if off + n * elem > bv_len:
                raise self.error(f"{aw}.sparse.{name} runs past its bufferView")
            parts.append(_gather(data, bv_off + off, n, elem, elem, elem_dtype, c, r, cb))
        idx = parts[0][:, 0].astype(np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= count):
            raise self.error(f"{aw}.sparse.indices point outside the accessor (count {count})")
        values[idx] = parts[1]


def _gather(data: bytes, start: int, count: int, stride: int, elem_bytes: int, dtype: np.dtype,
            cols: int, rows: int, col_bytes: int) -> np.ndarray:
    """Read ``count`` strided elements into a (count, cols*rows) array of ``dtype``."""
    ncomp = cols * rows
    if count == 0:
        return np.zeros((0, ncomp), dtype=dtype)
    packed = col_bytes == rows * dtype.itemsize
    if stride == elem_bytes and packed:
        return np.frombuffer(data, dtype=dtype, count=count * ncomp, offset=start).reshape(count, ncomp)
    raw = np.frombuffer(data, dtype=np.uint8, count=stride * (count - 1) + elem_bytes, offset=start)
    rows_of_bytes = np.lib.stride_tricks.as_strided(raw, shape=(count, elem_bytes), strides=(stride, 1))
    # Keep only the meaningful bytes of each (padded) column, then reinterpret.
    keep = np.concatenate([np.arange(c * col_bytes, c * col_bytes + rows * dtype.itemsize) for c in range(cols)])
    return np.ascontiguousarray(rows_of_bytes[:, keep]).view(dtype).reshape(count, ncomp)


def normalized_to_float(values: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """glTF normalized integers to floats (the spec's formulas)."""
    info = np.iinfo(dtype)
    out = values.astype(np.float64) / float(info.max)
    return np.maximum(out, -1.0) if info.min < 0 else out


def decode_data_uri(uri: str, doc: GltfDoc | None = None, where: str = "uri") -> bytes:
    """The bytes of a ``data:...;base64,`` URI."""
    head, sep, payload = uri.partition(",")
    if not sep or not head.endswith(";base64"):
        err = f"{where}: only base64 data URIs are supported"
        raise doc.error(err) if doc else ParseError(err)
    try:
        return base64.b64decode(payload, validate=False)
    except (binascii.Error, ValueError):
        err = f"{where}: invalid base64 data"
        raise doc.error(err) if doc else ParseError(err) from None


def data_uri_mime(uri: str) -> str | None:
    head = uri.partition(",")[0]
    mime = head[5:].split(";")[0]
    return mime or None


def _load(path: Path) -> tuple[dict, bytes | None]:
    try:
        limits.check_file_size(path)
        data = path.read_bytes()
    except OSError as e:
        raise MomaError(f"cannot read file: {e.strerror or e}", path=path) from None
    blob = None
    if data[:4] == GLB_MAGIC:
        text, blob = split_glb(data, path)
    else:
        if path.suffix.lower() == ".glb":
            raise ParseError("not a GLB file (bad magic bytes)", path=path)
        try:
            text = data.decode("utf-8-sig")
        except UnicodeDecodeError as e:
            raise ParseError(f"not UTF-8 JSON: {e.reason} at byte {e.start}", path=path) from None
    limits.check_json_depth(text, path, "the glTF JSON")
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as e:
        raise ParseError(f"invalid JSON: {e.msg}", path=path, line=e.lineno) from None
    except RecursionError:
        raise ParseError("invalid JSON: nested too deeply", path=path) from None
    if not isinstance(raw, dict):
        raise ParseError("the glTF JSON must be an object", path=path)
    return raw, blob
