"""Property test: a mutated real BVH either reads or raises a MomaError naming the file; nothing else escapes."""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from moma_rt import Motion, MomaError, ParseError
from moma_rt.io.bvh import read_bvh

from conftest import real_path

SOURCES = (("motions", "cmu", "01_01.bvh"),
           ("motions", "bandai-1", "data", "dataset-1_walk_normal_001.bvh"))
KEEP_FRAMES = 20
# MOMA_FUZZ_EXAMPLES raises the example count for a longer local hunt; the default keeps CI fast.
TOKENS = ["garbage", "nan", "NaN", "-inf", "1e999", "-1e999", "1e-320", "-3", "-1", "0", "7", "{", "}",
          "CHANNELS", "JOINT", "ROOT", "End", "Site", "OFFSET", "MOTION", "Frames:", "Frame", "Time:",
          "99999999999999999999", "0x1F", "1,5", "", "Xposition", "Wrotation", "\t", "é", "\x00"]


def _cut(path) -> bytes:
    """The file's hierarchy and its first KEEP_FRAMES frames, with Frames: set to match."""
    lines = path.read_bytes().split(b"\n")
    head = next(i for i, line in enumerate(lines) if line.strip().lower().startswith(b"frames"))
    out = lines[:head] + [b"Frames: %d" % KEEP_FRAMES, lines[head + 1]] + lines[head + 2:head + 2 + KEEP_FRAMES]
    return b"\n".join(out) + b"\n"


@pytest.fixture(scope="module")
def bases(data):
    return [_cut(real_path(*parts)) for parts in SOURCES]


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


def _mutate(text: bytes, ops) -> bytes:
    lines = text.split(b"\n")
    for kind, a, b, payload in ops:
        if kind == "delete_line" and lines:
            del lines[a % len(lines)]
        elif kind == "duplicate_line" and lines:
            i = a % len(lines)
            lines.insert(i, lines[i])
        elif kind == "replace_token" and lines:
            i = a % len(lines)
            tokens = lines[i].split()
            if tokens:
                tokens[b % len(tokens)] = payload.encode("utf-8")
                lines[i] = b" ".join(tokens)
        elif kind == "replace_value" and lines:
            # Aim at the MOTION block (the last lines), which uniform line picks rarely reach.
            i = max(len(lines) - 1 - a % (KEEP_FRAMES + 3), 0)
            tokens = lines[i].split()
            if tokens:
                tokens[b % len(tokens)] = payload.encode("utf-8")
                lines[i] = b" ".join(tokens)
        elif kind == "random_bytes":
            flat = b"\n".join(lines)
            at = a % (len(flat) + 1)
            lines = (flat[:at] + bytes(payload.encode("latin-1")) + flat[at:]).split(b"\n")
        elif kind == "truncate":
            flat = b"\n".join(lines)
            lines = flat[: a % (len(flat) + 1)].split(b"\n")
    return b"\n".join(lines)


OPS = st.tuples(
    st.sampled_from(["delete_line", "duplicate_line", "replace_token", "replace_value", "random_bytes",
                     "truncate"]),
    st.integers(min_value=0, max_value=10**6),
    st.integers(min_value=0, max_value=10**3),
    st.one_of(st.sampled_from(TOKENS), st.text(alphabet=st.characters(max_codepoint=255), max_size=8)),
)


@pytest.mark.real_data
@settings(max_examples=int(os.environ.get("MOMA_FUZZ_EXAMPLES", "150")), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.integers(min_value=0, max_value=len(SOURCES) - 1), ops=st.lists(OPS, min_size=1, max_size=4))
def test_mutated_bvh_reads_or_raises_moma_error(bases, fuzz_dir, which, ops):
    path = fuzz_dir / "mutant.bvh"
    path.write_bytes(_mutate(bases[which], ops))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # overflow in FK of absurd values is not an error
        try:
            motion = read_bvh(path)
        except MomaError as err:
            assert err.path == str(path)
            if isinstance(err, ParseError):
                assert err.line is not None and err.line >= 1
            return
    assert isinstance(motion, Motion)
    assert np.all(np.isfinite(motion.rotations)) and np.all(np.isfinite(motion.root_positions))


@pytest.mark.real_data
def test_unmutated_cuts_read(bases, fuzz_dir):
    for k, text in enumerate(bases):
        path = fuzz_dir / f"base{k}.bvh"
        path.write_bytes(text)
        assert read_bvh(path).num_frames == KEEP_FRAMES
