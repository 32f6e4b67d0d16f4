"""Run a block with the BLAS libraries of numpy and scipy held to one thread.

scipy's L-BFGS-B calls BLAS/LAPACK on matrices of a few dozen rows. OpenBLAS then wakes its thread pool on
every call, and on a busy 2-core machine that costs milliseconds per iteration. Measured on this machine
(66 variables, other work running): 8.9 ms per iteration with OpenBLAS's default threads, 0.13 ms with one.
The library cannot set ``OPENBLAS_NUM_THREADS`` after numpy is loaded, so this finds the bundled OpenBLAS
builds and sets their thread count for the duration, restoring it after. Where no such library is found
(another BLAS, another platform) it does nothing.
"""

from __future__ import annotations

import ctypes
import glob
import os
from contextlib import contextmanager
from functools import lru_cache


@lru_cache(maxsize=1)
def _controls() -> tuple[tuple[object, object], ...]:
    found = []
    try:
        import numpy
        import scipy
    except ImportError:  # pragma: no cover - both are dependencies
        return ()
    dirs = [os.path.join(os.path.dirname(os.path.dirname(m.__file__)), f"{m.__name__}.libs")
            for m in (numpy, scipy)]
    for d in dirs:
        for path in glob.glob(os.path.join(d, "*openblas*")):
            try:
                lib = ctypes.CDLL(path)
            except OSError:
                continue
            for suffix in ("64_", ""):
                set_ = getattr(lib, f"scipy_openblas_set_num_threads{suffix}", None)
                get_ = getattr(lib, f"scipy_openblas_get_num_threads{suffix}", None)
                if set_ is not None and get_ is not None:
                    found.append((set_, get_))
                    break
    return tuple(found)


@contextmanager
def single_thread_blas():
    """Context manager: numpy's and scipy's OpenBLAS use one thread inside the block."""
    saved = []
    for set_, get_ in _controls():
        try:
            saved.append((set_, int(get_())))
            set_(1)
        except Exception:  # noqa: BLE001 - a foreign library must never break the optimizer
            continue
    try:
        yield
    finally:
        for set_, n in saved:
            try:
                set_(n)
            except Exception:  # noqa: BLE001
                pass
