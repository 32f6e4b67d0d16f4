"""Torch eager inference on a checkpoint, for speed comparisons with onnxruntime on the same weights.

The runtime never imports torch; benchmarks and ``moma-eval`` come here (lazily) for the torch side.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .train import load_checkpoint


def eager_runner(checkpoint: str | Path, threads: int | None = None) -> Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
    """A function running the checkpoint's model in torch eager mode, inference only.

    Args:
        checkpoint: a moma-train checkpoint.
        threads: torch intra-op threads (set process-wide, as onnxruntime's are set per session).

    Returns:
        ``run(rotations, source_mask, target_static) -> rotations_out`` on numpy arrays.
    """
    if threads:
        torch.set_num_threads(int(threads))
    model, _ = load_checkpoint(checkpoint)

    def run(rotations: np.ndarray, source_mask: np.ndarray, target_static: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return model(torch.from_numpy(rotations), torch.from_numpy(source_mask),
                         torch.from_numpy(target_static)).numpy()

    return run
