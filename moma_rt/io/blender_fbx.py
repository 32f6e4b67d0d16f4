"""GLB to FBX inside Blender: run by :mod:`moma_rt.io.blender` in a child process, never imported by moma-rt.

It imports only ``bpy`` and the standard library (it runs in Blender's Python, or in a Python that has the
``bpy`` module), so it works the same under ``blender -b --python`` and under ``python``.

    python blender_fbx.py IN.glb OUT.fbx RESULT.json OPTIONS_JSON
    blender -b --factory-startup --python-exit-code 1 --python blender_fbx.py -- IN.glb OUT.fbx RESULT.json OPTIONS

Steps: an empty scene at the clip's frame rate; ``import_scene.gltf`` with its defaults (read back by
moma-rt's FBX reader, the joints keep the GLB's world orientations: 9e-6 rad on the Mixamo Soldier and the
generated demo character, tests/test_blender.py); the armature keeps the action of the GLB's first animation
(the one moma-rt wrote; the file's other clips are not exported) and is renamed ``Armature`` (Unreal then
drops that node instead of adding a root bone); the scene (hence the take) is named after the clip and its
frame range is the action's; ``export_scene.fbx`` with the options in :data:`EXPORT`. RESULT.json gets what
was exported (bones, meshes, frames, take), for the caller's checks.
"""

from __future__ import annotations

import json
import sys

# What studios' importers expect (Unreal 5, Unity, Maya, MotionBuilder):
EXPORT = dict(
    use_selection=False,
    object_types={"ARMATURE", "MESH"},
    # Y up, -Z forward: FBX's default frame (Maya, MotionBuilder); Unreal and Unity convert on import.
    axis_forward="-Z", axis_up="Y", use_space_transform=True, bake_space_transform=False,
    # Metres: the unit goes into the file's UnitScaleFactor (100 cm per unit) and no object carries a 100x
    # scale, so Unity shows scale 1 and Unreal converts the unit to centimetres on import.
    global_scale=1.0, apply_unit_scale=True, apply_scale_options="FBX_SCALE_UNITS",
    # Skeleton: deform bones only (the skin's joints), no added *_end leaf bones, Blender's bone axes.
    use_armature_deform_only=True, add_leaf_bones=False, primary_bone_axis="Y", secondary_bone_axis="X",
    armature_nodetype="NULL",
    # Animation: the armature's action baked on every frame, no curve simplification (exact keys), one take.
    bake_anim=True, bake_anim_use_all_bones=True, bake_anim_use_nla_strips=False, bake_anim_use_all_actions=False,
    bake_anim_force_startend_keying=True, bake_anim_step=1.0, bake_anim_simplify_factor=0.0,
    # Mesh: face smoothing groups (Unreal warns without), textures embedded so the file travels alone.
    mesh_smooth_type="FACE", use_mesh_modifiers=False, use_triangles=False, use_tspace=False,
    path_mode="COPY", embed_textures=True, use_custom_props=False, use_metadata=True,
)


def _args() -> list[str]:
    argv = sys.argv
    return argv[argv.index("--") + 1:] if "--" in argv else argv[1:]


def set_fps(scene, fps: float) -> None:
    """Scene frame rate ``fps`` (fps / fps_base, so 29.97 works too)."""
    whole = max(1, int(round(fps)))
    scene.render.fps = whole
    scene.render.fps_base = whole / fps


def convert(glb: str, fbx: str, options: dict) -> dict:
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    set_fps(scene, float(options["fps"]))
    before = set(bpy.data.actions)
    bpy.ops.import_scene.gltf(filepath=glb)
    armatures = [o for o in scene.objects if o.type == "ARMATURE"]
    if len(armatures) != 1:
        raise RuntimeError(f"the GLB imported {len(armatures)} armatures, expected one")
    arm = armatures[0]
    imported = [a for a in bpy.data.actions if a not in before]
    if not imported:
        raise RuntimeError("the GLB imported no animation")
    action = arm.animation_data.action if arm.animation_data and arm.animation_data.action else imported[0]
    if arm.animation_data is None:
        arm.animation_data_create()
    arm.animation_data.action = action
    for a in imported:  # only the retargeted clip is exported, and no NLA strips of the file's other clips
        if a is not action:
            a.use_fake_user = False
    for track in list(arm.animation_data.nla_tracks):
        arm.animation_data.nla_tracks.remove(track)
    arm.name = "Armature"
    take = options.get("clip_name") or action.name
    action.name = take
    scene.name = take  # the exporter names the one take after the scene
    start, end = action.frame_range  # keys at glTF time * fps, a float32 product: round, never floor
    scene.frame_start, scene.frame_end = int(round(start)), int(round(end))
    scene.frame_set(scene.frame_start)
    meshes = [o for o in scene.objects if o.type == "MESH"]
    bpy.ops.export_scene.fbx(filepath=fbx, **EXPORT)
    return {
        "blender": bpy.app.version_string,
        "bones": [b.name for b in arm.data.bones],
        "deform_bones": [b.name for b in arm.data.bones if b.use_deform],
        "meshes": [m.name for m in meshes],
        "vertices": sum(len(m.data.vertices) for m in meshes),
        "take": take,
        "frame_start": scene.frame_start,
        "frame_end": scene.frame_end,
        "fps": scene.render.fps / scene.render.fps_base,
    }


def main() -> None:
    glb, fbx, result, options = _args()[:4]
    info = convert(glb, fbx, json.loads(options))
    with open(result, "w", encoding="utf-8") as f:
        json.dump(info, f)


if __name__ == "__main__":
    main()
