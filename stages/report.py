"""Reports a person can look at: pictures and an HTML page of a reconstruction, and
an index of a batch run.

For one run (a folder with ``superquadric.json``, ``cloud.ply`` and the views it
was made from):

* ``views/<name>.png`` per view (``draw_view``): a close-up of the object
  (``view_window``: the object spans 70% of it, with an inset of the whole frame
  marking where it is), VIEW_WIDTH pixels wide whatever the camera's size, under a
  header band naming the view and the colours. On it the silhouette's outline
  and, over it, the fitted superquadric's projected outline, lines scaled to the
  picture (``line_width``), in green and magenta unless those do not stand out on
  what lies under them in every view (``pick_colours``: then the palette pair
  that does). A superquadric with exponents <= 2 is convex, so its outline is the
  convex hull of its projected surface; the hull is taken in the undistorted
  image plane, densified to 1-pixel steps and pushed through the lens distortion
  (``stages.geometry.camera_model``), so distorted views are drawn right. A
  non-convex one (an exponent > 2) is drawn as the outline of the union of its
  projected triangles.
* ``cloud.png``: the point cloud and the superquadric's outline in three
  orthographic views (world x-y, x-z, y-z), matplotlib's Agg canvas (headless).
* ``index.html``: one page with the warnings, the quality block (confidence and
  what it means, per-view IoU and outline distances), those pictures, the
  parameters beside the truth's written in the fit's form where a truth exists
  (``stages.evaluate.truth_in_form_of``), the evaluation, the fit diagnostics; and
  the interactive 3D view (``stages.report_view3d``, its scripts in ``view3d/``).

Several parts (a superquadric.json of K > 1 parts): each part's outline is drawn
in its own colour (``PART_COLOURS``, defined once below; the first part keeps the
superquadric's picked colour), in the view pictures, their thumbnails and the
three orthographic views of ``cloud.png``; the legend names the parts (their
labels where the file has them). The union's outline in a view is the union of
the parts' projected outlines: its IoU is the union of their masks against the
silhouette, its outline distances those of the parts' outline points that no
other part's projection covers. The parameters are tabled per part.

For a batch results folder (``summary.json`` from ``shapesil batch``):
``index.html`` with the summary table (sortable by clicking a header; confidence
and warnings per dataset), a thumbnail per dataset linking to its own page
(drawn from the views its fit used: the segmented copy when batch segmented),
failures first, and histograms of the error metrics. Each dataset's page has its 3D
view; the pages share one copy of its scripts, the index's ``view3d/``.
"""

from __future__ import annotations

import html
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stages import grasp_drawing, report_view3d
from stages.errors import ShapesilError
from stages.formats.fileformats import atomic_dir, check_output, encode_png, load_json, read_json, read_ply, resolve
from stages.formats.superquadric_file import as_parts, read_superquadric_parts
from stages.geometry import superquadric as sq
from stages.geometry.poses import apply, invert
from stages.geometry.rasterize import fill_polygons, fill_triangles

log = logging.getLogger("shapesil")

SIL_COLOR = (60, 220, 60)     # BGR green: the silhouette's outline, unless the picture is too green
SQ_COLOR = (255, 0, 255)      # BGR magenta: the superquadric's outline, unless the picture is too magenta
PALETTE = {                   # BGR: what an outline may be drawn in when its usual colour does not stand out
    "magenta": (255, 0, 255), "green": (60, 220, 60), "cyan": (255, 220, 0), "yellow": (0, 230, 255),
    "orange": (0, 120, 255), "blue": (255, 90, 30), "white": (255, 255, 255), "black": (0, 0, 0),
}
# BGR, one per part of a several-part superquadric (cycled past six), in this order after the first part's
# (which keeps the picked "superquadric" colour); colours too near the silhouette's are skipped
PART_COLOURS = ((255, 0, 255), (255, 220, 0), (0, 120, 255), (0, 230, 255), (255, 90, 30), (255, 255, 255))
MIN_CONTRAST = 60.0           # CIE76 (Lab) difference an outline keeps from 90% of the pixels under it in a view
MIN_APART = 60.0              # and the two outlines' colours from each other (magenta and blue are 62 apart)
VIEW_WIDTH = 600              # view pictures' width, pixels (two side by side on a 1280-pixel screen)
OBJECT_FILL = 0.7             # the object spans this much of a view picture's close-up
MIN_WINDOW_PX = 64            # a close-up shows at least this many image pixels across (enlarged 9.4x at most)
CLOUD_FIGSIZE = (12.0, 4.2)   # inches; at CLOUD_DPI the PNG is 1200 x 420 pixels
CLOUD_DPI = 100
THUMB_WIDTH = 160             # thumbnails in a batch index, drawn at this size
MAX_CLOUD_POINTS = 20000


# --- geometry: outlines -------------------------------------------------------------

def _densify(poly, step):
    """Closed polygon (M, 2) with extra points so no edge is longer than ``step``."""
    nxt = np.roll(poly, -1, axis=0)
    n = np.maximum(1, np.ceil(np.linalg.norm(nxt - poly, axis=1) / step).astype(int))
    t = np.concatenate([np.arange(k) / k for k in n])
    idx = np.repeat(np.arange(len(poly)), n)
    return poly[idx] + (nxt[idx] - poly[idx]) * t[:, None]


def _mask_outlines(mask):
    """Outer and hole boundaries of a bool mask as a list of (M, 2) pixel polygons."""
    import cv2

    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    return [c.reshape(-1, 2).astype(float) for c in contours if len(c) >= 2]


def _project(x, camera, world_from_camera, resolution):
    from scipy.spatial import ConvexHull

    V, F = sq.mesh(x, resolution=resolution)
    Vc = apply(invert(world_from_camera), V)
    if Vc[:, 2].min() <= 1e-9 * max(1.0, float(np.abs(Vc).max())):
        raise ShapesilError("the superquadric is not entirely in front of the camera")
    xy = Vc[:, :2] / Vc[:, 2:3]
    if x[3] <= 2.0 and x[4] <= 2.0:
        hull = xy[ConvexHull(xy).vertices]
        polys = [camera.normalized_to_pixels(_densify(hull, 1.0 / camera.focal))]
        return polys, fill_polygons(polys, camera.width, camera.height)
    mask = fill_triangles(camera.normalized_to_pixels(xy)[F], camera.width, camera.height)
    return _mask_outlines(mask), mask


def projected_outline(x, camera, world_from_camera, resolution=128):
    """The superquadric's outline in a view: a list of closed (M, 2) polygons in pixels.

    Convex (e1, e2 <= 2): the convex hull of the projected surface, exact up to the
    mesh resolution, densified to 1-pixel steps in the undistorted plane before the
    lens distortion is applied. Non-convex: the boundary of the union of the
    projected triangles, traced through boundary pixel centres. Raises
    ShapesilError when the superquadric is not entirely in front of the camera.
    """
    return _project(x, camera, world_from_camera, resolution)[0]


def boundary_distances(outline_polygons, silhouette):
    """Distance in pixels from each outline point to the silhouette's boundary (M,).

    The boundary runs midway between object and background pixel centres. A signed
    field (outside: distance to the nearest object pixel centre minus 1/2; inside:
    minus the distance to the nearest background centre, plus 1/2) is zero there and
    is sampled bilinearly at the sub-pixel outline points; points outside the image
    are left out.
    """
    import cv2

    sil = silhouette.astype(np.uint8)
    if not sil.any() or sil.all():
        return np.full(sum(len(p) for p in outline_polygons), np.inf)
    d_out = cv2.distanceTransform(sil, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)        # inside: to background
    d_in = cv2.distanceTransform(1 - sil, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)     # outside: to object
    field = np.where(sil > 0, -(d_out - 0.5), d_in - 0.5)
    pts = np.concatenate(outline_polygons) if outline_polygons else np.zeros((0, 2))
    h, w = silhouette.shape
    inside = (pts[:, 0] >= 0) & (pts[:, 0] <= w - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= h - 1)
    pts = pts[inside]
    if not len(pts):
        return np.zeros(0)
    x0 = np.clip(np.floor(pts[:, 0]).astype(int), 0, w - 2)
    y0 = np.clip(np.floor(pts[:, 1]).astype(int), 0, h - 2)
    fx, fy = pts[:, 0] - x0, pts[:, 1] - y0
    d = (field[y0, x0] * (1 - fx) * (1 - fy) + field[y0, x0 + 1] * fx * (1 - fy)
         + field[y0 + 1, x0] * (1 - fx) * fy + field[y0 + 1, x0 + 1] * fx * fy)
    return np.abs(d)


def view_agreement(x, view, silhouette, resolution=128):
    """How well the superquadric's outline agrees with one silhouette: a dict of
    IoU (pixels), mean / 95th percentile / max outline distance (pixels)."""
    polys, mask = _project(x, view.camera, view.world_from_camera, resolution)
    inter = int((mask & silhouette).sum())
    union = int((mask | silhouette).sum())
    d = boundary_distances(polys, silhouette)
    return {
        "iou": inter / union if union else 0.0,
        "outline_mean_px": float(d.mean()) if len(d) else None,
        "outline_p95_px": float(np.percentile(d, 95)) if len(d) else None,
        "outline_max_px": float(d.max()) if len(d) else None,
    }, polys


def parts_view_outline(X, view, silhouette, resolution=128):
    """``view_outline`` of the union of parts (K, 11): (outline polygons in image pixels, the
    part of each polygon, agreement dict; empty without a silhouette). The union's IoU is that
    of the union of the parts' projections; its outline distances are measured at the parts'
    outline points no other part's projection covers (the union's boundary)."""
    X = as_parts(X)
    if len(X) == 1:
        polys, agr = view_outline(X[0], view, silhouette, resolution)
        return polys, [0] * len(polys), agr
    projs = [_project(x, view.camera, view.world_from_camera, resolution) for x in X]
    polys = [p for ps, _ in projs for p in ps]
    part_of = [k for k, (ps, _) in enumerate(projs) for _ in ps]
    if silhouette is None:
        return polys, part_of, {}
    mask = np.logical_or.reduce([m for _, m in projs])
    h, w = mask.shape
    boundary = []
    for k, (ps, _) in enumerate(projs):
        others = np.logical_or.reduce([m for j, (_, m) in enumerate(projs) if j != k])
        for p in ps:
            ix, iy = np.round(p[:, 0]).astype(int), np.round(p[:, 1]).astype(int)
            seen = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
            covered = np.zeros(len(p), bool)
            covered[seen] = others[iy[seen], ix[seen]]
            boundary.append(p[~covered])
    inter, union = int((mask & silhouette).sum()), int((mask | silhouette).sum())
    d = boundary_distances(boundary, silhouette)
    agr = {"iou": inter / union if union else 0.0,
           "outline_mean_px": float(d.mean()) if len(d) else None,
           "outline_p95_px": float(np.percentile(d, 95)) if len(d) else None,
           "outline_max_px": float(d.max()) if len(d) else None}
    return polys, part_of, agr


# --- pictures: one view ------------------------------------------------------------------

@dataclass
class Window:
    """Where a view picture's pixels come from: picture pixel (u, v) below the
    header band has its centre at image point (left + (u + 0.5) / sx,
    top + (v - band + 0.5) / sy), in the image's pixel coordinates (pixel (0, 0)
    centred at 0, so the image spans -0.5 .. W - 0.5)."""

    left: float
    top: float
    sx: float
    sy: float
    width: int     # picture width, pixels
    height: int    # the image part's height (the band is above it)
    band: int      # header band height

    def to_picture(self, points):
        """(M, 2) image pixels -> (M, 2) picture pixels."""
        p = np.asarray(points, float)
        return np.column_stack([self.sx * (p[:, 0] - self.left) - 0.5,
                                self.sy * (p[:, 1] - self.top) - 0.5 + self.band])

    def to_image(self, uv):
        """(M, 2) picture pixels -> (M, 2) image pixels."""
        q = np.asarray(uv, float)
        return np.column_stack([self.left + (q[:, 0] + 0.5) / self.sx, self.top + (q[:, 1] - self.band + 0.5) / self.sy])

    @property
    def crop(self):
        """(left, top, right, bottom) of the window in image coordinates."""
        return (self.left, self.top, self.left + self.width / self.sx, self.top + self.height / self.sy)


@dataclass
class ViewPicture:
    image: np.ndarray          # (band + height, width, 3) uint8 BGR
    window: Window
    colours: dict              # {legend text: BGR}: the colours drawn ("silhouette", "superquadric", overlays)


def view_window(shape, polygons, silhouette=None, width=VIEW_WIDTH, fill=OBJECT_FILL, min_source=MIN_WINDOW_PX):
    """The window of an image of ``shape`` (H, W) a view picture shows: centred on the
    object (the silhouette's pixels and the outline ``polygons``), the object
    spanning ``fill`` of it, at least ``min_source`` image pixels wide (so at most
    width / min_source times enlarged), with the camera's aspect ratio and inside
    the frame; the whole frame when the object needs more than that."""
    H, W = shape[:2]
    height = max(1, int(round(width * H / W)))
    band = _band_height(width)
    pts = [np.concatenate(polygons)] if any(len(p) for p in polygons) else []
    if silhouette is not None and silhouette.any():
        ys, xs = np.nonzero(silhouette)
        pts.append(np.array([[xs.min() - 0.5, ys.min() - 0.5], [xs.max() + 0.5, ys.max() + 0.5]]))
    full = Window(-0.5, -0.5, width / W, height / H, width, height, band)
    if not pts:
        return full
    p = np.concatenate(pts)
    p = np.clip(p, [-0.5 - W, -0.5 - H], [2 * W, 2 * H])
    lo, hi = p.min(axis=0), p.max(axis=0)
    w_src = max((hi[0] - lo[0]) / fill, (hi[1] - lo[1]) / fill * W / H, min_source)
    h_src = w_src * H / W
    if w_src >= W or h_src >= H:
        return full
    c = (lo + hi) / 2
    left = float(np.clip(c[0] - w_src / 2, -0.5, W - 0.5 - w_src))
    top = float(np.clip(c[1] - h_src / 2, -0.5, H - 0.5 - h_src))
    s = width / w_src
    return Window(left, top, s, height / h_src, width, height, band)


def _band_height(width):
    return max(18, int(round(width * 28 / 600)))


def _window_image(image, window, nearest=False):
    """The window's part of ``image``, resampled to (window.height, window.width, 3)."""
    import cv2

    img = image
    if abs(window.left + 0.5) < 1e-9 and abs(window.top + 0.5) < 1e-9 and window.sx < 1 and not nearest:
        return cv2.resize(img, (window.width, window.height), interpolation=cv2.INTER_AREA)
    if window.sx < 1 and not nearest:  # a smaller picture: low-pass first
        img = cv2.GaussianBlur(img, (0, 0), 0.5 / window.sx)
    M = np.array([[window.sx, 0.0, -window.sx * window.left - 0.5],
                  [0.0, window.sy, -window.sy * window.top - 0.5]])
    return cv2.warpAffine(img, M, (window.width, window.height),
                          flags=cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=(128, 128, 128))


def line_width(width):
    """The superquadric outline's width t in picture pixels (the silhouette's band under it is 2 (t + 1) wide)."""
    return max(2, int(round(width / 320)))


def _bgr_to_lab(bgr):
    import cv2

    px = np.asarray(bgr, np.float32).reshape(-1, 1, 3) / 255.0
    return cv2.cvtColor(px, cv2.COLOR_BGR2Lab).reshape(-1, 3)


def _under_line(img, polygons, thickness):
    """(N, 3) the picture's pixels under a line of ``thickness`` along ``polygons``."""
    import cv2

    mask = np.zeros(img.shape[:2], np.uint8)
    pts = [np.round(p * 16).astype(np.int32).reshape(-1, 1, 2) for p in polygons if len(p) >= 2]
    if pts:
        cv2.polylines(mask, pts, True, 255, thickness, lineType=cv2.LINE_8, shift=4)
    return img[mask > 0]


def contrast(colour, pixels):
    """How well ``colour`` (BGR) stands out on ``pixels`` (N, 3) BGR: the 10th
    percentile of the CIE76 colour difference (Lab) to them (100 when there are none)."""
    if not len(pixels):
        return 100.0
    d = np.linalg.norm(_bgr_to_lab(pixels) - _bgr_to_lab(colour)[0], axis=1)
    return float(np.percentile(d, 10))


def _apart(a, b):
    return np.linalg.norm(_bgr_to_lab(a)[0] - _bgr_to_lab(b)[0]) >= MIN_APART


def pick_colours(sq_pixels, sil_pixels):
    """{"superquadric": BGR, "silhouette": BGR} for outlines over ``sq_pixels`` and
    ``sil_pixels`` (lists of (N, 3) BGR arrays, one per picture; an outline must
    stand out in each): of the palette pairs at least MIN_APART apart, those
    where both stand out (``contrast`` >= MIN_CONTRAST in every picture), keeping
    as many of the usual colours (magenta, green) in their roles as may be, then
    the pair whose weaker outline stands out most."""
    def score(colour, pixel_sets):
        return min([contrast(colour, px) for px in pixel_sets if len(px)] or [100.0])

    sq_score = {c: score(c, sq_pixels) for c in PALETTE.values()}
    sil_score = {c: score(c, sil_pixels) for c in PALETTE.values()}

    def key(pair):
        a, b = pair
        passes = (sq_score[a] >= MIN_CONTRAST) + (sil_score[b] >= MIN_CONTRAST)
        usual = (a == SQ_COLOR) + (b == SIL_COLOR)
        return passes, usual, min(sq_score[a], sil_score[b])

    pairs = [(a, b) for a in PALETTE.values() for b in PALETTE.values() if a != b and _apart(a, b)]
    a, b = max(pairs, key=key)
    return {"superquadric": tuple(a), "silhouette": tuple(b)}


def part_colours(count, colours):
    """``count`` BGR colours, one per part: the picked superquadric colour first, then
    ``PART_COLOURS`` in order, leaving out those too near the silhouette's or a repeat."""
    first = tuple(colours["superquadric"])
    sil = colours.get("silhouette")
    rest = [tuple(c) for c in PART_COLOURS if tuple(c) != first and (sil is None or _apart(c, sil))]
    rest = rest or [tuple(c) for c in PART_COLOURS if tuple(c) != first]
    return [first] + [rest[(k - 1) % len(rest)] for k in range(1, count)]


def part_names(doc, count):
    """Legend names of a superquadric.json's parts: "part k" (its label where it has one)."""
    parts = doc.get("parts") or [] if isinstance(doc, dict) else []
    names = []
    for k in range(count):
        label = parts[k].get("label") if k < len(parts) and isinstance(parts[k], dict) else None
        names.append(f"part {k}" + (f" ({label})" if label else ""))
    return names


def _polylines(img, polygons, color, thickness):
    import cv2

    pts = [np.round(p * 16).astype(np.int32).reshape(-1, 1, 2) for p in polygons if len(p) >= 2]
    if pts:
        cv2.polylines(img, pts, True, color, thickness, lineType=cv2.LINE_8, shift=4)


def _header(img, band, items, info=None):
    """The header band: each item (text, BGR colour or None) in turn, a colour's
    item led by a line of that colour; ``info`` right-aligned. Plain text on a dark
    band, so it reads on any picture."""
    import cv2

    width = img.shape[1]
    img[:band] = (40, 40, 40)
    scale = band / 60.0
    thick = 1
    font = cv2.FONT_HERSHEY_SIMPLEX

    def needed(s):
        w = band * 0.3 + sum(cv2.getTextSize(text, font, s, thick)[0][0] + band * 0.6 + (band if c is not None else 0)
                             for text, c in items)
        return w + (cv2.getTextSize(info, font, s, thick)[0][0] + band / 3 if info else 0)

    if needed(scale) > width:  # many items (grasps drawn too): smaller text rather than cut off
        scale = max(0.55 * scale, scale * width / needed(scale))
    (_, th), _ = cv2.getTextSize("Ag", font, scale, thick)
    base = (band + th) // 2
    x = int(round(band * 0.3))
    for text, colour in items:
        if colour is not None:
            seg = int(round(band * 0.8))
            y = band // 2
            cv2.line(img, (x, y), (x + seg, y), colour, max(2, band // 8), cv2.LINE_8)
            x += seg + int(round(band * 0.2))
        cv2.putText(img, text, (x, base), font, scale, (255, 255, 255), thick, cv2.LINE_AA)
        (tw, _), _ = cv2.getTextSize(text, font, scale, thick)
        x += tw + int(round(band * 0.6))
    if info:
        (tw, _), _ = cv2.getTextSize(info, font, scale, thick)
        if width - tw - band // 3 > x:
            cv2.putText(img, info, (width - tw - band // 3, base), font, scale, (220, 220, 220), thick, cv2.LINE_AA)


def _inset(img, frame, window, outlines):
    """A small copy of the whole ``frame`` with the close-up's window marked, in a
    corner of the picture's image part that no outline (``outlines``, picture
    pixels) crosses: a quarter of the width, else a sixth; none if every corner is
    crossed."""
    import cv2

    band, width, height = window.band, window.width, window.height
    H, W = frame.shape[:2]
    pts = np.concatenate(outlines) if outlines else np.zeros((0, 2))
    m = 6
    for iw in (width // 4, width // 6):
        ih = max(1, int(round(iw * H / W)))
        if iw < 32 or ih > height // 2:
            continue
        for x0, y0 in ((width - iw - m, band + height - ih - m), (m, band + height - ih - m),
                       (width - iw - m, band + m), (m, band + m)):
            inside = (pts[:, 0] > x0 - m) & (pts[:, 0] < x0 + iw + m) & (pts[:, 1] > y0 - m) & (pts[:, 1] < y0 + ih + m)
            if not inside.any():
                small = cv2.resize(frame, (iw, ih), interpolation=cv2.INTER_AREA)
                s = iw / W
                l, t, r, b = window.crop
                cv2.rectangle(small, (int(round((l + 0.5) * s)), int(round((t + 0.5) * s))),
                              (int(round((r + 0.5) * s)) - 1, int(round((b + 0.5) * s)) - 1), (255, 255, 255), 1)
                img[y0:y0 + ih, x0:x0 + iw] = small
                cv2.rectangle(img, (x0 - 1, y0 - 1), (x0 + iw, y0 + ih), (230, 230, 230), 1)
                return


@dataclass
class ViewScene:
    """A view picture before its lines: the close-up, the outlines in picture pixels."""

    frame: np.ndarray          # (H, W, 3) BGR: the whole image (or the silhouette on grey)
    picture: np.ndarray        # (band + height, width, 3) BGR: the close-up under a blank band
    window: Window
    sq: list                   # superquadric outline polygons, picture pixels
    sil: list                  # silhouette outline polygons (through its boundary pixels' centres), picture pixels
    mask: np.ndarray | None    # (height, width) bool: the silhouette resampled to the picture's image part
    sq_part: list | None = None    # several parts: the part of each ``sq`` polygon
    part_names: list | None = None  # several parts: their legend names

    def under_lines(self):
        """{"superquadric": (N, 3), "silhouette": (N, 3)}: the pixels each outline covers."""
        t = line_width(self.window.width)
        out = {"superquadric": _under_line(self.picture, self.sq, t + 4)}
        if self.mask is not None:
            out["silhouette"] = self.picture[self.window.band:][_edge_band(self.mask, t + 3)]  # a little wider than drawn
        return out


def _edge_band(mask, radius):
    """(H, W) bool: the pixels within ``radius`` of the boundary of ``mask`` on either
    side, a line 2 x radius wide centred on the boundary itself (midway between
    object and background pixels, where the superquadric's outline of a perfect
    fit runs; not through the boundary pixels' centres, half a pixel inside)."""
    import cv2

    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    m = mask.astype(np.uint8)
    return (cv2.dilate(m, k) > 0) & ~(cv2.erode(m, k, borderType=cv2.BORDER_REPLICATE) > 0)


def view_scene(image, silhouette, sq_polygons, width=VIEW_WIDTH, sq_part=None, part_names=None):
    """The close-up of a view (``view_window``) and its outlines, ready to draw.
    ``image`` (H, W, 3) BGR or None (then the silhouette on grey); ``silhouette``
    (H, W) bool or None; ``sq_polygons`` [(M, 2)] in image pixels; for several parts
    ``sq_part`` the part of each polygon and ``part_names`` the parts' legend names."""
    shape = image.shape if image is not None else silhouette.shape
    sil_polys = _mask_outlines(silhouette) if silhouette is not None else []
    window = view_window(shape, list(sq_polygons) + sil_polys, silhouette, width)
    grey = image is None
    if grey:
        image = np.full(silhouette.shape + (3,), 90, np.uint8)
        image[silhouette] = (170, 170, 170)
    frame = np.ascontiguousarray(image if image.ndim == 3 else np.repeat(image[:, :, None], 3, axis=2))
    pic = np.zeros((window.band + window.height, window.width, 3), np.uint8)
    pic[window.band:] = _window_image(frame, window, nearest=grey)
    mask = None
    if silhouette is not None:
        mask = _window_image(np.repeat(silhouette[:, :, None].astype(np.uint8), 3, axis=2), window, nearest=True)[:, :, 0] > 0
    several = part_names is not None and len(part_names) > 1
    return ViewScene(frame, pic, window, [window.to_picture(p) for p in sq_polygons],
                     [window.to_picture(p) for p in sil_polys], mask,
                     list(sq_part) if several else None, list(part_names) if several else None)


def outline_colours(scenes):
    """{"superquadric": BGR, "silhouette": BGR}: one pair for all the views of a run
    (the same colours in every picture), magenta and green unless they do not
    stand out on the pixels their outlines cover in every view (``pick_colours``)."""
    under = [s.under_lines() for s in scenes]
    return pick_colours([u["superquadric"] for u in under], [u["silhouette"] for u in under if "silhouette" in u])


def draw_view(scene, label=None, info=None, colours=None, overlays=()):
    """A view's picture (a ViewPicture) from a ``view_scene``: the silhouette's
    outline and, over it, the superquadric's, in ``colours`` (default:
    ``outline_colours`` of this view alone), lines scaled to the picture
    (``line_width`` t; the silhouette's a band 2 (t + 1) pixels wide centred on its
    boundary, the superquadric's line over it, so both show where they agree),
    a header band naming the view and the colours with ``info`` on the right, and,
    for a close-up, an inset of the whole frame marking where it is.
    ``overlays``: more (polygons in image pixels, BGR colour, legend text) drawn
    on top, the hook for other drawings (grasps).
    """
    colours = dict(colours or outline_colours([scene]))
    pic, window = scene.picture.copy(), scene.window
    t = line_width(window.width)
    if scene.mask is not None:
        pic[window.band:][_edge_band(scene.mask, t + 1)] = colours["silhouette"]
    items = [(label, None)] if label else []
    items += [("silhouette", colours["silhouette"])] if scene.mask is not None else []
    if scene.part_names:  # several parts: each in its own colour
        pcs = part_colours(len(scene.part_names), colours)
        for poly, k in zip(scene.sq, scene.sq_part):
            _polylines(pic, [poly], pcs[k], t)
        items += list(zip(scene.part_names, pcs))
    else:
        _polylines(pic, scene.sq, colours["superquadric"], t)
        items += [("superquadric", colours["superquadric"])]
    for polys, colour, text in overlays:
        _polylines(pic, [window.to_picture(p) for p in polys], colour, t)
        items.append((text, tuple(colour)))
    if window.sx > 1.2 * window.width / scene.frame.shape[1]:  # a close-up: show where it is
        _inset(pic, scene.frame, window, scene.sq + scene.sil + [window.to_picture(p) for ps, _, _ in overlays for p in ps])
    _header(pic, window.band, items, info)
    return ViewPicture(pic, window, {text: c for text, c in items if c is not None})


# --- pictures: the cloud, histograms, thumbnails -----------------------------------------

def _ortho_outline(x, axes, resolution=96):
    """Outline (M, 2) of the superquadric projected orthographically on world ``axes``."""
    from scipy.spatial import ConvexHull

    V, _ = sq.mesh(x, resolution=resolution)
    P = V[:, axes]
    hull = P[ConvexHull(P).vertices]
    return np.vstack([hull, hull[:1]])


def _hex(bgr):
    return "#%02x%02x%02x" % (bgr[2], bgr[1], bgr[0])


def cloud_figure_png(points, x, units="m", truth_x=None, seed=0, paint=None, part_names=None):
    """PNG bytes: the cloud and the superquadric in three orthographic views.

    ``x`` (11,) or several parts (K, 11): then each part's outline in its own colour
    (``part_colours``), named by ``part_names`` in the legend.

    The figure is CLOUD_FIGSIZE at CLOUD_DPI (1200 x 420 pixels). A cloud of more
    than MAX_CLOUD_POINTS is subsampled (seeded) for drawing.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    pts = np.asarray(points, float)
    if len(pts) > MAX_CLOUD_POINTS:
        pts = pts[np.random.default_rng(seed).choice(len(pts), MAX_CLOUD_POINTS, replace=False)]
    fig = Figure(figsize=CLOUD_FIGSIZE, dpi=CLOUD_DPI)
    FigureCanvasAgg(fig)
    X = as_parts(x)
    several = len(X) > 1
    if several:
        pcs = [_hex(c) for c in part_colours(len(X), {"superquadric": SQ_COLOR, "silhouette": SIL_COLOR})]
        names = part_names or [f"part {k}" for k in range(len(X))]
    else:
        x = X[0]
    axis_names = "xyz"
    for k, axes in enumerate(((0, 1), (0, 2), (1, 2))):
        ax = fig.add_subplot(1, 3, k + 1)
        ax.scatter(pts[:, axes[0]], pts[:, axes[1]], s=1.5, c="#1f77b4", alpha=0.5, linewidths=0, label="cloud")
        if several:
            for xk, ck, nk in zip(X, pcs, names):
                o = _ortho_outline(xk, list(axes))
                ax.plot(o[:, 0], o[:, 1], color=ck, lw=1.5, label=nk)
                ax.plot([xk[8 + axes[0]]], [xk[8 + axes[1]]], "+", color=ck, ms=8)
        else:
            o = _ortho_outline(x, list(axes))
            ax.plot(o[:, 0], o[:, 1], color="#d6009f", lw=1.5, label="superquadric")
        if truth_x is not None:
            t = _ortho_outline(truth_x, list(axes))
            ax.plot(t[:, 0], t[:, 1], color="#2ca02c", lw=1.0, ls="--", label="truth")
        if not several:
            ax.plot([x[8 + axes[0]]], [x[8 + axes[1]]], "+", color="#d6009f", ms=8)
        if paint is not None:  # extra drawing (the grasps: stages.grasp_drawing)
            paint(ax, axes)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel(f"{axis_names[axes[0]]} ({units})")
        ax.set_ylabel(f"{axis_names[axes[1]]} ({units})")
        ax.set_title(f"{axis_names[axes[0]]}-{axis_names[axes[1]]}")
        ax.grid(True, lw=0.3)
        if k == 0:
            ax.legend(loc="upper right", fontsize=7, markerscale=4)
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.13, top=0.92, wspace=0.3)
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=CLOUD_DPI)
    return buf.getvalue()


HIST_PANEL = (3.6, 2.7)   # inches per histogram; three to a row, at CLOUD_DPI 1080 pixels wide


def histograms_figure(columns, title="error metrics"):
    """A matplotlib Figure with one histogram per metric (``columns`` {name: numbers}),
    three to a row. Few ticks (at most four, labels turned 30 degrees), whole
    counts on the y axis and the median in each title, so no labels collide."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator, ScalarFormatter

    names = [n for n, v in columns.items() if len(v)]
    ncol = min(3, max(1, len(names)))
    nrow = max(1, math.ceil(len(names) / ncol))
    fig = Figure(figsize=(HIST_PANEL[0] * ncol, HIST_PANEL[1] * nrow + 0.4), dpi=CLOUD_DPI)
    FigureCanvasAgg(fig)
    for k, name in enumerate(names):
        ax = fig.add_subplot(nrow, ncol, k + 1)
        v = np.asarray(columns[name], float)
        ax.hist(v, bins=min(30, max(5, int(math.sqrt(len(v))) + 1)), color="#4c72b0", edgecolor="white")
        med = float(np.median(v))
        ax.axvline(med, color="#d6009f", lw=1.2)
        ax.set_title(f"{name}\nmedian {med:.4g} (n = {len(v)})", fontsize=9)
        ax.set_ylabel("datasets", fontsize=8)
        ax.xaxis.set_major_locator(MaxNLocator(nbins=4, min_n_ticks=2))
        fmt = ScalarFormatter(useOffset=False)
        fmt.set_powerlimits((-3, 4))
        ax.xaxis.set_major_formatter(fmt)
        ax.yaxis.set_major_locator(MaxNLocator(integer=True, nbins=4))
        ax.tick_params(labelsize=8)
        for lab in ax.get_xticklabels():
            lab.set_rotation(30)
            lab.set_horizontalalignment("right")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95), h_pad=1.0, w_pad=1.5)
    return fig


def histograms_png(columns, title="error metrics"):
    """PNG bytes of ``histograms_figure``."""
    import io

    buf = io.BytesIO()
    histograms_figure(columns, title).savefig(buf, format="png", dpi=CLOUD_DPI)
    return buf.getvalue()


def thumbnail(scene_image, silhouette, sq_polygons, colours, width=THUMB_WIDTH, sq_part=None, part_names=None):
    """(h, width, 3) BGR: a view's close-up drawn at thumbnail size (the outlines at
    that size's line width, so they stay crisp), without band or inset; several parts
    (``sq_part``, ``part_names`` as ``view_scene`` takes them) each in its colour."""
    scene = view_scene(scene_image, silhouette, sq_polygons, width, sq_part, part_names)
    pic = scene.picture[scene.window.band:].copy()
    t = line_width(width)
    if scene.mask is not None:
        pic[_edge_band(scene.mask, t + 1)] = colours["silhouette"]
    polys = [p - np.array([0.0, scene.window.band]) for p in scene.sq]
    if scene.part_names:
        pcs = part_colours(len(scene.part_names), colours)
        for poly, k in zip(polys, scene.sq_part):
            _polylines(pic, [poly], pcs[k], t)
    else:
        _polylines(pic, polys, colours["superquadric"], t)
    return pic


# --- finding a run's inputs ---------------------------------------------------------------

@dataclass
class RunInputs:
    run_dir: Path
    superquadric: Path
    cloud: Path | None
    views: Path | None
    truth: Path | None
    evaluation: Path | None
    notes: list = field(default_factory=list)


def _find_truth(run_dir, sq_path, views, notes):
    """The run's truth: RUN_DIR/truth.json; superquadric.json's ``fit.truth`` or the
    truth of its ``fit.views`` (``stages.evaluate.find_truth``); the truth of the
    views found (the one they name, or truth.json beside them); RUN_DIR/run.json's
    ``truth`` (batch). A truth that is named but missing is a note."""
    from stages.evaluate import find_truth
    from stages.formats.viewset import truth_reference

    candidates = [run_dir / "truth.json", find_truth(sq_path), truth_reference(views) if views else None]
    run_json = run_dir / "run.json"
    if run_json.is_file():
        rd = load_json(run_json)
        if isinstance(rd, dict) and isinstance(rd.get("truth"), str):
            candidates.append(resolve(run_json, rd["truth"]))
    candidates = [Path(c) for c in candidates if c is not None]
    found = next((c for c in candidates if c.is_file()), None)
    missing = [c for c in candidates[1:] if not c.is_file()]
    if found is None and missing:
        notes.append(f"{missing[0]}: the truth the run names is missing: the evaluation is left out")
    return found


def find_run_inputs(run_dir, views=None, truth=None):
    """Locate a run's files. ``views`` / ``truth`` override; otherwise views come
    from superquadric.json's ``fit.views`` (relative to it: the views the fit used,
    the segmented copy when reconstruct segmented), RUN_DIR/views.json or
    RUN_DIR/run.json's ``views``; the truth as ``_find_truth`` says."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ShapesilError(f"{run_dir}: no such folder (expected a run folder with superquadric.json)")
    sq_path = run_dir / "superquadric.json"
    if not sq_path.is_file():
        raise ShapesilError(f"{run_dir}: has no superquadric.json (is it a `shapesil reconstruct` output folder?)")
    notes = []
    cloud = run_dir / "cloud.ply"
    if not cloud.is_file():
        notes.append("no cloud.ply in the run folder: the cloud picture is left out")
        cloud = None
    if views is not None:
        views = Path(views)
    else:
        doc = load_json(sq_path)
        ref = (doc.get("fit") or {}).get("views") if isinstance(doc, dict) else None
        candidates = []
        if isinstance(ref, str):
            candidates.append(resolve(sq_path, ref))
        candidates.append(run_dir / "views.json")
        run_json = run_dir / "run.json"
        if run_json.is_file():
            rd = load_json(run_json)
            if isinstance(rd, dict) and isinstance(rd.get("views"), str):
                candidates.append(resolve(run_json, rd["views"]))
        views = next((c for c in candidates if Path(c).is_file()), None)
        if views is None:
            notes.append("views not found (give --views): the per-view pictures are left out")
    if truth is not None:
        truth = Path(truth)
    else:
        truth = _find_truth(run_dir, sq_path, views, notes)
    evaluation = run_dir / "evaluation.json"
    return RunInputs(run_dir, sq_path, cloud, views, truth, evaluation if evaluation.is_file() else None, notes)


def evaluation_for(inputs):
    """The evaluation dict: RUN_DIR/evaluation.json, else stages.evaluate on the truth."""
    if inputs.evaluation is not None:
        return read_json(inputs.evaluation, "evaluation")
    if inputs.truth is None:
        return None
    try:
        from stages.evaluate import run_evaluate
    except ImportError:
        inputs.notes.append("stages.evaluate is not available: evaluation left out")
        return None
    return run_evaluate(inputs.superquadric, inputs.truth)


def truth_params(truth_path):
    """(equivalent superquadric (11,) or None for a mesh or union, the truth's volume)."""
    from stages.formats.solid_file import read_truth

    solid, doc = read_truth(truth_path)
    return solid.equivalent_superquadric(), float(solid.volume)


# --- HTML -------------------------------------------------------------------------------------

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:1.5em;color:#222;max-width:1400px}
h1{font-size:1.4em;margin-bottom:.2em} h2{font-size:1.1em;margin-top:1.4em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;font-size:.85em;margin:.4em 0}
th,td{border:1px solid #ddd;padding:.25em .5em;text-align:right;vertical-align:top}
th{background:#f4f4f4;text-align:center} td.l,th.l{text-align:left}
tr.failed td{background:#fde8e8} tr.worst td{background:#fff6dc} .muted{color:#777}
.err{color:#b00020;white-space:pre-wrap;text-align:left}
td code{white-space:normal;overflow-wrap:anywhere}
img{max-width:100%;height:auto;border:1px solid #ccc}
.views{display:flex;flex-wrap:wrap;gap:14px} .views figure{margin:0;max-width:100%}
.views figcaption{font-size:.85em;color:#555}
.warnbox{background:#fff6dc;border:1px solid #e0b000;border-radius:4px;padding:.4em 1em;margin:.8em 0}
.warnbox ul{margin:.3em 0} ul.notes{margin:.3em 0}
.conf{display:inline-block;padding:.15em .6em;border-radius:4px;font-size:1.25em;color:#fff}
.conf.good{background:#2e7d32} .conf.fair{background:#a65f00} .conf.poor{background:#b00020}
.meaning{max-width:60em}
.scroll{overflow-x:auto;max-width:100%} img.thumb{max-width:none;display:block}
th.sortable{cursor:pointer} th.sortable:after{content:" \\2195";color:#999}
code{font-size:.9em}
"""

_SORT_JS = """
document.querySelectorAll('table.sortable').forEach(function(table){
  table.querySelectorAll('th').forEach(function(th, col){
    th.classList.add('sortable');
    th.addEventListener('click', function(){
      var body = table.tBodies[0], rows = Array.from(body.rows);
      var asc = th.dataset.dir !== 'asc'; th.dataset.dir = asc ? 'asc' : 'desc';
      rows.sort(function(a, b){
        var x = a.cells[col].dataset.v !== undefined ? a.cells[col].dataset.v : a.cells[col].textContent;
        var y = b.cells[col].dataset.v !== undefined ? b.cells[col].dataset.v : b.cells[col].textContent;
        var nx = parseFloat(x), ny = parseFloat(y);
        var r = (!isNaN(nx) && !isNaN(ny)) ? nx - ny : String(x).localeCompare(String(y));
        return asc ? r : -r;
      });
      rows.forEach(function(r){ body.appendChild(r); });
    });
  });
});
"""


def _e(v):
    return html.escape(str(v), quote=True)


def _fmt(v, digits=6):
    if v is None:
        return '<span class="muted">–</span>'
    if isinstance(v, bool):
        return _e(v)
    if isinstance(v, (int, np.integer)):
        return _e(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if not math.isfinite(v):
            return _e(v)
        return _e(f"{v:.{digits}g}")
    if isinstance(v, (dict, list)):
        return f"<code>{_e(json.dumps(v, separators=(', ', ': ')))}</code>"
    return _e(v)


def _page(title, body):
    return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{_e(title)}</title><style>{_CSS}</style></head>\n<body>\n{body}\n"
            f"<script>{_SORT_JS}</script>\n</body></html>\n")


def _kv_table(rows):
    out = ["<table>"]
    for k, v in rows:
        out.append(f'<tr><th class="l">{_e(k)}</th><td class="l">{_fmt(v)}</td></tr>')
    out.append("</table>")
    return "\n".join(out)


def _flatten(d, prefix=""):
    rows = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v and len(json.dumps(v)) > 120:
            rows.extend(_flatten(v, key + "."))
        else:
            rows.append((key, v))
    return rows


def _warnings_html(warnings, notes):
    out = []
    if warnings:
        out.append(f'<div class="warnbox"><b>Warnings ({len(warnings)})</b><ul>'
                   + "".join(f"<li>{_e(w)}</li>" for w in warnings) + "</ul></div>")
    if notes:
        out.append('<ul class="notes">' + "".join(f'<li class="muted">report: {_e(n)}</li>' for n in notes) + "</ul>")
    return "\n".join(out)


def _confidence_class(c):
    return "good" if c >= 0.8 else ("fair" if c >= 0.5 else "poor")


def confidence_inputs(quality):
    """What the confidence is computed from (stages.confidence: a logistic model of these, times a
    factor for the position error the cameras leave), as one line for a page."""
    f = quality.get("features") or {}
    parts = [("worst view recall", f.get("worst_recall")), ("second-worst view IoU", f.get("second_worst_view_iou")),
             ("largest camera correction / its prior", f.get("camera_correction_ratio")),
             ("views", f.get("views")), ("view coverage", f.get("view_coverage")),
             ("position spread", f.get("position_spread"))]
    shown = ", ".join(f"{k} {_fmt(v)}" for k, v in parts if v is not None)
    return ("from a logistic model (fitted on the confidence suite) of " + shown) if shown else \
        "its inputs are not recorded in this file"


def _quality_html(quality, warnings, view_rows):
    """The quality block: confidence with its meaning and parts, per-view IoU and
    the outline's distance to each silhouette, the worst view marked."""
    body = ["<h2>Quality</h2>"]
    agr = {name: a for name, a, _, _ in view_rows}
    if quality:
        c = float(quality.get("confidence", 0.0))
        body.append(f'<p><span class="conf {_confidence_class(c)}">confidence {c:.2f}</span> '
                    "= the estimated probability that the volumetric IoU with the true object is 0.9 or more"
                    + ("" if warnings else ' &nbsp; <span class="muted">no warnings</span>') + "</p>")
        body.append(f'<p class="meaning"><b>What it means:</b> {_e(quality.get("meaning") or "")}. '
                    f'<span class="muted">{_e(confidence_inputs(quality))}; below 0.5 reconstruct '
                    "warns.</span></p>")
        ious = quality.get("view_iou") or {}
    else:
        body.append('<p class="muted">superquadric.json has no quality block (a fit without --views, or '
                    "reconstruct --no-quality): the IoU below is the report's own.</p>")
        ious = {}
    names = list(ious) + [n for n in agr if n not in ious]
    if not names:
        return "\n".join(body)
    worst = quality.get("worst_view") if quality else None
    body.append('<table><tr><th class="l">view</th><th>IoU</th><th>outline to silhouette, mean px</th>'
                "<th>95% px</th><th>max px</th></tr>")
    for n in names:
        a = agr.get(n, {})
        iou = ious.get(n, a.get("iou"))
        mark = ' <span class="muted">(worst)</span>' if n == worst else ""
        body.append(f'<tr class="{"worst" if n == worst else ""}"><td class="l">{_e(n)}{mark}</td><td>{_fmt(iou, 4)}</td>'
                    + "".join(f"<td>{_fmt(a.get(k), 3)}</td>" for k in ("outline_mean_px", "outline_p95_px", "outline_max_px"))
                    + "</tr>")
    body.append('</table><p class="muted">IoU: the superquadric\'s projected outline against the silhouette '
                + ("(the quality block reconstruct wrote)" if ious else "(measured by the report)")
                + "; distances from the drawn outline to the silhouette's boundary, in image pixels.</p>")
    return "\n".join(body)


def _corrected_view(view, fit):
    """``view`` seen from the camera the refinement corrected it to (as the quality block judged it)."""
    import dataclasses

    corr = (((fit or {}).get("refine") or {}).get("camera_corrections") or {}).get(view.name) or {}
    T = corr.get("world_from_camera")
    if T is None:
        return view
    return dataclasses.replace(view, world_from_camera=np.asarray(T, float))


def _views_html(view_rows):
    out = ['<h2>Views</h2><p class="muted">Close-ups of the object (the inset shows where in the frame); '
           "the silhouette's outline under the superquadric's, colours as each picture's legend says "
           "(green and magenta unless the scene is too much like them).</p><div class=\"views\">"]
    for name, agr, png, _ in view_rows:
        cap = f"{_e(name)}" + (f": IoU {agr['iou']:.4f}, outline {agr['outline_mean_px']:.2f} px mean"
                               if agr.get("iou") is not None and agr.get("outline_mean_px") is not None else "")
        out.append(f'<figure><a href="{_e(png)}"><img src="{_e(png)}" alt="{_e(name)}"></a>'
                   f"<figcaption>{cap}</figcaption></figure>")
    out.append("</div>")
    return "".join(out)


def _parts_parameters_html(X, names, union_volume, truth_volume):
    """Several parts: each part's fitted parameters in a column, the union's volume (and the truth's)."""
    head = ["parameter"] + list(names)
    body = ["<h2>Parameters</h2><table><tr>" + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr>"]
    for i, name in enumerate(sq.PARAM_NAMES):
        body.append(f'<tr><th class="l">{name}</th>' + "".join(f"<td>{_fmt(x[i])}</td>" for x in X) + "</tr>")
    body.append('<tr><th class="l">volume</th>' + "".join(f"<td>{_fmt(sq.volume_of(x))}</td>" for x in X) + "</tr>")
    body.append("</table>")
    body.append(_kv_table([("volume of the union", union_volume)]
                          + ([("volume of the truth", truth_volume)] if truth_volume is not None else [])))
    body.append(f'<p class="muted">The object as the union of {len(X)} superquadric parts; parameter errors '
                "against the truth are per matched part in the evaluation (n/a for the union as a whole).</p>")
    return "\n".join(body)


def _parameters_html(x, truth_x, truth_volume):
    """Fitted parameters beside the truth written in the fit's form, and the difference."""
    p = sq.vector_to_params(x)
    head = ["parameter", "fitted"] + (["truth (in the fit's form)", "difference"] if truth_x is not None else [])
    body = ["<h2>Parameters</h2><table><tr>" + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr>"]
    for i, name in enumerate(sq.PARAM_NAMES):
        cells = [f'<th class="l">{name}</th>', f"<td>{_fmt(p[name])}</td>"]
        if truth_x is not None:
            d = x[i] - truth_x[i]
            if 5 <= i < 8:
                d = (d + math.pi) % (2 * math.pi) - math.pi
            cells += [f"<td>{_fmt(truth_x[i])}</td>", f"<td>{_fmt(d)}</td>"]
        body.append("<tr>" + "".join(cells) + "</tr>")
    body.append(f'<tr><th class="l">volume</th><td>{_fmt(sq.volume_of(x))}</td>'
                + (f"<td>{_fmt(truth_volume)}</td><td>{_fmt(sq.volume_of(x) - truth_volume)}</td>"
                   if truth_x is not None else "") + "</tr></table>")
    if truth_x is not None:
        body.append('<p class="muted">The truth is its equivalent superquadric in the fitted result\'s form: of its '
                    "equal parameterisations (axes renamed or flipped, turned about a round axis) the one nearest the "
                    "fit, angles as the fit reports them, so a correct result reads equal to it. A box's exponents are "
                    "0 (sharp edges; a fit is bounded below).</p>")
    return "\n".join(body)


EVALUATION_HEADLINE = (("iou", "volumetric IoU"), ("volume_fraction", "volume fraction v_f"),
                       ("centre_error", "centre error"), ("centre_error_relative", "centre error / largest half-size"))


def _evaluation_html(evaluation):
    """The evaluation's headline figures (with the rotation error and what it is
    modulo), then every value it holds, folded."""
    params = evaluation.get("parameters") or {}
    rows = [(label, evaluation.get(k)) for k, label in EVALUATION_HEADLINE]
    if evaluation.get("parts", 1) != 1 or evaluation.get("truth_parts", 1) != 1:
        rows.append(("parts (found, in the truth)", f"{evaluation.get('parts')}, {evaluation.get('truth_parts')}"))
        rows.append(("parameter errors", evaluation.get("parameters_note")))
    if params:
        rows.append(("rotation error, degrees", params.get("rotation_error_deg")))
        rows.append(("rotation error is", params.get("rotation_symmetry", "modulo the axis sign flips")))
    return ("<h2>Evaluation against the truth</h2>" + _kv_table(rows)
            + "<details><summary>every value</summary>"
            + _kv_table(_flatten({k: v for k, v in evaluation.items() if k != "format"})) + "</details>")


def run_page_html(title, x, units, fit, quality, truth_x, truth_volume, evaluation, view_rows, cloud_png, notes,
                  sources, extra_html="", view3d_html="", part_labels=None):
    """The run's page. ``view_rows``: (view name, agreement dict, PNG path, colours); ``extra_html``
    a section of other drawings (the grasps); ``view3d_html`` the 3D view, after the quality block.
    ``x`` (11,) or several parts (K, 11), named by ``part_labels``."""
    warnings = list(fit.get("warnings") or []) if fit else []
    body = [f"<h1>{_e(title)}</h1>", f'<p class="muted">units: {_e(units)}; angles in radians; '
            f"world_from_sq = Rz(phi) Ry(theta) Rz(psi), centre (px, py, pz)</p>"]
    body.append(_warnings_html(warnings, notes))
    body.append(_quality_html(quality, warnings, view_rows))
    body.append(view3d_html)
    if view_rows:
        body.append(_views_html(view_rows))
    X = as_parts(x)
    if len(X) > 1:
        body.append(_parts_parameters_html(X, part_labels or [f"part {k}" for k in range(len(X))],
                                           sq.union_volume(X), truth_volume))
    else:
        body.append(_parameters_html(X[0], truth_x, truth_volume))
    if evaluation:
        body.append(_evaluation_html(evaluation))
    if cloud_png:
        body.append(f'<h2>Point cloud and superquadric</h2><img src="{_e(cloud_png)}" alt="point cloud">')
    body.append(extra_html)
    if fit:
        body.append("<h2>Fit diagnostics</h2>")
        body.append(_kv_table(_flatten(fit)))
    body.append("<h2>Sources</h2>" + _kv_table(sources))
    return _page(title, "\n".join(b for b in body if b))


# --- one run ---------------------------------------------------------------------------------

def view_outline(x, view, silhouette, resolution=128):
    """(superquadric outline polygons in image pixels, agreement dict; empty without
    a silhouette). Raises ShapesilError when the superquadric is not in front of
    the camera."""
    if silhouette is not None:
        agr, polys = view_agreement(x, view, silhouette, resolution)
        return polys, agr
    return projected_outline(x, view.camera, view.world_from_camera, resolution), {}


def build_run_report(inputs, out_dir, title=None, resolution=128, view3d_assets=None):
    """Write a run's pictures and index.html into ``out_dir`` (an existing folder); the 3D
    view's scripts into ``view3d_assets`` (default ``out_dir/view3d``) unless they are there.

    Returns a dict: files written, per-view agreement, each view's picture window
    and colours ("pictures"), the evaluation, and the first view's thumbnail
    (``thumbnail``) under "overlay".
    """
    from stages.evaluate import truth_in_form_of
    from stages.formats.viewset import read_views

    out_dir = Path(out_dir)
    X, doc = read_superquadric_parts(inputs.superquadric)
    x = X[0] if len(X) == 1 else X
    names = part_names(doc, len(X)) if len(X) > 1 else None
    units = doc.get("units", "m")
    fit = doc.get("fit") or {}
    truth_eq, truth_volume = truth_params(inputs.truth) if inputs.truth is not None else (None, None)
    truth_x = truth_in_form_of(x, truth_eq) if truth_eq is not None and len(X) == 1 else None
    evaluation = evaluation_for(inputs)
    grasps = grasp_drawing.grasps_for_run(inputs.run_dir, inputs.notes)  # RUN_DIR/grasps.json, if any
    files, view_rows, pictures = [], [], {}
    overlay = None
    if inputs.views is not None:
        viewset = read_views(inputs.views)
        drawn = []
        for v in viewset.views:
            sil = v.load_silhouette() if v.silhouette is not None else None
            img = v.load_image() if v.image is not None else None
            if sil is None and img is None:
                inputs.notes.append(f"view {v.name!r} has neither image nor silhouette: left out")
                continue
            judged = _corrected_view(v, fit)  # the camera the quality block judged the view from
            try:
                if len(X) > 1:  # the quality block judged a union from the given poses (no corrections)
                    judged = v
                polys, part_of, agr = parts_view_outline(X, judged, sil, resolution)
                q_iou = ((doc.get("quality") or {}).get("view_iou") or {}).get(v.name)
                if q_iou is not None:  # one IoU per view: the number the confidence was computed from
                    agr = {**agr, "iou": float(q_iou)}
            except ShapesilError as exc:
                inputs.notes.append(f"view {v.name!r}: {exc}")
                continue
            drawn.append((v, view_scene(img, sil, polys, sq_part=part_of, part_names=names), agr,
                          (img, sil, polys, part_of)))
        colours = outline_colours([scene for _, scene, _, _ in drawn]) if drawn else None
        for v, scene, agr, inputs_of_view in drawn:
            info = f"IoU {agr['iou']:.4f}" if agr.get("iou") is not None else None
            pic = draw_view(scene, v.name, info, colours,
                            grasp_drawing.view_overlays(grasps, v.camera, v.world_from_camera))
            name = f"views/{_safe(v.name)}.png"
            (out_dir / "views").mkdir(exist_ok=True)
            (out_dir / name).write_bytes(encode_png(pic.image))
            files.append(out_dir / name)
            view_rows.append((v.name, agr, name, pic.colours))
            pictures[v.name] = {"window": pic.window, "colours": pic.colours}
            if overlay is None:
                img_, sil_, polys_, part_of_ = inputs_of_view
                overlay = thumbnail(img_, sil_, polys_, colours, sq_part=part_of_, part_names=names)
    cloud_png = None
    if inputs.cloud is not None:
        pts, _ = read_ply(inputs.cloud)
        (out_dir / "cloud.png").write_bytes(cloud_figure_png(pts, x, units, truth_eq,
                                                             paint=grasp_drawing.axes_painter(grasps),
                                                             part_names=names))
        files.append(out_dir / "cloud.png")
        cloud_png = "cloud.png"
    view3d_html, view3d_files = report_view3d.build_panel(inputs, out_dir, grasps, view3d_assets)
    files += view3d_files
    sources = [("superquadric", str(inputs.superquadric.resolve())),
               ("cloud", str(inputs.cloud.resolve()) if inputs.cloud else None),
               ("views", str(Path(inputs.views).resolve()) if inputs.views else None),
               ("truth", str(Path(inputs.truth).resolve()) if inputs.truth else None)]
    page = run_page_html(title or inputs.run_dir.resolve().name, x, units, fit, doc.get("quality"), truth_x,
                         truth_volume, evaluation, view_rows, cloud_png, inputs.notes, sources,
                         grasp_drawing.html_section(grasps), view3d_html, names)
    (out_dir / "index.html").write_text(page, encoding="utf-8")
    files.append(out_dir / "index.html")
    return {"files": files, "views": {n: a for n, a, _, _ in view_rows}, "pictures": pictures,
            "evaluation": evaluation, "overlay": overlay, "notes": list(inputs.notes)}


def _safe(name):
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in str(name))


# --- a batch ---------------------------------------------------------------------------------

METRIC_COLUMNS = ("iou", "volume_fraction", "centre_error_relative", "centre_error", "rotation_error_deg")


def run_quality(run_dir):
    """(confidence or None, warnings list) from a run folder's superquadric.json."""
    try:
        doc = load_json(Path(run_dir) / "superquadric.json")
    except ShapesilError:
        return None, []
    if not isinstance(doc, dict):
        return None, []
    quality = doc.get("quality") if isinstance(doc.get("quality"), dict) else {}
    fit = doc.get("fit") if isinstance(doc.get("fit"), dict) else {}
    c = quality.get("confidence")
    return (float(c) if isinstance(c, (int, float)) else None), [str(w) for w in (fit.get("warnings") or [])]


def batch_index_html(summary, entries, hist_png, title):
    counts = summary.get("counts", {})
    body = [f"<h1>{_e(title)}</h1>"]
    body.append("<p>" + ", ".join(f"{_e(k)}: <b>{_e(v)}</b>" for k, v in counts.items()) + "</p>")
    agg = summary.get("aggregate") or {}
    if agg:
        found = {s for v in agg.values() if isinstance(v, dict) for s in v}
        stats = [s for s in ("n", "median", "mean", "p90", "min", "max") if s in found] + sorted(
            found - {"n", "median", "mean", "p90", "min", "max"})
        body.append("<h2>Aggregate statistics</h2><table><tr><th class=\"l\">metric</th>"
                    + "".join(f"<th>{_e(s)}</th>" for s in stats) + "</tr>")
        for k, v in agg.items():
            if isinstance(v, dict):
                body.append(f'<tr><td class="l">{_e(k)}</td>' + "".join(f"<td>{_fmt(v.get(s))}</td>" for s in stats) + "</tr>")
        body.append("</table>")
    if hist_png:
        body.append(f'<h2>Error metrics</h2><img src="{_e(hist_png)}" alt="histograms">')
    metrics = [m for m in METRIC_COLUMNS if any((e["row"].get("evaluation") or {}).get(m) is not None for e in entries)]
    params = list(sq.PARAM_NAMES)
    # parts: how many superquadrics the object was described by (the params columns are the largest part's)
    head = (["", "dataset", "status", "confidence", "warnings", "parts"] + metrics + ["volume"] + params
            + ["time s", "message"])
    body.append('<h2>Datasets</h2><p class="muted">Click a header to sort. Failures first, their error in the '
                "status column. Confidence: the estimated probability that the volumetric IoU is 0.9 or more "
                "(each run's page shows its inputs); hover over a warnings count to read them.</p>")
    body.append('<div class="scroll"><table class="sortable"><thead><tr>'
                + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr></thead><tbody>")
    for e in entries:
        r = e["row"]
        status = r.get("status", "?")
        ev = r.get("evaluation") or {}
        pr = r.get("params") or {}
        thumb = f'<a href="{_e(e["page"])}"><img class="thumb" src="{_e(e["thumb"])}" width="{THUMB_WIDTH}" alt="{_e(r.get("name"))}"></a>' if e.get("thumb") else ""
        name = (f'<a href="{_e(e["page"])}">{_e(r.get("name"))}</a> <a class="muted" href="{_e(e["page"])}#view3d">3D</a>'
                if e.get("page") else _e(r.get("name")))
        msg = r.get("error") or ("skipped (unchanged)" if r.get("skipped") else "")
        if r.get("log") and status == "failed":
            msg = f'{_e(msg)} (<a href="{_e(e["log"])}">log</a>)' if e.get("log") else _e(msg)
        else:
            msg = _e(msg)
        total = (r.get("times") or {}).get("total")
        conf, warns = e.get("confidence"), e.get("warnings") or []
        # a failure's error goes where the eye lands, beside its name (the table scrolls sideways)
        state = f'{_e(status)}: <span class="err">{msg}</span>' if status == "failed" and msg else _e(status)
        cells = [f"<td>{thumb}</td>", f'<td class="l">{name}</td>', f'<td class="l">{state}</td>']
        cells.append(f'<td data-v="{_e("" if conf is None else conf)}">'
                     + (f'<span class="conf {_confidence_class(conf)}">{conf:.2f}</span>' if conf is not None else _fmt(None))
                     + "</td>")
        cells.append(f'<td title="{_e(chr(10).join(warns))}">{len(warns) if status != "failed" else _fmt(None)}</td>')
        cells.append(f"<td>{_fmt(r.get('parts'))}</td>")
        cells += [f'<td data-v="{_e(ev.get(m, ""))}">{_fmt(ev.get(m))}</td>' for m in metrics]
        cells += [f"<td>{_fmt(r.get('volume'))}</td>"] + [f"<td>{_fmt(pr.get(k))}</td>" for k in params]
        cells += [f"<td>{_fmt(total)}</td>", f'<td class="err">{msg}</td>']
        body.append(f'<tr class="{"failed" if status == "failed" else status}">' + "".join(cells) + "</tr>")
    body.append("</tbody></table></div>")
    return _page(title, "\n".join(body))


def _dataset_page(job):
    """Draw one dataset's page and thumbnail (a picklable job for a worker pool).
    Returns (index, page path, thumbnail path or None, error or None), paths relative to the report."""
    k, name, run_dir, page_dir, views, truth, out_dir, resolution = job
    page_dir, out_dir = Path(page_dir), Path(out_dir)
    try:
        page_dir.mkdir(parents=True, exist_ok=True)
        inputs = find_run_inputs(run_dir, views, truth)
        res = build_run_report(inputs, page_dir, title=name, resolution=resolution,
                               view3d_assets=out_dir / report_view3d.ASSETS_DIR)
        thumb = None
        if res["overlay"] is not None:
            tp = out_dir / "thumbs" / f"{k:05d}.png"
            tp.parent.mkdir(parents=True, exist_ok=True)
            tp.write_bytes(encode_png(res["overlay"]))
            thumb = tp.relative_to(out_dir).as_posix()
        return k, (page_dir / "index.html").relative_to(out_dir).as_posix(), thumb, None
    except ShapesilError as exc:
        return k, None, None, f"report: {exc}"


def build_batch_report(results_dir, out_dir, pages=True, progress=None, resolution=96, jobs=None):
    """Write a batch's index.html (+ per-dataset pages under datasets/ when ``pages``,
    drawn by ``jobs`` worker processes)."""
    import os

    from stages.batch import read_summary

    results_dir = Path(results_dir)
    summary_path = results_dir / "summary.json"
    summary = read_summary(summary_path)
    rows = summary["datasets"]
    order = sorted(range(len(rows)), key=lambda i: (rows[i].get("status") != "failed", str(rows[i].get("name"))))
    out_dir = Path(out_dir)
    entries = []
    page_jobs = []
    for k, i in enumerate(order):
        r = rows[i]
        e = {"row": r}
        out_rel = r.get("output")
        run_dir = results_dir / out_rel if out_rel else None
        if r.get("log"):
            e["log"] = Path(os.path.relpath(results_dir / r["log"], out_dir)).as_posix()
        have_run = r.get("status") != "failed" and run_dir is not None and (run_dir / "superquadric.json").is_file()
        if have_run:
            e["confidence"], e["warnings"] = run_quality(run_dir)
        if pages and have_run:
            page_dir = out_dir / "datasets" / _safe(r.get("name", f"dataset_{i}")).replace("/", "_")
            # the views are the run's own (superquadric.json's fit.views: the segmented copy when batch
            # segmented), not the row's original capture
            truth = str(resolve(summary_path, r["truth"])) if r.get("truth") else None
            page_jobs.append((k, str(r.get("name")), str(run_dir), str(page_dir), None, truth, str(out_dir), resolution))
        entries.append(e)

    def take(result, done):
        k, page, thumb, error = result
        if page:
            entries[k]["page"] = page
        if thumb:
            entries[k]["thumb"] = thumb
        if error:
            entries[k]["row"] = {**entries[k]["row"], "error": error}
        if progress:
            progress(done, len(page_jobs), entries[k]["row"].get("name"))

    if page_jobs:  # one copy of the 3D view's scripts for every dataset page
        report_view3d.write_assets(out_dir / report_view3d.ASSETS_DIR)
    jobs = jobs or os.cpu_count() or 1
    if jobs > 1 and len(page_jobs) > 1:
        from concurrent.futures import ProcessPoolExecutor, as_completed

        from stages.batch import process_context

        with ProcessPoolExecutor(max_workers=min(jobs, len(page_jobs)), mp_context=process_context()) as pool:
            futures = [pool.submit(_dataset_page, j) for j in page_jobs]
            for n, fut in enumerate(as_completed(futures), 1):
                take(fut.result(), n)
    else:
        for n, j in enumerate(page_jobs, 1):
            take(_dataset_page(j), n)
    cols = {m: [float((r.get("evaluation") or {})[m]) for r in rows
                if r.get("status") == "ok" and (r.get("evaluation") or {}).get(m) is not None]
            for m in METRIC_COLUMNS}
    cols = {m: v for m, v in cols.items() if v}
    hist = None
    if cols:
        (out_dir / "histograms.png").write_bytes(histograms_png(cols))
        hist = "histograms.png"
    title = f"shapesil batch: {summary.get('root', results_dir.name)}"
    (out_dir / "index.html").write_text(batch_index_html(summary, entries, hist, title), encoding="utf-8")
    return {"datasets": len(rows), "pages": sum(1 for e in entries if e.get("page")), "histograms": hist is not None}


# --- file level ---------------------------------------------------------------------------------

def run_report(run_dir, out_dir, views=None, truth=None, overwrite=False, pages=True, progress=None, jobs=None):
    """Report on a run folder or a batch results folder (one with summary.json).

    Writes ``out_dir`` atomically (complete or not at all). Returns a summary dict.
    """
    run_dir = Path(run_dir)
    out_dir = Path(out_dir)
    if not run_dir.is_dir():
        raise ShapesilError(f"{run_dir}: no such folder")
    check_output(out_dir, overwrite, folder=True, command="report",
                 inputs=[run_dir / n for n in ("superquadric.json", "summary.json", "cloud.ply")] + [views, truth])
    if (run_dir / "summary.json").is_file() and not (run_dir / "superquadric.json").is_file():
        if views is not None or truth is not None:
            raise ShapesilError(f"{run_dir}: --views and --truth apply to a single run, not a batch folder")
        with atomic_dir(out_dir, overwrite, command="report") as tmp:
            res = build_batch_report(run_dir, tmp, pages, progress, jobs=jobs)
        res.update({"kind": "batch", "index": str(out_dir / "index.html")})
        return res
    inputs = find_run_inputs(run_dir, views, truth)
    with atomic_dir(out_dir, overwrite, command="report") as tmp:
        res = build_run_report(inputs, tmp)
    return {"kind": "run", "index": str(out_dir / "index.html"),
            "files": [str(out_dir / Path(f).relative_to(tmp)) for f in res["files"]],
            "views": res["views"], "pictures": res["pictures"], "evaluation": res["evaluation"], "notes": res["notes"]}
