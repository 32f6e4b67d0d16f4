"""moma-rt: skinned motion retargeting with masked pose modelling (MoMa), on a CPU.

    >>> import moma_rt
    >>> result = moma_rt.Retargeter().retarget("walk.bvh", "hero.glb")

The package root holds what both sides share (maths, data types, I/O, the super-skeleton); ``moma_rt.runtime``
serves models with onnxruntime and never imports torch; ``moma_rt.export`` trains and exports with torch.
"""

from __future__ import annotations

from .character import Character
from .errors import (ClipNotFoundError, InvalidDataError, LimitError, MappingError, MissingSkinError,
                     ModelError, MomaError, ParseError, UnsupportedFormatError)
from .io import list_clips, load_character, load_motion, save_motion
from .motion import Motion
from .skeleton import Skeleton
from .version import __version__

__all__ = [
    "Character", "ClipNotFoundError", "InvalidDataError", "LimitError", "MappingError", "MissingSkinError", "ModelError",
    "MomaError", "Motion", "ParseError", "Skeleton", "UnsupportedFormatError", "list_clips",
    "load_character", "load_motion", "save_motion", "retarget_copy", "Retargeter", "__version__",
]


def __getattr__(name: str):
    # Heavier pieces load on first use, so `import moma_rt` stays light.
    if name == "retarget_copy":
        from .baseline import retarget_copy
        return retarget_copy
    if name == "Retargeter":
        from .runtime.retargeter import Retargeter
        return Retargeter
    raise AttributeError(f"module 'moma_rt' has no attribute {name!r}")
