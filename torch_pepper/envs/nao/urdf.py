"""A primitive-geometry NAO H25 V5 URDF, generated from the package's ``nao_facts.json``.

The numbers (joint origins, axes, limits, efforts, velocities; link masses, inertial
origins and inertia tensors) are those of the official NAO URDF as recorded in
``torch_pepper/data/nao_facts.json`` (see its ``source``/``notes`` fields). The meshes of
that URDF are not usable, so every link here gets primitive geometry:

- torso: a box; head: a sphere; thighs, tibias, upper arms, forearms: capsules;
  hands: boxes; the small connector links (neck, pelvis, hip, ankle-pitch, shoulder,
  elbow, gripper) have a small visual sphere and no collision shape;
- the feet (``l_ankle``/``r_ankle``) are flat boxes ``FOOT_SIZE`` = 0.16 x 0.09 x 0.025 m
  whose underside is the sole plane (0.04511 m below the ankle), centred over the
  force-sensor pattern (the facts' ``foot_geometry_hints.estimate_sole_box``).

Masses below ``MASS_FLOOR`` (5 g; the ~2e-5 kg gripper links) are raised to it, with the
inertia of a solid 1 cm sphere of that mass. The sole and gaze frames of the facts are not
emitted as links (zero-mass links are a nuisance in pybullet); :data:`SOLE_OFFSET` gives
the sole frame in the ankle link and the env computes sole points from the ankle link.
No ``<mimic>`` is written (pybullet ignores it): the env commands RHipYawPitch equal to
LHipYawPitch.

Public: :func:`load_facts`, :func:`nao_urdf`, :func:`temporary_urdf`, :func:`standing_posture`,
:func:`foot_box_center`, :data:`JOINT_NAMES`, :data:`FOOT_SIZE`, :data:`SOLE_OFFSET`.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections.abc import Iterator
from functools import lru_cache
from importlib import resources

__all__ = [
    "FOOT_SIZE",
    "JOINT_NAMES",
    "MASS_FLOOR",
    "SOLE_OFFSET",
    "foot_box_center",
    "load_facts",
    "nao_urdf",
    "standing_posture",
    "temporary_urdf",
]

MASS_FLOOR = 0.005
"""kg: the smallest link mass written to the URDF (the grippers weigh ~2e-5 kg)."""

FOOT_SIZE = (0.16, 0.09, 0.025)
"""m: length (x), width (y), thickness (z) of the foot boxes."""

SOLE_OFFSET = 0.04511
"""m: the sole plane lies this far below the ankle link frame (``LLeg_effector_fixedjoint``)."""


@lru_cache(maxsize=1)
def _facts_text() -> str:
    return resources.files("torch_pepper").joinpath("data/nao_facts.json").read_text()


def load_facts() -> dict:
    """The NAO numbers shipped with the package (a fresh dict each call)."""
    return json.loads(_facts_text())


JOINT_NAMES: tuple[str, ...] = tuple(j["name"] for j in load_facts()["joints"])
"""The 26 actuated joints in the facts' (NAOqi "Body") order; the env's action order."""


def standing_posture(facts: dict | None = None) -> dict[str, float]:
    """The facts' ``StandInit_like`` posture (rad; LHand/RHand are 0..1 open ratios)."""
    facts = load_facts() if facts is None else facts
    return dict(facts["standing_postures"]["StandInit_like"]["values"])


def foot_box_center(side: str, facts: dict | None = None) -> tuple[float, float, float]:
    """Centre of the foot box in the ankle link frame (``side`` = "l" or "r")."""
    facts = load_facts() if facts is None else facts
    hint = facts["foot_geometry_hints"]["estimate_sole_box"]
    sole = facts["foot_geometry_hints"].get("sole_below_ankle_m", SOLE_OFFSET)
    sign = 1.0 if side == "l" else -1.0
    return (float(hint["center_x"]), sign * float(hint["center_y_outward"]), -sole + FOOT_SIZE[2] / 2)


def _f(x: float) -> str:
    return repr(float(x))


def _xyz(v) -> str:
    return " ".join(_f(x) for x in v)


# per-link geometry: (kind, params, origin_xyz, origin_rpy, collide, material)
_HALF_PI = math.pi / 2


def _geometry(name: str, facts: dict) -> list[tuple]:
    side = "l" if name.startswith(("L", "l_")) else "r"
    white, grey, blue, orange = "white", "grey", "blue", "orange"
    if name == "torso":
        return [("box", (0.075, 0.12, 0.16), (-0.008, 0.0, 0.035), (0, 0, 0), True, white)]
    if name == "Head":
        return [("sphere", (0.065,), (0.0, 0.0, 0.055), (0, 0, 0), True, white)]
    if name in ("LThigh", "RThigh"):
        return [("capsule", (0.028, 0.044), (0.0, 0.0, -0.05), (0, 0, 0), True, white)]
    if name in ("LTibia", "RTibia"):
        return [("capsule", (0.025, 0.053), (0.0, 0.0, -0.0515), (0, 0, 0), True, white)]
    if name in ("l_ankle", "r_ankle"):
        return [("box", FOOT_SIZE, foot_box_center(side, facts), (0, 0, 0), True, blue if side == "l" else orange)]
    if name in ("LBicep", "RBicep"):
        return [("capsule", (0.024, 0.057), (0.0525, 0.0, 0.0), (0, _HALF_PI, 0), True, white)]
    if name in ("LForeArm", "RForeArm"):
        return [("capsule", (0.02, 0.016), (0.028, 0.0, 0.0), (0, _HALF_PI, 0), True, white)]
    if name in ("l_wrist", "r_wrist"):
        return [("box", (0.06, 0.04, 0.03), (0.035, 0.0, 0.0), (0, 0, 0), True, grey)]
    # connector links: visual only
    return [("sphere", (0.018,), (0.0, 0.0, 0.0), (0, 0, 0), False, grey)]


def _shape_xml(kind: str, params: tuple) -> str:
    if kind == "box":
        return f'<box size="{_xyz(params)}"/>'
    if kind == "sphere":
        return f'<sphere radius="{_f(params[0])}"/>'
    if kind == "capsule":
        return f'<capsule radius="{_f(params[0])}" length="{_f(params[1])}"/>'
    raise ValueError(kind)


_MATERIALS = {
    "white": (0.92, 0.92, 0.92, 1.0),
    "grey": (0.45, 0.45, 0.5, 1.0),
    "blue": (0.2, 0.4, 0.9, 1.0),
    "orange": (0.95, 0.55, 0.15, 1.0),
}


def _link_xml(name: str, spec: dict, facts: dict) -> str:
    mass = float(spec["mass"])
    inertia = dict(spec["inertia"])
    if mass < MASS_FLOOR:
        mass = MASS_FLOOR
        i_s = 0.4 * mass * 0.01**2
        inertia = {"ixx": i_s, "iyy": i_s, "izz": i_s, "ixy": 0.0, "ixz": 0.0, "iyz": 0.0}
    lines = [f'  <link name="{name}">', "    <inertial>"]
    lines.append(
        f'      <origin xyz="{_xyz(spec["inertial_origin_xyz"])}" '
        f'rpy="{_xyz(spec.get("inertial_origin_rpy", (0, 0, 0)))}"/>'
    )
    lines.append(f'      <mass value="{_f(mass)}"/>')
    lines.append(
        "      <inertia "
        + " ".join(f'{k}="{_f(inertia[k])}"' for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz"))
        + "/>"
    )
    lines.append("    </inertial>")
    for kind, params, xyz, rpy, collide, material in _geometry(name, facts):
        shape = _shape_xml(kind, params)
        origin = f'<origin xyz="{_xyz(xyz)}" rpy="{_xyz(rpy)}"/>'
        lines.append(
            f"    <visual>{origin}<geometry>{shape}</geometry>"
            f'<material name="{material}"/></visual>'
        )
        if collide:
            lines.append(f"    <collision>{origin}<geometry>{shape}</geometry></collision>")
    lines.append("  </link>")
    return "\n".join(lines)


def nao_urdf(facts: dict | None = None) -> str:
    """The NAO URDF text (26 revolute joints, 28 links, torso as root).

    >>> text = nao_urdf()
    >>> text.count('type="revolute"')
    26
    """
    facts = load_facts() if facts is None else facts
    joints = facts["joints"]
    used = {facts["root_link"]}
    for j in joints:
        used.add(j["parent"])
        used.add(j["child"])
    out = ['<?xml version="1.0"?>', f'<robot name="{facts.get("robot_name", "nao")}_primitive">']
    for mname, rgba in _MATERIALS.items():
        out.append(f'  <material name="{mname}"><color rgba="{_xyz(rgba)}"/></material>')
    # root first, then children in joint order
    order = [facts["root_link"]] + [j["child"] for j in joints]
    for name in order:
        out.append(_link_xml(name, facts["links"][name], facts))
    for j in joints:
        if j["type"] != "revolute":
            raise ValueError(f"unexpected joint type {j['type']!r} for {j['name']}")
        out.append(
            f'  <joint name="{j["name"]}" type="revolute">'
            f'<parent link="{j["parent"]}"/><child link="{j["child"]}"/>'
            f'<origin xyz="{_xyz(j["origin_xyz"])}" rpy="{_xyz(j["origin_rpy"])}"/>'
            f'<axis xyz="{_xyz(j["axis"])}"/>'
            f'<limit lower="{_f(j["lower"])}" upper="{_f(j["upper"])}" '
            f'effort="{_f(j["effort"])}" velocity="{_f(j["velocity"])}"/></joint>'
        )
    out.append("</robot>")
    return "\n".join(out) + "\n"


@contextlib.contextmanager
def temporary_urdf(facts: dict | None = None) -> Iterator[str]:
    """Context manager: a temporary URDF file path, removed on exit (for ``loadURDF``)."""
    fd, path = tempfile.mkstemp(prefix="nao_", suffix=".urdf")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(nao_urdf(facts))
        yield path
    finally:
        with contextlib.suppress(OSError):
            os.remove(path)
