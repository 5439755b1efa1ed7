"""``grasps.json`` (``shapesil.grasps/1``) and conversions to other grasp conventions.

A grasps file holds the superquadric and the gripper it was planned for, the
support plane, what the quality assumes, and ``grasps`` best first, each with
``world_from_grasp`` (gripper frame: z approach, y closing, x = y x z, origin
midway between the finger pads), ``width`` (expected contact width), ``opening``
(pre-grasp width), ``approach_distance`` (pre-grasp stand-off along -z),
``retreat`` (direction, distance), ``quality`` (estimated success probability),
``contacts`` and ``normals`` (outward, at the contacts), and with a hand-eye
calibration or a TCP the flange targets (``base_from_flange``).

Conversions (all lengths in the file's units unless said):

* ``to_gpd``: GPD's GraspConfig: ``position`` the hand's base (bottom), rotation
  ``[approach, binormal, axis]`` = ``[z, y, -x]``;
* ``to_contact_graspnet``: Contact-GraspNet's pose: x = baseline (closing), z =
  approach, origin ``d`` behind the contacts' midpoint along the approach
  (Panda: d = 0.1034 m), i.e. ``world_from_grasp @ [Rz(90 deg) | (0, 0, -d)]``;
* ``moveit_grasps``: ``moveit_msgs/Grasp`` messages (as dicts, metres), written
  as YAML or JSON by ``write_moveit``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from stages.errors import ShapesilError
from stages.formats.fileformats import clean_float, format_string, read_json, write_bytes
from stages.formats.gripper_file import length_factor
from stages.geometry import superquadric as sq
from stages.geometry.poses import invert, make_transform, rot_z

QUALITY_MEANING = (
    "estimated probability that the grasp holds the object: the fraction of perturbed trials (gripper pose off by "
    "the stated RMS errors, the superquadric's pose and sizes off by amounts that grow as the reconstruction's "
    "confidence falls, friction mu ~ N(mean, sd)) in which the closing line meets the superquadric, both contact "
    "normals lie in the friction cone, the contact width is at most the opening - 4 mm, neither finger nor the palm "
    "touches it on the way in and every gripper corner stays 2 mm above the support plane; times the chance that "
    "the superquadric describes the object at all (model_trust = 0.5 + 0.5 confidence). 0.5 and above: confident.")

FRAME = ("gripper frame: z = approach (palm towards the object), y = closing, x = y x z, origin midway between the "
         "finger pads; fingertips at z = +pad_length/2; turning a grasp by 180 deg about its z gives the same grasp")


def _r(v):
    return [clean_float(c, 10) for c in np.asarray(v, float).ravel()]


def _mat(T):
    return [[clean_float(c, 12) for c in row] for row in np.asarray(T, float)]


def _grasp_entry(gr):
    out = {
        "rank": gr["rank"],
        "quality": round(float(gr["quality"]), 4),
        "kind": gr["kind"],
        "world_from_grasp": _mat(gr["world_from_grasp"]),
        "width": clean_float(gr["width"], 10),
        "opening": clean_float(gr["opening"], 10),
        "approach_distance": clean_float(gr["approach_distance"], 10),
        "approach": _r(gr["approach"]),
        "closing": _r(gr["closing"]),
        "pregrasp_world_from_grasp": _mat(gr["pregrasp_world_from_grasp"]),
        "retreat": {"direction": _r(gr["retreat"]["direction"]), "distance": clean_float(gr["retreat"]["distance"], 10)},
        "contacts": [_r(c) for c in gr["contacts"]],
        "normals": [_r(n) for n in gr["normals"]],
        "depth": clean_float(gr["depth"], 10),
        "normal_angle_deg": round(float(gr["normal_angle_deg"]), 3),
        "trials": gr["trials"],
    }
    if "part" in gr:
        out["part"] = int(gr["part"])
    if "flange" in gr:
        out["flange"] = {k: _mat(v) for k, v in gr["flange"].items()}
    return out


def grasps_document(plan, gripper, x, units, superquadric=None, plane=None, plane_source=None, options=None,
                    flange=None):
    """The ``grasps.json`` document of a plan.

    Parameters
    ----------
    plan : Plan
        What ``stages.grasp.plan_grasps`` returned.
    gripper : Gripper
        The gripper it was planned for.
    x : (11,) or (K, 11) float array
        The superquadric, or its K parts: then ``superquadric.params`` is the largest
        part's and ``superquadric.parts`` lists every part's (a grasp's ``part`` indexes it).
    units : str
        Its length unit (the plan's).
    superquadric : str or Path, optional
        The superquadric.json it came from, recorded.
    plane : (4,) float array, optional
        The support plane used.
    plane_source : str, optional
        Where the plane came from (views.json, a flag).
    options : dict, optional
        The options it was planned with, recorded.
    flange : dict, optional
        ``flange_from_grasp``, ``world_from_base``, ``tcp_source``, ``handeye``: adds flange targets.

    Returns
    -------
    dict
        Ready for ``write_json``; read it back with ``read_grasps``.
    """
    from stages.formats.superquadric_file import as_parts, largest_part

    X = as_parts(x)
    block = {"file": str(superquadric) if superquadric else None, "params": sq.vector_to_params(X[largest_part(X)])}
    if len(X) > 1:
        block["parts"] = [sq.vector_to_params(xk) for xk in X]
    doc = {
        "format": format_string("grasps"),
        "units": units,
        "superquadric": block,
        "gripper": gripper.to_dict(),
        "frame": FRAME,
        "support_plane": None if plane is None else _r(plane),
        "support_plane_source": plane_source,
        "message": plan.message,
        "quality_meaning": QUALITY_MEANING,
        "uncertainty": plan.uncertainty.to_dict(units),
        "candidates": plan.candidates,
        "rejected": plan.rejected,
        "time_s": round(plan.time_s, 6),
        "grasps": [_grasp_entry(g) for g in plan.grasps],
    }
    if flange is not None:
        doc["flange"] = {"flange_from_grasp": _mat(flange["flange_from_grasp"]),
                         "world_from_base": _mat(flange["world_from_base"]),
                         "tcp_source": flange["tcp_source"], "handeye": flange["handeye"]}
    if options is not None:
        doc["options"] = options
    return doc


def read_grasps(path):
    """Read a grasps.json.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    dict
        The validated document; each grasp's matrices also as arrays under ``_T``.
    """
    doc = read_json(path, "grasps")
    for g in doc["grasps"]:
        g["_T"] = np.asarray(g["world_from_grasp"], float)
    return doc


# --- other conventions ----------------------------------------------------------------------

def to_gpd(world_from_grasp, gripper):
    """GPD GraspConfig fields: position (hand base), approach, binormal (closing), axis (= approach x binormal)."""
    T = np.asarray(world_from_grasp, float)
    x, y, z, o = T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3]
    return {"position": o + z * gripper.palm_face, "approach": z, "binormal": y, "axis": -x,
            "top": o + z * (gripper.pad_length / 2)}


def to_contact_graspnet(world_from_grasp, d=0.1034):
    """Contact-GraspNet's grasp pose (x = closing baseline, z = approach, origin d behind the contact midpoint)."""
    return np.asarray(world_from_grasp, float) @ make_transform(rot_z(math.pi / 2), [0.0, 0.0, -d])


def _pose_msg(T):
    """geometry_msgs/Pose of a (4, 4)."""
    R = np.asarray(T, float)[:3, :3]
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    t = np.asarray(T, float)[:3, 3]
    return {"position": {"x": float(t[0]), "y": float(t[1]), "z": float(t[2])},
            "orientation": {"x": x, "y": y, "z": z, "w": w}}


def moveit_grasps(doc, gripper, flange_from_grasp, world_from_base, units, frame_id="world"):
    """``moveit_msgs/Grasp`` messages (dicts, metres) for a grasps document.

    ``grasp_pose`` is the pose of the gripper's MoveIt parent link (the flange),
    ``world_from_grasp @ grasp_from_flange``, in ``frame_id``: shapesil's world, or
    the robot base when ``world_from_base`` is given; the approach and retreat
    directions are in ``frame_id`` too. Finger joints follow the gripper file's
    ``moveit`` block (linear in the opening); the grasp posture closes 10 mm past
    the contact width so the fingers squeeze.
    """
    mv = gripper.moveit or {}
    joints = list(mv.get("finger_joints") or [])
    if not joints:
        raise ShapesilError(f"--moveit: the gripper {gripper.name!r} names no MoveIt finger joints "
                            "(add \"moveit\": {\"finger_joints\": [...]} to the gripper file)")
    j_open, j_closed = float(mv.get("joint_open", gripper.max_opening / 2)), float(mv.get("joint_closed", 0.0))
    k = length_factor(units, "m", "grasps")
    base_from_world = invert(world_from_base) if world_from_base is not None else np.eye(4)
    grasp_from_flange = invert(flange_from_grasp)
    g_m = gripper.in_units(units)

    def joint(opening):
        return j_closed + (j_open - j_closed) * float(opening) / g_m.max_opening

    def posture(opening):
        return {"joint_names": joints, "points": [{"positions": [joint(opening)] * len(joints),
                                                   "time_from_start": {"secs": 1, "nsecs": 0}}]}

    out = []
    for g in doc["grasps"]:
        T = base_from_world @ np.asarray(g["world_from_grasp"], float) @ grasp_from_flange
        T[:3, 3] *= k
        approach = base_from_world[:3, :3] @ np.asarray(g["approach"], float)
        retreat = base_from_world[:3, :3] @ np.asarray(g["retreat"]["direction"], float)
        d_app, d_ret = g["approach_distance"] * k, g["retreat"]["distance"] * k

        def vec(v):
            return {"header": {"frame_id": frame_id}, "vector": {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}}

        out.append({
            "id": f"shapesil_{g['rank']}",
            "pre_grasp_posture": posture(g["opening"]),
            "grasp_posture": posture(max(0.0, g["width"] - 0.01 / k)),   # squeeze 10 mm past the contacts
            "grasp_pose": {"header": {"frame_id": frame_id}, "pose": _pose_msg(T)},
            "grasp_quality": float(g["quality"]),
            "pre_grasp_approach": {"direction": vec(approach), "desired_distance": d_app, "min_distance": 0.5 * d_app},
            "post_grasp_retreat": {"direction": vec(retreat), "desired_distance": d_ret, "min_distance": 0.5 * d_ret},
            "max_contact_force": 0.0,
            "allowed_touch_objects": [],
        })
    return {"grasps": out}


def _is_block(v):
    return (isinstance(v, dict) and v) or (isinstance(v, list) and any(isinstance(x, (dict, list)) for x in v))


def _yaml(value, indent=0):
    """Block-style YAML of dicts and lists of dicts (scalars and lists of scalars inline)."""
    pad = "  " * indent
    lines = []
    if isinstance(value, dict):
        for k, v in value.items():
            if isinstance(v, dict) and v:
                lines.append(f"{pad}{k}:\n" + _yaml(v, indent + 1))
            elif _is_block(v):
                lines.append(f"{pad}{k}:\n" + _yaml(v, indent))
            else:
                lines.append(f"{pad}{k}: {_scalar(v)}")
    else:
        for v in value:
            lines.append(f"{pad}- " + (_yaml(v, indent + 1).lstrip() if _is_block(v) else _scalar(v)))
    return "\n".join(lines)


def _scalar(v):
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_scalar(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{}"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if v is None:
        return "null"
    return json.dumps(str(v))


def write_moveit(path, moveit_doc):
    """Write MoveIt grasps as YAML (.yaml, .yml) or JSON (anything else), atomically."""
    path = Path(path)
    if path.suffix.lower() in (".yaml", ".yml"):
        text = "# moveit_msgs/Grasp messages from shapesil grasp (metres)\n" + _yaml(moveit_doc) + "\n"
    else:
        text = json.dumps(moveit_doc, indent=2) + "\n"
    write_bytes(path, text.encode())
