"""The machine's numpy fp32 matmul rate beside every benchmark's timings (``moma_rt.evaluation.machine``;
``python benchmarks/machine.py`` prints it)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from moma_rt.evaluation.machine import describe, matmul_gflops  # noqa: E402

__all__ = ["describe", "matmul_gflops"]

if __name__ == "__main__":
    print(describe())
