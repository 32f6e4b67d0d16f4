"""Per-frame self-collision detection on a skinned mesh, between faces that may be penalised.

Pipeline per frame: face bounding boxes (component-major); joint boxes (faces are stored sorted by their
dominant joint, so a joint's faces are one contiguous slice); the allowed joint pairs whose boxes overlap;
for each, the faces of either joint inside the two boxes' intersection; a bipartite sort-and-sweep along
that region's longest axis and the full box test; the rest-contact filter; and the exact
triangle-triangle test (:func:`geometry.triangles_intersect`). docs/collision.md has the measurements
behind this choice.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ...character import Character
from ...errors import InvalidDataError
from .geometry import face_areas, face_boxes, face_boxes_t, triangles_intersect, vertex_normals
from .parts import allowed_joint_pairs, face_joints, normalise_groups

# Seam duplicates are bit-identical in the files seen; the tolerance only absorbs rounding.
DEFAULT_WELD_TOLERANCE = 1e-6
# Measured on the real characters (docs/collision.md): every colliding pair of Xbot, Ybot and robot.glb
# overlaps by under 0.05 (99.4% of Soldier's); the girl's hair and dress folds and the Wizard's robe and
# beard folds by 0.3-0.8.
DEFAULT_MAX_WEIGHT_OVERLAP = 0.3


class CollisionModel:
    """What never changes about a character's self-collisions: face parts and the pairs never penalised.

    Args:
        character: a skinned character.
        joint_groups: part id per joint (J,); default each joint its own part. A face's joint is the joint
            that dominates its skin weights, its part that joint's part. Faces of one part are never
            penalised against each other.
        neighbour_hops: faces whose joints are within this many hops in the skeleton are never penalised
            (2: parent, child, grandparent, grandchild and siblings).
        excluded_pairs: user pairs of joints (names or indices) whose parts are never penalised.
        rest_pose: (world_rot (J, 4), world_pos (J, 3)) of the pose whose contacts are filtered out, or a
            list of such poses (contacts of any of them are filtered: the bind pose and the canonical
            T-pose, say); default the skeleton's rest pose.
        rest_margin: also filter face pairs that come within about this distance in the rest pose
            (both meshes pushed out along vertex normals by half of it), as a fraction of the height.
        weld_tolerance: vertices closer than this (a fraction of the height) in the rest mesh count as one
            for the shared-vertex rule, so faces either side of a UV or flat-shading seam (split vertices
            at one position) are neighbours like any others; None compares vertex indices only.
        max_weight_overlap: face pairs whose skin weights overlap by at least this much
            (``sum_j min(w_a[j], w_b[j])``, each face's weights the mean of its corners') are never
            penalised: most of both faces follows the same joints, so they are one stretch of blended
            skin (or hair and cloth bound to the body's joints), and their intersections are skinning
            folds that joint rotations cannot separate. None turns the rule off.

    Attributes:
        faces: the character's faces. (F, 3)
        face_joint: dominant joint per face. (F,)
        allowed: joint pairs that may be penalised. (J, J) bool
        rest_pairs: face pairs never penalised because they touch at rest or share a vertex, as sorted keys
            ``i * F + j`` with ``i < j``. (R,) int64
        blended_units: joint pairs whose faces can overlap in skin weights by ``max_weight_overlap`` (only
            their candidates are tested for it). (J, J) bool
    """

    def __init__(self, character: Character, *, joint_groups=None, neighbour_hops: int = 2,
                 excluded_pairs=None, rest_pose=None, rest_margin: float = 0.0,
                 weld_tolerance: float | None = DEFAULT_WELD_TOLERANCE,
                 max_weight_overlap: float | None = DEFAULT_MAX_WEIGHT_OVERLAP) -> None:
        if not character.has_mesh or character.num_faces == 0:
            raise InvalidDataError(f"character {character.name!r} has no mesh to test for collisions")
        self.character = character
        skel = character.skeleton
        self.faces = np.asarray(character.faces, dtype=np.int64)
        nf = self.faces.shape[0]
        self.num_faces = nf
        self.height = character.height()
        self.joint_groups = normalise_groups(skel, joint_groups)
        self.face_joint = face_joints(character)
        self.allowed = allowed_joint_pairs(skel, self.joint_groups, neighbour_hops, excluded_pairs)
        # The broad phase works on joints ("units"): faces sorted by joint, so a joint's faces are the slice
        # order[unit_start[j]:unit_start[j + 1]].
        self.num_units = skel.num_joints
        self.face_unit = self.face_joint
        self.order = np.argsort(self.face_unit, kind="stable")
        counts = np.bincount(self.face_unit, minlength=self.num_units)
        self.unit_start = np.concatenate([[0], np.cumsum(counts)])
        self._sorted_faces = self.faces[self.order]
        self._sorted_faces_t = np.ascontiguousarray(self._sorted_faces.T)
        areas = face_areas(character.vertices, self.faces)
        # Degenerate faces have no normal or circumcircle: they never collide.
        self.valid = areas > 1e-12 * max(self.height, 1e-12) ** 2
        self._valid_sorted = self.valid[self.order]
        self._invalid_sorted = np.flatnonzero(~self._valid_sorted)
        self._nonempty_units = np.flatnonzero(np.diff(self.unit_start) > 0)
        self.weld_tolerance = weld_tolerance
        self.max_weight_overlap = max_weight_overlap
        self._setup_weight_overlap()
        if rest_pose is None:
            poses = [None]
        elif isinstance(rest_pose, list):
            poses = rest_pose
        else:
            poses = [rest_pose]
        self.rest_pairs = np.zeros(0, dtype=np.int64)
        keys = [self._shared_vertex_pairs()]
        for pose in poses:
            if pose is None:
                rest_vertices = np.asarray(character.vertices)
            else:
                rest_vertices = character.skin(np.asarray(pose[0]), np.asarray(pose[1]))
            keys.append(self._pair_keys(self._detect(rest_vertices, filter_rest=False)))
            if rest_margin > 0:
                push = 0.5 * rest_margin * self.height * vertex_normals(rest_vertices, self.faces)
                keys.append(self._pair_keys(self._detect(rest_vertices + push, filter_rest=False)))
        self.rest_vertices = rest_vertices
        self.rest_pairs = np.unique(np.concatenate(keys))

    # -- pair bookkeeping ------------------------------------------------------------------------------

    def _pair_keys(self, pairs: np.ndarray) -> np.ndarray:
        lo = np.minimum(pairs[:, 0], pairs[:, 1])
        hi = np.maximum(pairs[:, 0], pairs[:, 1])
        return lo * self.num_faces + hi

    def welded_vertices(self) -> np.ndarray:
        """Vertex id per vertex with vertices at one rest position (within ``weld_tolerance``) merged. (V,)"""
        v = np.asarray(self.character.vertices, dtype=np.float64)
        if self.weld_tolerance is None or v.shape[0] < 2:
            return np.arange(v.shape[0])
        close = cKDTree(v).query_pairs(self.weld_tolerance * self.height, output_type="ndarray")
        if close.shape[0] == 0:
            return np.arange(v.shape[0])
        graph = sp.csr_matrix((np.ones(close.shape[0]), (close[:, 0], close[:, 1])), shape=(v.shape[0],) * 2)
        return connected_components(graph, directed=False)[1]

    def _shared_vertex_pairs(self) -> np.ndarray:
        """Keys of allowed face pairs that share a vertex (they always touch), seams welded."""
        nf = self.num_faces
        ids = self.welded_vertices()
        nv = int(ids.max()) + 1
        inc = sp.csr_matrix((np.ones(3 * nf), (np.repeat(np.arange(nf), 3), ids[self.faces].ravel())),
                            shape=(nf, nv))
        share = sp.triu(inc @ inc.T, k=1).tocoo()
        i, j = share.row.astype(np.int64), share.col.astype(np.int64)
        keep = self.allowed[self.face_unit[i], self.face_unit[j]]
        return i[keep] * nf + j[keep]

    def _setup_weight_overlap(self) -> None:
        """Face skin weights and the joint pairs whose faces can reach ``max_weight_overlap``."""
        nj = self.num_units
        self.blended_units = np.zeros((nj, nj), dtype=bool)
        self._face_weights = None
        if self.max_weight_overlap is None:
            return
        w = self.character.weight_matrix.tocsr()
        f = self.faces
        fw = ((w[f[:, 0]] + w[f[:, 1]] + w[f[:, 2]]) / 3.0).tocsr()
        # Bound per joint pair: sum_j min(max over a's faces of w[j], max over b's faces of w[j]).
        peak = np.zeros((nj, nj))
        coo = fw.tocoo()
        np.maximum.at(peak, (self.face_unit[coo.row], coo.col), coo.data)
        bound = np.minimum(peak[:, None, :], peak[None, :, :]).sum(axis=-1)
        self.blended_units = (bound >= self.max_weight_overlap) & self.allowed
        if np.any(self.blended_units):
            self._face_weights = np.asarray(fw.todense(), dtype=np.float32)

    def weight_overlap(self, pairs: np.ndarray) -> np.ndarray:
        """Skin-weight overlap ``sum_j min(w_a[j], w_b[j])`` of face pairs (mean corner weights). (P, 2) -> (P,)"""
        w = self.character.weight_matrix.tocsr()
        f = self.faces
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        fa = (w[f[pairs[:, 0], 0]] + w[f[pairs[:, 0], 1]] + w[f[pairs[:, 0], 2]]) / 3.0
        fb = (w[f[pairs[:, 1], 0]] + w[f[pairs[:, 1], 1]] + w[f[pairs[:, 1], 2]]) / 3.0
        return np.asarray(fa.minimum(fb).sum(axis=1)).reshape(-1)

    def is_blended_pair(self, pairs: np.ndarray) -> np.ndarray:
        """True for face pairs the weight-overlap rule removes. (P, 2) -> (P,) bool"""
        out = np.zeros(pairs.shape[0], dtype=bool)
        if self._face_weights is None or pairs.shape[0] == 0:
            return out
        u = self.face_unit
        test = np.flatnonzero(self.blended_units[u[pairs[:, 0]], u[pairs[:, 1]]])
        if test.size:
            fw = self._face_weights
            a, b = pairs[test, 0], pairs[test, 1]
            overlap = np.minimum(fw[a], fw[b]).sum(axis=1)
            out[test] = overlap >= self.max_weight_overlap
        return out

    def is_filtered(self, pairs: np.ndarray) -> np.ndarray:
        """True for face pairs never penalised by a per-pair rule (rest contact, shared vertex, blended
        skin weights). (P, 2) -> (P,) bool"""
        return self.is_rest_pair(pairs) | self.is_blended_pair(pairs)

    def is_rest_pair(self, pairs: np.ndarray) -> np.ndarray:
        """True for face pairs that the rest-contact filter removes. (P, 2) -> (P,) bool"""
        if self.rest_pairs.size == 0 or pairs.shape[0] == 0:
            return np.zeros(pairs.shape[0], dtype=bool)
        keys = self._pair_keys(pairs)
        pos = np.minimum(np.searchsorted(self.rest_pairs, keys), self.rest_pairs.size - 1)
        return self.rest_pairs[pos] == keys

    # -- detection -------------------------------------------------------------------------------------

    def candidate_pairs(self, vertices: np.ndarray) -> np.ndarray:
        """Allowed face pairs whose bounding boxes overlap (broad phase). (V, 3) -> (C, 2), in mesh ids

        Every overlapping allowed joint pair is a *task*: the faces of either joint inside the two joint
        boxes' intersection, swept against each other along that region's longest axis. All tasks run in
        one vectorised sweep (one sort over every task's faces, keyed by task then position), so the cost
        does not grow with the number of joint pairs in Python calls.
        """
        boxes, pa, pb = self._tasks(vertices)
        return self._task_candidates(boxes, pa, pb)

    def _tasks(self, vertices: np.ndarray):
        """Face boxes (sorted faces, component-major) and the overlapping allowed joint pairs (tasks)."""
        lo, hi = face_boxes_t(vertices, self._sorted_faces_t)  # (3, F) each
        # Degenerate faces get an empty box so they meet nothing.
        bad = self._invalid_sorted
        if bad.size:
            lo[:, bad] = np.inf
            hi[:, bad] = -np.inf
        starts = self.unit_start
        nonempty = self._nonempty_units
        plo = np.full((self.num_units, 3), np.inf)
        phi = np.full((self.num_units, 3), -np.inf)
        plo[nonempty] = np.minimum.reduceat(lo, starts[nonempty], axis=1).T
        phi[nonempty] = np.maximum.reduceat(hi, starts[nonempty], axis=1).T
        overlap = np.all((plo[:, None] <= phi[None]) & (phi[:, None] >= plo[None]), axis=-1)
        pa, pb = np.nonzero(np.triu(overlap & self.allowed, k=1))
        return (lo, hi, plo, phi), pa, pb

    def _task_candidates(self, boxes, pa: np.ndarray, pb: np.ndarray) -> np.ndarray:
        """Candidate face pairs (mesh ids, ``i < j``) of the tasks ``(pa[t], pb[t])``. -> (C, 2)"""
        lo, hi, plo, phi = boxes
        empty = np.zeros((0, 2), dtype=np.int64)
        if pa.size == 0:
            return empty
        r_lo = np.maximum(plo[pa], plo[pb])  # (T, 3) each task's region
        r_hi = np.minimum(phi[pa], phi[pb])
        ta, fa, tb, fb = _inside_all(lo, hi, self.unit_start, pa, pb, r_lo, r_hi)
        if ta.size == 0 or tb.size == 0:
            return empty
        axis = np.argmax(r_hi - r_lo, axis=1)
        i, j = _bipartite_sweep_all(lo, hi, ta, fa, tb, fb, axis, pa.size)
        if i.size == 0:
            return empty
        i = self.order[i]
        j = self.order[j]
        return np.stack([np.minimum(i, j), np.maximum(i, j)], axis=-1)

    def count_at_least(self, vertices: np.ndarray, at_least: int) -> tuple[int, bool]:
        """Penalised colliding pairs, counted only until ``at_least`` are found.

        The joint pairs are searched one at a time, those whose boxes overlap most first, so a frame with
        many collisions answers "at least k" after a fraction of a full detection.

        Returns:
            the count found, and whether it is the full count (then it is below ``at_least``).
        """
        vertices = np.asarray(vertices, dtype=np.float64)
        boxes, pa, pb = self._tasks(vertices)
        if pa.size == 0:
            return 0, True
        _, _, plo, phi = boxes
        volume = np.prod(np.maximum(np.minimum(phi[pa], phi[pb]) - np.maximum(plo[pa], plo[pb]), 0.0), axis=1)
        f = self.faces
        found = 0
        for k in np.argsort(-volume, kind="stable").tolist():
            cand = self._task_candidates(boxes, pa[k:k + 1], pb[k:k + 1])
            cand = cand[~self.is_filtered(cand)]
            if cand.shape[0]:
                found += int(np.count_nonzero(triangles_intersect(*_corners(vertices, f, cand))))
            if found >= at_least:
                return found, False
        return found, True

    def detect(self, vertices: np.ndarray, filter_rest: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Broad and narrow phase together.

        Returns:
            candidates: allowed face pairs with overlapping boxes, without the rest-contact pairs, ``i < j``,
                sorted. (C, 2)
            hit: which candidates intersect. (C,) bool
        """
        vertices = np.asarray(vertices, dtype=np.float64)
        cand = self.candidate_pairs(vertices)
        if filter_rest:
            cand = cand[~self.is_filtered(cand)]
        cand = cand[np.lexsort((cand[:, 1], cand[:, 0]))]
        if cand.shape[0] == 0:
            return cand, np.zeros(0, dtype=bool)
        f = self.faces
        hit = triangles_intersect(*_corners(vertices, f, cand))
        return cand, hit

    def _detect(self, vertices: np.ndarray, filter_rest: bool = True) -> np.ndarray:
        cand, hit = self.detect(vertices, filter_rest)
        return cand[hit]

    def colliding_pairs(self, vertices: np.ndarray) -> np.ndarray:
        """Face pairs that intersect and are penalised (allowed parts, not touching at rest).

        Args:
            vertices: posed vertices of the character. (V, 3)

        Returns:
            (P, 2) int64 face indices, ``i < j``, sorted.
        """
        return self._detect(np.asarray(vertices, dtype=np.float64))

    def brute_force_pairs(self, vertices: np.ndarray, faces_subset: np.ndarray | None = None,
                          block: int = 2048) -> np.ndarray:
        """Reference detection: the exact test on every allowed face pair whose boxes overlap, by blocks.

        Quadratic in the faces: for tests. ``faces_subset`` restricts both sides to some faces.
        """
        vertices = np.asarray(vertices, dtype=np.float64)
        ids = np.flatnonzero(self.valid) if faces_subset is None else np.asarray(faces_subset)
        ids = ids[self.valid[ids]]
        lo, hi = face_boxes(vertices, self.faces[ids])
        part = self.face_unit[ids]
        found = []
        for s in range(0, ids.size, block):
            e = min(s + block, ids.size)
            ov = np.all((lo[s:e, None] <= hi[None]) & (hi[s:e, None] >= lo[None]), axis=-1)
            ov &= self.allowed[part[s:e, None], part[None]]
            ii, jj = np.nonzero(ov)
            ii += s
            keep = ii < jj
            found.append(np.stack([ids[ii[keep]], ids[jj[keep]]], axis=-1))
        cand = np.concatenate(found) if found else np.zeros((0, 2), dtype=np.int64)
        cand = np.stack([np.minimum(cand[:, 0], cand[:, 1]), np.maximum(cand[:, 0], cand[:, 1])], axis=-1)
        cand = cand[~self.is_filtered(cand)]
        f = self.faces
        pairs = cand[triangles_intersect(*_corners(vertices, f, cand))]
        return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]

    def faces_in_pairs(self, pairs: np.ndarray) -> np.ndarray:
        """Mask of faces in at least one of ``pairs``. (P, 2) -> (F,) bool"""
        mask = np.zeros(self.num_faces, dtype=bool)
        mask[np.asarray(pairs, dtype=np.int64).reshape(-1)] = True
        return mask

    def fie(self, vertices: np.ndarray) -> float:
        """Percentage of faces in penalised collisions for one posed mesh (V, 3)."""
        return 100.0 * float(self.faces_in_pairs(self.colliding_pairs(vertices)).mean())


def _inside_all(lo: np.ndarray, hi: np.ndarray, starts: np.ndarray, pa: np.ndarray, pb: np.ndarray,
                region_lo: np.ndarray, region_hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For each task ``t`` (joints ``pa[t]``, ``pb[t]``), the faces of either joint whose boxes overlap the
    task's region ``[region_lo[t], region_hi[t]]``.

    One pass per joint that takes part in a task: its faces (a contiguous slice of the component-major
    (3, F) boxes, so no gather) against all of its tasks' regions at once.

    Returns:
        task and sorted-face ids of the a side, then of the b side. 4 x (N,)
    """
    num_tasks = pa.shape[0]
    side = np.concatenate([np.zeros(num_tasks, dtype=np.int64), np.ones(num_tasks, dtype=np.int64)])
    unit = np.concatenate([pa, pb])
    task = np.concatenate([np.arange(num_tasks), np.arange(num_tasks)])
    order = np.argsort(unit, kind="stable")
    unit, task, side = unit[order], task[order], side[order]
    bounds = np.flatnonzero(np.diff(unit)) + 1
    out_t, out_f, out_s = [], [], []
    for grp_t, grp_s, u in zip(np.split(task, bounds), np.split(side, bounds), unit[np.concatenate([[0], bounds])]):
        s0, s1 = starts[u], starts[u + 1]
        rl = region_lo[grp_t]  # (k, 3)
        rh = region_hi[grp_t]
        m = (lo[0, s0:s1, None] <= rh[:, 0]) & (hi[0, s0:s1, None] >= rl[:, 0])
        for c in (1, 2):
            m &= (lo[c, s0:s1, None] <= rh[:, c]) & (hi[c, s0:s1, None] >= rl[:, c])
        f, k = np.nonzero(m)
        out_t.append(grp_t[k])
        out_f.append(f + s0)
        out_s.append(grp_s[k])
    t = np.concatenate(out_t)
    f = np.concatenate(out_f)
    sd = np.concatenate(out_s)
    a, b = sd == 0, sd == 1
    return t[a], f[a], t[b], f[b]


def _bipartite_sweep_all(lo: np.ndarray, hi: np.ndarray, ta: np.ndarray, fa: np.ndarray, tb: np.ndarray,
                         fb: np.ndarray, axis: np.ndarray, num_tasks: int) -> tuple[np.ndarray, np.ndarray]:
    """All (a, b) of one task, a from (ta, fa) and b from (tb, fb), whose boxes (component-major (3, F))
    overlap.

    On each task's axis two intervals overlap exactly when one starts inside the other, so with both sides
    sorted by their low ends the matches are contiguous runs: the b that start in [lo_a, hi_a], and the a
    that start in (lo_b, hi_b] (strictly after lo_b, so no pair is counted twice). The other two axes are
    tested on those. The tasks share the sorted arrays: the key is ``task * span + low end``, with ``span``
    larger than any coordinate range, so tasks never mix (adding one constant keeps the order of floats).
    """
    nf = lo.shape[1]
    ia = axis[ta] * nf + fa
    ib = axis[tb] * nf + fb
    lo_flat, hi_flat = lo.ravel(), hi.ravel()
    la, ha = lo_flat[ia], hi_flat[ia]
    lb, hb = lo_flat[ib], hi_flat[ib]
    base = min(float(lb.min()), float(la.min()))
    span = 2.0 * (max(float(hb.max()), float(ha.max())) - base) + 1.0
    off_a = ta * span - base
    off_b = tb * span - base
    key_a = off_a + la
    key_b = off_b + lb
    order_a = np.argsort(key_a)
    order_b = np.argsort(key_b)
    sorted_a = key_a[order_a]
    sorted_b = key_b[order_b]
    # b starting inside a, then a starting inside b.
    first = np.searchsorted(sorted_b, key_a, side="left")
    last = np.searchsorted(sorted_b, off_a + ha, side="right")
    i1, j1 = _expand(first, last)
    first = np.searchsorted(sorted_a, key_b, side="right")
    last = np.searchsorted(sorted_a, off_b + hb, side="right")
    j2, i2 = _expand(first, last)
    rep_a = np.concatenate([fa[i1], fa[order_a[i2]]])
    rep_b = np.concatenate([fb[order_b[j1]], fb[j2]])
    if rep_a.size == 0:
        return rep_a, rep_b
    keep = np.ones(rep_a.size, dtype=bool)
    for c in range(3):
        lo_c, hi_c = lo[c], hi[c]
        keep &= (np.take(lo_c, rep_a) <= np.take(hi_c, rep_b)) & (np.take(hi_c, rep_a) >= np.take(lo_c, rep_b))
    return rep_a[keep], rep_b[keep]


def _corners(vertices: np.ndarray, faces: np.ndarray, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The corners of both faces of each pair. (V, 3), (F, 3), (P, 2) -> (P, 3, 3) twice

    np.take gathers rows 3-4x faster than ``vertices[faces[pairs[:, 0]]]`` (the same values)."""
    return (np.take(vertices, np.take(faces, pairs[:, 0], axis=0), axis=0),
            np.take(vertices, np.take(faces, pairs[:, 1], axis=0), axis=0))


def _expand(first: np.ndarray, last: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row index ``k`` repeated over ``first[k]:last[k]``, and the positions. (N,), (N,) -> (M,), (M,)"""
    counts = np.maximum(last - first, 0)
    total = int(counts.sum())
    rows = np.repeat(np.arange(first.shape[0]), counts)
    cols = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts) + np.repeat(first, counts)
    return rows, cols
