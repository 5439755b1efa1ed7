"""The realistic accuracy suite: the conditions of a real cell, with known truth.

A scene is what a well-calibrated eye-in-hand cell sees: one object (a box, a
cylinder, an ellipsoid or a superquadric, 6-16 cm, any orientation, one of
eight chromatic colours) photographed from three planned views (elevation about
35 deg, azimuths about 120 deg apart, jittered, the object a little off-centre,
2.6-3.6 times its largest size away) with a 1280x960 camera with lens
distortion, rendered ``render.style: "realistic"``
(cluttered textured background, distractors of the object's colour, uneven
light, shading, blur, sensor noise, JPEG). The silhouettes come from ``segment
auto`` on those images, not from the renderer, and every camera pose handed to
the pipeline is off from the one the images were rendered from by
``POSE_ERROR_DEG`` (0.2 deg) about the camera's own centre (random axis) and
``POSE_ERROR_FRACTION`` (0.2 %) of its distance to the object (random
direction): what a well-calibrated arm gives.

Seeds: :data:`TUNING_SEEDS` are the scenes the defaults were tuned on;
:data:`HELD_OUT_SEEDS` were never looked at while tuning, and are the ones the
published figures and the tests use (likewise for the confidence suite and the
two-view table-top case). Scenes are deterministic in their seed.

Also here: ``tabletop_two_views`` (issue 11's two close views of a box on a table)
and ``confidence_case`` (the suite the confidence is calibrated on: segmentation
errors, pose errors, few views, objects no single superquadric describes).

``realistic_capture(seed)`` returns everything a bench or a test needs:
the scene, the images, the exact silhouettes (for reference only), the true
and the perturbed ViewSets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stages.formats.viewset import View, ViewSet
from stages.geometry.poses import ORTHO_ELEVATION_DEG, make_transform
from stages.geometry.rotations import matrix_from_axis_angle
from stages.sim.scene_suite import random_rotation_deg
from stages.sim.simulate import render_view, scene_from_dict

POSE_ERROR_DEG = 0.2
POSE_ERROR_FRACTION = 0.002
# the pose-error conditions: the refinement's prior (``refine.DEFAULT_POSE_SIGMA``) assumes the first; in the
# others it is wrong: every camera off by half or twice as much, or a heavy tail (each camera's turn and shift
# scaled by |t| of a Student-t with 3 degrees of freedom over its median, 0.765: the typical camera off by the
# prior, one in ten more than 3.1 times it, one in fifty more than 5.9 times). name -> (deg, fraction, t dof)
POSE_ERRORS = {"prior": (POSE_ERROR_DEG, POSE_ERROR_FRACTION, None),
               "half": (POSE_ERROR_DEG / 2, POSE_ERROR_FRACTION / 2, None),
               "twice": (POSE_ERROR_DEG * 2, POSE_ERROR_FRACTION * 2, None),
               "heavy-tailed": (POSE_ERROR_DEG, POSE_ERROR_FRACTION, 3)}
# seeds the defaults were tuned on, and seeds nobody looked at while tuning (figures and tests use these)
TUNING_SEEDS = tuple(range(0, 16))
HELD_OUT_SEEDS = tuple(range(500, 524))
# the confidence model was fitted on these; 500-511 were the first held-out set (the first model, fitted on
# 0-11, missed the 0.7 bar there on 2 of 43 scenes): they were never fitted on, and 600-611 are held out now
CONFIDENCE_TUNING_SEEDS = tuple(range(0, 24))
CONFIDENCE_FIT_SEEDS = tuple(range(0, 12))   # of those, the logistic model's coefficients were fitted on these
CONFIDENCE_HELD_OUT_SEEDS = tuple(range(600, 612))
# 100-105, 106-117 and 118-129 were held out in turn; after each the search on few views was changed
# (outline probes; the shallow prior's row kept out of the robust loss; "always retry" tried and
# dropped: it let that prior pick a flat plate), so all count as tuning seeds now and 130-141 are held out
TABLETOP_TUNING_SEEDS = tuple(range(0, 12)) + tuple(range(100, 130))
TABLETOP_HELD_OUT_SEEDS = tuple(range(130, 142))
KINDS = ("box", "cylinder", "ellipsoid", "superquadric")
# chromatic colours: on a cluttered background ``segment auto`` can lose a grey or white object
# altogether (pale clutter of the same lightness); those are in the confidence suite, whose job is
# to say so, not in the accuracy suite, whose job is to measure the geometry
COLOURS = {
    "red": [200, 30, 30], "green": [40, 160, 60], "blue": [40, 70, 200], "yellow": [230, 200, 40],
    "orange": [235, 120, 30], "teal": [30, 150, 150], "purple": [130, 40, 170], "magenta": [210, 40, 150],
}
TABLE = np.array([0.62, -0.05, 0.0])   # where the object stands (metres, robot base frame)


def realistic_object(rng, kind, size_m):
    """An object description (scene ``object``) of largest dimension about ``size_m``."""
    s = size_m
    if kind == "box":
        dims = rng.uniform(0.4, 1.0, 3) * s
        dims[rng.integers(3)] = s
        return {"type": "box", "size": dims.tolist()}
    if kind == "cylinder":
        return {"type": "cylinder", "radius": float(rng.uniform(0.18, 0.5) * s), "height": float(rng.uniform(0.6, 1.0) * s)}
    if kind == "ellipsoid":
        r = rng.uniform(0.45, 1.0, 3) * s / 2
        r[rng.integers(3)] = s / 2
        return {"type": "ellipsoid", "radii": r.tolist()}
    a = rng.uniform(0.45, 1.0, 3) * s / 2
    a[rng.integers(3)] = s / 2
    e = rng.uniform(0.2, 1.0, 2)
    return {"type": "superquadric", "params": {"a1": a[0], "a2": a[1], "a3": a[2], "e1": e[0], "e2": e[1]}}


def realistic_scene(seed, kind=None, views=3, obj=None):
    """The scene dict of one seed (``kind`` defaults to one chosen by the seed)."""
    rng = np.random.default_rng(10_000 + seed)
    kind = kind or KINDS[seed % len(KINDS)]
    size = float(rng.uniform(0.06, 0.16))
    obj = dict(obj) if obj is not None else realistic_object(rng, kind, size)
    ang = random_rotation_deg(rng)
    centre = TABLE + np.array([*rng.uniform(-0.05, 0.05, 2), 0.5 * size + rng.uniform(0.0, 0.03)])
    if obj["type"] == "superquadric":
        p = obj["params"]
        p.update({"phi": math.radians(ang[0]), "theta": math.radians(ang[1]), "psi": math.radians(ang[2]),
                  "px": centre[0], "py": centre[1], "pz": centre[2]})
    elif "pose" not in obj:
        obj["pose"] = {"position": centre.tolist(), "euler_zyz_deg": ang}
    colour = list(COLOURS)[int(rng.integers(len(COLOURS)))]
    obj["color"] = COLOURS[colour]
    fov = float(rng.uniform(48, 58))
    camera = {"width": 1280, "height": 960, "fov_deg": fov,
              "dist": [float(rng.uniform(-0.25, -0.05)), float(rng.uniform(0.0, 0.1)), 0.0005, -0.0003, 0.0]}
    # a close-up, as in a cell that frames the object on its estimate (the 16x6x21 cm box of issue 11
    # was 0.55 m away, 2.6 times its largest size): the object spans a quarter to a third of the frame
    distance = float(size * rng.uniform(2.6, 3.6))
    az0 = rng.uniform(0, 360)
    vs = []
    for i in range(views):
        focus = centre + rng.normal(size=3) * 0.08 * size  # the planner aims at an estimate of the centre
        vs.append({"name": f"view_{i:02d}", "azimuth_deg": az0 + i * 360.0 / views + rng.uniform(-6, 6),
                   "elevation_deg": ORTHO_ELEVATION_DEG + rng.uniform(-6, 6), "distance": distance,
                   "focus": focus.tolist(), "roll_deg": rng.uniform(-5, 5)})
    return {"format": "shapesil.scene/1", "units": "m", "object": obj, "camera": camera, "views": vs,
            "render": {"style": "realistic", "seed": int(seed)},
            "suite": {"seed": int(seed), "kind": kind, "colour": colour, "size_m": size}}


def pose_error(world_from_camera, rng, target, angle_deg=POSE_ERROR_DEG, fraction=POSE_ERROR_FRACTION, tail_dof=None):
    """The pose the pipeline is told: turned by ``angle_deg`` about the camera's own centre
    (random axis) and moved by ``fraction`` of its distance to ``target`` (random direction).
    With ``tail_dof`` the turn and the shift are each scaled by |t| / median |t| of a Student-t
    with that many degrees of freedom (a heavy tail; the median camera is off by the magnitudes given)."""
    T = np.asarray(world_from_camera, float)
    dist = float(np.linalg.norm(T[:3, 3] - target))
    axis = rng.normal(size=3)
    dt = rng.normal(size=3)
    if tail_dof is not None:
        from scipy.stats import t as student_t

        median = float(student_t.ppf(0.75, tail_dof))
        angle_deg *= abs(rng.standard_t(tail_dof)) / median
        fraction *= abs(rng.standard_t(tail_dof)) / median
    dR = matrix_from_axis_angle(axis, math.radians(angle_deg))
    dt *= fraction * dist / np.linalg.norm(dt)
    return make_transform(dR @ T[:3, :3], T[:3, 3] + dt)


@dataclass
class RealisticCapture:
    seed: int
    scene: object          # stages.sim.simulate.Scene
    doc: dict              # the scene dict
    images: list           # (H, W, 3) uint8 BGR, as a camera gives them (after the JPEG round trip)
    exact_masks: list      # the renderer's silhouettes, for reference (never given to the pipeline)
    true_views: ViewSet    # the poses the images were rendered from
    views: ViewSet         # the poses the pipeline is told (off by the pose error)


def realistic_capture(seed, kind=None, views=3, obj=None, angle_deg=POSE_ERROR_DEG, fraction=POSE_ERROR_FRACTION,
                      doc=None, tail_dof=None):
    """Render one seed's scene (see the module docstring); the pose error as ``pose_error`` takes it
    (``POSE_ERRORS`` names the conditions)."""
    doc = doc or realistic_scene(seed, kind, views, obj)
    sc = scene_from_dict(doc)
    rng = np.random.default_rng(int(sc.render.get("seed", seed)))
    render = dict(sc.render)
    images, masks = [], []
    for _, T in sc.poses:
        im, m = render_view(sc.solid, sc.camera, T, render, rng)
        images.append(im)
        masks.append(m)
    true_vs = ViewSet([View(n, sc.camera, T) for n, T in sc.poses], units=sc.units)
    err = np.random.default_rng(20_000 + seed)
    centre = sc.solid.centre
    told = ViewSet([View(n, sc.camera, pose_error(T, err, centre, angle_deg, fraction, tail_dof)) for n, T in sc.poses],
                   units=sc.units)
    return RealisticCapture(seed, sc, doc, images, masks, true_vs, told)


def accuracy_row(params, solid, cells=1_000_000):
    """IoU, shape IoU (the centres aligned), centre error relative to the truth's
    largest half-extent, and the volume fraction of ``params`` (11,), or of the union of
    several parts (K, 11), against ``solid``. Pass a result's every part (``parts``): its
    largest alone is not the answer. Shape IoU moves the union rigidly so that its
    centroid (``evaluate.union_centroid``; one part: its centre) is the truth's."""
    from stages.evaluate import evaluate_params, union_centroid
    from stages.formats.superquadric_file import as_parts

    ev = evaluate_params(params, solid, cells)
    x = np.array(as_parts(params), float)
    if len(x) == 1:
        x[0, 8:11] = solid.centre
    else:
        x[:, 8:11] += solid.centre - union_centroid(x)
    shape = evaluate_params(x, solid, cells)
    return {"iou": float(ev["iou"]), "shape_iou": float(shape["iou"]),
            "centre_error_relative": float(ev["centre_error_relative"]), "volume_fraction": float(ev["volume_fraction"])}


TABLETOP_BOX = (0.16, 0.06, 0.21)   # the box of issue 11: 16 x 6 x 21 cm, standing on the table


def tabletop_two_views(seed=0, size=TABLETOP_BOX, distance=0.55, axes_deg=23.0, elevation_deg=30.0, colour="orange"):
    """Two views of a box standing on the table z = 0, ``distance`` from its centre, their
    optical axes ``axes_deg`` apart (same elevation, azimuths apart by what makes that angle),
    realistic renders. Returns the scene dict; its support plane is [0, 0, 1, 0].

    The box is a cardboard orange by default, lit from the cameras' side (a lamp above the
    robot): lit only from above, ``segment auto`` drops the bright top face of a box whose
    sides the cameras see in shadow (the two shades are too far apart), a segmentation
    failure, not what this case measures."""
    rng = np.random.default_rng(30_000 + seed)
    centre = TABLE + np.array([*rng.uniform(-0.03, 0.03, 2), size[2] / 2])
    heading = float(rng.uniform(0, 180))
    el = math.radians(elevation_deg)
    # angle between two viewing directions at the same elevation: cos a = cos^2 e cos daz + sin^2 e
    cos_daz = (math.cos(math.radians(axes_deg)) - math.sin(el) ** 2) / math.cos(el) ** 2
    daz = math.degrees(math.acos(max(-1.0, min(1.0, cos_daz))))
    az0 = float(rng.uniform(0, 360))
    la = math.radians(az0 + daz / 2 + rng.uniform(-40, 40))
    light = [math.cos(la) * math.cos(math.radians(50)), math.sin(la) * math.cos(math.radians(50)), math.sin(math.radians(50))]
    views = [{"name": f"view_{i:02d}", "azimuth_deg": az0 + i * daz, "elevation_deg": elevation_deg,
              "distance": distance, "focus": (centre + rng.normal(size=3) * 0.01).tolist(), "roll_deg": 0.0}
             for i in range(2)]
    return {"format": "shapesil.scene/1", "units": "m",
            "object": {"type": "box", "size": list(size), "pose": {"position": centre.tolist(),
                                                                  "euler_zyz_deg": [heading, 0, 0]},
                       "color": COLOURS[colour]},
            "camera": {"width": 1280, "height": 960, "fov_deg": 50.0, "dist": [-0.12, 0.05, 0.0004, -0.0003, 0.0]},
            "views": views, "render": {"style": "realistic", "seed": 40 + int(seed), "light": light},
            "suite": {"seed": int(seed), "kind": "tabletop box, two views", "colour": colour, "size_m": max(size)},
            "support_plane": [0.0, 0.0, 1.0, 0.0]}


# --- the confidence suite: what the confidence must tell apart ----------------------------

def _not_one_superquadric(kind, rng, size):
    """An object no single superquadric describes (a union of parts, object frame at its centre)."""
    s = size
    if kind == "L-shape":
        t = s * rng.uniform(0.25, 0.35)
        return {"type": "union", "parts": [
            {"type": "box", "size": [s, t, t], "pose": {"position": [0, 0, -(s - t) / 2]}},
            {"type": "box", "size": [t, t, s], "pose": {"position": [(s - t) / 2, 0, 0]}}]}
    if kind == "two parts":
        r = s * rng.uniform(0.2, 0.28)
        return {"type": "union", "parts": [
            {"type": "sphere", "radius": r, "pose": {"position": [-s / 2 + r, 0, 0]}},
            {"type": "box", "size": [2 * r, 2 * r, 2 * r], "pose": {"position": [s / 2 - r, 0, 0]}}]}
    if kind == "T-shape":
        t = s * rng.uniform(0.22, 0.3)
        return {"type": "union", "parts": [
            {"type": "box", "size": [s, t, t], "pose": {"position": [0, 0, (s - t) / 2]}},
            {"type": "box", "size": [t, t, s - t], "pose": {"position": [0, 0, -t / 2]}}]}
    if kind == "mug":  # a cylinder with a handle
        r, h = s * 0.3, s * 0.8
        return {"type": "union", "parts": [
            {"type": "cylinder", "radius": r, "height": h, "pose": {"position": [0, 0, 0]}},
            {"type": "box", "size": [s * 0.28, s * 0.08, h * 0.6], "pose": {"position": [r + s * 0.12, 0, 0]}}]}
    raise ValueError(kind)


NOT_ONE = ("L-shape", "two parts", "T-shape", "mug")
THIN = ("plate", "disc", "flat bar")


def _thin_object(kind, rng, size):
    """A flat object (thickness 3-15 % of its largest size): the IoU punishes every fraction of a
    millimetre of its thickness, which the silhouettes resolve to a pixel or so."""
    t = size * rng.uniform(0.03, 0.15)
    if kind == "plate":
        return {"type": "box", "size": [size, size * rng.uniform(0.6, 1.0), t]}
    if kind == "disc":
        return {"type": "cylinder", "radius": size / 2, "height": t}
    if kind == "flat bar":
        return {"type": "box", "size": [size, size * rng.uniform(0.2, 0.4), t]}
    raise ValueError(kind)


CONFIDENCE_GROUPS = ("realistic", "pose 0.5 deg", "spoilt masks", "one bad view", "two views", "grey or white",
                     "not one superquadric")
# checked apart: with "narrow views" the depth is not observable, and the IoU of a "thin" object depends on
# the cameras' position error, which no view shows; the confidence can only give the odds there
CONFIDENCE_APART = ("narrow views", "thin")
_GROUP_NUMBER = {g: i for i, g in enumerate(("realistic", "pose 0.5 deg", "spoilt masks", "one bad view", "two views",
                                             "narrow views", "grey or white", "not one superquadric", "thin"))}


def _posed_union(parts, rng, centre):
    ang = random_rotation_deg(rng)
    return {"type": "union", "parts": [dict(p, pose={"world_from_object": _compose(centre, ang, p.get("pose", {}))})
                                       for p in parts["parts"]]}


def _compose(centre, ang_deg, local_pose):
    from stages.geometry.poses import zyz_to_matrix

    R = zyz_to_matrix(*np.radians(ang_deg))
    p = np.asarray(local_pose.get("position", [0, 0, 0]), float)
    return make_transform(R, np.asarray(centre) + R @ p).tolist()


def confidence_case(group, seed):
    """One case of the confidence suite: (RealisticCapture, masks for the pipeline).

    Groups (``CONFIDENCE_GROUPS``): the realistic suite's scenes; the same with the
    poses off by 0.5 deg / 0.5 %; every mask spoilt (+-2 px boundary noise,
    specks, a hole); one view's silhouette wrong (a quarter of it lost, or a
    neighbouring blob merged); two views 120 deg apart; three views within 25
    deg; grey or white objects on clutter (``segment auto`` may fail on them);
    objects no single superquadric describes (an L, two parts, a T, a mug); thin objects (a plate, a
    disc, a flat bar, 3-15 % as thick as they are long).
    """
    from stages.segment import cameras_of, segment_images
    from stages.sim.scene_suite import corrupt_silhouette

    rng = np.random.default_rng(50_000 + 97 * seed + _GROUP_NUMBER[group])
    if group == "realistic":
        cap = realistic_capture(seed)
    elif group == "pose 0.5 deg":
        cap = realistic_capture(seed, angle_deg=0.5, fraction=0.005)
    elif group in ("spoilt masks", "one bad view"):
        cap = realistic_capture(seed)
    elif group == "two views":
        doc = realistic_scene(seed, views=3)
        doc["views"] = doc["views"][:2]
        cap = realistic_capture(seed, doc=doc)
    elif group == "narrow views":
        doc = realistic_scene(seed, views=3)
        v0 = doc["views"][0]
        doc["views"] = [dict(v0, name=f"view_{i:02d}", azimuth_deg=v0["azimuth_deg"] + d, elevation_deg=v0["elevation_deg"] + e)
                        for i, (d, e) in enumerate(((0, 0), (22, 4), (-8, 15)))]
        cap = realistic_capture(seed, doc=doc)
    elif group == "grey or white":
        doc = realistic_scene(seed)
        doc["object"]["color"] = [185, 185, 180] if seed % 2 == 0 else [235, 235, 230]
        cap = realistic_capture(seed, doc=doc)
    elif group == "not one superquadric":
        doc = realistic_scene(seed)
        kind = NOT_ONE[seed % len(NOT_ONE)]
        centre = np.array(doc["object"]["pose"]["position"] if "pose" in doc["object"] else
                          [doc["object"]["params"][k] for k in ("px", "py", "pz")])
        obj = _posed_union(_not_one_superquadric(kind, rng, doc["suite"]["size_m"]), rng, centre)
        obj["color"] = doc["object"]["color"]
        doc["object"] = obj
        doc["suite"]["kind"] = kind
        cap = realistic_capture(seed, doc=doc)
    elif group == "thin":
        doc = realistic_scene(seed)
        kind = THIN[seed % len(THIN)]
        obj = _thin_object(kind, rng, doc["suite"]["size_m"])
        obj["pose"] = doc["object"].get("pose") or {"position": [doc["object"]["params"][k] for k in ("px", "py", "pz")],
                                                   "euler_zyz_deg": random_rotation_deg(rng)}
        obj["color"] = doc["object"]["color"]
        doc["object"] = obj
        doc["suite"]["kind"] = kind
        cap = realistic_capture(seed, doc=doc)
    else:
        raise ValueError(f"unknown group {group!r}")
    masks, _ = segment_images(cap.images, "auto", cameras=cameras_of(cap.views))
    if group == "spoilt masks":
        masks = [corrupt_silhouette(m, rng, noise_px=2.0, blobs=3, hole_px=4) for m in masks]
    elif group == "one bad view":
        import cv2

        k = int(rng.integers(len(masks)))
        m = masks[k].copy()
        ys, xs = np.nonzero(m)
        if seed % 2 == 0:   # a quarter of the silhouette lost (a shadowed part dropped)
            c = np.array([xs.mean(), ys.mean()])
            ang = rng.uniform(0, 2 * np.pi)
            side = (xs - c[0]) * np.cos(ang) + (ys - c[1]) * np.sin(ang)
            cut = side > np.percentile(side, 75)
            m[ys[cut], xs[cut]] = False
        else:               # a neighbouring blob of the object's colour merged into it
            r = 0.35 * max(xs.max() - xs.min(), ys.max() - ys.min())
            ang = rng.uniform(0, 2 * np.pi)
            cx = int(xs.mean() + 0.5 * (xs.max() - xs.min()) * np.cos(ang))
            cy = int(ys.mean() + 0.5 * (ys.max() - ys.min()) * np.sin(ang))
            cv2.circle(m.view(np.uint8), (cx, cy), int(r), 1, -1)
        masks = list(masks)
        masks[k] = m
    return cap, masks
