"""Shape-aware stage: self-collision detection on skinned meshes and the face-based optimizer (numpy, scipy).

    >>> from moma_rt.runtime.collision import optimize_collisions
    >>> fixed, report = optimize_collisions(motion, character)          # lam=... or settings=...

See docs/collision.md for the method and its measurements.
"""

from __future__ import annotations

from .detect import CollisionModel
from .optimizer import optimize_collisions
from .parts import default_variable_joints, face_joints, looks_like_finger
from .report import CollisionReport, frame_collisions
from .settings import DEFAULT_LAMBDA, OptimizerSettings

__all__ = ["CollisionModel", "CollisionReport", "DEFAULT_LAMBDA", "OptimizerSettings", "default_variable_joints",
           "face_joints", "frame_collisions", "looks_like_finger", "optimize_collisions"]
