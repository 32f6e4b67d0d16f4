"""Small ASCII FBX files written by the tests: what FBX makes hard (axes, units, pre-rotation, a take that
starts above zero, namespaces, helper nulls), without any data files."""

from __future__ import annotations

TICKS = 46_186_158_000  # FBX time units per second


def ascii_fbx(*, z_up: bool = True, unit_cm: float = 1.0, take: tuple[float, float] = (1.0, 2.0),
              pre_rotation_x: float = 90.0, prefix: str = "ns:", time_mode: int = 6) -> str:
    """A skeleton ``Hips -> Spine -> Head`` (LimbNodes) with a helper null under the hips and a separate
    ``ik_foot_root`` bone at the scene root.

    Lengths are given in file units of ``unit_cm`` centimetres (``UnitScaleFactor``): the hips stand 100 units
    up, the spine 50 above them, the head 30 along the spine's local Y (Z-up) or -Z (Y-up) axis, which the
    spine's ``PreRotation`` of ``pre_rotation_x`` degrees about X turns upward. The hips' translation is
    keyed from 100 to 110 units up over the take ``take`` (seconds). ``time_mode`` 6 is 30 fps.
    """
    up = (lambda h: (0.0, 0.0, h)) if z_up else (lambda h: (0.0, h, 0.0))
    head = (0.0, 30.0, 0.0) if z_up else (0.0, 0.0, -30.0)
    if z_up:
        axes = [("UpAxis", 2), ("UpAxisSign", 1), ("FrontAxis", 1), ("FrontAxisSign", -1), ("CoordAxis", 0),
                ("CoordAxisSign", 1)]
    else:
        axes = [("UpAxis", 1), ("UpAxisSign", 1), ("FrontAxis", 2), ("FrontAxisSign", 1), ("CoordAxis", 0),
                ("CoordAxisSign", 1)]
    settings = "\n".join(f'  P: "{k}", "int", "Integer", "",{v}' for k, v in axes)
    t0, t1 = int(round(take[0] * TICKS)), int(round(take[1] * TICKS))
    hip0, hip1 = up(100.0), up(110.0)

    def model(uid, name, kind, t, extra=""):
        return (f' Model: {uid}, "Model::{name}", "{kind}" {{\n  Version: 232\n  Properties70:  {{\n'
                f'   P: "Lcl Translation", "Lcl Translation", "", "A",{t[0]},{t[1]},{t[2]}\n{extra}  }}\n }}\n')

    def limb(uid):
        return f' NodeAttribute: {uid}, "NodeAttribute::", "LimbNode" {{\n  TypeFlags: "Skeleton"\n }}\n'

    pre = (f'   P: "RotationActive", "bool", "", "",1\n'
           f'   P: "PreRotation", "Vector3D", "Vector", "",{pre_rotation_x},0,0\n')
    objects = "".join([
        model(1, prefix + "Hips", "LimbNode", hip0), model(2, prefix + "Spine", "LimbNode", up(50.0), pre),
        model(3, prefix + "Head", "LimbNode", head), model(4, prefix + "Helper", "Null", up(5.0)),
        model(5, "ik_foot_root", "LimbNode", (0.0, 0.0, 0.0)),
        limb(11), limb(12), limb(13), limb(15),
        f' AnimationStack: 100, "AnimStack::Take 001", "" {{\n  Properties70:  {{\n'
        f'   P: "LocalStart", "KTime", "Time", "",{t0}\n   P: "LocalStop", "KTime", "Time", "",{t1}\n'
        f'   P: "ReferenceStart", "KTime", "Time", "",{t0}\n   P: "ReferenceStop", "KTime", "Time", "",{t1}\n'
        '  }\n }\n',
        ' AnimationLayer: 101, "AnimLayer::BaseLayer", "" {\n }\n',
        ' AnimationCurveNode: 102, "AnimCurveNode::T", "" {\n  Properties70:  {\n'
        + "".join(f'   P: "d|{a}", "Number", "", "A",{hip0[k]}\n' for k, a in enumerate("XYZ")) + '  }\n }\n',
    ] + [f' AnimationCurve: {200 + k}, "AnimCurve::", "" {{\n  Default: {hip0[k]}\n  KeyVer: 4009\n'
         f'  KeyTime: *2 {{\n   a: {t0},{t1}\n  }}\n  KeyValueFloat: *2 {{\n   a: {hip0[k]},{hip1[k]}\n  }}\n'
         '  KeyAttrFlags: *1 {\n   a: 8456\n  }\n  KeyAttrDataFloat: *4 {\n   a: 0,0,255790911,0\n  }\n'
         '  KeyAttrRefCount: *1 {\n   a: 2\n  }\n }\n' for k in range(3)])
    links = [("OO", 1, 0), ("OO", 2, 1), ("OO", 3, 2), ("OO", 4, 1), ("OO", 5, 0), ("OO", 11, 1), ("OO", 12, 2),
             ("OO", 13, 3), ("OO", 15, 5), ("OO", 101, 100), ("OO", 102, 101), ("OP", 102, 1, "Lcl Translation"),
             ("OP", 200, 102, "d|X"), ("OP", 201, 102, "d|Y"), ("OP", 202, 102, "d|Z")]
    connections = "\n".join(f' C: "{c[0]}",{c[1]},{c[2]}' + (f', "{c[3]}"' if len(c) > 3 else "") for c in links)
    return (f'; FBX 7.4.0 project file\nFBXHeaderExtension:  {{\n FBXHeaderVersion: 1003\n FBXVersion: 7400\n}}\n'
            f'GlobalSettings:  {{\n Version: 1000\n Properties70:  {{\n{settings}\n'
            f'  P: "UnitScaleFactor", "double", "Number", "",{unit_cm}\n'
            f'  P: "OriginalUnitScaleFactor", "double", "Number", "",{unit_cm}\n'
            f'  P: "TimeMode", "enum", "", "",{time_mode}\n }}\n}}\n'
            f'Objects:  {{\n{objects}}}\nConnections:  {{\n{connections}\n}}\n')
