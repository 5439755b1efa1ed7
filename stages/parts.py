"""Objects that one superquadric does not describe: a union of parts (past the thesis).

A mug, a bottle, a hammer or a stool is a union of a few superquadric-like parts.
The chain here starts from the one-part answer (carve, thesis fit, refinement) and
decides whether more parts are needed, and which:

1. **Gate.** The carved cloud lies on the visual hull, which is convex for a convex
   object (an intersection of convex viewing cones). Points of the cloud lying
   deeper than ``concavity`` (a fraction of the cloud's size) inside its convex
   hull say the object is not convex; a box, a cylinder or an ellipsoid never
   passes the gate, so ``--parts auto`` leaves them one part at no cost.
2. **Visual hull and cuts** (in the spirit of EMS's hierarchical splitting and of
   approximate convex decomposition). The silhouettes are intersected on a voxel
   grid around the cloud. Disconnected pieces are parts; a piece whose voxels fill
   less than ``split_convexity`` of their convex hull is cut by the plane (across
   one of its principal axes) that leaves the least hull volume unfilled on its two
   sides, the least convex piece first. Each number of pieces K is one candidate.
3. **Parts from pieces, refined as a union.** Each piece starts as the
   superquadric of its second moments; all parts are then refined jointly against
   the silhouettes: the signed distance of a boundary point to the union's outline
   is the smallest of its distances to the parts' outlines (each part's outline is
   convex and analytic: ``refine.Projector``), under the same robust loss as the
   one-part refinement, with analytic Jacobians; and the other way, each part's outline
   samples are charged the pixels they lie outside their silhouette
   (``stages.geometry.silhouette_field.OutsideField``), so that a thin part cannot reach
   past its silhouette for free (not on a convex hull the gate opened: no ghosts). After a
   cut that freed several pieces at once (a stool's legs), the cuts go past ``max_parts`` by
   ``EXTRA_PIECES`` and that partition is refined and pruned as well (the over-cut).
   A part the silhouettes do not need (removing it changes their disagreement by under a
   quarter of ``gain_abs``) is pruned, from every candidate and from the polished union, never
   to fewer than two parts (one part is the one-part refinement's answer).
4. **Model selection.** A candidate with K parts replaces the one with fewer only
   when the silhouettes agree with it clearly better: the mean over views of the
   disagreement ``1 - IoU`` (the union's projection against the silhouette) must
   fall by at least ``gain`` of its value *and* by at least ``gain_abs``, and the
   Bayesian information criterion of the robust outline residuals (11 parameters
   a part) must prefer it. Both margins matter: a pose error or a merged blob of
   clutter leaves a few per cent of disagreement that an extra part could absorb,
   and the relative margin alone would let it.

Camera corrections are the one-part refinement's job; the union is refined on the
given poses (its extra freedom would otherwise trade against the cameras').
"""

from __future__ import annotations

import logging
import math
import warnings
import time
from dataclasses import asdict, dataclass, replace

import cv2
import numpy as np
from scipy import ndimage
from scipy.optimize import least_squares
from scipy.spatial import ConvexHull, QhullError

from stages.errors import ShapesilError
from stages.fit import local_rotation
from stages.geometry import superquadric as sq
from stages.geometry.outline import in_front
from stages.geometry.poses import apply, invert
from stages.geometry.rasterize import fill_polygons
from stages.geometry.silhouette_field import OutsideField, OutsideFields
from stages.refine import (Projector, corrected_pose, correction_record, directions, nearest_directions,
                           outline_polygon, plane_gaps, robust_loss, union_line_distances)
from stages.stage_options import option

log = logging.getLogger("shapesil")

_E_MIN, _E_MAX = 0.01, 1.9


@dataclass
class PartsOptions:
    SECTION = "parts"
    parts: str = option("auto", "Parts: how many superquadrics describe the object: 'auto' (the silhouettes decide; "
                        "a box, cylinder or ellipsoid stays one), or a number N to force N (1: one superquadric, "
                        "the thesis's model).", flag="--parts", metavar="auto|N")
    max_parts: int = option(6, "Parts: the most parts --parts auto may choose.", flag="--max-parts", min=1, max=12)
    concavity: float = option(0.04, "Parts: the carved cloud is tried as several parts when its points lie deeper "
                              "than this fraction of its size inside its convex hull.", min=0.0, max=1.0, prefixed=True)
    misfit: float = option(0.04, "Parts: ... or when one superquadric's projections disagree with the silhouettes "
                           "(1 - IoU, mean over views) by more than this (a mug's handle: the views' hull fills the "
                           "corners beside it and looks convex) ...", min=0.0, max=1.0, prefixed=True)
    unexplained: float = option(0.02, "Parts: ... or when one piece of a view's silhouette outside the one "
                                "superquadric's projection holds more than this share of it (a small handle seen "
                                "from its side; slivers along the outline do not count).", min=0.0, max=1.0,
                                prefixed=True)
    voxels: int = option(48, "Parts: voxels along the longest side of the visual hull that is cut into parts.",
                         min=12, max=256, prefixed=True)
    split_convexity: float = option(0.95, "Parts: a piece of the hull filling at least this fraction of its convex "
                                    "hull is not cut further.", min=0.0, max=1.0, prefixed=True)
    gain: float = option(0.3, "Parts: more parts are kept only when the silhouettes' disagreement (1 - IoU, mean "
                         "over views) falls by this fraction of its value ...", min=0.0, max=1.0, prefixed=True)
    gain_abs: float = option(0.01, "Parts: ... and by at least this much.", min=0.0, max=1.0, prefixed=True)
    evaluations: int = option(60, "Parts: evaluations of the joint refinement of each candidate.", min=1,
                              max=10_000, prefixed=True)
    polish_evals: int = option(60, "Parts: evaluations refining the chosen parts further (0: none) ...", min=0,
                               max=10_000, prefixed=True)
    outside: float = option(1.0, "Parts: the weight of the pixels each part's outline lies outside the "
                            "silhouettes, beside the silhouettes' boundary measured to the union's outline (0: "
                            "that side only; a thin part could then reach far past its silhouette at little "
                            "cost).", min=0.0, max=100.0, prefixed=True)
    restart_evals: int = option(20, "Parts: ... in solves of at most this many, each started afresh where the last "
                                "ended, while they lower the cost.", min=1, max=10_000, prefixed=True)

    def count(self):
        """The forced number of parts, or None for auto."""
        return parse_parts(self.parts, "--parts")

    def check_given(self, given):
        """(field, message) for each bad value (the command line's usage errors)."""
        try:
            n = self.count()
        except ShapesilError as e:
            yield "parts", str(e).split(": ", 1)[1]
            return
        if n is not None and n > 12:
            yield "parts", f"at most 12 parts, got {n}"


def parse_parts(value, what="--parts"):
    """'auto' -> None; a whole number >= 1 -> int; anything else is a ShapesilError naming ``what``."""
    text = str(value).strip().lower()
    if text == "auto":
        return None
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1 or str(n) != text.lstrip("+"):
        raise ShapesilError(f"{what}: expected 'auto' or a whole number of parts (1, 2, ...), got {value!r}")
    return n


# --- 1. the gate --------------------------------------------------------------------------------

def hull_concavity(points):
    """How deep (a fraction of the cloud's RMS radius) the 95th-percentile point of the
    (N, 3) cloud lies inside the cloud's convex hull: about 0 for a convex hull's cloud."""
    P = np.asarray(points, float)
    c = P.mean(axis=0)
    scale = float(np.sqrt(((P - c) ** 2).sum(axis=1).mean()))
    if len(P) < 5 or scale <= 0:
        return 0.0
    # the hull of a seeded subsample is enough (its chords sag by ~0.3 % of the size at 500 points) and
    # keeps this gate a few per cent of a one-part reconstruction
    S = P if len(P) <= 500 else P[np.random.default_rng(0).choice(len(P), 500, replace=False)]
    try:
        hull = ConvexHull(S)
    except QhullError:
        return 0.0
    # the depths in blocks of points: the whole (N, facets) matrix at once cost more in fresh memory than in
    # arithmetic (11 of a 110 ms one-part fit of a 2000-point carved cloud)
    A, b = np.ascontiguousarray(hull.equations[:, :3].T), hull.equations[:, 3]
    depth = np.empty(len(P))
    for i in range(0, len(P), 256):
        M = P[i:i + 256] @ A
        M += b
        depth[i:i + 256] = -M.max(axis=1)
    return float(np.percentile(np.maximum(depth, 0.0), 95) / scale)


# --- 2. the visual hull and its cuts ---------------------------------------------------------------

@dataclass
class VoxelHull:
    occupied: np.ndarray    # (nx, ny, nz) bool
    origin: np.ndarray      # (3,) world position of voxel (0, 0, 0)'s centre
    size: float             # voxel edge (world units)

    def centres(self, idx):
        return self.origin + np.asarray(idx, float) * self.size


def _occupancy(masks, views, lo, hi, voxels, plane, frame_cuts=False):
    """The silhouettes' intersection on a grid over the box [lo, hi]: (occupied (nx, ny, nz), origin, size).
    Outside a view's frame that view cuts nothing, unless ``frame_cuts``."""
    size = float((hi - lo).max() / voxels)
    if not size > 0:  # a carved cloud of one point (silhouettes whose cones meet nowhere else): one voxel
        size = 1e-9
    n = np.maximum(np.ceil((hi - lo) / size).astype(int), 1)
    axes = [lo[i] + size * (np.arange(n[i]) + 0.5) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    inside = np.ones(len(grid), bool)
    for m, v in zip(masks, views):
        T = np.linalg.inv(v.world_from_camera)
        pc = grid @ T[:3, :3].T + T[:3, 3]
        front = pc[:, 2] > 1e-9
        uv = np.full((len(grid), 2), -1.0)
        uv[front] = v.camera.project(pc[front])
        uv[~np.isfinite(uv)] = -1.0   # past where the lens model holds: not in the frame
        H, W = m.shape
        uv = np.clip(uv, -1.0, max(W, H) + 1.0)   # far out of the frame (just in front of the camera): still out
        iu, iv = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
        seen = front & (iu >= 0) & (iv >= 0) & (iu < W) & (iv < H)
        ok = np.zeros(len(grid), bool) if frame_cuts else ~seen
        ok[seen] = m[iv[seen], iu[seen]]
        inside &= ok & front
    if plane is not None:
        pl = np.asarray(plane, float)
        inside &= grid @ pl[:3] + pl[3] >= 0
    return inside.reshape(n), lo + 0.5 * size, size


def visual_hull(masks, views, points, voxels=48, plane=None, pad=0.08):
    """The silhouettes' intersection on a grid around the object (voxels along its longest side).

    A voxel is occupied when its centre projects inside every silhouette (or outside a
    view's frame: that view cannot cut it) and lies on the object's side of the plane.
    The carved cloud ``points`` (N, 3) only says where to look: a coarse pass over twice
    its box finds the hull's own extent (a thin part's tip the carve's rays missed too)."""
    P = np.asarray(points, float)
    c, half = 0.5 * (P.min(axis=0) + P.max(axis=0)), 0.5 * (P.max(axis=0) - P.min(axis=0))
    half = np.maximum(half, 0.05 * half.max())
    occ, origin, size = _occupancy(masks, views, c - 2 * half, c + 2 * half, 32, plane, frame_cuts=True)
    idx = np.argwhere(occ)
    if len(idx):
        lo, hi = origin + (idx.min(axis=0) - 1) * size, origin + (idx.max(axis=0) + 1) * size
    else:
        lo, hi = P.min(axis=0), P.max(axis=0)
    span = (hi - lo).max()
    occ, origin, size = _occupancy(masks, views, lo - pad * span, hi + pad * span, voxels, plane)
    return VoxelHull(occ, origin, size)


_CORNERS = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])


def _line_extremes(grid):
    """Occupied voxels of ``grid`` that are the first or last along every grid line through them: a
    superset of the vertices of the hull of the occupied centres (a voxel between two others on one
    line is their convex combination), far fewer than the boundary voxels."""
    keep = grid.copy()
    for ax in range(3):
        n = grid.shape[ax]
        any_ = grid.any(axis=ax)
        first = np.argmax(grid, axis=ax)
        last = n - 1 - np.argmax(np.flip(grid, axis=ax), axis=ax)
        ends = np.zeros_like(grid)
        where = np.nonzero(any_)
        for at in (first, last):
            sel = list(where)
            sel.insert(ax, at[where])
            ends[tuple(sel)] = True
        keep &= ends
    return np.argwhere(keep)


def _filled_fraction(idx):
    """|piece| / volume of the convex hull of its voxels taken as unit cubes: 1 for a box."""
    if len(idx) < 8:
        return 1.0
    lo = idx.min(axis=0)
    grid = np.zeros(idx.max(axis=0) - lo + 1, bool)
    grid[tuple((idx - lo).T)] = True
    ext = _line_extremes(grid)
    try:
        h = ConvexHull(ext)
        vert = ext[h.vertices]
        # hull(centres) + a unit cube, a Minkowski sum with three unit segments (Steiner): its volume is
        # the hull's, plus the areas of its shadows along the three axes, plus its three extents, plus 1
        # (a box a x b x c: (a+1)(b+1)(c+1)). A convex solid's shadow along an axis is half the sum of its
        # facets' areas times their normals' |component| along it: from the hull's own facets, not three
        # more hulls (a third of the cuts' time)
        tri = ext[h.simplices]
        area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)   # twice each area
        shadows = 0.25 * float(np.sum(area2[:, None] * np.abs(h.equations[:, :3])))
        volume = h.volume + float(np.ptp(vert, axis=0).sum()) + 1.0 + shadows
    except QhullError:  # the centres are flat (one voxel thick): the corners still span a volume
        try:
            volume = ConvexHull((ext[:, None, :] + _CORNERS[None]).reshape(-1, 3)).volume
        except QhullError:
            return 1.0
    return float(min(1.0, len(idx) / volume))


def _components(idx, shape, min_voxels):
    """The 26-connected pieces (each (M, 3) indices) of the voxels ``idx`` in a grid of ``shape``,
    those under ``min_voxels`` dropped; labelled inside the voxels' bounding box."""
    if len(idx) == 0:
        return []
    lo = idx.min(axis=0)
    grid = np.zeros(idx.max(axis=0) - lo + 1, bool)
    grid[tuple((idx - lo).T)] = True
    lab, n = ndimage.label(grid, structure=np.ones((3, 3, 3)))
    if n == 1:
        return [np.argwhere(grid) + lo] if len(idx) >= min_voxels else []
    order = np.argsort(lab, axis=None, kind="stable")
    flat = lab.ravel()[order]
    starts = np.searchsorted(flat, np.arange(1, n + 2))
    out = [np.column_stack(np.unravel_index(order[starts[k - 1]:starts[k]], grid.shape)) + lo for k in range(1, n + 1)]
    return [c for c in out if len(c) >= min_voxels]


class _FillCache:
    """``_filled_fraction`` of pieces met again (the cuts' quantiles often fall on one layer of voxels, and a
    piece left uncut is measured again at every later cut), keyed by its voxels."""

    def __init__(self):
        self._got = {}

    def __call__(self, idx):
        key = (idx.shape, idx.tobytes())
        if key not in self._got:
            self._got[key] = _filled_fraction(idx)
        return self._got[key]


def _unfilled_below(pieces, bound, fill):
    """sum over ``pieces`` of |piece| (1 / fill - 1), or None once the running sum reaches ``bound`` (every term
    is >= 0, so the rest could only add: the sum's order, and so its value, is the full sum's)."""
    missing = 0
    for p in pieces:
        if bound is not None and missing >= bound:
            return None
        missing += len(p) * (1.0 / fill(p) - 1.0)
    return None if bound is not None and missing >= bound else missing


def _best_cut(idx, shape, min_voxels, fill=None):
    """The plane cut of a piece (across a principal axis) that leaves the least of its
    two sides' convex hulls unfilled; returns the pieces it makes, or None. ``fill``: a ``_FillCache``."""
    fill = fill or _FillCache()
    c = idx.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((idx - c).T))
    # eigh's signs and last bits are arbitrary (they differed between machines' SIMD paths): each
    # principal axis is turned against its largest component and the projections are rounded, so
    # an axis along the grid sees flat layers and complements the grid's own (the layer at a cut's
    # quantile joins the lower side: a stool's seat comes off cleanly one way, with stubs the other)
    vecs = vecs * -np.sign(vecs[np.argmax(np.abs(vecs), axis=0), np.arange(3)])
    best = None
    for axis in np.vstack([vecs.T, np.eye(3)]):  # its principal axes, and the grid's (an L's are diagonal)
        s = np.round((idx - c) @ axis, 9)
        for q in np.linspace(0.12, 0.88, 9):
            cut = np.quantile(s, q)
            sides = [idx[s <= cut], idx[s > cut]]
            if min(len(a) for a in sides) < min_voxels:
                continue
            pieces = [p for side in sides for p in _components(side, shape, min_voxels)]
            missing = _unfilled_below(pieces, None if best is None else best[0], fill)
            if missing is not None:
                best = (missing, pieces)
    return None if best is None else best[1]


def iter_hull_pieces(hull, max_parts, split_convexity):
    """The partitions of the hull's voxels as the cuts make them, lazily: (K, list of K (M_k, 3)
    voxel index arrays) for K increasing, first the connected pieces, then one more cut each
    (the least convex piece filling under ``split_convexity`` of its hull), up to ``max_parts``."""
    shape = hull.occupied.shape
    if int(hull.occupied.sum()) == 0:
        return
    min_voxels = max(8, int(0.01 * int(hull.occupied.sum())))
    pieces = _components(np.argwhere(hull.occupied), shape, min_voxels)
    pieces.sort(key=len, reverse=True)
    if len(pieces) <= max_parts:
        yield len(pieces), list(pieces)
    measure = _FillCache()
    while len(pieces) < max_parts:
        fill = [measure(p) for p in pieces]
        order = sorted(range(len(pieces)), key=lambda i: -len(pieces[i]) * (1 / fill[i] - 1))
        cut = None
        for i in order:
            if fill[i] >= split_convexity:
                continue
            cut = _best_cut(pieces[i], shape, min_voxels, measure)
            if cut and len(cut) > 1:
                pieces = pieces[:i] + pieces[i + 1:] + cut
                break
            cut = None
        if cut is None:
            return
        pieces.sort(key=len, reverse=True)
        if len(pieces) > max_parts:
            # one cut freed more pieces than parts allowed (a stool's legs under its seat, seen from three
            # views: four legs and two phantom ones): the largest, and no further cuts
            yield max_parts, pieces[:max_parts]
            return
        yield len(pieces), list(pieces)


class HullPartitions:
    """``iter_hull_pieces`` asked for one number of parts at a time: a cut is made only when a
    number of parts needs it (the search over K usually stops long before ``max_parts``).

    ``extra``: the cuts may go on to ``max_parts + extra`` pieces, for ``deepest`` only."""

    def __init__(self, hull, max_parts, split_convexity, extra=0):
        self._gen = iter_hull_pieces(hull, max_parts + extra, split_convexity)
        self._made, self._top, self._offered = {}, 0, set()
        self.max_parts = max_parts
        self.jumped = False   # a partition was offered for fewer pieces than it has

    def _make(self, k):
        while self._top < k:
            try:
                n, pieces = next(self._gen)
            except StopIteration:
                break
            self._made.setdefault(n, pieces)
            self._top = max(self._top, n)

    def get(self, k, jumps=False):
        """The partition into k pieces, or None when the cuts pass k or stop before it.

        ``jumps``: where one cut passes k (a plane under a stool's seat frees all four legs at
        once: 1 piece, then 6), the partition it made instead, once (its ``max_parts`` largest
        pieces if it has more); otherwise no number of parts the search reaches would ever be
        offered that cut."""
        self._make(k)
        if k in self._made or not jumps:
            return self._made.get(k)
        past = min((n for n in self._made if n > k and n not in self._offered), default=None)
        if past is None:
            return None
        self._offered.add(past)
        self.jumped = True
        return self._made[past][:self.max_parts]

    def deepest(self):
        """The partition of the most pieces the cuts make (up to ``max_parts + extra``), or None when it
        has no more than ``max_parts``."""
        self._make(math.inf)
        n = max(self._made, default=0)
        return self._made[n] if n > self.max_parts else None


def hull_pieces(hull, max_parts, split_convexity):
    """Candidate partitions of the hull's voxels: a list whose entry K-1 (when present)
    is a list of K (M_k, 3) voxel index arrays."""
    out = {}
    for n, pieces in iter_hull_pieces(hull, max_parts, split_convexity):
        out.setdefault(n, pieces)
    return [out.get(k) for k in range(1, max(out, default=0) + 1)]


def moment_superquadric(points):
    """The superquadric (11,) of a solid piece's second moments: its principal axes, the
    half-extents of the box with those moments, exponents 0.5.

    Its z axis is the principal axis set apart from the other two (in the ratio of their moments):
    the longest of a rod, the thinnest of a disc. A superquadric is round about its z axis only
    (e2 = 1), so a stool's seat started with z across it could not become a disc: it ended a lens
    (union IoU 0.67 on tuning seed 15, five views; with the seat swapped for the truth, 0.93)."""
    P = np.asarray(points, float)
    c = P.mean(axis=0)
    vals, vecs = np.linalg.eigh(np.cov((P - c).T))
    lv = np.log(np.maximum(vals, 1e-300))
    if lv[1] - lv[0] > lv[2] - lv[1]:   # a disc: the thinnest axis is the odd one out
        vals, vecs = vals[[1, 2, 0]], vecs[:, [1, 2, 0]]
    if np.linalg.det(vecs) < 0:
        vecs[:, 0] = -vecs[:, 0]
    a = np.sqrt(np.maximum(3.0 * vals, 1e-12))
    return sq.from_pose(a, np.array([0.5, 0.5]), vecs, c)


# --- 3. the union refined on the silhouettes ---------------------------------------------------------

# the hinge's weight: a part 1 % of the union's half-diagonal into the table costs as much as every boundary
# point 0.2 px off. Stiffer (the focal length over the square root of the parts, some 40 times this), it
# held the parts of an L, a T and a hammer lying on a table in their starts (union IoU 0.75-0.79, tuning
# seeds 2, 4, 5, ideal, 3 views); with none, a stool's legs slid into the table under realistic
# silhouettes (0.18 where the stiff hinge found 0.68)
TABLE_HINGE = 20.0


class UnionResiduals:
    """Signed pixel distances of every view's silhouette boundary points to the outline
    of the union of K parts (the smallest of the distances to the parts' outlines),
    with their Jacobian, and a hinge keeping every part above the support plane.

    theta is K blocks of 11: sizes and centre normalised by (centre, scale), exponents,
    and a local rotation increment about each part's R0."""

    def __init__(self, views, centre, scale, R0s, k=48, plane=None, camera_sigma=None, prior_px=0.3, fields=None,
                 outside_w=1.0):
        self.P = Projector(views, centre, scale)
        # the other way: each part's outline samples outside their view's silhouette (OutsideField), in pixels
        self.fields = fields if fields is None or isinstance(fields, OutsideFields) else OutsideFields(fields)
        self.outside_w = float(outside_w)
        self.vi_out = np.tile(np.repeat(np.arange(len(views)), k), len(R0s))   # each outline sample's view
        self.u_out = np.tile(directions(k), (len(views) * len(R0s), 1))       # ... and its direction
        # each camera's small turn (rad, its own frame) and shift (normalised) after the K blocks, with a
        # Gaussian prior: a correction of one sigma costs as much as prior_px at every boundary point of its view
        self.cams = camera_sigma is not None
        if self.cams:
            self.rot_sigma = np.asarray(camera_sigma[0], float)
            self.shift_sigma = np.asarray(camera_sigma[1], float) / scale
            self.prior_w = prior_px * np.sqrt([max(len(v.points), 1) for v in views])
            self.prior_rows_w = (self.prior_w[:, None] / self.sigmas()).ravel()   # (6 V,) each turn's and shift's
        self.k = k
        self.R0s = R0s
        self.K = len(R0s)
        self.u_poly = directions(k)
        self.u_all = np.tile(self.u_poly, (len(views), 1))
        self.vi_poly = np.repeat(np.arange(len(views)), k)
        self.points = [v.points for v in views]
        self.vi_pts = np.concatenate([np.full(len(p), i) for i, p in enumerate(self.points)])
        ends = np.cumsum([0] + [len(p) for p in self.points])
        self.view_rows = [slice(int(a), int(b)) for a, b in zip(ends[:-1], ends[1:])]   # each view's points in m
        self.m = np.concatenate(self.points)
        self.f_pts = self.P.focal[self.vi_pts]
        self.n_data = len(self.m)
        self.f_mean = float(self.P.focal.mean())
        self.plane = None
        if plane is not None:  # the plane in the normalised frame
            pl = np.asarray(plane, float)
            self.plane = np.array([*pl[:3], (pl[3] + pl[:3] @ centre) / scale])
        self.cache = (None, None, None)
        # warm starts for the parts' support values (Newton's), as refine.OutlineResiduals keeps them; not
        # its windowed search about last time's nearest edges: a union's parts move far enough between
        # evaluations that the window missed the nearest edge, and the L took a third part
        self.warm = None

    def sigmas(self):
        """(V, 6) the prior's sigma of every camera's turn (rad) and shift (normalised)."""
        return np.column_stack([np.repeat(self.rot_sigma[:, None], 3, 1), np.repeat(self.shift_sigma[:, None], 3, 1)])

    def _outside_distances(self, touch):
        """The outline samples' distances outside their silhouettes (K V k,) pixels, and the fields'
        gradients there (K V k, 2)."""
        return self.fields(touch, self.vi_out)

    def _outside_jacobian(self, th, Rs, dRs, part, h, D, G, ncols):
        """The Jacobian (K V k, ncols) of the outside rows (``_outside_distances``, weighted).

        A sample is the touching point of its direction u on its part's outline; its Jacobian counts
        the point's motion along u only (dD = (grad D . u) dh, h its support), as the boundary points'
        rows hold their nearest direction. (With the motion along the outline too, from the
        neighbouring directions' dh, the rows were exact to 1-12 %, and the tuning seeds' union IoU
        0.016 lower: the touching points of a boxy part jump between directions at its corners.)"""
        vi, u = self.vi_out, self.u_out
        J = np.zeros((len(vi), ncols))
        sel = np.flatnonzero((D > 0) & np.isfinite(h))
        if len(sel):
            got = self.P.support(vi[sel], u[sel], th[part[sel]], Rs[part[sel]], dRs[part[sel]], h_start=h[sel],
                                 camera_jac=self.cams)
            gu = np.einsum("ij,ij->i", G[sel], u[sel])[:, None]
            J[sel[:, None], 11 * part[sel][:, None] + np.arange(11)] = gu * got[2]
            if self.cams:   # as the boundary points' rows: a camera's turn (Jc), its shift as the parts' opposite
                cols = 11 * self.K + 6 * vi[sel][:, None]
                J[sel[:, None], cols + np.arange(3)] = gu * got[3]
                J[sel[:, None], cols + 3 + np.arange(3)] = -gu * got[2][:, 8:11]
        return self.outside_w * np.nan_to_num(J, nan=0.0, posinf=0.0, neginf=0.0)

    def __call__(self, theta, jac=False):
        """The residuals at ``theta`` (their Jacobian too with ``jac``: (r, J)). The Jacobian is worked out
        only when asked for, from what the residuals left (``_jacobian``): least_squares asks for it at the
        steps it takes, not at those it rejects, nor does the BIC's one evaluation."""
        if self.cache[0] is None or not np.array_equal(self.cache[0], theta):
            self.cache = (theta.copy(), *self._residuals(theta), None)
        if not jac:
            return self.cache[1]
        if self.cache[3] is None:
            self.cache = (*self.cache[:3], self._jacobian(self.cache[2]))
        return self.cache[1], self.cache[3]

    def _residuals(self, theta):
        """(r, what ``_jacobian`` needs of this evaluation)."""
        th = theta[:11 * self.K].reshape(self.K, 11)
        n, K = self.n_data, self.K
        cam = None
        if self.cams:
            cam = theta[11 * K:].reshape(-1, 6)
            self.P.set_corrections(cam[:, :3], cam[:, 3:])
        rots = [local_rotation(self.R0s[j], th[j, 5:8]) for j in range(K)]
        Rs = np.stack([R for R, _ in rots])
        dRs = np.stack([np.stack(dR) for _, dR in rots])                     # (K, 3, 3, 3)
        # every part's outline in every view in one call (one superquadric per row), warm-started from the
        # last evaluation's support values (a lost one, NaN, starts again from the centre's projection)
        part = np.repeat(np.arange(K), len(self.vi_poly))
        h, touch, _ = self.P.support(np.tile(self.vi_poly, K), np.tile(self.u_all, (K, 1)), th[part], Rs[part],
                                     h_start=self.warm)
        self.warm = h
        # each boundary point against each part's outline in its view: the union's distance is the least (the
        # parts compared by their outlines' edge lines, the nearest point found on the nearest part's only)
        V = len(self.points)
        polys = touch.reshape(K * V, self.k, 2)
        d, edge = union_line_distances(self.m, self.view_rows, polys.reshape(K, V, self.k, 2), self.u_poly)
        owner = np.argmin(np.where(np.isnan(d), np.inf, d), axis=0)
        best_u, best_q, _ = nearest_directions(self.m, polys, self.u_poly, hint=edge[owner, np.arange(n)], window=2,
                                               group=owner * V + self.vi_pts)
        got = self.P.support(self.vi_pts, best_u, th[owner], Rs[owner], dRs[owner],
                             h_start=np.einsum("ij,ij->i", best_u, best_q), camera_jac=self.cams)
        r = self.f_pts * (np.einsum("ij,ij->i", best_u, self.m) - got[0])
        r = np.clip(np.nan_to_num(r, nan=1e6, posinf=1e6, neginf=-1e6), -1e6, 1e6)
        D = G = None
        if self.fields is not None:
            D, G = self._outside_distances(touch)
            r = np.concatenate([r, self.outside_w * np.nan_to_num(D)])
        if self.cams:
            r = np.concatenate([r, self.prior_rows_w * cam.ravel()])
        gaps = None
        if self.plane is not None:  # no part below the table: a hinge on each part's gap
            gaps = plane_gaps(th, Rs, dRs, self.plane)
            r = np.concatenate([r, TABLE_HINGE * math.sqrt(n) * np.minimum(gaps[0], 0.0)])
        return r, (th, Rs, dRs, part, h, touch, owner, got, D, G, gaps)

    def _jacobian(self, state):
        """The residuals' Jacobian from ``_residuals``' state of the same evaluation."""
        th, Rs, dRs, part, h, touch, owner, got, D, G, gaps = state
        n, K, V = self.n_data, self.K, len(self.points)
        Jj = got[2]
        J = np.zeros((n, 11 * K + (6 * V if self.cams else 0)))
        J[np.arange(n)[:, None], 11 * owner[:, None] + np.arange(11)] = -self.f_pts[:, None] * Jj
        if self.fields is not None:
            J = np.vstack([J, self._outside_jacobian(th, Rs, dRs, part, h, D, G, J.shape[1])])
        if self.cams:   # a camera's turn moves its outline (Jc); its shift moves it as the parts' opposite
            cols = 11 * K + 6 * self.vi_pts[:, None]
            J[np.arange(n)[:, None], cols + np.arange(3)] = -self.f_pts[:, None] * got[3]
            J[np.arange(n)[:, None], cols + 3 + np.arange(3)] = self.f_pts[:, None] * Jj[:, 8:11]
            Jp = np.zeros((6 * V, J.shape[1]))
            Jp[np.arange(6 * V), 11 * K + np.arange(6 * V)] = self.prior_rows_w
            J = np.vstack([J, Jp])
        if self.plane is not None:
            w = TABLE_HINGE * math.sqrt(n)
            g, dg = gaps
            rows = np.zeros((K, J.shape[1]))
            for j in np.flatnonzero(g < 0):
                rows[j, 11 * j:11 * j + 11] = w * dg[j]
            J = np.vstack([J, rows])
        return np.nan_to_num(J, nan=0.0, posinf=0.0, neginf=0.0)


def refine_union(X0, silhouettes, options=None, refine_options=None, plane=None, evaluations=None, restart=0,
                 camera_sigma=None, fields=None):
    """Refine the (K, 11) parts ``X0`` jointly against ``silhouettes`` (refine.ViewSilhouette
    list). Returns ((K, 11) parts, info).

    ``evaluations`` (default: the options') in one solve, or with ``restart`` in solves of at most
    that many, each started afresh where the last ended (the parts' rotations re-based, a new trust
    region) until one no longer lowers the robust cost by a thousandth: the outline of a union is a
    minimum over parts and over each part's outline edges, and a long solve on it stalls with its
    trust region shrunk (an L on a table: union IoU 0.81 after 60 evaluations, then 0.99 after three
    restarted solves of 20). ``camera_sigma`` ((V,) rad, (V,) world units): every camera's pose is
    corrected jointly under that Gaussian prior (``info["cameras"]``: (V, 6) turns, rad, and shifts)."""
    opt = options or PartsOptions()
    total = int(evaluations or opt.evaluations)
    X, chunk = np.atleast_2d(np.asarray(X0, float)), int(restart or total)
    used, first, info, solves = 0, None, None, 0
    cams = None if camera_sigma is None else np.zeros((len(silhouettes), 6))
    while used < total:
        X_new, info = _union_solve(X, silhouettes, min(chunk, total - used), refine_options, plane,
                                   None if cams is None else (camera_sigma, cams), fields, opt.outside)
        used, solves = used + info["evaluations"], solves + 1
        first = first or info
        if not np.all(np.isfinite(X_new)):
            break
        X = X_new
        cams = info.get("cameras", cams)
        if info["robust_cost"] >= (1.0 - 1e-3) * info["robust_cost_before"]:
            break
    return X, {**info, "rms_before_px": first["rms_before_px"], "robust_cost_before": first["robust_cost_before"],
               "evaluations": used, "solves": solves}


def _robust_cost(r, loss, f_scale):
    """least_squares' cost of the residuals ``r`` under ``loss`` (its string "linear" or a rho callable)."""
    if loss == "linear":
        return float(0.5 * np.sum(r ** 2))
    return float(0.5 * f_scale ** 2 * np.sum(loss((r / f_scale) ** 2)[0]))


def _union_solve(X0, silhouettes, evaluations, refine_options=None, plane=None, cameras=None, fields=None,
                 outside=1.0):
    """One least-squares solve of ``refine_union`` from the (K, 11) parts ``X0``, at most ``evaluations``;
    ``cameras``: (sigmas (rot (V,) rad, shift (V,) world), start (V, 6) turn and world shift) to correct
    every camera jointly (``info["cameras"]``: (V, 6) turns and world shifts)."""
    X0 = np.atleast_2d(np.asarray(X0, float))
    K = len(X0)
    lo_all = np.array([x[8:11] - np.abs(sq.rotation(x)) @ x[:3] for x in X0]).min(axis=0)
    hi_all = np.array([x[8:11] + np.abs(sq.rotation(x)) @ x[:3] for x in X0]).max(axis=0)
    centre = 0.5 * (lo_all + hi_all)
    scale = float(0.5 * np.linalg.norm(hi_all - lo_all)) or 1.0
    R0s = [sq.rotation(x) for x in X0]
    th0 = np.concatenate([np.concatenate([x[0:3] / scale, np.clip(x[3:5], _E_MIN, _E_MAX), np.zeros(3),
                                          (x[8:11] - centre) / scale]) for x in X0])
    lo = np.tile(np.r_[[1e-3] * 3, [_E_MIN] * 2, [-np.inf] * 6], K)
    hi = np.tile(np.r_[[np.inf] * 3, [_E_MAX] * 2, [np.inf] * 6], K)
    th0 = np.clip(th0, lo + 1e-9, hi - 1e-9)
    model = UnionResiduals(silhouettes, centre, scale, R0s, plane=plane,
                           fields=None if outside <= 0 else fields, outside_w=outside,
                           camera_sigma=None if cameras is None else cameras[0],
                           prior_px=float(getattr(refine_options, "pose_prior_px", 0.3)))
    if cameras is not None:
        start = np.asarray(cameras[1], float).reshape(-1, 6) / np.r_[[1.0] * 3, [scale] * 3]
        sig = model.sigmas()
        lo, hi = np.r_[lo, -10 * sig.ravel()], np.r_[hi, 10 * sig.ravel()]
        th0 = np.r_[th0, np.clip(start.ravel(), lo[11 * K:] + 1e-12, hi[11 * K:] - 1e-12)]
    loss = robust_loss(getattr(refine_options, "loss", "soft_l1"), model.n_data)
    f_scale = float(getattr(refine_options, "loss_scale", 1.0))
    # wild probes reach behind a camera (support() marks them NaN) and overflow on the way; the residuals
    # are clipped finite, as in refine.refine, and nothing of that reaches the user's stderr
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        r0 = model(th0)
        sol = least_squares(lambda t: model(t), th0, jac=lambda t: model(t, jac=True)[1], bounds=(lo, hi),
                            loss=loss, f_scale=f_scale, max_nfev=evaluations)  # x_scale="jac" stalled on sharp parts
        cost0 = _robust_cost(r0, loss, f_scale)
    th = sol.x[:11 * K].reshape(K, 11)
    X = []
    for j in range(K):
        R, _ = local_rotation(R0s[j], th[j, 5:8])
        X.append(sq.from_pose(th[j, 0:3] * scale, th[j, 3:5], R, th[j, 8:11] * scale + centre))
    res = sol.fun[:model.n_data]
    info = {"rms_before_px": float(np.sqrt(np.mean(r0[:model.n_data] ** 2))),
            "rms_after_px": float(np.sqrt(np.mean(res ** 2))), "evaluations": int(sol.nfev),
            "robust_cost": float(sol.cost), "robust_cost_before": cost0, "boundary_points": int(model.n_data)}
    if cameras is not None:
        info["cameras"] = (sol.x[11 * K:].reshape(-1, 6) * np.r_[[1.0] * 3, [scale] * 3])
    return np.array(X), info


# --- 4. model selection -----------------------------------------------------------------------------

def union_view_iou(X, mask, camera, world_from_camera, k=256):
    """IoU between the projection of the union of parts ``X`` (K, 11) and a silhouette mask.

    Counted inside the box around both (whole pixels, so the same count as on the whole image: the
    object is a small part of a 1280x960 view, and the model selection asks this of every candidate)."""
    pc = _projection_and_crop(X, mask, camera, world_from_camera, k)
    return 0.0 if pc is None else _iou(*pc)


def unexplained_share(X, mask, camera, world_from_camera, k=256):
    """The largest piece of the silhouette outside the union's projection, over the silhouette's area,
    after an opening by a disk of ``OPENING`` x the square root of that area: the slivers a few pixels of
    segmentation or pose error leave along the outline (of a thin plate as of a box) do not count, a part
    the union lacks (a mug's handle beside one superquadric) does."""
    return iou_and_unexplained(X, mask, camera, world_from_camera, k)[1]


def iou_and_unexplained(X, mask, camera, world_from_camera, k=256):
    """(``union_view_iou``, ``unexplained_share``) from one projection (the gate asks both of one part)."""
    pc = _projection_and_crop(X, mask, camera, world_from_camera, k)
    if pc is None:
        return 0.0, (1.0 if mask.any() else 0.0)
    return _iou(*pc), _unexplained(*pc)


OPENING = 0.03   # unexplained_share's opening, x the square root of the silhouette's area


def _iou(proj, crop):
    inter = np.count_nonzero(proj & crop)
    union = np.count_nonzero(proj | crop)
    return inter / union if union else 0.0


def _unexplained(proj, crop):
    area = np.count_nonzero(crop)   # the crop holds the whole silhouette
    if area == 0:
        return 0.0
    r = max(1, int(round(OPENING * math.sqrt(area))))
    left = cv2.morphologyEx((crop & ~proj).astype(np.uint8), cv2.MORPH_OPEN,
                            cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    n, _, stats, _ = cv2.connectedComponentsWithStats(left, connectivity=8)
    return float(stats[1:, cv2.CC_STAT_AREA].max()) / area if n > 1 else 0.0


def _projection_and_crop(X, mask, camera, world_from_camera, k):
    """(the union's filled projection, the mask) inside the box around both, or None when it is empty."""
    pc = _outlines_and_box(X, mask, camera, world_from_camera, k)
    if pc is None:
        return None
    polys, (x0, y0, x1, y1) = pc
    return fill_polygons([p - [x0, y0] for p in polys], x1 - x0, y1 - y0), mask[y0:y1, x0:x1]


def _part_projections(X, mask, camera, world_from_camera, k):
    """((K, h, w) each part's filled projection, the mask) inside the box around the mask and all the
    parts' outlines, or None when it is empty: a union of any of the parts is the OR of theirs."""
    pc = _outlines_and_box(X, mask, camera, world_from_camera, k)
    if pc is None:
        return None
    polys, (x0, y0, x1, y1) = pc
    return np.stack([fill_polygons([p - [x0, y0]], x1 - x0, y1 - y0) for p in polys]), mask[y0:y1, x0:x1]


def _outlines_and_box(X, mask, camera, world_from_camera, k):
    """(the parts' outline polygons, the pixel box (x0, y0, x1, y1) around them and the mask), or None."""
    polys = [outline_polygon(x, camera, world_from_camera, k) for x in np.atleast_2d(X)]
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    pts = np.concatenate([p[np.isfinite(p).all(axis=1)] for p in polys] + [np.zeros((0, 2))])
    lo = [camera.width, camera.height] if len(rows) == 0 else [cols[0], rows[0]]
    hi = [-1, -1] if len(rows) == 0 else [cols[-1], rows[-1]]
    if len(pts):
        lo = np.minimum(lo, np.floor(pts.min(axis=0)) - 1)
        hi = np.maximum(hi, np.ceil(pts.max(axis=0)) + 1)
    x0, y0 = int(max(lo[0], 0)), int(max(lo[1], 0))
    x1, y1 = int(min(hi[0], camera.width - 1)) + 1, int(min(hi[1], camera.height - 1)) + 1
    return None if x1 <= x0 or y1 <= y0 else (polys, (x0, y0, x1, y1))


def disagreement(X, masks, views):
    """Mean over views of 1 - IoU (the union's projection against the silhouette)."""
    return float(np.mean([1.0 - union_view_iou(X, m, v.camera, v.world_from_camera) for m, v in zip(masks, views)]))


class SubsetDisagreement:
    """``disagreement`` of any subset of the parts ``X`` (K, 11), each part projected once a view:
    ``self(keep)`` for a list of part indices (the pruning asks it of every union less one part)."""

    def __init__(self, X, masks, views, k=256):
        self.views = [_part_projections(X, m, v.camera, v.world_from_camera, k) for m, v in zip(masks, views)]
        self.count = len(np.atleast_2d(X))

    def __call__(self, keep):
        return float(np.mean([1.0 if pc is None else 1.0 - _iou(pc[0][keep].any(axis=0), pc[1])
                              for pc in self.views]))

    def each_dropped(self):
        """(K,) the disagreement of the parts without each one in turn (the thinning and the relocation take the
        parts the silhouettes miss least from it)."""
        return [self([i for i in range(self.count) if i != j]) for j in range(self.count)]


def bic(residuals_px, n_params, scale_px=1.0):
    """Bayesian information criterion of robust (soft-L1, ``scale_px``) outline residuals."""
    z = (np.asarray(residuals_px, float) / scale_px) ** 2
    n = max(len(z), 1)
    cost = float(np.sum(2.0 * (np.sqrt(1.0 + z) - 1.0)))
    return n * math.log(max(cost / n, 1e-12)) + n_params * math.log(n)


def outline_residuals(X, silhouettes, plane=None):
    """The boundary residuals (px) of parts X against the silhouettes, no refinement."""
    X = np.atleast_2d(X)
    centre = X[:, 8:11].mean(axis=0)
    model = UnionResiduals(silhouettes, centre, 1.0, [sq.rotation(x) for x in X])
    th = np.concatenate([np.concatenate([x[0:3], np.clip(x[3:5], _E_MIN, _E_MAX), np.zeros(3), x[8:11] - centre])
                         for x in X])
    return model(th)[:model.n_data]


def seen_parts(X, views):
    """(K,) bool: each part is in front of every camera and its outline reaches into at least one image.
    A part the views cannot see has no outline to meet the silhouettes and nothing in the residuals pulls
    it back: a bottle's fourth part, 33 cm across, drifted behind the five cameras (held-out seed 537,
    exact silhouettes, on the table: the views agreed to 0.998 and the union IoU was 0.09)."""
    return np.array([all(in_front(x, v.camera_from_world) for v in views) and any(_reaches_image(x, v) for v in views)
                     for x in np.atleast_2d(X)], bool)


def _reaches_image(x, view):
    """Whether the box around part ``x``'s outline (32 touching points) overlaps ``view``'s image."""
    p = outline_polygon(x, view.camera, view.world_from_camera, 32)
    p = p[np.isfinite(p).all(axis=1)]
    return bool(len(p)) and p[:, 0].max() >= 0 and p[:, 1].max() >= 0 and p[:, 0].min() <= view.camera.width \
        and p[:, 1].min() <= view.camera.height


def drop_unseen(X, views):
    """The parts of ``X`` (K, 11) that ``seen_parts``, or all of them if it sees none."""
    X = np.atleast_2d(X)
    seen = seen_parts(X, views)
    return X[seen] if seen.any() else X


def prune_parts(X, masks, views, tolerance, least=2):
    """Drop parts the silhouettes do not need: a part no view sees (``seen_parts``), and then, smallest
    first, any part whose removal changes the disagreement by less than ``tolerance``: a ghost of the
    visual hull that the refinement shrank, one hidden inside another, or one that every view sees only
    against other parts (an upside-down stool on a table, five views: a block on the seat between the
    legs, 45 % of the union's volume, hidden behind the seat from above; with it the union IoU was 0.64,
    without it 0.94, the disagreement unchanged). Never below ``least`` parts by the disagreement: one part
    is the one-part refinement's answer (a stool's union pruned to one part had won over it as fewer parts
    agreeing better, and the answer, one part, was then the one-part refinement's, at IoU 0.08). Returns
    (parts, their disagreement)."""
    X = drop_unseen(X, views)
    subset = SubsetDisagreement(X, masks, views)
    keep = list(range(len(X)))
    e = subset(keep)
    for j in np.argsort([sq.volume_of(x) for x in X]):
        if len(keep) <= least:
            break
        trial = [i for i in keep if i != j]
        ej = subset(trial)
        if ej - e < tolerance:
            keep, e = trial, ej
    return X[keep], e


def most_needed(X, masks, views, count):
    """The ``count`` of the parts ``X`` (K, 11) the silhouettes need most: the part whose removal they miss
    least dropped, one at a time, while more than ``count`` are left (in their order)."""
    subset, keep = SubsetDisagreement(X, masks, views), list(range(len(X)))
    while len(keep) > count:
        keep.remove(min(keep, key=lambda j: subset([i for i in keep if i != j])))
    return X[keep]


@dataclass
class PartsDecision:
    parts: np.ndarray       # (K, 11) the chosen parts
    info: dict              # what was tried and why this was chosen
    world_from_camera: list | None = None   # the cameras as the union corrected them ((4, 4) each), if it did


def grow_start(X_prev, hull):
    """ISCO's step on the visual hull: the parts ``X_prev`` and one more, the second-moment
    superquadric of the largest piece of the hull they leave unexplained (opened by a
    voxel, so the thin shell of shadows around them does not count); None when nothing is left."""
    occ = hull.occupied
    idx = np.argwhere(occ)
    left = np.zeros_like(occ)
    left[tuple(idx.T)] = ~sq.union_contains(X_prev, hull.centres(idx))
    left = ndimage.binary_opening(left, structure=np.ones((3, 3, 3)))
    pieces = _components(np.argwhere(left), occ.shape, max(8, int(0.01 * len(idx))))
    if not pieces:
        return None
    extra = moment_superquadric(hull.centres(max(pieces, key=len)))
    return np.vstack([X_prev, extra[None]])


def unexplained_pixels(X, mask, camera, world_from_camera, k=256):
    """(the silhouette's pixels the union ``X`` (K, 11) leaves unexplained, opened as ``unexplained_share``
    opens them (h, w) bool, its box (x0, y0, x1, y1)), or None when the mask and the outlines are empty."""
    pc = _outlines_and_box(X, mask, camera, world_from_camera, k)
    if pc is None:
        return None
    polys, (x0, y0, x1, y1) = pc
    proj, crop = fill_polygons([p - [x0, y0] for p in polys], x1 - x0, y1 - y0), mask[y0:y1, x0:x1]
    r = max(1, int(round(OPENING * math.sqrt(max(np.count_nonzero(crop), 1)))))
    left = cv2.morphologyEx((crop & ~proj).astype(np.uint8), cv2.MORPH_OPEN,
                            cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    return left.astype(bool), (x0, y0, x1, y1)


# a hull voxel outside the parts is where a missing part lies when it projects onto what they leave unexplained in
# at least this many views (one view's unexplained pixels back-project along its rays, through the whole hull)
SEEN_GROW_VIEWS = 2


def seen_grow_start(X_prev, hull, masks, views):
    """ISCO's step through the silhouettes: the parts ``X_prev`` and one more, the second-moment superquadric of
    the largest piece of the hull voxels outside them that project onto silhouette pixels they leave
    unexplained in SEEN_GROW_VIEWS views or more; None when there is none. (``grow_start`` takes the largest
    piece of the hull they leave unexplained, which under a stool's seat seen from above is the seat's
    "shadow", the space no view sees into, and not the leg that three of five views show against the
    background.)"""
    idx = np.argwhere(hull.occupied)
    C = hull.centres(idx)
    count = np.zeros(len(idx), int)
    for m, v in zip(masks, views):
        got = unexplained_pixels(X_prev, m, v.camera, v.world_from_camera)
        if got is None:
            continue
        left, (x0, y0, x1, y1) = got
        front = (C - v.world_from_camera[:3, 3]) @ v.world_from_camera[:3, 2] > 1e-9
        uv = np.full((len(C), 2), -1)
        p = v.camera.project(apply(invert(v.world_from_camera), C[front]))
        uv[front] = np.where(np.isfinite(p), np.rint(p), -1).astype(int) - [x0, y0]
        ok = front & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < x1 - x0) & (uv[:, 1] < y1 - y0)
        count[ok] += left[uv[ok, 1], uv[ok, 0]]
    sel = (count >= SEEN_GROW_VIEWS) & ~sq.union_contains(X_prev, C)
    pieces = _components(idx[sel], hull.occupied.shape, 8)
    if not pieces:
        return None
    return np.vstack([X_prev, moment_superquadric(hull.centres(max(pieces, key=len)))[None]])


def _seen_grow(best, hull, masks, views, silhouettes, opt, refine_options, plane, tried, fields):
    """After the search: while the best still misses the views by ``opt.gain_abs``, one part more where they
    show what it leaves unexplained (``seen_grow_start``; past ``--max-parts`` the part the silhouettes miss
    least dropped), refined as a union and weighed by the rule against the best, at most twice. A stool in
    the air, five views, exact silhouettes: the search's best had lost a leg, disagreeing by 0.045, union IoU
    0.65; with the leg grown 0.007 and 0.93. Returns the best."""
    for _ in range(2):
        X0 = seen_grow_start(best[0], hull, masks, views) if best[1] >= opt.gain_abs else None
        if X0 is None:
            return best
        if len(X0) > opt.max_parts:
            X0 = np.vstack([most_needed(X0[:-1], masks, views, opt.max_parts - 1), X0[-1:]])
        ek, _, X, bk = _best_start([("seen grow", X0)], len(X0), masks, views, silhouettes, opt, refine_options,
                                   plane, None, tried, fields)
        new = rule_step(best, (X, ek, bk), opt, None, 0, fewer_slack=0.25 * opt.gain_abs)[0]
        if new is best:
            return best
        best = new
    return best


# thinning tries, each step, this many of the parts whose removal the silhouettes miss least (before refining)
THIN_TRIES = 2


def _thin(best, masks, views, silhouettes, opt, refine_options, plane, tried, fields):
    """Fewer parts that agree as well: while the best has three or more, each of the THIN_TRIES parts the
    silhouettes miss least is dropped in turn and the rest refined as a union; the better replaces the best
    when it agrees within a quarter of the absolute margin of the best *before thinning* (so the steps cannot
    add up). Three views leave a stool's legs ambiguous: the search's six parts, two of them ghosts between
    the legs, met the silhouettes to 0.007 at union IoU 0.77 (held-out seed 1287, on a table, exact
    silhouettes); thinned twice, the other parts took the ghosts' place, four parts at 0.009, IoU 0.95.
    (``prune_parts`` drops parts without refining the rest, which then leave the ghosts' pixels bare.)"""
    e0 = best[1]
    while len(best[0]) >= 3:
        X = best[0]
        bare = SubsetDisagreement(X, masks, views).each_dropped()
        order = np.argsort(bare, kind="stable")[:THIN_TRIES]
        starts = [("thinned", np.delete(X, j, axis=0)) for j in order]
        n = len(tried)
        ek, _, Xn, bk = _best_start(starts, len(X) - 1, masks, views, silhouettes, opt, refine_options, plane, None,
                                    tried, fields)
        for t, j in zip(tried[n:], order):
            t["dropped_disagreement"] = float(bare[j])
        if ek > e0 + 0.25 * opt.gain_abs:   # (the starts have a part fewer, and the pruning only drops more)
            return best
        best = (Xn, ek, bk)
    return best


# the relocation moves a part while the thinned best still misses the views by this many times --parts-gain-abs
RELOCATE_MISS = 3.0
RELOCATE_TRIES = 2   # parts moved at most, one at a time
# ... and has at least this many parts: a leg on a ghost is one of several like it (the spent stools); on 24 realistic
# drills, hammers, T handles and a bottle of three parts (spent 1650-1697), whose misfit is pose error, it had moved
# parts in 6 (2 up by 0.001 and 0.010, 4 down by up to 0.018)
RELOCATE_LEAST = 4


def _relocate(best, hull, masks, views, silhouettes, opt, refine_options, plane, tried, fields):
    """After the thinning: while the best (RELOCATE_LEAST parts or more) still misses the views by RELOCATE_MISS
    times the absolute margin, its part the silhouettes miss least is moved to where they show what the others leave
    unexplained (``seen_grow_start`` on the rest), the union refined from there and weighed by the rule (the
    same number of parts agreeing better, or fewer as well), at most RELOCATE_TRIES times; once a part has moved,
    parts are grown where the views still show them (``_seen_grow``). Three views leave a stool's legs ambiguous,
    and the search may settle a leg on a ghost of the hull, where every view sees it against the seat or another
    leg, while a true leg stands bare in the views, and a part grown at the bare leg beside the ghost falls short
    of the rule's margin (a stool from three views in the air, exact silhouettes, spent seed 1759: seat and three
    legs, one a ghost, disagreeing by 0.066, union IoU 0.53; the ghost moved to the bare leg and then the last leg
    grown, five parts at 0.0065, IoU 0.91). Returns the best."""
    moved = best
    for _ in range(RELOCATE_TRIES):
        X = moved[0]
        if len(X) < RELOCATE_LEAST or moved[1] < RELOCATE_MISS * opt.gain_abs:
            break
        bare = SubsetDisagreement(X, masks, views).each_dropped()
        X0 = seen_grow_start(np.delete(X, int(np.argmin(bare)), axis=0), hull, masks, views)
        if X0 is None:
            break
        ek, _, Xn, bk = _best_start([("relocated", X0)], len(X0), masks, views, silhouettes, opt, refine_options,
                                    plane, None, tried, fields)
        new = rule_step(moved, (Xn, ek, bk), opt, None, 0, fewer_slack=0.25 * opt.gain_abs)[0]
        if new is moved:
            break
        moved = new
    if moved is best:
        return best
    return _seen_grow(moved, hull, masks, views, silhouettes, opt, refine_options, plane, tried, fields)


# a part whose cross-section ended this near a diamond (e2 -> 2; the union's bound is _E_MAX) may be a square turned
# by 45 deg: the one-part refinement's classic wrong minimum (refine._retry_candidates, from e2 > 1.2) is a union's
# part's too. A stool from three views in the air (spent seed 1351, exact silhouettes): its seat ended a diamond at
# the bound, 40 % too wide, the silhouettes disagreeing by 0.022 and union IoU 0.69; its seat turned, 0.006 and 0.88
DIAMOND_E2 = 1.5
DIAMOND_TRIES = 2


def _turn_diamonds(best, masks, views, silhouettes, opt, refine_options, plane, tried, fields, forced=None):
    """The best's diamonds (parts with e2 > DIAMOND_E2), largest first, at most DIAMOND_TRIES: each turned by 45 deg
    into its square (``sq.square_diamond_dual``), the union refined again from there and weighed by the rule against
    the best (the same parts agreeing better, or fewer as well); ``forced`` (``--parts N``): refined unpruned, as
    the forced candidates are, and kept when its N parts agree better. Returns the best."""
    turned = set()
    for _ in range(DIAMOND_TRIES):
        X = best[0]
        left = [j for j in np.flatnonzero(X[:, 4] > DIAMOND_E2) if X[j].tobytes() not in turned]
        if len(X) < 2 or not left:
            return best
        j = max(left, key=lambda i: sq.volume_of(X[i]))
        turned.add(X[j].tobytes())
        a, e, R = sq.square_diamond_dual(X[j, 0:3], X[j, 3:5], sq.rotation(X[j]))
        X0 = X.copy()
        X0[j] = sq.from_pose(a, e, R, X[j, 8:11])
        ek, _, Xn, bk = _best_start([("diamond turned", X0)], len(X0), masks, views, silhouettes, opt, refine_options,
                                    plane, forced, tried, fields)
        if forced:
            best = (Xn, ek, bk) if len(Xn) == forced and ek < best[1] else best
        else:
            best = rule_step(best, (Xn, ek, bk), opt, None, 0, fewer_slack=0.25 * opt.gain_abs)[0]
    return best


def _after_search(best, partitions, hull, masks, views, silhouettes, opt, refine_options, plane, tried, fields,
                  camera_sigma, forced=None):
    """After the search over K, auto: the over-cut where a cut jumped (``_over_cut``), then parts grown where the
    views show them (``_seen_grow``), then the best thinned (``_thin``), a part it needs least moved where the views
    show what it lacks (``_relocate``) and its diamonds turned (``_turn_diamonds``); forced (``--parts N``): the
    diamonds of its N parts turned. Returns the best."""
    if forced:
        return (_turn_diamonds(best, masks, views, silhouettes, opt, refine_options, plane, tried, fields, forced)
                if len(best[0]) == forced else best)
    if partitions.jumped and best[1] >= opt.gain_abs:
        best = _over_cut(partitions, best, hull, masks, views, silhouettes, opt, refine_options, plane, tried, fields,
                         camera_sigma)
    best = _seen_grow(best, hull, masks, views, silhouettes, opt, refine_options, plane, tried, fields)
    best = _thin(best, masks, views, silhouettes, opt, refine_options, plane, tried, fields)
    best = _relocate(best, hull, masks, views, silhouettes, opt, refine_options, plane, tried, fields)
    return _turn_diamonds(best, masks, views, silhouettes, opt, refine_options, plane, tried, fields)


def _candidate(X0, masks, views, silhouettes, opt, refine_options, plane, prune, fields=None):
    """Refine a start of K parts as a union; returns (parts, disagreement, BIC, refine info)."""
    X, rinfo = refine_union(X0, silhouettes, opt, refine_options, plane, fields=fields)
    if prune:
        X, e = prune_parts(X, masks, views, 0.25 * opt.gain_abs)
    else:
        e = disagreement(X, masks, views)
    return X, e, bic(outline_residuals(X, silhouettes), 11 * len(X)), rinfo


class _Trials(list):
    """The candidates tried (the list ``fit.parts.tried`` records) and their refinements by start (``refined``): a
    start met again is refined once (a partition offered for two numbers of parts after a jumping cut, whose first
    ``--max-parts`` pieces are the same, or a grow from the same parts: 5 % of the held-out suites' candidates);
    and the polished unions (``polished``, see ``_polished_union``)."""

    def __init__(self, *entries):
        super().__init__(*entries)
        self.refined, self.polished = {}, {}


def _best_start(starts, k, masks, views, silhouettes, opt, refine_options, plane, forced, tried, fields=None):
    """The better of the starts [(how, (K, 11) parts)] for k pieces, each refined as a union and appended to
    ``tried`` (a ``_Trials``): (disagreement, how, parts, BIC). (Screening them, each refined a third of its
    evaluations and only the better one the rest, was tried: 7 % less CPU, 0.010 less union IoU with exact
    silhouettes on the tuning seeds; a grown start behind after a third of its solve can end ahead.)"""
    cands = []
    for how, X0 in starts:
        X0 = np.asarray(X0, float)
        key = (X0.shape, X0.tobytes(), not forced)
        if key not in tried.refined:
            tried.refined[key] = _candidate(X0, masks, views, silhouettes, opt, refine_options, plane, not forced,
                                            fields)
        X, ek, bk, rinfo = tried.refined[key]
        cands.append((ek, how, X, bk))
        tried.append({"start": how, "pieces": k, "parts": len(X), "disagreement": ek, "bic": bk, "refine": rinfo})
    return min(cands, key=lambda c: c[0])


# a cut that freed several pieces at once (a stool's legs, with the ghosts three views leave between them) is
# followed by up to this many cuts past --max-parts: a piece holding two legs and a ghost fits as a sheet
EXTRA_PIECES = 3


def _over_cut(partitions, best, hull, masks, views, silhouettes, opt, refine_options, plane, tried, fields,
              camera_sigma=None):
    """After a jumping cut: the deepest partition (more pieces than ``--max-parts``) refined as a union
    and pruned (if the pruning left more than ``--max-parts``, the parts the silhouettes miss least dropped
    one at a time down to it, and those refined again), then weighed by the rule against ``best``, and where it
    wins with more parts, weighed again with both polished (``_polished_disagreement``; ``camera_sigma`` as
    ``_polish``'s). Returns the best."""
    pieces = partitions.deepest()
    if pieces is None:
        return best
    X0 = np.array([moment_superquadric(hull.centres(p)) for p in pieces])
    ek, _, X, bk = _best_start([("over-cut", X0)], len(pieces), masks, views, silhouettes, opt, refine_options,
                               plane, None, tried, fields)
    if len(X) > opt.max_parts:
        # by need, not by size (the largest had been kept: a stool from three views in the air, its seat cut in
        # three and a ghost, kept all four and lost two legs: IoU 0.54; by need 0.72)
        X = most_needed(X, masks, views, opt.max_parts)
        ek, _, X, bk = _best_start([("over-cut, most needed", X)], len(pieces), masks, views, silhouettes, opt,
                                   refine_options, plane, None, tried, fields)
    new = rule_step(best, (X, ek, bk), opt, None, 0, fewer_slack=0.25 * opt.gain_abs)[0]
    if new is best or len(new[0]) <= len(best[0]):
        return new
    # more parts from the over-cut: weighed again as each would be answered, polished with the cameras corrected.
    # Its parts absorb what the cameras' pose error leaves (a T handle from three views, segmented: 0.033 -> 0.020
    # through the given poses, six parts for two, IoU 0.70; polished both, 0.019 against 0.020: three parts, 0.75)
    e_best, e_new = (_polished_disagreement(c[0], masks, views, silhouettes, opt, refine_options, plane, camera_sigma,
                                            fields, tried) for c in (best, new))
    tried.append({"start": "over-cut, polished", "pieces": len(pieces), "parts": len(new[0]), "disagreement": e_new,
                  "bic": None, "against": e_best})
    return new if e_new <= e_best * (1 - opt.gain) and e_best - e_new >= opt.gain_abs else best


def _polished_union(X, views, silhouettes, opt, refine_options, plane, camera_sigma, fields, tried):
    """The parts ``X`` refined in restarted solves with every camera corrected under ``camera_sigma`` (the
    polish), once per reconstruction (``tried.polished``: the over-cut's weighing polishes the union that is then
    chosen): ((K, 11) parts, refine info (a copy), the views through the corrected cameras)."""
    key = (X.shape, np.asarray(X, float).tobytes())
    if key not in tried.polished:
        tried.polished[key] = refine_union(X, silhouettes, opt, refine_options, plane, opt.polish_evals,
                                           opt.restart_evals, camera_sigma, fields)
    Xp, rinfo = tried.polished[key]
    cams = rinfo.get("cameras")
    seen = views if cams is None else [replace(v, world_from_camera=corrected_pose(v.camera_from_world, c[:3], c[3:]))
                                       for v, c in zip(views, cams)]
    return Xp, dict(rinfo), seen


def _polished_disagreement(X, masks, views, silhouettes, opt, refine_options, plane, camera_sigma, fields, tried):
    """The disagreement of the parts ``X`` once polished as ``_polish`` polishes the chosen (``_polished_union``),
    pruned, through the corrected cameras (1, the most, if it failed)."""
    Xp, _, seen = _polished_union(X, views, silhouettes, opt, refine_options, plane, camera_sigma, fields, tried)
    if not np.all(np.isfinite(Xp)):
        return 1.0
    return prune_parts(Xp, masks, seen, 0.25 * opt.gain_abs)[1]


# the BIC of the robust outline residuals saturates where one shape misses whole limbs (each boundary point counts
# about its distance, however far): a stool's thin legs from three views, exact silhouettes, one part at 0.465 and
# six at 0.177, where the BIC preferred the one by 1.0 (union IoU 0.10). Where the disagreement halves and falls by
# CLEAR_GAIN_ABS times the absolute margin, no pose error or clutter explains the fall, and the BIC is not asked
CLEAR_FALL = 0.5
CLEAR_GAIN_ABS = 5.0


def rule_step(best, cand, opt, forced, misses, fewer_slack=0.0, clear=True):
    """One step of the model-selection rule: ``(best, misses)`` after weighing the candidate
    ``cand`` = (parts (K, 11), disagreement, BIC) against ``best`` (the same triple).

    Forced (``--parts N``): a candidate of N parts replaces the best. Auto: fewer parts that
    agree as well (within ``fewer_slack``) win, as many that agree better win, more parts win
    only when the disagreement falls by ``opt.gain`` of its value and by ``opt.gain_abs`` and
    the BIC prefers them (or, with ``clear``, the fall is clear: to CLEAR_FALL of the value and by
    CLEAR_GAIN_ABS x ``opt.gain_abs``); ``misses`` counts the steps since more parts last helped."""
    X, ek, bk = cand
    if forced:
        return (cand if len(X) == forced else best), misses
    if len(X) < len(best[0]) and ek <= best[1] + fewer_slack:
        return cand, misses + 1
    if len(X) == len(best[0]) and ek < best[1]:
        return cand, misses + 1
    falls = ek <= best[1] * (1 - opt.gain) and best[1] - ek >= opt.gain_abs
    clearly = clear and ek <= CLEAR_FALL * best[1] and best[1] - ek >= CLEAR_GAIN_ABS * opt.gain_abs
    if len(X) > len(best[0]) and falls and (bk < best[2] or clearly):
        return cand, 0
    return best, misses + 1


def _polish(best, masks, views, silhouettes, opt, refine_options, plane, info, tried, camera_sigma=None, fields=None):
    """The chosen (parts, disagreement, BIC) refined further in restarted solves (``refine_union``'s
    ``restart``), with every camera's pose corrected under ``camera_sigma`` when given (the one-part
    refinement's prior: no view's pose is exact, and a union refined on wrong poses fits their error),
    kept when the silhouettes agree with it at least as well, through the corrected cameras (within a
    quarter of the absolute margin, the pruning's tolerance); ``info["polish"]`` says what it did.
    Several parts only: one part is the one-part refinement's answer. Returns ((K, 11) parts, the
    corrected world_from_camera list or None)."""
    X = best[0]
    if len(X) < 2 or opt.polish_evals <= 0:
        return X, None
    Xp, rinfo, seen = _polished_union(X, views, silhouettes, opt, refine_options, plane, camera_sigma, fields, tried)
    cams = rinfo.pop("cameras", None)
    if cams is not None:
        rinfo["camera_turn_deg"] = [float(np.degrees(np.linalg.norm(c[:3]))) for c in cams]
        rinfo["camera_shift"] = [float(np.linalg.norm(c[3:])) for c in cams]
    ep = math.inf
    if np.all(np.isfinite(Xp)) and opt.count() is None:
        # a part may drift out of sight in the polish, or behind the others (a stool on a table, five views: a
        # part 35 % of the union polished into the space under the seat; pruned, the union IoU 0.73 -> 0.90)
        Xp, ep = prune_parts(Xp, masks, seen, 0.25 * opt.gain_abs)
    elif np.all(np.isfinite(Xp)):
        Xp = drop_unseen(Xp, seen)
        ep = disagreement(Xp, masks, seen)
    kept = ep <= best[1] + 0.25 * opt.gain_abs
    info["polish"] = {"disagreement": ep, "kept": bool(kept), "cameras_corrected": cams is not None,
                      "parts_before": len(X), "parts": len(Xp), "refine": rinfo}
    if not kept:
        return X, None
    if cams is None:
        return Xp, None
    # written with the parts (superquadric.json's fit.parts), as the one-part refinement writes its own: the
    # cameras the union was judged from, for the report's outlines and a rerun
    info["camera_corrections"] = {v.name: correction_record(c[:3], c[3:], v).to_json() for v, c in zip(views, cams)}
    return Xp, [v.world_from_camera for v in seen]


def _selection_rule(opt, forced):
    if forced:
        return f"forced: --parts {forced}"
    return (f"auto: K parts replace fewer only when the silhouettes' disagreement (1 - IoU, mean over views) falls "
            f"by >= {opt.gain:.0%} of its value and by >= {opt.gain_abs:g}, and the BIC of the robust outline "
            f"residuals (11 parameters a part) prefers them or the disagreement halves and falls by >= "
            f"{CLEAR_GAIN_ABS * opt.gain_abs:g}; fewer parts that agree as well win")


@dataclass(frozen=True)
class PartsGate:
    """Whether parts are asked for (``asked``: a carved cloud and not ``--parts 1``) and will be
    tried (``try_parts``: forced, or the carved hull is concave), with the hull's ``concavity``;
    ``clearly_concave``: so concave that one superquadric will hardly be kept."""
    asked: bool
    try_parts: bool
    concavity: float | None
    clearly_concave: bool = False   # forced, or the concavity is CLEARLY_CONCAVE times the threshold


# a hull under CLEARLY_CONCAVE times --parts-concavity needs this many times --parts-gain-abs for more parts
NEAR_CONVEX_GAIN = 2.0

# a carved hull this many times deeper than --parts-concavity is hardly one superquadric's (test_parts' L:
# 0.46, the threshold 0.04), while segmentation noise leaves a convex object's hull just
# past the threshold (a standing cylinder, realistic: 0.053)
CLEARLY_CONCAVE = 2.0


def parts_gate(points, options=None):
    """The ``PartsGate`` of a carved cloud (N, 3) or None under ``options`` (PartsOptions)."""
    opt = options or PartsOptions()
    forced = opt.count()
    if points is None or forced == 1:
        return PartsGate(False, False, None)
    conc = hull_concavity(points)
    return PartsGate(True, forced is not None or conc >= opt.concavity, conc,
                     forced is not None or conc >= CLEARLY_CONCAVE * opt.concavity)


def _convex_gate(one, masks, views, one_part_poses, opt, info):
    """A convex hull's gate: one superquadric ``one`` (1, 11) is kept (``info["chosen"] = 1``) when it meets the
    views to ``opt.misfit`` and leaves no piece of a silhouette over ``opt.unexplained`` outside it, judged
    through ``one_part_poses`` (the cameras its refinement corrected; pose error is not misfit: a box under
    0.5 deg, the confidence suite's seed 608, disagreed by 0.055 through the given poses, and two parts
    absorbed it). Returns its disagreement through the given poses when those are the ones it was judged
    through (the rule's count), else None (the rule counts it again through the given poses)."""
    seen = views if one_part_poses is None else [replace(v, world_from_camera=T) for v, T in
                                                 zip(views, one_part_poses)]
    agree = np.array([iou_and_unexplained(one, m, v.camera, v.world_from_camera) for m, v in zip(masks, seen)])
    info["one_part_disagreement"] = e1 = float(np.mean(1.0 - agree[:, 0]))   # ``disagreement``'s count
    info["one_part_views_disagreement"] = [float(1.0 - a) for a in agree[:, 0]]
    info["one_part_unexplained"] = lost = float(agree[:, 1].max())
    if e1 <= opt.misfit and lost <= opt.unexplained:
        info.update(chosen=1, reason=f"the carved hull is convex (concavity {info['concavity']:.3f} < "
                                     f"{opt.concavity:g}) and one superquadric meets the views (disagreement "
                                     f"{e1:.3f} <= {opt.misfit:g}, the largest piece of a silhouette outside it "
                                     f"{lost:.3f} of it)")
    return e1 if one_part_poses is None else None


def choose_parts(x1, points, masks, views, silhouettes, options=None, refine_options=None, plane=None,
                 concavity=None, camera_sigma=None, one_part_poses=None):
    """The parts that describe the object: from the one-part answer ``x1`` (11,), the carved
    cloud (N, 3), the silhouettes (masks, views; and their refinement form). For each number
    of parts K two starts are refined (the hull cut into K convex pieces, and the best K - 1
    parts plus the hull they leave unexplained) and the better kept; then the rule decides.
    ``one_part_poses`` ((4, 4) each): the cameras as the one-part refinement corrected them, through
    which a convex hull's one superquadric is judged by the misfit and unexplained gates."""
    opt = options or PartsOptions()
    t0 = time.perf_counter()
    forced = opt.count()
    info = {"rule": _selection_rule(opt, forced), "options": asdict(opt)}
    one = np.asarray(x1, float)[None]
    if forced == 1:
        info.update(chosen=1, reason="forced")
        return PartsDecision(one, info)
    info["concavity"] = conc = hull_concavity(points) if concavity is None else float(concavity)
    e1, e1_opened = None, forced is None and conc < opt.concavity
    if e1_opened:
        e1 = _convex_gate(one, masks, views, one_part_poses, opt, info)
        if info.get("chosen") == 1:
            info["time_s"] = time.perf_counter() - t0
            return PartsDecision(one, info)
    if forced is None and not e1_opened and conc < CLEARLY_CONCAVE * opt.concavity:
        # a hull just past the gate is most often a convex object's under segmentation noise (a standing
        # cylinder's: 0.053), whose parts can absorb a few hundredths of disagreement: twice the absolute margin
        opt = replace(opt, gain_abs=NEAR_CONVEX_GAIN * opt.gain_abs)
        info.update(rule=_selection_rule(opt, forced), near_convex_margin=opt.gain_abs)
    hull = visual_hull(masks, views, points, opt.voxels, plane)
    # the outside charge keeps parts from reaching along the ghosts a concave hull leaves; a convex hull opened by
    # the misfit or the unexplained share has none, and there it let a grown part absorb pose error (a box under
    # 0.5 deg of pose error, the confidence suite's seed 600: two parts, IoU 0.873; without it one, 0.932)
    fields = (OutsideFields([OutsideField(m, v.camera) for m, v in zip(masks, views)])
              if opt.outside > 0 and not e1_opened else None)
    max_k = forced or opt.max_parts
    # forced: every piece may be cut (a fill fraction is never above 1.01); auto: only the least convex
    partitions = HullPartitions(hull, max_k, 1.01 if forced else opt.split_convexity, 0 if forced else EXTRA_PIECES)
    e1 = disagreement(one, masks, views) if e1 is None else e1
    best = (one, e1, bic(outline_residuals(one, silhouettes), 11))
    tried = _Trials([{"parts": 1, "disagreement": e1, "bic": best[2]}])
    last, misses = one, 0
    for k in range(2, max_k + 1):
        if misses >= 2:  # two numbers of parts in a row that did not help: more will not either
            break
        if not forced and best[1] < opt.gain_abs:
            # more parts can no longer fall by the absolute margin; a later candidate could only replace the best
            # by as many parts agreeing a few thousandths better (the tuning scenes), which the polish does too
            break
        # a convex hull opened by the misfit or the unexplained share: parts only where the hull is unexplained
        # (a voxelised ellipsoid fills under split_convexity of its hull, and its cut absorbed a segmentation error),
        # and cut where nothing is unexplained yet it misses the median view by twice the misfit (a bottle: views
        # 0.02-0.23, IoU 0.71; the median, as one spoilt view had cut an ellipsoid with the mean, 0.91 -> 0.49)
        grown = grow_start(last, hull)
        cut = not e1_opened or (grown is None and np.median(info["one_part_views_disagreement"])
                                > CLEARLY_CONCAVE * opt.misfit)
        starts = [("cut", partitions.get(k, jumps=not forced))] if cut else []
        starts.append(("grow", grown))
        starts = [(how, np.array([moment_superquadric(hull.centres(p)) for p in start]) if how == "cut" else start)
                  for how, start in starts if start is not None]
        if not starts:
            break
        ek, how, X, bk = _best_start(starts, k, masks, views, silhouettes, opt, refine_options, plane, forced, tried,
                                     fields)
        last = X
        # pruned back to fewer parts: as well within a quarter of the absolute margin (the pruning's tolerance)
        best, misses = rule_step(best, (X, ek, bk), opt, forced, misses, fewer_slack=0.25 * opt.gain_abs)
    best = _after_search(best, partitions, hull, masks, views, silhouettes, opt, refine_options, plane, tried, fields,
                         camera_sigma, forced)
    if forced and len(best[0]) != forced:
        raise ShapesilError(f"--parts {forced}: found no start of {forced} parts in the visual hull "
                            f"(tried up to {max((t['parts'] for t in tried), default=1)})")
    chosen, poses = _polish(best, masks, views, silhouettes, opt, refine_options, plane, info, tried, camera_sigma,
                            fields)
    info.update(chosen=(n := len(chosen)), tried=list(tried), voxel_size=hull.size, time_s=time.perf_counter() - t0,
                reason="forced" if forced else ("one superquadric explains the silhouettes as well" if n == 1
                                                else f"{n} parts agree clearly better"))
    log.info("parts: %d chosen (%s; tried %s), %.0f ms", n, info["reason"],
             ", ".join(f"{t['parts']}: {t['disagreement']:.3f}" for t in tried), 1000 * info["time_s"])
    return PartsDecision(chosen, info, poses)
