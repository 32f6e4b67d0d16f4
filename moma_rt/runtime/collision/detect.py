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

from ...character import Character
from ...errors import InvalidDataError
from .geometry import face_areas, face_boxes, face_boxes_t, triangles_intersect, vertex_normals
from .parts import allowed_joint_pairs, face_joints, normalise_groups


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

    Attributes:
        faces: the character's faces. (F, 3)
        face_joint: dominant joint per face. (F,)
        face_part: part id per face. (F,)
        allowed: joint pairs that may be penalised. (J, J) bool
        rest_pairs: face pairs never penalised because they touch at rest or share a vertex, as sorted keys
            ``i * F + j`` with ``i < j``. (R,) int64
    """

    def __init__(self, character: Character, *, joint_groups=None, neighbour_hops: int = 2,
                 excluded_pairs=None, rest_pose=None, rest_margin: float = 0.0) -> None:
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
        self.face_part = self.joint_groups[self.face_joint]
        self.num_parts = int(self.joint_groups.max()) + 1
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

    def _shared_vertex_pairs(self) -> np.ndarray:
        """Keys of allowed face pairs that share a vertex (they always touch)."""
        nf = self.num_faces
        nv = self.character.num_vertices
        inc = sp.csr_matrix((np.ones(3 * nf), (np.repeat(np.arange(nf), 3), self.faces.ravel())),
                            shape=(nf, nv))
        share = sp.triu(inc @ inc.T, k=1).tocoo()
        i, j = share.row.astype(np.int64), share.col.astype(np.int64)
        keep = self.allowed[self.face_unit[i], self.face_unit[j]]
        return i[keep] * nf + j[keep]

    def is_rest_pair(self, pairs: np.ndarray) -> np.ndarray:
        """True for face pairs that the rest-contact filter removes. (P, 2) -> (P,) bool"""
        if self.rest_pairs.size == 0 or pairs.shape[0] == 0:
            return np.zeros(pairs.shape[0], dtype=bool)
        keys = self._pair_keys(pairs)
        pos = np.minimum(np.searchsorted(self.rest_pairs, keys), self.rest_pairs.size - 1)
        return self.rest_pairs[pos] == keys

    # -- detection -------------------------------------------------------------------------------------

    def candidate_pairs(self, vertices: np.ndarray) -> np.ndarray:
        """Allowed face pairs whose bounding boxes overlap (broad phase). (V, 3) -> (C, 2), in mesh ids"""
        lo, hi = face_boxes_t(vertices, self._sorted_faces_t)  # (3, F) each
        # Degenerate faces get an empty box so they meet nothing.
        bad = ~self._valid_sorted
        lo[:, bad] = np.inf
        hi[:, bad] = -np.inf
        starts = self.unit_start
        nonempty = np.flatnonzero(np.diff(starts) > 0)
        plo = np.full((self.num_units, 3), np.inf)
        phi = np.full((self.num_units, 3), -np.inf)
        plo[nonempty] = np.minimum.reduceat(lo, starts[nonempty], axis=1).T
        phi[nonempty] = np.maximum.reduceat(hi, starts[nonempty], axis=1).T
        overlap = np.all((plo[:, None] <= phi[None]) & (phi[:, None] >= plo[None]), axis=-1)
        pa, pb = np.nonzero(np.triu(overlap & self.allowed, k=1))
        out_a, out_b = [], []
        for a, b in zip(pa.tolist(), pb.tolist()):
            r_lo = np.maximum(plo[a], plo[b])
            r_hi = np.minimum(phi[a], phi[b])
            ia = _inside(lo, hi, starts[a], starts[a + 1], r_lo, r_hi)
            if ia.size == 0:
                continue
            ib = _inside(lo, hi, starts[b], starts[b + 1], r_lo, r_hi)
            if ib.size == 0:
                continue
            axis = int(np.argmax(r_hi - r_lo))
            i, j = _bipartite_sweep(lo, hi, ia, ib, axis)
            out_a.append(i)
            out_b.append(j)
        if not out_a:
            return np.zeros((0, 2), dtype=np.int64)
        i = self.order[np.concatenate(out_a)]
        j = self.order[np.concatenate(out_b)]
        return np.stack([np.minimum(i, j), np.maximum(i, j)], axis=-1)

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
            cand = cand[~self.is_rest_pair(cand)]
        cand = cand[np.lexsort((cand[:, 1], cand[:, 0]))]
        if cand.shape[0] == 0:
            return cand, np.zeros(0, dtype=bool)
        f = self.faces
        hit = triangles_intersect(vertices[f[cand[:, 0]]], vertices[f[cand[:, 1]]])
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
        cand = cand[~self.is_rest_pair(cand)]
        f = self.faces
        pairs = cand[triangles_intersect(vertices[f[cand[:, 0]]], vertices[f[cand[:, 1]]])]
        return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]

    def faces_in_pairs(self, pairs: np.ndarray) -> np.ndarray:
        """Mask of faces in at least one of ``pairs``. (P, 2) -> (F,) bool"""
        mask = np.zeros(self.num_faces, dtype=bool)
        mask[np.asarray(pairs, dtype=np.int64).reshape(-1)] = True
        return mask

    def fie(self, vertices: np.ndarray) -> float:
        """Percentage of faces in penalised collisions for one posed mesh (V, 3)."""
        return 100.0 * float(self.faces_in_pairs(self.colliding_pairs(vertices)).mean())


def _inside(lo: np.ndarray, hi: np.ndarray, start: int, stop: int, r_lo: np.ndarray, r_hi: np.ndarray) -> np.ndarray:
    """Indices in ``start:stop`` of boxes (component-major (3, F)) overlapping the box ``[r_lo, r_hi]``."""
    m = (lo[0, start:stop] <= r_hi[0]) & (hi[0, start:stop] >= r_lo[0])
    m &= (lo[1, start:stop] <= r_hi[1]) & (hi[1, start:stop] >= r_lo[1])
    m &= (lo[2, start:stop] <= r_hi[2]) & (hi[2, start:stop] >= r_lo[2])
    return np.flatnonzero(m) + start


def _bipartite_sweep(lo: np.ndarray, hi: np.ndarray, ia: np.ndarray, ib: np.ndarray,
                     axis: int) -> tuple[np.ndarray, np.ndarray]:
    """All (a, b) with a in ``ia``, b in ``ib`` whose boxes (component-major (3, F)) overlap: sort b by its
    low end on ``axis``, take the b whose low end lies in [lo_a - longest b, hi_a], then test the full
    boxes."""
    lb = lo[axis, ib]
    order = np.argsort(lb)
    lb = lb[order]
    ib = ib[order]
    longest = float(np.max(hi[axis, ib] - lb))
    la = lo[axis, ia]
    first = np.searchsorted(lb, la - longest, side="left")
    last = np.searchsorted(lb, hi[axis, ia], side="right")
    counts = last - first
    total = int(counts.sum())
    if total == 0:
        return ia[:0], ib[:0]
    rep_a = np.repeat(ia, counts)
    offs = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts) + np.repeat(first, counts)
    rep_b = ib[offs]
    keep = np.ones(total, dtype=bool)
    for c in range(3):
        keep &= (lo[c, rep_a] <= hi[c, rep_b]) & (hi[c, rep_a] >= lo[c, rep_b])
    return rep_a[keep], rep_b[keep]
