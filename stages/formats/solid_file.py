"""Object descriptions in ``scene.json`` and ``truth.json``: a solid and its pose
from a dict (``solid_from_dict``) and the truth reader (``read_truth``).

Dimensions follow robotics habit: a box's ``size`` is its full edge lengths, a
cylinder's ``height`` its full length along its own z axis; superquadric sizes
``a1..a3`` are half-extents. ``pose`` is ``position`` + ``euler_zyz`` (radians) or
``euler_zyz_deg``, or an explicit ``world_from_object``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.errors import ShapesilError
from stages.formats.fileformats import finite_array, read_json, resolve
from stages.geometry import superquadric as sq
from stages.geometry.poses import check_rigid, make_transform, matrix_to_zyz, zyz_to_matrix
from stages.geometry.solids import Box, Cylinder, Ellipsoid, MeshSolid, SuperquadricSolid, Union


def pose_from_dict(d, what):
    """world_from_object from {"position", "euler_zyz" | "euler_zyz_deg"} or {"world_from_object"}."""
    if not d:
        return np.eye(4)
    if "world_from_object" in d:
        return check_rigid(d["world_from_object"], f"{what}: world_from_object")
    t = finite_array(d.get("position", [0, 0, 0]), (3,), f"{what}: position")
    if "euler_zyz_deg" in d:
        ang = np.radians(finite_array(d["euler_zyz_deg"], (3,), f"{what}: euler_zyz_deg"))
    else:
        ang = finite_array(d.get("euler_zyz", [0, 0, 0]), (3,), f"{what}: euler_zyz")
    return make_transform(zyz_to_matrix(*ang), t)


def _positive(d, key, what, shape=()):
    if key not in d:
        raise ShapesilError(f"{what}: missing {key!r}")
    v = finite_array(d[key], shape, f"{what}: {key}")
    if np.any(v <= 0):
        raise ShapesilError(f"{what}: {key} must be positive")
    return v


def solid_from_dict(d, what="object", base_file=None):
    """Build a Solid from a scene's (or truth file's) object description."""
    if not isinstance(d, dict) or "type" not in d:
        raise ShapesilError(f"{what}: expected an object with a \"type\"")
    kind = d["type"]
    color = tuple(float(c) for c in d["color"]) if "color" in d else None
    pose = pose_from_dict(d.get("pose"), what)
    if kind == "superquadric":
        p = dict(d.get("params") or {})
        if "pose" in d:  # an explicit pose composes with the parameters' own
            R = pose[:3, :3] @ zyz_to_matrix(p.get("phi", 0), p.get("theta", 0), p.get("psi", 0))
            t = pose[:3, :3] @ np.array([p.get("px", 0), p.get("py", 0), p.get("pz", 0)], float) + pose[:3, 3]
            p.update(zip(("phi", "theta", "psi"), matrix_to_zyz(R)))
            p.update(zip(("px", "py", "pz"), t))
        for k in ("phi", "theta", "psi", "px", "py", "pz"):
            p.setdefault(k, 0.0)
        return SuperquadricSolid(sq.params_to_vector(p, what), color=color)
    if kind == "box":
        return Box(_positive(d, "size", what, (3,)), pose, color=color)
    if kind == "cylinder":
        return Cylinder(float(_positive(d, "radius", what)), float(_positive(d, "height", what)), pose, color=color)
    if kind == "ellipsoid":
        return Ellipsoid(_positive(d, "radii", what, (3,)), pose, color=color)
    if kind == "sphere":
        r = float(_positive(d, "radius", what))
        return Ellipsoid([r, r, r], pose, kind="sphere", spec={"radius": r}, color=color)
    if kind == "mesh":
        return _load_mesh(d, what, base_file, pose, color)
    if kind == "union":
        parts = d.get("parts") or []
        if not parts:
            raise ShapesilError(f"{what}: a union needs \"parts\"")
        return Union([solid_from_dict(p, f"{what}: part {i}", base_file) for i, p in enumerate(parts)], color=color)
    raise ShapesilError(f"{what}: unknown object type {kind!r}")


def _load_mesh(d, what, base_file, pose, color):
    import trimesh

    if "vertices" in d and "faces" in d:
        V = finite_array(d["vertices"], (None, 3), f"{what}: vertices")
        F = np.asarray(d["faces"], dtype=np.int64)
        spec = {"vertices": V.tolist(), "faces": F.tolist()}
    else:
        if "path" not in d:
            raise ShapesilError(f"{what}: a mesh needs \"path\" (or inline vertices and faces)")
        path = resolve(base_file, d["path"]) if base_file else Path(d["path"])
        if not path.is_file():
            raise ShapesilError(f"{what}: mesh file {path}: no such file")
        try:
            m = trimesh.load(str(path), force="mesh")
        except Exception as exc:  # trimesh raises many types
            raise ShapesilError(f"{what}: cannot read mesh {path} ({exc})") from None
        V, F = np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)
        spec = {"vertices": V.tolist(), "faces": F.tolist()}  # truth files stay self-contained
    if len(F) < 4:
        raise ShapesilError(f"{what}: mesh has fewer than 4 faces")
    scale = float(d.get("scale", 1.0))
    V = V * scale
    return MeshSolid(V, F, pose, spec={**spec, "scale": 1.0}, color=color)


def read_truth(path):
    """Read a truth.json (a simulated capture's ground truth).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    solid : Solid
        With ``contains(points)``, ``volume``, ``mesh()``, ``equivalent_superquadric()``.
    doc : dict
        The document.
    """
    doc = read_json(path, "truth")
    return solid_from_dict(doc["object"], f"{path}: object", path), doc
