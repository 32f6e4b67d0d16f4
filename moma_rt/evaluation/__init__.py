"""``moma-eval``: protocols P1 to P4 (docs/evaluation.md) on a data folder, as Markdown tables, JSON and plots.

    >>> from moma_rt.evaluation import main
    >>> main(["--quick", "--model", "tiny.onnx", "--out", "eval_out"])

- :mod:`.selection`: the held-out split, the written-down plan, pair classes from slot sets;
- :mod:`.protocols`: P1 (real ground truth across skeletons), P2 (masked reconstruction), P3 (shape-aware,
  Table 1/2 and Table 5), P4 (speed);
- :mod:`.tables`: Markdown; :mod:`.plots`: PNG through matplotlib (imported lazily);
- :mod:`.cli`: the command. Definitions and caveats: docs/evaluation.md.
"""

from __future__ import annotations

from .cli import main
from .selection import classify_pair, limbs

__all__ = ["classify_pair", "limbs", "main"]
