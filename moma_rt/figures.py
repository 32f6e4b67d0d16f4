"""matplotlib for the tools (``moma-eval``'s plots, ``moma-rt preview``'s contact sheets), loaded on first use.

matplotlib is a tools dependency (the ``dev`` extra), not a runtime one: nothing imports it until a figure is
drawn, and a missing matplotlib is a clear :class:`MomaError`. Figures are written atomically.
"""

from __future__ import annotations

from pathlib import Path

from .errors import MomaError
from .io.atomic import atomic_path


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display), or a MomaError saying how to get it."""
    try:
        import matplotlib
    except ImportError:
        raise MomaError("the plots need matplotlib, which is not installed: pip install 'moma-rt[dev]' "
                        "(or pass --no-plots)") from None
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    """Write a figure as PNG atomically and close it."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi, bbox_inches="tight")
    pyplot().close(fig)
    return path
