"""Joint-to-slot mapping: any rig's joints onto the super-skeleton's slots (see docs/mapping.md).

Rules, each filling only what the earlier left open:

1. a user override (``{"joint name": "slot" | null}``, from a JSON or TOML file); ``null`` leaves the joint
   unmapped and the slot it would have filled empty;
2. names (:mod:`.names`): namespaces and prefixes stripped (``mixamorig7:``, ``Character1_``, ``Bip01``,
   ``DEF-``, ``J_Bip_L_``), side words read (``Left``, ``_L``, ``.L``, ``l`` in ``lThigh``/``lhip``), control
   joints ignored (IK, poles, targets, ``_RIGMESH``, ``MCH-``), the rest looked up in an alias table covering
   Mixamo, HIK, DAZ/Poser, 3ds Max Biped, CMU (BVH and ASF), UE, VRoid, Rigify, SMPL, Kinect, OpenNI and
   more (:mod:`.by_name`); separate chains competing for one slot are told apart by skin weights (deform
   bones first), else a :class:`~moma_rt.errors.MappingError` lists them;
3. structure (:mod:`.structure`): the spine, neck and head along the chain from the hips to the joint the
   arms hang from, limb chains filled between named joints;
4. topology for names that say nothing: hips where the legs and spine split, legs the chains down from the
   hips, arms the chains sideways from the upper spine (clavicle before the upper arm: the two longest
   bones are the upper and lower arm), the head at the end of the spine, left from the rest geometry.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import MappingError
from ..skeleton import Skeleton
from .by_name import NameRules
from .names import normalize_name, parse_name
from .result import SlotMapping, load_mapping_file
from .slotset import SLOTS_FILE, SlotSet, default_slots
from .state import MapperState
from .structure import StructureRules

__all__ = ["SLOTS_FILE", "SlotMapping", "SlotSet", "default_slots", "deform_joints", "load_mapping_file",
           "map_skeleton", "normalize_name", "parse_name"]


class _Mapper(MapperState, NameRules, StructureRules):
    """One mapping in progress."""


def deform_joints(character) -> np.ndarray:
    """Per joint of a character, whether it carries skin weights (all False without a mesh). (J,) bool"""
    out = np.zeros(character.skeleton.num_joints, dtype=bool)
    if getattr(character, "skin_joints", None) is not None:
        out[np.asarray(character.skin_joints)[np.asarray(character.skin_weights) > 0]] = True
    return out


def _deform_mask(skeleton: Skeleton, deform) -> np.ndarray | None:
    if deform is None:
        return None
    if hasattr(deform, "skeleton"):  # a Character
        return deform_joints(deform)
    arr = np.asarray(list(deform) if not isinstance(deform, np.ndarray) else deform)
    if arr.dtype == bool:
        if arr.shape != (skeleton.num_joints,):
            raise MappingError(f"deform_joints: {arr.shape[0]} flags for {skeleton.num_joints} joints")
        return arr
    mask = np.zeros(skeleton.num_joints, dtype=bool)
    for d in arr.tolist():
        mask[skeleton.index(d) if isinstance(d, str) else int(d)] = True
    return mask


def _run(skeleton: Skeleton, slots: SlotSet, overrides: dict, source, deform, blocked=None) -> _Mapper:
    mapper = _Mapper(skeleton, slots, deform)
    if overrides:
        mapper.apply_overrides(overrides, source, blocked)
    mapper.by_names()
    mapper.by_structure()
    mapper.by_topology()
    mapper.resolve_conflicts()
    if mapper.joint_of("hips") < 0 and skeleton.num_joints > 1 and not mapper.locked[0] \
            and mapper.slots.index("hips") not in mapper.blocked:
        mapper.slot_of[0] = mapper.slots.index("hips")
        mapper.reason[0] = "fallback: the root (no hips found)"
    return mapper


def map_skeleton(skeleton: Skeleton, slots: SlotSet | None = None,
                 overrides: dict[str, str | None] | str | Path | None = None,
                 deform_joints=None) -> SlotMapping:
    """Map every joint of ``skeleton`` onto a slot (see the module docstring for the order of rules).

    Args:
        overrides: ``{"joint": "slot" | None}`` or a JSON/TOML file of it.
        deform_joints: the joints that carry skin weights (a Character, a (J,) bool mask, or joint names or
            indices); they win over control chains that share their names. None for a bare skeleton.
    """
    slots = slots or default_slots()
    source = None
    if isinstance(overrides, (str, Path)):
        source = overrides
        overrides = load_mapping_file(overrides)
    overrides = dict(overrides or {})
    deform = _deform_mask(skeleton, deform_joints)
    blocked: dict[str, str] = {}
    nulls = [k for k, v in overrides.items() if v is None]
    if nulls:
        # A null leaves its joint's slot empty: find that slot as if the joint were not nulled.
        try:
            first = _run(skeleton, slots, {k: v for k, v in overrides.items() if v is not None}, source, deform)
        except MappingError:
            first = None  # the nulls are what tells tied candidates apart: nothing to keep empty
        if first is not None:
            for k in nulls:
                if k in skeleton.names and first.slot_of[skeleton.index(k)] >= 0:
                    blocked[slots.names[first.slot_of[skeleton.index(k)]]] = k
    mapper = _run(skeleton, slots, overrides, source, deform, blocked)
    if mapper.joint_of("hips") < 0:
        raise MappingError(f"cannot find the hips of this skeleton ({skeleton.num_joints} joints: "
                           f"{', '.join(skeleton.names[:8])}...); give a mapping file", path=source)
    return SlotMapping(skeleton, slots, np.array(mapper.slot_of, dtype=np.int64), tuple(mapper.reason),
                       tuple(sorted(blocked, key=slots.index)))
