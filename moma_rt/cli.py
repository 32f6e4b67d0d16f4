"""``moma-rt``: small tools around the library.

    moma-rt map CHARACTER_OR_CLIP [--mapping FILE]   how the joints map onto the super-skeleton
    moma-rt clips FILE                               the animation clips of a glTF/GLB or FBX file
    moma-rt info [MODEL]                             what a model's metadata says (default: bundled model)
    moma-rt preview RESULT --png out.png [--source CLIP] [--target CHARACTER]   a contact sheet of a result
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings

from .errors import MomaError


def _map(args) -> int:
    from .canonical import canonical_rig
    from .io import load_character, load_motion
    from .slots import map_skeleton

    warnings.simplefilter("ignore", UserWarning)
    path = args.file
    motion = character = None
    if path.lower().endswith((".glb", ".gltf", ".fbx")):
        try:
            character = load_character(path)
        except MomaError:
            if not path.lower().endswith(".fbx"):  # an FBX of animation only is a clip
                raise
    if character is not None:
        skeleton = character.skeleton
    else:
        motion = load_motion(path)
        skeleton = motion.skeleton
    # A skinned character's weighted joints win over control chains of the same names.
    deform = character if character is not None and character.has_mesh else None
    mapping = map_skeleton(skeleton, overrides=args.mapping, deform_joints=deform)
    print(f"{path}: {skeleton.num_joints} joints" + (", skinned: deform bones preferred" if deform else ""))
    print(mapping.report())
    rig = canonical_rig(skeleton, mapping, motion=motion)
    print(f"canonical T-pose: height {rig.height:.4g}, leg length {rig.leg_length:.4g} (file units); "
          f"rest pose {'is a standing pose' if rig.rest_plausible else 'is not a standing pose'}, "
          f"roll references from the {rig.reference_source}")
    return 0


def _clips(args) -> int:
    from .io import list_clips, load_motion

    warnings.simplefilter("ignore", UserWarning)
    names = list_clips(args.file)
    print(f"{args.file}: {len(names)} clip(s)")
    for i, name in enumerate(names):
        m = load_motion(args.file, clip=i)
        print(f"  [{i}] {name}: {m.num_frames} frames at {m.fps:g} fps ({m.duration:.2f} s), "
              f"{m.skeleton.num_joints} joints")
    return 0


def _info(args) -> int:
    from .runtime.session import ModelSession

    s = ModelSession(args.model, threads=1)
    i = s.info
    print(f"{s.path}")
    print(f"contract {i.contract_version}, slots v{i.slots.version} ({i.slots.num_slots}), window {i.window}, "
          f"{i.fps:g} fps, attention {i.attention}, observed slots kept: {i.keep_observed}")
    if i.fills_input:
        coupling = i.finger_coupling or {}
        print("fill: the training clips' mean pose; finger links "
              + (f"coupled to the link above ({len(coupling)} link pairs)" if coupling else "take half the bend above"))
    t = i.training
    if t:
        d = t.get("data", {})
        print(f"trained {t.get('steps')} steps on {d.get('clips_train')} clips ({d.get('frames_train')} frames); "
              f"held out {d.get('clips_held_out')} clips")
        stage = t.get("init_from")
        while isinstance(stage, dict):  # a fine-tune: the runs its starting weights came from
            print(f"  starting from {stage.get('path')} ({stage.get('step')} steps)")
            stage = stage.get("init_from")
        for g, lic in t.get("licences", {}).items():
            print(f"  data {g}: {lic}")
        if t.get("non_commercial"):
            print("  this model was trained on non-commercial data: non-commercial use only")
    if args.json:
        print(json.dumps(i.training, indent=1))
    return 0


def _frames(text: str):
    """``--frames``: a count ("4") or frame indices ("0,10,20")."""
    try:
        return [int(x) for x in text.split(",")] if "," in text else int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"frames must be a count or indices like 0,10,20, got {text!r}") from None


def _preview(args) -> int:
    from .preview import preview_files

    warnings.simplefilter("ignore", UserWarning)
    info = preview_files(args.result, args.png, target=args.target, source=args.source, source_clip=args.source_clip,
                         before=args.before, model=args.model, method=args.method, frames=args.frames,
                         clip=args.clip)
    rows = ", ".join(f"{k}: {sum(v) / len(v):.1f} colliding pairs per frame" for k, v in info["collisions"].items())
    print(f"wrote {args.png}: frames {info['frames']}; {rows} ({info['seconds']:.1f} s)")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="moma-rt", description="moma-rt tools")
    sub = p.add_subparsers(dest="command", required=True)
    m = sub.add_parser("map", help="print how a rig's joints map onto the super-skeleton")
    m.add_argument("file", help="a character (GLB/glTF, FBX) or a clip (BVH, FBX, NPZ, DeepMimic)")
    m.add_argument("--mapping", default=None, help="override file (JSON or TOML)")
    c = sub.add_parser("clips", help="list the animation clips (glTF animations, FBX takes) of a file")
    c.add_argument("file", help="a GLB/glTF or FBX file")
    i = sub.add_parser("info", help="print a model's metadata")
    i.add_argument("model", nargs="?", default=None, help="an .onnx model (default: the bundled one)")
    i.add_argument("--json", action="store_true", help="also print the training summary as JSON")
    v = sub.add_parser("preview", help="draw a contact sheet (PNG) of a retargeted clip")
    v.add_argument("result", help="the retargeted clip: GLB/glTF (holds the character), BVH or NPZ")
    v.add_argument("--png", required=True, help="the PNG to write")
    v.add_argument("--target", default=None, help="the character (needed for a BVH/NPZ result)")
    v.add_argument("--clip", default=None, help="clip name of a glTF result (default: the first, the retargeted one)")
    v.add_argument("--source", default=None, help="the source clip: drawn, and retargeted without the optimizer")
    v.add_argument("--source-clip", default=None, help="clip name of a glTF source")
    v.add_argument("--before", default=None, help="the result without optimization, as a file")
    v.add_argument("--model", default=None, help="model for the re-run without the optimizer (default: bundled)")
    v.add_argument("--method", choices=("moma", "copy"), default="moma", help="method of that re-run")
    v.add_argument("--frames", type=_frames, default=4, help="a count (default 4) or indices like 0,10,20")
    args = p.parse_args(argv)
    try:
        return {"map": _map, "clips": _clips, "info": _info, "preview": _preview}[args.command](args)
    except MomaError as exc:
        print(f"moma-rt: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
