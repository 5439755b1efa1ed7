"""Carve a surface point cloud from silhouettes: the thesis's Section 4.3.

1. Bounding sphere: its centre is the least-squares intersection of the rays
   through the silhouette centroids; its radius is 1.5 times the largest
   silhouette radius (the largest distance from the centre to a silhouette's
   boundary rays).
2. A golden-ratio (Fibonacci) sphere of N points on it.
3. Each point is shrunk towards the centre, once per view and analytically: the
   segment from the point to the centre projects onto the ray from the projected
   centre ``c`` through the projected point, so the outermost silhouette boundary
   crossing along that ray (a polar table of the boundary around ``c``) gives the
   image point where the segment enters the silhouette, and the 3D point on the
   segment that projects there has a closed form. The point ends at the innermost
   of the per-view positions.

Silhouettes are handled in undistorted normalized coordinates, so lens distortion
and an object anywhere in the frame need nothing special. Where a silhouette
touches the image border the object may continue beyond the frame: boundary
edges that run along the border count as "no constraint" (what lies beyond is
treated as silhouette), so that view never cuts away the hidden part and the other
views bound the hull there. If any point is left unshrunk by every view the
sphere was too small; it grows and the carve is redone.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from stages.errors import ShapesilError
from stages.formats.fileformats import check_output, format_string, write_ply
from stages.formats.viewset import read_views
from stages.geometry.poses import apply, invert
from stages.stage_options import option

log = logging.getLogger("shapesil")

GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))


@dataclass
class CarveOptions:
    SECTION = "carve"
    points: int = option(2000, "Points on the golden-ratio sphere (the carved cloud's size).", min=20, max=10_000_000)
    radius_factor: float = option(1.5, "Bounding sphere radius over the largest silhouette radius (thesis: 1.5).",
                                  min=1.0, max=10.0)
    polar_bins: int = option(4096, "Angular resolution of each view's polar table of the silhouette boundary.",
                             min=64, max=1_048_576)
    min_blob: float = option(0.05, "Carve: silhouette blobs smaller than this fraction of the largest are dropped.",
                             prefixed=True, min=0.0, max=1.0)
    max_growth: int = option(4, "Times the bounding sphere may grow when a point lies inside every silhouette.",
                             min=0, max=20)
    tolerance_px: float | None = option(None, "Carve: a point is cut only when it lies outside a silhouette by more "
                                        "than this many pixels (calibration error) [default: what the capture's "
                                        "calibration says a pose error moves a silhouette by, else 1 for segmented "
                                        "silhouettes and 0 for given ones].",
                                        kind="float", min=0.0, max=1000.0)
    misses: int | None = option(None, "Carve: views that may disagree: a point is cut only when more than this many "
                                "views put it outside their silhouette [default: for segmented silhouettes one per "
                                "six views, so 0 for up to five views and 2 for a ring of 16 photographs that lose a "
                                "shadowed part; 0 for given ones].",
                                kind="int", min=0, max=1000)
    extremes: int | None = option(None, "Carve: rounds of extra rays around the hull's local extremes, so thin parts' "
                                  "tips are reached (each halves the spacing; 0: off; not needed above 50000 points) "
                                  "[default: 3 for segmented silhouettes, 0 for given ones].",
                                  kind="int", min=0, max=10)
    object: str = option("largest", "Several objects in view: which one to reconstruct: largest (the most "
                         "volume as the views see it), nearest (to the cameras) or X,Y,Z (the one nearest that "
                         "point, world frame); a warning says how many were seen and which was taken.",
                         kind="str", metavar="largest|nearest|X,Y,Z")
    depth_prior: float = option(3.0, "Carve: where the views leave the hull open (two views, or all from nearly one "
                                "direction), it is closed at this many times the largest silhouette radius from the "
                                "centre (or before the nearest camera).", min=1.0, max=100.0)



    def check_given(self, given):
        """(option, message) for a value the options model cannot check by itself."""
        try:
            object_rule(self.object)
        except ShapesilError as exc:
            return [("object", str(exc))]
        return []

@dataclass
class Outline:
    """One view's silhouette boundary in normalized (undistorted) coordinates."""

    name: str
    points: np.ndarray       # (M, 2) closed polygon(s), concatenated
    next_index: np.ndarray   # (M,) index of each point's successor in its polygon
    on_border: np.ndarray    # (M,) bool: the pixel lies on the image border
    centroid: np.ndarray     # (2,) normalized centroid of the silhouette area
    touches_border: bool
    focal: float = 1.0       # pixels per normalized unit (to express pixel tolerances)


PROGRESS_AFTER_S = 1.0   # a step reports its progress once it has run this long


@dataclass
class CarveInfo:
    """What ``carve_outlines`` did: the bounding sphere, the tolerances in force, which views
    touched the border, and warnings (a list of sentences) for whoever reports them; through
    ``to_json`` the cloud.ply header's and the superquadric file's ``carve`` record."""

    sphere_centre: np.ndarray          # (3,) world frame
    sphere_radius: float
    sphere_growths: int
    view_radii: list                   # each view's silhouette radius about the centre (world units)
    unshrunk_points: int               # rays inside every silhouette out to the sphere
    extreme_rays: int
    tolerance_px: float
    misses: int
    extremes: int
    silhouettes: str
    support_plane: np.ndarray | None   # (4,)
    views: list                        # view names
    border_views: list                 # the views whose silhouette touches the image border
    options: CarveOptions
    warnings: list
    units: str | None = None           # carve_viewset: the view set's units
    time_s: dict | None = None         # carve_viewset: seconds per step

    def to_json(self, warnings=True):
        """The JSON record (``warnings=False``: without the warnings, when they are reported elsewhere)."""
        out = {
            "sphere_centre": self.sphere_centre.tolist(),
            "sphere_radius": self.sphere_radius,
            "sphere_growths": self.sphere_growths,
            "view_radii": list(self.view_radii),
            "unshrunk_points": self.unshrunk_points,
            "extreme_rays": self.extreme_rays,
            "tolerance_px": self.tolerance_px,
            "misses": self.misses,
            "extremes": self.extremes,
            "silhouettes": self.silhouettes,
            "support_plane": None if self.support_plane is None else [float(v) for v in self.support_plane],
            "views": list(self.views),
            "border_views": list(self.border_views),
            "options": asdict(self.options),
        }
        if warnings:
            out["warnings"] = list(self.warnings)
        if self.units is not None:
            out["units"] = self.units
        if self.time_s is not None:
            out["time_s"] = dict(self.time_s)
        return out


class StepProgress:
    """Forwards a step's progress (i, n, label) to ``callback(step, i, n, label)`` once the
    step has run for ``after`` seconds (default PROGRESS_AFTER_S): long steps show
    progress, short ones stay quiet. With ``step=None`` the callback is
    ``callback(i, n, label)``."""

    def __init__(self, callback, step=None, after=None):
        self.callback, self.step = callback, step
        self.after = PROGRESS_AFTER_S if after is None else after
        self.t0 = time.perf_counter()

    def __call__(self, i, n, label):
        if self.callback is None or time.perf_counter() - self.t0 < self.after:
            return
        if self.step is None:
            self.callback(i, n, label)
        else:
            self.callback(self.step, i, n, label)


def fibonacci_sphere(n):
    """(n, 3) unit vectors evenly spread by the golden angle."""
    i = np.arange(n, dtype=float)
    z = 1.0 - (2.0 * i + 1.0) / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = i * GOLDEN_ANGLE
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def external_contours(mask, min_component=0.05):
    """External contours of a bool mask, dropping blobs under ``min_component`` x the largest.

    Returns a list of (M, 2) int pixel-centre polygons with their areas (from the
    polygon, which is faster than labelling the whole image).
    """
    m = mask.view(np.uint8) if mask.dtype == bool else np.ascontiguousarray(mask > 0, dtype=np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return [], []
    areas = np.array([cv2.contourArea(c) + 0.5 * len(c) + 1.0 for c in contours])  # pixel count estimate
    keep = [i for i in range(len(contours)) if areas[i] >= min_component * areas.max()]
    return [contours[i].reshape(-1, 2) for i in keep], [float(areas[i]) for i in keep]


def silhouette_outline(mask, camera, name="view", min_component=0.05):
    """Extract a view's outline (pixel-centre contours, undistorted) from a bool mask."""
    contours, _ = external_contours(mask, min_component)
    if not contours:
        raise ShapesilError(f"view {name!r}: the silhouette is empty")
    nxt = []
    off = 0
    for c in contours:
        k = len(c)
        nxt.append(off + (np.arange(k) + 1) % k)
        off += k
    px = np.concatenate(contours).astype(float)
    H, W = mask.shape
    border = (px[:, 0] <= 0) | (px[:, 1] <= 0) | (px[:, 0] >= W - 1) | (px[:, 1] >= H - 1)
    m00 = m10 = m01 = 0.0
    for c in contours:
        M = cv2.moments(c.astype(np.float32))
        if M["m00"] > 0:
            m00, m10, m01 = m00 + M["m00"], m10 + M["m10"], m01 + M["m01"]
        else:  # a one-pixel-wide blob: use its points
            m00, m10, m01 = m00 + 1e-9, m10 + 1e-9 * c[:, 0].mean(), m01 + 1e-9 * c[:, 1].mean()
    cpx = np.array([[m10 / m00, m01 / m00]])
    return Outline(name, camera.pixels_to_normalized(px), np.concatenate(nxt), border,
                   camera.pixels_to_normalized(cpx)[0], bool(border.any()), camera.focal)


def polar_table(outline, c, bins, pad):
    """Outermost boundary distance from ``c`` per angle bin (normalized units).

    Bins whose outermost crossing is an edge along the image border are +inf
    (the object may continue beyond the frame). ``pad`` is added to every radius
    (half a pixel: pixel-centre contours lie that far inside the true boundary).
    """
    a = outline.points - c
    b = a[outline.next_index]
    border_edge = outline.on_border & outline.on_border[outline.next_index]
    ta, tb = np.arctan2(a[:, 1], a[:, 0]), np.arctan2(b[:, 1], b[:, 0])
    d = np.angle(np.exp(1j * (tb - ta)))  # signed sweep in (-pi, pi]
    lo = np.minimum(ta, ta + d)
    hi = np.maximum(ta, ta + d)
    step = 2 * np.pi / bins
    k0 = np.ceil((lo + np.pi) / step - 0.5).astype(np.int64)
    k1 = np.floor((hi + np.pi) / step - 0.5).astype(np.int64)
    counts = np.maximum(k1 - k0 + 1, 0)
    R = np.zeros(bins)
    total = int(counts.sum())
    if total:
        idx = np.repeat(np.arange(len(a)), counts)
        k = np.repeat(k0, counts) + (np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts))
        theta = (k + 0.5) * step - np.pi
        u = np.column_stack([np.cos(theta), np.sin(theta)])
        e = b[idx] - a[idx]
        num = a[idx, 0] * e[:, 1] - a[idx, 1] * e[:, 0]
        den = u[:, 0] * e[:, 1] - u[:, 1] * e[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(np.abs(den) > 1e-15, num / den, 0.0)
        radial = np.abs(den) <= 1e-15  # the edge lies along the ray: take its far end
        if radial.any():
            r[radial] = np.maximum(np.einsum("ij,ij->i", a[idx][radial], u[radial]),
                                   np.einsum("ij,ij->i", b[idx][radial], u[radial]))
        r = np.where(border_edge[idx], np.inf, r + pad)
        np.maximum.at(R, np.mod(k, bins), r)
    return R


def rays_intersection(origins, directions):
    """Least-squares point closest to all lines (origin (N, 3), unit direction (N, 3))."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for o, d in zip(origins, directions):
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ o
    if np.linalg.cond(A) > 1e12:
        raise ShapesilError("the views' centroid rays are parallel: the views must see the object from different directions")
    return np.linalg.solve(A, b)


def bounding_sphere(outlines, poses, radius_factor):
    """Thesis bounding sphere: (centre (3,) world, radius, per-view radii)."""
    origins, dirs = [], []
    for o, T in zip(outlines, poses):
        d = T[:3, :3] @ np.array([o.centroid[0], o.centroid[1], 1.0])
        origins.append(T[:3, 3])
        dirs.append(d / np.linalg.norm(d))
    centre = rays_intersection(np.array(origins), np.array(dirs))
    radii = []
    for o, T in zip(outlines, poses):
        Cc = apply(invert(T), centre[None])[0]
        if Cc[2] <= 0:
            raise ShapesilError(f"view {o.name!r}: the object centre estimate is behind the camera")
        rays = np.column_stack([o.points, np.ones(len(o.points))])
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        # distance from the centre to each boundary ray through the camera centre
        dist = np.linalg.norm(np.cross(rays, Cc), axis=1)
        radii.append(float(dist.max()))
    clean = [r for r, o in zip(radii, outlines) if not o.touches_border]
    radius = radius_factor * max(clean if clean else radii)
    return centre, radius, radii


def default_misses(n_views):
    """Views that may disagree by default: one per six views (0 for up to five views)."""
    return n_views // 6


def view_tables(outlines, cams, centre, bins, tolerance_px):
    """Per view (centre in the camera frame (3,), its projection (2,), polar table (bins,))."""
    tables = []
    for o, cam in zip(outlines, cams):
        Cc = apply(cam, centre[None])[0]
        c = Cc[:2] / Cc[2]
        # pixel-centre contours lie half a pixel inside the true boundary; the tolerance adds to that
        tables.append((Cc, c, polar_table(o, c, bins, (0.5 + tolerance_px) / o.focal)))
    return tables


def shrink_factors(dirs, radius, tables, cams, progress=None, names=None):
    """(V, N) per view: the fraction s in [0, 1] of each ray (from the sphere centre along
    ``dirs``, length ``radius``) that lies inside that view's silhouette cone.

    The segment from the point to the centre projects onto the image ray from the
    projected centre through the projected point; the outermost boundary crossing
    along it (the polar table) gives where the segment enters the silhouette, and
    the 3D point on the segment that projects there has a closed form. A part of
    the segment behind the camera is outside the cone: it is cut first.
    """
    out = np.ones((len(tables), len(dirs)))
    for vi, ((Cc, c, R), cam) in enumerate(zip(tables, cams)):
        D = dirs * radius @ cam[:3, :3].T  # segment direction P - C in camera frame
        # a segment reaching behind (or too close to) the camera plane is cut where it is still in front
        zmin = 0.05 * Cc[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            s0 = np.where(Cc[2] + D[:, 2] < zmin, (Cc[2] - zmin) / np.maximum(-D[:, 2], 1e-300), 1.0)
        s0 = np.clip(s0, 0.0, 1.0)
        D = D * s0[:, None]
        Pc = Cc + D
        p = Pc[:, :2] / Pc[:, 2:3]
        v = p - c
        rho = np.linalg.norm(v, axis=1)
        u = v / np.maximum(rho, 1e-300)[:, None]
        theta = np.arctan2(u[:, 1], u[:, 0])
        f = (theta + np.pi) / (2 * np.pi) * len(R) - 0.5
        k0 = np.floor(f).astype(np.int64)
        w = f - k0
        r0, r1 = R[np.mod(k0, len(R))], R[np.mod(k0 + 1, len(R))]
        with np.errstate(invalid="ignore"):
            rstar = np.where(np.isinf(r0) | np.isinf(r1), np.inf, (1 - w) * r0 + w * r1)
        s = s0.copy()
        shrink = rho > rstar
        if shrink.any():
            Du = np.einsum("ij,ij->i", D[shrink, :2], u[shrink])
            cu = u[shrink] @ c
            rs = rstar[shrink]
            den = Du - (cu + rs) * D[shrink, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.where(den > 0, rs * Cc[2] / den, 0.0)
            s[shrink] = s0[shrink] * np.clip(t, 0.0, 1.0)
        out[vi] = s
        if progress:
            progress(vi + 1, len(tables), f"view {names[vi] if names else vi + 1} ({len(dirs)} rays)")
    return out


def combine(S, misses):
    """Each ray's extent: the (misses + 1)-th smallest of the views' (a point is cut only
    when more than ``misses`` views put it outside their silhouette)."""
    if misses <= 0 or len(S) == 1:
        return S.min(axis=0)
    m = min(int(misses), len(S) - 1)
    return np.partition(S, m, axis=0)[m]


def plane_limit(centre, dirs, plane):
    """(N,) the largest t >= 0 with ``centre + t dirs`` on the object's side of ``plane`` (inf if none)."""
    n, d0 = plane[:3], plane[3]
    h = float(n @ centre + d0)       # height of the centre above the plane
    down = dirs @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(down < 0, h / -down, np.inf)
    return np.maximum(t, 0.0)


EXTREMES_UP_TO = 50_000   # above this many rays the sphere itself is dense enough


def extreme_budget(points, rounds):
    """(main rays, peaks per round): the rays kept for the extremes come out of ``points``."""
    if rounds <= 0 or points < 240 or points > EXTREMES_UP_TO:
        return points, 0
    per_round = max(2, points // 120)
    return points - rounds * 6 * per_round, per_round


def _extreme_rays(dirs, ext, count, spacing):
    """New ray directions around the hull's local extremes: six at ``spacing`` / 2 around
    each of the ``count`` rays that stand out most from their neighbours (ray length
    minus the longest neighbour's: positive at a tip)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(dirs)
    _, nb = tree.query(dirs, k=min(7, len(dirs)))
    ok = np.isfinite(ext)
    finite = np.where(ok, ext, -1e300)   # open rays never count as extremes, nor hide their neighbours'
    prominence = np.where(ok, finite - finite[nb[:, 1:]].max(axis=1), -np.inf)
    idx = np.argsort(-prominence)[:count]
    d = dirs[idx]
    a = np.where(np.abs(d[:, 0:1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(d, a)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(d, t1)
    ang = np.arange(6) * (np.pi / 3) + 0.3
    off = 0.5 * spacing
    new = (d[:, None, :] + off * (np.cos(ang)[None, :, None] * t1[:, None, :] + np.sin(ang)[None, :, None] * t2[:, None, :]))
    new = new.reshape(-1, 3)
    return new / np.linalg.norm(new, axis=1, keepdims=True)


def carve_outlines(outlines, poses, options=None, plane=None, tolerance_px=None, progress=None, exact=False):
    """The carve itself, on prepared outlines: returns (points (N, 3), CarveInfo).

    ``plane`` ((4,) [nx, ny, nz, d], the object on the +n side) cuts every ray
    at the plane; ``tolerance_px`` (default: ``options.tolerance_px``, else what
    the caller knows of the calibration, else 1) grows every silhouette by that
    many pixels before carving (calibration error); ``options.misses`` views may
    disagree with a point before it is cut. ``exact``: the silhouettes were given,
    not segmented; unless the options or the calibration say otherwise they are
    carved tight, as the thesis does (no tolerance, no misses, no extra rays: the
    tolerance costs a thesis fit on exact silhouettes about 0.03 of IoU, see
    docs/carve.md).
    """
    opt = options or CarveOptions()
    if len(outlines) < 2:
        raise ShapesilError(f"carving needs at least two views with silhouettes, got {len(outlines)}")
    tol, misses, extremes = carve_settings(opt, len(outlines), tolerance_px, exact)
    centre, radius, radii, origins, cap = carve_sphere(outlines, poses, opt, plane)
    cams = [invert(T) for T in poses]
    tables = view_tables(outlines, cams, centre, opt.polar_bins, tol)
    n_main, per_round = extreme_budget(opt.points, extremes)
    dirs = fibonacci_sphere(n_main)
    limit = plane_limit(centre, dirs, plane) if plane is not None else None
    radius, growth, ext, open_, unbounded = _grow_sphere(dirs, radius, cap, tables, cams, misses, limit, opt,
                                                         progress, [o.name for o in outlines])
    dirs, ext, limit, added = _add_extreme_rays(dirs, ext, open_, limit, centre, radius, tables, cams, misses,
                                                plane, extremes, per_round)
    if limit is not None:
        ext = np.minimum(ext, limit)
    warnings = []
    if unbounded:
        at_cameras = radius >= 0.9 * float(np.min(np.linalg.norm(origins - centre, axis=1))) - 1e-12
        warnings.append(f"{unbounded} of {n_main} rays lie inside every view's silhouette out to {radius:.4g} "
                        f"from the centre: the views leave the hull open in some direction (too few or too similar "
                        f"views{'' if plane is None else ', and the support plane does not close it'}); it is cut "
                        f"there at {'the cameras' if at_cameras else f'{opt.depth_prior:g} times the largest silhouette radius'}")
    points = centre + ext[:, None] * dirs
    info = CarveInfo(
        sphere_centre=np.array(centre, float), sphere_radius=float(radius), sphere_growths=growth, view_radii=radii,
        unshrunk_points=unbounded, extreme_rays=int(added), tolerance_px=float(tol), misses=int(misses),
        extremes=int(extremes), silhouettes="given: carved tight" if exact else "segmented: carved with tolerance",
        support_plane=None if plane is None else np.array(plane, float), views=[o.name for o in outlines],
        border_views=[o.name for o in outlines if o.touches_border], options=opt, warnings=warnings)
    return points, info


def carve_settings(opt, n_views, tolerance_px=None, exact=False):
    """(tolerance px, views that may miss, extreme-ray rounds) in force: the options', else what
    ``carve_outlines`` says of given (exact) and segmented silhouettes."""
    tol = opt.tolerance_px if opt.tolerance_px is not None else (
        tolerance_px if tolerance_px is not None else (0.0 if exact else 1.0))
    misses = opt.misses if opt.misses is not None else (0 if exact else default_misses(n_views))
    misses = min(misses, n_views - 2)  # two views always have to agree
    extremes = opt.extremes if opt.extremes is not None else (0 if exact else 3)
    return tol, misses, extremes


def carve_sphere(outlines, poses, opt, plane=None):
    """The sphere the rays start from: (centre (3,), radius, each view's radius, camera origins (V, 3),
    the radius it may grow to: short of every camera and of ``opt.depth_prior`` silhouette radii)."""
    centre, radius, radii = bounding_sphere(outlines, poses, opt.radius_factor)
    if plane is not None:
        height = float(plane[:3] @ centre + plane[3])
        if height <= -max(radii):  # far under the plane: the plane is wrong, not the object
            raise ShapesilError("the support plane passes above the object's centre as the views see it "
                                "(n.x + d must be positive on the object's side): check its sign and units")
        if height <= 0.05 * max(radii):
            # a flat object lying on the plane: the rays through the silhouette centroids meet at, or a
            # little under, the plane; carve from a centre just above it
            centre = centre + (0.05 * max(radii) - height) * np.asarray(plane[:3], float)
    origins = np.array([T[:3, 3] for T in poses])
    # the sphere never reaches a camera, nor past the prior on what the views leave open
    cap = min(0.9 * float(np.min(np.linalg.norm(origins - centre, axis=1))), opt.depth_prior * max(radii))
    if radius > cap:
        radius = cap
    return centre, radius, radii, origins, cap


def _grow_sphere(dirs, radius, cap, tables, cams, misses, limit, opt, progress, names):
    """Shrink the rays; while some stay inside every silhouette (and the plane does not stop them), grow
    the sphere by half (up to ``cap``, ``opt.max_growth`` times): (radius, growths, extents (N,),
    open rays (N,) bool, how many)."""
    growth = 0
    while True:
        S = shrink_factors(dirs, radius, tables, cams, progress, names)
        s = combine(S, misses)
        ext = s * radius
        open_ = s >= 1.0
        if limit is not None:
            open_ &= limit > radius   # a ray the plane stops is bounded
        unbounded = int(np.sum(open_))
        if unbounded == 0 or growth >= opt.max_growth or radius >= cap * (1 - 1e-9):
            return radius, growth, ext, open_, unbounded
        growth += 1
        radius = min(radius * 1.5, cap)
        log.info("carve: %d points were inside every silhouette; sphere radius grown to %.4g", unbounded, radius)


def _add_extreme_rays(dirs, ext, open_, limit, centre, radius, tables, cams, misses, plane, extremes, per_round):
    """Rounds of extra rays about the farthest bounded ones (the tips a uniform sphere misses):
    (directions, extents, plane limits, how many were added)."""
    added = 0
    if not per_round:
        return dirs, ext, limit, added
    spacing = math.sqrt(4 * math.pi / len(dirs))
    for _ in range(extremes):
        new = _extreme_rays(dirs, np.where(open_, -np.inf, ext), per_round, spacing)
        if len(new) == 0:
            break
        Sn = shrink_factors(new, radius, tables, cams)
        sn = combine(Sn, misses)
        dirs = np.concatenate([dirs, new])
        ext = np.concatenate([ext, sn * radius])
        on = sn >= 1.0
        if plane is not None:
            ln = plane_limit(centre, new, plane)
            limit = np.concatenate([limit, ln])
            on &= ln > radius
        open_ = np.concatenate([open_, on])
        added += len(new)
        spacing *= 0.5
    return dirs, ext, limit, added


def prepare_outlines(viewset, options=None, masks=None):
    """Load (or take) each view's silhouette and extract its outline; warns about borders."""
    opt = options or CarveOptions()
    outlines, poses, warnings = [], [], []
    for i, v in enumerate(viewset.views):
        mask = masks[i] if masks is not None else v.load_silhouette()
        if not np.any(mask):
            raise ShapesilError(f"view {v.name!r}: the silhouette is empty ({v.silhouette or 'in memory'})")
        if np.all(mask):
            raise ShapesilError(f"view {v.name!r}: the silhouette is object everywhere ({v.silhouette or 'in memory'}, "
                                f"every pixel of the {mask.shape[1]}x{mask.shape[0]} frame): the segmentation found no "
                                "background, or the object fills the whole view")
        o = silhouette_outline(mask, v.camera, v.name, opt.min_blob)
        if o.touches_border:
            warnings.append(f"view {v.name!r}: the silhouette touches the image border (object cut off); the part beyond the frame is left to the other views")
        outlines.append(o)
        poses.append(v.world_from_camera)
    return outlines, poses, warnings


def silhouettes_given(viewset, masks=None):
    """Were the silhouettes given (exact, e.g. rendered) rather than segmented? True when they are read
    from a views.json that no segmentation wrote (no ``segment`` record); masks handed over in memory
    are of unknown origin, so not."""
    return masks is None and "segment" not in viewset.extra and all(v.silhouette is not None for v in viewset.views)


def carve_viewset(viewset, options=None, masks=None, support_plane=None, progress=None, exact=None):
    """Carve from a ViewSet (silhouettes loaded from disk unless ``masks`` given); the
    support plane is ``support_plane`` or else the view set's own. ``exact`` (default:
    ``silhouettes_given``): carve tight (see ``carve_outlines``)."""
    t0 = time.perf_counter()
    exact = silhouettes_given(viewset, masks) if exact is None else exact
    opt = options or CarveOptions()
    if masks is None:
        masks = [v.load_silhouette() for v in viewset.views]
    masks, several = choose_object(masks, viewset.views, opt.object, opt.min_blob)
    outlines, poses, warnings = prepare_outlines(viewset, options, masks)
    if several:
        warnings.insert(0, several)
    t1 = time.perf_counter()
    plane = support_plane if support_plane is not None else viewset.support_plane
    points, info = carve_outlines(outlines, poses, options, plane=plane, progress=progress, exact=exact)
    info.warnings = warnings + info.warnings
    info.units = viewset.units
    info.time_s = {"outlines": t1 - t0, "carve": time.perf_counter() - t1}
    return points, info


def cloud_comment(info, units=None, warnings=True):
    """The PLY header comment that carries the carve's units (``units``, else the CarveInfo's, else m) and
    its record (``CarveInfo.to_json(warnings)``)."""
    carve = info.to_json(warnings)
    carve.pop("units", None)
    meta = {"format": format_string("cloud"), "units": units or info.units or "m", "carve": carve}
    return "shapesil " + json.dumps(meta, separators=(",", ":"))


def run_carve(views_path, output, options=None, overwrite=False, support_plane=None, progress=None):
    """File-level entry: views.json -> cloud.ply. Returns the CarveInfo. ``support_plane``
    ((4,), world frame) overrides views.json's; ``progress(i, n, label)`` is told per step."""
    viewset = read_views(views_path)
    check_output(output, overwrite, inputs=viewset.files(), command="carve", writes=("cloud", (".ply",)))
    if len(viewset) < 2:
        raise ShapesilError(f"{viewset.path}: carving needs at least two views, the file has {len(viewset)}")
    t0 = time.perf_counter()
    points, info = carve_viewset(viewset, options, support_plane=support_plane, progress=StepProgress(progress))
    log_carve(info, len(points), time.perf_counter() - t0)
    write_ply(output, points, [cloud_comment(info)])
    return info


def log_carve(info, n, seconds):
    log.info("carve: %d points from %d views (%s), bounding sphere radius %.4g%s, %s: silhouettes grown by %.3g px, "
             "%d view(s) may disagree%s, %.1f ms", n, len(info.views), ", ".join(info.views), info.sphere_radius,
             f" after {info.sphere_growths} growth(s)" if info.sphere_growths else "",
             info.silhouettes, info.tolerance_px, info.misses,
             ", cut at the support plane" if info.support_plane is not None else "", 1000 * seconds)
    log.debug("carve: sphere centre %s, view radii %s, %d points never shrunk", info.sphere_centre.tolist(),
              info.view_radii, info.unshrunk_points)


# --- several objects in view ----------------------------------------------------------------

def object_rule(value):
    """``"largest"``, ``"nearest"`` or a (3,) point from ``"X,Y,Z"``; ShapesilError otherwise."""
    if value in ("largest", "nearest"):
        return value
    try:
        xyz = np.array([float(v) for v in str(value).split(",")])
    except ValueError:
        xyz = np.zeros(0)
    if xyz.shape != (3,) or not np.all(np.isfinite(xyz)):
        raise ShapesilError(f"expected largest, nearest or X,Y,Z (three numbers, world frame), got {value!r}")
    return xyz


def _bounding_box(mask):
    """(row slice, column slice) of a mask's set pixels, or None when it has none."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if not len(rows):
        return None
    return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)


def _blobs(mask, min_fraction):
    """[(M,) bool mask per connected part at least ``min_fraction`` of the largest], largest first
    (labelled within the mask's bounding box: the object is a small part of a large image)."""
    box = _bounding_box(mask)
    if box is None:
        return [mask]
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask[box].astype(np.uint8), connectivity=8)
    if n <= 2:
        return [mask]
    areas = stats[1:, cv2.CC_STAT_AREA]
    order = np.argsort(-areas)
    out = []
    for k in order:
        if areas[k] >= min_fraction * areas[order[0]]:
            blob = np.zeros_like(mask)
            blob[box] = labels == (k + 1)
            out.append(blob)
    return out


def _ray(view, blob):
    """(origin, unit direction) of the ray through a blob's centroid, world frame."""
    box = _bounding_box(blob)
    ys, xs = np.nonzero(blob[box])
    xy = view.camera.pixels_to_normalized(np.array([[xs.mean() + box[1].start, ys.mean() + box[0].start]], float))
    d = np.append(np.asarray(xy, float).reshape(-1)[:2], 1.0)
    T = view.world_from_camera
    w = T[:3, :3] @ d
    return T[:3, 3].copy(), w / np.linalg.norm(w)


def _meet(rays):
    """The least-squares meeting point of rays and its RMS distance from them."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for o, d in rays:
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ o
    x = np.linalg.lstsq(A, b, rcond=None)[0]
    dist = [np.linalg.norm((np.eye(3) - np.outer(d, d)) @ (x - o)) for o, d in rays]
    return x, float(np.sqrt(np.mean(np.square(dist))))


def find_objects(masks, views, min_fraction=0.05):
    """The separate objects the silhouettes show: [{"centre": (3,), "blobs": [blob mask per view],
    "size": volume-like size, "distance": mean distance from the cameras}], one entry per object whose
    parts in every view meet in 3D (each view's part whose centroid ray passes nearest)."""
    parts = [_blobs(np.asarray(m, bool), min_fraction) for m in masks]
    if max(len(p) for p in parts) < 2 or len(masks) < 2:
        return []
    rays = [[_ray(v, b) for b in p] for v, p in zip(views, parts)]
    ref = max(range(len(parts)), key=lambda i: len(parts[i]))
    found = {}
    for c in range(len(parts[ref])):
        chosen = {ref: c}
        x = None
        for _ in range(2):  # pick per view the part whose ray passes nearest the current meeting point
            for j in range(len(parts)):
                if j == ref:
                    continue
                if x is None:  # the first guess: the pairing with the ref ray that meets it best
                    best = min(range(len(parts[j])), key=lambda d: _meet([rays[ref][c], rays[j][d]])[1])
                else:
                    best = min(range(len(parts[j])),
                               key=lambda d: np.linalg.norm((np.eye(3) - np.outer(rays[j][d][1], rays[j][d][1]))
                                                            @ (x - rays[j][d][0])))
                chosen[j] = best
                x, _ = _meet([rays[i][chosen[i]] for i in sorted(chosen)])
        key = tuple(chosen[i] for i in range(len(parts)))
        if key in found:
            continue
        x, rms = _meet([rays[i][k] for i, k in enumerate(key)])
        dists = [float(np.linalg.norm(x - v.world_from_camera[:3, 3])) for v in views]
        # the part's area in the image at its distance: a length^2 per view; their mean^1.5 ~ a volume
        areas = [float(parts[i][k].sum()) * (dists[i] / float(views[i].camera.focal)) ** 2 for i, k in enumerate(key)]
        found[key] = {"centre": x, "blobs": [parts[i][k] for i, k in enumerate(key)], "rms": rms,
                      "size": float(np.mean(areas)) ** 1.5, "distance": float(np.mean(dists))}
    return list(found.values())


def _views_disagree(masks, views):
    """A warning when each view shows one object but the views' centroid rays miss each other by more
    than half the object's size: each view may have picked a different one of several objects."""
    if len(masks) < 2 or not all(np.any(m) for m in masks):
        return None
    rays = [_ray(v, np.asarray(m, bool)) for v, m in zip(views, masks)]
    x, rms = _meet(rays)
    sizes = [math.sqrt(float(np.count_nonzero(m))) * float(np.linalg.norm(x - v.world_from_camera[:3, 3]))
             / float(v.camera.focal) for v, m in zip(views, masks)]
    size = float(np.median(sizes))
    if not rms > 0.5 * size:
        return None
    return (f"the views' silhouettes may not show the same object: the rays through their centres miss each other "
            f"by {rms:.3g} (RMS) where the object is about {size:.3g} across; several objects may be in view, each "
            "view showing another. Give silhouettes that show every object (or --segment-method nonblack or color, "
            "which keep every part) and choose with --object largest|nearest|X,Y,Z")


def choose_object(masks, views, rule="largest", min_fraction=0.05):
    """Keep one object when the silhouettes show several: (masks, warning or None).

    ``rule``: "largest", "nearest" or "X,Y,Z" (see ``CarveOptions.object``). The warning says how
    many objects were seen, where, which one was taken and by what rule."""
    how = object_rule(rule)
    objects = find_objects(masks, views, min_fraction)
    if len(objects) < 2:
        return masks, _views_disagree(masks, views)
    if isinstance(how, str) and how == "largest":
        pick = max(objects, key=lambda o: o["size"])
        why = "--object largest: the most volume as the views see it"
    elif isinstance(how, str):
        pick = min(objects, key=lambda o: o["distance"])
        why = f"--object nearest: {pick['distance']:.3g} from the cameras on average"
    else:
        pick = min(objects, key=lambda o: float(np.linalg.norm(o["centre"] - how)))
        why = f"--object {rule}: the nearest to that point"

    def at(o):
        return "(" + ", ".join(f"{v:.3g}" for v in o["centre"]) + ")"

    others = ", ".join(at(o) for o in objects if o is not pick)
    warning = (f"{len(objects)} separate objects are in view; reconstructed the one at {at(pick)} ({why}), "
               f"not the one(s) at {others}; choose another with --object largest|nearest|X,Y,Z")
    return [np.asarray(b, bool) for b in pick["blobs"]], warning
