"""Protocol P3, shape-aware (the paper's Tables 1, 2 and 5): every source onto every skinned target, five
rows (copy and MoMa, with and without the optimizers), split by pair class; the optimizer's time against
collisions per frame; the lambda trade-off on one pair. Definitions: docs/evaluation.md."""

from __future__ import annotations

import time

import numpy as np

from ..baseline import same_rig
from ..canonical import CanonicalRig, canonical_rig
from ..errors import MomaError
from ..motion import Motion
from ..runtime import metrics
from ..runtime.retargeter import source_anchor, variable_joints
from ..slots import default_slots
from .context import EvalContext, feet_joints, finite_or_none, joint_positions, position_mse, prepare_clip
from .selection import CLASSES, CharacterRef, ClipRef, classify_pair, pair_difference


ROWS = ("Copy", "MoMa (no opt)", "Copy + face opt", "MoMa + face opt", "MoMa + vertex opt")
# Collisions-per-frame bins of Table 5 (lower edges).
COLLISION_BINS = (0, 1, 10, 50, 200)


def _row_metrics(out: Motion, reference: Motion, rig: CanonicalRig, fie_frames: np.ndarray, feet,
                 anchor=None) -> dict:
    """Table 1 columns of one motion. MSE and jitter are over the joints that fill a slot: helpers (IK
    targets, weapon sockets) follow their parent in a retargeted clip, but move on their own in a clip on its
    own rig, and would measure the helpers, not the body. The MSE is aligned on the hips joint, not on joint
    0: a rig's root can be a ground control (the Wizard's ``Root``) that its own clips keep still while the
    Retargeter moves it with the hips. Jitter keeps the root among its joints (stop 15's definition).
    ``mse_source``: the MSE against the source clip that the optimizer's source budget holds (``anchor``,
    :func:`~moma_rt.runtime.retargeter.source_anchor`; stop 33)."""
    p, r = joint_positions(out), joint_positions(reference)
    mse_source = None if anchor is None else anchor.mse(p)
    slot_joints = np.flatnonzero(rig.mapping.joint_slots >= 0)
    hips = rig.mapping.joint_for("hips")
    aligned = np.concatenate([[hips], slot_joints[slot_joints != hips]])
    mse = position_mse(p[:, aligned], r[:, aligned], rig.height)
    body = np.union1d([0], slot_joints)
    p, r = p[:, body], r[:, body]
    fie = float(np.mean(fie_frames))
    return {"mse": mse, "mse_source": mse_source, "fie": fie, "sce": metrics.sce(mse, fie),
            "jitter": finite_or_none(metrics.jitter(p, r, fps=out.fps)) if out.num_frames >= 4 else None,
            "foot_skate": metrics.foot_skate(joint_positions(out), height=rig.height, feet=feet, fps=out.fps)}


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
            # The optimizer's source budget, as the Retargeter gives it (the copy and MoMa keep the source's frames).
            anchor = source_anchor(src, src_rig, rig) if moma.num_frames == src.num_frames else None
            counts, fies = {}, {}
            for name, m in (("Copy", copy), ("MoMa (no opt)", moma)):
                counts[name], fies[name] = frame_collisions(cm, ch, m)
            outs = {"Copy": copy, "MoMa (no opt)": moma}
            timing = {}
            for name, base, method in (("Copy + face opt", copy, "face"), ("MoMa + face opt", moma, "face"),
                                       ("MoMa + vertex opt", moma, "vertex")):
                t = time.perf_counter()
                out, rep = optimize_collisions(base, ch, model=cm, lam=lam, method=method, variable_joints=var,
                                               foot_joints=feet, measure=False, source=anchor)
                seconds = time.perf_counter() - t
                outs[name] = out
                counts[name], fies[name] = frame_collisions(cm, ch, out)
                before = counts["Copy" if base is copy else "MoMa (no opt)"]
                timing[name] = {"seconds": seconds, "ms_per_frame": float(np.mean(rep.ms_per_frame)),
                                "collisions_before": float(np.mean(before)),
                                "collisions_after": float(np.mean(counts[name])),
                                "iterations": float(np.mean(rep.iterations)),
                                "units_tried": [float(u) for u, _, _ in rep.ladder],
                                "unit": float(rep.settings.penalty_scale), "source_capped": rep.source_capped}
                frames_log.append({"pair": f"{ref.key} -> {cref.key}", "target": cref.key, "row": name,
                                   "method": method, "faces": ch.num_faces,
                                   "collisions": before.tolist(), "ms": rep.ms_per_frame.tolist()})
            rows = {name: _row_metrics(outs[name], reference, rig, fies[name], feet, anchor) for name in ROWS}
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
            for m in ("mse", "mse_source", "fie", "sce", "jitter", "foot_skate"):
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
                                         variable_joints=variable_joints(rig), foot_joints=feet, measure=False)
            seconds = time.perf_counter() - t
            counts, fie = frame_collisions(cm, ch, out)
            m = _row_metrics(out, ref_motion, rig, fie, feet)
            points.append({"method": method, "lambda": float(lam), "mse": m["mse"], "fie": m["fie"],
                           "sce": m["sce"], "collisions": float(np.mean(counts)), "seconds": seconds})
        ctx.say(f"lambda sweep ({method}): {len(lambdas)} values")
    return {"pair": f"{keep['pair']['source']} -> {keep['pair']['target']}", "no_opt": base, "points": points,
            "written_down": bool(keep.get("focus"))}
