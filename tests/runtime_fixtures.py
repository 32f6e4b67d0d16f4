"""Fixtures shared by the runtime tests: a tiny exported model, the default model, subprocess helpers.

The tiny model is trained for a few steps with ``tests/data/tiny_config.json`` and exported, once per test
session (cached under pytest's base temp folder, so every module that imports the fixture shares it). Its
quality is irrelevant; it follows the ONNX contract like the real model does.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from moma_rt.paths import REPO_ROOT, data_dir, has_data

TINY_CONFIG = REPO_ROOT / "tests" / "data" / "tiny_config.json"
DEFAULT_MODEL = REPO_ROOT / "models" / "moma_default.onnx"
NO_DEFAULT_MODEL = (f"the default model {DEFAULT_MODEL} does not exist yet (it is still training); "
                    "tests of the shipped model are skipped")


def run(args: list[str], *, cwd: str | Path | None = None, env: dict | None = None,
        timeout: float = 300) -> subprocess.CompletedProcess:
    """Run a command, capturing text output; ``env`` entries are added to this process's environment."""
    full_env = dict(os.environ)
    full_env.update(env or {})
    return subprocess.run(args, cwd=str(cwd or REPO_ROOT), env=full_env, capture_output=True, text=True,
                          timeout=timeout)


def build_tiny_model(folder: Path) -> Path:
    """Train the tiny configuration for 4 steps into ``folder`` and export ``folder/tiny.onnx``."""
    folder.mkdir(parents=True, exist_ok=True)
    model = folder / "tiny.onnx"
    if model.is_file():
        return model
    env = {"MOMA_DATA": str(data_dir())}
    train = run([sys.executable, "-m", "moma_rt.export.train", "--config", str(TINY_CONFIG), "--out", str(folder),
                 "--max-steps", "4"], env=env)
    assert train.returncode == 0, f"moma-train failed:\n{train.stdout}\n{train.stderr}"
    export = run([sys.executable, "-m", "moma_rt.export.onnx", str(folder / "best.pt"), "-o", str(model)], env=env)
    assert export.returncode == 0, f"moma-export-onnx failed:\n{export.stdout}\n{export.stderr}"
    assert model.is_file()
    return model


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory) -> Path:
    """A freshly trained and exported tiny model (.onnx); skips without torch or without the real data."""
    pytest.importorskip("torch", reason="torch is not installed: the tiny test model cannot be trained")
    if not has_data():
        pytest.skip(f"real data folder not found at {data_dir()}: the tiny test model cannot be trained")
    return build_tiny_model(tmp_path_factory.getbasetemp() / "moma_tiny_model")


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_model) -> Path:
    """The checkpoint the tiny model was exported from."""
    return tiny_model.parent / "best.pt"


@pytest.fixture(scope="session")
def default_model() -> Path:
    """The shipped default model in the checkout; skips while it does not exist."""
    if not DEFAULT_MODEL.is_file():
        pytest.skip(NO_DEFAULT_MODEL)
    return DEFAULT_MODEL
