"""The Skeleton: flat, immutable arrays with parents before children, and forward kinematics.

Transforms compose as ``world[j] = world[parent[j]] * local[j]``: a joint's world position is its parent's
world position plus the parent's world rotation applied to the joint's local offset. Joint 0 is the one
root; its "local" transform is already in world coordinates (readers bake any non-joint ancestors into it).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from . import quat
from .errors import InvalidDataError


# Hierarchies with more levels than this take pointer jumping (:meth:`Skeleton._fk_deep`); every real rig
# is far shallower and keeps the level loop.
DEEP_LEVELS = 64
_FOOT = re.compile(r"toe|foot|ankle", re.IGNORECASE)


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def nearest_ancestor(parents: np.ndarray, mask: np.ndarray, include_self: bool = True) -> np.ndarray:
    """Per node of a tree given by ``parents`` (-1 for a root, any order), the nearest node at or above it
    (itself first; with ``include_self=False`` strictly above it) where ``mask`` holds; -1 where none does.
    (N,) int, (N,) bool -> (N,) int

    Pointer doubling: ``step`` sends a node to itself when it qualifies, else to its parent; squaring it
    reaches every node's answer in log2(depth) vectorised steps (a 10,000-deep chain takes 14).
    Works for any tree with a parents array, the skeleton's joints and the super-skeleton's slots alike.
    """
    parents = np.asarray(parents, dtype=np.int64).reshape(-1)
    mask = np.asarray(mask, dtype=bool).reshape(-1)
    n = parents.shape[0]
    # The last entry is a sentinel for "none": index -1 lands on it and it maps to itself.
    step = np.append(np.where(mask, np.arange(n), parents), -1)
    while True:
        nxt = step[step]
        if np.array_equal(nxt, step):
            break
        step = nxt
    # Strictly above: the parent's answer (the sentinel for a root).
    return step[:n].copy() if include_self else step[parents]


@dataclass(frozen=True, eq=False)
class Skeleton:
    """A joint hierarchy and its rest pose.

    Attributes:
        names: joint names, unique. (J,)
        parents: parent index per joint, -1 for the root, ``parents[j] < j``. (J,) int
        rest_offsets: local translation of each joint in the rest pose; the root's is its world position.
            (J, 3) float64, in the file's own units.
        rest_rotations: local rotation of each joint in the rest pose (identity for BVH). (J, 4)
        end_site_parents: joint that owns each BVH-style end site (a leaf tip with no joint). (E,) int
        end_site_offsets: local offset of each end site from its joint. (E, 3)
    """

    names: tuple[str, ...]
    parents: np.ndarray
    rest_offsets: np.ndarray
    rest_rotations: np.ndarray = None  # type: ignore[assignment]
    end_site_parents: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    end_site_offsets: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def __post_init__(self) -> None:
        names = tuple(str(n) for n in self.names)
        parents = np.asarray(self.parents, dtype=np.int64).reshape(-1)
        offsets = np.asarray(self.rest_offsets, dtype=np.float64)
        j = len(names)
        rotations = quat.identity((j,)) if self.rest_rotations is None else np.asarray(
            self.rest_rotations, dtype=np.float64)
        if j == 0:
            raise InvalidDataError("a skeleton needs at least one joint")
        if parents.shape != (j,) or offsets.shape != (j, 3) or rotations.shape != (j, 4):
            raise InvalidDataError(
                f"skeleton arrays disagree: {j} names, parents {parents.shape}, offsets {offsets.shape}, "
                f"rotations {rotations.shape}")
        if len(set(names)) != j:
            dup = sorted({n for n in names if names.count(n) > 1})
            raise InvalidDataError(f"joint names must be unique, repeated: {dup[:5]}")
        if parents[0] != -1 or np.any(parents[1:] < 0) or np.any(parents[1:] >= np.arange(1, j)):
            raise InvalidDataError("joint 0 must be the only root and every parent must come before its child")
        if not (np.all(np.isfinite(offsets)) and np.all(np.isfinite(rotations))):
            raise InvalidDataError("skeleton rest pose holds NaN or infinite values")
        esp = np.asarray(self.end_site_parents, dtype=np.int64).reshape(-1)
        eso = np.asarray(self.end_site_offsets, dtype=np.float64).reshape(-1, 3)
        if esp.shape[0] != eso.shape[0] or np.any((esp < 0) | (esp >= j)) or not np.all(np.isfinite(eso)):
            raise InvalidDataError("end sites must name existing joints and have finite offsets")
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "parents", _frozen(parents))
        object.__setattr__(self, "rest_offsets", _frozen(offsets))
        object.__setattr__(self, "rest_rotations", _frozen(quat.normalize(rotations)))
        object.__setattr__(self, "end_site_parents", _frozen(esp))
        object.__setattr__(self, "end_site_offsets", _frozen(eso))

    # -- structure -------------------------------------------------------------------------------------

    @property
    def num_joints(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        """Index of the joint called ``name``; KeyError if there is none."""
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"no joint named {name!r}") from None

    @cached_property
    def _index(self) -> dict[str, int]:
        return {n: i for i, n in enumerate(self.names)}

    @cached_property
    def children(self) -> tuple[tuple[int, ...], ...]:
        """Child indices of each joint."""
        kids: list[list[int]] = [[] for _ in self.names]
        for j, p in enumerate(self.parents[1:], start=1):
            kids[p].append(j)
        return tuple(tuple(k) for k in kids)

    @cached_property
    def depth(self) -> np.ndarray:
        """Number of ancestors of each joint. (J,) int"""
        d = np.zeros(self.num_joints, dtype=np.int64)
        for j in range(1, self.num_joints):
            d[j] = d[self.parents[j]] + 1
        return _frozen(d)

    @cached_property
    def ancestor_matrix(self) -> np.ndarray:
        """``m[a, j]`` is True when ``a`` is ``j`` or one of its ancestors. (J, J) bool"""
        # Children before parents, each joint's row (itself and its descendants) OR-ed into its parent's:
        # contiguous row operations, so a 10,000-joint chain takes a fraction of a second.
        m = np.eye(self.num_joints, dtype=bool)
        for j in range(self.num_joints - 1, 0, -1):
            m[self.parents[j]] |= m[j]
        return _frozen(m)

    def nearest_ancestor(self, mask: np.ndarray, include_self: bool = True) -> np.ndarray:
        """Per joint, the nearest joint at or above it (itself first; with ``include_self=False`` strictly
        above it) where ``mask`` holds; -1 where none does. (J,) bool -> (J,) int

        The one "walk up to the first joint that ..." of the package: the part of an unmapped finger tip (its
        nearest mapped ancestor), the nearest variable joint of the optimizer, the new parent after joints
        are removed. See :func:`nearest_ancestor`.
        """
        mask = np.asarray(mask, dtype=bool).reshape(-1)
        if mask.shape != (self.num_joints,):
            raise InvalidDataError(f"a joint mask needs {self.num_joints} entries, got {mask.shape[0]}")
        return nearest_ancestor(self.parents, mask, include_self)

    def inherit(self, values: np.ndarray, defined: np.ndarray, default=None) -> np.ndarray:
        """Propagate from the parent: each joint's own value where ``defined``, else the value of its nearest
        defined ancestor; ``default`` where no joint at or above it is defined. (J, ...), (J,) bool -> (J, ...)
        """
        values = np.asarray(values)
        src = self.nearest_ancestor(defined)
        out = values[np.maximum(src, 0)].copy()
        missing = src < 0
        if np.any(missing):
            if default is None:
                raise InvalidDataError(f"joints {self.names[int(np.flatnonzero(missing)[0])]!r} and others have "
                                       f"no defined value at or above them and no default was given")
            out[missing] = default
        return out

    def foot_joints(self) -> np.ndarray:
        """The feet by name: joints named toe (not a toe end), else those named foot or ankle. (k,) int

        What the foot-skate metric and the optimizer's foot contacts use; a rig of other names has none.
        """
        names = [n.lower() for n in self.names]
        toes = [j for j, n in enumerate(names) if "toe" in n and "end" not in n]
        if toes:
            return np.asarray(toes, dtype=np.int64)
        return np.asarray([j for j, n in enumerate(names) if _FOOT.search(n)], dtype=np.int64)

    def ancestors(self, joint: int) -> list[int]:
        """The joints above ``joint``, nearest first, ending with the root (empty for the root)."""
        out = []
        j = int(self.parents[joint])
        while j >= 0:
            out.append(j)
            j = int(self.parents[j])
        return out

    @cached_property
    def _levels(self) -> tuple[np.ndarray, ...]:
        d = self.depth
        order = np.argsort(d, kind="stable")
        bounds = np.flatnonzero(np.diff(d[order])) + 1
        return tuple(np.split(order, bounds)[1:])

    # -- kinematics ------------------------------------------------------------------------------------

    def fk(self, rotations: np.ndarray, root_positions: np.ndarray,
           translations: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics for any number of frames at once.

        Args:
            rotations: local rotations. (..., J, 4)
            root_positions: world position of the root. (..., 3)
            translations: local translations of all joints, replacing ``rest_offsets``; ``None`` uses the
                rest offsets. The root's entry is ignored. (..., J, 3)

        Returns:
            world rotations (..., J, 4) and world positions (..., J, 3).
        """
        rotations = np.asarray(rotations, dtype=np.float64)
        lead = rotations.shape[:-2]
        offsets = self.rest_offsets if translations is None else np.asarray(translations, dtype=np.float64)
        offsets = np.broadcast_to(offsets, lead + (self.num_joints, 3))
        world_rot = np.empty_like(rotations)
        world_pos = np.empty(lead + (self.num_joints, 3))
        world_rot[..., 0, :] = rotations[..., 0, :]
        world_pos[..., 0, :] = root_positions
        if len(self._levels) > DEEP_LEVELS:
            return self._fk_deep(rotations, root_positions, offsets)
        # Joints of one depth have their parents computed already: one vectorised step per level.
        for level in self._levels:
            par = self.parents[level]
            pr = world_rot[..., par, :]
            world_rot[..., level, :] = quat.mul(pr, rotations[..., level, :])
            world_pos[..., level, :] = world_pos[..., par, :] + quat.rotate(pr, offsets[..., level, :])
        return world_rot, world_pos

    def _fk_deep(self, rotations: np.ndarray, root_positions: np.ndarray,
                 offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`fk` for hierarchies with many levels (a 10,000-joint chain), by pointer jumping.

        Each joint holds the transform from an ancestor's frame to its own, starting with its parent's
        (the local transform). A step composes it with that ancestor's own transform and jumps to the
        ancestor's ancestor, for every joint at once, so log2(depth) vectorised steps reach the root instead
        of one Python step per level. The products are the same, grouped differently: the results agree with
        the level loop to rounding (about 1e-12 relative), not to the bit. Same shapes.
        """
        rot = np.moveaxis(rotations, -2, 0).copy()  # (J, ..., 4): ancestor -> joint rotation
        pos = np.moveaxis(offsets, -2, 0).copy()  # (J, ..., 3): the joint in its ancestor's frame
        pos[0] = root_positions
        ancestor = self.parents.astype(np.int64)
        pending = np.flatnonzero(ancestor >= 0)
        while pending.size:
            a = ancestor[pending]
            ra = rot[a]
            rot[pending], pos[pending] = quat.mul(ra, rot[pending]), pos[a] + quat.rotate(ra, pos[pending])
            ancestor[pending] = ancestor[a]
            pending = pending[ancestor[pending] >= 0]
        return np.moveaxis(rot, 0, -2), np.moveaxis(pos, 0, -2)

    @cached_property
    def rest_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World rotations (J, 4) and positions (J, 3) of the rest pose."""
        r, p = self.fk(self.rest_rotations, self.rest_offsets[0])
        return _frozen(r), _frozen(p)

    def end_site_positions(self, world_rotations: np.ndarray, world_positions: np.ndarray) -> np.ndarray:
        """World positions of the end sites for posed joints. (..., J, 4), (..., J, 3) -> (..., E, 3)"""
        p = self.end_site_parents
        return world_positions[..., p, :] + quat.rotate(world_rotations[..., p, :], self.end_site_offsets)

    def height(self, up_axis: int = 1) -> float:
        """Extent of the rest pose (joints and end sites) along ``up_axis`` (Y by default)."""
        r, p = self.rest_pose
        pts = np.concatenate([p, self.end_site_positions(r, p)], axis=0)
        return float(np.ptp(pts[:, up_axis]))

    def chain_length(self, start: int, end: int) -> float:
        """Sum of rest bone lengths from joint ``start`` down to its descendant ``end``."""
        if not self.ancestor_matrix[start, end]:
            raise ValueError(f"{self.names[end]!r} is not below {self.names[start]!r}")
        path = [end] + self.ancestors(end)
        below = path[:path.index(start)]  # from ``end`` up to the joint under ``start``
        return float(np.sum(np.linalg.norm(self.rest_offsets[below], axis=-1))) if below else 0.0

    def with_rest(self, rest_offsets: np.ndarray | None = None,
                  rest_rotations: np.ndarray | None = None) -> "Skeleton":
        """A copy with another rest pose (same names and hierarchy)."""
        return Skeleton(self.names, self.parents,
                        self.rest_offsets if rest_offsets is None else rest_offsets,
                        self.rest_rotations if rest_rotations is None else rest_rotations,
                        self.end_site_parents, self.end_site_offsets)
