"""The clip's corrections once every key frame is solved: smoothed over time within the jerk budget, the legs
of planted feet brought back, guarded against the input over the whole clip (:mod:`.guard`), and held under
the jerk cap (round 8). :func:`_all_frames` is what :func:`~.optimizer.optimize_collisions` calls after
:meth:`~.window.WindowSolver.run`; everything here works on the solver's solved increments and counts, and
needs no file format or network.
"""

from __future__ import annotations

import numpy as np

from ... import quat
from .guard import ClipGuard, frame_increments, ramp_envelope, smooth_increments
from .report import KEPT_CHECKED, KEPT_INPUT, KEPT_SOLVED
from .settings import OptimizerSettings
from .window import WindowSolver

# Rounds of scaling the whole correction down to the jerk cap and guarding it again (_jerk_capped).
CAP_ROUNDS = 2
# Ramp widths, as multiples of the settings' own, tried before the whole correction is scaled down.
CAP_RAMP_FACTORS = (1.0, 2.0, 3.0)
# A ramp candidate within the cap that removes this share of the uncapped output's pairs is taken at once.
CAP_ENOUGH = 0.9


def _all_frames(solver: WindowSolver, nt: int, settings: OptimizerSettings, source_budget=None):
    """Every frame's increments, kept code and counts: the key frames' solved increments smoothed over time,
    interpolated in between, and scaled by the clip's guard (:mod:`.guard`). -> (T, n, 3), (T,), (T,), (T,),
    what the jerk cap did (``CollisionReport.jerk_capped``), whether the output before the source budget
    was over it, and what the budget did ("", "scaled A" or "input")

    The Gaussian's width is the narrowest whose whole correction stays within the jerk budget
    (:func:`_smoothing_choice`). The guard can undo that: a wider correction reaches frames that then have
    to be scaled down, and the ramps are jerk too. So when a wider width was chosen and its guarded output
    is over the budget, the narrowest width is guarded as well, and the smoother of the two outputs kept.
    Then the jerk cap (:func:`_jerk_capped`), and last, given ``source_budget`` (a
    :class:`~.budget.SourceAnchor` and the largest MSE against it allowed), the source budget
    (:func:`_source_capped`)."""
    chosen, narrowest, budget = _smoothing_choice(solver, nt, settings)
    counts: dict = {}  # every guard's counts of this clip, by frame and increments
    out = _guarded(solver, chosen, settings, counts=counts)
    if narrowest is not None:
        jerk = _jerk_with(solver, out[0])
        if jerk > budget:
            other = _guarded(solver, narrowest, settings, counts=counts)
            out = other if _jerk_with(solver, other[0]) < jerk else out
    out = _jerk_capped(solver, out, chosen, counts, settings)
    if source_budget is None:
        return out + (False, "")
    return _source_capped(solver, out, source_budget[0], source_budget[1], counts, settings)


def _source_capped(solver: WindowSolver, out, anchor, limit: float, counts: dict, settings: OptimizerSettings):
    """The output, or its whole correction scaled down until it is within the source budget, guarded again,
    and within the jerk cap; else the input. Within the budget: its MSE against the source (``anchor``) is at
    most ``limit``, and its MSE against the input at most ``settings.max_displacement``. -> the tuple of
    :func:`_jerk_capped` plus whether ``out`` was over the budget, and "" / "scaled A" / "input"

    The scale is the largest within the budget (bisection, forward kinematics only); the guard then scales
    frames down further or gives them back, which moves them toward the input, so the check after it
    passes in the common case, and a second round aims lower by what the first overshot."""
    increments = out[0]
    scale = solver.counter.scale
    base_world = solver.base_pos / scale
    base = anchor.mse(base_world)
    room = limit - base

    def excess(inc: np.ndarray) -> float:
        """How far over the budget: at most 1 within it (the larger of the two shares used)."""
        world = _positions_with(solver, inc) / scale
        rise = anchor.mse(world) - base
        share = rise / room if room > 0 else (0.0 if rise <= 0 else np.inf)
        if settings.max_displacement is not None:
            share = max(share, anchor.displacement(world, base_world) / settings.max_displacement)
        return share

    if excess(increments) <= 1.0:
        return out + (False, "")
    cap = None if settings.jerk_cap is None or increments.shape[0] < 4 else \
        settings.jerk_cap * _frame_jerk(solver.base_pos)
    target = 1.0
    for _ in range(CAP_ROUNDS):
        alpha = _largest_scale_within(solver, increments, target, measure=excess)
        if alpha <= 0.0:
            break
        scaled = _guarded(solver, alpha * increments, settings, counts=counts)
        kept = scaled[1].copy()
        kept[(kept == KEPT_SOLVED)] = KEPT_CHECKED  # a frame is "solved" only with its whole correction
        scaled = (scaled[0], kept) + tuple(scaled[2:])
        reached = excess(scaled[0])
        if reached <= 1.0 and (cap is None or _jerk_with(solver, scaled[0]) <= cap):
            return scaled + (out[4], True, f"scaled {alpha:.2f}")
        target = 0.8 * target / max(reached, 1e-300)
    nt = increments.shape[0]
    return (np.zeros_like(increments), np.full(nt, KEPT_INPUT, dtype=np.int64), np.zeros(nt, dtype=np.int64),
            np.zeros(nt), out[4], True, "input")


def _jerk_capped(solver: WindowSolver, out, chosen: np.ndarray, counts: dict, settings: OptimizerSettings):
    """The guarded output, or one with at most ``jerk_cap`` times the input's joint jerk (round 8), and what
    was done for the cap ("" nothing, "closed ramp xF", "scaled A" or "input").

    The candidates, of which the one within the cap that removes the most penalised pairs is returned,
    and the first that removes ``CAP_ENOUGH`` of what the uncapped output removes at once:

    1. the guard over the ``chosen`` increments again with its gaps closed (:func:`~.guard.close_gaps`: no
       bump between two frames given back close together), over the ramp's width and then 2 and 3 times it
       (``CAP_RAMP_FACTORS``); the ramps are most of what is over the cap on the cloth characters, but
       closing can give a clip back whole (girl's unfiltered *RunTrack*), hence the comparison;
    2. the smoothest output over the cap scaled down as a whole, by the largest scale that meets the cap
       (:func:`_largest_scale_within`, forward kinematics only), and guarded again, because a count is not
       monotone in the scale; the guard's new ramps can add jerk of their own, so up to ``CAP_ROUNDS``
       times, each aiming the scale's jerk lower by the share the last round's guard overshot;
    3. the input, when none is within the cap.

    Every guard shares the clip's ``counts``, so a frame is detected once per increment it is tried at. The
    issue ranks shaking above a small interpenetration, so removal gives way to the cap.
    -> the tuple of :func:`_guarded` plus that label"""
    if settings.jerk_cap is None or out[0].shape[0] < 4:
        return out + ("",)
    base = _frame_jerk(solver.base_pos)
    cap = settings.jerk_cap * base
    jerk = _jerk_with(solver, out[0])
    if jerk <= cap:
        return out + ("",)
    width = settings.ramp_width(_key_step(solver))
    best: list = []  # (pairs removed, output with its label) of the best candidate within the cap
    uncapped = _pairs_removed(solver, out)

    def within(candidate, label: str) -> bool:
        removed = _pairs_removed(solver, candidate)
        if not best or removed > best[0]:
            best[:] = [removed, candidate + (label,)]
        return removed >= CAP_ENOUGH * uncapped

    # First the guard's ramps without bumps, then wider (from counts already known where nothing changes).
    for factor in CAP_RAMP_FACTORS if width > 0 else ():
        wide = _guarded(solver, chosen, settings, width=factor * width, close=True, counts=counts)
        wide_jerk = _jerk_with(solver, wide[0])
        if wide_jerk <= cap:
            if within(wide, f"closed ramp x{factor:g}"):
                return best[1]
        elif wide_jerk < jerk:
            out, jerk = wide, wide_jerk
    # One scale for the smoothest output over the cap, guarded again; the guard's new ramps add jerk of their
    # own, so each round aims lower by what the last one overshot.
    smoothest, target = out[0], cap
    for _ in range(CAP_ROUNDS):
        alpha = _largest_scale_within(solver, smoothest, target)
        if alpha <= 0.0:
            break
        out = _guarded(solver, alpha * smoothest, settings, counts=counts)
        kept = out[1].copy()
        # A frame is "solved" only with its whole correction.
        kept[(kept == KEPT_SOLVED) & np.any(out[0] != chosen, axis=(1, 2))] = KEPT_CHECKED
        out = (out[0], kept) + tuple(out[2:])
        jerk = _jerk_with(solver, out[0])
        if jerk <= cap:
            within(out, f"scaled {alpha:.2f}")
            break
        # In ratios to the input's jerk: aim the scale's excess down by the share the guard overshot, and a
        # fifth more, so the rounds do not creep up to the cap from above.
        target = base + 0.8 * (target - base) * (cap - base) / (jerk - base)
    if best:
        return best[1]
    nt = out[0].shape[0]
    return (np.zeros_like(out[0]), np.full(nt, KEPT_INPUT, dtype=np.int64), np.zeros(nt, dtype=np.int64),
            np.zeros(nt), "input")


def _pairs_removed(solver: WindowSolver, out) -> int:
    """Penalised pairs a guarded output removes from its input in all (the frames it changed, their input
    counted in full once; the report counts every input frame anyway)."""
    changed = np.flatnonzero(out[1] != KEPT_INPUT).tolist()
    return sum(solver.input_pairs(t) for t in changed) - int(out[2][changed].sum())


def _largest_scale_within(solver: WindowSolver, increments: np.ndarray, cap: float, steps: int = 10,
                          measure=None) -> float:
    """The largest ``a`` in [0, 1] (to ``2**-steps``) with the input's jerk (or ``measure(increments)``)
    under ``a * increments`` at most ``cap``, taking it as rising with ``a`` (bisection).

    One scale for the whole clip: round 8 also tried a curve lowest where the correction adds most jerk,
    and it removed less (P3, eight pairs over the cap: 33% against 53% of the pairs), because that is where
    the correction is largest, which is where the collisions are."""
    measure = (lambda inc: _jerk_with(solver, inc)) if measure is None else measure
    lo, hi = 0.0, 1.0
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        if measure(mid * increments) <= cap:
            lo = mid
        else:
            hi = mid
    return lo


def _guarded(solver: WindowSolver, increments: np.ndarray, settings: OptimizerSettings,
             width: float | None = None, close: bool = False, counts: dict | None = None):
    """The clip's guard (:class:`~.guard.ClipGuard`) over ``increments`` with the settings' slack; again
    without it when the frames it let through would leave the clip with more penalised pairs in all than its
    input (the slack is there for grazes next to what it removes, not to make a clip worse)."""
    width = settings.ramp_width(_key_step(solver)) if width is None else width
    counts = {} if counts is None else counts

    def run(slack: int, share: float):
        return ClipGuard(solver, increments, width, breaks=settings.ramp_breaks,
                         slack=slack, share=share, close=close, counts=counts).run()

    out = run(settings.guard_slack, settings.guard_share)
    if settings.guard_slack == 0 and settings.guard_share == 0:
        return out
    changed = np.flatnonzero(out[1] != KEPT_INPUT).tolist()
    after = int(out[2][changed].sum())
    # What is known of the input already (counts or lower bounds) usually settles it without a detection.
    if after <= sum(solver.input_pairs_at_least(t) for t in changed):
        return out
    if after <= sum(solver.input_pairs(t) for t in changed):
        return out
    return run(0, 0.0)


def _key_step(solver: WindowSolver) -> int:
    """Frames between solved frames (1 unless the source is faster than ``solve_fps``)."""
    return int(solver.keys[1] - solver.keys[0]) if solver.keys.shape[0] > 1 else 1


def _planted_leg_mask(frozen: np.ndarray, width: float) -> np.ndarray:
    """(T, n, 1): 0 on the leg joints of planted feet (``WindowSolver.frozen``, (T, n)), rising to 1 over
    ``width`` frames on a smootherstep (:func:`~.guard.ramp_envelope`). The solver holds those joints, but
    the Gaussian over time would carry the legs' corrections of the frames around into the planted ones,
    and the feet would slide (P3: Fox *Run* onto CesiumMan 1.10x, Bandai walk onto girl 1.09x)."""
    free = (~np.asarray(frozen, dtype=bool)).astype(np.float64)
    if free.size == 0 or free.all():
        return free[..., None]
    return ramp_envelope(free, width)[..., None] if width > 1.0 else free[..., None]


def _positions_with(solver: WindowSolver, increments: np.ndarray) -> np.ndarray:
    """Joint positions (heights) of the input with ``increments`` (T, n, 3) applied. -> (T, J, 3)"""
    motion, counter = solver.counter.motion, solver.counter
    rot = motion.rotations.copy()
    rot[:, counter.variable] = quat.mul(motion.rotations[:, counter.variable], quat.from_rotvec(increments))
    return motion.skeleton.fk(rot, motion.root_positions, counter.translations)[1] * counter.scale


def _jerk_with(solver: WindowSolver, increments: np.ndarray) -> float:
    """Mean joint jerk (heights per frame cubed) of the input with ``increments`` (T, n, 3) applied."""
    return _frame_jerk(_positions_with(solver, increments))


def _frame_jerk(positions: np.ndarray) -> float:
    """Mean norm of the third difference over frames (``metrics.mean_jerk`` at 1 fps; metrics imports this
    package, so not from there). (T, J, 3) with T >= 4 -> float"""
    return float(np.mean(np.linalg.norm(np.diff(positions, n=3, axis=0), axis=-1)))


def _smoothing_choice(solver: WindowSolver, nt: int, settings: OptimizerSettings):
    """Every frame's increments at scale 1 under the narrowest of the Gaussians ``settings.smoothing_widths()``
    (key frames) whose output adds at most ``jerk_budget`` to the input's jerk (the widest when none does).

    A slow clip has little jerk of its own, so a correction that is smooth enough for a fast one shows there
    as a tremor; the width adapts to the clip instead of one width for all. The test is the joint positions'
    jerk of the input with the whole correction (no detection).

    Returns:
        the chosen increments (T, n, 3); those of the narrowest width when another was chosen, else None;
        the budget (heights per frame cubed).
    """
    widths = settings.smoothing_widths()
    solved = solver.solved
    legs = _planted_leg_mask(solver.frozen, settings.plant_ramp_frames * _key_step(solver))

    def smoothed(sd: float) -> np.ndarray:
        return frame_increments(solver.keys, smooth_increments(solved, sd), nt) * legs

    if nt < 4 or not np.any(solved):
        return smoothed(widths[0]), None, np.inf
    budget = settings.jerk_budget * _frame_jerk(solver.base_pos)
    narrowest = None
    for sd in widths[:-1]:
        increments = smoothed(sd)
        if _jerk_with(solver, increments) <= budget:
            return increments, narrowest, budget
        narrowest = increments if narrowest is None else narrowest
    return smoothed(widths[-1]), narrowest, budget
