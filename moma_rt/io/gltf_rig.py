"""A glTF file's joints as a :class:`~moma_rt.skeleton.Skeleton` (shared by the reader and the writer).

- The joints are the union of the joints of all skins, plus the non-joint nodes that connect them to their
  lowest common ancestor, so there is exactly one root. Parents come before children in node-tree order.
- Non-joint ancestors above the root (an ``Armature`` node with a rotation and 0.01 scale, say) are baked
  into the root. Every joint's world matrix (with scale) is split into a rigid part ``G`` (polar rotation,
  same translation) and a constant remainder ``S = G^-1 W``; the skeleton is built from the rigid parts,
  so it is scale-free and in world units. The writer re-applies ``S``.
- The rest pose is the nodes' default TRS, not the inverse bind matrices.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from .. import limits, quat
from ..errors import MissingSkinError, MomaError, ParseError, UnsupportedFormatError
from ..skeleton import Skeleton
from .gltf_doc import GltfDoc, get
from .transforms import rigid, rigid_inverse


@contextmanager
def reading(path: str | Path) -> Iterator[None]:
    """Turn every failure while reading ``path`` into a :class:`MomaError` that names it."""
    try:
        yield
    except MomaError as e:
        raise e.with_path(path)
    except Exception as e:  # noqa: BLE001 - a malformed file must surface as a MomaError, whatever broke
        raise ParseError(f"malformed glTF ({type(e).__name__}: {e})", path=path) from e



@dataclass(frozen=True, eq=False)
class GltfRig:
    """A glTF file's joints as a skeleton, with what is needed to go back to node transforms.

    Attributes:
        doc: the loaded document.
        skeleton: scale-free skeleton in world units, rest = the nodes' default TRS.
        joint_nodes: node index of each joint. (J,)
        node_world: default world matrix of every node, with scale. (N, 4, 4)
        stretch: per joint ``S = G^-1 W`` at rest, the constant non-rigid remainder. (J, 4, 4)
        root_parent_world: world matrix of the root's parent node (identity for a scene root). (4, 4)
    """

    doc: GltfDoc
    skeleton: Skeleton
    joint_nodes: tuple[int, ...]
    node_world: np.ndarray
    stretch: np.ndarray
    root_parent_world: np.ndarray

    @property
    def height(self) -> float:
        return skeleton_scale(self.skeleton)


def skeleton_scale(skeleton: Skeleton) -> float:
    """Length scale for tolerances: the rest skeleton's height, or its largest extent if that is tiny."""
    _, p = skeleton.rest_pose
    extent = float(np.ptp(p, axis=0).max()) if len(p) > 1 else 0.0
    h = skeleton.height()
    if h > 0 and h > 1e-3 * extent:
        return h
    return extent if extent > 0 else 1.0  # a degenerate rig (all joints at one point): file units


def local_from_world(g: np.ndarray, parents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations (..., J, 4) and translations (..., J, 3) from rigid world transforms (..., J, 4, 4).

    ``rot = R_parent^T R`` and ``offset = R_parent^T (p - p_parent)``; the root's are its world ones.
    """
    r = g[..., :3, :3]
    p = g[..., :3, 3]
    rp = np.swapaxes(r[..., parents[1:], :, :], -1, -2)
    local_r = np.concatenate([r[..., :1, :, :], rp @ r[..., 1:, :, :]], axis=-3)
    local_t = np.concatenate([p[..., :1, :], np.einsum("...ij,...j->...i", rp, p[..., 1:, :] - p[..., parents[1:], :])],
                             axis=-2)
    return quat.from_matrix(local_r), local_t


def load_rig(doc: GltfDoc) -> GltfRig:
    """Build the unified skeleton of all skins of ``doc`` (see the module docstring)."""
    if not doc.skins:
        raise MissingSkinError("the file holds no skin, so it is not a skinned character "
                               "(export it with its armature and skin weights)", path=doc.path)
    joints: list[int] = []
    seen: set[int] = set()
    for s, skin in enumerate(doc.skins):
        listed = doc.index_list(get(skin, "joints", []), len(doc.nodes), f"skins[{s}].joints")
        if not listed:
            raise doc.error(f"skins[{s}].joints is empty")
        for j in listed:
            if j not in seen:
                seen.add(j)
                joints.append(j)
    limits.check("max_joints", len(joints), f"the skins list {len(joints)} joints", doc.path)
    # Joints below each node, summed children first: the lowest common ancestor is the deepest node above
    # all of them, and the members are the nodes with a joint below them, from that node down. Linear in
    # the nodes, so a 10,000-deep chain costs no more than a wide rig of the same size.
    below = np.zeros(len(doc.nodes), dtype=np.int64)
    below[joints] = 1
    depth = np.zeros(len(doc.nodes), dtype=np.int64)
    for n in doc.node_order:
        p = int(doc.node_parents[n])
        depth[n] = depth[p] + 1 if p >= 0 else 0
    for n in reversed(doc.node_order):
        p = int(doc.node_parents[n])
        if p >= 0:
            below[p] += below[n]
    covering = np.flatnonzero(below == len(joints))
    if covering.size == 0:
        raise UnsupportedFormatError("the skin joints hang from more than one scene root (no common ancestor "
                                     "node), so they do not form one skeleton", path=doc.path)
    root = int(covering[np.argmax(depth[covering])])
    members = set(np.flatnonzero((below > 0) & (depth >= depth[root])).tolist())
    order: list[int] = []
    stack = [root]
    while stack:
        n = stack.pop()
        order.append(n)
        stack.extend(reversed([c for c in doc.node_children[n] if c in members]))
    index_of = {n: j for j, n in enumerate(order)}
    parents = np.array([-1] + [index_of[int(doc.node_parents[n])] for n in order[1:]], dtype=np.int64)
    names = _unique_names(doc, order)

    world = doc.world_matrices()
    joint_world = world[order]
    g = rigid(joint_world)
    stretch = rigid_inverse(g) @ joint_world
    rot, offsets = local_from_world(g, parents)
    skeleton = Skeleton(names, parents, offsets, rot)
    root_parent = int(doc.node_parents[root])
    root_parent_world = world[root_parent] if root_parent >= 0 else np.eye(4)
    return GltfRig(doc, skeleton, tuple(order), world, stretch, root_parent_world)


def _unique_names(doc: GltfDoc, order: list[int]) -> tuple[str, ...]:
    """Node names; a missing or repeated one becomes ``node{index}`` (made unique if even that is taken)."""
    raw = [doc.name_of(doc.nodes[n]) for n in order]
    taken: set[str] = set()
    out = []
    for n, name in zip(order, raw):
        if name is None or name in taken:
            name = f"node{n}"
            k = 1
            while name in taken or name in raw:
                name = f"node{n}_{k}"
                k += 1
        taken.add(name)
        out.append(name)
    return tuple(out)



def clip_names(doc: GltfDoc) -> list[str]:
    """Names of the animations; unnamed ones are ``clip{i}``."""
    return [doc.name_of(a) or f"clip{i}" for i, a in enumerate(doc.animations)]
