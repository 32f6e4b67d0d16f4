"""The shape-aware optimizer: per frame, L-BFGS-B on rotation increments against a self-collision penalty.

Per frame ``t`` (lengths divided by the character's height):

    L(delta) = lam * xi(delta) / F + (1 - lam) * (MSE(delta) + temporal_weight * TEMP(delta))

- ``xi``: the bidirectional conic-field penalty of the colliding face pairs (``method="face"``), or the
  per-vertex penetration penalty of :mod:`vertex_baseline` (``method="vertex"``); ``F`` the number of faces
  (vertices for the vertex variant) so the term is a per-element average;
- ``MSE``: mean over joints of the squared distance between the joint positions and the reference's, the
  reference moved so its root coincides with the frame's root (root-aligned);
- ``TEMP``: the same mean of the distance between this frame's correction (joint positions minus the
  reference's) and a prediction from the previous two optimised frames, ``c1 + 0.7 (c1 - c2)`` (a damped
  constant velocity; the previous correction alone for the second frame), which keeps the corrections
  smooth in time.

Variables are rotation-vector increments on the variable joints, each component bounded by
``max_angle``, warm-started from the previous frame's result; one solve moves them at most ``step_bound``
(a trust region). The penalty's pair set is detected at the current iterate and held fixed within one
``scipy.optimize.minimize(method="L-BFGS-B", jac=True)`` solve; detection and solve repeat up to
``redetect`` times per frame (three times as many on the first, cold frame), each round's pairs joining
the set. A solve that leaves clearly more pairs than it started with slid out of its pair set: its pairs
join the set and the next solve starts again from the best candidate so far. A frame stops early once no
more than ``pair_tolerance`` pairs are left; the frame's last solve is not detected in the loop (the final
pass checks it).

The guard: after the last frame the increments are smoothed over time with a short Gaussian
(``smooth_frames``), and every frame is detected on the whole mesh. A frame keeps the first of these that
has no more penalised colliding pairs than the best candidate a detection checked during the frame, and
no more than the input frame: the smoothed result, a blend of the smoothed and the unsmoothed result,
the unsmoothed result, that best candidate; else the input frame itself, to the bit. So no frame comes back with more penalised pairs than it was given
(``CollisionReport.kept`` says which each frame is). The input is counted only as far as the guard needs
(``CollisionModel.count_at_least``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.optimize import minimize

from ... import quat
from ...character import Character
from ...errors import InvalidDataError
from ...motion import Motion
from ._blas import single_thread_blas
from .detect import CollisionModel
from .kinematics import FramePose
from .parts import default_variable_joints
from .penalty import PenaltyPlan

DEFAULT_SIGMA = 0.01
DEFAULT_TEMPORAL_WEIGHT = 5.0
TEMPORAL_DAMPING = 0.7
DEFAULT_MAX_ITER = 10
DEFAULT_MAX_ANGLE = 0.35
DEFAULT_STEP_BOUND = 0.1
DEFAULT_REACH = 0.5
COLD_START_ROUNDS = 3
# A frame without collisions only relaxes toward the reference: a few iterations, finished over frames.
RELAX_ITER = 5
# A frame stops solving when a solve left more than WORSE_FACTOR times the pairs plus WORSE_MARGIN.
WORSE_FACTOR = 1.5
WORSE_MARGIN = 5
# A smoothed frame with more pairs than its own result tries this blend of the two before the result.
SMOOTH_BLENDS = (0.5,)
# CollisionReport.kept: what an output frame is.
KEPT_SOLVED, KEPT_UNSMOOTHED, KEPT_INPUT, KEPT_CHECKED = 0, 1, 2, 3
DEFAULT_SMOOTH_FRAMES = 1.5
DEFAULT_PAIR_TOLERANCE = 2
_FTOL = 1e-6
_GTOL = 1e-5


@dataclass
class CollisionReport:
    """What the optimizer did, per frame.

    Attributes:
        method: "face" or "vertex".
        collisions_before: penalised colliding face pairs of the input. (T,) int
        collisions_after: the same for the output. (T,) int
        fie_before: percentage of faces in penalised collisions, input. (T,)
        fie_after: the same for the output. (T,)
        ms_per_frame: wall time of the optimisation of each frame (detections and solves, not the
            before/after measurements). (T,)
        iterations: L-BFGS-B iterations per frame, all solves together. (T,) int
        evaluations: objective evaluations per frame. (T,) int
        detections: detections run per frame. (T,) int
        penalty_pairs: colliding pairs the variables can separate at the frame's first detection. (T,) int
        load: ``os.getloadavg()`` at the start, as the timing context.
        kept: what each output frame is: 0 the frame's result smoothed over time (unsmoothed when
            smoothing is off), 1 less smoothed or unsmoothed (smoothing brought pairs back), 3 the best
            candidate a detection checked during the frame (a relaxation toward the reference, checked only
            here, brought pairs back), 2 the input frame (every correction had more penalised pairs, or none
            was needed). (T,) int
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

    def summary(self) -> dict[str, float]:
        """Means over frames, and how many output frames fell back to the unsmoothed best or the input."""
        kept = np.zeros(self.ms_per_frame.shape[0], dtype=np.int64) if self.kept is None else self.kept
        return dict(method=self.method, frames=int(self.ms_per_frame.shape[0]),
                    collisions_before=float(np.mean(self.collisions_before)),
                    collisions_after=float(np.mean(self.collisions_after)),
                    fie_before=float(np.mean(self.fie_before)), fie_after=float(np.mean(self.fie_after)),
                    ms_per_frame=float(np.mean(self.ms_per_frame)),
                    iterations=float(np.mean(self.iterations)), detections=float(np.mean(self.detections)),
                    frames_unsmoothed=int(np.sum(kept == KEPT_UNSMOOTHED)),
                    frames_checked=int(np.sum(kept == KEPT_CHECKED)),
                    frames_input=int(np.sum(kept == KEPT_INPUT)))


class FaceObjective:
    """The face-based penalty: conic fields on both faces of each pair in the penalty's pair set.

    The pair set is chosen by ``pair_set``: "colliding" is the intersecting pairs only, literally;
    "near" (default) adds every box-overlapping pair of the joint pairs that collide. With the colliding
    pairs alone the solver slides the surfaces sideways out of the narrow cones into intersections of
    faces the set does not hold (measured: re-detection after a solve found as many pairs as before, all
    of them new); the near pairs cover the contact region, so the only way out is apart.
    """

    def __init__(self, model: CollisionModel, sigma: float, pair_set: str = "near",
                 variable: np.ndarray | None = None, reach: float | None = DEFAULT_REACH) -> None:
        if pair_set not in ("near", "colliding"):
            raise InvalidDataError(f"pair_set must be 'near' or 'colliding', got {pair_set!r}")
        self.model = model
        self.separable = separable_joint_pairs(model.character.skeleton, variable)
        self.sigma = sigma
        self.pair_set = pair_set
        self.normaliser = float(model.num_faces)
        self.reach = None if reach is None else reach * sigma

    def detect(self, vertices: np.ndarray) -> tuple[np.ndarray, int, int]:
        """The penalty pairs at ``vertices`` (P, 2), the number of colliding pairs the variables can
        separate, and the number of all penalised colliding pairs."""
        return self.select(*self.model.detect(vertices), vertices)

    def select(self, cand: np.ndarray, hit: np.ndarray, vertices: np.ndarray) -> tuple[np.ndarray, int, int]:
        """:meth:`detect` from a detection already made (``CollisionModel.detect``'s candidates and hits)."""
        total = int(np.count_nonzero(hit))
        fj = self.model.face_joint
        # Pairs that move rigidly together under the variables cannot be separated: leave them out.
        movable = self.separable[fj[cand[:, 0]], fj[cand[:, 1]]]
        cand, hit = cand[movable], hit[movable]
        count = int(np.count_nonzero(hit))
        if self.pair_set == "colliding" or count == 0:
            return cand[hit], count, total
        g = self.model.num_units
        part = self.model.face_unit
        key = part[cand[:, 0]] * g + part[cand[:, 1]]
        near = np.isin(key, np.unique(key[hit]))
        return cand[near], count, total

    def plan(self, pairs: np.ndarray, vertices: np.ndarray | None = None) -> PenaltyPlan:
        return PenaltyPlan(self.model.faces, pairs, vertices, self.sigma, self.reach)

    def evaluate(self, plan: PenaltyPlan, points: np.ndarray, need_grad: bool = True):
        return plan.evaluate(points, self.sigma, need_grad, local=True)


def separable_joint_pairs(skeleton, variable: np.ndarray | None) -> np.ndarray:
    """(J, J) bool: True when some variable joint moves one joint relative to the other, i.e. their
    nearest variable ancestors-or-self differ. All True when ``variable`` is None."""
    nj = skeleton.num_joints
    if variable is None:
        return np.ones((nj, nj), dtype=bool)
    is_var = np.zeros(nj, dtype=bool)
    is_var[np.asarray(variable, dtype=np.int64)] = True
    anchor = np.full(nj, -1, dtype=np.int64)
    for k in range(nj):
        if is_var[k]:
            anchor[k] = k
        elif skeleton.parents[k] >= 0:
            anchor[k] = anchor[skeleton.parents[k]]
    return anchor[:, None] != anchor[None, :]


def _union(a: np.ndarray | None, b: np.ndarray) -> np.ndarray:
    if a is None or a.shape[0] == 0:
        return b
    if b.shape[0] == 0:
        return a
    return np.unique(np.concatenate([a, b]), axis=0)


class FullSkin:
    """LBS of every vertex of a character under a frame's increments, set up once per character.

    The blend runs as one sparse product ``W^T``-side into a component-major (12, V) array, so the final
    per-vertex transform is a few operations on contiguous rows (3 ms -> about 1 ms on Xbot).
    """

    def __init__(self, character: Character, rest_rot: np.ndarray, rest_pos: np.ndarray, scale: float) -> None:
        self.scale = scale
        self.weights_t = character.weight_matrix.T.tocsr()  # (J, V)
        self.rest_rot_t = np.swapaxes(quat.to_matrix(rest_rot), 1, 2)
        self.rest_pos = rest_pos * scale
        self.vertices_t = np.ascontiguousarray((np.asarray(character.vertices) * scale).T)  # (3, V)

    def __call__(self, pose: FramePose, state: dict) -> np.ndarray:
        """Posed vertices, (V, 3) (a transposed view of a component-major array)."""
        return self.posed(*pose.all_joints(state))

    def world(self, world_rotations: np.ndarray, world_positions: np.ndarray) -> np.ndarray:
        """Posed vertices of one frame's FK, (J, 4) quaternions and (J, 3) unscaled positions. -> (V, 3)"""
        return self.posed(quat.to_matrix(world_rotations), world_positions * self.scale)

    def posed(self, rot: np.ndarray, pos: np.ndarray) -> np.ndarray:
        """Posed vertices from world rotation matrices (J, 3, 3) and scaled positions (J, 3). -> (V, 3)"""
        m = rot @ self.rest_rot_t                           # W_j R_rest_j^T
        t = pos - np.einsum("jik,jk->ji", m, self.rest_pos)
        coeff = np.concatenate([m.reshape(-1, 9), t], axis=1)  # (J, 12)
        blended = np.asarray((self.weights_t.T @ coeff).T, order="C")  # (12, V)
        v = self.vertices_t
        out = np.empty((3, v.shape[1]))
        for c in range(3):
            row = blended[3 * c] * v[0]
            row += blended[3 * c + 1] * v[1]
            row += blended[3 * c + 2] * v[2]
            row += blended[9 + c]
            out[c] = row
        return out.T


def skin_full(character: Character, pose: FramePose, state: dict, rest_rot: np.ndarray,
              rest_pos: np.ndarray, scale: float) -> np.ndarray:
    """All vertices of the frame under the state's increments, scaled. -> (V, 3)"""
    return FullSkin(character, rest_rot, rest_pos, scale)(pose, state)


def optimize_collisions(motion: Motion, character: Character, *, reference: Motion | None = None,
                        lam: float = 0.7, method: str = "face", variable_joints=None, joint_groups=None,
                        rest_pose=None, sigma: float | None = None, redetect: int = 2, excluded_pairs=None,
                        temporal_weight: float = DEFAULT_TEMPORAL_WEIGHT, max_iter: int = DEFAULT_MAX_ITER,
                        max_angle: float = DEFAULT_MAX_ANGLE, neighbour_hops: int = 2,
                        rest_margin: float = 0.0, model: CollisionModel | None = None,
                        pair_set: str = "near", carry_pairs: bool = False,
                        step_bound: float = DEFAULT_STEP_BOUND, reach: float | None = DEFAULT_REACH,
                        smooth_frames: float = DEFAULT_SMOOTH_FRAMES, pair_tolerance: int = DEFAULT_PAIR_TOLERANCE,
                        measure: bool = True) -> tuple[Motion, CollisionReport]:
    """Remove self-collisions of a skinned character from a motion, staying close to a reference.

    Args:
        motion: the clip on ``character``'s skeleton to repair.
        character: the skinned character.
        reference: whose joint positions to stay close to (same skeleton and frames); default ``motion``.
        lam: weight of the penalty against the joint-position terms, in (0, 1). 0.7 is the paper's best.
        method: "face" (conic field on colliding face pairs) or "vertex" (the per-vertex baseline).
        variable_joints: joint indices or names the optimizer may rotate; default the non-leaf joints that
            are not fingers.
        joint_groups: part id per joint (J,); default each joint its own part.
        rest_pose: (world_rot (J, 4), world_pos (J, 3)) whose contacts are never penalised; default the
            skeleton's rest pose.
        sigma: cone height of the field as a fraction of the height; default 0.01.
        redetect: solves per frame at most (three times as many on the first frame).
        excluded_pairs: user pairs of joints whose parts are never penalised.
        temporal_weight: weight of the temporal term relative to the MSE term.
        max_iter: L-BFGS-B iterations per solve at most.
        max_angle: bound on each component of a rotation increment, radians.
        neighbour_hops, rest_margin: see :class:`CollisionModel`.
        model: a prebuilt :class:`CollisionModel` (then joint_groups, rest_pose, excluded_pairs,
            neighbour_hops and rest_margin are ignored).
        pair_set: which pairs the face penalty holds: "near" or "colliding" (see :class:`FaceObjective`).
        carry_pairs: start each frame's pair set with the previous frame's.
        step_bound: trust region of one solve: each increment component moves at most this far (radians)
            from where the solve starts, since a pair set describes the contacts near its pose.
        reach: evaluations of the field whose vertex is farther than ``reach * sigma`` from its receiver's
            cone at detection are left out of the solve (None keeps all); the next detection catches a
            vertex that travels farther.
        smooth_frames: standard deviation, in frames, of a Gaussian applied over time to the increments
            after the per-frame solves (0 turns it off).
        pair_tolerance: after the first solve of a frame, stop once this few colliding pairs are left.
        measure: report the input's and the output's collisions per frame (what the guard did not count
            already is counted untimed); False reports zeros for both.

    Returns:
        The optimised motion (same skeleton, frames, root and translations) and a :class:`CollisionReport`.
    """
    with single_thread_blas():
        return _optimize(motion, character, reference=reference, lam=lam, method=method,
                         variable_joints=variable_joints, joint_groups=joint_groups, rest_pose=rest_pose,
                         sigma=sigma, redetect=redetect, excluded_pairs=excluded_pairs,
                         temporal_weight=temporal_weight, max_iter=max_iter, max_angle=max_angle,
                         neighbour_hops=neighbour_hops, rest_margin=rest_margin, model=model,
                         pair_set=pair_set, carry_pairs=carry_pairs, step_bound=step_bound, reach=reach,
                         smooth_frames=smooth_frames, pair_tolerance=pair_tolerance, measure=measure)


def _optimize(motion: Motion, character: Character, *, reference: Motion | None = None,
                        lam: float = 0.7, method: str = "face", variable_joints=None, joint_groups=None,
                        rest_pose=None, sigma: float | None = None, redetect: int = 2, excluded_pairs=None,
                        temporal_weight: float = DEFAULT_TEMPORAL_WEIGHT, max_iter: int = DEFAULT_MAX_ITER,
                        max_angle: float = DEFAULT_MAX_ANGLE, neighbour_hops: int = 2,
                        rest_margin: float = 0.0, model: CollisionModel | None = None,
                        pair_set: str = "near", carry_pairs: bool = False,
                        step_bound: float = DEFAULT_STEP_BOUND, reach: float | None = DEFAULT_REACH,
                        smooth_frames: float = DEFAULT_SMOOTH_FRAMES, pair_tolerance: int = DEFAULT_PAIR_TOLERANCE,
                        measure: bool = True) -> tuple[Motion, CollisionReport]:
    import os

    if not character.has_mesh:
        raise InvalidDataError(f"character {character.name!r} has no mesh; the shape stage needs one")
    skel = character.skeleton
    if motion.skeleton.num_joints != skel.num_joints:
        raise InvalidDataError(f"motion has {motion.skeleton.num_joints} joints, character "
                               f"{character.name!r} has {skel.num_joints}")
    reference = motion if reference is None else reference
    if reference.num_frames != motion.num_frames or reference.skeleton.num_joints != skel.num_joints:
        raise InvalidDataError("reference must have the motion's frames and joints")
    if not 0.0 < lam < 1.0:
        raise InvalidDataError(f"lam must be in (0, 1), got {lam}")
    if method not in ("face", "vertex"):
        raise InvalidDataError(f"method must be 'face' or 'vertex', got {method!r}")
    load = os.getloadavg()
    if model is None:
        model = CollisionModel(character, joint_groups=joint_groups, neighbour_hops=neighbour_hops,
                               excluded_pairs=excluded_pairs, rest_pose=rest_pose, rest_margin=rest_margin)
    if variable_joints is None:
        variable = default_variable_joints(skel)
    else:
        try:
            variable = np.unique(np.array([skel.index(v) if isinstance(v, str) else int(v)
                                           for v in variable_joints], dtype=np.int64))
        except KeyError as exc:
            raise InvalidDataError(f"variable_joints: {exc.args[0]}") from None
        if variable.size and (variable.min() < 0 or variable.max() >= skel.num_joints):
            raise InvalidDataError(f"variable_joints name joints outside 0..{skel.num_joints - 1}")
    sigma = DEFAULT_SIGMA if sigma is None else float(sigma)
    if method == "face":
        objective = FaceObjective(model, sigma, pair_set, variable, reach)
    else:
        from .vertex_baseline import VertexObjective
        objective = VertexObjective(model, sigma, variable)

    height = model.height
    scale = 1.0 / height
    rest_rot, rest_pos = skel.rest_pose
    nv = variable.shape[0]
    tr = motion.local_translations()
    base_rot, base_pos = motion.fk()
    _, ref_pos = reference.fk()
    # Root-aligned reference: the reference's pose moved onto the motion's root.
    target = (ref_pos - ref_pos[:, :1] + base_pos[:, :1]) * scale
    out_rot = motion.rotations.copy()
    nt = motion.num_frames
    ms = np.zeros(nt)
    iters = np.zeros(nt, dtype=np.int64)
    evals = np.zeros(nt, dtype=np.int64)
    dets = np.zeros(nt, dtype=np.int64)
    first_pairs = np.zeros(nt, dtype=np.int64)
    if nv == 0:
        # Nothing may move: the motion comes back as it is, with its collisions measured.
        redetect = 0
    full_skin = FullSkin(character, rest_rot, rest_pos, scale)
    # Whole-frame counts of penalised pairs of the input, computed the way frame_collisions computes them
    # (so the guard below compares like with like).
    input_count = np.full(nt, -1, dtype=np.int64)   # -1: not counted in full yet
    input_fie = np.full(nt, np.nan)
    input_lower = np.zeros(nt, dtype=np.int64)      # pairs the input has at least

    def input_has_at_least(t: int, k: int) -> bool:
        """Whether input frame ``t`` has ``k`` or more penalised pairs (searching only as far as needed)."""
        if input_count[t] >= 0:
            return bool(input_count[t] >= k)
        if input_lower[t] >= k:
            return True
        n, full = model.count_at_least(full_skin.world(base_rot[t], base_pos[t]), k)
        dets[t] += 1
        if full:
            input_count[t] = n
        input_lower[t] = max(input_lower[t], n)
        return n >= k

    primary = np.zeros((nt, nv, 3))       # the frame's result: its last solve, or its best checked candidate
    best = np.zeros((nt, nv, 3))          # the best checked candidate (the input is one)
    best_count = np.zeros(nt, dtype=np.int64)
    delta = np.zeros((nv, 3))
    prev_correction = prev_prev_correction = None
    carried = None
    for t in range(nt):
        start = time.perf_counter()
        pose = FramePose(skel, motion.rotations[t], motion.root_positions[t], None if tr is None else tr[t],
                         variable, scale, base_world=(base_rot[t], base_pos[t]))
        joints = pose.joint_points()
        tgt = target[t]
        # The correction this frame is pulled toward: the previous one, moved on at a damped velocity.
        if prev_correction is None:
            temporal = None
        elif prev_prev_correction is None:
            temporal = prev_correction
        else:
            temporal = prev_correction + TEMPORAL_DAMPING * (prev_correction - prev_prev_correction)
        pairs = carried if carry_pairs else None
        # The first frame starts cold, from no correction: it gets more rounds, so the clip does not open
        # with a ramp of corrections over its first frames (a jerk the jitter metric sees).
        rounds = redetect * COLD_START_ROUNDS if t == 0 else redetect
        checked: list[tuple[int, np.ndarray]] = []   # (penalised pairs, increments) a detection checked
        fun = None                                    # the objective of the latest solve
        result = None                                 # a relaxation's increments (checked by the final pass)
        solved = False
        last_total = 0
        relaxing = False
        for r in range(rounds + 1):
            if np.any(delta):
                x = full_skin(pose, pose.forward(delta))
                found, count, total = objective.detect(x)
            else:
                # The input itself, skinned the way frame_collisions skins it: its count is the guard's.
                x = full_skin.world(base_rot[t], base_pos[t])
                cand, hit = model.detect(x)
                input_count[t], input_fie[t] = _hit_counts(model, cand, hit)
                found, count, total = objective.select(cand, hit, x)
            dets[t] += 1
            if r == 0:
                first_pairs[t] = count
            checked.append((total, delta))
            if r == rounds:
                break
            if solved and total > WORSE_FACTOR * last_total + WORSE_MARGIN:
                # The solve slid out of its pair set into clearly more pairs elsewhere (towards a reference
                # deep in collision, typically). Those pairs now join the set, and the next solve starts
                # again from the best checked candidate. (A solve that is only a little worse often leads
                # on from where it is: robot.glb's first frame went 109, 36, 39, then 0.)
                pairs = _union(pairs, found)
                k = min(range(len(checked)), key=lambda i: checked[i][0])
                delta = checked[k][1]
                x = full_skin(pose, pose.forward(delta))
                found, count, total = np.zeros((0, 2), dtype=np.int64), checked[k][0], checked[k][0]
                if count == 0:
                    break
            if count == 0:
                if solved or not np.any(delta):
                    break
                plan = verts = None   # no pairs: only relax toward the reference
                relaxing = True
            elif solved and count <= pair_tolerance:
                # A few stubborn pairs are not worth another solve (the next frame, warm started from
                # here, sees them again).
                break
            else:
                pairs = _union(pairs, found)
                plan, verts = _penalty_points(character, pose, objective, pairs, rest_rot, rest_pos, scale, x)
            delta, res = _solve(pose, joints, verts, plan, objective, tgt, temporal, lam, temporal_weight,
                                delta, step_bound, max_angle, RELAX_ITER if relaxing else max_iter)
            fun = res.fun_object
            iters[t] += int(res.nit)
            evals[t] += int(res.nfev)
            solved = True
            last_total = total
            if relaxing:
                # Only relaxed toward the reference: the final pass checks the whole frame (and falls back to
                # the best checked candidate).
                result = delta
                break
        best_count[t], best[t] = _best_candidate(checked, fun)
        if 0 < checked[0][0] <= best_count[t] and np.any(best[t]):
            # No solve improved on the warm start: the input competes, so that the next frame is not warm
            # started from a pose worse than the input. (The final pass guards every frame against its
            # input anyway.)
            zero = np.zeros((nv, 3))
            if not input_has_at_least(t, best_count[t]) or (
                    input_count[t] == best_count[t] and fun is not None
                    and fun(zero.ravel())[0] < fun(best[t].ravel())[0]):
                best_count[t], best[t], result = input_count[t], zero, None
        primary[t] = best[t] if result is None else result
        carried = pairs
        delta = primary[t]
        p, _ = joints.positions(pose.forward(delta))
        prev_prev_correction = prev_correction
        prev_correction = p - tgt
        ms[t] = (time.perf_counter() - start) * 1e3

    # The final pass: smoothing over time, then the guard on whole frames. Each frame takes the first of
    # these with no more penalised pairs than its best checked candidate and than the input: the smoothed
    # result, a blend of it with the result (a smaller jump), the result, the best checked candidate
    # (against the input alone), else the input.
    start = time.perf_counter()
    levels = []
    if smooth_frames > 0 and nt > 1 and nv > 0 and np.any(primary):
        # Per-frame solves pick slightly different corrections frame to frame; a short Gaussian over time
        # removes that jitter (measured: jerk ratio 9.1 -> 1.8 on a deep-contact clip, FIE not worse).
        smooth = gaussian_filter1d(primary, smooth_frames, axis=0, mode="nearest")
        levels.append((KEPT_SOLVED, smooth))
        for w in SMOOTH_BLENDS:
            levels.append((KEPT_UNSMOOTHED, w * smooth + (1.0 - w) * primary))
        levels.append((KEPT_UNSMOOTHED, primary))
    else:
        levels.append((KEPT_SOLVED, primary))
    levels.append((KEPT_CHECKED, best))
    kept = np.full(nt, KEPT_INPUT, dtype=np.int64)
    after = np.zeros(nt, dtype=np.int64)
    fie_a = np.zeros(nt)
    out_rot = motion.rotations.copy()
    pending = np.arange(nt)
    previous = None
    for code, increments in levels:
        # Frames whose increments are those of the level before failed with them already.
        if previous is not None:
            pending = pending[np.any(increments[pending] != previous[pending], axis=(1, 2))]
        previous = increments
        moved = pending[np.any(increments[pending] != 0, axis=(1, 2))]
        if moved.size == 0:
            continue
        trial = motion.rotations.copy()
        trial[np.ix_(moved, variable)] = quat.mul(motion.rotations[np.ix_(moved, variable)],
                                                 quat.from_rotvec(increments[moved]))
        counts, fies = _frame_counts(model, full_skin, *motion.skeleton.fk(trial, motion.root_positions, tr), moved)
        dets[moved] += 1
        # Not more than the frame's best checked candidate (except that candidate itself), and never more
        # than the input.
        ok = counts <= best_count[moved] if code != KEPT_CHECKED else np.ones(moved.size, dtype=bool)
        for k in np.flatnonzero(ok & (counts > 0)).tolist():
            ok[k] = input_has_at_least(int(moved[k]), int(counts[k]))
        win = moved[ok]
        out_rot[win] = trial[win]
        after[win], fie_a[win], kept[win] = counts[ok], fies[ok], code
        pending = np.setdiff1d(pending, win)
    # Frames that come back as they were given (no correction, or every correction was worse) keep the
    # input's rotations to the bit, and its counts.
    ms += (time.perf_counter() - start) * 1e3 / nt
    result_motion = replace(motion, rotations=out_rot)
    # Motion normalises its quaternions, which is not idempotent in floating point: the frames given back
    # unchanged must be the input's to the bit, and every frame exactly what the report counted.
    object.__setattr__(result_motion, "rotations", out_rot)
    if measure:
        # The report's input counts where the optimisation did not need them (not timed).
        rest = np.flatnonzero((input_count < 0) | np.isnan(input_fie))
        if rest.size:
            input_count[rest], input_fie[rest] = frame_collisions(model, character, motion, frames=rest,
                                                                  skin=full_skin)
        keep_input = kept == KEPT_INPUT
        after[keep_input], fie_a[keep_input] = input_count[keep_input], input_fie[keep_input]
        before, fie_b = input_count, input_fie
    else:
        before, fie_b = np.zeros(nt, dtype=np.int64), np.zeros(nt)
        after, fie_a = np.zeros(nt, dtype=np.int64), np.zeros(nt)
    report = CollisionReport(method, before, after, fie_b, fie_a, ms, iters, evals, dets, first_pairs, load,
                             kept)
    return result_motion, report


def _solve(pose: FramePose, joints, verts, plan, objective, target: np.ndarray, temporal, lam: float,
           temporal_weight: float, delta: np.ndarray, step_bound: float, max_angle: float, max_iter: int):
    """One L-BFGS-B solve of a frame from ``delta`` with a fixed pair set (``plan`` None: relax only).

    Returns the new increments (n, 3) and scipy's result, with ``fun_object`` the unscaled objective."""
    fun = _make_objective(pose, joints, verts, plan, objective, target, temporal, lam, temporal_weight)
    # Solve on the objective divided by its starting value, so the tolerances are relative.
    f0 = fun(delta.ravel())[0]
    k = 1.0 / f0 if f0 > 0 else 1.0

    def scaled(x):
        f, g = fun(x)
        return f * k, g * k

    # A trust region: the pair set describes the contacts near the pose it was detected at.
    d0 = delta.ravel()
    lo = np.maximum(d0 - step_bound, -max_angle)
    hi = np.minimum(d0 + step_bound, max_angle)
    res = minimize(scaled, d0, jac=True, method="L-BFGS-B", bounds=list(zip(lo, hi)),
                   options=dict(maxiter=max_iter, maxcor=10,
                                ftol=_FTOL, gtol=_GTOL))
    res.fun_object = fun
    return res.x.reshape(delta.shape), res


def _best_candidate(candidates: list[tuple[int, np.ndarray]], fun) -> tuple[int, np.ndarray]:
    """Fewest penalised pairs; among those, the lowest objective of the frame's latest solve."""
    fewest = min(c for c, _ in candidates)
    tied = [d for c, d in candidates if c == fewest]
    if len(tied) == 1 or fun is None:
        return fewest, tied[-1]
    values = [fun(d.ravel())[0] for d in tied]
    return fewest, tied[int(np.argmin(values))]


def _penalty_points(character: Character, pose: FramePose, objective, pairs: np.ndarray,
                    rest_rot: np.ndarray, rest_pos: np.ndarray, scale: float, vertices: np.ndarray | None = None):
    """The penalty plan of a pair set and its vertices as a PointSet of the frame (None, None if empty)."""
    if pairs is None or pairs.shape[0] == 0:
        return None, None
    plan = objective.plan(pairs, vertices)
    if plan.num_pairs == 0:
        return None, None
    ids = plan.vertex_ids
    verts = pose.vertex_points(character.skin_joints[ids], character.skin_weights[ids], character.vertices[ids],
                               rest_rot, rest_pos, scale)
    return plan, verts


def frame_objective(motion: Motion, character: Character, frame: int, *, method: str = "face",
                    lam: float = 0.7, sigma: float | None = None, variable_joints=None,
                    model: CollisionModel | None = None, temporal: np.ndarray | None = None,
                    temporal_weight: float = DEFAULT_TEMPORAL_WEIGHT, pair_set: str = "near"):
    """The objective the optimizer minimises for one frame, with the pair set detected at the input pose.

    For tests and inspection: the same pieces as :func:`optimize_collisions` uses (reference = motion).

    Args:
        temporal: the correction the temporal term pulls toward, height units. (J, 3) or None

    Returns:
        ``fun(x) -> (value, gradient)`` over the flattened increments (3 n,), n, and the penalty pairs.
    """
    skel = character.skeleton
    if model is None:
        model = CollisionModel(character)
    variable = default_variable_joints(skel) if variable_joints is None else np.asarray(variable_joints)
    sigma = DEFAULT_SIGMA if sigma is None else float(sigma)
    if method == "face":
        objective = FaceObjective(model, sigma, pair_set, variable)
    else:
        from .vertex_baseline import VertexObjective
        objective = VertexObjective(model, sigma, variable)
    scale = 1.0 / model.height
    rest_rot, rest_pos = skel.rest_pose
    tr = motion.local_translations()
    base_rot, base_pos = motion.fk()
    pose = FramePose(skel, motion.rotations[frame], motion.root_positions[frame], None if tr is None else tr[frame],
                     variable, scale, base_world=(base_rot[frame], base_pos[frame]))
    joints = pose.joint_points()
    state = pose.forward(np.zeros((variable.shape[0], 3)))
    pairs = objective.detect(skin_full(character, pose, state, rest_rot, rest_pos, scale))[0]
    plan, verts = _penalty_points(character, pose, objective, pairs, rest_rot, rest_pos, scale)
    target = base_pos[frame] * scale
    fun = _make_objective(pose, joints, verts, plan, objective, target, temporal, lam, temporal_weight)
    return fun, variable.shape[0], pairs


def _make_objective(pose: FramePose, joints, verts, plan, objective, target: np.ndarray,
                    temporal: np.ndarray | None, lam: float, temporal_weight: float):
    nj = target.shape[0]
    w_pen = lam / objective.normaliser
    w_pos = (1.0 - lam) / nj

    def fun(x: np.ndarray) -> tuple[float, np.ndarray]:
        state = pose.forward(x.reshape(-1, 3))
        p, yj = joints.positions(state)
        diff = p - target
        value = w_pos * float(np.sum(diff * diff))
        g_p = 2.0 * w_pos * diff
        if temporal is not None:
            change = diff - temporal
            value += w_pos * temporal_weight * float(np.sum(change * change))
            g_p += 2.0 * w_pos * temporal_weight * change
        torque = joints.torque(state, yj, g_p)
        if plan is not None:
            xv, yv = verts.positions(state)
            xi, g_x = objective.evaluate(plan, xv)
            value += w_pen * xi
            torque += verts.torque(state, yv, w_pen * g_x)
        return value, pose.delta_gradient(state, torque).ravel()

    return fun


def frame_collisions(model: CollisionModel, character: Character, motion: Motion, frames=None,
                     skin: "FullSkin | None" = None) -> tuple[np.ndarray, np.ndarray]:
    """Penalised colliding pairs and FIE (percent) per frame of a motion on the full mesh. -> (T,), (T,)

    Every frame is skinned on its own from the motion's FK, so a frame's count depends on that frame's
    pose alone (the optimizer's guard compares input and output frames with it).

    Args:
        frames: frame indices to measure, (N,); default all. The results then have shape (N,).
        skin: a :class:`FullSkin` of the character to reuse.
    """
    if skin is None:
        rest_rot, rest_pos = character.skeleton.rest_pose
        skin = FullSkin(character, rest_rot, rest_pos, 1.0 / model.height)
    frames = np.arange(motion.num_frames) if frames is None else np.asarray(frames, dtype=np.int64).reshape(-1)
    return _frame_counts(model, skin, *motion.fk(), frames)


def _frame_counts(model: CollisionModel, skin: "FullSkin", world_rotations: np.ndarray,
                  world_positions: np.ndarray, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`frame_collisions` from the motion's FK, (T, J, 4) and (T, J, 3), for ``frames`` (N,)."""
    counts = np.zeros(frames.shape[0], dtype=np.int64)
    fie = np.zeros(frames.shape[0])
    for k, t in enumerate(frames.tolist()):
        counts[k], fie[k] = _count_frame(model, skin, world_rotations[t], world_positions[t])
    return counts, fie


def _count_frame(model: CollisionModel, skin: FullSkin, world_rotations: np.ndarray,
                 world_positions: np.ndarray) -> tuple[int, float]:
    """Penalised colliding pairs and FIE (percent) of one frame given its FK. (J, 4), (J, 3)"""
    return _hit_counts(model, *model.detect(skin.world(world_rotations, world_positions)))


def _hit_counts(model: CollisionModel, cand: np.ndarray, hit: np.ndarray) -> tuple[int, float]:
    """Penalised colliding pairs and FIE (percent) of a detection's candidates and hits."""
    return int(np.count_nonzero(hit)), 100.0 * float(model.faces_in_pairs(cand[hit]).mean())
