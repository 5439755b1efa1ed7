"""``gripper.json`` (``shapesil.gripper/1``): a parallel-jaw gripper's geometry, and
the built-in presets.

Lengths in metres. The gripper frame: z is the approach direction (from the palm
towards the object), y the closing direction, x = y x z, the origin midway between
the finger pads. The fingertips are at z = +pad_length/2; each finger is the box

    |x| <= finger_width / 2,   opening/2 <= |y| <= opening/2 + finger_thickness,
    pad_length/2 - finger_length <= z <= pad_length/2

and the palm is the box ``palm = [x, y, z]`` (full sizes) centred on the z axis
behind the fingers: pad_length/2 - finger_length - palm[2] <= z <= pad_length/2 -
finger_length.

Optional: ``flange_from_grasp`` (4x4, metres): the gripper frame in the robot's
flange frame (the tool centre point, TCP), used for flange targets and MoveIt;
``moveit``: ``parent_link`` (the link MoveIt's ``grasp_pose`` is the pose of) and
``finger_joints`` with the joint value at full opening (``joint_open``) and closed
(``joint_closed``), linear in the opening between them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from stages.errors import ShapesilError
from stages.formats.fileformats import LENGTH_UNITS, format_string, normalise_units, read_json
from stages.geometry.poses import check_rigid, make_transform, rot_z

LENGTHS = ("max_opening", "min_opening", "finger_length", "finger_width", "finger_thickness", "pad_length")
UNIT_METRES = LENGTH_UNITS  # the one table of length units


@dataclass(frozen=True)
class Gripper:
    """A parallel-jaw gripper (see the module docstring); lengths in ``units``."""

    name: str
    max_opening: float
    finger_length: float
    finger_width: float
    finger_thickness: float
    pad_length: float
    palm: tuple                      # (x, y, z) full sizes
    min_opening: float = 0.0
    flange_from_grasp: np.ndarray | None = field(default=None, compare=False)
    moveit: dict | None = field(default=None, compare=False)
    description: str = ""
    units: str = "m"

    def in_units(self, units):
        """The same gripper with lengths in ``units`` (m, cm or mm)."""
        k = length_factor(self.units, units, "gripper")
        if k == 1.0:
            return replace(self, units=units)
        T = None
        if self.flange_from_grasp is not None:
            T = np.array(self.flange_from_grasp, float)
            T[:3, 3] *= k
        return replace(self, units=units, palm=tuple(k * p for p in self.palm), flange_from_grasp=T,
                       **{n: k * getattr(self, n) for n in LENGTHS})

    @property
    def palm_face(self):
        """z of the palm's front face (where the fingers start), gripper frame."""
        return self.pad_length / 2 - self.finger_length

    def to_dict(self):
        d = {"format": format_string("gripper"), "name": self.name, "units": self.units}
        if self.description:
            d["description"] = self.description
        for n in LENGTHS:
            d[n] = float(getattr(self, n))
        d["palm"] = [float(p) for p in self.palm]
        if self.flange_from_grasp is not None:
            d["flange_from_grasp"] = np.asarray(self.flange_from_grasp, float).tolist()
        if self.moveit:
            d["moveit"] = dict(self.moveit)
        return d


def length_factor(src, dst, what="lengths"):
    """Factor turning lengths in ``src`` units into ``dst`` units (m, cm, mm)."""
    src, dst = normalise_units(src, what), normalise_units(dst, what)
    if src == dst:
        return 1.0
    if src not in UNIT_METRES or dst not in UNIT_METRES:
        raise ShapesilError(f"{what}: cannot convert {src!r} to {dst!r} (known units: {', '.join(UNIT_METRES)})")
    return UNIT_METRES[src] / UNIT_METRES[dst]


def _panda_tcp():
    # panda_link8 -> panda_hand: -45 deg about z; panda_hand -> between the fingertip pads: 0.1034 m along z
    return make_transform(rot_z(-math.pi / 4), [0.0, 0.0, 0.1034])


# Approximate geometry of common grippers (measure yours and write a gripper file for precise work).
PRESETS = {
    "panda": dict(
        description="Franka Emika Panda hand (approximate): 80 mm stroke, 20 mm wide pads",
        max_opening=0.08, finger_length=0.05, finger_width=0.02, finger_thickness=0.012, pad_length=0.02,
        palm=(0.065, 0.205, 0.06), flange_from_grasp=_panda_tcp(),
        moveit={"parent_link": "panda_link8", "finger_joints": ["panda_finger_joint1", "panda_finger_joint2"],
                "joint_open": 0.04, "joint_closed": 0.0}),
    "robotiq-2f85": dict(
        description="Robotiq 2F-85 (approximate, treated as parallel jaws)",
        max_opening=0.085, finger_length=0.045, finger_width=0.022, finger_thickness=0.012, pad_length=0.03,
        palm=(0.075, 0.15, 0.09), flange_from_grasp=make_transform(None, [0.0, 0.0, 0.15]),
        moveit={"parent_link": "robotiq_arg2f_base_link", "finger_joints": ["finger_joint"],
                "joint_open": 0.0, "joint_closed": 0.8}),
    "robotiq-2f140": dict(
        description="Robotiq 2F-140 (approximate, treated as parallel jaws)",
        max_opening=0.14, finger_length=0.06, finger_width=0.027, finger_thickness=0.012, pad_length=0.04,
        palm=(0.08, 0.2, 0.1), flange_from_grasp=make_transform(None, [0.0, 0.0, 0.21]),
        moveit={"parent_link": "robotiq_arg2f_base_link", "finger_joints": ["finger_joint"],
                "joint_open": 0.0, "joint_closed": 0.7}),
}
DEFAULT_GRIPPER = "panda"


def preset(name=DEFAULT_GRIPPER):
    """A built-in gripper by name.

    Parameters
    ----------
    name : str, optional
        One of ``PRESETS`` (default "panda").

    Returns
    -------
    Gripper
        In metres.
    """
    if name not in PRESETS:
        raise ShapesilError(f"unknown gripper {name!r} (built in: {', '.join(PRESETS)}; or give a gripper.json)")
    return Gripper(name=name, **PRESETS[name])


def gripper_from_dict(doc, source="gripper"):
    """A Gripper from a validated ``shapesil.gripper/1`` document (lengths in its ``units``)."""
    units = doc.get("units", "m")
    vals = {n: float(doc[n]) for n in LENGTHS if n in doc}
    palm = tuple(float(p) for p in doc["palm"])
    g = Gripper(name=str(doc.get("name", "gripper")), palm=palm, description=str(doc.get("description", "")),
                units=units, moveit=doc.get("moveit"),
                flange_from_grasp=(check_rigid(doc["flange_from_grasp"], f"{source}: flange_from_grasp")
                                   if doc.get("flange_from_grasp") is not None else None), **vals)
    check_gripper(g, source)
    return g


def check_gripper(g, source="gripper"):
    if g.min_opening >= g.max_opening:
        raise ShapesilError(f"{source}: min_opening ({g.min_opening:g}) must be below max_opening ({g.max_opening:g})")
    if g.pad_length > g.finger_length:
        raise ShapesilError(f"{source}: pad_length ({g.pad_length:g}) is longer than the finger ({g.finger_length:g})")
    if g.moveit is not None and len(g.moveit.get("finger_joints") or []) == 0:
        raise ShapesilError(f"{source}: moveit.finger_joints must name at least one joint")


def read_gripper(path):
    """Read a gripper.json (``shapesil.gripper/1``).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    Gripper
        In metres, whatever the file's unit.
    """
    doc = read_json(path, "gripper")
    return gripper_from_dict(doc, str(path)).in_units("m")


def load_gripper(spec):
    """A Gripper (metres) from a preset name or a gripper.json path; None gives the default preset."""
    if spec is None:
        return preset()
    if str(spec) in PRESETS:
        return preset(str(spec))
    return read_gripper(spec)
