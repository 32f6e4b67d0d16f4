"""Body parts of a skinned mesh: which face belongs to which part, and which part pairs are never penalised."""

from __future__ import annotations

import re
from collections import deque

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


def face_joints(character: Character) -> np.ndarray:
    """The joint that dominates each face: the largest sum of its three vertices' skin weights. (F,) int"""
    w = character.weight_matrix.tocsr()
    f = character.faces
    fw = w[f[:, 0]] + w[f[:, 1]] + w[f[:, 2]]
    return np.asarray(sp.csr_matrix(fw).argmax(axis=1)).reshape(-1).astype(np.int64)


def group_graph_distances(skeleton: Skeleton, joint_groups: np.ndarray) -> np.ndarray:
    """Hop distance between parts in the graph whose edges join the groups of a joint and its parent.

    Args:
        skeleton: the hierarchy.
        joint_groups: part id per joint, 0..G-1. (J,) int

    Returns:
        (G, G) int distances; unreachable pairs get a large number.
    """
    g = int(joint_groups.max()) + 1
    adj: list[set[int]] = [set() for _ in range(g)]
    for j in range(1, skeleton.num_joints):
        a, b = int(joint_groups[j]), int(joint_groups[skeleton.parents[j]])
        if a != b:
            adj[a].add(b)
            adj[b].add(a)
    big = 1 << 20
    dist = np.full((g, g), big, dtype=np.int64)
    for s in range(g):
        dist[s, s] = 0
        todo = deque([s])
        while todo:
            u = todo.popleft()
            for v in adj[u]:
                if dist[s, v] == big:
                    dist[s, v] = dist[s, u] + 1
                    todo.append(v)
    return dist


def normalise_groups(skeleton: Skeleton, joint_groups) -> np.ndarray:
    """Part id per joint as consecutive integers 0..G-1 (default: each joint its own part). (J,) int"""
    nj = skeleton.num_joints
    if joint_groups is None:
        return np.arange(nj, dtype=np.int64)
    groups = np.asarray(joint_groups).reshape(-1)
    if groups.shape[0] != nj:
        raise InvalidDataError(f"joint_groups must give one part per joint ({nj}), got {groups.shape[0]}")
    _, ids = np.unique(groups, return_inverse=True)
    return ids.astype(np.int64)


def allowed_part_pairs(skeleton: Skeleton, joint_groups: np.ndarray, neighbour_hops: int = 2,
                       excluded_pairs=None) -> np.ndarray:
    """Which part pairs may be penalised: not the same part, not within ``neighbour_hops`` in the part
    graph, and not listed by the user.

    Args:
        skeleton: the hierarchy.
        joint_groups: consecutive part id per joint. (J,) int
        neighbour_hops: 1 excludes parent/child parts only; 2 (default) also grandparents and siblings.
        excluded_pairs: pairs of joint names, joint indices or part ids that are never penalised; a
            joint is replaced by its part.

    Returns:
        (G, G) bool, symmetric, False on the diagonal.
    """
    dist = group_graph_distances(skeleton, joint_groups)
    allowed = dist > neighbour_hops
    for a, b in excluded_pairs or ():
        pa, pb = _part_of(skeleton, joint_groups, a), _part_of(skeleton, joint_groups, b)
        allowed[pa, pb] = allowed[pb, pa] = False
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
