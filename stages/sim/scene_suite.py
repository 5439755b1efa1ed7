"""Seeded scene families for tests and benchmarks (the simulator as test-data generator).

Each function returns a scene dict (``shapesil.scene/1``) with known truth:
- ``thesis_table1``: the thesis's Table 1 objects (prism 0.4 x 0.5 x 1.25 half-sizes,
  cylinder r = 1 and h/2 = 1.5, cube 0.5, sphere 1) seen from three orthogonal,
  centred views;
- ``hardware_like``: robot-like conditions: a rotated object of mid-range
  exponents or a primitive, millimetre units near (880, -924, 865) mm, views
  approximately orthogonal (jittered) with the object off-centre, lens distortion,
  three or five views.
"""

from __future__ import annotations

import math

import numpy as np

from stages.geometry.poses import ORTHO_ELEVATION_DEG
from stages.geometry.rotations import matrix_from_axis_angle
from stages.sim.simulate import axis_views, orthogonal_views

ROBOT_CENTRE_MM = (880.0, -924.0, 865.0)

THESIS_TABLE1 = {
    "prism": {"type": "box", "size": [0.8, 1.0, 2.5]},
    "cylinder": {"type": "cylinder", "radius": 1.0, "height": 3.0},
    "cube": {"type": "box", "size": [1.0, 1.0, 1.0]},
    "sphere": {"type": "sphere", "radius": 1.0},
}
THESIS_TABLE1_VF = {"prism": 1.077, "cylinder": 1.092, "cube": 1.082, "sphere": 1.085}  # thesis range 1.077-1.092


def _scene(obj, views, camera, units="m", render=None):
    return {"format": "shapesil.scene/1", "units": units, "object": obj, "camera": camera, "views": views,
            "render": render or {}}


def thesis_table1(name, distance=8.0, camera=None):
    """One of the thesis's Table 1 cases, three orthogonal centred views (along the axes)."""
    camera = camera or {"width": 1280, "height": 960, "fov_deg": 50.0}
    return _scene(dict(THESIS_TABLE1[name]), axis_views(distance), camera)


def random_rotation_deg(rng):
    """ZYZ angles (degrees) of a uniformly random rotation."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    from stages.geometry.poses import matrix_to_zyz

    return [math.degrees(v) for v in matrix_to_zyz(R)]


def hardware_like(seed, kind="superquadric", views=3, distortion=True, size_mm=100.0, jitter_deg=8.0,
                  off_centre=0.15, distance_mm=None, width=1280, height=960, fov_deg=55.0):
    """A robot-like scene in millimetres (see the module docstring). Deterministic in ``seed``."""
    rng = np.random.default_rng(seed)
    centre = np.array(ROBOT_CENTRE_MM) + rng.uniform(-30, 30, 3)
    ang = random_rotation_deg(rng)
    s = size_mm / 2
    if kind == "superquadric":
        a = rng.uniform(0.5, 1.0, 3) * s
        a[np.argmax(a)] = s
        e = rng.uniform(0.3, 1.0, 2)
        obj = {"type": "superquadric", "params": {"a1": a[0], "a2": a[1], "a3": a[2], "e1": e[0], "e2": e[1],
                                                    "phi": math.radians(ang[0]), "theta": math.radians(ang[1]), "psi": math.radians(ang[2]),
                                                    "px": centre[0], "py": centre[1], "pz": centre[2]}}
    elif kind == "box":
        obj = {"type": "box", "size": (rng.uniform(0.5, 1.0, 3) * size_mm).tolist(),
               "pose": {"position": centre.tolist(), "euler_zyz_deg": ang}}
    elif kind == "cylinder":
        obj = {"type": "cylinder", "radius": rng.uniform(0.25, 0.5) * size_mm, "height": rng.uniform(0.6, 1.0) * size_mm,
               "pose": {"position": centre.tolist(), "euler_zyz_deg": ang}}
    elif kind == "ellipsoid":
        obj = {"type": "ellipsoid", "radii": (rng.uniform(0.5, 1.0, 3) * s).tolist(),
               "pose": {"position": centre.tolist(), "euler_zyz_deg": ang}}
    else:
        raise ValueError(f"unknown kind {kind!r}")
    distance = distance_mm or 4.5 * size_mm
    az0 = rng.uniform(0, 360)
    vs = []
    for i in range(views):
        az = az0 + i * 360.0 / views + rng.uniform(-jitter_deg, jitter_deg)
        el = ORTHO_ELEVATION_DEG + rng.uniform(-jitter_deg, jitter_deg) if views <= 3 else rng.uniform(20, 60)
        # aim at a point beside the object so it sits off-centre in the frame
        focus = centre + rng.uniform(-1, 1, 3) * off_centre * distance * math.tan(math.radians(fov_deg / 2))
        vs.append({"name": f"view_{i:02d}", "azimuth_deg": az, "elevation_deg": el, "distance": distance,
                   "focus": focus.tolist(), "roll_deg": rng.uniform(-10, 10)})
    camera = {"width": width, "height": height, "fov_deg": fov_deg}
    if distortion:
        camera["dist"] = [-0.22, 0.08, 0.0008, -0.0005, -0.01]
    return _scene(obj, vs, camera, units="mm")


def centred_orthogonal(obj, distance, units="m", camera=None):
    """Three mutually orthogonal centred views from above of ``obj``."""
    camera = camera or {"width": 1280, "height": 960, "fov_deg": 50.0}
    focus = obj.get("pose", {}).get("position", [0, 0, 0])
    if obj.get("type") == "superquadric":
        p = obj["params"]
        focus = [p.get("px", 0), p.get("py", 0), p.get("pz", 0)]
    return _scene(obj, orthogonal_views(distance, focus), camera, units)


def accuracy_suite():
    """At least 30 seeded scenes: (name, scene dict).

    Boxes, cylinders, ellipsoids and mid-range superquadrics in random
    orientations; three orthogonal centred views, three hardware-like views
    (approximately orthogonal, off-centre, lens distortion) or five views;
    robot-like millimetre coordinates for the hardware-like ones.
    """
    out = []
    kinds = ("box", "cylinder", "ellipsoid", "superquadric")
    for i, kind in enumerate(kinds):
        for seed in range(3):
            s = 100 + 10 * i + seed
            doc = hardware_like(s, kind, views=3, distortion=False, jitter_deg=0.0, off_centre=0.0)
            out.append((f"{kind} s{s} ortho-centred", doc))
            s += 1000
            out.append((f"{kind} s{s} hardware-like", hardware_like(s, kind, views=3)))
        s = 2000 + i
        out.append((f"{kind} s{s} five views", hardware_like(s, kind, views=5)))
    out.append(("thesis prism", thesis_table1("prism")))
    out.append(("thesis cylinder", thesis_table1("cylinder")))
    out.append(("thesis cube", thesis_table1("cube")))
    out.append(("thesis sphere", thesis_table1("sphere")))
    return out


def corrupt_silhouette(mask, rng, noise_px=2.0, blobs=3, hole_px=4, blob_px=(2, 5)):
    """A realistically spoilt silhouette: boundary jitter within +-noise_px, a few
    small spurious blobs away from the object, and a small hole inside it."""
    import cv2

    m8 = mask.astype(np.uint8)
    inside = cv2.distanceTransform(m8, cv2.DIST_L2, 5)
    outside = cv2.distanceTransform(1 - m8, cv2.DIST_L2, 5)
    sdf = inside - outside  # > 0 inside
    H, W = mask.shape
    field = rng.normal(size=(H // 2 + 2, W // 2 + 2)).astype(np.float32)
    field = cv2.resize(cv2.GaussianBlur(field, (0, 0), 0.8), (W, H), interpolation=cv2.INTER_LINEAR)
    field = np.clip(field * noise_px / max(np.percentile(np.abs(field), 95), 1e-9), -noise_px, noise_px)
    out = (sdf + field) > 0
    ys, xs = np.nonzero(outside > 40)
    for _ in range(blobs if len(xs) else 0):
        k = rng.integers(len(xs))
        cv2.circle(out.view(np.uint8), (int(xs[k]), int(ys[k])), int(rng.integers(*blob_px)), 1, -1)
    ys, xs = np.nonzero(inside > 3 * hole_px)
    if hole_px and len(xs):
        k = rng.integers(len(xs))
        cv2.circle(out.view(np.uint8), (int(xs[k]), int(ys[k])), int(hole_px), 0, -1)
    return out


def perturb_pose(T, rng, angle_deg=0.5, distance_fraction=0.01, focus=None, mode="orbit"):
    """A camera pose that is off by ``angle_deg`` and ``distance_fraction`` of the viewing distance.

    ``mode="orbit"``: the error of a look-at pose: the viewing direction turned by
    ``angle_deg`` about the focus (the camera still looks at it) and the distance
    off by ``distance_fraction``. ``mode="rigid"``: the camera turned by
    ``angle_deg`` about its own centre (random axis) and moved by
    ``distance_fraction`` of the distance in a random direction, which also moves
    the apparent object and so its reconstructed position.
    """
    from stages.geometry.poses import make_transform

    focus = np.zeros(3) if focus is None else np.asarray(focus, dtype=float)
    dist = np.linalg.norm(T[:3, 3] - focus)
    ang = math.radians(angle_deg)
    if mode == "rigid":
        dR = matrix_from_axis_angle(rng.normal(size=3), ang)
        dt = rng.normal(size=3)
        dt *= distance_fraction * dist / np.linalg.norm(dt)
        return make_transform(dR @ T[:3, :3], T[:3, 3] + dt)
    view = (focus - T[:3, 3]) / dist
    axis = np.cross(view, rng.normal(size=3))
    dR = matrix_from_axis_angle(axis, ang)                      # turn about the focus
    centre = focus + dR @ (T[:3, 3] - focus)
    centre = focus + (centre - focus) * (1 + rng.choice([-1.0, 1.0]) * distance_fraction)
    return make_transform(dR @ T[:3, :3], centre)
