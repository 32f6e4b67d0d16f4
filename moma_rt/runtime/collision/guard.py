"""The guard over the whole clip: corrections made smooth in time, then scaled down smoothly where they must be.

Once every key frame is solved, each output frame ``t`` gets ``a_t * C_t``:

- ``C``: the solved increments of the key frames under a Gaussian over time (``smooth_frames`` key frames), and
  between key frames (sources faster than ``solve_fps``) their cubic spline. (T, n, 3)
- ``a``: the correction's scale, in [0, 1]. A frame's *admissible* scale is the first of ``SCALE_LEVELS``
  (1, 0.75, 0.5, 0.25) at which it has no more penalised pairs than the input frame, up to a small slack
  (``n - max(slack, floor(share * n)) <= input``; :class:`~.OptimizerSettings` ``guard_slack`` and
  ``guard_share``), else 0 (the input, to the bit). The slack is there because the count is a knife edge: a
  correction that lifts an arm out of a robe often touches one or two more cloth faces on its way, and
  refusing it for that pops the motion, which an animator notices more than a graze.
  Taken frame by frame the scales would pop (a frame at 0.25 between frames at 1 is a step in the motion), so
  the scale curve is the admissible scales' lower envelope under a smooth ramp: ``a_t = min_s (adm_s +
  ramp(|t - s|))``, ``ramp`` the smootherstep from 0 to 1 over ``width`` frames (zero first and second
  derivatives at both ends, so a frame that must come back to the input is approached without a kink, which
  is what the jerk ratio sees). A frame whose scale on the curve differs from every scale it passed at is
  checked there; where that check fails its admissible scale drops a level and the curve is made again,
  until every frame is checked (each round lowers some scale by a level, so it ends; after ``MAX_ROUNDS``
  an unchecked frame takes its largest checked scale below).

So no output frame has more penalised pairs than its input frame (beyond the slack), and a frame that cannot
keep all of its correction takes its neighbours down with it over a smooth ramp instead of standing out. The
slack is per frame; the optimizer keeps the clip's promise (``clip._guarded``): where the frames it
let through would leave the clip with more penalised pairs in all than its input, the clip is guarded again
without it.

A ramp can only go down as far as its frames pass. Where a correction is worse than the input at every scale
between 0 and 1 (the limb passes through another part on its way out, as on the Wizard's robe), lowering the
ramp's frames to the next level gives them back as the input, which takes *their* neighbours down, and so
on. With ``breaks`` (``ramp_breaks``, off by default since round 7), a frame that passes at its own
admissible scale is never given back only because of a neighbour's ramp farther than the ramp's width from a
frame given back on its own account: the curve is cut between it and that neighbour instead (a step, the one
place the motion changes at once), and each piece is made smooth on its own. Round 7 measured the steps as
the largest share of the jerk on the cloth characters (docs/collision.md), so the default takes the
domino's lost removal instead.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d

from .report import KEPT_CHECKED, KEPT_INPUT, KEPT_SOLVED

# The scales a frame's correction is tried at, largest first; 0 (the input) always passes.
SCALE_LEVELS = (1.0, 0.75, 0.5, 0.25)
MAX_ROUNDS = 16  # each round lowers a frame a level or cuts the curve beside it
_SAME = 1e-9


def smooth_increments(solved: np.ndarray, sd: float) -> np.ndarray:
    """Key-frame increments under a Gaussian over time of ``sd`` key frames (edges held). (K, n, 3) -> same"""
    if sd <= 0 or solved.shape[0] < 2:
        return solved.copy()
    return gaussian_filter1d(solved, sd, axis=0, mode="nearest", truncate=3.0)


def frame_increments(keys: np.ndarray, key_increments: np.ndarray, nt: int) -> np.ndarray:
    """Increments of every frame: the key frames' own, a cubic spline of them in between. -> (T, n, 3)"""
    out = np.zeros((nt,) + key_increments.shape[1:])
    out[keys] = key_increments
    between = np.setdiff1d(np.arange(nt), keys)
    if between.size:
        out[between] = (CubicSpline(keys, key_increments, axis=0)(between) if keys.shape[0] > 1
                        else key_increments[0])
    return out


def smootherstep(x: np.ndarray) -> np.ndarray:
    """0 at x <= 0, 1 at x >= 1, with zero first and second derivatives at both ends. (...) -> same"""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6.0 * x - 15.0) + 10.0)


def ramp_envelope(admissible: np.ndarray, width: float) -> np.ndarray:
    """The largest curve ``min_s (admissible_s + smootherstep(|t - s| / width))``: below ``admissible``
    everywhere, rising from each low frame to full scale over ``width`` frames. (T,) -> (T,)"""
    out = np.asarray(admissible, dtype=np.float64).copy()
    for d in range(1, min(int(np.ceil(width)), out.shape[0] - 1) + 1):
        rise = float(smootherstep(np.float64(d / width)))
        np.minimum(out[d:], admissible[:-d] + rise, out=out[d:])
        np.minimum(out[:-d], admissible[d:] + rise, out=out[:-d])
    return out


def close_gaps(admissible: np.ndarray, width: float) -> np.ndarray:
    """``admissible`` with the frames between two frames given back (scale 0) at most ``width`` frames apart
    given back too (round 8). The envelope between two such frames is a bump, at most half-way up and down
    within ``width`` frames, and the third difference of that bump was the largest spike in the jerk (P3:
    raise-up onto the Wizard, 10x the input's jerk on two frames). (T,) -> (T,)"""
    zero = np.flatnonzero(admissible == 0.0)
    if zero.size < 2:
        return admissible
    out = admissible.copy()
    for a, b in zip(zero[:-1].tolist(), zero[1:].tolist()):
        if 1 < b - a <= width:
            out[a:b] = 0.0
    return out


def smooth_scales(admissible: np.ndarray, width: float, cuts: np.ndarray | None = None,
                  close: bool = False) -> np.ndarray:
    """Scales that change smoothly over time and never exceed ``admissible``: its :func:`ramp_envelope` over
    ``width`` frames (with ``close``, that of :func:`close_gaps` of it). ``cuts`` (T - 1,) bool: the curve may
    step between frames t and t + 1 where ``cuts[t]``; each piece between cuts is made smooth on its own.
    (T,) -> (T,)"""
    admissible = np.asarray(admissible, dtype=np.float64)
    if width <= 1.0 or admissible.shape[0] < 2:
        return admissible.copy()
    if close:
        admissible = close_gaps(admissible, width)
    if cuts is not None and np.any(cuts):
        edges = np.concatenate([[0], np.flatnonzero(cuts) + 1, [admissible.shape[0]]])
        return np.concatenate([ramp_envelope(admissible[a:b], width) for a, b in zip(edges[:-1], edges[1:])])
    return ramp_envelope(admissible, width)


def allowed_over(pairs, slack: int, share: float):
    """How many more penalised pairs than its input frame a frame with ``pairs`` pairs may keep:
    ``max(slack, floor(share * pairs))``. int or (T,) -> same"""
    return np.maximum(int(slack), np.floor(float(share) * np.asarray(pairs)).astype(np.int64))


def within_slack(after, before, settings) -> np.ndarray:
    """Whether each output frame keeps the guard's promise against its input frame: no more penalised pairs
    than the input's beyond the slack. (The clip as a whole never has more than its input: the optimizer
    guards it again without the slack when it would.) (T,), (T,) -> (T,) bool"""
    after = np.asarray(after)
    return after - allowed_over(after, settings.guard_slack, settings.guard_share) <= np.asarray(before)


def _distance_to(frames: np.ndarray, nt: int) -> np.ndarray:
    """Each frame's distance to the nearest of the sorted ``frames`` (inf when there are none). (nt,)"""
    if frames.size == 0:
        return np.full(nt, np.inf)
    t = np.arange(nt)
    i = np.searchsorted(frames, t)
    after = np.abs(frames[np.minimum(i, frames.size - 1)] - t)
    before = np.abs(t - frames[np.maximum(i - 1, 0)])
    return np.minimum(after, before).astype(float)


class ClipGuard:
    """Chooses every frame's scale (see the module docstring) and counts the frames as returned.

    Args:
        solver: the :class:`~.window.WindowSolver` after :meth:`run` (its counter, input counts, detections).
        increments: every frame's correction ``C_t`` at scale 1. (T, n, 3)
        width: the scale curve's ramp, in frames (1 or less: each frame its own admissible scale).
        breaks: cut the curve instead of giving a frame back for a neighbour's ramp (module docstring).
        slack, share: a frame passes with ``n`` penalised pairs when ``n - max(slack, floor(share * n))`` is no
            more than its input's (0, 0: never more than the input).
        close: give back the frames between two frames given back within ``width`` of each other
            (:func:`close_gaps`; the optimizer's jerk cap uses it).
        counts: ``{(frame, increments' bytes): (pairs, FIE)}``, shared by the guards of one clip (another
            slack, width or scale curve), so that no frame is detected twice at one increment.
    """

    def __init__(self, solver, increments: np.ndarray, width: float, breaks: bool = False, slack: int = 0,
                 share: float = 0.0, close: bool = False, counts: dict | None = None) -> None:
        self.solver = solver
        self.increments = increments
        self.width = float(width)
        self.breaks = bool(breaks)
        self.slack = int(slack)
        self.share = float(share)
        self.close = bool(close)
        self.counts = {} if counts is None else counts
        nt = increments.shape[0]
        self.passed: list[dict[float, tuple[int, float]]] = [{} for _ in range(nt)]
        self.failed: list[set[float]] = [set() for _ in range(nt)]

    def allowed_over(self, n: int) -> int:
        """How many more penalised pairs than its input a frame with ``n`` may have."""
        return int(allowed_over(n, self.slack, self.share))

    def check(self, t: int, scale: float) -> bool:
        """Whether frame ``t`` at ``scale`` has no more penalised pairs than the input frame, up to the slack
        (detects once)."""
        for s in self.passed[t]:
            if abs(s - scale) < _SAME:
                return True
        if any(abs(s - scale) < _SAME for s in self.failed[t]):
            return False
        solver = self.solver
        delta = scale * self.increments[t]
        key = (t, delta.tobytes())
        if key not in self.counts:
            self.counts[key] = solver.counter.count(t, solver.counter.rotations(t, delta))
            solver.detections[t] += 1
        n, fie = self.counts[key]
        over = self.allowed_over(n)
        if n <= over or solver.input_has_at_least(t, n - over):
            self.passed[t][scale] = (n, fie)
            return True
        self.failed[t].add(scale)
        return False

    def admissible(self, t: int, below: float = 2.0) -> float:
        """The largest of ``SCALE_LEVELS`` under ``below`` at which frame ``t`` passes, else 0."""
        if not np.any(self.increments[t]):
            return 0.0
        for a in SCALE_LEVELS:
            if a < below - _SAME and self.check(t, a):
                return a
        return 0.0

    @staticmethod
    def _cut_towards_lower(t: int, scale: np.ndarray, cuts: np.ndarray) -> bool:
        """Cut the curve between frame ``t`` and each neighbour below it (the ramp's side); False if none."""
        cut = False
        if t > 0 and scale[t - 1] < scale[t] and not cuts[t - 1]:
            cuts[t - 1] = cut = True
        if t + 1 < scale.shape[0] and scale[t + 1] < scale[t] and not cuts[t]:
            cuts[t] = cut = True
        return cut

    def run(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """-> every frame's increments (T, n, 3), kept code (T,), penalised pairs (T,) and FIE (T,); frames
        given back as the input get counts 0 here (the caller fills in the input's)."""
        nt = self.increments.shape[0]
        top = np.array([self.admissible(t) for t in range(nt)])
        cuts = np.zeros(max(nt - 1, 0), dtype=bool)
        # Frames a cut may protect: those farther than the ramp's width from every frame given back on its own.
        far = _distance_to(np.flatnonzero(top == 0.0), nt) > self.width
        scale = smooth_scales(top, self.width, cuts, self.close)
        for _ in range(MAX_ROUNDS):
            lowered = False
            for t in np.flatnonzero(scale > 0).tolist():
                if self.check(t, float(scale[t])):
                    continue
                lower = self.admissible(t, below=float(scale[t]))
                lowered = True
                if lower == 0.0 and far[t] and self.breaks and self._cut_towards_lower(t, scale, cuts):
                    continue
                top[t] = lower
            if not lowered:
                break
            scale = smooth_scales(top, self.width, cuts, self.close)
        kept = np.full(nt, KEPT_INPUT, dtype=np.int64)
        count = np.zeros(nt, dtype=np.int64)
        fie = np.zeros(nt)
        for t in range(nt):
            s = float(scale[t])
            ok = [p for p in self.passed[t] if p <= s + _SAME] if s > 0 else []
            if not ok:
                scale[t] = 0.0
                continue
            # The checked scale itself, or after MAX_ROUNDS the largest checked one below it.
            s = max(ok)
            scale[t] = s
            count[t], fie[t] = self.passed[t][s]
            kept[t] = KEPT_SOLVED if s >= 1.0 - _SAME else KEPT_CHECKED
        return scale[:, None, None] * self.increments, kept, count, fie
