"""What the optimizer did, and the one way frames are posed, skinned and counted (solver, guard, report)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ... import quat
from ...character import Character
from ...motion import Motion
from .settings import OptimizerSettings

# CollisionReport.kept: what an output frame is.
KEPT_SOLVED, KEPT_INPUT, KEPT_CHECKED = 0, 2, 3


@dataclass
class CollisionReport:
    """What the optimizer did, per frame.

    Attributes:
        method: "face" or "vertex".
        collisions_before: penalised colliding face pairs of the input. (T,) int
        collisions_after: the same for the output. (T,) int
        fie_before: percentage of faces in penalised collisions, input. (T,)
        fie_after: the same for the output. (T,)
        ms_per_frame: wall time of the optimisation (detections, solves, the guard), each window's time
            spread evenly over the frames it committed. (T,)
        iterations: L-BFGS-B iterations per frame, each window's spread over its committed frames. (T,)
        evaluations: objective evaluations per frame, spread the same way. (T,)
        detections: detections run per frame. (T,)
        penalty_pairs: colliding pairs the variables can separate at the frame's first detection. (T,) int
        load: ``os.getloadavg()`` at the start, as the timing context.
        kept: what each output frame is: 0 its whole correction (solved, smoothed over time, and between
            solved frames interpolated), 3 part of it (scaled down by the guard, see :mod:`.guard`), 2 the
            input frame (every scale had more penalised pairs than the input beyond the guard's slack, or none was
            needed). (T,) int
        settings: the settings the optimizer ran with (``settings.lam`` is the λ used).
        jerk_capped: what the jerk cap did to the clip (``settings.jerk_cap``): "" nothing (the output was
            within it), "closed ramp xF" (the guard again with its gaps closed, its ramps F times as wide),
            "scaled A" (the whole correction times A, guarded again) or "input" (the clip given back).
        source_capped: what the source budget did (``settings.source_budget``, with a source given): ""
            nothing, "scaled A" or "input", as for the jerk cap.
        ladder: the units tried (``settings.ladder_*``), in order: (unit, penalised pairs removed, whether
            the output was over the source budget before it was scaled down).
        source_mse: the input's and the output's MSE against the source (heights squared), given one.
    """

    method: str
    collisions_before: np.ndarray
    collisions_after: np.ndarray
    fie_before: np.ndarray
    fie_after: np.ndarray
    ms_per_frame: np.ndarray
    iterations: np.ndarray
    evaluations: np.ndarray
    detections: np.ndarray
    penalty_pairs: np.ndarray
    load: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0))
    kept: np.ndarray | None = None
    settings: OptimizerSettings | None = None
    jerk_capped: str = ""
    source_capped: str = ""
    ladder: tuple = ()
    source_mse: tuple[float, float] | None = None

    @property
    def lam(self) -> float:
        """The λ the optimizer used."""
        return (self.settings or OptimizerSettings()).lam

    def summary(self) -> dict[str, float]:
        """Means over frames, and how many output frames kept part of their correction or the input."""
        kept = np.zeros(self.ms_per_frame.shape[0], dtype=np.int64) if self.kept is None else self.kept
        settings = self.settings or OptimizerSettings()
        return dict(method=self.method, lam=self.lam, penalty_scale=settings.penalty_scale,
                    frames=int(self.ms_per_frame.shape[0]),
                    collisions_before=float(np.mean(self.collisions_before)),
                    collisions_after=float(np.mean(self.collisions_after)),
                    fie_before=float(np.mean(self.fie_before)), fie_after=float(np.mean(self.fie_after)),
                    ms_per_frame=float(np.mean(self.ms_per_frame)),
                    iterations=float(np.mean(self.iterations)), detections=float(np.mean(self.detections)),
                    frames_checked=int(np.sum(kept == KEPT_CHECKED)),
                    frames_input=int(np.sum(kept == KEPT_INPUT)), jerk_capped=self.jerk_capped,
                    source_capped=self.source_capped, source_budget=settings.source_budget,
                    units_tried=[float(u) for u, _, _ in self.ladder],
                    source_mse_change=(None if self.source_mse is None or not self.source_mse[0] > 0 else
                                       float(100.0 * (self.source_mse[1] / self.source_mse[0] - 1.0))))


class FrameCounter:
    """Poses, skins and detects single frames of a motion: the one route by which the solver, the guard and
    :func:`frame_collisions` count, so a frame's count depends on its rotations alone, to the bit.

    Args:
        model: the character's ``CollisionModel``.
        character: the skinned character.
        motion: the clip (its root positions and translations are used as they are).
        variable: the variable joints the increments of :meth:`rotations` act on. (n,)
    """

    def __init__(self, model, character: Character, motion: Motion, variable: np.ndarray | None = None) -> None:
        self.model = model
        self.character = character
        self.motion = motion
        self.variable = np.zeros(0, dtype=np.int64) if variable is None else np.asarray(variable, dtype=np.int64)
        self.scale = 1.0 / model.height
        self.translations = motion.local_translations()
        self.detections = 0

    def rotations(self, t: int, delta: np.ndarray | None) -> np.ndarray:
        """Frame ``t``'s local rotations with increments ``delta`` (n, 3) on the variable joints; the input's
        own array when there are none. -> (J, 4)"""
        base = self.motion.rotations[t]
        if delta is None or not np.any(delta):
            return base
        out = base.copy()
        out[self.variable] = quat.mul(base[self.variable], quat.from_rotvec(delta))
        return out

    def vertices(self, t: int, rotations: np.ndarray) -> np.ndarray:
        """Posed vertices of frame ``t`` under local ``rotations`` (J, 4), in heights. -> (V, 3)"""
        tr = None if self.translations is None else self.translations[t]
        wr, wp = self.motion.skeleton.fk(rotations, self.motion.root_positions[t], tr)
        return self.character.skin_frame(quat.to_matrix(wr), wp * self.scale, self.scale)

    def detect(self, t: int, rotations: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The model's candidates and hits at frame ``t`` under ``rotations``, and the vertices."""
        x = self.vertices(t, rotations)
        self.detections += 1
        cand, hit = self.model.detect(x)
        return cand, hit, x

    def count(self, t: int, rotations: np.ndarray) -> tuple[int, float]:
        """Penalised colliding pairs and FIE (percent) of frame ``t`` under ``rotations``."""
        cand, hit, _ = self.detect(t, rotations)
        return hit_counts(self.model, cand, hit)

    def at_least(self, t: int, rotations: np.ndarray, k: int) -> tuple[int, bool]:
        """``CollisionModel.count_at_least`` of frame ``t``: pairs found (up to k), and whether that is all."""
        self.detections += 1
        return self.model.count_at_least(self.vertices(t, rotations), k)


def hit_counts(model, cand: np.ndarray, hit: np.ndarray) -> tuple[int, float]:
    """Penalised colliding pairs and FIE (percent) of a detection's candidates and hits."""
    return int(np.count_nonzero(hit)), 100.0 * float(model.faces_in_pairs(cand[hit]).mean())


def frame_collisions(model, character: Character, motion: Motion, frames=None) -> tuple[np.ndarray, np.ndarray]:
    """Penalised colliding pairs and FIE (percent) per frame of a motion on the full mesh. -> (T,), (T,)

    Every frame is posed and skinned on its own (:class:`FrameCounter`), as the optimizer counts it.

    Args:
        frames: frame indices to measure, (N,); default all. The results then have shape (N,).
    """
    counter = FrameCounter(model, character, motion)
    frames = np.arange(motion.num_frames) if frames is None else np.asarray(frames, dtype=np.int64).reshape(-1)
    counts = np.zeros(frames.shape[0], dtype=np.int64)
    fie = np.zeros(frames.shape[0])
    for k, t in enumerate(frames.tolist()):
        counts[k], fie[k] = counter.count(t, motion.rotations[t])
    return counts, fie
