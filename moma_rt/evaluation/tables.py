"""Markdown tables of ``moma-eval`` results (the dicts :mod:`protocols` returns).

Each function takes the results dict and returns Markdown text: a heading, a caption that says what the
numbers are measured against, and the table. :func:`all_tables` joins them in the paper's order.
"""

from __future__ import annotations

import numpy as np

from .protocols import MASK_COUNTS, ROWS
from .selection import CLASSES

MSE_CAPTION = ("MSE: root-aligned joint positions over the target's height, squared, mean over frames and "
               "joints, against the clip copy-retargeted onto the target (no paired ground truth exists across "
               "characters; the paper's Mixamo pairs were made by Mixamo's own copy-style retargeting), or, for "
               "a clip on its own character, against the clip itself. FIE: percent of faces in penalised "
               "self-collisions, per frame, mean over frames. SCE = MSE x FIE. Jitter: mean joint jerk over the "
               "reference's. Foot skate: mean horizontal toe speed in contact, heights per second. MSE vs source: "
               "against the source clip on the joints of the same slot, each side relative to its hips and over "
               "its rig's height (the measure the optimizer's source budget holds within +15%, issue 11).")


def fmt(x, digits: int = 4) -> str:
    """A number for a table: 4 significant digits, '-' for missing."""
    if x is None:
        return "-"
    x = float(x)
    if not np.isfinite(x):
        return str(x)
    if x == 0.0:
        return "0"
    if abs(x) < 1e-3 or abs(x) >= 1e5:
        return f"{x:.{digits - 1}e}"
    return f"{x:.{digits}g}"


def table(header: list[str], rows: list[list]) -> str:
    """A Markdown table; cells are formatted with :func:`fmt` unless they are strings."""
    cells = [[c if isinstance(c, str) else fmt(c) for c in r] for r in rows]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in cells]
    return "\n".join(lines)


def _mean(xs):
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


def p3_tables(results: dict) -> str:
    p3 = results.get("p3")
    if not p3:
        return ""
    out = []
    means = p3.get("class_means", {})
    for c in CLASSES:
        if c not in means:
            out.append(f"### Table 1/2, {c} pairs\n\nNo {c} pairs in this run.\n")
            continue
        m = means[c]
        rows = [[r, m["rows"][r]["mse"], m["rows"][r]["fie"], m["rows"][r]["sce"], m["rows"][r]["jitter"],
                 m["rows"][r]["foot_skate"], m["rows"][r].get("mse_source")] for r in ROWS]
        out.append(f"### Table 1/2, {c} pairs ({m['pairs']} pairs, lambda {p3['lambda']})\n\n"
                   + table(["Method", "MSE", "FIE %", "SCE", "Jitter", "Foot skate", "MSE vs source"], rows) + "\n")
    out.append("_" + MSE_CAPTION + "_\n")
    rows = []
    for p in p3["pairs"]:
        d = p["difference"]
        diff = "same slots" if p["class"] == "isomorphic" else \
            "; ".join(x for x in (
                f"source-only limbs: {', '.join(d['source_only_limbs'])}" if d["source_only_limbs"] else "",
                f"target-only limbs: {', '.join(d['target_only_limbs'])}" if d["target_only_limbs"] else "",
                f"{len(d['source_only_slots'])} source-only, {len(d['target_only_slots'])} target-only slots")
                if x)
        rows.append([p["source"], p["target"], p["class"], str(p["frames"]), diff])
    out.append("### Pairs and their classes\n\n" + table(["Source", "Target", "Class", "Frames", "Slot sets"], rows)
               + "\n")
    if p3.get("skipped"):
        out.append("Skipped: " + "; ".join(p3["skipped"]) + "\n")
    return "\n".join(out)


def p1_table(results: dict) -> str:
    p1 = results.get("p1")
    if not p1:
        return ""
    rows = []
    variants = list(dict.fromkeys(r["variant"] for r in p1["rows"]))
    methods = list(dict.fromkeys(r["method"] for r in p1["rows"]))
    for v in variants:
        for m in methods:
            rs = [r for r in p1["rows"] if r["variant"] == v and r["method"] == m]
            if not rs:
                continue
            rows.append([v, m, _mean([r["mse"] for r in rs]), _mean([r["mse_removed"] for r in rs]),
                         _mean([r["mse_bones"] for r in rs if "mse_bones" in r]),
                         _mean([r["jitter"] for r in rs]), str(rs[0]["joints_removed"])])
    clips = sorted({r["clip"] for r in p1["rows"]})
    text = (f"### P1, cross-skeleton with real ground truth ({len(clips)} clips)\n\n"
            + table(["Removed", "Method", "MSE", "MSE removed joints", "MSE removed bones", "Jitter",
                     "Joints removed"], rows)
            + "\n\n_The clip loses joints (" + "; ".join(f"{k}: {d}" for k, d in p1["variants"].items())
            + (") with an end site left under the joint each removed subtree hung from" if p1.get("end_sites") else ")")
            + ", is retargeted back onto its own full rig and compared with itself. MSE (root-aligned, over the rig's height, squared) over "
              "all joints, over the removed joints only, and over the removed bones (the removed joints and the kept "
              "joints hanging from one: a removed joint's rotation shows only at its bone's end, the neck's at the "
              "head). Clips: " + ", ".join(clips) + "._\n")
    if p1.get("skipped"):
        text += "\nSkipped: " + "; ".join(p1["skipped"]) + "\n"
    return text


def p2_table(results: dict) -> str:
    p2 = results.get("p2")
    if not p2:
        return ""
    counts = p2.get("counts", list(MASK_COUNTS))
    text = ""
    for form in p2.get("forms", ["per-frame"]):
        rows_of = [r for r in p2["rows"] if r.get("form", "per-frame") == form]
        methods = list(dict.fromkeys(r["method"] for r in rows_of))
        rows = []
        for m in methods:
            rows.append([m] + [_mean([r["mse"] for r in rows_of if r["method"] == m and r["masked"] == k])
                               for k in counts])
        n = {k: len({r["clip"] for r in rows_of if r["masked"] == k}) for k in counts}
        how = ("Per frame, k slots (never the hips) are drawn at random" if form == "per-frame" else
               "k slots (never the hips) are drawn once and absent for the whole clip, as on a poorer skeleton")
        text += (f"### Table 4 ({form}), masked-joint reconstruction MSE\n\n"
                 + table(["Method"] + [f"{k} masked" for k in counts], rows)
                 + f"\n\n_{how} (seed {p2['seed']}) and reconstructed on the clip's own rig; MSE against the "
                   "clip through the same forward kinematics. Clips per column: "
                 + ", ".join(f"{k}: {n[k]}" for k in counts) + "._\n\n")
    if p2.get("skipped"):
        text += "Skipped: " + "; ".join(p2["skipped"][:10]) + (" ..." if len(p2["skipped"]) > 10 else "") + "\n"
    return text


def table5(results: dict) -> str:
    p3 = results.get("p3")
    if not p3 or not p3.get("table5_by_target"):
        return ""
    rows = [[r["target"], str(r["faces"]), r["row"], r["collisions_before"], r["collisions_after"],
             r["seconds_per_clip"], r["ms_per_frame"], r["frames"]] for r in p3["table5_by_target"]]
    text = ("### Table 5, optimizer time against collisions\n\n"
            + table(["Target", "Faces", "Row", "Collisions/frame before", "after", "s per clip", "ms per frame",
                     "Frames per clip"], rows) + "\n\n")
    bins = p3.get("table5_bins", [])
    if bins:
        text += table(["Method", "Collisions in the frame", "Frames", "Mean collisions", "ms per frame"],
                      [[b["method"], b["collisions"], str(b["frames"]), b["mean_collisions"], b["ms_per_frame"]]
                       for b in bins]) + "\n"
    text += ("\n_Collisions: penalised colliding face pairs of the optimizer's input frame. Time: the optimizer's "
             "own per-frame wall time (detections and L-BFGS-B solves) on a shared CPU; load average "
             f"{fmt(results.get('load_average_start', [0])[0], 3)} at the start; {machine_rate(results)}._\n")
    return text


def lambda_table(results: dict) -> str:
    sweep = (results.get("p3") or {}).get("lambda_sweep")
    if not sweep:
        return ""
    rows = [["no optimizer", "-", sweep["no_opt"]["mse"], sweep["no_opt"]["fie"], sweep["no_opt"]["sce"]]]
    rows += [[p["method"], fmt(p["lambda"], 2), p["mse"], p["fie"], p["sce"]] for p in sweep["points"]]
    why = "the plan's pair" if sweep.get("written_down") else "the cross-character pair with the highest MoMa FIE"
    return (f"### Lambda trade-off ({sweep['pair']}, MoMa output)\n\n"
            + table(["Optimizer", "lambda", "MSE", "FIE %", "SCE"], rows)
            + f"\n\n_{why}; MSE and FIE as in Table 1._\n")


def speed_table(results: dict) -> str:
    p4 = results.get("p4")
    if not p4:
        return ""
    torch = p4.get("torch", {})
    rows = [["network stage, onnxruntime (features, windows, cross-fade)", fmt(p4["pipeline_fps"]) + " frames/s"],
            ["network only, onnxruntime", fmt(p4["onnxruntime_fps"]) + " frames/s"],
            ["network only, torch eager, same weights and batches",
             fmt(torch["fps"]) + " frames/s" if torch.get("fps") else "skipped: " + torch.get("skipped", "")]]
    if p4.get("onnxruntime_over_torch"):
        rows.append(["onnxruntime / torch", fmt(p4["onnxruntime_over_torch"], 3) + "x"])
    rows.append(["network only, onnxruntime, 1 thread", fmt(p4["onnxruntime_fps_1thread"]) + " frames/s"])
    e2e = p4.get("end_to_end")
    if e2e:
        stages = ", ".join(f"{k} {v:.2f}" for k, v in e2e["stages"].items() if k != "total")
        rows.append([f"end to end, {e2e['source']} -> {e2e['target']}, {e2e['frames']} frames, face optimizer",
                     f"{e2e['seconds']:.2f} s per clip ({1e3 * e2e['seconds_per_frame']:.1f} ms per frame; {stages})"])
    return ("### Speed (P4)\n\n" + table(["What", "Measured"], rows)
            + f"\n\n_{p4['frames']} frames of {p4['clip']} (repeated), window {p4['window']}, {p4['windows']} "
              f"windows overlapping by half, {p4['batch_size']} windows a batch, {p4['threads']} threads; "
              f"load average {fmt(p4['load_average'][0], 3)}; {machine_rate(results)}._\n")


def machine_rate(results: dict) -> str:
    """The numpy fp32 matmul rate measured at the start and the end of the run (timings are read against it)."""
    a, b = results.get("matmul_gflops_start"), results.get("matmul_gflops_end")
    if a is None:
        return "numpy fp32 matmul not measured"
    return f"numpy fp32 matmul {a:.0f} GFLOP/s at the start" + ("" if b is None else f", {b:.0f} at the end")


def all_tables(results: dict) -> str:
    m = results.get("model", {})
    head = (f"## moma-eval results\n\nModel: {m.get('path')} (window {m.get('window')}, {m.get('fps')} fps, "
            f"attention {m.get('attention')}, trained steps {m.get('steps')}). Data: {results.get('data')}. "
            f"Split: {results.get('split')}.\n")
    if results.get("split_patterns_unmatched"):
        head += ("\nSplit entries that match no clip in this data folder (not evaluated): "
                 + ", ".join(results["split_patterns_unmatched"]) + ".\n")
    if results.get("command"):
        head += f"\nCommand: `{results['command']}` ({results.get('date')}, commit {results.get('commit')}).\n"
    parts = [head, p3_tables(results), p1_table(results), p2_table(results), table5(results),
             lambda_table(results), speed_table(results)]
    return "\n".join(p for p in parts if p)
