"""The ONNX contract: the one place the torch exporter and the onnxruntime runtime agree on.

| name                   | dtype, shape          | meaning                                                      |
|------------------------|-----------------------|--------------------------------------------------------------|
| input  rotations       | float32 [B, W, S, 4]  | source rotations per slot, canonical and heading-free,       |
|                        |                       | (w, x, y, z); where unobserved: contract 1 zeros, contract 2 |
|                        |                       | the heuristic fill of ``moma_rt.fills`` (mean pose: metadata)|
| input  source_mask     | float32 [B, W, S]     | 1 where a token is observed                                  |
| input  target_static   | float32 [B, S, 4]     | target rest offset / height (xyz), presence bit              |
| output rotations_out   | float32 [B, W, S, 4]  | unit quaternions for every slot                              |

B is dynamic; W is dynamic up to ``window``. Metadata (``metadata_props``, all strings) under the keys
below; the runtime refuses a model whose ``contract_version`` it does not know. Contract 2 (model v2) adds
``moma.mean_local``, the fill's per-slot mean local rotations, and ``moma.flops_per_frame``; a contract-2
model may carry ``moma.finger_coupling``, the fill's fitted relation between finger links
(``moma_rt.fills.fit_finger_coupling``; without it the fill copies half the parent link's bend), and
``moma.rest_deviation``, the training clips' mean local rotations about each rig's own rest
(``moma_rt.fills.rest_deviation_rotations``; fingers a source lacks are served from it about the target's rest;
without it, from ``moma.mean_local``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property

from .errors import ModelError
from .slots import SlotSet

CONTRACT_VERSION = "2"
SUPPORTED_CONTRACTS = ("1", "2")

INPUT_ROTATIONS = "rotations"
INPUT_SOURCE_MASK = "source_mask"
INPUT_TARGET_STATIC = "target_static"
OUTPUT_ROTATIONS = "rotations_out"
INPUT_NAMES = (INPUT_ROTATIONS, INPUT_SOURCE_MASK, INPUT_TARGET_STATIC)
OUTPUT_NAMES = (OUTPUT_ROTATIONS,)

KEY_CONTRACT = "moma.contract_version"
KEY_SLOTS = "moma.slots"            # the slot set JSON (names, parents, canonical positions, ...)
KEY_WINDOW = "moma.window"          # frames per window (int)
KEY_FPS = "moma.fps"                # frame rate the network runs at (float)
KEY_QUAT_ORDER = "moma.quaternion_order"  # "wxyz"
KEY_ATTENTION = "moma.attention"    # "full" or "factorized"
KEY_TRAINING = "moma.training"      # JSON summary: data, clips, characters, split, metrics, licences
KEY_KEEP_OBSERVED = "moma.keep_observed"  # "1": observed slots keep their input rotation by default
KEY_FEATURES = "moma.features"      # feature convention: "canonical-heading-free-v1"
KEY_MEAN_LOCAL = "moma.mean_local"  # contract 2: JSON (S, 4), the fill's mean local rotation per slot
KEY_FLOPS = "moma.flops_per_frame"  # floating-point operations (2 x multiply-adds) per output frame
KEY_FINGER_COUPLING = "moma.finger_coupling"  # optional: JSON {"index3_l<index1_l": (4, 3)}, the fill's coupling
KEY_REST_DEVIATION = "moma.rest_deviation"  # optional: JSON (S, 4), mean local rotation about each rig's rest

FEATURES = "canonical-heading-free-v1"
REQUIRED_KEYS = (KEY_CONTRACT, KEY_SLOTS, KEY_WINDOW, KEY_FPS, KEY_QUAT_ORDER, KEY_ATTENTION, KEY_FEATURES)


@dataclass(frozen=True)
class ModelInfo:
    """What a model's metadata says about it."""

    contract_version: str
    slots: SlotSet
    window: int
    fps: float
    attention: str
    keep_observed: bool
    training: dict
    mean_local: tuple | None = None  # contract 2: (S, 4) nested tuples; None: contract 1 (zeros in)
    flops_per_frame: float | None = None
    finger_coupling: dict | None = None  # {"slot<ancestor": (4, 3) nested lists}; None: rule 2 as written
    rest_deviation: tuple | None = None  # (S, 4) nested tuples; None: absent fingers from mean_local

    @property
    def fills_input(self) -> bool:
        """Whether unobserved tokens carry the heuristic fill (contract 2) rather than zeros."""
        return self.contract_version != "1"

    def mean_local_array(self):
        import numpy as np

        return None if self.mean_local is None else np.asarray(self.mean_local, dtype=np.float64)

    def rest_deviation_array(self):
        import numpy as np

        return None if self.rest_deviation is None else np.asarray(self.rest_deviation, dtype=np.float64)

    def coupling(self):
        """The fill's finger coupling keyed by slot indices (``moma_rt.fills.FingerCoupling``), or None."""
        return self._coupling

    @cached_property
    def _coupling(self):
        # Parsed once per model, not per clip (the runtime asks for it on every retarget).
        from .fills import coupling_from_json

        return None if not self.finger_coupling else coupling_from_json(self.finger_coupling, self.slots)

    def to_metadata(self) -> dict[str, str]:
        return {
            KEY_CONTRACT: self.contract_version,
            KEY_SLOTS: self.slots.to_json(),
            KEY_WINDOW: str(int(self.window)),
            KEY_FPS: repr(float(self.fps)),
            KEY_QUAT_ORDER: "wxyz",
            KEY_ATTENTION: self.attention,
            KEY_TRAINING: json.dumps(self.training, separators=(",", ":")),
            KEY_KEEP_OBSERVED: "1" if self.keep_observed else "0",
            KEY_FEATURES: FEATURES,
        } | ({KEY_MEAN_LOCAL: json.dumps([[round(float(x), 8) for x in q] for q in self.mean_local])}
             if self.mean_local is not None else {}) | (
            {KEY_FLOPS: repr(float(self.flops_per_frame))} if self.flops_per_frame is not None else {}) | (
            {KEY_FINGER_COUPLING: json.dumps(self.finger_coupling, separators=(",", ":"))}
            if self.finger_coupling else {}) | (
            {KEY_REST_DEVIATION: json.dumps([[round(float(x), 8) for x in q] for q in self.rest_deviation])}
            if self.rest_deviation is not None else {})

    @classmethod
    def from_metadata(cls, meta: dict[str, str], source: str = "model") -> "ModelInfo":
        """Validate and read metadata; a ModelError names what is missing or unknown."""
        missing = [k for k in REQUIRED_KEYS if k not in meta]
        if missing:
            raise ModelError(f"not a moma-rt model: metadata lacks {', '.join(missing)}", path=source)
        version = meta[KEY_CONTRACT]
        if version not in SUPPORTED_CONTRACTS:
            raise ModelError(f"model contract version {version!r} is not supported by this moma-rt "
                             f"(supports {', '.join(SUPPORTED_CONTRACTS)}); upgrade moma-rt or re-export",
                             path=source)
        if meta[KEY_QUAT_ORDER] != "wxyz":
            raise ModelError(f"unsupported quaternion order {meta[KEY_QUAT_ORDER]!r}", path=source)
        if meta[KEY_FEATURES] != FEATURES:
            raise ModelError(f"unsupported feature convention {meta[KEY_FEATURES]!r}", path=source)
        try:
            slots = SlotSet.from_json(meta[KEY_SLOTS], "model slot list")
            window = int(meta[KEY_WINDOW])
            fps = float(meta[KEY_FPS])
            training = json.loads(meta.get(KEY_TRAINING, "{}"))
            mean_local = None
            if version != "1":
                if KEY_MEAN_LOCAL not in meta:
                    raise ModelError(f"contract {version} model lacks {KEY_MEAN_LOCAL}", path=source)
                mean_local = tuple(tuple(float(x) for x in q) for q in json.loads(meta[KEY_MEAN_LOCAL]))
                if any(len(q) != 4 for q in mean_local):
                    raise ModelError(f"{KEY_MEAN_LOCAL} is not a list of quaternions", path=source)
            flops = float(meta[KEY_FLOPS]) if KEY_FLOPS in meta else None
            coupling = json.loads(meta[KEY_FINGER_COUPLING]) if KEY_FINGER_COUPLING in meta else None
            if coupling is not None:
                from .fills import coupling_from_json

                coupling_from_json(coupling, slots)  # a ValueError names the bad entry
            deviation = None
            if KEY_REST_DEVIATION in meta:
                deviation = tuple(tuple(float(x) for x in q) for q in json.loads(meta[KEY_REST_DEVIATION]))
                if len(deviation) != slots.num_slots or any(len(q) != 4 for q in deviation):
                    raise ModelError(f"{KEY_REST_DEVIATION} is not one quaternion per slot", path=source)
        except ModelError:
            raise
        except (ValueError, json.JSONDecodeError) as exc:
            raise ModelError(f"malformed model metadata: {exc}", path=source) from None
        except Exception as exc:  # MappingError from a bad slot list
            raise ModelError(f"malformed slot list in model metadata: {exc}", path=source) from None
        if window < 1 or not fps > 0:
            raise ModelError(f"bad window {window} or fps {fps} in model metadata", path=source)
        return cls(version, slots, window, fps, meta[KEY_ATTENTION], meta.get(KEY_KEEP_OBSERVED, "1") == "1",
                   training, mean_local, flops, coupling, deviation)
