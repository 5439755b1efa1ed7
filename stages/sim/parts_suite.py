"""The multi-part suite (issue 19): objects that are a union of 2-5 superquadric-describable parts.

Families (:data:`FAMILIES`), each with seeded proportions and part types:

- ``mug``: a body (a cylinder, or a superquadric with rounded rims) and a handle
  (a box or a rounded box) on its side: 2 parts;
- ``bottle``: a body and a neck, half of them with a cap: 2-3 parts;
- ``hammer``: a handle (a cylinder, flush with the head's underside) and a head (a box or a rounded box)
  across its end: 2 parts;
- ``drill``: a body, a barrel (a cylinder) out of its front and a grip below it: 3 parts;
- ``L bracket``: two plates at right angles: 2 parts;
- ``T handle``: a bar (a cylinder or a box) across the end of a stem: 2 parts;
- ``two balls``: two spheres stacked, the upper sunk a little into the lower: 2 parts;
- ``stool``: a seat (a disc or a square board) on 3 or 4 legs: 4-5 parts.

Every object is at grasp scale: its largest dimension is 8-30 cm. Two placements:
``"table"``, resting on the table z = 0 in one of its family's stable poses (upright,
on its side, upside down...) turned by a random heading, the scene carrying the
support plane [0, 0, 1, 0]; ``"air"``, held in any orientation (uniformly random)
above the table. The views are the realistic suite's (``stages/sim/realistic_suite.py``):
three at the "orthogonal triad" elevation (35.26 deg, jittered +-6 deg), azimuths
about 120 deg apart, or five spread in azimuth at elevations 20-60 deg, 2.6-3.6
times the object's largest dimension away (farther if its bounding sphere needs
it to stay in the frame), aimed near its centre, a 1280x960 camera with lens
distortion, rendered ``render.style: "realistic"``.

The object, its placement and its views come from separate seeded streams, so one
seed is the same object on the table and in the air, from three views or five.

Conditions (:data:`CONDITIONS`): ``"ideal"``, the renderer's exact silhouettes and the
exact camera poses; ``"realistic"``, realistic renders segmented by ``segment auto``
and every camera pose off by 0.2 deg / 0.2 % (``realistic_suite.realistic_capture``
and its ``pose_error``). The truth is the union solid.

Seeds: :data:`TUNING_SEEDS` may be looked at while tuning the multi-part method;
:data:`HELD_OUT_SEEDS` are for the published figures only (bench/parts_seeds.md);
:data:`FIRST_HELD_OUT_SEEDS` gave the figures of 2026-12-20 and were looked at after
them, :data:`SECOND_HELD_OUT_SEEDS` those of session 23's method before the union's
camera corrections: tuning seeds now; :data:`THIRD_HELD_OUT_SEEDS` those of session 23's
final method, then of session 24's beside them: spent; :data:`FOURTH_HELD_OUT_SEEDS` those of
session 24's method before the unseen parts were dropped (seed 537 showed them): tuning seeds now;
:data:`FIFTH_HELD_OUT_SEEDS` those of session 24's final method: spent (session 25 ran 450-497, 500-547
and 550-597 with that method again and fitted the several-part confidence on their rows);
:data:`SIXTH_HELD_OUT_SEEDS` those of session 25's final method: spent (session 26 fitted the confidence on
them too); :data:`SEVENTH_HELD_OUT_SEEDS` those of session 26's final method: spent (session 27 looked at its
grasp misses and segmentations); :data:`EIGHTH_HELD_OUT_SEEDS` those of session 27's final method: spent
(session 28 looked at its stools and at a bottle and tuned the pruning on them); :data:`NINTH_HELD_OUT_SEEDS`
those of a session 28 method whose pruning could leave one part (stopped after 155 rows, stool 967 looked at): spent;
:data:`TENTH_HELD_OUT_SEEDS` those of session 28's final method: spent (session 29 looked at its stools and fitted
the several-part confidence on it); :data:`ELEVENTH_HELD_OUT_SEEDS` those of session 29's final method: spent
(session 30 looked at a stool and a hammer's segmentation); :data:`TWELFTH_HELD_OUT_SEEDS` those of session 30's
final method: spent (session 31 looked at its stools and tuned the thinning and the views' consensus on them);
:data:`THIRTEENTH_HELD_OUT_SEEDS` those of session 31's final method: spent (session 32 looked at a stool's and a
hammer's segmentation and at realistic hammers); :data:`FOURTEENTH_HELD_OUT_SEEDS` those of session 32's final
method: spent (session 33 read the candidates recorded for its scenes under the targets);
:data:`FIFTEENTH_HELD_OUT_SEEDS` those of session 33's final method: spent (session 34 replayed the grasp
planner on its recorded reconstructions and looked at its mugs' grasps); :data:`SIXTEENTH_HELD_OUT_SEEDS` those of
session 34's final method: spent (its realistic failures were looked at, and session 35 surveyed step 6 of
``segment auto`` on its segmentations); :data:`SEVENTEENTH_HELD_OUT_SEEDS` those of session 35's final method: spent
(its segmentations surveyed and a few scenes looked at; session 36 measured the relocation on its stools).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stages.formats.viewset import View, ViewSet
from stages.geometry.poses import ORTHO_ELEVATION_DEG, make_transform, zyz_to_matrix
from stages.sim import realistic_suite as rs
from stages.sim.scene_suite import random_rotation_deg
from stages.sim.simulate import render_silhouette, scene_from_dict

FAMILIES = ("mug", "bottle", "hammer", "drill", "L bracket", "T handle", "two balls", "stool")
PLACEMENTS = ("table", "air")
CONDITIONS = ("ideal", "realistic")
VIEW_COUNTS = (3, 5)
TUNING_SEEDS = tuple(range(0, 16))
HELD_OUT_SEEDS = tuple(range(1850, 1898))
FIRST_HELD_OUT_SEEDS = tuple(range(300, 348))
SECOND_HELD_OUT_SEEDS = tuple(range(350, 398))
THIRD_HELD_OUT_SEEDS = tuple(range(450, 498))
FOURTH_HELD_OUT_SEEDS = tuple(range(500, 548))
FIFTH_HELD_OUT_SEEDS = tuple(range(550, 598))
SIXTH_HELD_OUT_SEEDS = tuple(range(650, 698))
SEVENTH_HELD_OUT_SEEDS = tuple(range(750, 798))
EIGHTH_HELD_OUT_SEEDS = tuple(range(850, 898))
NINTH_HELD_OUT_SEEDS = tuple(range(950, 998))
TENTH_HELD_OUT_SEEDS = tuple(range(1050, 1098))
ELEVENTH_HELD_OUT_SEEDS = tuple(range(1150, 1198))
TWELFTH_HELD_OUT_SEEDS = tuple(range(1250, 1298))
THIRTEENTH_HELD_OUT_SEEDS = tuple(range(1350, 1398))
FOURTEENTH_HELD_OUT_SEEDS = tuple(range(1450, 1498))
FIFTEENTH_HELD_OUT_SEEDS = tuple(range(1550, 1598))
SIXTEENTH_HELD_OUT_SEEDS = tuple(range(1650, 1698))
SEVENTEENTH_HELD_OUT_SEEDS = tuple(range(1750, 1798))
SIZE_RANGE_M = (0.08, 0.30)          # the object's largest dimension
TABLE_PLANE = (0.0, 0.0, 1.0, 0.0)   # the table z = 0, object above it
SEED_BASE = 70_000                   # this suite's random streams, apart from the realistic suite's
_DEG = math.pi / 180


def _rot(axis, deg):
    c, s = math.cos(deg * _DEG), math.sin(deg * _DEG)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


ALONG_X = _rot("y", 90)   # a cylinder's own z axis turned onto x
ALONG_Y = _rot("x", -90)  # ... onto y


def _part(kind, R=None, at=(0.0, 0.0, 0.0), **dims):
    """A part in the object frame: its description and object_from_part (4, 4)."""
    return dict(kind=kind, dims=dims, T=make_transform(np.eye(3) if R is None else R, np.asarray(at, float)))


def _rounded_box(half, rng):
    """A superquadric box with rounded edges: half-sizes (3,) and exponents 0.2-0.5."""
    return {"a1": half[0], "a2": half[1], "a3": half[2], "e1": float(rng.uniform(0.2, 0.5)),
            "e2": float(rng.uniform(0.2, 0.5))}


def _rounded_cylinder(radius, half_height, rng):
    """A superquadric cylinder with rounded rims: e1 0.1-0.25, a round cross-section."""
    return {"a1": radius, "a2": radius, "a3": half_height, "e1": float(rng.uniform(0.1, 0.25)), "e2": 1.0}


def _family_parts(family, rng, s):
    """The parts of one object of largest dimension about ``s`` (metres), object frame z up."""
    u = rng.uniform
    if family == "mug":
        h, r = s * u(0.75, 1.0), s * u(0.25, 0.36)
        reach, t, hh = s * u(0.12, 0.2), s * u(0.05, 0.09), h * u(0.45, 0.7)
        body = (_part("cylinder", radius=r, height=h) if rng.random() < 0.5 else
                _part("superquadric", params=_rounded_cylinder(r, h / 2, rng)))
        hx = reach + 0.03 * s   # reaches into the body wall
        half = [hx / 2, t / 2, hh / 2]
        at = (r - 0.03 * s + hx / 2, 0.0, u(-0.1, 0.1) * h)
        handle = (_part("box", at=at, size=[2 * v for v in half]) if rng.random() < 0.5 else
                  _part("superquadric", at=at, params=_rounded_box(half, rng)))
        return [body, handle]
    if family == "bottle":
        rb, hb = s * u(0.14, 0.22), s * u(0.5, 0.65)
        rn = rb * u(0.3, 0.5)
        cap = rng.random() < 0.5
        hc = s * u(0.05, 0.08) if cap else 0.0
        over = 0.02 * s
        hn = s - hb - hc + over
        body = (_part("cylinder", at=(0, 0, hb / 2), radius=rb, height=hb) if rng.random() < 0.5 else
                _part("superquadric", at=(0, 0, hb / 2), params=_rounded_cylinder(rb, hb / 2, rng)))
        parts = [body, _part("cylinder", at=(0, 0, hb - over + hn / 2), radius=rn, height=hn)]
        if cap:
            parts.append(_part("cylinder", at=(0, 0, s - hc / 2), radius=rn * u(1.15, 1.4), height=hc + over))
        return parts
    if family == "hammer":
        L, rh = s * u(0.85, 1.0), s * u(0.035, 0.06)
        hl, hc = s * u(0.3, 0.45), s * u(0.08, 0.13)
        half = [hc / 2, hl / 2, hc / 2]
        at = (L / 2 - hc / 2, 0.0, 0.0)
        head = (_part("box", at=at, size=[2 * v for v in half]) if rng.random() < 0.5 else
                _part("superquadric", at=at, params=_rounded_box(half, rng)))
        # the handle flush with the head's underside, so that lying flat both touch the table
        return [_part("cylinder", R=ALONG_X, at=(0.0, 0.0, rh - hc / 2), radius=rh, height=L - hc / 2), head]
    if family == "drill":
        bl, bh, bw = s * u(0.55, 0.72), s * u(0.18, 0.25), s * u(0.14, 0.2)
        rb, lb = bh * u(0.22, 0.35), s * u(0.15, 0.25)
        gh, gx = s * u(0.4, 0.55), s * u(0.14, 0.2)
        body = (_part("box", size=[bl, bw, bh]) if rng.random() < 0.5 else
                _part("superquadric", params=_rounded_box([bl / 2, bw / 2, bh / 2], rng)))
        barrel = _part("cylinder", R=ALONG_X, at=(bl / 2 + lb / 2 - 0.02 * s, 0, u(-0.15, 0.15) * bh),
                       radius=rb, height=lb + 0.02 * s)
        gat = (-bl / 2 + u(0.15, 0.3) * bl + gx / 2, 0.0, -(bh / 2 + gh / 2 - 0.03 * s))
        ghalf = [gx / 2, bw / 2, (gh + 0.03 * s) / 2]   # as wide as the body: on its side both touch
        grip = (_part("box", at=gat, size=[2 * v for v in ghalf]) if rng.random() < 0.5 else
                _part("superquadric", at=gat, params=_rounded_box(ghalf, rng)))
        return [body, barrel, grip]
    if family == "L bracket":
        w, t, l2 = s * u(0.2, 0.5), s * u(0.08, 0.2), s * u(0.5, 1.0)
        return [_part("box", at=(0, 0, t / 2), size=[s, w, t]),
                _part("box", at=(s / 2 - t / 2, 0, l2 / 2), size=[t, w, l2])]
    if family == "T handle":
        t1, t2, ls = s * u(0.1, 0.2), s * u(0.08, 0.16), s * u(0.5, 1.0)
        bar = (_part("cylinder", R=ALONG_X, at=(0, 0, ls + t1 / 2 - 0.02 * s), radius=t1 / 2, height=s)
               if rng.random() < 0.5 else _part("box", at=(0, 0, ls + t1 / 2 - 0.02 * s), size=[s, t1, t1]))
        stem = (_part("cylinder", at=(0, 0, ls / 2), radius=t2 / 2, height=ls) if rng.random() < 0.5 else
                _part("box", at=(0, 0, ls / 2), size=[t2, t2, ls]))
        return [bar, stem]
    if family == "two balls":
        r1 = 1.0
        r2 = r1 * u(0.5, 0.9)
        d = r2 * u(0.15, 0.35)   # how deep the upper sits in the lower
        k = s / (2 * r1 + 2 * r2 - d)
        r1, r2, d = r1 * k, r2 * k, d * k
        return [_part("sphere", at=(0, 0, r1), radius=r1), _part("sphere", at=(0, 0, 2 * r1 + r2 - d), radius=r2)]
    if family == "stool":
        H, D = s * u(0.7, 1.0), s * u(0.6, 1.0)
        scale = s / max(H, D)
        H, D = H * scale, D * scale
        ts, n = s * u(0.06, 0.12), int(rng.choice((3, 4)))
        rl = s * u(0.03, 0.06)
        round_seat = rng.random() < 0.5
        seat = (_part("cylinder", at=(0, 0, H - ts / 2), radius=D / 2, height=ts) if round_seat else
                _part("box", at=(0, 0, H - ts / 2), size=[D, D, ts]))
        reach = (0.38 if round_seat else 0.42) * D
        a0 = u(0, 360) if n == 3 else 45.0
        legs = []
        box_legs = rng.random() < 0.5
        for i in range(n):
            a = (a0 + i * 360.0 / n) * _DEG
            at = (reach * math.cos(a), reach * math.sin(a), (H - ts + 0.01 * s) / 2)
            legs.append(_part("box", at=at, size=[2 * rl, 2 * rl, H - ts + 0.01 * s]) if box_legs else
                        _part("cylinder", at=at, radius=rl, height=H - ts + 0.01 * s))
        return [seat, *legs]
    raise ValueError(f"unknown family {family!r}")


# the poses an object of each family rests in on a table (object frame z up as built above)
REST_POSES = {
    "mug": {"upright": np.eye(3), "on its side, handle up": _rot("y", -90)},
    "bottle": {"upright": np.eye(3), "on its side": _rot("y", 90)},
    "hammer": {"flat": np.eye(3)},
    "drill": {"on its side": _rot("x", 90)},   # on its grip it would tip over (the grip is behind the centroid)
    "L bracket": {"standing": np.eye(3), "flat": _rot("x", 90)},
    "T handle": {"on its bar": _rot("x", 180), "flat": _rot("x", 90)},
    "two balls": {"upright": np.eye(3)},
    "stool": {"upright": np.eye(3), "upside down": _rot("x", 180)},
}


def _scaled(parts, k):
    """The parts grown by the factor ``k`` about the object frame's origin."""
    out = []
    for p in parts:
        d = {}
        for name, v in p["dims"].items():
            if name == "params":
                d[name] = {q: (w * k if q in ("a1", "a2", "a3") else w) for q, w in v.items()}
            else:
                d[name] = [w * k for w in v] if isinstance(v, list) else v * k
        T = p["T"].copy()
        T[:3, 3] *= k
        out.append(dict(p, dims=d, T=T))
    return out


def _part_dict(p, world_from_part):
    if p["kind"] == "superquadric":
        return {"type": "superquadric", "params": dict(p["dims"]["params"]),
                "pose": {"world_from_object": world_from_part.tolist()}}
    return {"type": p["kind"], **p["dims"], "pose": {"world_from_object": world_from_part.tolist()}}


def _union_doc(parts, world_from_object):
    return {"type": "union", "parts": [_part_dict(p, world_from_object @ p["T"]) for p in parts]}


def _extent(obj):
    """(lo (3,), hi (3,)) of a union description's mesh, world frame."""
    from stages.formats.solid_file import solid_from_dict

    V, _ = solid_from_dict(obj).mesh(48)
    return V.min(axis=0), V.max(axis=0)


def parts_scene(seed, family=None, views=3, placement="table"):
    """The scene dict of one seed (``family`` defaults to one chosen by the seed).

    Its ``suite`` block says the family, the true part count, the placement (and
    the rest pose on a table), the largest dimension (m) and the seed; a table
    scene carries ``support_plane`` [0, 0, 1, 0]."""
    if placement not in PLACEMENTS:
        raise ValueError(f"placement must be one of {PLACEMENTS}, not {placement!r}")
    if views < 2:
        raise ValueError("views must be at least 2")
    family = family or FAMILIES[seed % len(FAMILIES)]
    if family not in FAMILIES:
        raise ValueError(f"unknown family {family!r} (known: {', '.join(FAMILIES)})")
    fam = FAMILIES.index(family)
    obj_rng = np.random.default_rng((SEED_BASE, seed, fam))
    size = float(obj_rng.uniform(*SIZE_RANGE_M))
    parts = _family_parts(family, obj_rng, size)
    lo, hi = _extent(_union_doc(parts, np.eye(4)))
    parts = _scaled(parts, size / float((hi - lo).max()))   # the largest dimension exactly the drawn size
    colour = list(rs.COLOURS)[int(obj_rng.integers(len(rs.COLOURS)))]
    pose_rng = np.random.default_rng((SEED_BASE, seed, fam, PLACEMENTS.index(placement)))
    rest = None
    if placement == "table":
        names = list(REST_POSES[family])
        rest = names[int(pose_rng.integers(len(names)))]
        R = _rot("z", pose_rng.uniform(0, 360)) @ REST_POSES[family][rest]
    else:
        R = zyz_to_matrix(*np.radians(random_rotation_deg(pose_rng)))
    lo, hi = _extent(_union_doc(parts, make_transform(R, np.zeros(3))))
    spot = rs.TABLE + np.array([*pose_rng.uniform(-0.05, 0.05, 2), 0.0])
    if placement == "table":
        t = spot - np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])   # lowest point on z = 0
    else:
        t = spot + np.array([0, 0, 0.5 * size + pose_rng.uniform(0.0, 0.03)]) - (lo + hi) / 2
    obj = _union_doc(parts, make_transform(R, t))
    obj["color"] = rs.COLOURS[colour]
    lo, hi = lo + t, hi + t
    centre = (lo + hi) / 2
    extent = size
    view_rng = np.random.default_rng((SEED_BASE, seed, fam, 10 + views))
    fov = float(view_rng.uniform(48, 58))
    camera = {"width": 1280, "height": 960, "fov_deg": fov,
              "dist": [float(view_rng.uniform(-0.25, -0.05)), float(view_rng.uniform(0.0, 0.1)), 0.0005, -0.0003, 0.0]}
    # the realistic suite's close-up (2.6-3.6 times the size), but never so close that the bounding
    # sphere leaves the shorter side of the frame (the vertical: 960 of 1280 px)
    radius = 0.5 * float(np.linalg.norm(hi - lo))
    half_v = math.atan(0.75 * math.tan(math.radians(fov / 2)))
    distance = max(extent * float(view_rng.uniform(2.6, 3.6)), 1.25 * radius / math.sin(half_v))
    az0 = view_rng.uniform(0, 360)
    vs = []
    for i in range(views):
        el = ORTHO_ELEVATION_DEG + view_rng.uniform(-6, 6) if views <= 3 else view_rng.uniform(20, 60)
        focus = centre + view_rng.normal(size=3) * 0.04 * extent
        vs.append({"name": f"view_{i:02d}", "azimuth_deg": float(az0 + i * 360.0 / views + view_rng.uniform(-6, 6)),
                   "elevation_deg": float(el), "distance": float(distance), "focus": focus.tolist(),
                   "roll_deg": float(view_rng.uniform(-5, 5))})
    doc = {"format": "shapesil.scene/1", "units": "m", "object": obj, "camera": camera, "views": vs,
           "render": {"style": "realistic", "seed": int(SEED_BASE + 1000 * fam + seed)},
           "suite": {"seed": int(seed), "family": family, "parts": len(parts), "placement": placement,
                     "rest_pose": rest, "views": int(views), "colour": colour, "size_m": extent}}
    if placement == "table":
        doc["support_plane"] = list(TABLE_PLANE)
    return doc


@dataclass
class PartsCapture:
    seed: int
    condition: str         # "ideal" or "realistic"
    scene: object          # stages.sim.simulate.Scene (its solid is the truth: the union)
    doc: dict              # the scene dict
    masks: list            # (H, W) bool: the silhouettes the pipeline is given
    exact_masks: list      # the renderer's silhouettes
    views: ViewSet         # the poses the pipeline is told
    true_views: ViewSet    # the poses the silhouettes were made from
    images: list | None    # the realistic renders (BGR uint8), None in the ideal condition

    @property
    def support_plane(self):
        """(4,) the table's plane when the object rests on it, else None."""
        sp = self.doc.get("support_plane")
        return tuple(sp) if sp is not None else None


def ideal_capture(seed, family=None, views=3, placement="table", doc=None):
    """Exact silhouettes from the exact poses (no images rendered)."""
    doc = doc or parts_scene(seed, family, views, placement)
    sc = scene_from_dict(doc)
    masks = [render_silhouette(sc.solid, sc.camera, T) for _, T in sc.poses]
    vs = ViewSet([View(n, sc.camera, T) for n, T in sc.poses], units=sc.units)
    return PartsCapture(seed, "ideal", sc, doc, masks, masks, vs, vs, None)


def realistic_parts_capture(seed, family=None, views=3, placement="table", doc=None):
    """Realistic renders (clutter, light, noise, JPEG), ``segment auto`` silhouettes and camera
    poses off by ``realistic_suite.POSE_ERROR_DEG`` / ``POSE_ERROR_FRACTION``."""
    from stages.segment import cameras_of, segment_images

    doc = doc or parts_scene(seed, family, views, placement)
    # the realistic suite's renderer and pose error, on this suite's own random streams
    cap = rs.realistic_capture(SEED_BASE + seed, doc=doc)
    masks, _ = segment_images(cap.images, "auto", cameras=cameras_of(cap.views))
    return PartsCapture(seed, "realistic", cap.scene, doc, list(masks), cap.exact_masks, cap.views, cap.true_views,
                        cap.images)


def parts_capture(seed, condition="ideal", family=None, views=3, placement="table"):
    """One scene in one condition (:data:`CONDITIONS`)."""
    if condition == "ideal":
        return ideal_capture(seed, family, views, placement)
    if condition == "realistic":
        return realistic_parts_capture(seed, family, views, placement)
    raise ValueError(f"condition must be one of {CONDITIONS}, not {condition!r}")
