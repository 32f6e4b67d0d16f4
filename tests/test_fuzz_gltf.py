"""Fuzzing the glTF reader: mutated JSON and mutated GLB bytes either read or raise MomaError, nothing else."""

from __future__ import annotations

import copy
import json
import warnings

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from moma_rt.errors import MomaError
from moma_rt.io.gltf import read_gltf_character, read_gltf_motion

from conftest import real_path

FUZZ = settings(max_examples=75, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

WRONG_VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-3, 3), st.integers(2**31, 2**40), st.floats(allow_nan=True),
    st.text(max_size=4), st.just([]), st.just({}), st.lists(st.integers(-1, 40), max_size=5),
    st.just([float("nan")] * 4),
)


def _paths(node, prefix=()):
    """Every location in a JSON tree, as a tuple of keys and indices."""
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, prefix + (i,))


def _mutate(doc, path, action, value):
    if not path:
        return copy.deepcopy(value) if action == "set" else doc
    parent = doc
    for key in path[:-1]:
        parent = parent[key]
    key = path[-1]
    if action == "delete":
        del parent[key]
    elif action == "index":  # an index that is just out of range, or far out
        parent[key] = value if isinstance(value, int) and not isinstance(value, bool) else 10**6
    else:
        parent[key] = copy.deepcopy(value)  # st.just() hands out one shared object
    return doc


def _read_both(path):
    """Read character and first clip; only MomaError may come out."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for read in (read_gltf_character, read_gltf_motion):
            try:
                read(path)
            except MomaError as e:
                assert str(path) in str(e)


@pytest.fixture(scope="module")
def simple_skin_json():
    return real_path("characters", "khronos", "SimpleSkin.gltf").read_text()


@pytest.fixture(scope="module")
def rigged_figure_bytes():
    return real_path("characters", "khronos", "RiggedFigure.glb").read_bytes()


@FUZZ
@given(data=st.data())
def test_json_mutations(simple_skin_json, tmp_path_factory, data):
    doc = json.loads(simple_skin_json)
    for _ in range(data.draw(st.integers(1, 3), label="mutations")):
        paths = list(_paths(doc))
        path = paths[data.draw(st.integers(0, len(paths) - 1), label="where")]
        action = data.draw(st.sampled_from(["delete", "set", "index"]), label="action")
        value = data.draw(WRONG_VALUES, label="value") if action == "set" else data.draw(
            st.integers(-2, 12), label="index")
        doc = _mutate(doc, path, action, value)
    p = tmp_path_factory.mktemp("fuzz") / "mutant.gltf"
    p.write_text(json.dumps(doc))
    _read_both(p)


@FUZZ
@given(data=st.data())
def test_glb_byte_mutations(rigged_figure_bytes, tmp_path_factory, data):
    raw = bytearray(rigged_figure_bytes)
    json_end = 20 + int.from_bytes(raw[12:16], "little")
    kind = data.draw(st.sampled_from(["truncate", "flip", "flip_json"]), label="kind")
    if kind == "truncate":
        raw = raw[:data.draw(st.integers(0, len(raw) - 1), label="length")]
    else:
        lo, hi = (20, json_end - 1) if kind == "flip_json" else (0, len(raw) - 1)
        for _ in range(data.draw(st.integers(1, 8), label="flips")):
            i = data.draw(st.integers(lo, hi), label="byte")
            raw[i] ^= 1 << data.draw(st.integers(0, 7), label="bit")
    p = tmp_path_factory.mktemp("fuzz") / "mutant.glb"
    p.write_bytes(bytes(raw))
    _read_both(p)
