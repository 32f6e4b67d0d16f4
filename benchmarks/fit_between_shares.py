"""How the per-slot shares of the between fill (``moma_rt.fills.BETWEEN_CHILD_SHARES``) were chosen.

For each body slot with a parent and a chain child, on training clips (the split's, 60 drawn with seed 1,
none of the 57 that ``docs/model.md`` checks the choice on), the slot alone is made absent for the whole clip
and filled by ``MoMa's input`` (the heuristic fill) with its share set to each value of a grid; the share
with the lowest joint-position MSE (root-aligned, over the rig's height, squared; as in Table 4) is printed
beside the error at 0.7, the common share before stop 27, and at 0 (the parent's estimate, the mean pose).

    MOMA_DATA=../shared/data python benchmarks/fit_between_shares.py [--clips 60] [--exclude FILE]

``--exclude`` names a file of clip keys (space separated, shell quoted) to leave out, such as the check
sample. Needs the data folder; about a minute on a 2-core machine.
"""

from __future__ import annotations

import argparse
import fnmatch
import random
import shlex
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import moma_rt.fills as fills  # noqa: E402
from moma_rt.canonical import canonical_rig  # noqa: E402
from moma_rt.errors import MomaError  # noqa: E402
from moma_rt.evaluation.context import joint_positions, position_mse, prepare_clip  # noqa: E402
from moma_rt.evaluation.selection import resolve_clips  # noqa: E402
from moma_rt.evaluation.slot_fills import model_input_fill  # noqa: E402
from moma_rt.export.data import CLIP_SOURCES, EXCLUDED, STATIC_CLIPS, default_split  # noqa: E402
from moma_rt.paths import data_dir  # noqa: E402
from moma_rt.runtime.session import ModelSession  # noqa: E402
from moma_rt.slots import default_slots  # noqa: E402

GRID = (0.0, 0.2, 0.4, 0.5, 0.6, 0.7, 0.8, 1.0)
SLOTS_FITTED = ("spine", "spine1", "spine2", "neck", "clavicle_l", "clavicle_r", "upper_arm_l", "upper_arm_r",
                "lower_arm_l", "lower_arm_r", "hand_l", "hand_r", "upper_leg_l", "upper_leg_r", "lower_leg_l",
                "lower_leg_r", "foot_l", "foot_r")


def training_clips(data: Path, count: int, exclude: set[str]) -> list[str]:
    split = default_split()
    patterns = [p + "#*" if group == "gltf" else p for group, p in CLIP_SOURCES]
    keys = [c.key for c in resolve_clips(patterns, data) if c.key.split("#")[0] not in EXCLUDED
            and not any(fnmatch.fnmatch(c.key, s) for s in STATIC_CLIPS) and not split.is_held_out_clip(c.key)
            and c.key not in exclude]
    random.Random(1).shuffle(keys)
    return keys[:count]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clips", type=int, default=60)
    p.add_argument("--exclude", default=None, help="file of clip keys to leave out")
    args = p.parse_args()
    warnings.simplefilter("ignore", UserWarning)
    data = data_dir()
    exclude = set(shlex.split(Path(args.exclude).read_text())) if args.exclude else set()
    slots = default_slots()
    hips = slots.index("hips")
    below = fills.chain_children(slots)
    mean_local = ModelSession().info.mean_local_array()
    errors = {n: np.zeros(len(GRID)) for n in SLOTS_FITTED}
    counts = dict.fromkeys(SLOTS_FITTED, 0)
    keys = training_clips(data, args.clips, exclude)
    saved = dict(fills.BETWEEN_CHILD_SHARES)
    try:
        for key in keys:
            try:
                clip = prepare_clip(resolve_clips([key], data)[0].load(), 30.0, 150)
                rig = canonical_rig(clip.skeleton, motion=clip)
            except MomaError:
                continue
            if clip.num_frames < 4:
                continue
            rot, hips_pos = rig.slot_rotations(clip), rig.hips_positions(clip)
            truth = joint_positions(rig.to_motion(rot, hips_pos, clip.fps))
            for name in SLOTS_FITTED:
                s = slots.index(name)
                parent, child = int(slots.parents[s]), int(below[s, 0])
                if not (rig.present[s] and rig.present[parent] and child >= 0 and rig.present[child]):
                    continue
                masked = np.zeros((clip.num_frames, slots.num_slots), dtype=bool)
                masked[:, s] = True
                for i, share in enumerate(GRID):
                    fills.BETWEEN_CHILD_SHARES[name] = share
                    filled = model_input_fill(rot, masked, slots, mean_local, hips)
                    errors[name][i] += position_mse(joint_positions(rig.to_motion(filled, hips_pos, clip.fps)),
                                                    truth, rig.height)
                fills.BETWEEN_CHILD_SHARES[name] = saved.get(name, fills.BETWEEN_CHILD_SHARE)
                counts[name] += 1
    finally:
        fills.BETWEEN_CHILD_SHARES.clear()
        fills.BETWEEN_CHILD_SHARES.update(saved)
    print(f"{len(keys)} training clips; share minimising the MSE with the slot alone absent for the whole clip")
    print("| slot | clips | best share | MSE there | at 0.7 | at 0 (mean pose) | best over 0.7 | shipped |")
    print("|---|---|---|---|---|---|---|---|")
    at = GRID.index(0.7)
    for name in SLOTS_FITTED:
        if not counts[name]:
            continue
        e = errors[name] / counts[name]
        b = int(np.argmin(e))
        print(f"| {name} | {counts[name]} | {GRID[b]:.1f} | {e[b]:.2e} | {e[at]:.2e} | {e[0]:.2e} | {e[b] / e[at]:.2f} "
              f"| {fills.between_child_share(name):.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
