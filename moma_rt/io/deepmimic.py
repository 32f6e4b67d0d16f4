"""DeepMimic motions (JSON ``{"Loop": ..., "Frames": [[dt, root_pos(3), root_quat(4), joints...], ...]}``).

The kinematics follow DeepMimic's own code (xbpeng/DeepMimic, ``DeepMimicCore/anim/KinTree.cpp`` and
``util/MathUtil.cpp``):

- a joint's transform to its parent is ``A * R``: ``A`` translates by ``AttachX/Y/Z`` and rotates by the
  Euler angles ``AttachThetaX/Y/Z`` composed as ``Rz @ Ry @ Rx`` (``cMathUtil::RotateMat(euler)``), ``R``
  is the joint's own rotation: a ``(w, x, y, z)`` quaternion for "spherical", a rotation by the angle
  about the joint's local **Z** axis for "revolute", nothing for "fixed";
- the root's transform is ``A * T(root_pos) * R(root_quat)``, and DeepMimic zeroes the root's Attach
  translation on load (``PostProcessJointMat``): the dog's ``AttachZ: 50`` on its root is ignored;
- frames are in metres with Y up.

The skeleton's rest pose is the zero pose (identity quaternions, zero angles): rest rotations are the
AttachTheta rotations. The rest root is placed at the height that puts the rest pose's lowest point on
y = 0 (DeepMimic's own rest root is at the origin, half below ground), so the rest pose stands like the
BVH and glTF rest poses do. Leaf joints get an end site at the far end of their body shape (BodyDefs):
head top, hand, toe tips.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import limits, quat
from ..errors import InvalidDataError, MomaError, ParseError, UnsupportedFormatError
from ..frames import to_y_up
from ..motion import Motion
from ..skeleton import Skeleton

_PARAM_SIZE = {"spherical": 4, "revolute": 1, "fixed": 0}
_ROOT_SIZE = 7  # position (3) + quaternion (4)


def _load_json(path: Path, what: str):
    try:
        limits.check_file_size(path, what)
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MomaError(f"{what} not found", path=path) from None
    except UnicodeDecodeError as err:
        raise ParseError(f"{what} is not UTF-8 text: {err.reason}", path=path) from None
    except OSError as err:
        raise MomaError(f"cannot read {what}: {err.strerror or err}", path=path) from None
    limits.check_json_depth(text, path, what)
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise ParseError(f"{what} is not valid JSON: {err.msg}", path=path, line=err.lineno) from None
    except RecursionError:
        raise ParseError(f"{what} nests too deeply to be JSON this reader accepts", path=path) from None


def _euler_xyz(theta: np.ndarray) -> np.ndarray:
    """DeepMimic's Euler rotation ``Rz(z) @ Ry(y) @ Rx(x)`` of ``theta = (x, y, z)``. (..., 3) -> (..., 4)"""
    theta = np.asarray(theta, dtype=np.float64)
    return quat.from_euler(theta[..., ::-1], "ZYX")


def find_character_file(motion_path: str | Path, character: str | Path | None = None) -> Path:
    """The DeepMimic character (skeleton) file for a motion file.

    ``character`` may be a path, or a name such as "humanoid3d"; without it the name is the motion file's
    stem up to the first "_" (``humanoid3d_walk.txt`` -> ``humanoid3d``). Names are looked up in
    ``../characters/``, ``./characters/`` and the motion's own folder.
    """
    motion_path = Path(motion_path)
    if character is not None and (Path(character).suffix or Path(character).parent != Path(".")):
        p = Path(character)
        if not p.is_absolute() and not p.exists():
            p = motion_path.parent / p
        if not p.is_file():
            raise MomaError(f"DeepMimic character file {character!s} not found", path=motion_path)
        return p
    name = str(character) if character is not None else motion_path.stem.split("_")[0]
    folders = [motion_path.parent.parent / "characters", motion_path.parent / "characters", motion_path.parent]
    for folder in folders:
        for candidate in (folder / f"{name}.txt", folder / f"{name}.json"):
            if candidate.is_file() and candidate.resolve() != motion_path.resolve():
                return candidate
    tried = ", ".join(str(f / f"{name}.txt") for f in folders)
    raise MomaError(f"no DeepMimic character {name!r} for this motion (tried {tried}); pass character=",
                    path=motion_path)


def _read_character(path: Path) -> tuple[Skeleton, list[str]]:
    """The skeleton (rest pose = zero pose, root at the origin) and each joint's type."""
    doc = _load_json(path, "DeepMimic character file")
    try:
        joints = doc["Skeleton"]["Joints"]
    except (KeyError, TypeError):
        raise ParseError("no Skeleton.Joints in the character file", path=path) from None
    if not isinstance(joints, list) or not joints:
        raise ParseError("Skeleton.Joints must be a non-empty list", path=path)
    names, parents, types, offsets, thetas = [], [], [], [], []
    for index, joint in enumerate(joints):
        try:
            if int(joint.get("ID", index)) != index:
                raise ParseError(f"joint {index} has ID {joint.get('ID')}; IDs must count 0, 1, 2, ...", path=path)
            kind = str(joint["Type"]).lower()
            parent = int(joint["Parent"])
            offset = [float(joint.get(k, 0.0)) for k in ("AttachX", "AttachY", "AttachZ")]
            theta = [float(joint.get(k, 0.0)) for k in ("AttachThetaX", "AttachThetaY", "AttachThetaZ")]
            name = str(joint.get("Name", f"joint{index}"))
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise ParseError(f"joint {index} is malformed: {err!r}", path=path) from None
        if index == 0:
            if parent != -1:
                raise ParseError("joint 0 must be the root (Parent -1)", path=path)
            offset = [0.0, 0.0, 0.0]  # DeepMimic ignores the root's Attach translation
        elif not 0 <= parent < index:
            raise ParseError(f"joint {index} ({name}) has parent {parent}; parents must come first", path=path)
        elif kind not in _PARAM_SIZE:
            raise UnsupportedFormatError(f"joint {index} ({name}) has type {kind!r}; supported: "
                                         f"{sorted(_PARAM_SIZE)}", path=path)
        names.append(name)
        parents.append(parent)
        types.append("root" if index == 0 else kind)
        offsets.append(offset)
        thetas.append(theta)
    offsets_a = np.array(offsets)
    rest_rot = _euler_xyz(np.array(thetas))
    end_parents, end_offsets = _end_sites(doc.get("BodyDefs"), parents, offsets_a)
    try:
        skeleton = Skeleton(tuple(names), parents, offsets_a, rest_rot, end_parents, end_offsets)
    except MomaError as err:
        raise err.with_path(path) from None
    return skeleton, types


def _end_sites(body_defs, parents: list[int], offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An end site per leaf joint at the far end of its body shape, from ``BodyDefs`` (when usable).

    The shape's long axis is local Y for a capsule (DeepMimic's convention), the largest extent for a box,
    and the direction from the joint to the shape's centre (else the bone's direction) for a sphere; the
    tip is the centre plus half the shape's length along that axis, pointing away from the joint.
    """
    empty = (np.zeros(0, dtype=np.int64), np.zeros((0, 3)))
    if not isinstance(body_defs, list) or len(body_defs) != len(parents):
        return empty
    has_child = np.zeros(len(parents), dtype=bool)
    has_child[[p for p in parents[1:]]] = True
    tips_parents, tips = [], []
    for j in np.flatnonzero(~has_child):
        body = body_defs[j]
        try:
            shape = str(body["Shape"]).lower()
            centre = np.array([float(body.get(k, 0.0)) for k in ("AttachX", "AttachY", "AttachZ")])
            theta = np.array([float(body.get(k, 0.0)) for k in ("AttachThetaX", "AttachThetaY", "AttachThetaZ")])
            size = np.array([float(body.get(k, 0.0)) for k in ("Param0", "Param1", "Param2")])
        except (KeyError, TypeError, ValueError, AttributeError):
            return empty
        if not (np.all(np.isfinite(centre)) and np.all(np.isfinite(theta)) and np.all(np.isfinite(size))):
            return empty
        if shape == "capsule":
            axis, half = np.array([0.0, 1.0, 0.0]), 0.5 * (size[1] + size[0])
        elif shape == "box":
            k = int(np.argmax(size))
            axis, half = np.eye(3)[k], 0.5 * size[k]
        elif shape == "sphere":
            direction = centre if np.linalg.norm(centre) > 1e-9 else offsets[j]
            if np.linalg.norm(direction) < 1e-9:
                continue
            axis, half = direction / np.linalg.norm(direction), 0.5 * size[0]
        else:
            continue
        if shape != "sphere":
            axis = quat.rotate(_euler_xyz(theta), axis)
        away = centre if np.linalg.norm(centre) > 1e-9 else offsets[j]
        if float(np.dot(axis, away)) < 0:
            axis = -axis
        tips_parents.append(int(j))
        tips.append(centre + half * axis)
    if not tips:
        return empty
    return np.array(tips_parents, dtype=np.int64), np.array(tips)


def read_deepmimic(path: str | Path, *, character: str | Path | None = None, up_axis: str = "y") -> Motion:
    """Read a DeepMimic motion file into a Motion (metres, Y up).

    Args:
        path: the motion file (``humanoid3d_walk.txt``).
        character: the character file or its name; by default found from the motion file's name prefix.
        up_axis: DeepMimic is Y up by construction, so "y" (no rotation) is the default; "auto" would risk
            a wrong guess on clips like crawls and rolls. Any value :func:`moma_rt.frames.to_y_up` takes.

    Returns:
        A Motion at ``fps = 1 / median(dt)`` (the last frame's dt is 0 in most files). The frames are taken
        as evenly spaced: a file whose dt varies is resampled by nobody here.

    Raises:
        ParseError: invalid JSON (with its line), no Frames, a frame of the wrong length (naming the
            frame index), a malformed character file; InvalidDataError: NaN, infinite values, zero
            quaternions or no positive dt; MomaError: no character file found.
    """
    path = Path(path)
    doc = _load_json(path, "DeepMimic motion file")
    if not isinstance(doc, dict) or "Frames" not in doc:
        raise ParseError("not a DeepMimic motion: no 'Frames' key", path=path)
    frames = doc["Frames"]
    if not isinstance(frames, list):
        raise ParseError("'Frames' must be a list of frames", path=path)
    char_path = find_character_file(path, character)
    skeleton, types = _read_character(char_path)
    sizes = [_ROOT_SIZE] + [_PARAM_SIZE[t] for t in types[1:]]
    width = 1 + sum(sizes)
    for index, frame in enumerate(frames):
        if not isinstance(frame, list) or len(frame) != width:
            got = len(frame) if isinstance(frame, list) else type(frame).__name__
            raise ParseError(f"frame {index} has {got} values; {char_path.name} needs {width} (dt, root position "
                             f"and quaternion, then the joints)", path=path)
    try:
        values = np.array(frames, dtype=np.float64).reshape(len(frames), width)
    except (TypeError, ValueError):
        for index, frame in enumerate(frames):
            try:
                np.array(frame, dtype=np.float64)
            except (TypeError, ValueError):
                raise ParseError(f"frame {index} holds a value that is not a number", path=path) from None
        raise ParseError("frames hold values that are not numbers", path=path) from None
    finite = np.isfinite(values)
    if not finite.all():
        index = int(np.flatnonzero(~finite.all(axis=1))[0])
        raise InvalidDataError(f"frame {index} holds NaN or infinite values", path=path)
    t = values.shape[0]
    dt = values[:, 0]
    positive = dt[dt > 0]
    if t > 1 and positive.size == 0:
        raise InvalidDataError("no frame has a positive duration (dt)", path=path)
    fps = 1.0 / float(np.median(positive)) if positive.size else 30.0
    rotations = np.empty((t, skeleton.num_joints, 4))
    column = 1
    root_pos = values[:, column:column + 3]
    root_q = values[:, column + 3:column + 7]
    column += _ROOT_SIZE
    norms = np.linalg.norm(root_q, axis=-1)
    if t and norms.min() < 1e-6:
        raise InvalidDataError(f"frame {int(np.argmin(norms))} has a zero root quaternion", path=path)
    attach_root = skeleton.rest_rotations[0]
    rotations[:, 0] = quat.mul(attach_root, root_q / norms[:, None])
    root_positions = quat.rotate(attach_root, root_pos)
    z_axis = np.array([0.0, 0.0, 1.0])
    for j in range(1, skeleton.num_joints):
        kind, n = types[j], sizes[j]
        params = values[:, column:column + n]
        column += n
        if kind == "spherical":
            norms = np.linalg.norm(params, axis=-1)
            if t and norms.min() < 1e-6:
                raise InvalidDataError(f"frame {int(np.argmin(norms))} has a zero quaternion for joint "
                                       f"{skeleton.names[j]!r}", path=path)
            local = params / norms[:, None]
        elif kind == "revolute":
            local = quat.from_axis_angle(z_axis, params[:, 0])
        else:
            local = quat.identity((t,))
        rotations[:, j] = quat.mul(skeleton.rest_rotations[j], local)
    # Stand the rest pose on y = 0 (see the module docstring); the motion's own root positions are kept.
    r, p = skeleton.rest_pose
    lowest = min(float(p[:, 1].min()), float(skeleton.end_site_positions(r, p)[:, 1].min(initial=np.inf)))
    offsets = skeleton.rest_offsets.copy()
    offsets[0] = [0.0, -lowest, 0.0]
    try:
        skeleton = skeleton.with_rest(rest_offsets=offsets)
        motion = Motion(skeleton, rotations, root_positions, fps, None, path.stem)
        return to_y_up(motion, up_axis)
    except MomaError as err:
        raise err.with_path(path) from None
    except ValueError as err:  # an unknown up_axis
        raise MomaError(str(err), path=path) from None
