"""Where moma-rt finds the real data folder and its bundled model."""

from __future__ import annotations

import os
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent
REPO_ROOT = PACKAGE_DIR.parent


def data_dir() -> Path:
    """The real-data folder: ``$MOMA_DATA``, else ``../shared/data`` beside the repository root.

    The path may not exist (a fresh clone); callers check.
    """
    env = os.environ.get("MOMA_DATA")
    if env:
        return Path(env).expanduser().resolve()
    return (REPO_ROOT.parent / "shared" / "data").resolve()


def has_data() -> bool:
    """True when the real-data folder exists and holds its manifest or characters."""
    d = data_dir()
    return d.is_dir() and ((d / "characters").is_dir() or (d / "MANIFEST.jsonl").is_file())
