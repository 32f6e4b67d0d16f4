"""Loading and running an exported model with onnxruntime (CPU).

The session is built explicitly: the CPU provider checked and named, thread counts set, full graph
optimisation, sequential execution. The model's own metadata says what it is (contract version, slot set,
window, frame rate); nothing is guessed from tensor shapes, and a model whose contract is unknown is
refused with a clear message.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..contract import (INPUT_NAMES, INPUT_ROTATIONS, INPUT_SOURCE_MASK, INPUT_TARGET_STATIC, OUTPUT_NAMES,
                        OUTPUT_ROTATIONS, ModelInfo)
from ..errors import ModelError
from ..paths import PACKAGE_DIR, REPO_ROOT
from ..slots import default_slots

DEFAULT_MODEL_NAME = "moma_default.onnx"
PROVIDER = "CPUExecutionProvider"


def default_model_path() -> Path:
    """The bundled default model: ``$MOMA_MODEL``, else inside the installed package (a wheel), else the
    source checkout's ``models/`` folder."""
    env = os.environ.get("MOMA_MODEL")
    if env:
        return Path(env).expanduser()
    for candidate in (PACKAGE_DIR / "models" / DEFAULT_MODEL_NAME, REPO_ROOT / "models" / DEFAULT_MODEL_NAME):
        if candidate.is_file():
            return candidate
    raise ModelError(f"the default model {DEFAULT_MODEL_NAME} is not installed (looked in "
                     f"{PACKAGE_DIR / 'models'} and {REPO_ROOT / 'models'}); pass a model path or set MOMA_MODEL")


def default_threads() -> int:
    """Cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


class ModelSession:
    """An onnxruntime session over a moma-rt model.

    Attributes:
        path: the model file.
        info: what its metadata says (slots, window, fps, attention, training summary).
        threads: intra-op threads of the session.
    """

    def __init__(self, path: str | Path | None = None, threads: int | None = None):
        import onnxruntime as ort

        self.path = Path(path) if path is not None else default_model_path()
        if not self.path.is_file():
            raise ModelError("model file not found", path=self.path)
        if PROVIDER not in ort.get_available_providers():
            raise ModelError(f"onnxruntime has no {PROVIDER} (available: {ort.get_available_providers()})")
        self.threads = int(threads) if threads else default_threads()
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = self.threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3
        # No spin-waiting between ops: on a shared or farm machine, spinning threads steal the cores other
        # workers need (measured 1.3-1.6x faster with it off under load).
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=opts, providers=[PROVIDER])
        except Exception as exc:  # onnxruntime raises its own exception types for unreadable files
            raise ModelError(f"onnxruntime cannot load the model: {str(exc).splitlines()[0][:300]}",
                             path=self.path) from None
        meta = self.session.get_modelmeta().custom_metadata_map
        self.info = ModelInfo.from_metadata(meta, str(self.path))
        self._check_slots()
        self._check_fill()
        self._check_io()

    def _check_slots(self) -> None:
        # Features are built on this moma-rt's slot set: a model trained on another one would read them wrongly.
        ours, theirs = default_slots(), self.info.slots
        if theirs.names != ours.names or not np.array_equal(theirs.parents, ours.parents):
            raise ModelError(f"the model's slot set (version {theirs.version}, {theirs.num_slots} slots) differs "
                             f"from this moma-rt's (version {ours.version}, {ours.num_slots} slots); use a "
                             f"matching model", path=self.path)

    def _check_fill(self) -> None:
        mean = self.info.mean_local_array()
        if mean is not None and mean.shape != (self.info.slots.num_slots, 4):
            raise ModelError(f"moma.mean_local holds {mean.shape[0]} quaternions for {self.info.slots.num_slots} "
                             "slots", path=self.path)

    def _check_io(self) -> None:
        inputs = {i.name: i for i in self.session.get_inputs()}
        outputs = {o.name: o for o in self.session.get_outputs()}
        if set(inputs) != set(INPUT_NAMES) or set(outputs) != set(OUTPUT_NAMES):
            raise ModelError(f"model inputs {sorted(inputs)} / outputs {sorted(outputs)} do not follow the "
                             f"contract {list(INPUT_NAMES)} -> {list(OUTPUT_NAMES)}", path=self.path)
        s = self.info.slots.num_slots
        shape = inputs[INPUT_ROTATIONS].shape
        if len(shape) != 4 or shape[2] != s or shape[3] != 4:
            raise ModelError(f"input {INPUT_ROTATIONS} has shape {shape}, expected [B, W, {s}, 4] for the "
                             f"model's {s}-slot set", path=self.path)
        out = outputs[OUTPUT_ROTATIONS].shape
        # Symbolic dimensions (names, None) are checked on the first run; fixed ones must match now.
        if len(out) != 4 or any(isinstance(d, int) and d != want for d, want in zip(out[2:], (s, 4))):
            raise ModelError(f"output {OUTPUT_ROTATIONS} has shape {out}, expected [B, W, {s}, 4] for the "
                             f"model's {s}-slot set", path=self.path)

    @property
    def window(self) -> int:
        return self.info.window

    @property
    def fps(self) -> float:
        return self.info.fps

    def run(self, rotations: np.ndarray, source_mask: np.ndarray, target_static: np.ndarray) -> np.ndarray:
        """One batch through the network. (B, W, S, 4), (B, W, S), (B, S, 4) -> (B, W, S, 4) float32"""
        feeds = {INPUT_ROTATIONS: np.ascontiguousarray(rotations, dtype=np.float32),
                 INPUT_SOURCE_MASK: np.ascontiguousarray(source_mask, dtype=np.float32),
                 INPUT_TARGET_STATIC: np.ascontiguousarray(target_static, dtype=np.float32)}
        out = self.session.run([OUTPUT_ROTATIONS], feeds)[0]
        if out.shape != feeds[INPUT_ROTATIONS].shape:
            raise ModelError(f"output {OUTPUT_ROTATIONS} came back with shape {list(out.shape)} for input "
                             f"{list(feeds[INPUT_ROTATIONS].shape)}; the model breaks the contract", path=self.path)
        if not np.all(np.isfinite(out)):
            raise ModelError(f"output {OUTPUT_ROTATIONS} holds NaN or infinite values; the model is broken "
                             "(or was exported from a diverged checkpoint)", path=self.path)
        return out
