"""Body parts of a skinned mesh: which face belongs to which part, and which part pairs are never penalised."""

from __future__ import annotations

import re
import numpy as np
import scipy.sparse as sp

from ...character import Character
from ...errors import InvalidDataError
from ...skeleton import Skeleton

_FINGER = re.compile(r"thumb|index|middle|ring|pinky|finger", re.IGNORECASE)


def looks_like_finger(name: str) -> bool:
    """True for joint names of fingers (thumb, index, middle, ring, pinky, finger)."""
    return bool(_FINGER.search(name))


def default_variable_joints(skeleton: Skeleton) -> np.ndarray:
    """The joints the optimizer moves by default: non-leaf joints that are not fingers. (n,) int ascending"""
    has_child = np.array([len(c) > 0 for c in skeleton.children])
    not_finger = np.array([not looks_like_finger(n) for n in skeleton.names])
    return np.flatnonzero(has_child & not_finger)


def separable_joint_pairs(skeleton: Skeleton, variable: np.ndarray | None) -> np.ndarray:
    """(J, J) bool: True when some variable joint moves one joint relative to the other, i.e. their
    nearest variable ancestors-or-self differ. All True when ``variable`` is None."""
    nj = skeleton.num_joints
    if variable is None:
        return np.ones((nj, nj), dtype=bool)
    is_var = np.zeros(nj, dtype=bool)
    is_var[np.asarray(variable, dtype=np.int64)] = True
    anchor = skeleton.nearest_ancestor(is_var)
    return anchor[:, None] != anchor[None, :]


def hand_groups(skeleton: Skeleton) -> np.ndarray:
    """Part per joint with every finger joint in the part of its hand (nearest non-finger ancestor) and
    every other joint its own part. (J,) int

    Finger-on-finger contact is then never penalised, which suits the default variables (fingers fixed:
    no increment could separate two fingers of one hand anyway).
    """
    own = np.array([j == 0 or not looks_like_finger(n) for j, n in enumerate(skeleton.names)])
    return normalise_groups(skeleton, skeleton.nearest_ancestor(own))


def face_joints(character: Character) -> np.ndarray:
    """The joint that dominates each face: the largest sum of its three vertices' skin weights. (F,) int"""
    w = character.weight_matrix.tocsr()
    f = character.faces
    fw = w[f[:, 0]] + w[f[:, 1]] + w[f[:, 2]]
    return np.asarray(sp.csr_matrix(fw).argmax(axis=1)).reshape(-1).astype(np.int64)


def joint_distances(skeleton: Skeleton) -> np.ndarray:
    """Hop distance between joints in the skeleton tree. (J, J) int"""
    anc = skeleton.ancestor_matrix  # anc[a, j]: a is j or an ancestor of j
    depth = skeleton.depth
    # Distance = depth(a) + depth(b) - 2 depth(lowest common ancestor); the LCA is the deepest common one.
    common = anc[:, :, None] & anc[:, None, :]  # (A, J, J): A is an ancestor-or-self of both
    lca_depth = np.max(np.where(common, depth[:, None, None], -1), axis=0)
    return depth[:, None] + depth[None, :] - 2 * lca_depth


def normalise_groups(skeleton: Skeleton, joint_groups) -> np.ndarray:
    """Part id per joint as consecutive integers 0..G-1 (default: each joint its own part). (J,) int

    ``joint_groups`` may hold any labels (ints, slot group names; None counts as one label of its own).
    """
    nj = skeleton.num_joints
    if joint_groups is None:
        return np.arange(nj, dtype=np.int64)
    groups = np.asarray(joint_groups).reshape(-1)
    if groups.dtype == object:
        # Mixed labels (slot group names, None for unmapped joints): compare them as text.
        groups = np.asarray([str(g) for g in groups])
    if groups.shape[0] != nj:
        raise InvalidDataError(f"joint_groups must give one part per joint ({nj}), got {groups.shape[0]}")
    _, ids = np.unique(groups, return_inverse=True)
    return ids.astype(np.int64)


def allowed_joint_pairs(skeleton: Skeleton, joint_groups: np.ndarray, neighbour_hops: int = 2,
                        excluded_pairs=None) -> np.ndarray:
    """Which pairs of (dominant) joints may be penalised: joints of different parts, more than
    ``neighbour_hops`` apart in the skeleton, and not listed by the user.

    Kinematic neighbours are judged on the joints, not the parts, so coarse parts (a whole arm, the
    torso) still let an arm be penalised against the torso, while the faces either side of a joint never
    are.

    Args:
        skeleton: the hierarchy.
        joint_groups: consecutive part id per joint. (J,) int
        neighbour_hops: 1 excludes parent/child only; 2 (default) also grandparents and siblings.
        excluded_pairs: pairs of joints (names or indices) never penalised; every joint of the first's part
            against every joint of the second's.

    Returns:
        (J, J) bool, symmetric, False on the diagonal.
    """
    allowed = joint_distances(skeleton) > neighbour_hops
    allowed &= joint_groups[:, None] != joint_groups[None, :]
    for a, b in excluded_pairs or ():
        pa, pb = _part_of(skeleton, joint_groups, a), _part_of(skeleton, joint_groups, b)
        ja, jb = joint_groups == pa, joint_groups == pb
        allowed[np.ix_(ja, jb)] = False
        allowed[np.ix_(jb, ja)] = False
    np.fill_diagonal(allowed, False)
    return allowed


def _part_of(skeleton: Skeleton, joint_groups: np.ndarray, item) -> int:
    if isinstance(item, str):
        try:
            return int(joint_groups[skeleton.index(item)])
        except KeyError as exc:
            raise InvalidDataError(f"excluded pair names an unknown joint: {item!r}") from exc
    idx = int(item)
    if not 0 <= idx < skeleton.num_joints:
        raise InvalidDataError(f"excluded pair names joint index {idx}, the skeleton has {skeleton.num_joints}")
    return int(joint_groups[idx])
