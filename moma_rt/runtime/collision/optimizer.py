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
``max_angle``, warm-started from the previous frame's solution; one solve moves them at most
``step_bound`` (a trust region). The penalty's pair set is detected at the current iterate and held fixed
within one ``scipy.optimize.minimize(method="L-BFGS-B", jac=True)`` solve; detection and solve repeat up to
``redetect`` times per frame (three times as many on the first, cold frame), each round's pairs joining
the set; every solve is checked by the next detection, which undoes it when it left clearly more
colliding pairs than before (then the frame stops), and the frame stops early once no more than ``pair_tolerance`` pairs
are left. After the last frame the increments are smoothed over time
with a short Gaussian (``smooth_frames``).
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
# A solve is undone when it leaves more than WORSE_FACTOR times the colliding pairs plus WORSE_MARGIN: a
# safety net for solves that push into new contacts, not a tie-breaker.
WORSE_FACTOR = 1.5
WORSE_MARGIN = 5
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
        penalty_pairs: size of the penalty's pair set in the frame's first solve. (T,) int
        load: ``os.getloadavg()`` at the start, as the timing context.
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

    def summary(self) -> dict[str, float]:
        """Means over frames."""
        return dict(method=self.method, frames=int(self.ms_per_frame.shape[0]),
                    collisions_before=float(np.mean(self.collisions_before)),
                    collisions_after=float(np.mean(self.collisions_after)),
                    fie_before=float(np.mean(self.fie_before)), fie_after=float(np.mean(self.fie_after)),
                    ms_per_frame=float(np.mean(self.ms_per_frame)),
                    iterations=float(np.mean(self.iterations)), detections=float(np.mean(self.detections)))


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

    def detect(self, vertices: np.ndarray) -> tuple[np.ndarray, int]:
        """The penalty pairs at ``vertices`` (P, 2) and the number of colliding pairs."""
        cand, hit = self.model.detect(vertices)
        fj = self.model.face_joint
        # Pairs that move rigidly together under the variables cannot be separated: leave them out.
        movable = self.separable[fj[cand[:, 0]], fj[cand[:, 1]]]
        cand, hit = cand[movable], hit[movable]
        count = int(np.count_nonzero(hit))
        if self.pair_set == "colliding" or count == 0:
            return cand[hit], count
        g = self.model.num_units
        part = self.model.face_unit
        key = part[cand[:, 0]] * g + part[cand[:, 1]]
        near = np.isin(key, np.unique(key[hit]))
        return cand[near], count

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
        self.weights_t = character.weight_matrix.T.tocsr()  # (J, V)
        self.rest_rot_t = np.swapaxes(quat.to_matrix(rest_rot), 1, 2)
        self.rest_pos = rest_pos * scale
        self.vertices_t = np.ascontiguousarray((np.asarray(character.vertices) * scale).T)  # (3, V)

    def __call__(self, pose: FramePose, state: dict) -> np.ndarray:
        """Posed vertices, (V, 3) (a transposed view of a component-major array)."""
        rot, pos = pose.all_joints(state)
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
        sigma: cone height of the field as a fraction of the height; default 0.05.
        redetect: detections (and solves) per frame at most.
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
        measure: also detect on the input and output frames for the report (not timed).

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
    nj = skel.num_joints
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
    delta = np.zeros((nv, 3))
    if nv == 0:
        # Nothing may move: the motion comes back as it is, with its collisions measured.
        redetect = 0
    deltas = np.zeros((motion.num_frames, nv, 3))
    full_skin = FullSkin(character, rest_rot, rest_pos, scale)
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
        best_count, best_delta = None, delta
        solved = penalised = False
        for r in range(rounds + 1):
            state = pose.forward(delta)
            x = full_skin(pose, state)
            found, count = objective.detect(x)
            dets[t] += 1
            if r == 0:
                first_pairs[t] = count
            if penalised and count > WORSE_FACTOR * best_count + WORSE_MARGIN:
                # The last solve traded its pairs for clearly more elsewhere: undo it and stop. (A solve
                # without pairs only relaxes toward the reference; what it uncovers is solved next.)
                delta = best_delta
                break
            if best_count is None or count <= best_count or not penalised:
                best_count, best_delta = count, delta
            if r == rounds or (count == 0 and (solved or not np.any(delta))):
                break
            if solved and count <= pair_tolerance:
                # A few stubborn pairs are not worth another solve (the next frame, warm started from
                # here, sees them again).
                break
            pairs = _union(pairs, found)
            plan, verts = _penalty_points(character, pose, objective, pairs, rest_rot, rest_pos, scale, x)
            fun = _make_objective(pose, joints, verts, plan, objective, tgt, temporal, lam, temporal_weight)
            # Solve on the objective divided by its starting value, so the tolerances are relative.
            f0 = fun(delta.ravel())[0]
            k = 1.0 / f0 if f0 > 0 else 1.0

            def scaled(x, fun=fun, k=k):
                f, g = fun(x)
                return f * k, g * k

            # A trust region: the pair set describes the contacts near the pose it was detected at.
            d0 = delta.ravel()
            lo = np.maximum(d0 - step_bound, -max_angle)
            hi = np.minimum(d0 + step_bound, max_angle)
            res = minimize(scaled, d0, jac=True, method="L-BFGS-B", bounds=list(zip(lo, hi)),
                           options=dict(maxiter=max_iter if plan is not None else RELAX_ITER, maxcor=10,
                                        ftol=_FTOL, gtol=_GTOL))
            delta = res.x.reshape(nv, 3)
            solved = True
            penalised = plan is not None
            iters[t] += int(res.nit)
            evals[t] += int(res.nfev)
            if not penalised:
                # Only relaxed toward the reference: the next frame's detection sees what that uncovered.
                break
        carried = pairs if pairs is not None else None
        deltas[t] = delta
        out_rot[t] = pose.rotations_with(delta)
        state = pose.forward(delta)
        p, _ = joints.positions(state)
        prev_prev_correction = prev_correction
        prev_correction = p - tgt
        ms[t] = (time.perf_counter() - start) * 1e3
    if smooth_frames > 0 and nt > 1:
        # Per-frame solves pick slightly different corrections frame to frame; a short Gaussian over time
        # removes that jitter (measured: jerk ratio 9.1 -> 1.8 on a deep-contact clip, FIE not worse).
        start = time.perf_counter()
        smooth = gaussian_filter1d(deltas, smooth_frames, axis=0, mode="nearest")
        out_rot[:, variable] = quat.mul(motion.rotations[:, variable], quat.from_rotvec(smooth))
        ms += (time.perf_counter() - start) * 1e3 / nt
    result = replace(motion, rotations=out_rot)
    before = after = np.zeros(nt, dtype=np.int64)
    fie_b = fie_a = np.zeros(nt)
    if measure:
        before, fie_b = frame_collisions(model, character, motion)
        after, fie_a = frame_collisions(model, character, result)
    report = CollisionReport(method, before, after, fie_b, fie_a, ms, iters, evals, dets, first_pairs, load)
    return result, report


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
    pairs, _ = objective.detect(skin_full(character, pose, state, rest_rot, rest_pos, scale))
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


def frame_collisions(model: CollisionModel, character: Character, motion: Motion) -> tuple[np.ndarray, np.ndarray]:
    """Penalised colliding pairs and FIE (percent) per frame of a motion on the full mesh. -> (T,), (T,)"""
    wr, wp = motion.fk()
    counts = np.zeros(motion.num_frames, dtype=np.int64)
    fie = np.zeros(motion.num_frames)
    # Skin a few frames at a time: memory stays flat in clip length.
    for s in range(0, motion.num_frames, 16):
        x = character.skin(wr[s:s + 16], wp[s:s + 16])
        for k in range(x.shape[0]):
            pairs = model.colliding_pairs(x[k])
            counts[s + k] = pairs.shape[0]
            fie[s + k] = 100.0 * float(model.faces_in_pairs(pairs).mean())
    return counts, fie
