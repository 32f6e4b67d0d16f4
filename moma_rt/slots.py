"""The super-skeleton and the mapping of any rig's joints onto it: the public names.

The code lives in :mod:`moma_rt.mapping` (slot list, names, name rules, structure rules, the result);
this module keeps ``from moma_rt.slots import ...`` working.
"""

from __future__ import annotations

from .mapping import (SLOTS_FILE, SlotMapping, SlotSet, default_slots, deform_joints, load_mapping_file,
                      map_skeleton, normalize_name, parse_name)

__all__ = ["SLOTS_FILE", "SlotMapping", "SlotSet", "default_slots", "deform_joints", "load_mapping_file",
           "map_skeleton", "normalize_name", "parse_name"]
