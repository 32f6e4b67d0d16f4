"""The training loop and the ``moma-train`` CLI.

    moma-train --config models/train_config.json --out runs/default          # start, or resume if there
    moma-train --config tests/tiny_config.json --out /tmp/tiny --max-steps 20

Runs on the CPU. The budget (``max_minutes``) counts CPU time over the configured threads, so sharing the
machine slows a run down but does not shorten its training. Checkpoints (``checkpoint.pt``, plus ``best.pt``
by validation loss) are written every ``checkpoint_minutes`` and at the end; a run restarted with the same
``--out`` resumes from its checkpoint. The log is ``train.log`` (one JSON object per line) in the run folder.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from .. import quat
from ..paths import data_dir
from ..slots import default_slots
from ..fills import (FINGER_COUPLING_RIDGE, coupling_from_json, coupling_to_json, fit_finger_coupling,
                     mean_local_rotations, rest_deviation_rotations, rest_under_parent, served_as_fill,
                     served_at_rest, served_between, spine_links_between, whole_fingers)
from .batches import Batch, MaskConfig, Sampler
from .data import Dataset, Split, build_dataset, default_split, load_dataset, save_dataset
from .model import MaskedPoseAutoencoder, ModelConfig


@dataclass
class TrainConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    masks: MaskConfig = field(default_factory=MaskConfig)
    fps: float = 30.0
    batch_size: int = 32
    learning_rate: float = 1e-3
    weight_decay: float = 0.01
    warmup_steps: int = 200
    max_steps: int = 20000
    max_minutes: float = 110.0  # compute budget: CPU minutes divided by `threads`
    rotation_weight: float = 0.5
    grad_clip: float = 1.0
    checkpoint_minutes: float = 5.0
    validate_every: int = 250
    validation_batches: int = 8
    seed: int = 0
    threads: int = 2
    group_weights: dict = field(default_factory=lambda: {"bandai": 0.42, "gltf": 0.25, "reactidle": 0.1,
                                                         "deepmimic": 0.12, "creatures": 0.05, "cmu": 0.03,
                                                         "fbx": 0.06})
    limit_per_group: int | None = None
    split: str | None = None  # a split file; None: models/split_v1.json
    # "steps": the learning rate follows the step count only, so a run gives the same model whatever
    # machine, load or interruptions it met (max_minutes is then only a safety stop). "budget": model v1's.
    schedule: str = "steps"
    # "served": the loss sees what the runtime serves, the input kept on observed slots (model v2's
    # runtime keeps them), so no capacity goes to reproducing what the network was given. "output": the
    # raw network output everywhere (the first v2 model's loss). "served_gaps": also the input on per-frame
    # gaps of slots the window has in other frames, which the runtime serves as their temporal
    # interpolation (``gaps="interpolate"``), so the loss only scores slots absent from the whole window.
    # "served_fill": also the input (the heuristic fill) on the slots the runtime serves as the fill when
    # the source lacks them (``fills.served_as_fill``: finger links, head, feet, toes, ...), so the loss
    # scores exactly what the runtime serves and no capacity goes to slots whose output is thrown away; a
    # neck the window never has, between a spine2 and head it has, is served at rest under its parent
    # (``fills.served_at_rest``).
    loss_on: str = "served"
    # A checkpoint whose weights start this run (same model configuration): a fine-tune. The optimizer,
    # step count and schedule start afresh; resuming a run folder still takes its own checkpoint first.
    init_from: str | None = None
    # Fit the fill's finger coupling (``fills.fit_finger_coupling``) on the training clips and train on it.
    # Off for the configurations the shipped weights were trained with (their fill had none); a fine-tune
    # keeps the coupling of the checkpoint it starts from.
    finger_coupling: bool = False

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        d = dict(d)
        model = ModelConfig.from_dict(d.pop("model", {}))
        masks = MaskConfig(**d.pop("masks", {}))
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        return cls(model=model, masks=masks, **known)

    @classmethod
    def load(cls, path: str | Path) -> "TrainConfig":
        return cls.from_dict(json.loads(Path(path).read_text(encoding="utf-8")))


# --------------------------------------------------------------------------------------------------------
# Losses

def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate v (..., 3) by unit q (..., 4), (w, x, y, z)."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


def fk_positions(rotations: torch.Tensor, bones: torch.Tensor, bone_slot: torch.Tensor,
                 path: torch.Tensor) -> torch.Tensor:
    """Target joint positions relative to the hips, in height units, from slot rotations.

    rotations (B, W, S, 4), bones (B, J, 3), bone_slot (B, J), path (B, J, J) -> (B, W, J, 3)
    """
    b, w = rotations.shape[:2]
    idx = bone_slot[:, None, :, None].expand(b, w, bone_slot.shape[1], 4)
    per_bone = torch.gather(rotations, 2, idx)
    vec = quat_rotate(per_bone, bones[:, None].expand(b, w, -1, -1))
    return torch.einsum("bij,bwjc->bwic", path, vec)


LOSS_ON = ("served", "served_gaps", "served_fill", "output")


def served(pred: torch.Tensor, batch: dict[str, torch.Tensor], gaps: bool = False,
           fill: bool = False) -> torch.Tensor:
    """The runtime's output: the input rotation on observed slots, the network's elsewhere. (B, W, S, 4)

    ``gaps``: a slot observed in some frame of the window is served as its input (the heuristic fill's
    temporal interpolation) in every frame, as the runtime's default ``gaps="interpolate"`` serves it.
    ``fill``: the slots :func:`moma_rt.fills.served_as_fill` names for what the window observes are served
    as their input too (the heuristic fill), those of :func:`moma_rt.fills.served_at_rest` at rest
    under their served parent, and those of :func:`moma_rt.fills.served_between` between the spine and neck,
    as the runtime serves them (the spine links about the target's rest, ``target_rest``, when the batch has it).
    """
    given = batch["source_mask"] > 0
    seen = given.any(dim=1, keepdim=True)  # (B, 1, S)
    if gaps:
        given = given | seen
    if fill:
        slots = default_slots()
        target = batch.get("target_static")
        target = None if target is None else (target[..., 3] > 0).unsqueeze(1).numpy()  # (B, 1, S)
        given = given | torch.from_numpy(served_as_fill(seen.numpy(), slots, target))
    out = torch.where(given.unsqueeze(-1), batch["rotations"], pred)
    if fill:
        given_rotations = batch["rotations"].detach().numpy()
        target_rest = batch.get("target_rest")
        target_rest = None if target_rest is None else target_rest.unsqueeze(1).numpy()  # (B, 1, S, 4)
        # A neck the window never has (between a spine2 and head it has) is served at rest under its served
        # parent (fills.served_at_rest, fills.rest_under_parent), and spine links it never has, between a
        # spine and neck it has, as the runtime serves them (fills.spine_links_between); both about the
        # target's rest and from the given rotations only (their neighbours are given), so no gradient is lost.
        for served_here, values in (
                (served_at_rest(seen.numpy(), slots),
                 lambda m: rest_under_parent(given_rotations, m, slots, target_rest)),
                (served_between(seen.numpy(), slots, target),
                 lambda m: spine_links_between(given_rotations, seen.numpy(), slots, target, target_rest))):
            if served_here.any():
                out = torch.where(torch.from_numpy(served_here).unsqueeze(-1),
                                  torch.from_numpy(values(served_here)).to(out.dtype), out)
    return out


def served_output(pred: torch.Tensor, batch: dict[str, torch.Tensor], loss_on: str) -> torch.Tensor:
    """What the loss scores under ``loss_on`` (see ``TrainConfig.loss_on``)."""
    if loss_on == "output":
        return pred
    return served(pred, batch, gaps=loss_on in ("served_gaps", "served_fill"), fill=loss_on == "served_fill")


def losses(pred: torch.Tensor, batch: dict[str, torch.Tensor], rotation_weight: float) -> dict[str, torch.Tensor]:
    """FK position MSE (height-normalised) on the target's joints plus a rotation term on its slots."""
    p_pred = fk_positions(pred, batch["bones"], batch["bone_slot"], batch["path"])
    p_true = fk_positions(batch["truth"], batch["bones"], batch["bone_slot"], batch["path"])
    jw = batch["joint_weight"][:, None, :]
    pos = (((p_pred - p_true) ** 2).sum(-1) * jw).sum() / (jw.sum() * pred.shape[1]).clamp(min=1.0)
    # Twist about a bone moves no joint, so FK alone leaves it free: compare rotations too.
    dot = (pred * batch["truth"]).sum(-1).abs().clamp(max=1.0)
    sw = batch["slot_weight"][:, None, :]
    rot = ((1.0 - dot) * sw).sum() / (sw.sum() * pred.shape[1]).clamp(min=1.0)
    return {"position": pos, "rotation": rot, "total": pos + rotation_weight * rot}


def to_torch(batch: Batch) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.__dict__.items()}


# --------------------------------------------------------------------------------------------------------
# The loop

def prepare_dataset(cfg: TrainConfig, data: Path, cache_dir: Path, log) -> Dataset:
    split = Split.load(cfg.split) if cfg.split else default_split()
    import hashlib
    # The cache is derived data: key it on everything that shapes it, the slot set and canonicalisation
    # code included, so a change there cannot feed a stale cache to training.
    from .. import canonical, features, mapping, slots as slots_module
    from . import data as data_module  # its list of clip sources
    sources = [Path(m.__file__).read_bytes() for m in (canonical, features, slots_module, data_module)]
    sources += [f.read_bytes() for f in sorted(Path(mapping.__file__).parent.glob("*.py"))]
    sources.append(slots_module.SLOTS_FILE.read_bytes())
    key = hashlib.sha1(json.dumps([split.to_dict(), cfg.fps, cfg.limit_per_group], sort_keys=True).encode()
                       + b"".join(sources)).hexdigest()[:10]
    cache = cache_dir / f"dataset_{key}.npz"
    if cache.exists():
        log(f"dataset: cached {cache}")
        ds = load_dataset(cache)
        ds.split = split
        return ds
    log(f"dataset: reading {data}")
    ds = build_dataset(data, cfg.fps, split, limit_per_group=cfg.limit_per_group, log=log)
    save_dataset(ds, cache)
    return ds


def lr_at(step: int, cfg: TrainConfig, minutes: float = 0.0) -> float:
    """Linear warm-up, then a cosine decay over ``max_steps`` (with ``schedule="budget"``, over whichever
    budget, steps or minutes, runs out first; that one depends on the machine, so it does not reproduce)."""
    if step < cfg.warmup_steps:
        return cfg.learning_rate * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.max_steps - cfg.warmup_steps)
    if cfg.schedule == "budget":
        progress = max(progress, minutes / max(cfg.max_minutes, 1e-9))
    progress = min(1.0, progress)
    return cfg.learning_rate * (0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * progress)))


def train(cfg: TrainConfig, out: Path, data: Path | None = None, log=print, max_steps: int | None = None) -> Path:
    """Train (or resume) into ``out``; returns the path of the final checkpoint."""
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    data = Path(data or data_dir())
    logfile = open(out / "train.log", "a", encoding="utf-8")

    def record(**kw):
        logfile.write(json.dumps(kw) + "\n")
        logfile.flush()

    ds = prepare_dataset(cfg, data, out / "cache", log)
    summary = ds.summary()
    log(f"dataset: {summary['clips_train']} train clips ({summary['frames_train']} frames), "
        f"{summary['clips_held_out']} held-out; {len(summary['characters_train'])} train characters")
    slots = default_slots()
    cfg.model.num_slots = slots.num_slots
    # The fill of slots no clip frame gives: the training clips' mean pose (local rotations), kept with
    # the model so the runtime fills the same way.
    train_clips = ds.train_clips()
    mean_local = mean_local_rotations([c.rotations for c in train_clips], [c.present for c in train_clips], slots)
    # The same mean pose about each rig's own rest: fingers a source lacks are served from it (runtime only).
    rest_deviation = _rest_deviation(ds, train_clips, slots)
    coupling = None
    if cfg.finger_coupling:
        coupling = fit_finger_coupling([c.rotations for c in train_clips], [c.present for c in train_clips],
                                       slots, mean_local)
    fill = cfg.model.residual
    if cfg.loss_on not in LOSS_ON:
        raise ValueError(f"loss_on must be one of {LOSS_ON}, not {cfg.loss_on!r}")
    model = MaskedPoseAutoencoder(cfg.model)
    lineage = None
    if cfg.init_from:
        init = torch.load(cfg.init_from, map_location="cpu", weights_only=False)
        if ModelConfig.from_dict(init["model_config"]).to_dict() != cfg.model.to_dict():
            raise ValueError(f"init_from {cfg.init_from}: its model configuration {init['model_config']} "
                             f"differs from this run's {cfg.model.to_dict()}")
        model.load_state_dict(init["model"])
        # The fill must stay the one the starting weights learned on.
        mean_local = np.asarray(init["mean_local"], dtype=mean_local.dtype)
        coupling = coupling_from_json(init["finger_coupling"], slots) if init.get("finger_coupling") else None
        # What the starting weights had behind them, so the final checkpoint states its whole training.
        lineage = {"path": str(cfg.init_from), "step": init["step"], "train_seconds": init.get("train_seconds"),
                   "validation": init.get("validation"), "init_from": init.get("init_from")}
        log(f"weights from {cfg.init_from} (step {init['step']})")
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.learning_rate, weight_decay=cfg.weight_decay)
    step, best, elapsed_before = 0, float("inf"), 0.0
    ckpt_path = out / "checkpoint.pt"
    train_sampler = Sampler(ds, cfg.model.window, cfg.masks, False, cfg.group_weights, cfg.seed, fill, mean_local,
                            coupling)
    if ckpt_path.exists():
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        step, best = ck["step"], ck.get("best_validation", float("inf"))
        elapsed_before = ck.get("train_seconds", 0.0)
        if "sampler_state" in ck:
            # The batches go on where they stopped: a resumed run is the uninterrupted one.
            train_sampler.rng.bit_generator.state = ck["sampler_state"]
        else:
            train_sampler.rng = np.random.default_rng(cfg.seed + step)
        log(f"resumed from step {step}")
    val_sampler = Sampler(ds, cfg.model.window, cfg.masks, True, None, 12345, fill, mean_local, coupling)
    val_batches = [to_torch(val_sampler.sample(cfg.batch_size)) for _ in range(cfg.validation_batches)]
    log(f"model: {model.num_parameters()} parameters, attention {cfg.model.attention}, "
        f"d {cfg.model.d_model}, layers {cfg.model.layers}, window {cfg.model.window}")
    if step == 0:
        # Where the run starts (the heuristic fill itself for a fresh residual model, the starting
        # weights for a fine-tune), on the same validation batches.
        val0 = validate(model, val_batches, cfg.rotation_weight, cfg.loss_on)
        record(step=0, validation=val0)
        log(f"step 0: validation {val0['total']:.5f} (pos {val0['position']:.5f})")
    limit = min(cfg.max_steps, max_steps) if max_steps else cfg.max_steps
    start = time.time()
    last_ckpt = time.time()
    cpu_start = time.process_time()

    def budget_minutes() -> float:
        # The budget is compute, not wall time: CPU seconds over the configured threads, so a run sharing
        # the machine with other work trains the same amount (it just takes longer).
        return elapsed_before / 60.0 + (time.process_time() - cpu_start) / max(cfg.threads, 1) / 60.0

    def save(path: Path, val: float | None):
        meta = {"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step,
                "config": cfg.to_dict(), "model_config": cfg.model.to_dict(), "slots": slots.to_json(),
                "data_summary": summary, "split": ds.split.to_dict(), "best_validation": best,
                "mean_local": mean_local.tolist(), "sampler_state": batches.state,
                "finger_coupling": None if coupling is None else coupling_to_json(coupling, slots),
                "rest_deviation": rest_deviation.tolist(),
                "validation": val, "train_seconds": budget_minutes() * 60.0, "init_from": lineage,
                "wall_seconds": time.time() - start}
        tmp = path.with_suffix(".tmp")
        torch.save(meta, tmp)
        os.replace(tmp, path)

    val = None
    batches = Prefetcher(train_sampler, cfg.batch_size)
    while step < limit:
        minutes = budget_minutes()
        if minutes > cfg.max_minutes:
            log(f"compute budget of {cfg.max_minutes} minutes on {cfg.threads} threads reached")
            break
        for g in opt.param_groups:
            g["lr"] = lr_at(step, cfg, minutes)
        batch = to_torch(batches.next())
        model.train()
        pred = served_output(model(batch["rotations"], batch["source_mask"], batch["target_static"]), batch,
                             cfg.loss_on)
        loss = losses(pred, batch, cfg.rotation_weight)
        opt.zero_grad(set_to_none=True)
        loss["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        step += 1
        if step % 25 == 0:
            record(step=step, lr=opt.param_groups[0]["lr"], **{k: float(v.detach()) for k, v in loss.items()},
                   budget_seconds=round(budget_minutes() * 60.0, 1), wall_seconds=round(time.time() - start, 1))
        if step % cfg.validate_every == 0 or step == limit:
            val = validate(model, val_batches, cfg.rotation_weight, cfg.loss_on)
            record(step=step, validation=val)
            log(f"step {step}: train {float(loss['total']):.5f} (pos {float(loss['position']):.5f}), "
                f"validation {val['total']:.5f} (pos {val['position']:.5f}), "
                f"{budget_minutes():.1f} budget min, {(time.time() - start) / 60:.1f} wall min")
            if val["total"] < best:
                best = val["total"]
                save(out / "best.pt", val)
        if time.time() - last_ckpt > cfg.checkpoint_minutes * 60:
            save(ckpt_path, val)
            last_ckpt = time.time()
    if val is None or step % cfg.validate_every:
        val = validate(model, val_batches, cfg.rotation_weight, cfg.loss_on)
        if val["total"] < best:
            best = val["total"]
            save(out / "best.pt", val)
    save(ckpt_path, val)
    batches.close()
    log(f"done at step {step}; validation {val['total']:.5f}, best {best:.5f}")
    logfile.close()
    return ckpt_path


class Prefetcher:
    """Training batches drawn one ahead on a thread, so numpy's batch making overlaps torch's step.

    ``state`` is the sampler's random state after the last batch handed out: what an uninterrupted run's
    sampler holds at that point, so a checkpoint of it resumes the same sequence.
    """

    def __init__(self, sampler: Sampler, batch_size: int):
        import queue
        import threading

        self.sampler, self.batch_size = sampler, batch_size
        self.state = sampler.rng.bit_generator.state
        self._queue: "queue.Queue" = queue.Queue(maxsize=1)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import queue

        while not self._stop.is_set():
            try:
                item = (self.sampler.sample(self.batch_size), self.sampler.rng.bit_generator.state, None)
            except Exception as exc:  # handed to the training thread, which raises it
                item = (None, None, exc)
            while not self._stop.is_set():
                try:
                    self._queue.put(item, timeout=0.2)
                    break
                except queue.Full:
                    continue
            if item[2] is not None:
                return

    def next(self) -> Batch:
        batch, state, exc = self._queue.get()
        if exc is not None:
            raise exc
        self.state = state
        return batch

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


@torch.no_grad()
def validate(model: MaskedPoseAutoencoder, batches: list[dict], rotation_weight: float,
             loss_on: str = "served") -> dict[str, float]:
    model.eval()
    acc: dict[str, float] = {}
    for b in batches:
        pred = served_output(model(b["rotations"], b["source_mask"], b["target_static"]), b, loss_on)
        for k, v in losses(pred, b, rotation_weight).items():
            acc[k] = acc.get(k, 0.0) + float(v) / len(batches)
    return acc


def load_checkpoint(path: str | Path) -> tuple[MaskedPoseAutoencoder, dict]:
    """The model (eval mode) and the checkpoint dictionary."""
    ck = torch.load(path, map_location="cpu", weights_only=False)
    model = MaskedPoseAutoencoder(ModelConfig.from_dict(ck["model_config"]))
    model.load_state_dict(ck["model"])
    model.eval()
    return model, ck


def _checkpoint_and_training_clips(checkpoint: Path, data: Path) -> tuple[dict, list, Dataset]:
    """A checkpoint, the training clips of its own split and their dataset, read from ``data`` under today's
    frames."""
    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    split = Split.from_dict(ck["split"]) if ck.get("split") else default_split()
    ds = build_dataset(data, float(ck.get("config", {}).get("fps", 30.0)), split, log=lambda *_: None)
    return ck, ds.train_clips(), ds


def _rest_deviation(ds: Dataset, clips: list, slots) -> np.ndarray:
    """``fills.rest_deviation_rotations`` of ``clips``, each about its own rig's rest pose. (S, 4)"""
    identity = quat.identity((slots.num_slots,))
    rests = [ds.rigs[c.rig_key].rest if c.rig_key in ds.rigs else identity for c in clips]
    return rest_deviation_rotations([c.rotations for c in clips], [c.present for c in clips], rests, slots)


def _write_checkpoint(ck: dict, checkpoint: Path) -> None:
    """Write ``ck`` back to ``checkpoint`` atomically (a temporary beside it, then a rename)."""
    tmp = checkpoint.with_name(f".{checkpoint.name}.tmp")
    torch.save(ck, tmp)
    os.replace(tmp, checkpoint)


def refresh_mean_local(checkpoint: Path, data: Path, log=print) -> np.ndarray:
    """Recompute a checkpoint's fill statistic, the training clips' mean local rotation per slot (``mean_local``),
    from ``data`` under the current canonicalisation, and write the checkpoint back (atomically). -> (S, 4)

    The statistic is data, not weights: a change to the canonical frames after training (stop 23's frames of
    bones that end in an end site turned the head's mean by 10 degrees and the feet's by 8) leaves the stored
    one describing frames the runtime no longer builds. The training clips are those of the checkpoint's own
    split; the angle each slot's mean moved is logged and kept in ``mean_local_refreshed``."""
    ck, clips, _ = _checkpoint_and_training_clips(checkpoint, data)
    slots = default_slots()
    mean_local = mean_local_rotations([c.rotations for c in clips], [c.present for c in clips], slots)
    old = np.asarray(ck.get("mean_local") or [[1.0, 0.0, 0.0, 0.0]] * slots.num_slots, dtype=np.float64)
    moved = np.degrees(quat.angle(quat.mul(quat.conj(old), mean_local)))
    for s in np.argsort(-moved)[:5]:
        log(f"  {slots.names[s]}: moved {moved[s]:.2f} degrees")
    ck["mean_local"] = mean_local.tolist()
    ck["mean_local_refreshed"] = {"train_clips": len(clips),
                                  "moved_degrees": {slots.names[s]: round(float(moved[s]), 3)
                                                    for s in np.flatnonzero(moved > 0.01)}}
    _write_checkpoint(ck, checkpoint)
    log(f"refreshed mean_local of {checkpoint} from {len(clips)} training clips (largest move "
        f"{moved.max():.2f} degrees)")
    return mean_local


def add_finger_coupling(checkpoint: Path, data: Path, log=print) -> dict:
    """Fit the fill's finger coupling (``fills.fit_finger_coupling``) on the training clips of a checkpoint's
    own split, with its own ``mean_local`` as the prior, and write the checkpoint back (atomically); the
    weights are untouched. -> the coupling as stored (``fills.coupling_to_json``)

    Like the mean pose, the coupling is a statistic of the training data the fill reads, not a weight; a
    model trained without it gets it here (stop 29: the shipped weights, docs/model.md)."""
    ck, clips, _ = _checkpoint_and_training_clips(checkpoint, data)
    slots = default_slots()
    mean_local = np.asarray(ck.get("mean_local") or [[1.0, 0.0, 0.0, 0.0]] * slots.num_slots, dtype=np.float64)
    coupling = fit_finger_coupling([c.rotations for c in clips], [c.present for c in clips], slots, mean_local)
    if not coupling:
        raise ValueError(f"no training clip of {data} has two links of a finger: nothing to fit")
    stored = coupling_to_json(coupling, slots)
    fingers = [c.key for c in clips if whole_fingers(c.present, slots).any()]
    ck["finger_coupling"] = stored
    ck["finger_coupling_fitted"] = {"train_clips": fingers, "pairs": len(stored), "ridge": FINGER_COUPLING_RIDGE}
    _write_checkpoint(ck, checkpoint)
    log(f"fitted the finger coupling of {checkpoint}: {len(stored)} link pairs from {len(fingers)} training "
        f"clips with fingers")
    return stored


def add_rest_deviation(checkpoint: Path, data: Path, log=print) -> np.ndarray:
    """Fit the fill's mean pose about each rig's own rest (``fills.rest_deviation_rotations``) on the training
    clips of a checkpoint's own split and write the checkpoint back (atomically); the weights are untouched.
    -> (S, 4). A statistic of the training data, like ``mean_local`` (stop 31: the shipped weights)."""
    ck, clips, ds = _checkpoint_and_training_clips(checkpoint, data)
    slots = default_slots()
    deviation = _rest_deviation(ds, clips, slots)
    ck["rest_deviation"] = deviation.tolist()
    ck["rest_deviation_fitted"] = {"train_clips": len(clips)}
    _write_checkpoint(ck, checkpoint)
    log(f"fitted the mean pose about each rig's rest of {checkpoint} on {len(clips)} training clips")
    return deviation


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="moma-train", description="Train the MoMa masked pose auto-encoder on the CPU.")
    p.add_argument("--config", default=str(Path(__file__).resolve().parents[1] / "models" / "train_config.json"),
                   help="training configuration JSON (default: models/train_config.json)")
    p.add_argument("--out", default="runs/default", help="run folder: checkpoints, log, data cache")
    p.add_argument("--data", default=None, help="data folder (default: $MOMA_DATA or ../shared/data)")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many steps")
    p.add_argument("--max-minutes", type=float, default=None, help="stop after this many minutes")
    p.add_argument("--refresh-mean-local", metavar="CHECKPOINT", default=None,
                   help="no training: recompute CHECKPOINT's fill statistic (the training clips' mean local "
                        "rotations) under the current canonical frames and write it back")
    p.add_argument("--fit-finger-coupling", metavar="CHECKPOINT", default=None,
                   help="no training: fit CHECKPOINT's fill coupling between finger links on its training clips "
                        "and write it back (weights untouched)")
    p.add_argument("--fit-rest-deviation", metavar="CHECKPOINT", default=None,
                   help="no training: fit CHECKPOINT's mean pose about each rig's own rest on its training clips "
                        "and write it back (weights untouched)")
    args = p.parse_args(argv)
    from ..errors import MomaError
    if args.refresh_mean_local or args.fit_finger_coupling or args.fit_rest_deviation:
        data = Path(args.data) if args.data else data_dir()
        checkpoint = Path(args.refresh_mean_local or args.fit_finger_coupling or args.fit_rest_deviation)
        if not data.is_dir() or not checkpoint.is_file():
            missing = data if not data.is_dir() else checkpoint
            print(f"moma-train: {missing} not found", file=sys.stderr)
            return 2
        if args.refresh_mean_local:
            refresh_mean_local(checkpoint, data)
        if args.fit_finger_coupling:
            try:
                add_finger_coupling(checkpoint, data)
            except ValueError as exc:
                print(f"moma-train: {exc}", file=sys.stderr)
                return 2
        if args.fit_rest_deviation:
            add_rest_deviation(checkpoint, data)
        return 0
    try:
        cfg = TrainConfig.load(args.config)
    except (OSError, json.JSONDecodeError, TypeError) as exc:
        print(f"moma-train: cannot read config {args.config}: {exc}", file=sys.stderr)
        return 2
    if args.max_minutes is not None:
        cfg.max_minutes = args.max_minutes
    data = Path(args.data) if args.data else data_dir()
    if not data.is_dir():
        print(f"moma-train: data folder {data} not found (set MOMA_DATA or --data)", file=sys.stderr)
        return 2
    try:
        train(cfg, Path(args.out), data, max_steps=args.max_steps)
    except MomaError as exc:
        print(f"moma-train: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
