"""Where to put the camera: viewing poses around an object, and the flange targets.

The thesis's hardware views were neither mutually orthogonal nor centred on the
object, and that was its main error source. By default we plan three viewing
directions that are mutually orthogonal *and* all come from above the table: unit
vectors at elevation ``atan(1/sqrt(2)) = 35.26 deg`` and azimuths 120 deg apart are
pairwise orthogonal. Each camera looks at the target, so the target projects to
the principal point and the object sits centred in every frame.

Frames (see CONVENTIONS): ``world_from_camera`` is what we plan; the robot is
commanded with ``base_from_flange = base_from_world @ world_from_camera @
camera_from_flange``, where ``flange_from_camera`` comes from ``handeye.json``.
The workspace check runs on the flange target in the robot's own unit, mm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from stages.errors import ShapesilError
from stages.geometry.poses import ORTHO_ELEVATION_DEG, invert, look_at
from stages.stage_options import option

__all__ = [
    "ORTHO_ELEVATION_DEG", "PlannedView", "Workspace", "plan_views", "default_azimuth0",
    "flange_target", "viewing_direction", "retry_offsets", "plan_in_workspace", "target_from_overview",
]


@dataclass
class PlannedView:
    """One planned camera pose. ``world_from_camera`` is (4, 4) in the calibration's unit."""

    name: str
    azimuth_deg: float | None
    elevation_deg: float | None
    world_from_camera: np.ndarray

    def to_dict(self):
        return {"name": self.name, "azimuth_deg": self.azimuth_deg, "elevation_deg": self.elevation_deg,
                "world_from_camera": np.asarray(self.world_from_camera).tolist()}


def viewing_direction(azimuth_deg, elevation_deg):
    """(3,) unit vector from the target towards the camera (world frame, z up)."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


def view_pose(target, distance, azimuth_deg, elevation_deg, up=(0.0, 0.0, 1.0)):
    """world_from_camera (4, 4): camera on the sphere around ``target``, looking at it."""
    target = np.asarray(target, dtype=float)
    eye = target + distance * viewing_direction(azimuth_deg, elevation_deg)
    return look_at(eye, target, up)


def plan_views(target, distance, n_views=3, azimuth0_deg=0.0, elevation_deg=ORTHO_ELEVATION_DEG):
    """``n_views`` PlannedViews on a ring around ``target`` (3,), ``distance`` away.

    Azimuths are ``azimuth0 + k * 360 / n``; with the default elevation and three
    views the viewing directions are mutually orthogonal. More views keep the
    same elevation and spread evenly in azimuth.
    """
    target = _vec3(target, "target")
    if not (isinstance(n_views, int) and n_views >= 3):
        raise ShapesilError(f"--views: need at least 3 views, got {n_views}")
    if not (math.isfinite(distance) and distance > 0):
        raise ShapesilError(f"--distance: must be a positive number, got {distance}")
    if not -89.0 <= elevation_deg <= 89.0:
        raise ShapesilError(f"--elevation: must be within -89..89 degrees, got {elevation_deg}")
    step = 360.0 / n_views
    views = []
    for k in range(n_views):
        az = _wrap_deg(azimuth0_deg + k * step)
        views.append(PlannedView(f"view_{k:02d}", az, float(elevation_deg), view_pose(target, distance, az, elevation_deg)))
    return views


def default_azimuth0(target, world_from_base=None):
    """Azimuth (deg) of the direction from ``target`` towards the robot base.

    Putting the first camera between the object and the robot keeps that pose well
    inside the reach; the other two are 120 deg either side.
    """
    base = np.zeros(3) if world_from_base is None else np.asarray(world_from_base, float)[:3, 3]
    d = base - _vec3(target, "target")
    if math.hypot(d[0], d[1]) < 1e-12:
        return 0.0
    return _wrap_deg(math.degrees(math.atan2(d[1], d[0])))


def flange_target(world_from_camera, flange_from_camera, world_from_base=None):
    """base_from_flange (4, 4) that puts the camera at ``world_from_camera``."""
    base_from_world = np.eye(4) if world_from_base is None else invert(world_from_base)
    return base_from_world @ np.asarray(world_from_camera, float) @ invert(flange_from_camera)


def retry_offsets(step_deg, count):
    """Azimuth offsets tried after the planned one: +s, -s, +2s, -2s, ... (``count`` of them)."""
    out = []
    k = 1
    while len(out) < count:
        out.append(k * step_deg)
        if len(out) < count:
            out.append(-k * step_deg)
        k += 1
    return out


@dataclass
class Workspace:
    """The poses the client will command, in the robot base frame, mm.

    ``max_reach``/``min_reach`` bound the distance of the flange from the shoulder
    (a point ``shoulder`` above the base, where axis 2 sits), ``min_z`` keeps the
    flange above the table or fixtures, ``max_z`` below a ceiling. ``None`` turns a
    limit off. Joint limits are the controller's business: the shipped KRL program
    checks every target with INVERSE and refuses those it cannot reach.
    """

    SECTION = "workspace"
    max_reach: float | None = option(None, "Largest flange distance from the shoulder, mm.", kind="float")
    min_reach: float | None = option(None, "Smallest flange distance from the shoulder, mm.", kind="float")
    min_z: float | None = option(None, "Lowest flange z in the base frame, mm.", flag="--min-height", kind="float")
    max_z: float | None = option(None, "Highest flange z in the base frame, mm.", flag="--max-height", kind="float")
    # None: the base's origin. (Not a (0, 0, 0) default: a config file would then always carry the array, and
    # --config reads arrays back only where shapesil_cli/options.py does, see issue 20.)
    shoulder: tuple | None = option(None, "Shoulder (axis 2) position in the base frame, mm (default 0,0,0).", count=3,
                                    metavar="X,Y,Z")
    model: object = None              # a JointModel: the pose must have a joint solution within its limits
    extra: dict = field(default_factory=dict)

    def violation(self, base_from_flange_mm):
        """None if the flange pose (4, 4, mm) is allowed, else a short reason."""
        reason = self._cartesian(base_from_flange_mm)
        if reason is None and self.model is not None and self.model.solve(base_from_flange_mm) is None:
            reason = f"no joint solution within the joint limits of {self.model.source}"
        return reason

    def _cartesian(self, base_from_flange_mm):
        p = np.asarray(base_from_flange_mm, float)[:3, 3]
        r = float(np.linalg.norm(p - np.asarray(self.shoulder or (0.0, 0.0, 0.0), float)))
        if self.max_reach is not None and r > self.max_reach:
            return f"flange {r:.0f} mm from the shoulder, beyond the reach of {self.max_reach:.0f} mm"
        if self.min_reach is not None and r < self.min_reach:
            return f"flange {r:.0f} mm from the shoulder, closer than {self.min_reach:.0f} mm"
        if self.min_z is not None and p[2] < self.min_z:
            return f"flange at z = {p[2]:.0f} mm, below the minimum height {self.min_z:.0f} mm"
        if self.max_z is not None and p[2] > self.max_z:
            return f"flange at z = {p[2]:.0f} mm, above the maximum height {self.max_z:.0f} mm"
        return None

    def to_dict(self):
        return {"max_reach_mm": self.max_reach, "min_reach_mm": self.min_reach, "min_z_mm": self.min_z,
                "max_z_mm": self.max_z, "shoulder_mm": list(map(float, self.shoulder or (0.0, 0.0, 0.0))),
                "model": None if self.model is None else self.model.describe()}


# --- a kinematic model with joint limits (from a URDF) -------------------------------

@dataclass
class Joint:
    name: str
    origin: np.ndarray        # (4, 4) parent_from_joint at q = 0, mm
    axis: np.ndarray          # (3,) unit, joint frame
    lower: float              # rad
    upper: float


class JointModel:
    """A serial chain of revolute joints with limits, for the workspace check.

    ``solve(base_from_flange_mm)`` looks for joint angles within the limits that
    put the tip there (bounded least squares from several seeded starts); None if
    there are none. The chain's base and tip links must be the frames the
    controller reports ``$POS_ACT`` in (robot base and flange).
    """

    def __init__(self, joints, tip_offset, source="model", pos_tol_mm=0.5, rot_tol_deg=0.05, starts=8, seed=0):
        self.joints = joints
        self.tip_offset = np.asarray(tip_offset, float)
        self.source = str(source)
        self.pos_tol_mm, self.rot_tol_deg = pos_tol_mm, rot_tol_deg
        lo = np.array([j.lower for j in joints])
        hi = np.array([j.upper for j in joints])
        rng = np.random.default_rng(seed)
        self.lower, self.upper = lo, hi
        self.starts = [0.5 * (lo + hi)] + [lo + (hi - lo) * rng.random(len(joints)) for _ in range(starts - 1)]

    def describe(self):
        return {"source": self.source, "joints": [
            {"name": j.name, "lower_deg": math.degrees(j.lower), "upper_deg": math.degrees(j.upper)} for j in self.joints]}

    def fk(self, q):
        """base_from_tip (4, 4, mm) at joint angles ``q`` (rad)."""
        T = np.eye(4)
        R = np.eye(4)
        for j, a in zip(self.joints, q):
            x, y, z = j.axis
            c, s = math.cos(a), math.sin(a)
            C = 1.0 - c
            R[:3, :3] = [[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                         [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                         [z * x * C - y * s, z * y * C + x * s, c + z * z * C]]
            T = T @ j.origin @ R
        return T @ self.tip_offset

    @property
    def reach(self):
        """(first joint position (3,), an upper bound of the tip's distance from it), mm."""
        first = self.joints[0].origin[:3, 3]
        links = sum(float(np.linalg.norm(j.origin[:3, 3])) for j in self.joints[1:])
        return first, links + float(np.linalg.norm(self.tip_offset[:3, 3]))

    def solve(self, target_mm):
        """Joint angles (rad) within the limits reaching ``target_mm`` (4, 4), or None."""
        from scipy.optimize import least_squares
        from scipy.spatial.transform import Rotation

        target = np.asarray(target_mm, float)
        first, reach = self.reach
        if np.linalg.norm(target[:3, 3] - first) > reach:
            return None
        Rt = target[:3, :3]
        scale = 100.0   # mm per rad: weighs orientation against position

        def residual(q):
            T = self.fk(q)
            rot = Rotation.from_matrix(Rt.T @ T[:3, :3]).as_rotvec()
            return np.concatenate([T[:3, 3] - target[:3, 3], scale * rot])

        for q0 in self.starts:
            res = least_squares(residual, np.clip(q0, self.lower, self.upper), bounds=(self.lower, self.upper),
                                xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=80)
            r = res.fun
            if np.linalg.norm(r[:3]) <= self.pos_tol_mm and math.degrees(np.linalg.norm(r[3:]) / scale) <= self.rot_tol_deg:
                return res.x
        return None


def _urdf_origin(el, mm_per_m):
    from stages.geometry.poses import rot_x, rot_y, rot_z

    T = np.eye(4)
    o = el.find("origin") if el is not None else None
    if o is not None:
        xyz = [float(v) for v in o.get("xyz", "0 0 0").split()]
        r, p, y = [float(v) for v in o.get("rpy", "0 0 0").split()]
        T[:3, :3] = rot_z(y) @ rot_y(p) @ rot_x(r)     # URDF: fixed-axis roll, pitch, yaw
        T[:3, 3] = np.array(xyz) * mm_per_m
    return T


def read_urdf(path, base_link="base_link", tip_link="tool0", **kwargs):
    """JointModel of the chain ``base_link`` -> ``tip_link`` in a URDF (lengths in m, as URDF has them)."""
    import xml.etree.ElementTree as ET
    from pathlib import Path

    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError:
        raise ShapesilError(f"{path}: no such file") from None
    except (ET.ParseError, OSError) as exc:
        raise ShapesilError(f"{path}: not a readable URDF ({exc})") from None
    if root.tag != "robot":
        raise ShapesilError(f"{path}: not a URDF (root element <{root.tag}>, expected <robot>)")
    by_child = {}
    for j in root.findall("joint"):
        parent, child = j.find("parent"), j.find("child")
        if parent is None or child is None:
            raise ShapesilError(f"{path}: joint {j.get('name')!r} lacks <parent> or <child>")
        by_child[child.get("link")] = j
    chain = []
    link = tip_link
    while link != base_link:
        j = by_child.get(link)
        if j is None:
            raise ShapesilError(f"{path}: no chain of joints from link {base_link!r} to link {tip_link!r}")
        chain.append(j)
        link = j.find("parent").get("link")
    chain.reverse()
    joints, pending = [], np.eye(4)
    for j in chain:
        kind = j.get("type")
        origin = pending @ _urdf_origin(j, 1000.0)
        if kind == "fixed":
            pending = origin
            continue
        if kind not in ("revolute", "continuous"):
            raise ShapesilError(f"{path}: joint {j.get('name')!r} is {kind}; only revolute joints are supported")
        ax = j.find("axis")
        axis = np.array([float(v) for v in (ax.get("xyz", "1 0 0") if ax is not None else "1 0 0").split()])
        axis /= np.linalg.norm(axis)
        lim = j.find("limit")
        if kind == "continuous" or lim is None:
            lower, upper = -math.pi, math.pi
        else:
            lower, upper = float(lim.get("lower", -math.pi)), float(lim.get("upper", math.pi))
        if not lower < upper:
            raise ShapesilError(f"{path}: joint {j.get('name')!r} has limits {lower}..{upper}")
        joints.append(Joint(j.get("name"), origin, axis, lower, upper))
        pending = np.eye(4)
    if not joints:
        raise ShapesilError(f"{path}: no revolute joints between {base_link!r} and {tip_link!r}")
    return JointModel(joints, pending, source=path.name, **kwargs)


def plan_in_workspace(target, distance, n_views, azimuth0_deg, elevation_deg, flange_from_camera,
                      world_from_base, workspace, mm_per_unit, step_deg=15.0, tries=12):
    """Plan views whose flange targets all lie in ``workspace``, rotating the whole ring if needed.

    Rotating every view by the same angle keeps them mutually orthogonal. Returns
    ``(views, rotation_deg)``; raises ShapesilError listing each view's problem at
    the planned rotation when no rotation in ``tries`` steps works.
    """
    first_failures = None
    for offset in [0.0] + retry_offsets(step_deg, tries):
        views = plan_views(target, distance, n_views, azimuth0_deg + offset, elevation_deg)
        failures = []
        for v in views:
            reason = workspace.violation(_to_mm(flange_target(v.world_from_camera, flange_from_camera, world_from_base), mm_per_unit))
            if reason:
                failures.append(f"{v.name} (azimuth {v.azimuth_deg:.0f} deg): {reason}")
                if first_failures is not None:
                    break       # only the planned ring's failures are reported: skip the rest
        if not failures:
            return views, offset
        if first_failures is None:
            first_failures = failures
    raise ShapesilError(
        "no ring of views at this target and distance fits the workspace (tried rotations of "
        f"+-{step_deg:g} deg up to +-{step_deg * ((tries + 1) // 2):g} deg); at the planned azimuth: "
        + "; ".join(first_failures) + ". Move the object closer to the robot or change --distance"
    )


def _to_mm(T, mm_per_unit):
    T = np.array(T, dtype=float)
    T[:3, 3] *= mm_per_unit
    return T


def framing_distance(radius, camera, fill=0.4, margin=1.5):
    """Camera distance at which an object of ``radius`` fills about ``fill`` of the
    narrower half field of view (``margin`` times the radius keeps it in frame)."""
    half = 0.5 * min(camera.width / camera.K[0, 0], camera.height / camera.K[1, 1])
    return margin * radius / math.tan(fill * math.atan(half))


def target_from_overview(mask, camera, world_from_camera, table_z=0.0):
    """Estimate the object's centre and radius from a silhouette seen from the current pose.

    ``mask`` is (H, W) bool. The ray through the silhouette's centroid is cut with
    the horizontal plane ``z = table_z + r`` where ``r`` is the object's apparent
    radius at that depth (its centre sits about one radius above the table).
    Returns ``(target (3,), radius)`` in world units.
    """
    mask = np.asarray(mask, bool)
    if mask.sum() < 20:
        raise ShapesilError("overview image: no object found (fewer than 20 object pixels); give --target X,Y,Z")
    vs, us = np.nonzero(mask)
    centroid = np.array([[us.mean(), vs.mean()]])
    xy = camera.pixels_to_normalized(centroid)[0]
    ray_cam = np.array([xy[0], xy[1], 1.0])
    R, eye = world_from_camera[:3, :3], world_from_camera[:3, 3]
    ray = R @ ray_cam
    ray /= np.linalg.norm(ray)
    if ray[2] > -1e-3:
        raise ShapesilError("overview image: the camera does not look down at the table; give --target X,Y,Z")
    radius_px = math.sqrt(mask.sum() / math.pi)
    # fixed point: the depth of the centre depends on the radius and vice versa
    r = 0.0
    for _ in range(20):
        s = (table_z + r - eye[2]) / ray[2]
        depth = s * float(ray @ R[:, 2])
        r_new = radius_px / camera.focal * depth
        if abs(r_new - r) < 1e-9 * max(1.0, abs(r)):
            break
        r = r_new
    s = (table_z + r - eye[2]) / ray[2]
    if s <= 0:
        raise ShapesilError("overview image: the object's ray does not meet the table in front of the camera; give --target X,Y,Z")
    return eye + s * ray, r


def _vec3(v, what):
    a = np.asarray(v, dtype=float).ravel()
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ShapesilError(f"{what}: expected three finite numbers X,Y,Z")
    return a


def _wrap_deg(a):
    a = (float(a) + 180.0) % 360.0 - 180.0
    return 180.0 if a == -180.0 else a
