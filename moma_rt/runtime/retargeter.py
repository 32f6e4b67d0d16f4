"""``moma_rt.Retargeter``: source clip and target character in, retargeted clip and a report out.

    >>> from moma_rt import Retargeter
    >>> result = Retargeter().retarget("walk.bvh", "hero.glb")
    >>> result.save("hero_walk.glb")

Stages, each timed in the report: read, map and canonicalise both rigs, the network (or the copy
baseline), the root trajectory, back onto the target rig, and for skinned targets the collision optimizer.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..baseline import floor_shift, ground_offset, retarget_copy, same_rig, scale_root_motion, shifted
from ..canonical import CanonicalRig, canonical_rig, frame_turns, paired_rig
from ..character import Character
from ..errors import MappingError, ModelError, MomaError
from ..features import target_static
from ..io import load_character, load_motion, save_motion
from ..motion import Motion, interpolate_frames
from ..slots import SlotMapping, map_skeleton
from .session import ModelSession

METHODS = ("moma", "copy")
# The shape stage needs the body to be there: without these slots a target is not a character to fix.
KEY_SLOTS = ("hips", "upper_leg_l", "upper_leg_r")
TO_MOTION_BLOCK = 1024  # frames per block when the result is put back on the target rig


@dataclass
class RetargetResult:
    """A retargeted clip on the target character, and what happened on the way."""

    motion: Motion
    character: Character
    report: dict = field(default_factory=dict)

    def save(self, path: str | Path) -> Path:
        """Write as BVH, GLB (the clip baked onto the target character), FBX (that GLB through Blender) or NPZ,
        by extension; atomic."""
        return save_motion(self.motion, path, character=self.character)


def _mapping(skeleton, mapping, character: Character | None = None) -> SlotMapping | None:
    if mapping is None or isinstance(mapping, SlotMapping):
        return mapping
    return map_skeleton(skeleton, overrides=mapping, deform_joints=character if character is not None and
                        character.has_mesh else None)


def joint_groups(rig: CanonicalRig) -> np.ndarray:
    """Body-part id per joint for the collision stage: the slot group of the joint or its nearest mapped
    ancestor (so a finger's unmapped tip joins its hand). (J,) int"""
    sk = rig.skeleton
    names = sorted(set(rig.slots.groups))
    gid = {g: i for i, g in enumerate(names)}
    own = np.array([gid[rig.slots.groups[s]] if s >= 0 else -1 for s in rig.follow_slot], dtype=np.int64)
    return sk.inherit(own, own >= 0, default=gid["torso"])


def variable_joints(rig: CanonicalRig) -> np.ndarray:
    """Joints the optimizer may turn: mapped body joints that move something (not the hips, not fingers)."""
    sk = rig.skeleton
    out = []
    for j in range(sk.num_joints):
        s = rig.mapping.joint_slots[j]
        if s < 0 or rig.slots.kinds[s] != "body" or rig.slots.names[s] == "hips" or not sk.children[j]:
            continue
        out.append(j)
    return np.array(out, dtype=np.int64)


def foot_joints(rig: CanonicalRig) -> np.ndarray:
    """The feet whose ground contacts the optimizer keeps and foot skate is measured on: each side's toe if
    the rig has one, else its foot, found by slot (so a rig named node6 / node10 has feet too). (k,)"""
    out = []
    for side in ("l", "r"):
        for slot in (f"toe_{side}", f"foot_{side}"):
            j = rig.mapping.joint_for(slot)
            if j >= 0:
                out.append(j)
                break
    return np.asarray(out, dtype=np.int64)


def build_collision_model(character: Character, rig: CanonicalRig):
    """A character's collision model as the shape stage uses it: slot-group parts, and contacts of both the
    bind pose and the canonical T-pose never penalised."""
    from .collision import CollisionModel

    return CollisionModel(character, joint_groups=joint_groups(rig),
                          rest_pose=[None, (rig.canonical_rest, rig.canonical_positions)])


class Retargeter:
    """Retargets clips onto characters with the MoMa network (or the copy baseline) on onnxruntime.

    Args:
        model: an exported .onnx file; None loads the bundled default model. The model is loaded on the
            first ``method="moma"`` call, so copy-only use needs none.
        threads: onnxruntime intra-op threads (default: the cores this process may use).
        batch_size: windows per onnxruntime call.
        mirror: test-time mirroring: every window also goes through the network mirrored left/right and
            the two predictions are averaged (twice the network's work; docs/model.md).
    """

    def __init__(self, model: str | Path | None = None, threads: int | None = None, batch_size: int = 8,
                 mirror: bool = False):
        self._model_path = model
        self.threads = threads
        self.batch_size = batch_size
        self.mirror = bool(mirror)
        self._session: ModelSession | None = None
        self._collision_models: dict = {}
        self._target_file: tuple | None = None  # ((path, mtime, size), Character) of the last target file
        self._target_rig: tuple | None = None  # (Character, CanonicalRig) of the last target
        self._paired_target: tuple | None = None  # (target rig, source slots, paired rig) of the last pair

    @property
    def session(self) -> ModelSession:
        if self._session is None:
            self._session = ModelSession(self._model_path, self.threads)
        return self._session

    def retarget(self, source: Motion | str | Path, target: Character | str | Path, *, optimize: bool = True,
                 lam: float = 0.7, method: str = "moma", mapping=None, source_mapping=None,
                 clip: str | int | None = None, keep_observed: bool | None = None, mirror: bool | None = None,
                 optimizer_options: dict | None = None) -> RetargetResult:
        """Retarget ``source`` onto ``target``.

        Args:
            source: a Motion, or a path to BVH / glTF / GLB (``clip`` picks the animation) / NPZ / DeepMimic.
            target: a Character, or a path to a skinned glTF/GLB (or a BVH skeleton: no shape stage).
            optimize: run the collision optimizer when the target has a mesh.
            lam: the optimizer's collision weight λ in (0, 1); 0.7 is the paper's best.
            method: "moma" (the network) or "copy" (copy-rotation baseline).
            mapping: the target's slot mapping override: a JSON/TOML file, a dict or a SlotMapping.
            source_mapping: the same for the source.
            keep_observed: observed slots keep their source rotation (default: what the model says).
            mirror: test-time mirroring for this call (default: the Retargeter's ``mirror``).
            optimizer_options: extra keyword arguments for ``optimize_collisions`` (``OptimizerSettings``
                fields, or collision-model options); λ is ``lam``, not one of them.
        """
        if method not in METHODS:
            raise MomaError(f"method must be one of {METHODS}, got {method!r}")
        options = dict(optimizer_options or {})
        if optimize:
            from .collision import OptimizerSettings

            if "lam" in options:
                raise MomaError("optimizer_options must not set lam; pass lam= to retarget")
            names = set(OptimizerSettings.__dataclass_fields__)
            settings = OptimizerSettings.from_options(lam=lam, **{k: options.pop(k) for k in list(options) if k in names})
        times: dict[str, float] = {}
        t0 = time.perf_counter()
        motion = source if isinstance(source, Motion) else load_motion(source, clip=clip)
        character = target if isinstance(target, Character) else self._load_target(target)
        if motion.num_frames == 0:
            raise MomaError("the source clip has no frames", path=None if isinstance(source, Motion) else source)
        times["read"] = time.perf_counter() - t0

        t1 = time.perf_counter()
        src_map = _mapping(motion.skeleton, source_mapping)
        tgt_map = _mapping(character.skeleton, mapping, character)
        src_rig = canonical_rig(motion.skeleton, src_map, motion=motion)
        tgt_rig = self._rig_of_target(character, tgt_map)
        missing = [s for s in KEY_SLOTS if not tgt_rig.present[tgt_rig.slots.index(s)]]
        if missing:
            raise MappingError(f"target {character.name!r} has no joints for {missing}; give a mapping file",
                               path=character.source_path)
        times["map"] = time.perf_counter() - t1

        t2 = time.perf_counter()
        if method == "copy":
            out = retarget_copy(motion, character, source_rig=src_rig, target_rig=tgt_rig, plant=False)
            times["network"] = 0.0
        else:
            mirror = self.mirror if mirror is None else bool(mirror)
            out, net_times, keep = self._network(motion, src_rig, tgt_rig, keep_observed, mirror)
            times.update(net_times)
        # Leg-length scaling ignores ankle heights: stand the mesh on the floor (not for a clip on its own rig).
        shift = 0.0 if same_rig(motion.skeleton, character.skeleton) else floor_shift(out, character, tgt_rig.height)
        out = shifted(out, shift)
        times["retarget"] = time.perf_counter() - t2

        report: dict = {
            "method": method, "frames": motion.num_frames, "fps": motion.fps, "source": motion.name,
            "target": character.name,
            "source_mapping": _mapping_report(src_rig), "target_mapping": _mapping_report(tgt_rig),
            "source_rest": src_rig.reference_source, "leg_scale": tgt_rig.leg_length / src_rig.leg_length,
            "floor_shift": shift,
        }
        if method == "moma":
            report["model"] = str(self.session.path)
            report["keep_observed"] = keep
            report["mirror"] = mirror
        if optimize and character.has_mesh:
            t3 = time.perf_counter()
            anchor = source_anchor(motion, src_rig, tgt_rig) if out.num_frames == motion.num_frames else None
            out, creport = self._optimize(out, character, tgt_rig, settings, options, anchor)
            times["optimize"] = time.perf_counter() - t3
            report["optimizer"] = creport.summary()
            report["optimizer"]["lambda"] = creport.lam
        else:
            report["optimizer"] = None if not optimize else "skipped: the target has no mesh"
        times["total"] = time.perf_counter() - t0
        report["seconds"] = {k: round(v, 4) for k, v in times.items()}
        return RetargetResult(out, character, report)

    def _network(self, motion: Motion, src: CanonicalRig, tgt: CanonicalRig, keep_observed: bool | None,
                 mirror: bool):
        from .network import predict_slot_rotations

        session = self.session
        if session.info.slots.names != src.slots.names:
            raise ModelError(f"the model's slot set (version {session.info.slots.version}, "
                             f"{session.info.slots.num_slots} slots) differs from this moma-rt's "
                             f"(version {src.slots.version}); use a matching model", path=session.path)
        keep = session.info.keep_observed if keep_observed is None else bool(keep_observed)
        times = {}
        t = time.perf_counter()
        at_rate = motion.resample(session.fps)
        world = at_rate.fk()
        rotations = src.slot_rotations(at_rate, world)
        # Observed slots are served in frames paired with the target's, so a joint both rigs have keeps its
        # world rotation on the same character (canonical.paired_rig); the network's slots keep the target's
        # own frames. The network reads the source in the frames it was trained in, a full rig's: where the
        # source lacks the slot a frame aims at (a spine without spine1), turned into the target's.
        src_served = paired_rig(src, tgt.present, tgt.rest_pose_leaves) if keep else src
        tgt_paired = self._target_paired_with(tgt, src)
        tgt_served = tgt_paired if keep else tgt
        served = None if src_served is src else src_served.slot_rotations(at_rate, world)
        turns = None if tgt_paired is tgt else frame_turns(tgt_paired, tgt)
        times["features"] = time.perf_counter() - t
        t = time.perf_counter()
        pred = predict_slot_rotations(session, rotations, src.present, target_static(tgt),
                                      keep_observed=keep, batch_size=self.batch_size, mirror=mirror,
                                      served_rotations=served, input_turns=turns,
                                      target_rest=tgt_served.rest_slot_rotations)
        del rotations, served
        times["network"] = time.perf_counter() - t
        t = time.perf_counter()
        # A relabelled rate (a file's 1/30 s stored as 0.0333333) keeps the frames one to one.
        one_to_one = at_rate.num_frames == motion.num_frames and abs(at_rate.fps - motion.fps) < 1e-5 * motion.fps
        full_world = world if one_to_one else motion.fk()
        del world
        if not one_to_one:
            # Back to the source's frame times: slerp between the network's frames.
            src_times = np.arange(motion.num_frames) * (session.fps / motion.fps)
            pred = interpolate_frames(pred, np.minimum(src_times, pred.shape[0] - 1), rotations=True)
            if keep:
                # Observed slots are the source's own rotations at its own rate, not resampled twice.
                pred[:, src.present] = src_served.slot_rotations(motion, full_world)[:, src.present]
        hips = src.hips_positions(motion, full_world)
        ground = ground_offset(full_world[1], src.height)
        hips = scale_root_motion(hips - np.array([0.0, ground, 0.0]), src, tgt)
        del full_world
        out = _to_motion_in_blocks(tgt_served, pred, hips, motion.fps, motion.name)
        times["to_target"] = time.perf_counter() - t
        return out, times, keep

    def _load_target(self, path: str | Path) -> Character:
        """The target character, read once for a batch of clips onto the same unchanged file."""
        path = Path(path)
        try:
            st = path.stat()
            key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
        except OSError:
            return load_character(path)  # let the reader name the problem
        if self._target_file is None or self._target_file[0] != key:
            self._target_file = (key, load_character(path))
        return self._target_file[1]

    def _rig_of_target(self, character: Character, mapping: SlotMapping | None) -> CanonicalRig:
        """The target's canonical rig, built once per character when no mapping override is given."""
        if mapping is not None:
            return canonical_rig(character.skeleton, mapping)
        if self._target_rig is None or self._target_rig[0] is not character:
            deform = character if character.has_mesh else None  # skinned joints win over control chains
            self._target_rig = (character, canonical_rig(character.skeleton, deform_joints=deform))
        return self._target_rig[1]

    def _target_paired_with(self, tgt: CanonicalRig, src: CanonicalRig) -> CanonicalRig:
        """``paired_rig(tgt, ...)`` with the source rig, built once for a batch of clips from rigs with the same
        slots and leaves."""
        leaves = src.rest_pose_leaves
        key = src.present.tobytes() + (b"" if leaves is None else leaves.tobytes())
        if self._paired_target is None or self._paired_target[0] is not tgt or self._paired_target[1] != key:
            self._paired_target = (tgt, key, paired_rig(tgt, src.present, leaves))
        return self._paired_target[2]

    def collision_model(self, character: Character, rig: CanonicalRig):
        """The character's collision model, built once and reused for every clip onto it.

        Contacts of the bind pose and of the canonical T-pose are both never penalised: a sleeve resting on
        an A-posed body, a hand touching a thigh in the T-pose."""
        key = id(character)
        cached = self._collision_models.get(key)
        if cached is None or cached[0] is not character:
            cached = (character, build_collision_model(character, rig))
            self._collision_models = {key: cached}  # one target at a time is the common case
        return cached[1]

    def _optimize(self, motion: Motion, character: Character, rig: CanonicalRig, settings, options: dict,
                  anchor=None):
        from .collision import optimize_collisions

        kwargs = dict(settings=settings, variable_joints=variable_joints(rig), foot_joints=foot_joints(rig),
                      source=anchor)
        kwargs.update(options)
        if not any(k in kwargs for k in ("joint_groups", "rest_pose", "excluded_pairs", "model")):
            kwargs["model"] = self.collision_model(character, rig)
        return optimize_collisions(motion, character, **kwargs)


def source_anchor(source: Motion, source_rig: CanonicalRig, target_rig: CanonicalRig):
    """The source clip's joint positions on the target's joints of the same slot, relative to the hips, each
    side over its rig's height (the canonical T-pose's: one definition for a BVH without a mesh and a skinned
    target): what the optimizer's source budget measures against (``collision.budget``). None when fewer
    than three joints share a slot."""
    from .collision.budget import source_anchor as anchor_from_slots

    return anchor_from_slots(source.fk()[1], source_rig.mapping.joint_slots, source_rig.mapping.joint_for("hips"),
                             source_rig.height, target_rig.mapping.joint_slots, target_rig.mapping.joint_for("hips"),
                             target_rig.height)


def _to_motion_in_blocks(rig: CanonicalRig, slot_rotations: np.ndarray, hips: np.ndarray, fps: float, name: str,
                         block: int = TO_MOTION_BLOCK) -> Motion:
    """``rig.to_motion`` a block of frames at a time (it works frame by frame), so its temporaries stay the
    size of a block and not of the clip. (T, S, 4), (T, 3) -> Motion of T frames"""
    t = slot_rotations.shape[0]
    if t <= block:
        return rig.to_motion(slot_rotations, hips, fps, name)
    parts = [rig.to_motion(slot_rotations[a:a + block], hips[a:a + block], fps, name) for a in range(0, t, block)]
    rotations = np.concatenate([p.rotations for p in parts])
    root = np.concatenate([p.root_positions for p in parts])
    translations = None if parts[0].translations is None else np.concatenate([p.translations for p in parts])
    del parts
    return Motion(rig.skeleton, rotations, root, fps, translations, name)


def _mapping_report(rig: CanonicalRig) -> dict:
    m = rig.mapping
    return {"coverage": round(m.coverage, 4), "slots_filled": int(m.present.sum()),
            "joints": m.as_dict(), "left_out": [n for n, s in zip(m.skeleton.names, m.joint_slots) if s < 0]}
