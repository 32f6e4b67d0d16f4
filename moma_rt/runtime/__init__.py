"""The torch-free runtime: onnxruntime serving, the Retargeter, the collision optimizer, metrics, CLI.

Nothing under ``moma_rt.runtime`` imports torch.
"""

from __future__ import annotations

__all__ = ["optimize_collisions"]


def __getattr__(name: str):
    # The optimizer loads on first use, so importing the runtime stays light.
    if name == "optimize_collisions":
        from .collision import optimize_collisions
        return optimize_collisions
    raise AttributeError(f"module 'moma_rt.runtime' has no attribute {name!r}")
