"""The optimizer's settings: one frozen dataclass owns λ and every default, and validates them once."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

from ...errors import InvalidDataError

DEFAULT_LAMBDA = 0.7  # the paper's best
# The penalty's unit when none is set: the first rung of the ladder where a source budget holds the motion
# (stop 33), and round 10's unit, calibrated on P3 for the +15% goal, where nothing does.
LADDER_START = 0.05
UNIT_WITHOUT_SOURCE = 0.001


@dataclass(frozen=True)
class OptimizerSettings:
    """How :func:`~moma_rt.runtime.collision.optimize_collisions` repairs a motion.

    Lengths are fractions of the character's height, angles radians.

    Attributes:
        lam: weight of the penalty against the joint-position terms, in (0, 1).
        penalty_scale: the unit of the penalty against the joint-position terms: the objective weighs
            ``lam * penalty_scale * xi / F`` against ``(1 - lam) * MSE`` (MSE in heights squared). The paper's
            λ = 0.7 removes 68% of the colliding faces at +14% MSE; with a scale of 1 our λ = 0.7 pushed much
            harder than that (+40% to +540% MSE against the source on the bench). 0.001 puts λ = 0.7 at the
            paper's point on P3 (65-71% of the FIE removed at +6% to +13% MSE on the isomorphic and
            non-homeomorphic pairs; round 10 in ``docs/collision.md``). None (the default): ``LADDER_START``
            (0.05) when a source budget applies, the first rung of its ladder, else ``UNIT_WITHOUT_SOURCE``
            (0.001, round 10's); a value set is the unit either way (the ladder starts there).
        method: "face" (conic field on face pairs) or "vertex" (the per-vertex baseline).
        sigma: cone height of the field.
        pair_set: which pairs the face penalty holds: "near" (every box-overlapping pair of the joint pairs
            that collide) or "colliding" (the intersecting pairs only).
        reach: field evaluations whose vertex is farther than ``reach * sigma`` from its receiver's cone at
            detection are left out of a solve (None keeps all).
        max_iter: L-BFGS-B iterations of one window solve at most.
        max_angle: bound on each component of a rotation increment.
        step_bound: trust region of one solve: each component moves at most this far from where it starts.
        redetect: solves per window at most (three times as many on the first frame, which starts cold);
            a detection precedes each, the committed frames are verified by the guard.
        pair_tolerance, pair_tolerance_share: after a window's first solve, stop once no frame has more than
            ``max(pair_tolerance, floor(pair_tolerance_share * n0))`` pairs, ``n0`` the pairs of its first
            detection (a second solve for the last 2% costs as much as the first; round 9).
        min_progress: after a window's solve, the next one runs only if the solve removed at least this share
            of the window's penalty (its value before against after, told without a detection) and then of
            its penalised pairs (its detection before against after); a weak penalty reaches its balance
            with the motion terms in one solve, and further solves found as many pairs again (round 10;
            0 turns the stop off).
        window: frames solved jointly (at the solve rate).
        overlap: frames of a window solved again by the next one (the look-ahead that lets a correction
            ramp in before a contact begins).
        solve_fps: sources faster than 1.5x this rate are solved on every k-th frame (k = round(fps /
            solve_fps)) and the corrections interpolated (a cubic spline) in between.
        velocity_weight, acceleration_weight: weights of the first and second differences over time of each
            frame's correction (joint positions minus the reference's), against the MSE term.
        foot_weight: weight of the displacement of planted feet (height above their lowest point in the clip
            below ``contact_height``), against the MSE term.
        contact_height: the foot-contact threshold.
        freeze_planted_legs: the variable joints between the root and a planted foot keep the input's
            rotation in that frame (a hand against a thigh moves the arm, not the standing leg).
        plant_ramp_frames: after the Gaussian over time, those joints' corrections are brought back to 0
            in the planted frames over a smootherstep ramp of this many key frames (round 7), so the
            smoothing does not slide a planted foot.
        smooth_frames: standard deviation, in key frames, of a Gaussian over time applied to the solved
            increments before the guard (0 turns it off); the narrowest it may be.
        max_smooth_frames, jerk_budget: the Gaussian is widened (``smooth_frames`` times 1, 1.5, 2, 3, up to
            ``max_smooth_frames``) until the input with the whole correction has at most ``jerk_budget`` times
            the input's joint jerk; the widest when none does (``max_smooth_frames`` at or below
            ``smooth_frames``: one width, as before round 7).
        jerk_cap: after the guard, the clip's whole correction is scaled down (and guarded again) until the
            output has at most this many times the input's joint jerk; a clip that cannot be brought under it
            is the input (None: no cap). 1.08 keeps a margin under the issue's 1.1 for measures over other
            joints or rates (round 8).
        fallback_frames: where the guard must scale a frame's correction down, its neighbours are scaled
            down with it over a smooth ramp that reaches the full correction ``2 (fallback_frames + 1)`` key
            frames away (0: each frame on its own).
        ramp_breaks: where a ramp would give a frame back as the input only because of its neighbour (its
            correction is worse than the input at every scale in between), cut the ramp there instead: a
            step in the motion, rather than a clip given back whole (``guard.py``). Off by default (round 7):
            the steps were most of the jerk on cloth.
        guard_slack, guard_share: a frame keeps a correction with ``n`` penalised pairs when ``n - max(
            guard_slack, floor(guard_share * n))`` is no more than the input frame's (0 and 0: never more
            pairs than the input, the strict guard of rounds 4-6).
        temporal: False solves every key frame on its own (``window`` 1, no overlap, no Gaussian), warm
            started from the frame before; the velocity and acceleration terms then tie it to the two frames
            committed before it only (causal), and the guard scales each frame on its own (no
            ``fallback_frames``): the per-frame behaviour, cheaper per frame.
        measure: report the input's and the output's collisions per frame (False: zeros).
        source_budget: given the source clip (``optimize_collisions(..., source=...)``, a
            :class:`~.budget.SourceAnchor`; the Retargeter always gives it), the output's MSE against the
            source is at most ``1 + source_budget`` times the input's (issue 11's +15%): the unit is chosen
            per clip on the ladder below, and a correction still over it is scaled down (:mod:`.clip`); a
            budget with no room (``optimizer.NO_ROOM``: a clip copied exactly onto its own rig) gives the
            input back unsolved.
            None: no budget, ``penalty_scale`` alone.
        ladder_down, ladder_up: the ladder of units, as multiples of ``penalty_scale``: an output over the
            budget is solved again at the ``ladder_down`` units in turn until one is within it, and an output
            within it that removes less than ``removal_goal`` of the penalised pairs at the ``ladder_up``
            units in turn until one is over it or meets the goal; of the units tried, the output that
            removes the most pairs within the budget (after its scaling) is returned. Down to 0.0125 and
            0.001 (round 10's unit, which a clip on its own character often needs), up to 0.8, where a
            walk's grazes go (stop 33, ``docs/collision.md``).
        removal_goal: the share of penalised pairs removed above which no higher rung is tried.
        max_displacement: with the source budget, the output's MSE against its input (the network's output;
            heights squared, over the joints the source shares) is at most this too (None: no such bound).
            Across bodies as different as the Fox and the Wizard the source's own MSE is so large that 15%
            of it let a repair move the joints by 14% of the height (RMS); 5e-3 (7%) is above every repair
            of the bench's that reaches 95% (2e-3 held the robot's walk to 93%, stop 33).
    """

    lam: float = DEFAULT_LAMBDA
    method: str = "face"
    penalty_scale: float | None = None  # None: LADDER_START with a source, UNIT_WITHOUT_SOURCE without (stop 33)
    sigma: float = 0.01
    pair_set: str = "near"
    reach: float | None = 0.5
    max_iter: int = 15
    max_angle: float = 0.35
    step_bound: float = 0.1
    redetect: int = 2
    pair_tolerance: int = 2
    pair_tolerance_share: float = 0.02  # round 9
    min_progress: float = 0.25  # round 10
    window: int = 8
    overlap: int = 2
    solve_fps: float = 30.0
    velocity_weight: float = 2.0
    acceleration_weight: float = 40.0  # round 6: 20 -> 40 (docs/collision.md)
    foot_weight: float = 50.0
    contact_height: float = 0.03
    freeze_planted_legs: bool = True
    plant_ramp_frames: float = 6.0  # round 7
    smooth_frames: float = 3.0  # round 6: 2 -> 3
    max_smooth_frames: float = 9.0  # round 7
    jerk_budget: float = 1.02  # round 7 (1.05 first: docs/collision.md)
    jerk_cap: float | None = 1.08  # round 8
    fallback_frames: float = 4.0  # round 7: 2 -> 4 (a smootherstep ramp over 10 key frames)
    ramp_breaks: bool = False  # round 7: True -> False (docs/collision.md)
    guard_slack: int = 2  # round 7: 0 -> 2
    guard_share: float = 0.1  # round 7: 0 -> 0.1
    temporal: bool = True
    measure: bool = True
    source_budget: float | None = 0.15  # stop 33
    ladder_down: tuple[float, ...] = (0.25, 0.02)
    ladder_up: tuple[float, ...] = (16.0,)
    removal_goal: float = 0.95
    max_displacement: float | None = 5e-3

    def __post_init__(self) -> None:
        def bad(name: str, rule: str) -> InvalidDataError:
            return InvalidDataError(f"optimizer setting {name} must be {rule}, got {getattr(self, name)!r}")

        if not (isinstance(self.lam, (int, float)) and 0.0 < self.lam < 1.0):
            raise InvalidDataError(f"lambda (the collision weight lam) must lie in (0, 1), got {self.lam!r}")
        if self.method not in ("face", "vertex"):
            raise bad("method", "'face' or 'vertex'")
        if self.pair_set not in ("near", "colliding"):
            raise bad("pair_set", "'near' or 'colliding'")
        if self.penalty_scale is not None and not self.penalty_scale > 0:
            raise bad("penalty_scale", "positive or None")
        for name in ("sigma", "max_angle", "step_bound", "solve_fps"):
            if not getattr(self, name) > 0:
                raise bad(name, "positive")
        for name in ("velocity_weight", "acceleration_weight", "foot_weight", "contact_height", "smooth_frames",
                     "max_smooth_frames", "fallback_frames", "plant_ramp_frames"):
            if not getattr(self, name) >= 0:
                raise bad(name, "0 or more")
        if self.source_budget is not None and not self.source_budget >= 0:
            raise bad("source_budget", "0 or more, or None")
        object.__setattr__(self, "ladder_down", tuple(float(f) for f in self.ladder_down))
        object.__setattr__(self, "ladder_up", tuple(float(f) for f in self.ladder_up))
        if not all(0.0 < f < 1.0 for f in self.ladder_down):
            raise bad("ladder_down", "multiples in (0, 1)")
        if not all(f > 1.0 for f in self.ladder_up):
            raise bad("ladder_up", "multiples above 1")
        if self.max_displacement is not None and not self.max_displacement > 0:
            raise bad("max_displacement", "positive or None")
        if not 0.0 < self.removal_goal <= 1.0:
            raise bad("removal_goal", "in (0, 1]")
        if self.reach is not None and not self.reach > 0:
            raise bad("reach", "positive or None")
        for name in ("max_iter", "window"):
            if int(getattr(self, name)) < 1:
                raise bad(name, "1 or more")
        if not self.jerk_budget >= 1.0:
            raise bad("jerk_budget", "1 or more")
        if self.jerk_cap is not None and not self.jerk_cap >= 1.0:
            raise bad("jerk_cap", "1 or more, or None")
        for name in ("guard_share", "pair_tolerance_share", "min_progress"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise bad(name, "in [0, 1)")
        for name in ("redetect", "pair_tolerance", "guard_slack"):
            if int(getattr(self, name)) < 0:
                raise bad(name, "0 or more")
        if not 0 <= int(self.overlap) < int(self.window):
            raise bad("overlap", f"in [0, window = {self.window})")

    @classmethod
    def from_options(cls, base: "OptimizerSettings | None" = None, **options) -> "OptimizerSettings":
        """``base`` (default the defaults) with ``options`` replaced; an unknown name is an error."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise InvalidDataError(f"unknown optimizer setting(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        base = cls() if base is None else base
        return replace(base, **options) if options else base

    def with_unit(self, budget: bool) -> "OptimizerSettings":
        """These settings with ``penalty_scale`` set: its value, or the default for a clip with (``budget``)
        or without a source budget."""
        if self.penalty_scale is not None:
            return self
        return replace(self, penalty_scale=LADDER_START if budget else UNIT_WITHOUT_SOURCE)

    def solved(self) -> "OptimizerSettings":
        """The settings the window solver runs with: these, or with ``temporal`` off the per-frame ones."""
        if self.temporal:
            return self
        return replace(self, window=1, overlap=0, smooth_frames=0.0, max_smooth_frames=0.0, fallback_frames=0.0,
                       plant_ramp_frames=0.0)

    def smoothing_widths(self) -> tuple[float, ...]:
        """The Gaussians' widths over time the optimizer may choose from, narrowest first (key frames)."""
        if self.smooth_frames <= 0 or self.max_smooth_frames <= self.smooth_frames:
            return (self.smooth_frames,)
        return tuple(sorted({min(self.smooth_frames * f, self.max_smooth_frames) for f in (1.0, 1.5, 2.0, 3.0)}))

    def ramp_width(self, step: int = 1) -> float:
        """The guard's ramp, in frames, for solved frames ``step`` frames apart (0: no ramp)."""
        return 2.0 * (self.fallback_frames + 1.0) * step if self.fallback_frames > 0 else 0.0

    def step(self, fps: float) -> int:
        """Frames between solved frames for a clip at ``fps``."""
        ratio = float(fps) / self.solve_fps
        return max(1, int(round(ratio))) if ratio > 1.5 else 1
