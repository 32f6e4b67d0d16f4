"""What this machine can do, printed beside every timing (benchmarks, ``moma-eval``): machines of this kind differ up to
3x, so goals are stated as ratios or as shares of the numpy fp32 matmul rate measured in the same run."""

from __future__ import annotations

import os
import time

import numpy as np


def matmul_gflops(n: int = 1024, seconds: float = 1.0) -> float:
    """Best-of-repeats numpy float32 ``n x n @ n x n`` rate in GFLOP/s (2 n^3 operations per product)."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    a @ b  # warm-up: threads started, pages touched
    best = float("inf")
    end = time.perf_counter() + seconds
    while True:
        t = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t)
        if time.perf_counter() > end:
            break
    return 2.0 * n ** 3 / best / 1e9


def describe(gflops: float | None = None) -> str:
    """One line: the matmul rate, the cores and the load average."""
    gflops = matmul_gflops() if gflops is None else gflops
    one, five, _ = os.getloadavg()
    return (f"machine: numpy fp32 matmul {gflops:.0f} GFLOP/s, {os.cpu_count()} cores, "
            f"load average {one:.2f} {five:.2f}")
