"""Contact sheets: a few frames of a retargeted clip, drawn on the CPU without a display.

    moma-rt preview hero_walk.glb --source walk.bvh --png sheet.png

Rows: the source skeleton (when given), then each retargeted motion as the skinned mesh, colliding faces in
red; columns: frames. The mesh is drawn by a small numpy z-buffer rasterizer (orthographic front view,
flat shading), so a 50k-face character takes a fraction of a second per panel; matplotlib (Agg) only lays
out the panels and draws the skeleton. Faces in a penalised self-collision (the optimizer's own collision
model) are red where visible, and shown through the surface in translucent red where hidden.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from . import quat
from .canonical import canonical_rig
from .character import Character
from .errors import InvalidDataError
from .motion import Motion

SKIN = np.array([0.74, 0.76, 0.80])
RED = np.array([0.90, 0.08, 0.08])
BACKGROUND = np.array([1.0, 1.0, 1.0])
_CANDIDATES_PER_CHUNK = 2_000_000


# --------------------------------------------------------------------------------------------------------
# Rasterizer

def rasterize(points: np.ndarray, faces: np.ndarray, width: int, height: int
              ) -> tuple[np.ndarray, np.ndarray]:
    """Z-buffer of triangles in pixel space: which face is nearest at each pixel centre.

    Args:
        points: vertices as (x pixel, y pixel downward, depth: larger is nearer). (V, 3)
        faces: triangles. (F, 3)
        width, height: image size in pixels.

    Returns:
        face index per pixel (-1 where none) (H, W) int64, and its depth (H, W).
    """
    tri = points[faces]  # (F, 3, 3)
    x, y, z = tri[..., 0], tri[..., 1], tri[..., 2]
    x0 = np.clip(np.floor(x.min(axis=1) - 0.5).astype(np.int64), 0, width - 1)
    x1 = np.clip(np.ceil(x.max(axis=1) - 0.5).astype(np.int64), 0, width - 1)
    y0 = np.clip(np.floor(y.min(axis=1) - 0.5).astype(np.int64), 0, height - 1)
    y1 = np.clip(np.ceil(y.max(axis=1) - 0.5).astype(np.int64), 0, height - 1)
    area = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0])
    onscreen = (x.max(axis=1) >= 0) & (x.min(axis=1) < width) & (y.max(axis=1) >= 0) & (y.min(axis=1) < height)
    live = np.flatnonzero((np.abs(area) > 1e-12) & onscreen)
    bw = x1[live] - x0[live] + 1
    bh = y1[live] - y0[live] + 1
    counts = bw * bh
    zbuf = np.full(width * height, -np.inf)
    fbuf = np.full(width * height, -1, dtype=np.int64)
    ends = np.cumsum(counts)
    start = 0
    # Chunks of faces keep the per-pixel candidate arrays bounded whatever the mesh or image size.
    while start < live.size:
        stop = int(np.searchsorted(ends, (ends[start - 1] if start else 0) + _CANDIDATES_PER_CHUNK, side="right"))
        stop = max(stop, start + 1)
        f = live[start:stop]
        c = counts[start:stop]
        total = int(c.sum())
        rep = np.repeat(np.arange(f.size), c)
        local = np.arange(total) - np.repeat(np.cumsum(c) - c, c)
        w = bw[start:stop][rep]
        px = x0[f][rep] + local % w
        py = y0[f][rep] + local // w
        fr = f[rep]
        cx, cy = px + 0.5, py + 0.5
        xa, ya = x[fr], y[fr]
        # Edge functions, normalised by the signed area: both windings are inside when all three are >= 0.
        inv = 1.0 / area[fr]
        l0 = ((xa[:, 1] - cx) * (ya[:, 2] - cy) - (xa[:, 2] - cx) * (ya[:, 1] - cy)) * inv
        l1 = ((xa[:, 2] - cx) * (ya[:, 0] - cy) - (xa[:, 0] - cx) * (ya[:, 2] - cy)) * inv
        l2 = 1.0 - l0 - l1
        inside = (l0 >= -1e-9) & (l1 >= -1e-9) & (l2 >= -1e-9)
        depth = (l0 * z[fr, 0] + l1 * z[fr, 1] + l2 * z[fr, 2])[inside]
        pid = (py * width + px)[inside]
        fr = fr[inside]
        # Nearest candidate per pixel in this chunk, then against the buffer.
        order = np.lexsort((-depth, pid))
        pid, depth, fr = pid[order], depth[order], fr[order]
        first = np.ones(pid.size, dtype=bool)
        first[1:] = pid[1:] != pid[:-1]
        pid, depth, fr = pid[first], depth[first], fr[first]
        better = depth > zbuf[pid]
        zbuf[pid[better]] = depth[better]
        fbuf[pid[better]] = fr[better]
        start = stop
    return fbuf.reshape(height, width), zbuf.reshape(height, width)


def shade_faces(view_vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Flat shading per face: ambient plus |normal . view direction| (works for either winding). (F,)"""
    tri = view_vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    light = np.array([0.25, 0.35, 1.0])
    light /= np.linalg.norm(light)
    return 0.35 + 0.65 * np.abs(n @ light)


def render_mesh(view_vertices: np.ndarray, faces: np.ndarray, extent: tuple[float, float, float, float],
                pixel: float, colliding: np.ndarray | None = None) -> np.ndarray:
    """An RGB image of a mesh in view coordinates (x right, y up, z toward the viewer).

    Args:
        extent: (x0, x1, y0, y1) of the image in view units.
        pixel: view units per pixel.
        colliding: faces drawn red (F,) bool, also shown translucent where hidden.

    Returns:
        (H, W, 3) float image in [0, 1].
    """
    x0, x1, y0, y1 = extent
    width = max(1, int(round((x1 - x0) / pixel)))
    height = max(1, int(round((y1 - y0) / pixel)))
    pts = np.stack([(view_vertices[:, 0] - x0) / pixel, (y1 - view_vertices[:, 1]) / pixel,
                    view_vertices[:, 2]], axis=-1)
    fbuf, _ = rasterize(pts, faces, width, height)
    shade = shade_faces(view_vertices, faces)
    colour = np.broadcast_to(SKIN, (faces.shape[0], 3)).copy()
    if colliding is not None and np.any(colliding):
        colour[colliding] = RED
    face_rgb = colour * shade[:, None]
    img = np.broadcast_to(BACKGROUND, (height, width, 3)).copy()
    hit = fbuf >= 0
    img[hit] = face_rgb[fbuf[hit]]
    if colliding is not None and np.any(colliding):
        # Penetrations are mostly inside the body: show the hidden colliding faces through the surface.
        cf = np.flatnonzero(colliding)
        hbuf, _ = rasterize(pts, faces[cf], width, height)
        hidden = (hbuf >= 0) & ~(hit & colliding[np.maximum(fbuf, 0)])
        img[hidden] = 0.45 * img[hidden] + 0.55 * RED
    return img


# --------------------------------------------------------------------------------------------------------
# Views

def _yaw_angle(motion: Motion, frames: np.ndarray) -> float:
    """Mean facing of a motion over some frames, radians about +Y (0 faces +Z).

    From where the joints are, not from a rig's bone axes: the body's left is the vector from the right
    thigh (else upper arm, clavicle, foot) to the left one, and the facing is left x up. 0 when unknown.
    """
    try:
        mapping = canonical_rig(motion.skeleton, motion=motion).mapping
    except Exception:  # an unmappable skeleton: draw it as it stands
        return 0.0
    wp = motion.fk()[1][frames]
    for a, b in (("upper_leg_l", "upper_leg_r"), ("upper_arm_l", "upper_arm_r"), ("clavicle_l", "clavicle_r"),
                 ("foot_l", "foot_r")):
        ja, jb = mapping.joint_for(a), mapping.joint_for(b)
        if ja < 0 or jb < 0:
            continue
        left = (wp[:, ja] - wp[:, jb]).mean(axis=0)
        forward = np.cross(left, [0.0, 1.0, 0.0])
        if np.hypot(forward[0], forward[2]) > 1e-9:
            return float(np.arctan2(forward[0], forward[2]))
    return 0.0


def _to_view(points: np.ndarray, angle: float) -> np.ndarray:
    """Rotate world points by -angle about +Y, so a character facing ``angle`` faces the viewer (+Z)."""
    q = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), -angle)
    return quat.rotate(np.broadcast_to(q, points.shape[:-1] + (4,)), points)


def pick_frames(num_frames: int, frames) -> np.ndarray:
    """Frame indices: ``frames`` evenly spaced ones (int), or the given list."""
    if isinstance(frames, (int, np.integer)):
        n = max(1, min(int(frames), num_frames))
        return np.unique(np.round(np.linspace(0, num_frames - 1, n + 2)[1:-1] if n < num_frames else
                                  np.arange(num_frames)).astype(np.int64))
    idx = np.asarray(list(frames), dtype=np.int64)
    if idx.size == 0 or idx.min() < 0 or idx.max() >= num_frames:
        raise InvalidDataError(f"frames must lie in 0..{num_frames - 1}, got {idx.tolist()}")
    return idx


def render_contact_sheet(path: str | Path, character: Character, motions: dict[str, Motion] | Motion, *,
                         source: Motion | None = None, frames=4, collision_model=None, title: str | None = None,
                         panel_pixels: int = 360) -> dict:
    """Draw a contact sheet PNG: source skeleton row (optional), one mesh row per motion, one column per frame.

    Args:
        path: the PNG to write (atomically).
        character: the skinned target; every motion is on its skeleton.
        motions: label -> motion on ``character`` (e.g. without and with the optimizer), or one motion.
        source: the source clip, drawn as a skeleton; frames are matched by time.
        frames: how many evenly spaced frames (int) or which frame indices of the motions.
        collision_model: a :class:`~moma_rt.runtime.collision.CollisionModel` saying which faces collide;
            default the one the Retargeter's optimizer uses for this character.
        panel_pixels: panel height in pixels.

    Returns:
        what was drawn: frame indices, colliding pairs and FIE per row and frame, seconds.
    """
    from .figures import pyplot, save_figure

    t0 = time.perf_counter()
    if isinstance(motions, Motion):
        motions = {"retargeted": motions}
    if not character.has_mesh:
        raise InvalidDataError(f"character {character.name!r} has no mesh to draw")
    first = next(iter(motions.values()))
    for label, m in motions.items():
        if m.skeleton.num_joints != character.skeleton.num_joints:
            raise InvalidDataError(f"motion {label!r} has {m.skeleton.num_joints} joints, the character "
                                   f"{character.skeleton.num_joints}")
    idx = pick_frames(first.num_frames, frames)
    if collision_model is None:
        from .runtime.retargeter import build_collision_model

        collision_model = build_collision_model(character, canonical_rig(character.skeleton))
    faces = np.asarray(character.faces, dtype=np.int64)
    angle = _yaw_angle(first, idx)
    # Pose every shown frame of every motion, then one scale for the whole sheet.
    posed, info = {}, {"frames": idx.tolist(), "collisions": {}, "fie": {}}
    for label, m in motions.items():
        wr, wp = m.fk()
        verts = character.skin(wr[idx], wp[idx])
        cols, coll, fie = [], [], []
        for k in range(idx.size):
            pairs = collision_model.colliding_pairs(verts[k])
            mask = collision_model.faces_in_pairs(pairs)
            cols.append(mask)
            coll.append(int(pairs.shape[0]))
            fie.append(100.0 * float(mask.mean()))
        posed[label] = (_to_view(verts, angle), cols)
        info["collisions"][label] = coll
        info["fie"][label] = fie
    allv = np.concatenate([v.reshape(-1, 3) for v, _ in posed.values()])
    ground = float(allv[:, 1].min())
    top = float(allv[:, 1].max())
    half_width = 0.0
    for v, _ in posed.values():
        cx = 0.5 * (v[:, :, 0].max(axis=1) + v[:, :, 0].min(axis=1))
        half_width = max(half_width, float(np.max(np.abs(v[:, :, 0] - cx[:, None]))))
    span_y = (top - ground) * 1.06
    half_width = max(half_width * 1.06, 0.3 * span_y)
    pixel = span_y / panel_pixels
    y0, y1 = ground - 0.03 * span_y, ground + span_y

    if source is not None:
        src_idx = _source_frames(source, first, idx)
        src_points = _to_view(source.fk()[1][src_idx], _yaw_angle(source, src_idx))
        body = _body_joints(source.skeleton)
    rows = (["source"] if source is not None else []) + list(motions)
    plt = pyplot()
    aspect = 2 * half_width / (y1 - y0)
    row_inches = panel_pixels / 144.0
    fig, axes = plt.subplots(len(rows), idx.size, squeeze=False,
                             figsize=(row_inches * 0.92 * aspect * idx.size + 0.6, row_inches * len(rows) + 0.5))
    for c, f in enumerate(idx):
        r = 0
        if source is not None:
            _draw_skeleton(axes[0, c], src_points[c], source.skeleton, body)
            r = 1
        for label in motions:
            v, cols = posed[label]
            cx = 0.5 * (v[c, :, 0].max() + v[c, :, 0].min())
            extent = (cx - half_width, cx + half_width, y0, y1)
            img = render_mesh(v[c], faces, extent, pixel, cols[c])
            ax = axes[r, c]
            ax.imshow(img, extent=extent, origin="upper", interpolation="antialiased")
            ax.set_xlim(extent[0], extent[1])
            ax.set_ylim(y0, y1)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{info['collisions'][label][c]} pairs, FIE {info['fie'][label][c]:.2f}%", fontsize=7)
            if c == 0:
                ax.set_ylabel(label, fontsize=8)
            r += 1
        head = f"frame {int(f)} ({f / first.fps:.2f} s)"
        below = axes[0, c].get_title()
        axes[0, c].set_title(head + ("\n" + below if below else ""), fontsize=7)
    if source is not None:
        axes[0, 0].set_ylabel("source", fontsize=8)
    fig.suptitle(title or f"{character.name}: {first.name}", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)
    info["seconds"] = time.perf_counter() - t0
    info["path"] = str(path)
    return info


def _source_frames(source: Motion, motion: Motion, frames: np.ndarray) -> np.ndarray:
    """Source frame indices at the times of ``motion``'s frames."""
    t = np.round(np.asarray(frames) / motion.fps * source.fps).astype(np.int64)
    return np.clip(t, 0, source.num_frames - 1)


def _body_joints(skeleton) -> np.ndarray:
    """Joints in the hips' subtree: helpers above or beside it (a ground-level root, IK targets) are left
    out of the drawing. (J,) bool"""
    try:
        hips = canonical_rig(skeleton).mapping.joint_for("hips")
    except Exception:  # an unmappable skeleton: draw every joint
        return np.ones(skeleton.num_joints, dtype=bool)
    return skeleton.ancestor_matrix[hips].copy()


def _draw_skeleton(ax, points: np.ndarray, skeleton, body: np.ndarray) -> None:
    """A skeleton pose in view coordinates (J, 3): bones as lines, front view."""
    for j in range(1, skeleton.num_joints):
        par = skeleton.parents[j]
        if body[j] and body[par]:
            ax.plot([points[par, 0], points[j, 0]], [points[par, 1], points[j, 1]], "-", color="tab:blue",
                    linewidth=1.6)
    p = points[body]
    ax.plot(p[:, 0], p[:, 1], "o", color="navy", markersize=2)
    ground = float(p[:, 1].min())
    span = max(float(np.ptp(p[:, 1])), 1e-9) * 1.06
    cx = 0.5 * (p[:, 0].max() + p[:, 0].min())
    half = max(float(np.max(np.abs(p[:, 0] - cx))) * 1.1, 0.3 * span)
    ax.set_xlim(cx - half, cx + half)
    ax.set_ylim(ground - 0.03 * span, ground + span)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def preview_files(result: str | Path, png: str | Path, *, target: str | Path | None = None,
                  source: str | Path | None = None, source_clip: str | None = None, before: str | Path | None = None,
                  model: str | Path | None = None, method: str = "moma", frames=4, clip: str | None = None,
                  panel_pixels: int = 360) -> dict:
    """``moma-rt preview``: a contact sheet of a retargeted file.

    Args:
        result: the retargeted clip: a GLB/glTF (the character is read from it too), BVH or NPZ.
        png: the sheet to write.
        target: the character, needed unless ``result`` is a GLB/glTF.
        source: the source clip: drawn as a skeleton, and, without ``before``, retargeted again without the
            optimizer (``method``, ``model``) for the "without optimization" row.
        before: the result without optimization, as a file.
        clip: which clip of a glTF ``result`` (default the first: the writer puts the retargeted clip before
            the character file's own); ``source_clip``: which clip of a glTF ``source`` (default the first).
    """
    from .io import list_clips, load_character, load_motion

    result = Path(result)
    if clip is None and result.suffix.lower() in (".glb", ".gltf"):
        clip = list_clips(result)[0]  # the writer puts the retargeted clip first
    if target is None and result.suffix.lower() not in (".glb", ".gltf"):
        raise InvalidDataError(f"{result.name} holds no mesh: give the character with --target", path=result)
    character = load_character(target if target is not None else result)
    if not character.has_mesh:
        raise InvalidDataError("the character has no mesh to draw", path=target or result)
    after = load_motion(result, clip=clip)
    if after.skeleton.names != character.skeleton.names:
        raise InvalidDataError(f"the clip's joints ({after.skeleton.num_joints}) are not the character's "
                               f"({character.skeleton.num_joints}); give the character it was retargeted onto",
                               path=result)
    src = load_motion(source, clip=source_clip) if source is not None else None
    motions: dict[str, Motion] = {}
    if before is not None:
        motions["without optimization"] = load_motion(before)
    elif src is not None:
        from .runtime.retargeter import Retargeter

        motions["without optimization"] = Retargeter(model).retarget(src, character, optimize=False,
                                                                     method=method).motion
    motions["with optimization" if motions else "retargeted"] = after
    return render_contact_sheet(png, character, motions, source=src, frames=frames,
                                title=f"{character.name}: {result.name}", panel_pixels=panel_pixels)
