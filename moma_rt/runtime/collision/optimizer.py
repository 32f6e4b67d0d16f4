"""The shape-aware optimizer: a motion's self-collisions removed by corrections solved window by window.

:func:`optimize_collisions` sets up the clip (reference, planted feet, solve rate), runs the
:class:`~.window.WindowSolver` on the frames at the solve rate, interpolates the corrections in between (a
cubic spline, for sources faster than ``solve_fps``), guards every frame against its input, and reports.
The objective and the solver are described in :mod:`.window`; the settings in :class:`.OptimizerSettings`.

No output frame has more penalised colliding pairs than the same input frame, beyond a slack of
``max(guard_slack, floor(guard_share * n))`` pairs (2 or 10%; 0 turns it off): a frame keeps its correction
(smoothed over time, by the narrowest Gaussian within the jerk budget) only if it passes, else part of it,
scaled down smoothly over its neighbours too (:mod:`.guard`), else it is the input, to the bit
(``CollisionReport.kept`` says which). The report counts exactly the motion it returns.

No output has more than ``jerk_cap`` (1.08) times its input's joint jerk: over it, the guard's ramps are
closed over short gaps and widened, then the whole correction is scaled down, and a clip that still cannot
meet it is the input (:func:`.clip._jerk_capped`, round 8).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace

import numpy as np

from ...character import Character
from ...errors import InvalidDataError
from ...motion import Motion
from ._blas import single_thread_blas
from .detect import CollisionModel
from .parts import default_variable_joints
from .penalty import FaceObjective
from .budget import SourceAnchor
from .clip import _all_frames, _pairs_removed
from .report import KEPT_INPUT, CollisionReport, FrameCounter, frame_collisions
from .settings import OptimizerSettings
from .vertex_baseline import VertexObjective
from .window import WindowSolver, window_objective

__all__ = ["CollisionReport", "OptimizerSettings", "frame_collisions", "optimize_collisions", "window_objective_at"]


def optimize_collisions(motion: Motion, character: Character, *, reference: Motion | None = None,
                        settings: OptimizerSettings | None = None, model: CollisionModel | None = None,
                        variable_joints=None, foot_joints=None, joint_groups=None, rest_pose=None,
                        excluded_pairs=None, neighbour_hops: int = 2, rest_margin: float = 0.0,
                        source: SourceAnchor | None = None, **options) -> tuple[Motion, CollisionReport]:
    """Remove self-collisions of a skinned character from a motion, staying close to a reference.

    Args:
        motion: the clip on ``character``'s skeleton to repair.
        character: the skinned character.
        reference: whose joint positions to stay close to (same skeleton and frames); default ``motion``.
        settings: an :class:`OptimizerSettings`; ``options`` (its field names: ``lam``, ``method``,
            ``window``, ...) replace some of its values. Unknown names are an error.
        model: a prebuilt :class:`CollisionModel` (then joint_groups, rest_pose, excluded_pairs,
            neighbour_hops and rest_margin are ignored).
        variable_joints: joint indices or names the optimizer may rotate; default the non-leaf joints that
            are not fingers.
        foot_joints: joint indices or names of the feet whose ground contacts are kept (the foot term and the
            planted-leg freeze); default ``Skeleton.foot_joints`` (by name). The Retargeter passes the rig's
            toe or foot slots (``retargeter.foot_joints``).
        joint_groups, rest_pose, excluded_pairs, neighbour_hops, rest_margin: see :class:`CollisionModel`.
        source: the source clip's joint positions on this skeleton (:class:`~.budget.SourceAnchor`, the
            Retargeter's :func:`~moma_rt.runtime.retargeter.source_anchor`): the output's MSE against it stays
            within ``settings.source_budget`` of the input's, the unit chosen per clip (the ladder). Without
            it, ``penalty_scale`` alone.

    Returns:
        The optimised motion (same skeleton, frames, root and translations) and a :class:`CollisionReport`.
    """
    settings = OptimizerSettings.from_options(settings, **options)
    with single_thread_blas():
        return _optimize(motion, character, reference, settings, model, variable_joints, foot_joints,
                         dict(joint_groups=joint_groups, rest_pose=rest_pose, excluded_pairs=excluded_pairs,
                              neighbour_hops=neighbour_hops, rest_margin=rest_margin), source)


def _checked_inputs(motion: Motion, character: Character, reference: Motion | None) -> Motion:
    if not character.has_mesh:
        raise InvalidDataError(f"character {character.name!r} has no mesh; the shape stage needs one")
    nj = character.skeleton.num_joints
    if motion.skeleton.num_joints != nj:
        raise InvalidDataError(f"motion has {motion.skeleton.num_joints} joints, character "
                               f"{character.name!r} has {nj}")
    reference = motion if reference is None else reference
    if reference.num_frames != motion.num_frames or reference.skeleton.num_joints != nj:
        raise InvalidDataError("reference must have the motion's frames and joints")
    return reference


def resolve_variable_joints(skeleton, variable_joints) -> np.ndarray:
    """Variable joint indices, ascending, from indices or names; default :func:`default_variable_joints`."""
    if variable_joints is None:
        return default_variable_joints(skeleton)
    return _joint_indices(skeleton, variable_joints, "variable_joints")


def resolve_foot_joints(skeleton, foot_joints) -> np.ndarray:
    """Foot joint indices, ascending, from indices or names; default ``Skeleton.foot_joints``."""
    if foot_joints is None:
        return skeleton.foot_joints()
    return _joint_indices(skeleton, foot_joints, "foot_joints")


def _joint_indices(skeleton, joints, what: str) -> np.ndarray:
    try:
        out = np.unique(np.array([skeleton.index(v) if isinstance(v, str) else int(v) for v in joints],
                                 dtype=np.int64))
    except KeyError as exc:
        raise InvalidDataError(f"{what}: {exc.args[0]}") from None
    if out.size and (out.min() < 0 or out.max() >= skeleton.num_joints):
        raise InvalidDataError(f"{what} name joints outside 0..{skeleton.num_joints - 1}")
    return out


def make_objective(model: CollisionModel, variable: np.ndarray, settings: OptimizerSettings):
    """The penalty of ``settings.method`` on ``model``."""
    if settings.method == "face":
        return FaceObjective(model, settings.sigma, settings.pair_set, variable, settings.reach)
    return VertexObjective(model, settings.sigma, variable)


def planted_feet(motion: Motion, height: float, contact_height: float, feet: np.ndarray | None = None) -> np.ndarray:
    """(T, J) bool: the foot joints (default ``Skeleton.foot_joints``) within ``contact_height`` heights of
    their lowest point in the clip (the definition ``metrics.foot_skate`` uses)."""
    pos = motion.fk()[1]
    out = np.zeros(pos.shape[:2], dtype=bool)
    feet = motion.skeleton.foot_joints() if feet is None else np.asarray(feet, dtype=np.int64)
    if feet.size:
        up = pos[:, feet, 1] / height
        out[:, feet] = (up - up.min(axis=0, keepdims=True)) < contact_height
    return out


def _solver(motion, character, reference, settings, model, variable, keys, feet=None) -> WindowSolver:
    counter = FrameCounter(model, character, motion, variable)
    base_pos = motion.fk()[1]
    ref_pos = reference.fk()[1]
    # Root-aligned reference: the reference's pose moved onto the motion's root.
    target = (ref_pos - ref_pos[:, :1] + base_pos[:, :1]) * counter.scale
    planted = planted_feet(motion, model.height, settings.contact_height, feet)
    return WindowSolver(counter, make_objective(model, variable, settings), target, planted, keys,
                        settings.solved())


# Heights squared: a source budget with less room than this holds a correction to 1e-5 of the height (RMS).
NO_ROOM = 1e-10


@dataclass
class _Attempt:
    """One solve of the clip at one unit: the solver, ``_all_frames``' output, its time per frame, the
    penalised pairs it removes, and whether it was over the source budget before :func:`.clip._source_capped`
    scaled it down."""
    solver: WindowSolver
    frames: tuple
    ms: np.ndarray
    removed: int
    over_budget: bool


def _attempt(motion, character, reference, settings: OptimizerSettings, model, variable, feet, keys,
             budget, shared: WindowSolver | None) -> _Attempt:
    """Solve the clip once with ``settings`` (the input's counts shared with an earlier attempt's solver)."""
    solver = _solver(motion, character, reference, settings, model, variable, keys, feet)
    if shared is not None:
        # The input frames' counts are the same at every unit: count each once.
        solver.input_count, solver.input_fie, solver._input_lower = \
            shared.input_count, shared.input_fie, shared._input_lower
    solver.run()
    setup = time.perf_counter()
    frames = _all_frames(solver, motion.num_frames, settings.solved(), budget)
    nt = motion.num_frames
    span, per_key = _key_spans(keys, nt)
    ms = solver.ms[span] / per_key + (time.perf_counter() - setup) * 1e3 / max(nt, 1)
    return _Attempt(solver, frames, ms, _pairs_removed(solver, frames), bool(frames[5]))


def _key_spans(keys: np.ndarray, nt: int) -> tuple[np.ndarray, np.ndarray]:
    """Each frame's key frame (the last at or before it) and how many frames that key frame covers: a key
    frame's time and iterations are spread over the frames up to the next one. -> (T,), (T,)"""
    span = np.searchsorted(keys, np.arange(nt), side="right") - 1
    return span, np.bincount(span, minlength=keys.shape[0])[span]


def _ladder(first: _Attempt, solve, settings: OptimizerSettings) -> tuple[_Attempt, list[_Attempt]]:
    """The unit chosen per clip (``settings.ladder_down`` / ``ladder_up``): from ``first`` (at
    ``penalty_scale``), lower units while the output was over the source budget, or higher ones while it was
    within it and removed less than ``removal_goal``; of those tried, the one that removes the most pairs
    (all within the budget after :func:`.clip._source_capped`), the lower unit on a tie.
    -> the chosen attempt, every attempt"""
    tried = [first]
    if first.over_budget:
        for factor in settings.ladder_down:
            tried.append(solve(settings.penalty_scale * factor))
            if not tried[-1].over_budget:
                break
    elif settings.ladder_up:
        # Every input frame counted in full once: only the climb needs the clip's total.
        solver = first.solver
        total = max(sum(solver.input_pairs(t) for t in range(solver.counter.motion.num_frames)), 1)
        for factor in settings.ladder_up:
            if tried[-1].over_budget or tried[-1].removed >= settings.removal_goal * total:
                break
            tried.append(solve(settings.penalty_scale * factor))
    units = [a.solver.settings.penalty_scale for a in tried]
    best = max(range(len(tried)), key=lambda i: (tried[i].removed, -units[i]))
    return tried[best], tried


def _optimize(motion, character, reference, settings: OptimizerSettings, model, variable_joints, foot_joints,
              model_options: dict, source: SourceAnchor | None = None) -> tuple[Motion, CollisionReport]:
    reference = _checked_inputs(motion, character, reference)
    load = os.getloadavg()
    if model is None:
        model = CollisionModel(character, **model_options)
    variable = resolve_variable_joints(character.skeleton, variable_joints)
    feet = resolve_foot_joints(character.skeleton, foot_joints)
    nt = motion.num_frames
    step = settings.step(motion.fps)
    keys = np.unique(np.concatenate([np.arange(0, nt, step), [nt - 1]])).astype(np.int64)
    budget, source_base = None, None
    if source is not None and settings.source_budget is not None and nt:
        if source.positions.shape[:2] != (nt, character.skeleton.num_joints):
            raise InvalidDataError(f"the source anchor has {source.positions.shape[:2]} frames and joints, the "
                                   f"motion ({nt}, {character.skeleton.num_joints})")
        source_base = source.mse(motion.fk()[1])
        budget = (source, source_base * (1.0 + settings.source_budget))
    settings = settings.with_unit(budget is not None)
    # A clip the retarget returns exactly (its own rig) leaves the budget no room: the input, unsolved.
    no_room = budget is not None and budget[1] - source_base < NO_ROOM
    if no_room:
        variable = variable[:0]

    first = _attempt(motion, character, reference, settings, model, variable, feet, keys, budget, None)

    def solve(unit: float) -> _Attempt:
        return _attempt(motion, character, reference, replace(settings, penalty_scale=unit), model, variable,
                        feet, keys, budget, first.solver)

    chosen, tried = (first, [first]) if budget is None or no_room else _ladder(first, solve, settings)
    solver = chosen.solver
    delta, kept, after, fie_a, capped, _, budget_label = chosen.frames
    budget_label = "input" if no_room else budget_label
    counter = solver.counter
    start = time.perf_counter()
    out_rot = np.stack([counter.rotations(t, delta[t]) if kept[t] != KEPT_INPUT else motion.rotations[t]
                        for t in range(nt)]) if nt else motion.rotations.copy()
    span, per_key = _key_spans(keys, nt)
    iters = sum(a.solver.iterations[span] for a in tried) / per_key
    evals = sum(a.solver.evaluations[span] for a in tried) / per_key
    first_pairs = np.zeros(nt, dtype=np.int64)
    first_pairs[keys] = first.solver.first_pairs
    ms = sum(a.ms for a in tried) + (time.perf_counter() - start) * 1e3 / max(nt, 1)
    result = replace(motion, rotations=out_rot)
    # Motion normalises its quaternions, which is not idempotent in floating point: frames given back
    # unchanged are the input's to the bit, and every frame exactly what the report counted.
    object.__setattr__(result, "rotations", out_rot)
    before, fie_b = solver.input_count, solver.input_fie
    if settings.measure:
        # The input's counts where the guard did not need them (not timed).
        rest = np.flatnonzero((before < 0) | np.isnan(fie_b))
        if rest.size:
            before[rest], fie_b[rest] = frame_collisions(model, character, motion, frames=rest)
        back = kept == KEPT_INPUT
        after[back], fie_a[back] = before[back], fie_b[back]
    else:
        before, fie_b = np.zeros(nt, dtype=np.int64), np.zeros(nt)
        after, fie_a = np.zeros(nt, dtype=np.int64), np.zeros(nt)
    detections = sum(a.solver.detections for a in tried)
    ladder = tuple((a.solver.settings.penalty_scale, a.removed, a.over_budget) for a in tried)
    source_mse = None
    if budget is not None:
        source_mse = (source_base, budget[0].mse(result.fk()[1]))
    report = CollisionReport(settings.method, before.copy(), after, fie_b.copy(), fie_a, ms, iters, evals,
                             detections, first_pairs, load, kept, solver.settings, capped,
                             budget_label, ladder, source_mse)
    return result, report


def window_objective_at(motion: Motion, character: Character, first: int, length: int = 1, *,
                        model: CollisionModel | None = None, variable_joints=None,
                        history: np.ndarray | None = None, settings: OptimizerSettings | None = None,
                        **options):
    """The objective the optimizer minimises for frames ``first .. first + length - 1`` of ``motion``
    (every frame a key frame), pair sets detected at the input pose: for tests and inspection.

    Args:
        history: corrections of the two frames before, in heights (h, J, 3); default none.

    Returns:
        ``fun(x) -> (value, gradient)`` over the flattened increments (length * n * 3,), n, and the penalty
        pairs of each frame.
    """
    settings = OptimizerSettings.from_options(settings, **options)
    if model is None:
        model = CollisionModel(character)
    variable = resolve_variable_joints(character.skeleton, variable_joints)
    settings = settings.with_unit(False)
    ks = np.arange(length)
    solver = _solver(motion, character, motion, settings, model, variable, np.arange(first, first + length))
    for k in ks.tolist():
        solver.detect(k)
    frames = solver.prepare(ks)
    nj = character.skeleton.num_joints
    history = np.zeros((0, nj, 3)) if history is None else np.asarray(history, dtype=np.float64)
    fun = window_objective(frames, history, solver.objective, solver.settings)
    return fun, variable.shape[0], [solver.pairs[k] for k in ks.tolist()]
