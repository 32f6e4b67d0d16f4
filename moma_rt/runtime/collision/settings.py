"""The optimizer's settings: one frozen dataclass owns λ and every default, and validates them once."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

from ...errors import InvalidDataError

DEFAULT_LAMBDA = 0.7  # the paper's best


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
            non-homeomorphic pairs; round 10 in ``docs/collision.md``).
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
    """

    lam: float = DEFAULT_LAMBDA
    method: str = "face"
    penalty_scale: float = 0.001  # round 9: 1 -> 0.2; round 10: 0.2 -> 0.001 (docs/collision.md)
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

    def __post_init__(self) -> None:
        def bad(name: str, rule: str) -> InvalidDataError:
            return InvalidDataError(f"optimizer setting {name} must be {rule}, got {getattr(self, name)!r}")

        if not (isinstance(self.lam, (int, float)) and 0.0 < self.lam < 1.0):
            raise InvalidDataError(f"lambda (the collision weight lam) must lie in (0, 1), got {self.lam!r}")
        if self.method not in ("face", "vertex"):
            raise bad("method", "'face' or 'vertex'")
        if self.pair_set not in ("near", "colliding"):
            raise bad("pair_set", "'near' or 'colliding'")
        for name in ("penalty_scale", "sigma", "max_angle", "step_bound", "solve_fps"):
            if not getattr(self, name) > 0:
                raise bad(name, "positive")
        for name in ("velocity_weight", "acceleration_weight", "foot_weight", "contact_height", "smooth_frames",
                     "max_smooth_frames", "fallback_frames", "plant_ramp_frames"):
            if not getattr(self, name) >= 0:
                raise bad(name, "0 or more")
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
