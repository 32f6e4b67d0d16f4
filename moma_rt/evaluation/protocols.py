"""The evaluation protocols P1 to P4 of DESIGN.md, on real data (definitions: docs/evaluation.md).

- :func:`run_p1`: cross-skeleton with real ground truth: a clip with fingers loses joints, is retargeted back
  onto its own full rig, and is compared with itself (copy, nearest-parent fill, MoMa).
- :func:`run_p2`: masked reconstruction: per-frame random masks of 5, 8, 10, 15 slots on held-out mocap,
  filled by the rest pose, by temporal interpolation and by MoMa.
- :func:`run_p3`: shape-aware: every source onto every skinned target, five rows (copy, MoMa, each with and
  without the optimizer), split by pair class; the optimizer's timings against collisions per frame; the
  lambda trade-off on one pair.
- :func:`run_p4`: speed: the network stage (onnxruntime, and torch eager on the same weights when torch and
  the checkpoint are there) and end-to-end seconds per clip.

Every function returns plain dicts and lists (the JSON the CLI writes); nothing here prints tables.
"""

from __future__ import annotations

import os
import statistics
import time
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import features, quat
from ..fills import heuristic_fill
from ..baseline import ground_offset, retarget_copy, same_rig, scale_root_motion
from ..canonical import CanonicalRig, canonical_rig
from ..character import Character
from ..errors import MomaError
from ..motion import Motion, remove_joints
from ..skeleton import nearest_ancestor
from ..slots import SlotMapping, default_slots
from ..runtime import metrics
from ..runtime.retargeter import Retargeter, build_collision_model, variable_joints
from ..runtime.session import ModelSession
from .selection import CLASSES, CharacterRef, ClipRef, classify_pair, pair_difference

MASK_COUNTS = (5, 8, 10, 15)
ROWS = ("Copy", "MoMa (no opt)", "Copy + face opt", "MoMa + face opt", "MoMa + vertex opt")
# Collisions-per-frame bins of Table 5 (lower edges).
COLLISION_BINS = (0, 1, 10, 50, 200)


def _finger_slot(slots, s: int) -> bool:
    return slots.kinds[s] == "finger"


# P1 variants: which slots the poorer source loses (a predicate on slot index).
def _p1_distal(slots, s: int) -> bool:
    """spine1, finger links 2 and 3, toes and head end (the first finger link stays)"""
    name = slots.names[s]
    if _finger_slot(slots, s):
        return slots.chains[s] + "1" not in name
    return name in ("spine1", "toe_l", "toe_r", "toe_end_l", "toe_end_r", "head_end")


def _p1_no_fingers(slots, s: int) -> bool:
    """every finger link, spine1, toes and head end"""
    return _finger_slot(slots, s) or _p1_distal(slots, s)


def _p1_spine(slots, s: int) -> bool:
    """spine1 and spine2 from the middle of the spine (children re-parented to spine)"""
    return slots.names[s] in ("spine1", "spine2")


def _p1_neck(slots, s: int) -> bool:
    """the neck (the head re-parented to spine2)"""
    return slots.names[s] == "neck"


P1_VARIANTS = {"distal links": _p1_distal, "no fingers": _p1_no_fingers, "spine links": _p1_spine,
               "neck": _p1_neck}


# --------------------------------------------------------------------------------------------------------
# Context: the model, loaded assets, settings

@dataclass
class EvalContext:
    """What every protocol shares: the data folder, the Retargeter (one onnxruntime session), caches."""

    data: Path
    model: Path | None = None
    threads: int | None = None
    batch_size: int = 16
    seed: int = 0
    log: object = None
    _retargeter: Retargeter | None = None
    _characters: dict = field(default_factory=dict)
    _collision: dict = field(default_factory=dict)

    @property
    def retargeter(self) -> Retargeter:
        if self._retargeter is None:
            self._retargeter = Retargeter(self.model, threads=self.threads, batch_size=self.batch_size)
        return self._retargeter

    @property
    def fps(self) -> float:
        """The network's frame rate: every protocol runs its clips at it."""
        return float(self.retargeter.session.fps)

    def say(self, text: str) -> None:
        if self.log is not None:
            self.log(text)

    def character(self, ref: CharacterRef | Path) -> Character:
        key = str(ref.path if isinstance(ref, CharacterRef) else ref)
        if key not in self._characters:
            self._characters[key] = (ref.load() if isinstance(ref, CharacterRef) else
                                     CharacterRef(key, Path(key)).load())
        return self._characters[key]

    def collision_model(self, character: Character, rig: CanonicalRig):
        """The optimizer's collision model of a character: FIE of every row is measured with it."""
        key = id(character)
        if key not in self._collision:
            # The Retargeter's own collision model (bind-pose and canonical T-pose contacts filtered).
            self._collision[key] = build_collision_model(character, rig)
        return self._collision[key]


def prepare_clip(motion: Motion, fps: float, max_frames: int | None) -> Motion:
    """The clip at ``fps``, its first ``max_frames`` frames."""
    m = motion.resample(fps)
    if max_frames is not None and m.num_frames > max_frames:
        m = m.slice(0, max_frames)
    return m


def _positions(m: Motion) -> np.ndarray:
    return m.fk()[1]


def _mse(pred: Motion | np.ndarray, ref: Motion | np.ndarray, height: float, joints=None) -> float:
    p = pred if isinstance(pred, np.ndarray) else _positions(pred)
    r = ref if isinstance(ref, np.ndarray) else _positions(ref)
    return metrics.mse(p, r, height=height, joints=joints)


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _own_rig_character(ref: ClipRef, motion: Motion, ctx: EvalContext) -> Character:
    """The clip's own rig as a character: the glTF character it came from, else a skeleton-only one."""
    if ref.path.suffix.lower() in (".glb", ".gltf"):
        ch = ctx.character(ref.path)
        if same_rig(ch.skeleton, motion.skeleton):
            return ch
    return Character(motion.skeleton, name=ref.key)


def feet_joints(rig: CanonicalRig) -> np.ndarray:
    """Foot-skate joints: the toes if the rig has them, else the feet (found by slot, not by name). (k,)"""
    out = []
    for side in ("l", "r"):
        for slot in (f"toe_{side}", f"foot_{side}"):
            j = rig.mapping.joint_for(slot)
            if j >= 0:
                out.append(j)
                break
    return np.asarray(out, dtype=np.int64)


# --------------------------------------------------------------------------------------------------------
# Slot-space fills (P1 nearest-parent, P2 baselines)

def nearest_parent_fill(slot_rotations: np.ndarray, present: np.ndarray, slots) -> np.ndarray:
    """Absent slots copy the local rotation (relative to the parent slot, canonical frame) of their nearest
    present ancestor on the same chain (``index2`` from ``index1``, ``spine1`` from ``spine``); with no such
    ancestor they hold their canonical rest relative to the parent. (T, S, 4), (S,) bool -> (T, S, 4)"""
    out = np.array(slot_rotations, dtype=np.float64, copy=True)
    parents = slots.parents
    ident = quat.identity((out.shape[0],))
    chains = np.array(slots.chains)
    # Per chain, each slot's nearest present ancestor on that chain (strictly above it).
    present = np.asarray(present, dtype=bool)
    above = {c: nearest_ancestor(parents, present & (chains == c), include_self=False) for c in set(slots.chains)}
    for s in range(slots.num_slots):
        p = int(parents[s])
        if present[s] or p < 0:
            continue
        a = int(above[slots.chains[s]][s])
        if a >= 0 and parents[a] >= 0:
            local = quat.mul(quat.conj(out[:, parents[a]]), out[:, a])
        else:
            local = ident
        out[:, s] = quat.mul(out[:, p], local)
    return out


def mean_pose_fill(slot_rotations: np.ndarray, masked: np.ndarray, slots, mean_local: np.ndarray) -> np.ndarray:
    """Masked slots hold the training data's mean local rotation relative to their parent slot (after the
    parent's own fill). (T, S, 4), (T, S) bool, (S, 4) -> (T, S, 4)"""
    out = np.array(slot_rotations, dtype=np.float64, copy=True)
    for s in range(slots.num_slots):
        p = int(slots.parents[s])
        m = masked[:, s]
        if p >= 0 and np.any(m):
            out[m, s] = quat.mul(out[m, p], mean_local[s])
    return out


def model_input_fill(slot_rotations: np.ndarray, masked: np.ndarray, slots, mean_local: np.ndarray | None,
                     hips: int) -> np.ndarray:
    """What a contract-2 model receives for masked slots (``moma_rt.fills.heuristic_fill``: temporal
    interpolation, then between / nearest-parent / mean pose along the chain), heading handled as the
    runtime does. (T, S, 4), (T, S) bool -> (T, S, 4)"""
    yaw = features.heading(slot_rotations[:, hips])
    q = features.remove_heading(slot_rotations, yaw)
    return features.add_heading(heuristic_fill(q, ~masked, slots, mean_local), yaw)


def rest_pose_fill(slot_rotations: np.ndarray, masked: np.ndarray, slots) -> np.ndarray:
    """Masked slots hold their canonical rest relative to their parent slot (world rotation = the parent's,
    after the parent's own fill). (T, S, 4), (T, S) bool -> (T, S, 4)"""
    out = np.array(slot_rotations, dtype=np.float64, copy=True)
    for s in range(slots.num_slots):
        p = int(slots.parents[s])
        m = masked[:, s]
        if p >= 0 and np.any(m):
            out[m, s] = out[m, p]
    return out


def temporal_fill(slot_rotations: np.ndarray, masked: np.ndarray, hips: int) -> np.ndarray:
    """Masked slots slerp between the nearest earlier and later frames where they are observed, in the
    heading-free canonical frame; one side only: that frame's rotation; never observed: left as given.
    (T, S, 4), (T, S) bool -> (T, S, 4)"""
    yaw = features.heading(slot_rotations[:, hips])
    q = features.remove_heading(slot_rotations, yaw)
    out = q.copy()
    t = q.shape[0]
    frames = np.arange(t)
    for s in range(q.shape[1]):
        m = masked[:, s]
        if not np.any(m):
            continue
        seen = np.flatnonzero(~m)
        if seen.size == 0:
            continue
        at = frames[m]
        k = np.searchsorted(seen, at)
        prev = seen[np.clip(k - 1, 0, seen.size - 1)]
        nxt = seen[np.clip(k, 0, seen.size - 1)]
        prev = np.where(k == 0, nxt, prev)
        nxt = np.where(k == seen.size, prev, nxt)
        span = np.maximum(nxt - prev, 1)
        w = np.clip((at - prev) / span, 0.0, 1.0)[:, None]
        out[at, s] = quat.slerp(q[prev, s], q[nxt, s], w)
    return features.add_heading(out, yaw)


def random_masks(t: int, maskable: np.ndarray, count: int, num_slots: int, seed) -> np.ndarray:
    """Per frame, ``count`` slots drawn without replacement from ``maskable``. -> (T, S) bool"""
    rng = np.random.default_rng(seed)
    order = np.argsort(rng.random((t, maskable.size)), axis=1)[:, :count]
    masked = np.zeros((t, num_slots), dtype=bool)
    masked[np.arange(t)[:, None], maskable[order]] = True
    return masked


def _hips_for(motion: Motion, src: CanonicalRig, tgt: CanonicalRig) -> np.ndarray:
    """The hips trajectory the copy baseline gives the target (ground-offset, leg-length scaled). (T, 3)"""
    world = motion.fk()
    hips = src.hips_positions(motion, world)
    ground = ground_offset(world[1], src.height)
    return scale_root_motion(hips - np.array([0.0, ground, 0.0]), src, tgt)


# --------------------------------------------------------------------------------------------------------
# P1

def p1_removed_joints(rig: CanonicalRig, drop_slot) -> list[int]:
    """Joints the poorer source loses: those filling a dropped slot, and unmapped joints hanging from one."""
    sk = rig.skeleton
    slots = rig.slots
    mapped = rig.mapping.joint_slots >= 0
    own = np.array([bool(drop_slot(slots, int(s))) if s >= 0 else False for s in rig.mapping.joint_slots])
    gone = sk.inherit(own, mapped, default=False)
    return [int(j) for j in np.flatnonzero(gone)]


def run_p1(clips: list[ClipRef], ctx: EvalContext, max_frames: int | None) -> dict:
    """Protocol P1 on each clip with fingers (at least 10 finger slots). See the module docstring."""
    slots = default_slots()
    mean_local = ctx.retargeter.session.info.mean_local_array()
    if mean_local is None:
        mean_local = quat.identity((slots.num_slots,))
    rows: list[dict] = []
    skipped: list[str] = []
    for ref in clips:
        t0 = time.perf_counter()
        try:
            full = prepare_clip(ref.load(), ctx.fps, max_frames)
        except MomaError as exc:
            skipped.append(f"{ref.key}: {exc}")
            continue
        character = _own_rig_character(ref, full, ctx)
        rig = canonical_rig(full.skeleton, motion=full)
        fingers = sum(1 for s in np.flatnonzero(rig.present) if _finger_slot(slots, int(s)))
        if fingers < 10:
            skipped.append(f"{ref.key}: {fingers} finger slots (P1 needs a clip rich in joints, at least 10)")
            continue
        for variant, drop in P1_VARIANTS.items():
            removed = p1_removed_joints(rig, drop)
            kept = [j for j in range(full.skeleton.num_joints) if j not in set(removed)]
            poor = remove_joints(full, [full.skeleton.names[j] for j in removed])
            # The poorer rig keeps the slots its joints had: P1 measures the filling, not the name mapper.
            oracle = SlotMapping(poor.skeleton, slots, rig.mapping.joint_slots[kept].copy(),
                                 ("oracle: the full rig's slot",) * len(kept))
            poor_rig = canonical_rig(poor.skeleton, oracle, motion=poor)
            outputs = {
                "Copy (missing at rest)": retarget_copy(poor, character, source_rig=poor_rig, target_rig=rig),
                "Nearest-parent fill": rig.to_motion(
                    nearest_parent_fill(poor_rig.slot_rotations(poor), poor_rig.present, slots),
                    _hips_for(poor, poor_rig, rig), full.fps, full.name),
                "Mean-pose fill": rig.to_motion(
                    mean_pose_fill(poor_rig.slot_rotations(poor),
                                   np.broadcast_to(~poor_rig.present, (poor.num_frames, slots.num_slots)),
                                   slots, mean_local),
                    _hips_for(poor, poor_rig, rig), full.fps, full.name),
                "MoMa's input (heuristic fill)": rig.to_motion(
                    model_input_fill(poor_rig.slot_rotations(poor),
                                     np.broadcast_to(~poor_rig.present, (poor.num_frames, slots.num_slots)),
                                     slots, mean_local, slots.index("hips")),
                    _hips_for(poor, poor_rig, rig), full.fps, full.name),
                "MoMa": ctx.retargeter.retarget(poor, character, optimize=False, method="moma",
                                                source_mapping=oracle).motion,
                # The other inference choice: every slot from the network, observed ones included.
                "MoMa (network output)": ctx.retargeter.retarget(poor, character, optimize=False, method="moma",
                                                                 source_mapping=oracle, keep_observed=False).motion,
            }
            truth = _positions(full)
            for method, out in outputs.items():
                p = _positions(out)
                rows.append({"clip": ref.key, "variant": variant, "method": method,
                             "frames": full.num_frames, "joints_removed": len(removed),
                             "slots_removed": int(rig.present.sum() - poor_rig.present.sum()),
                             "mse": _mse(p, truth, rig.height),
                             "mse_removed": _mse(p, truth, rig.height, joints=removed),
                             "jitter": _finite(metrics.jitter(p, truth, fps=full.fps))})
        ctx.say(f"p1: {ref.key}: {full.num_frames} frames, {time.perf_counter() - t0:.1f} s")
    return {"rows": rows, "skipped": skipped, "variants": {k: v.__doc__ for k, v in P1_VARIANTS.items()}}


# --------------------------------------------------------------------------------------------------------
# P2

def run_p2(clips: list[ClipRef], ctx: EvalContext, max_frames: int | None,
           counts: tuple[int, ...] = MASK_COUNTS) -> dict:
    """Protocol P2 (Table 4): masked reconstruction on each clip's own rig, at the model's frame rate, in two
    forms: ``per-frame`` (k slots drawn at random in every frame: mocap cleanup) and ``whole-clip`` (k slots
    absent for the whole clip: a poorer skeleton, where interpolation over time cannot help)."""
    from ..runtime.network import predict_slot_rotations

    slots = default_slots()
    hips = slots.index("hips")
    session = ctx.retargeter.session
    mean_local = session.info.mean_local_array()
    if mean_local is None:  # a contract-1 model has none; the mean-pose row then shows the rest pose
        mean_local = quat.identity((slots.num_slots,))
    rows: list[dict] = []
    skipped: list[str] = []
    for ref in clips:
        t0 = time.perf_counter()
        try:
            clip = prepare_clip(ref.load(), ctx.fps, max_frames)
            rig = canonical_rig(clip.skeleton, motion=clip)
        except MomaError as exc:
            skipped.append(f"{ref.key}: {exc}")
            continue
        if clip.num_frames < 4:
            skipped.append(f"{ref.key}: {clip.num_frames} frames")
            continue
        rot = rig.slot_rotations(clip)
        hips_pos = rig.hips_positions(clip)
        truth = _positions(rig.to_motion(rot, hips_pos, clip.fps))
        static = features.target_static(rig)
        maskable = np.flatnonzero(rig.present & (np.arange(slots.num_slots) != hips))
        for form in P2_FORMS:
            for k in counts:
                if maskable.size <= k:
                    skipped.append(f"{ref.key}: {maskable.size} maskable slots, cannot mask {k}")
                    continue
                seed = [ctx.seed, k, zlib.crc32(ref.key.encode())] + ([] if form == "per-frame" else [1])
                if form == "per-frame":
                    masked = random_masks(clip.num_frames, maskable, k, slots.num_slots, seed)
                else:
                    drop = np.random.default_rng(seed).choice(maskable, size=k, replace=False)
                    masked = np.zeros((clip.num_frames, slots.num_slots), dtype=bool)
                    masked[:, drop] = True
                observed = rig.present[None] & ~masked
                net_observed = observed if form == "per-frame" else observed[0]
                net = predict_slot_rotations(session, rot, net_observed, static, keep_observed=False,
                                             batch_size=ctx.batch_size)
                fills = {"Rest-pose fill": rest_pose_fill(rot, masked, slots),
                         "Mean-pose fill": mean_pose_fill(rot, masked, slots, mean_local),
                         "Nearest-parent fill": _per_frame_nearest_parent(rot, observed, slots)}
                if form == "per-frame":
                    fills["Temporal interpolation"] = temporal_fill(rot, masked, hips)
                fills["MoMa's input (heuristic fill)"] = model_input_fill(rot, masked, slots, mean_local, hips)
                fills["MoMa (keep observed)"] = np.where(observed[..., None], rot, net)
                fills["MoMa (network output)"] = net
                for method, r in fills.items():
                    p = _positions(rig.to_motion(r, hips_pos, clip.fps))
                    rows.append({"clip": ref.key, "form": form, "masked": k, "method": method,
                                 "frames": clip.num_frames, "maskable": int(maskable.size),
                                 "mse": _mse(p, truth, rig.height)})
        ctx.say(f"p2: {ref.key}: {clip.num_frames} frames, {time.perf_counter() - t0:.1f} s")
    return {"rows": rows, "skipped": skipped, "counts": list(counts), "seed": ctx.seed, "forms": list(P2_FORMS)}


P2_FORMS = ("per-frame", "whole-clip")


def _per_frame_nearest_parent(slot_rotations: np.ndarray, observed: np.ndarray, slots) -> np.ndarray:
    """:func:`nearest_parent_fill` frame by frame (each frame its own observed set). (T, S, 4), (T, S) bool"""
    if np.all(observed == observed[:1]):
        return nearest_parent_fill(slot_rotations, observed[0], slots)
    out = np.array(slot_rotations, dtype=np.float64, copy=True)
    # Frames sharing an observed set are filled together.
    keys, inverse = np.unique(observed, axis=0, return_inverse=True)
    for i, key in enumerate(keys):
        frames = np.flatnonzero(inverse.ravel() == i)
        out[frames] = nearest_parent_fill(slot_rotations[frames], key, slots)
    return out


# --------------------------------------------------------------------------------------------------------
# P3

def _row_metrics(out: Motion, reference: Motion, rig: CanonicalRig, fie_frames: np.ndarray, feet) -> dict:
    """Table 1 columns of one motion. MSE and jitter are over the joints that fill a slot (the root kept for
    the alignment): helpers (IK targets, weapon sockets) follow their parent in a retargeted clip, but move
    on their own in a clip on its own rig, and would measure the helpers, not the body."""
    p, r = _positions(out), _positions(reference)
    body = np.flatnonzero(rig.mapping.joint_slots >= 0)
    body = np.union1d([0], body)
    p, r = p[:, body], r[:, body]
    mse = _mse(p, r, rig.height)
    fie = float(np.mean(fie_frames))
    return {"mse": mse, "fie": fie, "sce": metrics.sce(mse, fie),
            "jitter": _finite(metrics.jitter(p, r, fps=out.fps)) if out.num_frames >= 4 else None,
            "foot_skate": metrics.foot_skate(_positions(out), height=rig.height, feet=feet, fps=out.fps)}


def run_p3(clips: list[ClipRef], characters: list[CharacterRef], ctx: EvalContext, max_frames: int | None,
           lam: float = 0.7, focus: tuple[str, str] | None = None) -> dict:
    """Protocol P3: every clip onto every skinned character; five rows per pair (see ROWS).

    ``focus`` (source key, target key) is the pair the lambda sweep, the collision plot and the contact
    sheet use; when it is not among the pairs, the cross-character pair with the highest FIE of MoMa."""
    from ..runtime.collision import frame_collisions, optimize_collisions

    slots = default_slots()
    pairs: list[dict] = []
    skipped: list[str] = []
    frames_log: list[dict] = []  # per optimizer run: collisions and ms per frame (Table 5)
    keep: dict = {}  # motions of the pair the lambda sweep and the pictures use
    targets = []
    for cref in characters:
        try:
            ch = ctx.character(cref)
        except MomaError as exc:
            skipped.append(f"{cref.key}: {exc}")
            continue
        if not ch.has_mesh:
            skipped.append(f"{cref.key}: no mesh (P3 needs a skinned character)")
            continue
        targets.append((cref, ch, canonical_rig(ch.skeleton)))
    for ref in clips:
        try:
            src = prepare_clip(ref.load(), ctx.fps, max_frames)
            src_rig = canonical_rig(src.skeleton, motion=src)
        except MomaError as exc:
            skipped.append(f"{ref.key}: {exc}")
            continue
        for cref, ch, rig in targets:
            t0 = time.perf_counter()
            cm = ctx.collision_model(ch, rig)
            var = variable_joints(rig)
            feet = feet_joints(rig)
            self_pair = same_rig(src.skeleton, ch.skeleton)
            try:
                copy = ctx.retargeter.retarget(src, ch, optimize=False, method="copy").motion
                res = ctx.retargeter.retarget(src, ch, optimize=False, method="moma")
            except MomaError as exc:
                skipped.append(f"{ref.key} -> {cref.key}: {exc}")
                continue
            moma = res.motion
            reference = src if self_pair else copy
            counts, fies = {}, {}
            for name, m in (("Copy", copy), ("MoMa (no opt)", moma)):
                counts[name], fies[name] = frame_collisions(cm, ch, m)
            outs = {"Copy": copy, "MoMa (no opt)": moma}
            timing = {}
            for name, base, method in (("Copy + face opt", copy, "face"), ("MoMa + face opt", moma, "face"),
                                       ("MoMa + vertex opt", moma, "vertex")):
                t = time.perf_counter()
                out, rep = optimize_collisions(base, ch, model=cm, lam=lam, method=method, variable_joints=var,
                                               measure=False)
                seconds = time.perf_counter() - t
                outs[name] = out
                counts[name], fies[name] = frame_collisions(cm, ch, out)
                before = counts["Copy" if base is copy else "MoMa (no opt)"]
                timing[name] = {"seconds": seconds, "ms_per_frame": float(np.mean(rep.ms_per_frame)),
                                "collisions_before": float(np.mean(before)),
                                "collisions_after": float(np.mean(counts[name])),
                                "iterations": float(np.mean(rep.iterations))}
                frames_log.append({"pair": f"{ref.key} -> {cref.key}", "target": cref.key, "row": name,
                                   "method": method, "faces": ch.num_faces,
                                   "collisions": before.tolist(), "ms": rep.ms_per_frame.tolist()})
            rows = {name: _row_metrics(outs[name], reference, rig, fies[name], feet) for name in ROWS}
            pair = {"source": ref.key, "target": cref.key, "frames": src.num_frames,
                    "class": classify_pair(slots, src_rig.present, rig.present),
                    "difference": pair_difference(slots, src_rig.present, rig.present),
                    "self": self_pair, "reference": "the clip itself" if self_pair else "copy retargeted",
                    "faces": ch.num_faces, "rows": rows, "optimizer": timing,
                    "collisions_per_frame": {k: float(np.mean(v)) for k, v in counts.items()},
                    "network_seconds": res.report["seconds"].get("network"),
                    "seconds": time.perf_counter() - t0}
            pairs.append(pair)
            fie_moma = rows["MoMa (no opt)"]["fie"]
            is_focus = focus is not None and (ref.key, cref.key) == tuple(focus)
            if is_focus or (not keep.get("focus") and not self_pair and (not keep or fie_moma > keep["fie"])):
                keep = {"fie": fie_moma, "pair": pair, "source": src, "character": ch, "rig": rig, "focus": is_focus,
                        "reference": reference, "moma": moma, "outs": outs, "counts": counts}
            ctx.say(f"p3: {ref.key} -> {cref.key} ({pair['class']}): {src.num_frames} frames, "
                    f"{pair['seconds']:.1f} s")
    return {"pairs": pairs, "skipped": skipped, "lambda": lam, "frames_log": frames_log,
            "classes": {c: [f"{p['source']} -> {p['target']}" for p in pairs if p["class"] == c] for c in CLASSES},
            "_keep": keep}


def class_means(pairs: list[dict]) -> dict:
    """Per class and row, the mean of each metric over the class's pairs."""
    out = {}
    for c in CLASSES:
        ps = [p for p in pairs if p["class"] == c]
        if not ps:
            continue
        table = {}
        for row in ROWS:
            vals = {}
            for m in ("mse", "fie", "sce", "jitter", "foot_skate"):
                xs = [p["rows"][row][m] for p in ps if p["rows"][row][m] is not None]
                vals[m] = float(np.mean(xs)) if xs else None
            table[row] = vals
        out[c] = {"pairs": len(ps), "rows": table}
    return out


def optimizer_bins(frames_log: list[dict]) -> list[dict]:
    """Table 5: per method and collisions-per-frame bin, frames and mean milliseconds per frame."""
    out = []
    edges = list(COLLISION_BINS) + [np.inf]
    for method in ("face", "vertex"):
        runs = [r for r in frames_log if r["method"] == method]
        if not runs:
            continue
        c = np.concatenate([np.asarray(r["collisions"], dtype=float) for r in runs])
        ms = np.concatenate([np.asarray(r["ms"], dtype=float) for r in runs])
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = (c >= lo) & (c < hi)
            if not np.any(sel):
                continue
            label = f"{lo}" if hi == lo + 1 else (f"{lo}+" if not np.isfinite(hi) else f"{lo}-{int(hi) - 1}")
            out.append({"method": method, "collisions": label, "frames": int(sel.sum()),
                        "mean_collisions": float(c[sel].mean()), "ms_per_frame": float(ms[sel].mean())})
    return out


def optimizer_by_target(pairs: list[dict]) -> list[dict]:
    """Table 5, per target and optimizer row: faces, collisions per frame, seconds per clip, ms per frame."""
    out = []
    targets = sorted({p["target"] for p in pairs})
    for t in targets:
        ps = [p for p in pairs if p["target"] == t]
        for row in ROWS[2:]:
            xs = [p["optimizer"][row] for p in ps]
            out.append({"target": t, "row": row, "faces": ps[0]["faces"], "clips": len(ps),
                        "frames": float(np.mean([p["frames"] for p in ps])),
                        "collisions_before": float(np.mean([x["collisions_before"] for x in xs])),
                        "collisions_after": float(np.mean([x["collisions_after"] for x in xs])),
                        "seconds_per_clip": float(np.mean([x["seconds"] for x in xs])),
                        "ms_per_frame": float(np.mean([x["ms_per_frame"] for x in xs]))})
    return out


def run_lambda_sweep(keep: dict, ctx: EvalContext, lambdas, methods) -> dict:
    """The lambda trade-off on one pair: MSE (against the pair's reference) and FIE of MoMa + optimizer."""
    from ..runtime.collision import frame_collisions, optimize_collisions

    if not keep:
        return {}
    ch, rig, ref_motion = keep["character"], keep["rig"], keep["reference"]
    cm = ctx.collision_model(ch, rig)
    feet = feet_joints(rig)
    points = []
    base_fie = frame_collisions(cm, ch, keep["moma"])[1]
    base = _row_metrics(keep["moma"], ref_motion, rig, base_fie, feet)
    for method in methods:
        for lam in lambdas:
            t = time.perf_counter()
            out, _ = optimize_collisions(keep["moma"], ch, model=cm, lam=float(lam), method=method,
                                         variable_joints=variable_joints(rig), measure=False)
            seconds = time.perf_counter() - t
            counts, fie = frame_collisions(cm, ch, out)
            m = _row_metrics(out, ref_motion, rig, fie, feet)
            points.append({"method": method, "lambda": float(lam), "mse": m["mse"], "fie": m["fie"],
                           "sce": m["sce"], "collisions": float(np.mean(counts)), "seconds": seconds})
        ctx.say(f"lambda sweep ({method}): {len(lambdas)} values")
    return {"pair": f"{keep['pair']['source']} -> {keep['pair']['target']}", "no_opt": base, "points": points,
            "written_down": bool(keep.get("focus"))}


# --------------------------------------------------------------------------------------------------------
# P4

def find_checkpoint(model_path: Path, checkpoint: Path | None) -> Path | None:
    """The torch checkpoint of a model: given, else ``<model>.pt``, ``best.pt`` or ``checkpoint.pt`` beside it."""
    if checkpoint is not None:
        return Path(checkpoint)
    for c in (model_path.with_suffix(".pt"), model_path.parent / "best.pt", model_path.parent / "checkpoint.pt"):
        if c.is_file():
            return c
    return None


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(max(1, repeats)):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def run_p4(clip: ClipRef, target: CharacterRef | None, ctx: EvalContext, frames: int, repeats: int,
           checkpoint: Path | None = None, e2e_frames: int | None = None) -> dict:
    """Protocol P4: network frames per second (pipeline and raw batches, onnxruntime and torch eager) and
    end-to-end seconds per clip.

    The clip's frames are repeated up to ``frames`` frames so the timing covers many windows.
    """
    from ..runtime.network import predict_slot_rotations

    session = ctx.retargeter.session
    slots = session.info.slots
    hips = slots.index("hips")
    motion = prepare_clip(clip.load(), session.fps, None)
    rig = canonical_rig(motion.skeleton, motion=motion)
    rot = rig.slot_rotations(motion)
    rot = rot[np.arange(frames) % rot.shape[0]]
    static = features.target_static(rig)
    out: dict = {"clip": clip.key, "frames": frames, "window": session.window, "batch_size": ctx.batch_size,
                 "threads": session.threads, "load_average": list(os.getloadavg())}
    predict_slot_rotations(session, rot[: session.window * 2], rig.present, static, batch_size=ctx.batch_size)
    t = _median_time(lambda: predict_slot_rotations(session, rot, rig.present, static,
                                                    batch_size=ctx.batch_size), repeats)
    out["pipeline_fps"] = frames / t
    # Raw model: the very batches the pipeline feeds, through onnxruntime and through torch.
    net_rot, mask, _ = features.network_input(rot, rig.present, hips)
    plan = features.WindowPlan.for_clip(frames, session.window)
    idx = plan.starts[:, None] + np.arange(plan.length)[None]
    batches = []
    for first in range(0, len(plan.starts), ctx.batch_size):
        sl = idx[first:first + ctx.batch_size]
        batches.append((np.ascontiguousarray(net_rot[sl]), np.ascontiguousarray(mask[sl]),
                        np.ascontiguousarray(np.broadcast_to(static, (sl.shape[0],) + static.shape))))
    out["windows"] = int(len(plan.starts))

    def ort_speed(sess) -> tuple[float, np.ndarray]:
        first = sess.run(*batches[0])
        return frames / _median_time(lambda: [sess.run(*b) for b in batches], repeats), first

    out["onnxruntime_fps"], ort_first = ort_speed(session)
    # One thread as well: on a shared CPU, multi-threaded timings swing with the neighbours' load.
    single = session if session.threads == 1 else ModelSession(session.path, threads=1)
    out["onnxruntime_fps_1thread"] = ort_speed(single)[0]
    ckpt = find_checkpoint(session.path, checkpoint)
    out["torch"] = _torch_speed(batches, ort_first, frames, repeats, ckpt, str(session.path), session.threads)
    if out["torch"].get("fps"):
        out["onnxruntime_over_torch"] = out["onnxruntime_fps"] / out["torch"]["fps"]
    if target is not None:
        out["end_to_end"] = _end_to_end(clip, target, ctx, e2e_frames)
    return out


def _torch_speed(batches, ort_first, frames: int, repeats: int, checkpoint: Path | None,
                 model_path: str, threads: int | None = None) -> dict:
    """Torch eager on the same weights and batches, when torch and the checkpoint are there.

    The eval never imports torch itself (tests/test_torch_free.py): ``moma_rt.export.speed``, in the one
    package that does, runs the checkpoint, imported here lazily, with the onnxruntime session's threads.
    """
    import importlib.util

    if importlib.util.find_spec("torch") is None:
        return {"skipped": "torch is not installed"}
    if checkpoint is None or not checkpoint.is_file():
        return {"skipped": f"no checkpoint beside {model_path} (give --checkpoint)"}
    from ..export.speed import eager_runner

    try:
        run_one = eager_runner(checkpoint, threads)
    except Exception as exc:  # torch raises its own types for unreadable files
        return {"skipped": f"cannot load {checkpoint}: {str(exc).splitlines()[0][:200]}"}
    first = run_one(*batches[0])
    diff = float(np.abs(first - ort_first).max())
    if not diff <= 1e-3:
        return {"skipped": f"{checkpoint} is not the model's weights (max |difference| {diff:.3g})",
                "checkpoint": str(checkpoint)}

    def run():
        for b in batches:
            run_one(*b)

    seconds = _median_time(run, repeats)
    return {"fps": frames / seconds, "checkpoint": str(checkpoint), "max_abs_difference": diff,
            "threads": threads}


def _end_to_end(clip: ClipRef, target: CharacterRef, ctx: EvalContext, max_frames: int | None) -> dict:
    """One Retargeter call from a clip to the character file, optimizer on: seconds and their breakdown."""
    motion = prepare_clip(clip.load(), ctx.fps, max_frames)
    t = time.perf_counter()
    res = ctx.retargeter.retarget(motion, target.path, optimize=True)
    seconds = time.perf_counter() - t
    return {"source": clip.key, "target": target.key, "frames": motion.num_frames, "seconds": seconds,
            "seconds_per_frame": seconds / max(motion.num_frames, 1), "stages": res.report["seconds"]}


# --------------------------------------------------------------------------------------------------------
# Everything

@dataclass
class EvalPlan:
    """Which clips and characters each protocol uses, and how much of each clip (see selection.py)."""

    p1_clips: list[ClipRef]
    p2_clips: list[ClipRef]
    p3_clips: list[ClipRef]
    p3_characters: list[CharacterRef]
    p1_frames: int | None
    p2_frames: int | None
    p3_frames: int | None
    lambdas: list[float]
    lambda_methods: list[str]
    speed_frames: int
    speed_repeats: int
    focus_pair: tuple[str, str] | None = None

    def describe(self) -> dict:
        return {"p1_clips": [c.key for c in self.p1_clips], "p2_clips": [c.key for c in self.p2_clips],
                "p3_clips": [c.key for c in self.p3_clips], "p3_characters": [c.key for c in self.p3_characters],
                "p1_frames": self.p1_frames, "p2_frames": self.p2_frames, "p3_frames": self.p3_frames,
                "lambdas": list(self.lambdas), "lambda_methods": list(self.lambda_methods),
                "focus_pair": list(self.focus_pair) if self.focus_pair else None,
                "speed_frames": self.speed_frames, "speed_repeats": self.speed_repeats}


def run_all(plan: EvalPlan, ctx: EvalContext, protocols=("p1", "p2", "p3", "p4"),
            checkpoint: Path | None = None) -> dict:
    """Run the chosen protocols; returns the results dict (JSON-ready, except the ``_keep`` entry of P3)."""
    results: dict = {"load_average_start": list(os.getloadavg())}
    warnings.simplefilter("ignore", UserWarning)
    t0 = time.perf_counter()
    session = ctx.retargeter.session
    results["model"] = {"path": str(session.path), "window": session.window, "fps": session.fps,
                        "attention": session.info.attention, "keep_observed": session.info.keep_observed,
                        "steps": (session.info.training or {}).get("steps")}
    if "p1" in protocols:
        results["p1"] = run_p1(plan.p1_clips, ctx, plan.p1_frames)
    if "p2" in protocols:
        results["p2"] = run_p2(plan.p2_clips, ctx, plan.p2_frames)
    if "p3" in protocols:
        p3 = run_p3(plan.p3_clips, plan.p3_characters, ctx, plan.p3_frames, focus=plan.focus_pair)
        p3["class_means"] = class_means(p3["pairs"])
        p3["table5_by_target"] = optimizer_by_target(p3["pairs"])
        p3["table5_bins"] = optimizer_bins(p3["frames_log"])
        p3["lambda_sweep"] = run_lambda_sweep(p3["_keep"], ctx, plan.lambdas, plan.lambda_methods)
        results["p3"] = p3
    if "p4" in protocols:
        if not plan.p3_clips and not plan.p2_clips:
            raise MomaError("the speed protocol needs a clip")
        clip = (plan.p3_clips or plan.p2_clips)[0]
        target = plan.p3_characters[0] if plan.p3_characters else None
        results["p4"] = run_p4(clip, target, ctx, plan.speed_frames, plan.speed_repeats, checkpoint,
                               plan.p3_frames)
    results["seconds"] = time.perf_counter() - t0
    results["load_average_end"] = list(os.getloadavg())
    return results
