"""Refine a superquadric against the silhouettes themselves (past the thesis).

With three views the carved points carry perspective "shadows": parts of the
visual hull that no view can cut away, so any cost on those points keeps some of
that bias. The silhouettes say more. A superquadric with exponents below 2 is
convex, so its outline in a view is a convex curve, and everything about that
curve is analytic:

- its *support function*: the plane through the camera centre with normal
  ``(u, -h)`` touches the superquadric at the image offset ``h_sq(u)``. The 3D
  support function of a superquadric is the dual superquadric norm (exponents
  ``2 / (2 - e)``), so ``h_sq`` is the root of a convex scalar equation (a few
  monotone Newton steps) and its derivatives with respect to all 11 parameters
  follow from the implicit function theorem;
- its *points*: the touching points, projected, lie exactly on the outline.

The refinement minimises, over all 11 parameters, the signed distances (in
pixels) from the silhouette boundary points of every view to the superquadric's
outline, with a robust soft-L1 loss (~1 px scale) so a few pixels of segmentation
error or a stray blob do not pull. For a convex outline the signed distance of a
point ``m`` is ``max_u (<u, m> - h_sq(u))``; the maximising direction comes from
the outline polygon and, by the envelope theorem, the residual's gradient is
``-d h_sq(u) / d theta``. Boundary points are the sub-pixel cracks between object
and background pixels (unbiased on average, unlike any "outermost point"
measure); for a non-convex silhouette, chords of its convex hull stand in for the
concavities. Silhouettes are undistorted point by point, so lens distortion is
exact, and an object cut off by the image border gives no points along the
border, so the superquadric is free to continue beyond the frame.

The start is the thesis's fit. Because a carved cloud's principal axes can put
the symmetry axis in the wrong place, the fit and its two cyclic axis
permutations are first probed on a cheap support-function residual (16
directions per view) and the best one is refined. A result that still misses
the silhouettes systematically (the median of the residuals averaged along the
outline, so pixel noise averages out and a wrong fit does not) is retried from
more starts.

Camera poses are never exact, and one silhouette a few pixels off pulls the
shape. So each camera's pose is corrected jointly with the shape: a small turn
about its own centre and a small move of that centre, each with a Gaussian prior
(``--pose-sigma DEG,FRACTION``, or the capture's calibration: its hand-eye
spread and intrinsics RMS). The data decides wherever it can; the prior settles
what the silhouettes cannot tell apart (turning every camera to follow a moved
object changes no silhouette), so the object's position is only as good as the
cameras', while its shape and size are kept. (Pinning that common mode
explicitly, the object where the given poses agree, measured worse: the
silhouettes' perspective says a little about where the object is relative to
each camera.) The corrections are reported per view.

Two local solvers. The default (scipy's trust-region reflective, ``trf``) keeps
its iterates inside the bounds and slows down near them; a box's exponents
belong on their lower bound, so when the cameras had to be corrected its
answer could stay rounded and a few per cent too big. Then the search is run
again from the same probed starts with the bounded active-set solver
(``dogbox``), which lands on a bound at once, and the lower robust cost wins
(``--no-bounded-search``: off). Neither solver alone was better on every scene:
dogbox can stop early on a flat stretch, trf creeps at the bounds.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, replace

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from stages.carve import external_contours
from stages.errors import ShapesilError
from stages.fit import local_rotation
from stages.geometry import superquadric as sq
from stages.geometry.masks import mask_iou
from stages.geometry.outline import outline_points, support_with_grad, touching_points
from stages.geometry.poses import invert
from stages.geometry.rasterize import fill_polygons
from stages.geometry.rotations import matrix_from_rotvec
from stages.stage_options import option

log = logging.getLogger("shapesil")

_TINY = 1e-12


@dataclass
class RefineOptions:
    SECTION = "refine"
    directions: int = option(96, "Refine: outline polygon vertices per view.", prefixed=True,
                             min=8, max=4096)
    points: int = option(240, "Refine: silhouette boundary points per view.", prefixed=True,
                                  min=8, max=100_000)
    loss_scale: float = option(1.0, "Refine: robust loss scale (pixels).", prefixed=True,
                               min=0.01, max=100.0)
    loss: str = option("soft_l1", "Refine: robust loss of the boundary residuals.", prefixed=True,
                       choices=("linear", "soft_l1", "huber", "cauchy", "arctan"))
    e_min: float = option(0.01, "Refine: smallest exponent (sharp corners; silhouettes can tell).",
                          prefixed=True, min=0.005, max=1.9)
    e_max: float = option(1.9, "Refine: largest exponent (the outline's support function needs e < 2).",
                          prefixed=True, min=0.01, max=1.99)
    max_evals: int = option(40, "Refine: residual evaluations per start.", prefixed=True, min=1, max=10_000)
    probe_evals: int = option(30, "Refine: evaluations spent probing each starting candidate.", 
                             min=1, max=10_000)
    probe_directions: int = option(16, "Refine: directions per view while probing starts.", 
                                   min=4, max=1024)
    probe_good_px: float = option(0.3, "Refine: a probe this close (RMS px) is taken without trying the others.",
                                   min=0.0, max=100.0)
    min_blob: float = option(0.05, "Refine: silhouette blobs smaller than this fraction of the largest are ignored.",
                                  prefixed=True, min=0.0, max=1.0)
    concavity_px: float = option(0.0, "Refine: bridge silhouette dents deeper than this (px) with chords of the "
                                 "convex hull (0: off, every boundary point counts).", min=0.0, max=1000.0)
    retry_px: float | None = option(None, "Refine: a result whose boundary residuals, smoothed along the outline, "
                                    "miss by more than this (median px) is retried from more starts (noise averages "
                                    "out, a wrong fit does not) [default: 0.5 for segmented silhouettes, 0.2 for "
                                    "given ones, which a right fit meets to a tenth of a pixel].",
                                    kind="float", min=0.0, max=1000.0)
    retry_window: int = option(9, "Refine: boundary points averaged along the outline for that test.", min=1,
                               max=1000)
    retry_tail_px: float | None = option(None, "Refine: ... or whose smoothed residuals miss by more than this at "
                                         "the 90th percentile (a fit right along most of the outline and wrong along "
                                         "a part of it, such as a box taken for a diamond) [default: 2 for segmented "
                                         "silhouettes, 1 for given ones].", kind="float", min=0.0, max=1000.0)
    retries: int = option(4, "Refine: further starts refined fully when retrying.",  min=0, max=100)
    headings: int = option(6, "Refine: on a support plane, the upright starts' turns about its normal (a quarter "
                           "turn in this many steps, each box-like and round).", min=1, max=24)
    retry_done_px: float | None = option(None, "Refine: a retry whose smoothed residuals miss by at most this "
                                         "(median px, and within the tail test) ends the retrying [default: 0.1 "
                                         "for given silhouettes; 0 for segmented ones: every retry is refined].",
                                         kind="float", min=0.0, max=1000.0)
    poses: bool = option(True, "Refine: correct each camera's orientation jointly with the shape (the views' poses "
                         "are never exact).", prefixed=True)
    pose_sigma: tuple | None = option(None, "Refine: prior on each camera's pose error, DEG,FRACTION: rotation about "
                                      "its own centre (degrees) and translation as a fraction of its distance to the "
                                      "object [default: from the capture's calibration (hand-eye spread, intrinsics "
                                      "RMS) when views.json records it, else 0.2,0.002].", count=2, min=0.0, max=45.0,
                                      metavar="DEG,FRACTION")
    pose_shifts: bool = option(True, "Refine: correct the camera centres' positions too, not only their orientations.",
                               flag="--pose-shifts")
    shallow_px: float = option(0.1, "Refine: where the views leave a direction weakly seen (two views, or all from "
                               "nearly one direction), each pixel of the object's extent along it costs as much as "
                               "this misfit at every boundary point: of the shapes the silhouettes allow, the "
                               "shallowest (0: off).",
                               min=0.0, max=100.0)
    shallow_below: float = option(0.5, "Refine: ... below this view coverage (1: three orthogonal views, 0: one "
                                  "direction).", min=0.0, max=1.0)
    pose_prior_px: float = option(0.3, "Refine: weight of that prior: a correction of one sigma costs as much as this "
                                  "many pixels of misfit at every boundary point of the view.", min=0.001, max=100.0)
    polish_scale: float = option(2.0, "Refine: when the cameras had to be corrected and every view then agrees "
                                 "with the result (no view's RMS over --polish-below-px), polish it with the "
                                 "robust loss scale widened to this (px): the narrow scale that keeps a bad "
                                 "silhouette out also lets cameras that still disagree inflate a box (0: off).",
                                 prefixed=True, min=0.0, max=100.0)
    polish_below_px: float = option(3.0, "Refine: ... the largest per-view RMS (px) for that polish.", min=0.0,
                                    max=1000.0)
    polish_turned: float = option(0.3, "Refine: ... and only when some camera was corrected by at least this "
                                  "fraction of its prior (the views disagreed: consistent views need no polish).",
                                  min=0.0, max=100.0)
    polish_evals: int = option(5, "Refine: residual evaluations for that polish (it starts at the answer).",
                               min=1, max=10_000)
    bounded_search: bool = option(True, "Refine: when some camera had to be corrected (by --bounded-search-turned "
                                  "of its prior or more), search again from the same starts with a bounded active-set "
                                  "solver (dogbox) and keep the lower cost: a box's exponents belong on their lower "
                                  "bound, which the default interior solver only creeps towards, so under pose "
                                  "error boxes stayed rounded and a few per cent too big.", flag="--bounded-search")
    bounded_search_turned: float = option(0.2, "Refine: ... the fraction of its prior a camera must have been turned "
                                          "by for that second search (views that agree need none: it costs a "
                                          "second refinement).", min=0.0, max=100.0)

    def for_silhouettes(self, given):
        """These options with the retry thresholds not set filled in for ``given`` (exact, not segmented)
        silhouettes or segmented ones: a right fit meets exact silhouettes to a tenth of a pixel, so a
        fit that misses them by 0.3 px is a wrong one (a tight carve's start, refined, stopped there on
        3 of 20 of bench/bench_batch.py's captures at IoU 0.96-0.99, and is retried)."""
        px, tail, done = RETRY_GIVEN if given else RETRY_SEGMENTED
        return replace(self, retry_px=px if self.retry_px is None else self.retry_px,
                       retry_tail_px=tail if self.retry_tail_px is None else self.retry_tail_px,
                       retry_done_px=done if self.retry_done_px is None else self.retry_done_px)


RETRY_SEGMENTED = (0.5, 2.0, 0.0)   # retry_px, retry_tail_px, retry_done_px: segmentation noise and pose error
RETRY_GIVEN = (0.2, 1.0, 0.1)       # exact silhouettes
DEFAULT_POSE_SIGMA = (0.2, 0.002)   # a well-calibrated arm: 0.2 deg about the camera centre, 0.2 % of the distance


@dataclass
class CameraCorrection:
    """How the refinement corrected one camera's pose: turned by ``rotation_vector``
    ((3,) rad, camera frame) about its own centre, the centre moved by ``shift`` ((3,),
    world axes, the views' units); ``world_from_camera`` (4, 4) the corrected pose."""

    rotation_vector: np.ndarray
    shift: np.ndarray
    world_from_camera: np.ndarray

    @property
    def angle_deg(self):
        return float(np.degrees(np.linalg.norm(self.rotation_vector)))

    def to_json(self):
        return {"rotation_vector_deg": [float(v) for v in np.degrees(self.rotation_vector)],
                "angle_deg": self.angle_deg,
                "shift": [float(v) for v in self.shift], "shift_length": float(np.linalg.norm(self.shift)),
                "world_from_camera": self.world_from_camera.tolist()}


@dataclass
class CameraPrior:
    """One camera's pose prior: rotation sigma (deg, about its centre) and shift sigma (the views' units)."""

    rotation_deg: float
    shift: float

    def to_json(self):
        return {"rotation_deg": self.rotation_deg, "shift": self.shift}


@dataclass
class BoundaryResiduals:
    """The silhouette boundary points' signed distances to the outline (px), before and after."""

    rms_before: float
    rms_after: float
    median_abs_after: float
    max_abs_after: float
    systematic_after: float   # smoothed along each outline (``systematic_rms``, median): a misfit, not noise

    def to_json(self):
        return asdict(self)


@dataclass
class RefineInfo:
    """What ``refine`` did, for the next stages (arrays) and, through ``to_json``, the
    superquadric file's ``fit.refine`` block."""

    method: str
    residual_px: BoundaryResiduals
    per_view_rms_px: dict              # view name -> px
    start: str                         # the start that won
    starts_refined: list               # labels of the starts refined fully
    polished: bool
    searched_twice: bool
    solver: str                        # "trf" or "dogbox"
    start_costs: list                  # the probes' costs, lowest first
    evaluations: int
    status: int
    message: str
    boundary_points: int
    view_coverage: float
    shallow_prior: tuple | None        # ((3,) weak direction, weight) or None
    support_plane: np.ndarray | None   # (4,)
    camera_prior: dict | None          # view name -> CameraPrior (None: the poses were not refined)
    camera_prior_source: str | None
    camera_corrections: dict           # view name -> CameraCorrection (zero when the poses were not refined)
    time_s: float
    options: RefineOptions

    def world_from_camera(self, names):
        """(V, 4, 4) the corrected poses of the views ``names``."""
        return np.stack([self.camera_corrections[n].world_from_camera for n in names])

    def to_json(self):
        return {
            "method": self.method,
            "residual_px": self.residual_px.to_json(),
            "per_view_rms_px": dict(self.per_view_rms_px),
            "start": self.start,
            "starts_refined": list(self.starts_refined),
            "polished": self.polished,
            "searched_twice": self.searched_twice,
            "solver": self.solver,
            "start_costs": list(self.start_costs),
            "evaluations": self.evaluations,
            "status": self.status,
            "message": self.message,
            "boundary_points": self.boundary_points,
            "view_coverage": self.view_coverage,
            "shallow_prior": None if self.shallow_prior is None else
            {"direction": [float(v) for v in self.shallow_prior[0]], "weight": float(self.shallow_prior[1])},
            "support_plane": None if self.support_plane is None else [float(v) for v in self.support_plane],
            "camera_prior": None if self.camera_prior is None else
            {k: p.to_json() for k, p in self.camera_prior.items()},
            "camera_prior_source": self.camera_prior_source,
            "camera_corrections": {k: c.to_json() for k, c in self.camera_corrections.items()},
            "camera_corrections_deg": {k: c.angle_deg for k, c in self.camera_corrections.items()},
            "time_s": self.time_s,
            "options": asdict(self.options),
        }


@dataclass
class ViewSilhouette:
    """What the refinement needs of one view's silhouette (normalized coordinates)."""

    name: str
    camera_from_world: np.ndarray
    focal: float
    points: np.ndarray     # (P, 2) boundary points (and hull chords over concavities)
    u: np.ndarray          # (K, 2) probe directions
    h: np.ndarray          # (K,) silhouette hull support in those directions
    one_sided: np.ndarray  # (K,) the extreme point lies on the image border


def directions(k):
    t = (np.arange(k) + 0.5) * (2 * np.pi / k)
    return np.column_stack([np.cos(t), np.sin(t)])


def crack_points(mask, min_component=0.05):
    """Sub-pixel boundary points (P, 2) in pixels: midpoints between 4-neighbouring
    object and background pixel centres (blobs under ``min_component`` dropped,
    holes filled).

    Under the pixel-centre sampling model the true boundary crosses each such
    pair uniformly at random, so the midpoints are unbiased. Returns the points
    and a (P,) flag for points next to the image border."""
    contours, areas = external_contours(mask, min_component)
    if not contours:
        return np.zeros((0, 2)), np.zeros(0, bool)
    H, W = mask.shape
    pts = np.concatenate(contours)
    x0, y0 = np.maximum(pts.min(axis=0) - 2, 0)
    x1, y1 = np.minimum(pts.max(axis=0) + 3, [W, H])
    # redraw only the kept blobs, holes filled: the outline is the object's outer boundary
    roi = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.drawContours(roi, [c - [x0, y0] for c in contours], -1, 1, thickness=cv2.FILLED)
    roi = roi.astype(bool)
    iy, ix = np.nonzero(roi[:, :-1] != roi[:, 1:])
    hx = np.column_stack([ix + 0.5, iy])
    iy, ix = np.nonzero(roi[:-1, :] != roi[1:, :])
    vy = np.column_stack([ix, iy + 0.5])
    px = np.concatenate([hx, vy]).astype(float) + [x0, y0]
    border = (px[:, 0] < 1) | (px[:, 1] < 1) | (px[:, 0] > W - 2) | (px[:, 1] > H - 2)
    return px, border


def prepare_view(mask, camera, world_from_camera, name="view", options=None):
    """Boundary points and probe supports of one silhouette, in normalized coordinates.

    Every sub-pixel boundary point counts except those on the image border; they
    are ordered by angle about the silhouette's centre (so residuals can be
    smoothed along the outline) and thinned to ``options.points``. With
    ``concavity_px`` > 0, points deeper than that inside the silhouette's convex
    hull are replaced by chords of the hull (off by default: a clutter blob
    stuck to the silhouette makes long false chords, and the robust loss already
    discounts a concavity a convex outline cannot follow)."""
    opt = options or RefineOptions()
    check_silhouette_has_background(mask, name)
    px, border = crack_points(mask, opt.min_blob)
    if len(px) < 3 or border.all():
        raise ShapesilError(f"view {name!r}: the silhouette is empty")
    m = camera.pixels_to_normalized(px)
    f = camera.focal
    hull_idx = cv2.convexHull(m.astype(np.float32), returnPoints=False).ravel()
    hull = m[hull_idx]
    pts = m[~border]
    if opt.concavity_px > 0:
        pts = _bridge_concavities(m, border, hull, camera, opt.concavity_px)
    order = np.argsort(np.arctan2(*(pts - pts.mean(axis=0)).T[::-1]))
    if len(pts) > opt.points:
        order = order[np.linspace(0, len(pts) - 1, opt.points).astype(int)]
    pts = pts[order]
    u = directions(opt.probe_directions)
    proj = u @ hull.T
    arg = proj.argmax(axis=1)
    hb = border[hull_idx]
    return ViewSilhouette(name, invert(world_from_camera), f, pts, u, proj[np.arange(len(u)), arg], hb[arg])


def check_silhouette_has_background(mask, name):
    """A silhouette that is object everywhere (or touches every side of the frame all
    along) says the segmentation found no background: name that, not "empty"."""
    mask = np.asarray(mask, bool)
    if mask.size and mask.all():
        raise ShapesilError(f"view {name!r}: the silhouette is object everywhere (every pixel of the "
                            f"{mask.shape[1]}x{mask.shape[0]} frame): the segmentation found no background, "
                            "or the object fills the whole view; check the silhouette or move the camera back")


def _bridge_concavities(m, border, hull, camera, concavity_px):
    """Boundary points within ``concavity_px`` of the convex hull, and hull chords over deeper dents."""
    f = camera.focal
    nxt = np.roll(hull, -1, axis=0)
    e = nxt - hull
    L = np.linalg.norm(e, axis=1)
    ok = L > 0
    n = np.zeros_like(e)
    n[ok] = np.column_stack([e[ok, 1], -e[ok, 0]]) / L[ok, None]
    if np.mean(np.einsum("ij,ij->i", n[ok], hull[ok] - m.mean(axis=0))) < 0:  # normals outwards
        n = -n
    depth = (n[ok] @ m.T - np.einsum("ij,ij->i", n[ok], hull[ok])[:, None]).max(axis=0)  # <= 0: inside the hull
    pts = m[(depth >= -concavity_px / f) & ~border]
    chords = []
    tree = cKDTree(m * f)
    for a, b, l in zip(hull[ok], nxt[ok], L[ok]):
        if l * f < 6:
            continue
        t = np.linspace(0, 1, int(l * f / 2) + 2)[1:-1]
        c = a + t[:, None] * (b - a)
        d, _ = tree.query(c * f)
        far = d > concavity_px
        if far.any():
            cpx = camera.normalized_to_pixels(c[far])
            inside = (cpx[:, 0] > 1) & (cpx[:, 1] > 1) & (cpx[:, 0] < camera.width - 2) & (cpx[:, 1] < camera.height - 2)
            chords.append(c[far][inside])
    return np.concatenate([pts] + chords) if chords else pts


# --- the superquadric's support (support_with_grad: stages/geometry/outline.py) ------------------------

class Projector:
    """The superquadric's image support for any (view, direction) pairs.

    Works in a normalised frame ``p' = (p - centre) / scale``; theta is
    [a1, a2, a3, e1, e2, ax, ay, az, px, py, pz] (sizes and centre normalised,
    rotation R0 Rx(ax) Ry(ay) Rz(az)).
    """

    def __init__(self, views, centre, scale):
        self.views = views
        self.Rcw0 = np.stack([v.camera_from_world[:3, :3] for v in views])
        self.Rcw = self.Rcw0.copy()
        self.O0 = np.stack([(-v.camera_from_world[:3, :3].T @ v.camera_from_world[:3, 3] - centre) / scale for v in views])
        self.O = self.O0.copy()
        self.focal = np.array([v.focal for v in views])

    def set_corrections(self, omegas, shifts=None):
        """Turn each camera by a small rotation (V, 3) (radians, camera frame) about its centre,
        and move its centre by ``shifts`` (V, 3) (world axes, normalised units)."""
        omegas = np.asarray(omegas, dtype=float).reshape(-1, 3)
        self.Rcw = np.stack([matrix_from_rotvec(w) @ R for w, R in zip(omegas, self.Rcw0)])
        self.O = self.O0 if shifts is None else self.O0 + np.asarray(shifts, dtype=float).reshape(-1, 3)

    def support(self, vi, u, theta, R, dR=None, h_start=None, iterations=40, camera_jac=False):
        """h (N,), projected touching points (N, 2) and, with dR, the Jacobian (N, 11).

        theta (11,), R (3, 3) and dR (three (3, 3)) are one superquadric's, or one per row ((N, 11),
        (N, 3, 3), (N, 3, 3, 3)): several at once. With ``camera_jac`` also dh / d(small camera
        rotation) (N, 3)."""
        a, e, t = theta[..., 0:3], theta[..., 3:5], theta[..., 8:11]
        Rcw = self.Rcw[vi]
        A = u[:, 0:1] * Rcw[:, 0] + u[:, 1:2] * Rcw[:, 1]  # Rcw^T (u, 0)
        B = Rcw[:, 2]                                     # Rcw^T z
        d = t - self.O[vi]                                # centre relative to each camera
        # NaN where the touching point is not in front of the camera: the residuals clip it to their
        # limit with a zero Jacobian row (_finite, nan_to_num); ~1e300 had overflowed inside least_squares
        h, n, X, da, de, W = touching_points(A, B, d, R, a, e, h_start, iterations)
        Xc = np.einsum("nij,nj->ni", Rcw, W)
        touch = Xc[:, :2] / np.maximum(Xc[:, 2:3], _TINY)
        if dR is None:
            return h, touch, None
        J = np.empty((len(h), 11))
        J[:, 0:3] = da
        J[:, 3:5] = de
        for k in range(3):
            dX = X @ dR[k].T if R.ndim == 2 else np.einsum("nij,nj->ni", dR[:, k], X)
            J[:, 5 + k] = np.einsum("ij,ij->i", dX, n)
        J[:, 8:11] = n
        depth = np.maximum(np.einsum("ij,ij->i", B, W), _TINY)
        J /= depth[:, None]  # dh/dtheta = -(dg/dtheta) / (dg/dh)
        if not camera_jac:
            return h, touch, J
        n_c = np.column_stack([u, -h])
        Jc = np.cross(Xc, n_c) / depth[:, None]  # turning the camera by w changes g by w . (W_c x n_c)
        return h, touch, J, Jc


def nearest_directions(points, poly, u_poly, hint=None, window=4, group=None):
    """For each point, the outline direction that attains its signed distance.

    poly (K, 2) is the outline (convex, counter-clockwise in image x-y), or several outlines
    (G, K, 2) with ``group`` (P,) saying which one each point is measured against; u_poly
    their vertices' directions. Outside points take the direction from their nearest
    outline point; inside points the normal of the nearest edge. With ``hint``
    (each point's nearest edge last time) only edges within ``window`` of it are
    searched. Returns (P, 2) unit directions, the (P,) nearest outline points (a
    warm start for h) and the (P,) nearest edge indices.
    """
    a = poly if poly.ndim == 3 else poly[None]                   # (G, K, 2)
    K = a.shape[1]
    g = None if group is None else np.asarray(group)
    e, L2, normal = _edges(a, u_poly)
    if hint is None:
        # the edge whose line lies farthest from the point: for a convex outline the point's distance is
        # the largest of its distances to the supporting lines (inside: that edge's line; outside: that
        # distance rises to one maximum over directions, so the nearest point is on that edge or its end);
        # two edges either side are searched too, for rounding. One (P, K) product instead of every point
        # against every edge segment
        hint, window = _line_distances(points, a, normal, g).argmax(axis=1), min(window, 2)
    cand = (hint[:, None] + np.arange(-window, window + 1)[None]) % K
    flat = cand if group is None else g[:, None] * K + cand       # (P, C) into the outlines' (G K) edges
    ac, ec, Lc = a.reshape(-1, 2)[flat], e.reshape(-1, 2)[flat], L2.reshape(-1)[flat]   # (P, C, 2)
    rel = points[:, None, :] - ac
    t = np.clip(np.einsum("pcj,pcj->pc", rel, ec) / np.maximum(Lc, 1e-300), 0, 1)
    q = ac + t[..., None] * ec
    dv = points[:, None, :] - q
    j = np.einsum("pcj,pcj->pc", dv, dv).argmin(axis=1)
    idx = np.arange(len(points))
    k = cand[idx, j]
    qn = q[idx, j]
    out = points - qn
    on = np.linalg.norm(out, axis=1)
    nk = normal.reshape(-1, 2)[k if group is None else g * K + k]
    # inside a convex polygon iff the offset from the nearest point is against that edge's
    # outward normal (outside a vertex the offset lies in its normal cone: never against)
    inside = np.einsum("ij,ij->i", out, nk) < 0
    u = np.where((inside | (on < 1e-15))[:, None], nk, out / np.maximum(on, 1e-300)[:, None])
    return u, qn, k


def _edges(a, u_poly):
    """Edges (G, K, 2), their squared lengths (G, K) and outward unit normals (G, K, 2) of the outlines
    ``a`` (G, K, 2) (a degenerate edge takes its vertex's direction from ``u_poly`` as its normal)."""
    e = np.roll(a, -1, axis=1) - a
    L2 = np.einsum("gkj,gkj->gk", e, e)
    normal = np.stack([e[..., 1], -e[..., 0]], axis=-1)
    nl = np.linalg.norm(normal, axis=-1)
    normal = np.where(nl[..., None] > 0, normal / np.maximum(nl, 1e-300)[..., None], u_poly)
    return e, L2, normal


def _line_distances(points, a, normal, g=None):
    """(P, K) each point's signed distance to the line of every edge of its outline (``g`` (P,) which of
    the outlines ``a`` (G, K, 2); None: the one)."""
    offset = np.einsum("gkj,gkj->gk", a, normal)
    if len(a) == 1:
        return points @ normal[0].T - offset[0]
    lines = np.empty((len(points), a.shape[1]))   # each outline's points in one product
    order = np.argsort(g, kind="stable")
    bounds = np.searchsorted(g[order], np.arange(len(a) + 1))
    for gi in range(len(a)):
        rows = order[bounds[gi]:bounds[gi + 1]]
        lines[rows] = points[rows] @ normal[gi].T - offset[gi]
    return lines


def union_line_distances(points, view_rows, polys, u_poly):
    """Each boundary point's signed distance to each of several convex outlines of its view, as the largest of
    its distances to the outline's edge lines: exact inside and where the nearest point is on an edge, within
    1 % of it beside a vertex (48 directions: neighbouring edges' normals 15 deg apart at most); NaN where the
    outline is lost. What ``parts.UnionResiduals`` asks of every part to find the one nearest each point, before
    the exact nearest point on that part's outline only (``nearest_directions``, from the edge found here).

    points (P, 2), the views' points one after another (``view_rows``: each view's slice of them); polys
    (K, V, k, 2): outline j in view i, its vertices' directions ``u_poly``. Returns (K, P) distances and (K, P)
    the edges attaining them (``nearest_directions``' ``hint``, window 2). One product a view for all K outlines."""
    K, V, k, _ = polys.shape
    _, _, normal = _edges(polys.reshape(K * V, k, 2), u_poly)
    normal = normal.reshape(K, V, k, 2)
    offset = np.einsum("gvkj,gvkj->gvk", polys, normal)
    dist, edge = np.empty((K, len(points))), np.empty((K, len(points)), dtype=np.intp)
    for i, rows in enumerate(view_rows):
        lines = (points[rows] @ normal[:, i].reshape(K * k, 2).T - offset[:, i].reshape(K * k)).reshape(-1, K, k)
        best = lines.argmax(axis=2)
        edge[:, rows] = best.T
        dist[:, rows] = np.take_along_axis(lines, best[..., None], axis=2)[..., 0].T
    return dist, edge


def _finite(r, limit=1e6):
    """Residuals clipped to a finite range (a wild probe must not overflow the loss)."""
    return np.clip(np.nan_to_num(r, nan=limit, posinf=limit, neginf=-limit), -limit, limit)


class OutlineResiduals:
    """Signed pixel distances of every view's silhouette points to the outline.

    theta is the 11 superquadric parameters followed, when ``pose_sigma`` (V,)
    radians is given, by a correction of each camera: a small rotation (3) about
    its own centre and, when ``shift_sigma`` (V,) (normalised lengths) is given, a
    move of that centre (3, world axes). Each has a Gaussian prior: a correction
    of one sigma costs as much as ``prior_px`` pixels of misfit at every boundary
    point of the view, so the data decides wherever it can and the prior settles what the silhouettes
    cannot tell (a common move of every camera is a move of the object; moving
    them all away is growing it). The prior rows are the last residuals;
    ``n_data`` says where they start. Residuals and Jacobian are computed together
    and cached for the last theta (least_squares asks for the Jacobian at the
    point it just evaluated)."""

    def __init__(self, projector, views, k, pose_sigma=None, shift_sigma=None, prior_px=1.0, plane=None,
                 shallow=None):
        self.P = projector
        self.plane = None if plane is None else np.asarray(plane, float)
        self.shallow = shallow  # (direction (3,), weight): the extent along a weakly seen direction costs
        self.k = k
        self.V = len(views)
        self.posed = pose_sigma is not None
        self.shifted = self.posed and shift_sigma is not None
        self.per_view = 6 if self.shifted else 3
        self.u_poly = directions(k)
        self.vi_poly = np.repeat(np.arange(len(views)), k)
        self.u_all = np.tile(self.u_poly, (len(views), 1))
        self.points = [v.points for v in views]
        self.vi_pts = np.concatenate([np.full(len(p), i) for i, p in enumerate(self.points)])
        self.f_pts = self.P.focal[self.vi_pts]
        self.m = np.concatenate(self.points)
        self.n_data = len(self.m)
        if self.posed:
            sig = np.broadcast_to(np.asarray(pose_sigma, float), (self.V,))
            w = [np.repeat(prior_px * np.sqrt(len(p)) / max(sg, 1e-12), 3) for p, sg in zip(self.points, sig)]
            sigmas = [np.repeat(sg, 3) for sg in sig]
            if self.shifted:
                ss = np.broadcast_to(np.asarray(shift_sigma, float), (self.V,))
                w = [np.concatenate([wi, np.repeat(prior_px * np.sqrt(len(p)) / max(si, 1e-12), 3)])
                     for wi, p, si in zip(w, self.points, ss)]
                sigmas = [np.concatenate([sg, np.repeat(si, 3)]) for sg, si in zip(sigmas, ss)]
            self.prior_w = np.concatenate(w)
            self.sigmas = np.concatenate(sigmas)     # (per_view * V,) in the order of theta[11:]
            self.rows = [np.flatnonzero(self.vi_pts == i) for i in range(self.V)]
        self.reset()

    @property
    def size(self):
        return 11 + (self.per_view * self.V if self.posed else 0)

    def reset(self):
        self.warm = None
        self.hints = [None] * len(self.points)
        self.cache = (None, None, None)

    def corrections(self, theta):
        """(rotations (V, 3), shifts (V, 3) or None) of a parameter vector."""
        c = np.asarray(theta[11:], float).reshape(self.V, self.per_view)
        return c[:, :3], (c[:, 3:] if self.shifted else None)

    def __call__(self, theta, R0, jac=False):
        if self.cache[0] is not None and np.array_equal(self.cache[0], theta):
            return (self.cache[1], self.cache[2]) if jac else self.cache[1]
        raw = theta
        theta, T = tie_to_plane(theta, R0, self.plane)
        R, dR = local_rotation(R0, theta[5:8])
        if self.posed:
            self.P.set_corrections(*self.corrections(theta))
        h, touch, _ = self.P.support(self.vi_poly, self.u_all, theta, R, h_start=self.warm)
        self.warm = h
        us, qs = [], []
        for i, pts in enumerate(self.points):
            sl = slice(i * self.k, (i + 1) * self.k)
            u, q, self.hints[i] = nearest_directions(pts, touch[sl], self.u_poly, self.hints[i])
            us.append(u)
            qs.append(q)
        u, q = np.concatenate(us), np.concatenate(qs)
        hp, _, J, Jc = self.P.support(self.vi_pts, u, theta, R, dR, h_start=np.einsum("ij,ij->i", u, q), camera_jac=True)
        r = _finite(self.f_pts * (np.einsum("ij,ij->i", u, self.m) - hp))
        J = -self.f_pts[:, None] * J
        if self.posed:
            pv, n = self.per_view, len(r)
            Jfull = np.zeros((n + pv * self.V, self.size))
            Jfull[:n, :11] = J
            for i, rows in enumerate(self.rows):
                c0 = 11 + pv * i
                Jfull[rows, c0: c0 + 3] = -self.f_pts[rows, None] * Jc[rows]
                if self.shifted:  # moving the camera centre by s is moving the object by -s in that view
                    Jfull[rows, c0 + 3: c0 + 6] = -J[rows, 8:11]
            Jfull[n:, 11:] = np.diag(self.prior_w)
            r = np.concatenate([r, self.prior_w * theta[11:]])
            J = Jfull
        if T is not None:
            J[:, :11] = J[:, :11] @ T
        if self.shallow is not None:  # a cost linear in the extent: residual sqrt(k e), so d(r^2)/de = k
            w, k = self.shallow
            e, de = extent_along(theta, R, dR, w)
            rr = math.sqrt(max(k * e, 1e-300))
            row = np.zeros((1, J.shape[1]))
            row[0, :11] = (k / (2.0 * rr)) * de
            r = np.concatenate([r, [rr]])
            J = np.vstack([J, row])
        J = np.nan_to_num(J, nan=0.0, posinf=0.0, neginf=0.0)
        self.cache = (raw.copy(), r, J)
        return (r, J) if jac else r


def plane_gap(theta, R, dR, plane):
    """Height of the superquadric's lowest point above ``plane`` (n.x + d = 0, unit n), and
    its gradient (11,) in theta = [a (3), e (2), local rotation (3), centre (3)].

    The lowest point along n is the centre minus the support in direction n
    (a superquadric is centrally symmetric): gap = n.t + d - h(R^T n)."""
    n, d = plane[:3], float(plane[3])
    a, e, t = theta[0:3], np.clip(theta[3:5], 1e-3, 1.999), theta[8:11]
    m = (R.T @ n)[None]
    h, X, da, de = support_with_grad(m, a, e)
    g = float(n @ t + d - h[0])
    grad = np.zeros(11)
    grad[0:3] = -da[0]
    grad[3:5] = -de[0]
    for k in range(3):
        grad[5 + k] = -float(X[0] @ (dR[k].T @ n))
    grad[8:11] = n
    return g, grad


def plane_gaps(theta, R, dR, plane):
    """``plane_gap`` of K superquadrics at once: theta (K, 11), R (K, 3, 3), dR (K, 3, 3, 3) (each one's
    three rotation derivatives); returns the gaps (K,) and their gradients (K, 11)."""
    n, d = plane[:3], float(plane[3])
    a, e, t = theta[:, 0:3], np.clip(theta[:, 3:5], 1e-3, 1.999), theta[:, 8:11]
    h, X, da, de = support_with_grad(np.einsum("kji,j->ki", R, n), a, e)
    grad = np.empty((len(theta), 11))
    grad[:, 0:3] = -da
    grad[:, 3:5] = -de
    grad[:, 5:8] = -np.einsum("ka,kiba,b->ki", X, dR, n)
    grad[:, 8:11] = n
    return t @ n + d - h, grad


def extent_along(theta, R, dR, w):
    """Half-extent of the superquadric along unit direction ``w`` (its support about its
    centre) and the gradient (11,) in theta."""
    a, e = theta[0:3], np.clip(theta[3:5], 1e-3, 1.999)
    h, X, da, de = support_with_grad((R.T @ w)[None], a, e)
    grad = np.zeros(11)
    grad[0:3] = da[0]
    grad[3:5] = de[0]
    for k in range(3):
        grad[5 + k] = float(X[0] @ (dR[k].T @ w))
    return float(h[0]), grad


def weak_direction(views, centre):
    """(coverage, direction (3,)): how evenly the views see every direction, and the one they
    see least (see stages.confidence.view_coverage; a ViewSilhouette list)."""
    d = []
    for v in views:
        origin = -v.camera_from_world[:3, :3].T @ v.camera_from_world[:3, 3]
        u = np.asarray(centre) - origin
        d.append(u / max(np.linalg.norm(u), _TINY))
    d = np.array(d)
    _, s, vt = np.linalg.svd(d, full_matrices=True)
    V = len(d)
    return float(np.clip((V - s[0] ** 2) / (2.0 * V / 3.0), 0.0, 1.0)), vt[0]


def tie_to_plane(theta, R0, plane):
    """(theta', T): ``theta`` (normalised frame) with the centre moved along the plane's
    normal so the superquadric touches ``plane``, and T = d theta'[:11] / d theta[:11]
    (11, 11); (theta, None) without a plane. Resting on the table is built into the
    parameters rather than a stiff penalty: the centre's height is never free."""
    if plane is None:
        return theta, None
    n = np.asarray(plane[:3], float)
    R, dR = local_rotation(R0, theta[5:8])
    g, dg = plane_gap(theta, R, dR, plane)
    tied = np.array(theta, dtype=float, copy=True)
    tied[8:11] -= g * n
    T = np.eye(11)
    T[8:11, :] -= np.outer(n, dg)
    return tied, T


def rest_on_plane(x, plane):
    """Parameters ``x`` (11,) moved along the plane's normal so the superquadric touches ``plane``."""
    x = np.asarray(x, float).copy()
    R = sq.rotation(x)
    th = np.concatenate([x[0:3], x[3:5], np.zeros(3), x[8:11]])
    g, _ = plane_gap(th, R, (np.zeros((3, 3)),) * 3, np.asarray(plane, float))
    x[8:11] -= g * np.asarray(plane[:3], float)
    return x


def robust_loss(kind, n_data):
    """scipy least_squares loss: ``kind`` on the first ``n_data`` residuals (the
    boundary distances), plain squares on the rest (the Gaussian pose prior, which
    a robust loss would turn into an L1 penalty)."""
    if kind == "linear":
        return "linear"

    def rho(z):
        out = np.empty((3, len(z)))
        out[0], out[1], out[2] = z, 1.0, 0.0
        d = z[:n_data]
        if kind == "soft_l1":
            t = 1.0 + d
            out[0, :n_data], out[1, :n_data], out[2, :n_data] = 2.0 * (np.sqrt(t) - 1.0), t ** -0.5, -0.5 * t ** -1.5
        elif kind == "huber":
            big = d > 1.0
            sq_ = np.sqrt(np.maximum(d, 1e-300))
            out[0, :n_data] = np.where(big, 2.0 * sq_ - 1.0, d)
            out[1, :n_data] = np.where(big, 1.0 / sq_, 1.0)
            out[2, :n_data] = np.where(big, -0.5 / np.maximum(d, 1e-300) ** 1.5, 0.0)
        elif kind == "cauchy":
            out[0, :n_data], out[1, :n_data], out[2, :n_data] = np.log1p(d), 1.0 / (1.0 + d), -1.0 / (1.0 + d) ** 2
        elif kind == "arctan":
            out[0, :n_data], out[1, :n_data], out[2, :n_data] = np.arctan(d), 1.0 / (1.0 + d * d), -2.0 * d / (1.0 + d * d) ** 2
        else:
            raise ShapesilError(f"unknown loss {kind!r}")
        return out

    return rho


class SupportResiduals:
    """Cheap probe residuals: f (h_sq - h_sil) in a few directions per view (and, with
    ``plane`` in the normalised frame, the superquadric resting on it)."""

    def __init__(self, projector, views, plane=None):
        self.P = projector
        self.plane = plane
        self.vi = np.concatenate([np.full(len(v.u), i) for i, v in enumerate(views)])
        self.u = np.concatenate([v.u for v in views])
        self.h = np.concatenate([v.h for v in views])
        self.one_sided = np.concatenate([v.one_sided for v in views])
        self.f = projector.focal[self.vi]
        self.reset()

    def reset(self):
        self.warm = None

    def __call__(self, theta, R0, jac=False):
        theta, T = tie_to_plane(theta, R0, self.plane)
        R, dR = local_rotation(R0, theta[5:8])
        h, _, J = self.P.support(self.vi, self.u, theta, R, dR if jac else None, h_start=self.warm)
        self.warm = h
        r = _finite(self.f * (h - self.h))
        clip = self.one_sided & (r > 0)
        r = np.where(clip, 0.0, r)
        if not jac:
            return r
        J = np.nan_to_num(J * self.f[:, None], nan=0.0, posinf=0.0, neginf=0.0)
        J[clip] = 0.0
        if T is not None:
            J = J @ T
        return r, J


def _start_candidates(x0, opt, plane=None, headings=6, weak=None):
    """First starting points: the given fit and its two cyclic axis permutations.

    A carved cloud's principal axes can mislead the thesis fit into a wrong
    assignment of the symmetry axis (a cylinder fitted lying on its side); the
    silhouettes then pick the right one. With a support plane, also upright
    starts (z along the plane's normal, the centre half the height above the
    plane) at ``headings`` turns about it, box-like and round: with few or
    close views the carved cloud's axes say little, and an object standing on a
    table is most often upright.
    """
    R = sq.rotation(x0)
    out = [("thesis fit", R, x0[0:3].copy(), np.clip(x0[3:5], opt.e_min + 1e-6, opt.e_max - 1e-6))]
    for label, perm in (("axes permuted (y, z, x)", (1, 2, 0)), ("axes permuted (z, x, y)", (2, 0, 1))):
        out.append((label, R[:, perm], x0[0:3][list(perm)].copy(), np.array([0.5, 0.5])))
    if plane is not None:
        out += _upright_candidates(x0, opt, plane, headings, weak)
    return out


def _upright_candidates(x0, opt, plane, headings, weak=None):
    n = np.asarray(plane[:3], float)
    a, e, R, c = x0[0:3], np.clip(x0[3:5], 1e-3, 1.999), sq.rotation(x0), x0[8:11]

    def support(m):  # the thesis fit's support in world direction m
        return float(support_with_grad((R.T @ m)[None], a, e)[0][0])

    top = float(n @ c + plane[3]) + support(n)          # the fit's top above the plane
    k = int(np.argmin(np.abs(R.T @ n)))                 # the fit's most horizontal axis gives the first heading
    h1 = R[:, k] - (R[:, k] @ n) * n
    h1 = h1 / max(np.linalg.norm(h1), _TINY)
    out = []
    for i in range(headings):
        t = math.pi / 2 * i / headings                  # a quarter turn covers a box (and its swapped sizes)
        u = math.cos(t) * h1 + math.sin(t) * np.cross(n, h1)
        Ru = np.column_stack([u, np.cross(n, u), n])
        sizes = np.array([support(Ru[:, 0]), support(Ru[:, 1]), max(top / 2, 1e-9)])
        shift = (top / 2 - float(n @ c + plane[3])) * n  # the centre half the height above the plane
        variants = [("", sizes)]
        if weak is not None:
            # the carved hull is too deep along a weakly seen direction: also start shallow there, and let
            # the silhouettes push the back out (from outside, nothing pulls it in)
            k = int(np.argmax(np.abs(Ru[:, :2].T @ weak)))
            thin = sizes.copy()
            thin[k] = 0.3 * min(sizes[k], sizes[1 - k])
            variants.append((", shallow", thin))
        for tag, sz in variants:
            for ee in ((0.1, 0.1), (0.5, 1.0)):
                out.append((f"upright{tag}, heading {math.degrees(t):.0f} deg, e = {ee[0]:g}, {ee[1]:g}", Ru, sz,
                            np.clip(np.array(ee), opt.e_min + 1e-6, opt.e_max - 1e-6), shift))
    return out


def _retry_candidates(x_best, x0, opt, plane=None):
    """More starts when the first result does not match the silhouettes.

    - the square/diamond duality: a cross-section near e2 = 2 (a diamond) is a
      square turned by 45 degrees, the classic wrong minimum for a box;
    - box-like and round starts (e = 0.1 and 1) for each axis assignment of the
      thesis fit, whose exponents may have led the first starts astray;
    - with a support plane, the result turned by 15 and 30 deg either way about
      the plane's normal (the heading is what the upright starts sample coarsely).
    """
    out = []
    if plane is not None:
        n = np.asarray(plane[:3], float)
        Rb = sq.rotation(x_best)
        for d in (-30, -15, 15, 30):
            out.append((f"best turned {d:+d} deg about the plane's normal", matrix_from_rotvec(n * math.radians(d)) @ Rb,
                        x_best[0:3].copy(), np.clip(x_best[3:5], opt.e_min + 1e-6, opt.e_max - 1e-6),
                        x_best[8:11] - x0[8:11]))
    R, a, e = sq.rotation(x_best), x_best[0:3].copy(), x_best[3:5].copy()
    if e[1] > 1.2:
        ad, ed, Rd = sq.square_diamond_dual(a, e, R)
        out.append(("e2 dual: turned 45 deg", Rd, ad, ed))
    R0 = sq.rotation(x0)
    for perm in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        for ee in ((0.1, 0.1), (1.0, 1.0)):
            out.append((f"axes {perm}, e = {ee[0]:g}", R0[:, perm], x0[0:3][list(perm)].copy(),
                        np.clip(np.array(ee), opt.e_min + 1e-6, opt.e_max - 1e-6)))
    return out


def camera_sigmas(views, centre, pose_sigma, intrinsics_rms_px=None, translation=None):
    """Per-view priors on each camera's correction: (rotation (V,) radians, shift (V,)
    in the views' length units).

    ``pose_sigma`` = (degrees, fraction): a turn about the camera centre and a
    move of its centre by ``fraction`` of its distance to ``centre`` (or by
    ``translation``, in the views' units, when that is known, as from a hand-eye
    calibration's spread). The calibration's intrinsics RMS (pixels) adds to the
    rotation in quadrature (RMS / focal length radians).
    """
    deg, fraction = pose_sigma
    rot, shift = [], []
    for v in views:
        origin = -v.camera_from_world[:3, :3].T @ v.camera_from_world[:3, 3]
        dist = max(float(np.linalg.norm(np.asarray(centre) - origin)), 1e-12)
        px = (intrinsics_rms_px or 0.0) / v.focal
        rot.append(math.sqrt(math.radians(deg) ** 2 + px ** 2))
        shift.append(float(translation) if translation is not None else fraction * dist)
    return np.array(rot), np.array(shift)


def refine(x0, views, options=None, camera_sigma=None, progress=None, plane=None, calibration=None):
    """Refine parameters ``x0`` (11,) so the outlines match the views' silhouettes.

    ``views`` are ViewSilhouette objects (see ``prepare_view``); ``camera_sigma``
    is the prior on each camera's pose error, (rotation (V,) radians, shift (V,)
    in the views' units) as ``camera_sigmas`` gives it (default: from
    ``options.pose_sigma`` or DEFAULT_POSE_SIGMA). ``progress``, if given, is called as
    ``progress(i, n, label)`` before each start that is refined fully. With
    ``plane`` ((4,) [nx, ny, nz, d], world frame, the object on the +n side) the
    superquadric rests on it: its lowest point lies on the plane. Returns
    ((11,) refined parameters, RefineInfo). ``calibration`` (what
    ``stages.formats.calibration_files.calibration_uncertainty`` returns) gives
    the pose prior when ``options.pose_sigma`` is not set.

    Strategy: probe the first starts cheaply and refine the best, the cameras'
    orientations with it (unless ``options.poses`` is off); if the result still
    misses the silhouettes (RMS over ``retry_px``), refine the other probes and
    the retry starts too and keep the lowest robust cost. When some camera had to
    be turned by ``bounded_search_turned`` of its prior, run that search again with
    the bounded active-set solver and keep the lower cost (``info.solver``).
    """
    import warnings

    # wild probes overflow and divide by zero on the way (handled: residuals are clipped finite); nothing of
    # that reaches the user's stderr
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        # thresholds left unset by the caller (RefineOptions.for_silhouettes): segmented silhouettes'
        return _refine(x0, views, (options or RefineOptions()).for_silhouettes(False), camera_sigma, progress, plane,
                       calibration)


def pose_prior(views, centre, opt, calibration=None):
    """(camera_sigmas(...), where it came from): --pose-sigma, else the calibration, else the default."""
    cal = calibration or {}
    if opt.pose_sigma is not None:
        return camera_sigmas(views, centre, opt.pose_sigma), "--pose-sigma"
    if cal.get("rotation_deg") is not None or cal.get("translation") is not None:
        deg = cal["rotation_deg"] if cal.get("rotation_deg") is not None else DEFAULT_POSE_SIGMA[0]
        src = "calibration: " + ", ".join(cal.get("sources") or [])
        return camera_sigmas(views, centre, (deg, DEFAULT_POSE_SIGMA[1]), cal.get("intrinsics_rms_px"),
                             cal.get("translation")), src
    return camera_sigmas(views, centre, DEFAULT_POSE_SIGMA, cal.get("intrinsics_rms_px")), \
        "default (0.2 deg, 0.2 % of the distance)" + (" + intrinsics RMS" if cal.get("intrinsics_rms_px") else "")


def _refine(x0, views, opt, camera_sigma, progress, plane, calibration):
    """``refine``'s work: set the problem up, search, search again bounded, polish, report."""
    t0 = time.perf_counter()
    job = _Refinement(x0, views, opt, camera_sigma, plane, calibration)
    x0 = job.x0
    th_start = np.concatenate([x0[0:3] / job.scale, np.clip(x0[3:5], opt.e_min + 1e-6, opt.e_max - 1e-6), np.zeros(6)])
    r_before = OutlineResiduals(job.proj, views, opt.directions)(th_start, sq.rotation(x0))
    starts = _start_candidates(x0, opt, job.plane, opt.headings, weak=job.weak if job.shallow is not None else None)
    found = job.search("trf", starts, progress)
    found, solver, searched_twice = job.bounded_search(found, starts, progress)
    res, label, R0, probes, tried = found
    res, polished = job.polish(res, R0)
    x = job.to_x(R0, res.x)
    if job.plane is not None:
        x = rest_on_plane(x, job.plane)  # exactly: the constraint held it there to a small fraction of a pixel
    info = job.info(res, r_before, label, tried, probes, polished, searched_twice, solver, time.perf_counter() - t0)
    return x, info


class _Refinement:
    """One refinement problem: the normalised frame (centred on the start, scaled by its
    largest size), the bounds, the pose prior, the residual models, and the solves on them."""

    def __init__(self, x0, views, opt, camera_sigma, plane, calibration):
        self.x0 = x0 = np.asarray(x0, dtype=float)
        self.views, self.opt = views, opt
        self.centre = x0[8:11].copy()
        self.scale = float(np.max(x0[0:3]))
        if not (np.all(np.isfinite(x0)) and self.scale > 0):
            raise ShapesilError("refine: the starting superquadric is degenerate (its sizes are zero or not finite)")
        self.proj = Projector(views, self.centre, self.scale)
        self.n_pts = sum(len(v.points) for v in views)
        self.split = np.cumsum([len(v.points) for v in views])[:-1]
        self.lo = [1e-4] * 3 + [opt.e_min] * 2 + [-math.pi] * 3 + [-1e3] * 3
        self.hi = [1e3] * 3 + [opt.e_max] * 2 + [math.pi] * 3 + [1e3] * 3
        self.nfev = 0
        self._pose_prior(camera_sigma, calibration)
        self.plane = self.plane_n = None
        if plane is not None:
            self.plane = np.asarray(plane, float)
            # in the normalised frame
            self.plane_n = np.append(self.plane[:3], (float(self.plane[:3] @ self.centre) + self.plane[3]) / self.scale)
        self._models()

    def _pose_prior(self, camera_sigma, calibration):
        opt = self.opt
        self.prior_source = "given"
        if opt.poses and camera_sigma is None:
            camera_sigma, self.prior_source = pose_prior(self.views, self.centre, opt, calibration)
        self.camera_sigma = camera_sigma
        self.posed = bool(opt.poses) and camera_sigma is not None and bool(np.all(np.asarray(camera_sigma[0]) > 0))
        self.rot_sigma = np.asarray(camera_sigma[0], float) if self.posed else None
        self.shift_sigma = np.asarray(camera_sigma[1], float) / self.scale if self.posed else None
        if self.posed and (not opt.pose_shifts or not np.all(self.shift_sigma > 0)):
            self.shift_sigma = None

    def _models(self):
        """The outline residuals refined on, the cheaper probe ranking the starts, and the evaluations' factor."""
        opt, views, proj = self.opt, self.views, self.proj
        self.coverage, self.weak = weak_direction(views, self.centre)
        self.shallow = None
        if opt.shallow_px > 0 and self.coverage < opt.shallow_below:
            # the views leave ``weak`` open: of the shapes the silhouettes allow, prefer the shallowest along it.
            # Each pixel of extent along it costs as much as shallow_px of misfit at every boundary point
            # (N shallow_px^2 in the sum of squares), fading in as the coverage drops
            dist = float(np.mean(np.linalg.norm(proj.O0, axis=1)))
            fade = 1.0 - self.coverage / opt.shallow_below
            self.shallow = (self.weak, fade * self.n_pts * opt.shallow_px ** 2 * float(np.mean(proj.focal))
                            / max(dist, _TINY))
        self.outline = OutlineResiduals(proj, views, opt.directions, self.rot_sigma, self.shift_sigma,
                                        opt.pose_prior_px, self.plane_n, self.shallow)
        self.probe = SupportResiduals(proj, views, self.plane_n)
        if self.plane is not None and self.shallow is not None:
            # few or close views on a plane: the 16-direction probe says too little to rank the upright starts;
            # probe on the outline itself (cameras as given)
            self.probe = OutlineResiduals(proj, views, opt.probe_directions * 2, plane=self.plane_n,
                                          shallow=self.shallow)
        # with a weakly seen direction, or upright starts on a plane, the starts are far from the answer: give
        # every solve twice the evaluations
        self.evals = 2 if (self.shallow is not None or self.plane is not None) else 1

    def solve(self, model, R0, th, nfev, f_scale=None, method="trf"):
        opt, lo, hi = self.opt, self.lo, self.hi
        model.reset()
        self.proj.set_corrections(np.zeros((len(self.views), 3)))
        extra = model.size - 11 if hasattr(model, "size") else 0
        b = (lo + list(-10 * model.sigmas) if extra else lo, hi + list(10 * model.sigmas) if extra else hi)
        warm = th[11:] if len(th) == 11 + extra else np.zeros(extra)   # a polish keeps the corrections it has
        th = np.concatenate([np.clip(th[:11], np.array(lo) + 1e-12, np.array(hi) - 1e-12), warm])
        # the prior and shallow rows (after the boundary residuals) are plain squares, never robustified
        rows_after = isinstance(model, OutlineResiduals) and (model.posed or model.shallow is not None)
        loss = robust_loss(opt.loss, model.n_data) if rows_after else opt.loss
        # (dogbox: no xtol; its step right after a variable reaches a bound can be tiny, and xtol took that
        # for convergence)
        r = least_squares(lambda t: model(t, R0), th, jac=lambda t: model(t, R0, jac=True)[1], bounds=b,
                          loss=loss, f_scale=f_scale or opt.loss_scale, x_scale="jac", max_nfev=nfev, method=method,
                          xtol=None if method == "dogbox" else 1e-10, ftol=1e-10, gtol=1e-10)
        self.nfev += r.nfev
        return r

    def misfit(self, res):
        return systematic_rms(res.fun[:self.n_pts], self.views, self.opt.retry_window, "median")

    def needs_retry(self, res, px=None):
        """Does ``res`` miss the silhouettes by more than ``px`` (default: ``retry_px``; median of the
        smoothed residuals) or by more than ``retry_tail_px`` at their 90th percentile?"""
        opt = self.opt
        return (self.misfit(res) > (opt.retry_px if px is None else px)
                or systematic_rms(res.fun[:self.n_pts], self.views, opt.retry_window, "p90") > opt.retry_tail_px)

    def to_x(self, R0, th):
        th, _ = tie_to_plane(th, R0, self.plane_n)
        R, _ = local_rotation(R0, th[5:8])
        return sq.from_pose(th[0:3] * self.scale, th[3:5], R, th[8:11] * self.scale + self.centre)

    def probe_all(self, cands, stop_early):
        """Each start solved cheaply on the probe: [(cost, label, R0, theta)], lowest cost first."""
        found = []
        for label, R0, a, e, *shift in cands:
            t = shift[0] / self.scale if shift else np.zeros(3)
            r = self.solve(self.probe, R0, np.concatenate([a / self.scale, e, np.zeros(3), t]),
                           self.evals * self.opt.probe_evals)
            found.append((float(r.cost), label, R0, r.x))
            if stop_early and np.sqrt(np.mean(r.fun ** 2)) < self.opt.probe_good_px:
                break  # this start already matches the silhouettes: no other can do much better
        return sorted(found, key=lambda p: p[0])

    def search(self, method, starts, progress, probes=None):
        """Refine the best-probed start with ``method``, and more starts when it misses:
        (result, label, R0, probes, labels refined)."""
        opt = self.opt
        probes = probes or self.probe_all(starts, self.plane is None)
        _, label, R0, th = probes[0]
        if progress:
            progress(1, 1, label)
        best = (self.solve(self.outline, R0, th, self.evals * opt.max_evals, method=method), label, R0)
        tried = [label]
        if opt.retries > 0 and self.needs_retry(best[0]):   # (no retries: nothing to probe them for)
            more = probes[1:] + self.probe_all(_retry_candidates(self.to_x(R0, best[0].x), self.x0, opt, self.plane),
                                               False)
            chosen = sorted(more, key=lambda p: p[0])[: opt.retries]
            for i, (_, label, R0, th) in enumerate(chosen):
                if progress:
                    progress(i + 1, len(chosen), f"retry: {label}")
                res = self.solve(self.outline, R0, th, self.evals * opt.max_evals, method=method)
                tried.append(label)
                if res.cost < best[0].cost:
                    best = (res, label, R0)
                if opt.retry_done_px and not self.needs_retry(best[0], opt.retry_done_px):
                    break   # a right fit: the other starts cannot do better than the silhouettes' own pixels
        return (*best, probes, tried)

    def bounded_search(self, found, starts, progress):
        """When the cameras had to be corrected, search again with the bounded (active-set) solver and keep
        the lower cost: (search result, solver, searched twice)."""
        opt = self.opt
        res, probes = found[0], found[3]
        if not (self.posed and opt.bounded_search
                and _turned(self.outline, res.x, self.rot_sigma) >= opt.bounded_search_turned):
            return found, "trf", False
        alt = self.search("dogbox", starts, progress, probes)
        if np.all(np.isfinite(alt[0].x)) and alt[0].cost < res.cost:
            return alt, "dogbox", True
        return found, "trf", True

    def polish(self, res, R0):
        """A last solve with a wider robust scale, when every view fits and some camera was turned:
        (result, polished)."""
        opt = self.opt
        if not (opt.polish_scale > opt.loss_scale and opt.loss != "linear" and self.posed):
            return res, False
        worst = max(float(np.sqrt(np.mean(rv ** 2))) for rv in np.split(res.fun[:self.n_pts], self.split))
        if worst <= opt.polish_below_px and _turned(self.outline, res.x, self.rot_sigma) >= opt.polish_turned:
            res2 = self.solve(self.outline, R0, res.x, self.evals * opt.polish_evals, f_scale=opt.polish_scale)
            if np.all(np.isfinite(res2.x)):
                return res2, True
        return res, False

    def info(self, res, r_before, label, tried, probes, polished, searched_twice, solver, seconds):
        """The RefineInfo of the final solve ``res``."""
        views, n_pts, posed, shallow = self.views, self.n_pts, self.posed, self.shallow
        corrections, shifts = self.outline.corrections(res.x) if posed else (np.zeros((len(views), 3)), None)
        shifts = np.zeros((len(views), 3)) if shifts is None else shifts * self.scale
        r = res.fun[:n_pts]
        return RefineInfo(
            method="signed distances of silhouette boundaries to the projected outline, robust least squares "
                   "(soft-L1)" + (", each camera's pose corrected jointly (Gaussian prior)" if posed else ""),
            residual_px=BoundaryResiduals(float(np.sqrt(np.mean(r_before[:n_pts] ** 2))),
                                          float(np.sqrt(np.mean(r ** 2))), float(np.median(np.abs(r))),
                                          float(np.max(np.abs(r))), self.misfit(res)),
            per_view_rms_px={v.name: float(np.sqrt(np.mean(rv ** 2))) for v, rv in zip(views, np.split(r, self.split))},
            start=label, starts_refined=tried, polished=polished, searched_twice=searched_twice, solver=solver,
            start_costs=[p[0] for p in probes], evaluations=int(self.nfev), status=int(res.status),
            message=str(res.message), boundary_points=int(n_pts), view_coverage=self.coverage,
            shallow_prior=None if shallow is None else (np.array(self.weak, float), float(shallow[1])),
            support_plane=None if self.plane is None else np.array(self.plane, float),
            camera_prior={v.name: CameraPrior(float(np.degrees(sg)), float(ss))
                          for v, sg, ss in zip(views, self.camera_sigma[0], self.camera_sigma[1])} if posed else None,
            camera_prior_source=self.prior_source if posed else None,
            camera_corrections={v.name: correction_record(w, t, v) for v, w, t in zip(views, corrections, shifts)},
            time_s=seconds, options=self.opt)


def _turned(outline, theta, rot_sigma):
    """The largest camera turn of ``theta``'s corrections as a fraction of its prior sigma."""
    return float(np.max(np.linalg.norm(outline.corrections(theta)[0], axis=1) / rot_sigma))


def systematic_rms(r, views, window=9, stat="rms"):
    """RMS of the boundary residuals smoothed along each view's outline (a circular
    moving average over ``window`` points): noise averages out, a misfit does not."""
    out, start = [], 0
    for v in views:
        rv = r[start:start + len(v.points)]
        start += len(v.points)
        if len(rv) == 0:
            continue
        w = min(window, len(rv))
        c = np.cumsum(np.concatenate([rv[-(w // 2):], rv, rv[:w - w // 2 - 1]]) if w > 1 else rv)
        sm = (c[w - 1:] - np.concatenate([[0.0], c[:-w]])) / w if w > 1 else rv
        out.append(sm)
    allv = np.concatenate(out) if out else np.zeros(1)
    if stat == "median":
        return float(np.median(np.abs(allv)))
    if stat == "p90":
        return float(np.percentile(np.abs(allv), 90))
    return float(np.sqrt(np.mean(allv ** 2)))


def correction_record(w, shift, view):
    """The CameraCorrection of ``view`` turned by ``w`` ((3,) rad, camera frame) and moved by ``shift`` ((3,), world)."""
    w = np.asarray(w, float)
    shift = np.asarray(shift, float)
    return CameraCorrection(w, shift, corrected_pose(view.camera_from_world, w, shift))


def corrected_pose(camera_from_world, w, shift=None):
    """world_from_camera (4, 4) of a camera turned by the rotation vector ``w`` (camera
    frame) about its centre, and its centre moved by ``shift`` (world)."""
    R = matrix_from_rotvec(w) @ camera_from_world[:3, :3]
    origin = -camera_from_world[:3, :3].T @ camera_from_world[:3, 3]
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = origin + (np.zeros(3) if shift is None else np.asarray(shift, float))
    return T


def outline_polygon(x, camera, world_from_camera, k=256):
    """The superquadric's outline in a view as a (k, 2) pixel polygon (distorted).

    Its vertices are the projected touching points of k support planes, so they
    lie exactly on the outline (``stages.geometry.outline.outline_points``; exponents
    clamped below 2)."""
    return camera.normalized_to_pixels(outline_points(x, invert(world_from_camera), k))


def view_agreement(x, mask, camera, world_from_camera, k=512):
    """IoU between the superquadric's projection (its k-point outline filled) and a silhouette mask."""
    return mask_iou(fill_polygons([outline_polygon(x, camera, world_from_camera, k)], camera.width, camera.height),
                    mask)


def log_refine(info, seconds):
    r = info.residual_px
    moved = {k: c.angle_deg for k, c in info.camera_corrections.items() if c.angle_deg > 0}
    log.info("refine: boundary residual %.2f -> %.2f px RMS from start %r (%d start(s) refined, %d evaluations)%s, "
             "%.0f ms", r.rms_before, r.rms_after, info.start, len(info.starts_refined or []) or 1,
             info.evaluations, f", cameras corrected by {', '.join(f'{k} {v:.2f} deg' for k, v in moved.items())}"
             if moved else "", 1000 * seconds)
    log.debug("refine: per view RMS %s", info.per_view_rms_px)
