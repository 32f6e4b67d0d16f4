"""The window solver: the corrections of a few consecutive frames solved jointly, with their smoothness in time
inside the objective.

For the frames ``t`` of a window (at the solve rate), lengths divided by the character's height::

    L = sum_t [ lam s xi_t / F + (1 - lam) (MSE_t + FOOT_t) ]
        + (1 - lam) [ w_v sum |c_t - c_{t-1}|^2 + w_a sum |c_t - 2 c_{t-1} + c_{t-2}|^2 ] / J

- ``c_t``: the frame's correction, its joint positions minus the root-aligned reference's (J, 3); the
  differences run over the window and the last two committed frames before it, so the corrections ramp in
  and out instead of popping, and a frame without collisions gets a correction only through its neighbours;
- ``MSE_t``: mean over joints of ``|c_t|^2``; ``FOOT_t``: ``foot_weight`` times the mean over joints of the
  squared displacement of the feet that are planted in the input frame (they stay where the input put them);
- ``xi_t``: the penalty (face or vertex) of the frame's pair set, ``F`` its normaliser (the faces), ``s`` the
  settings' ``penalty_scale``.

Variables: rotation-vector increments on the variable joints of every frame of the window, bounded by
``max_angle``; one solve moves them at most ``step_bound`` (a trust region). Each frame's pair set is detected
at its current increments and held fixed within one L-BFGS-B solve; detection and solve repeat up to
``redetect`` times per window, each round's pairs joining the sets, while a solve removes ``min_progress`` of
the penalty (known without a detection) and then of the pairs. A frame a solve left with clearly more pairs
than it started with slid out of its pair set and restarts from its best checked candidate. Windows overlap by
``overlap`` frames: those are solved again, warm started, by the next window, and only the others are
committed, as solved; the guard over the whole clip (:mod:`.guard`) then smooths them over time and scales them
down smoothly where a frame would have more penalised pairs than its input (beyond a slack of a few). The first window's first frame is
solved alone first (the cold start).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from .batch import WindowBatch
from .kinematics import FramePose, PointSet
from .report import FrameCounter, hit_counts
from .settings import OptimizerSettings

COLD_START_ROUNDS = 3
# A frame restarts from its best candidate when a solve left more than WORSE_FACTOR times its pairs plus WORSE_MARGIN.
WORSE_FACTOR = 1.5
WORSE_MARGIN = 5
_FTOL = 1e-6
_GTOL = 1e-5


@dataclass
class FrameTerms:
    """What one frame contributes to a window's objective (lengths in heights).

    Attributes:
        pose: the frame set up for evaluations under increments.
        joints: all joints as points.
        target: root-aligned reference joint positions. (J, 3)
        base: the input frame's own joint positions. (J, 3)
        feet: foot-term weight per joint (``foot_weight`` on planted feet, else 0). (J,)
        plan, verts: the penalty's plan and its vertices as points, or None without pairs.
    """

    pose: FramePose
    joints: PointSet
    target: np.ndarray
    base: np.ndarray
    feet: np.ndarray
    plan: object = None
    verts: PointSet | None = None


@dataclass
class Detection:
    """One detection of a frame: at which increments, the penalty pairs it found, the colliding pairs the
    variables can separate, all penalised pairs, FIE (percent), and the vertices (for the reach filter)."""

    delta: np.ndarray
    pairs: np.ndarray
    count: int
    total: int
    fie: float
    vertices: np.ndarray | None


def _diff_adjoint(g: np.ndarray, order: int) -> np.ndarray:
    """The transpose of ``np.diff(., n=order, axis=0)`` applied to ``g``. (N, ...) -> (N + order, ...)"""
    for _ in range(order):
        out = np.zeros((g.shape[0] + 1,) + g.shape[1:])
        out[1:] += g
        out[:-1] -= g
        g = out
    return g


def window_objective(frames: list[FrameTerms], history: np.ndarray, objective, settings: OptimizerSettings):
    """``fun(x) -> (value, gradient)`` of a window over its flattened increments (W * n * 3,).

    Args:
        frames: the window's frames, in time order.
        history: corrections of the committed frames just before the window, oldest first. (h, J, 3), h <= 2
    """
    lam = settings.lam
    nj = frames[0].target.shape[0]
    nv = frames[0].pose.variable.shape[0]
    w_pen = lam * settings.penalty_scale / objective.normaliser
    w_pos = (1.0 - lam) / nj
    wv, wa = settings.velocity_weight, settings.acceleration_weight
    h = history.shape[0]
    target = np.stack([f.target for f in frames])
    base = np.stack([f.base for f in frames])
    feet = np.stack([f.feet for f in frames])[..., None]

    batch = WindowBatch(frames, objective)
    seen: dict[bytes, float] = {}  # the unweighted penalty at the points evaluated, for fun.penalty

    def fun(x: np.ndarray) -> tuple[float, np.ndarray]:
        state = batch.forward(x.reshape(len(frames), nv, 3))
        p = batch.joint_positions(state)
        c = p - target
        moved = p - base
        value = float(np.sum(c * c)) + float(np.sum(feet * moved * moved))
        g_p = 2.0 * c + 2.0 * feet * moved
        full = np.concatenate([history, c]) if h else c
        for weight, order in ((wv, 1), (wa, 2)):
            if weight > 0 and full.shape[0] > order:
                d = np.diff(full, n=order, axis=0)
                value += weight * float(np.sum(d * d))
                g_p += weight * 2.0 * _diff_adjoint(d, order)[h:]
        value *= w_pos
        g_p *= w_pos
        torque = batch.joint_torque_of(state, p, g_p)
        xi, t_pen = batch.penalty(state, w_pen)
        seen[np.asarray(x, dtype=np.float64).tobytes()] = batch.last_value
        return value + xi, batch.delta_gradient(state, torque + t_pen).ravel()

    def penalty(x: np.ndarray) -> float:
        """The window's unweighted penalty at ``x``: the value ``fun`` found there, else evaluated."""
        key = np.asarray(x, dtype=np.float64).tobytes()
        return seen[key] if key in seen else batch.penalty_value(x.reshape(len(frames), nv, 3))

    fun.penalty = penalty
    return fun


def _union(a: np.ndarray | None, b: np.ndarray) -> np.ndarray:
    if a is None or a.shape[0] == 0:
        return b
    if b.shape[0] == 0:
        return a
    return np.unique(np.concatenate([a, b]), axis=0)


class WindowSolver:
    """Solves a clip's corrections on its key frames (the frames at the solve rate), window by window.

    Args:
        counter: poses, skins and detects the clip's frames (the guard's route).
        objective: the penalty (``FaceObjective`` or ``VertexObjective``).
        target: root-aligned reference joint positions of every frame, in heights. (T, J, 3)
        planted: which foot joints are planted in each input frame. (T, J) bool
        keys: the frames solved, ascending. (K,)
        settings: the optimizer's settings.
    """

    def __init__(self, counter: FrameCounter, objective, target: np.ndarray, planted: np.ndarray,
                 keys: np.ndarray, settings: OptimizerSettings) -> None:
        self.counter = counter
        self.objective = objective
        self.settings = settings
        self.target = target
        self.planted = planted
        # frozen[t, i]: variable joint i lies between the root and a foot planted in frame t.
        variable = counter.variable
        skel = counter.motion.skeleton
        chain = np.zeros((planted.shape[1], variable.shape[0]), dtype=bool)
        feet = np.flatnonzero(planted.any(axis=0))
        chain[feet] = skel.ancestor_matrix[variable][:, feet].T & (variable > 0)  # the foot up to the root
        self.frozen = (planted.astype(np.int64) @ chain.astype(np.int64)) > 0 if settings.freeze_planted_legs \
            else np.zeros((planted.shape[0], variable.shape[0]), dtype=bool)
        self.keys = np.asarray(keys, dtype=np.int64)
        motion = counter.motion
        self.base_rot, base_pos = motion.fk()
        self.base_pos = base_pos * counter.scale
        nk, nv = self.keys.shape[0], counter.variable.shape[0]
        self.delta = np.zeros((nk, nv, 3))
        self.best = np.zeros((nk, nv, 3))
        self.solved = np.zeros((nk, nv, 3))     # the committed frames' increments as solved (the guard's input)
        self.best_count = np.full(nk, np.iinfo(np.int64).max)
        self.found: list[Detection | None] = [None] * nk   # each key frame's latest detection
        self.pairs: list = [None] * nk      # each frame's pair set, the union of its detections
        self.terms: dict[int, FrameTerms] = {}
        self.first_pairs = np.zeros(nk, dtype=np.int64)
        nt = motion.num_frames
        self.input_count = np.full(nt, -1, dtype=np.int64)   # -1: not counted in full yet
        self.input_fie = np.full(nt, np.nan)
        self._input_lower = np.zeros(nt, dtype=np.int64)
        self.ms = np.zeros(nk)
        self.iterations = np.zeros(nk)
        self.evaluations = np.zeros(nk)
        self.detections = np.zeros(nt)

    # -- the input's counts, only as far as the guard needs them --
    def input_has_at_least(self, t: int, k: int) -> bool:
        """Whether input frame ``t`` has ``k`` or more penalised pairs."""
        if self.input_count[t] >= 0:
            return bool(self.input_count[t] >= k)
        if self._input_lower[t] >= k:
            return True
        if self.settings.measure:
            # The report counts the input in full anyway: one full count instead of a partial one and then that.
            return self.input_pairs(t) >= k
        n, full = self.counter.at_least(t, self.counter.motion.rotations[t], k)
        self.detections[t] += 1
        if full:
            self.input_count[t] = n
        self._input_lower[t] = max(self._input_lower[t], n)
        return n >= k

    def input_pairs_at_least(self, t: int) -> int:
        """What is known of input frame ``t``'s penalised pairs without a detection: its count, or a lower
        bound."""
        return int(self.input_count[t]) if self.input_count[t] >= 0 else int(self._input_lower[t])

    def input_pairs(self, t: int) -> int:
        """Input frame ``t``'s penalised pairs, counted in full (once)."""
        if self.input_count[t] < 0:
            self.input_count[t], self.input_fie[t] = self.counter.count(t, self.counter.motion.rotations[t])
            self.detections[t] += 1
        return int(self.input_count[t])

    # -- steps --
    def frame_terms(self, k: int) -> FrameTerms:
        if k not in self.terms:
            c, t = self.counter, int(self.keys[k])
            m = c.motion
            pose = FramePose(m.skeleton, m.rotations[t], m.root_positions[t],
                             None if c.translations is None else c.translations[t], c.variable, c.scale,
                             base_world=(self.base_rot[t], self.base_pos[t] / c.scale))
            feet = np.where(self.planted[t], self.settings.foot_weight, 0.0)
            self.terms[k] = FrameTerms(pose, pose.joint_points(), self.target[t], self.base_pos[t], feet)
        return self.terms[k]

    def detect(self, k: int) -> None:
        """Detect key frame ``k`` at its current increments (unless done there already); keep the best."""
        d = self.delta[k]
        if self.found[k] is not None and np.array_equal(self.found[k].delta, d):
            return
        t = int(self.keys[k])
        cand, hit, x = self.counter.detect(t, self.counter.rotations(t, d))
        self.detections[t] += 1
        pairs, count, total = self.objective.select(cand, hit, x)
        fie = hit_counts(self.counter.model, cand, hit)[1]
        if not np.any(d):
            self.input_count[t], self.input_fie[t] = total, fie
        if self.found[k] is None:
            self.first_pairs[k] = count
        self.found[k] = Detection(d.copy(), pairs, count, total, fie, x)
        if total < self.best_count[k]:
            self.best_count[k], self.best[k] = total, d.copy()

    def correction(self, k: int) -> np.ndarray:
        """Key frame ``k``'s correction (joint positions minus the target) at its increments. (J, 3)"""
        f = self.frame_terms(k)
        return f.joints.positions(f.pose.forward(self.delta[k]))[0] - f.target

    def prepare(self, ks: np.ndarray) -> list[FrameTerms]:
        """The frames' terms with penalty plans from their pair sets (union of their detections)."""
        out = []
        for k in ks.tolist():
            f = self.frame_terms(k)
            det = self.found[k]
            if det.count > 0:
                self.pairs[k] = _union(self.pairs[k], det.pairs)
            f.plan = f.verts = None
            if self.pairs[k] is not None and self.pairs[k].shape[0]:
                plan = self.objective.plan(self.pairs[k], det.vertices)
                if plan.num_pairs:
                    f.plan, f.verts = plan, f.pose.vertex_points(self.counter.character, plan.vertex_ids)
            out.append(f)
        return out

    def solve(self, ks: np.ndarray, history: np.ndarray) -> tuple[int, int, float]:
        """One L-BFGS-B solve of the window's increments from where they are. -> iterations, evaluations,
        and the penalty after over the penalty before (nan when there was none)"""
        s = self.settings
        fun = window_objective(self.prepare(ks), history, self.objective, s)
        x0 = self.delta[ks].ravel()
        f0 = fun(x0)[0]
        scale = 1.0 / f0 if f0 > 0 else 1.0

        def scaled(x):
            f, g = fun(x)
            return f * scale, g * scale

        lo = np.maximum(x0 - s.step_bound, -s.max_angle)
        hi = np.minimum(x0 + s.step_bound, s.max_angle)
        # The legs of planted feet do not move: their increments stay where they are.
        frozen = np.repeat(self.frozen[self.keys[ks]].reshape(-1), 3)
        lo[frozen], hi[frozen] = x0[frozen], x0[frozen]
        res = minimize(scaled, x0, jac=True, method="L-BFGS-B", bounds=list(zip(lo, hi)),
                       options=dict(maxiter=s.max_iter, maxcor=10, ftol=_FTOL, gtol=_GTOL))
        self.delta[ks] = res.x.reshape(self.delta[ks].shape)
        xi0 = fun.penalty(x0)
        ratio = fun.penalty(res.x) / xi0 if xi0 > 0 else float("nan")
        return int(res.nit), int(res.nfev), ratio

    def history(self, first: int) -> np.ndarray:
        """Corrections of the (up to two) committed key frames before ``first``. (h, J, 3)"""
        ks = range(max(0, first - 2), first)
        nj = self.target.shape[1]
        return np.stack([self.correction(k) for k in ks]) if first else np.zeros((0, nj, 3))

    def run_window(self, ks: np.ndarray, rounds: int) -> tuple[int, int]:
        """Detect and solve a window up to ``rounds`` times. -> iterations, evaluations"""
        s = self.settings
        history = self.history(int(ks[0]))
        iters = evals = 0
        last_total = last_counts = None
        for r in range(rounds + 1):
            if r == rounds and r > 0:
                # The commit verifies the committed frames; the next window detects its overlap frames.
                break
            for k in ks.tolist():
                self.detect(k)
            totals = np.array([self.found[k].total for k in ks])
            counts = np.array([self.found[k].count for k in ks])
            if r == rounds:
                break
            if counts.max() == 0 and (r > 0 or (not np.any(self.delta[ks]) and not np.any(history))):
                break
            tolerance = np.maximum(s.pair_tolerance, np.floor(s.pair_tolerance_share * self.first_pairs[ks]))
            if r > 0 and np.all(counts <= tolerance):
                break
            # A solve that removed little has met the motion terms' balance: another finds as many pairs again.
            if r > 0 and s.min_progress > 0 and counts.sum() > (1.0 - s.min_progress) * last_counts.sum():
                break
            if last_total is not None:
                # A frame that slid out of its pair set into clearly more pairs restarts from its best candidate.
                worse = totals > WORSE_FACTOR * last_total + WORSE_MARGIN
                for k in ks[worse].tolist():
                    self.delta[k] = self.best[k]
                    self.detect(k)
            last_total, last_counts = totals, counts
            it, ev, kept = self.solve(ks, history)
            iters, evals = iters + it, evals + ev
            # The same stop, told by the penalty before any detection: the solve evaluated it at both ends
            # already, where a detection costs a skinning and collision test of every frame.
            if s.min_progress > 0 and kept > 1.0 - s.min_progress:
                break
        return iters, evals

    def commit(self, k: int) -> None:
        """Key frame ``k`` is done: its increments as solved are kept for the guard over the whole clip
        (:mod:`.guard`), and its detections' memory is freed."""
        self.solved[k] = self.delta[k]
        if self.found[k] is not None:
            self.found[k].vertices = None
        self.pairs[k] = None
        for old in [j for j in self.terms if j < k - 2]:
            del self.terms[old]

    def run(self) -> None:
        """Every window, in time order, committing each one's frames before the overlap."""
        s = self.settings
        nk = self.keys.shape[0]
        if self.counter.variable.shape[0] == 0:
            for k in range(nk):
                self.commit(k)
            return
        hop = s.window - s.overlap
        first = 0
        while first < nk:
            start = time.perf_counter()
            last = min(first + s.window, nk)
            ks = np.arange(first, last)
            if first > 0:
                # New frames start from the previous frame's increments.
                seen = min(first + s.overlap, last)
                for k in range(seen, last):
                    self.delta[k] = self.delta[seen - 1]
            iters = evals = 0
            rounds = s.redetect
            if first == 0 and ks.shape[0] > 1:
                # The cold start on the first frame alone (a window's evaluation costs every frame of it),
                # its increments the warm start of the rest of the window.
                iters, evals = self.run_window(ks[:1], s.redetect * COLD_START_ROUNDS)
                self.delta[ks[1:]] = self.delta[ks[0]]
            elif first == 0:
                rounds = s.redetect * COLD_START_ROUNDS
            it, ev = self.run_window(ks, rounds)
            iters, evals = iters + it, evals + ev
            done = ks if last == nk else ks[:hop]
            for k in done.tolist():
                self.commit(k)
            n = done.shape[0]
            self.ms[done] += (time.perf_counter() - start) * 1e3 / n
            self.iterations[done] += iters / n
            self.evaluations[done] += evals / n
            first = int(done[-1]) + 1
