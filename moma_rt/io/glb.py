"""The GLB container: a 12-byte header, a JSON chunk, then an optional BIN chunk (glTF 2.0, section 4.4).

:func:`split_glb` checks a container and returns its chunks; :func:`pack_glb` writes one.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

from ..errors import ParseError, UnsupportedFormatError

GLB_MAGIC = b"glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942


def split_glb(data: bytes, path: Path) -> tuple[str, bytes | None]:
    """The JSON text and BIN chunk of a GLB container, with the container checked."""
    if len(data) < 20:
        raise ParseError(f"truncated GLB: {len(data)} bytes", path=path)
    version, length = struct.unpack_from("<II", data, 4)
    if version != 2:
        raise UnsupportedFormatError(f"GLB version {version} is not supported (need 2)", path=path)
    if length > len(data):
        raise ParseError(f"truncated GLB: header says {length} bytes, file has {len(data)}", path=path)
    pos, text, blob = 12, None, None
    while pos + 8 <= length:
        chunk_len, chunk_type = struct.unpack_from("<II", data, pos)
        pos += 8
        if pos + chunk_len > length:
            raise ParseError(f"truncated GLB: chunk at byte {pos - 8} needs {chunk_len} bytes", path=path)
        chunk = data[pos:pos + chunk_len]
        if text is None:
            if chunk_type != CHUNK_JSON:
                raise ParseError("GLB does not start with a JSON chunk", path=path)
            try:
                text = chunk.decode("utf-8")
            except UnicodeDecodeError as e:
                raise ParseError(f"GLB JSON chunk is not UTF-8 (byte {e.start})", path=path) from None
        elif chunk_type == CHUNK_BIN and blob is None:
            blob = chunk
        pos += chunk_len
    if text is None:
        raise ParseError("GLB has no JSON chunk", path=path)
    return text, blob


def pack_glb(doc: dict, blob: bytes) -> bytes:
    """A GLB container: the JSON chunk (space padded) and, when there is data, the BIN chunk (zero padded)."""
    text = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8")
    text += b" " * (-len(text) % 4)
    blob = bytes(blob) + b"\0" * (-len(blob) % 4)
    total = 12 + 8 + len(text) + (8 + len(blob) if blob else 0)
    out = [struct.pack("<4sII", GLB_MAGIC, 2, total), struct.pack("<II", len(text), CHUNK_JSON), text]
    if blob:
        out += [struct.pack("<II", len(blob), CHUNK_BIN), blob]
    return b"".join(out)
