"""Run inside Blender by tests/test_blender.py (through moma_rt.io.blender.run_blender): import a GLB the way a
user would (File > Import > glTF 2.0) and write what Blender made of it to an .npz, in Blender's own frame
(Z up, metres), so the test does the axis conversion itself.

    python blender_probe.py IN.glb OUT.npz FPS

OUT.npz: ``bones`` (names), ``heads`` (frames, bones, 3) world positions of the evaluated pose bones' heads at
every frame of the armature's action, ``frame_range``, ``actions`` (names), ``mesh_names``,
``mesh_vertices`` (count per mesh), ``mesh_groups`` (vertex group names per mesh, joined by newlines),
``weighted`` (vertices with a non-zero group weight, per mesh), ``armature_modifier`` (1 where the mesh is
deformed by the armature), and ``skinned_<frame>`` the evaluated (deformed) world vertices of every mesh that the
armature deforms, concatenated, at the first and the middle frame.
"""

import sys

import bpy
import numpy as np


def main() -> None:
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    glb, out, fps = argv[0], argv[1], float(argv[2])
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    whole = max(1, int(round(fps)))
    scene.render.fps, scene.render.fps_base = whole, whole / fps
    bpy.ops.import_scene.gltf(filepath=glb)
    (arm,) = [o for o in scene.objects if o.type == "ARMATURE"]
    action = arm.animation_data.action
    start, end = (int(round(x)) for x in action.frame_range)
    meshes = [o for o in scene.objects if o.type == "MESH"]
    frames = list(range(start, end + 1))
    sample = sorted({start, (start + end) // 2})
    heads, skinned = [], {}
    for f in frames:
        scene.frame_set(f)
        dg = bpy.context.evaluated_depsgraph_get()
        ev = arm.evaluated_get(dg)
        mw = np.array(ev.matrix_world)
        h = np.array([tuple(b.head) for b in ev.pose.bones])
        heads.append(h @ mw[:3, :3].T + mw[:3, 3])
        if f in sample:
            parts = []
            for o in meshes:
                if not any(m.type == "ARMATURE" and m.object == arm for m in o.modifiers):
                    continue
                oe = o.evaluated_get(dg)
                me = oe.to_mesh()
                co = np.empty(len(me.vertices) * 3)
                me.vertices.foreach_get("co", co)
                m = np.array(oe.matrix_world)
                parts.append(co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3])
                oe.to_mesh_clear()
            skinned[f"skinned_{f - start}"] = np.concatenate(parts)
    weighted = [sum(1 for v in o.data.vertices if any(g.weight > 0 for g in v.groups)) for o in meshes]
    np.savez(out, bones=np.array([b.name for b in arm.pose.bones]), heads=np.array(heads),
             frame_range=np.array([start, end]), actions=np.array([a.name for a in bpy.data.actions]),
             action=np.array(action.name),
             mesh_names=np.array([o.name for o in meshes]),
             mesh_vertices=np.array([len(o.data.vertices) for o in meshes]),
             mesh_groups=np.array(["\n".join(g.name for g in o.vertex_groups) for o in meshes]),
             weighted=np.array(weighted),
             armature_modifier=np.array([int(any(m.type == "ARMATURE" and m.object == arm for m in o.modifiers))
                                         for o in meshes]),
             **skinned)


main()
