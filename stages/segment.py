"""Silhouettes from images: the ``segment`` stage.

Three methods, each a pure function from image(s) to bool mask(s):

``nonblack`` (:func:`segment_nonblack`)
    The thesis's rule for its simulated scenes: a pixel is object when any channel
    is above ``threshold`` (0: any non-black pixel).

``color`` (:func:`segment_color`)
    The thesis's method for real red objects (Colbert 2010, Section 4.2.2): an HSV
    window (hue below ``hue_low`` or above ``hue_high`` on OpenCV's 0-180 scale, so
    red wraps around; saturation above ``sat_min``), the centroid of the window's
    pixels as the seed, ``cv2.floodFill`` from the seed within +-``flood_range``
    per channel (neighbour to neighbour) and inside the window, then the holes
    filled. When the centroid is not on a window pixel (a ring-shaped or hollow
    object) the nearest window pixel is used and a note says so.

``auto`` (:func:`segment_auto`, the default)
    No thresholds to tune. It assumes the object is the distinct, compact region
    near the image centre whose colours recur in the other views:

    1. GrabCut on a 160-pixel thumbnail, initialised with the central ellipse as
       "probably object", gives a first region (object plus, often, background
       clutter touching it).
    2. That region is split into compact colour clusters (k-means on Lab colour and
       position). A cluster is kept when its colours are supported by the other
       views' regions (histogram intersection, iterated so that views agree);
       clutter that happens to touch the object in one view has no support in the
       others. A view whose region has no support at all is re-seeded from the
       other views' colour model.
    3. On a 320-pixel image, colour histograms of object (half this view's kept
       region, half the other views') and background give a per-pixel
       log-likelihood ratio; two rounds of re-estimation, smoothing and keeping
       the connected part that overlaps the previous mask recover parts GrabCut
       missed (a box face turned from the light) and drop same-coloured
       distractors elsewhere.
    4. At full resolution, pixels within a few pixels of the outline are assigned
       to whichever side's colour they are nearer: the mid-point rule, which puts
       the outline where an anti-aliased edge is half covered. Each side's colour is
       both its local mean and the colour of its nearest pixels (a 3x3 mean there),
       whichever is nearer: a cylinder's shaded flank is nearer the shade just inside
       it than the mean of its lit face, and a background pixel beside the object is
       judged against the background right there, not only against the mean of the
       clutter around (on the multi-part suite's realistic renders the silhouettes
       took half as many background pixels).

    With cameras, ``segment_images`` then checks the views against each other
    (step 5, :func:`agree_across_views`: a silhouette outside the other views'
    visual hull is searched for again inside it) and, without backgrounds, their
    colours (step 6, :func:`agree_in_colour`: views whose silhouettes share little
    colour each took something else, and are segmented again from the colours
    every view has near its centre).

    With ``background`` images of the empty scene (same camera pose), step 1
    starts from the difference to the background and steps 3-4 use it as well.
    With one view there is no cross-view check (step 2 keeps every cluster).

Every method can be followed by ``dilate`` then ``erode`` (pixels, disc-shaped):
``dilate=10, erode=7`` is the Middlebury authors' conservative recipe.

:func:`check_silhouettes` gives the warnings other stages use (empty, touching
the border, several large parts, size unlike the other views'), and
:func:`run_segment` reads a ``views.json``, writes one PNG per view and a new
``views.json`` pointing at them.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage as ndi

from stages.errors import ShapesilError
from stages.formats.fileformats import atomic_dir, check_output, read_image, rel, safe_file_names, write_mask
from stages.formats.viewset import View, ViewSet, read_views, truth_of, write_views
from stages.stage_options import from_mapping, option

log = logging.getLogger("shapesil")

METHODS = ("auto", "color", "nonblack")

HOLES = ("fill", "keep")


@dataclass
class SegmentOptions:
    """The segment stage's options (the thesis's values for color)."""

    SECTION = "segment"
    method: str = option("auto", "Segmentation: auto (no thresholds to tune), color (the thesis's HSV window + "
                         "flood fill) or nonblack (any non-black pixel, plain simulated images).",
                         prefixed=True, aliases=("--method",), choices=METHODS)
    background: str | None = option(None, "auto only: an image of the empty scene (used for every view), or a folder "
                                    "with one per view named <view name>.png/.jpg.", kind="path")
    holes: str = option("fill", "auto only: fill holes in the silhouette (a superquadric has none) or keep them "
                        "(objects you can see through).", choices=HOLES)
    hue_low: int = option(20, "color only: hue below this is in the window (OpenCV 0-180 scale).", min=0, max=180)
    hue_high: int = option(160, "color only: hue above this is in the window (red wraps around).", min=0, max=180)
    sat_min: int = option(150, "color only: saturation must be above this (0-255).", min=0, max=255)
    flood_range: int = option(45, "color only: flood fill step, per channel, between neighbouring pixels.",
                              min=0, max=255)
    nonblack_threshold: int = option(0, "nonblack only: a pixel with any channel above this is object.",
                                     aliases=("--threshold",), min=0, max=255)
    dilate: int = option(0, "Grow every silhouette by this many pixels (disc), before --erode.", min=0, max=200)
    erode: int = option(0, "Then shrink it by this many pixels (disc). --dilate 10 --erode 7 is the Middlebury "
                        "recipe.", min=0, max=200)

    def check_given(self, given):
        """(option, message) for options set explicitly that the chosen method does not read."""
        out = []
        for name in sorted(given):
            owner = next((m for m, names in METHOD_OPTIONS.items() if name in names), None)
            if name == "background":
                owner = "auto"
            if owner is not None and owner != self.method:
                out.append((name, f"only applies to --segment-method {owner}, not {self.method}"))
        return out

    def method_options(self):
        """The options the chosen method uses, as ``segment_images`` takes them."""
        return {k: getattr(self, k) for k in METHOD_OPTIONS[self.method] + COMMON_OPTIONS}


# The options each method reads (and the ones every method does).
METHOD_OPTIONS = {"auto": ("holes",), "color": ("hue_low", "hue_high", "sat_min", "flood_range"),
                  "nonblack": ("nonblack_threshold",)}
COMMON_OPTIONS = ("dilate", "erode")


# --- small helpers ---------------------------------------------------------------------

def _disk(radius):
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def fill_holes(mask):
    """(H, W) bool: ``mask`` with every background region not reaching the border filled."""
    m = np.asarray(mask, bool)
    h, w = m.shape
    pad = np.zeros((h + 2, w + 2), np.uint8)
    pad[1:-1, 1:-1] = m
    flood = np.zeros((h + 4, w + 4), np.uint8)
    cv2.floodFill(pad, flood, (0, 0), 2)
    return m | (pad[1:-1, 1:-1] == 0)


def _components(mask):
    n, lab, stats, _ = cv2.connectedComponentsWithStats(np.asarray(mask, np.uint8), connectivity=8)
    return n, lab, stats


def _best_component(mask, weight):
    """The connected component of ``mask`` with the largest sum of ``weight``."""
    n, lab, _ = _components(mask)
    if n <= 2:
        return np.asarray(mask, bool)
    score = np.bincount(lab.ravel(), weights=np.asarray(weight, np.float64).ravel(), minlength=n)[1:]
    return lab == (1 + int(np.argmax(score)))


def postprocess(mask, dilate=0, erode=0):
    """Dilate then erode a mask by discs of the given radii (pixels)."""
    m = np.asarray(mask, bool)
    if dilate:
        m = cv2.dilate(m.astype(np.uint8), _disk(int(dilate))) > 0
    if erode:
        # pixels beyond the image count as object while eroding, so an object cut
        # off by the frame is not eaten away from the border
        m = cv2.erode(m.astype(np.uint8), _disk(int(erode)), borderType=cv2.BORDER_REPLICATE) > 0
    return m


# --- nonblack ------------------------------------------------------------------------------

def segment_nonblack(image, threshold=0):
    """(H, W) bool: pixels with any channel above ``threshold`` (image (H, W, 3) or (H, W))."""
    img = np.asarray(image)
    if img.ndim == 3:
        top = img[..., 0]
        for c in range(1, img.shape[2]):
            top = np.maximum(top, img[..., c])
        img = top
    return img > threshold


# --- color (the thesis's method) -----------------------------------------------------

def colour_window(image, hue_low=20, hue_high=160, sat_min=150):
    """(H, W) bool: pixels in the HSV window (hue < hue_low or > hue_high, saturation > sat_min)."""
    hsv = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_BGR2HSV)
    hue, sat = hsv[..., 0], hsv[..., 1]
    return ((hue < hue_low) | (hue > hue_high)) & (sat > sat_min)


def segment_color(image, hue_low=20, hue_high=160, sat_min=150, flood_range=45):
    """The thesis's colour segmentation.

    image : (H, W, 3) uint8 BGR
    Returns (mask (H, W) bool, info dict with ``window_pixels``, ``seed`` (x, y) or
    None, ``seed_on_object`` and ``notes``, a list of plain-language remarks).
    """
    img = np.ascontiguousarray(image)
    window = colour_window(img, hue_low, hue_high, sat_min)
    info = {"window_pixels": int(window.sum()), "seed": None, "seed_on_object": False, "notes": []}
    if not window.any():
        info["notes"].append(f"no pixel is in the colour window (hue < {hue_low} or > {hue_high}, saturation > {sat_min})")
        return np.zeros(window.shape, bool), info
    ys, xs = np.nonzero(window)
    cx, cy = float(xs.mean()), float(ys.mean())
    sx, sy = int(round(cx)), int(round(cy))
    if window[sy, sx]:
        info["seed_on_object"] = True
    else:
        k = int(np.argmin((xs - cx) ** 2 + (ys - cy) ** 2))
        sx, sy = int(xs[k]), int(ys[k])
        info["notes"].append(
            f"the centroid of the colour-window pixels ({cx:.0f}, {cy:.0f}) is not on the object "
            f"(ring-shaped or hollow?); flood fill seeded at the nearest window pixel ({sx}, {sy})")
    info["seed"] = [sx, sy]
    h, w = window.shape
    barrier = np.ones((h + 2, w + 2), np.uint8)
    barrier[1:-1, 1:-1] = ~window
    d = (int(flood_range),) * 3
    cv2.floodFill(img.copy(), barrier, (sx, sy), (0, 0, 0), d, d,
                  8 | cv2.FLOODFILL_MASK_ONLY | (255 << 8))
    mask = fill_holes(barrier[1:-1, 1:-1] == 255)
    return mask, info


# --- auto: colour quantisation ------------------------------------------------------------

# Colours are binned by two shading-tolerant chroma coordinates and intensity:
# c1 = (R - G) / (I + 24), c2 = (R + G - 2B) / (2 (I + 24)), I = (R + G + B) / 3.
# Dividing by intensity makes a shaded surface one narrow streak along the intensity
# axis; the +24 keeps noisy dark pixels from spraying across the chroma plane, and a
# square-root spacing gives near-grey colours finer chroma bins.
_NC, _NI = 24, 10
_NBINS = _NC * _NC * _NI


def _build_lut():
    v = np.arange(32) * 8 + 4.0
    B, G, R = np.meshgrid(v, v, v, indexing="ij")
    inten = (B + G + R) / 3
    d = inten + 24.0
    c1, c2 = (R - G) / d, (R + G - 2 * B) / (2 * d)
    lim1, lim2 = np.abs(c1).max(), np.abs(c2).max()

    def spaced(c, lim):
        x = np.sign(c) * np.sqrt(np.abs(c) / lim)
        return np.clip(((x + 1) / 2 * _NC).astype(int), 0, _NC - 1)

    ii = np.clip((inten / 256 * _NI).astype(int), 0, _NI - 1)
    return ((spaced(c1, lim1) * _NC + spaced(c2, lim2)) * _NI + ii).astype(np.int32)


_LUT = _build_lut()


def _colour_bins(img):
    """(H, W) int32 colour bin of each pixel of a BGR uint8 image."""
    return _LUT[img[..., 0] >> 3, img[..., 1] >> 3, img[..., 2] >> 3]


def _counts(bins, weight=None, sigma=0.7):
    """Smoothed colour counts, not normalised ((NC, NC, NI) float64)."""
    h = np.bincount(bins.ravel(), weights=None if weight is None else np.asarray(weight, np.float64).ravel(),
                    minlength=_NBINS).reshape(_NC, _NC, _NI)
    return ndi.gaussian_filter(h.astype(np.float64), sigma, mode="constant", truncate=2.5)


def _histogram(bins, weight=None, sigma=0.7):
    """Smoothed, normalised colour histogram ((NC, NC, NI) float64)."""
    h = _counts(bins, weight, sigma)
    s = h.sum()
    return h / s if s > 0 else h


_EPS = 1e-6
_WIDE = (1.0, 1.0, 2.0)  # cross-view comparisons tolerate brightness changes between views


def _llr_lut(fg, bg):
    return (np.log(fg.ravel() + _EPS) - np.log(bg.ravel() + _EPS)).astype(np.float32)


# --- auto: the steps --------------------------------------------------------------------------

def _resize_long(img, long_side):
    h, w = img.shape[:2]
    s = max(h, w) / long_side
    if s <= 1:
        return img.copy()
    return cv2.resize(img, (max(1, int(round(w / s))), max(1, int(round(h / s)))), interpolation=cv2.INTER_AREA)


def _ellipse_r2(h, w):
    """Squared normalised distance from the image centre (1 at the mid-edges)."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    return ((xx - (w - 1) / 2) / (w / 2)) ** 2 + ((yy - (h - 1) / 2) / (h / 2)) ** 2


CENTRAL = 0.25   # the central ellipse (squared normalised radius: half the image's width and height)


def _centre_prior(h, w):
    return np.exp(-_ellipse_r2(h, w) / (2 * 0.4 ** 2)).astype(np.float32)


def _difference(img, background):
    """Per-pixel Lab distance to the background image and its noise level (robust)."""
    a = cv2.cvtColor(cv2.GaussianBlur(img, (3, 3), 0).astype(np.float32) / 255, cv2.COLOR_BGR2Lab)
    b = cv2.cvtColor(cv2.GaussianBlur(background, (3, 3), 0).astype(np.float32) / 255, cv2.COLOR_BGR2Lab)
    d = np.sqrt(((a - b) ** 2).sum(axis=2))
    med = float(np.median(d))
    sigma = max(1.4826 * float(np.median(np.abs(d - med))) + med, 0.5)
    return d, sigma


def _initial_region(thumb, background=None):
    """Step 1: a first object region on the thumbnail (bool)."""
    h, w = thumb.shape[:2]
    r2 = _ellipse_r2(h, w)
    gc = np.full((h, w), cv2.GC_PR_BGD, np.uint8)
    if background is not None:
        d, sigma = _difference(thumb, background)
        changed = d > 4 * sigma
        if changed.any():
            core = _best_component(changed, _centre_prior(h, w))
            gc[core] = cv2.GC_PR_FGD
            gc[d < sigma] = cv2.GC_BGD
        else:
            gc[r2 < CENTRAL] = cv2.GC_PR_FGD
    else:
        gc[r2 < CENTRAL] = cv2.GC_PR_FGD  # the central ellipse
    gc[0, :] = gc[-1, :] = cv2.GC_BGD
    gc[:, 0] = gc[:, -1] = cv2.GC_BGD
    if not (gc == cv2.GC_PR_FGD).any() or not np.isin(gc, (cv2.GC_BGD, cv2.GC_PR_BGD)).any():
        return r2 < CENTRAL
    cv2.setRNGSeed(0x5EED)  # GrabCut initialises its colour models with OpenCV's random generator
    cv2.grabCut(thumb, gc, None, np.zeros((1, 65)), np.zeros((1, 65)), 3, cv2.GC_INIT_WITH_MASK)
    region = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
    return region


def _kmeans(x, k, rng, iters=12):
    """Deterministic k-means (k-means++ seeding from ``rng``); returns labels (N,)."""
    n = len(x)
    centres = np.empty((k, x.shape[1]), np.float32)
    centres[0] = x[rng.integers(n)]
    d2 = ((x - centres[0]) ** 2).sum(axis=1)
    for j in range(1, k):
        p = d2 / d2.sum() if d2.sum() > 0 else None
        centres[j] = x[rng.choice(n, p=p)]
        d2 = np.minimum(d2, ((x - centres[j]) ** 2).sum(axis=1))
    labels = np.zeros(n, np.int64)
    for it in range(iters):
        dist = (x * x).sum(1)[:, None] - 2 * x @ centres.T + (centres * centres).sum(1)[None, :]
        new = dist.argmin(axis=1)
        if it and np.array_equal(new, labels):
            break
        labels = new
        for j in range(k):
            sel = labels == j
            if sel.any():
                centres[j] = x[sel].mean(axis=0)
    return labels


_CLUSTERS = 16
_POSITION_WEIGHT = 30.0  # Lab units per region-size of displacement: compact clusters


def _clusters(thumb, region, rng):
    """Step 2a: label (H, W) int (-1 outside ``region``) of compact colour clusters."""
    labels = np.full(region.shape, -1, np.int64)
    idx = np.flatnonzero(region.ravel())
    if len(idx) <= _CLUSTERS:
        labels.ravel()[idx] = 0
        return labels
    lab = cv2.cvtColor(thumb.astype(np.float32) / 255, cv2.COLOR_BGR2Lab).reshape(-1, 3)[idx]
    yy, xx = np.divmod(idx, region.shape[1])
    scale = _POSITION_WEIGHT / math.sqrt(len(idx))
    feats = np.column_stack([lab, xx * scale, yy * scale]).astype(np.float32)
    labels.ravel()[idx] = _kmeans(feats, _CLUSTERS, rng)
    return labels


@dataclass
class _ViewWork:
    image: np.ndarray            # full resolution BGR
    background: np.ndarray | None
    thumb: np.ndarray            # ~160 px
    work: np.ndarray             # ~320 px
    region: np.ndarray           # step 1 on the thumbnail
    labels: np.ndarray           # step 2 clusters on the thumbnail
    cluster_hists: list
    cluster_sizes: np.ndarray
    good: np.ndarray
    support: np.ndarray | None = None
    mask_work: np.ndarray | None = None
    bins: np.ndarray | None = None
    diff: tuple | None = None
    start: np.ndarray | None = None
    start_hist: np.ndarray | None = None


def _support(views, rounds=3):
    """Step 2b: keep the clusters whose colours the other views' regions share."""
    n = len(views)
    if n < 2:
        return
    stacks = [np.stack([h.ravel() for h in v.cluster_hists]) if v.cluster_hists else np.zeros((0, _NBINS))
              for v in views]
    for _ in range(rounds):
        models = np.zeros((n, _NBINS))
        for i, v in enumerate(views):
            w = v.cluster_sizes * v.good
            if w.sum() > 0:
                models[i] = (w[:, None] * stacks[i]).sum(axis=0) / w.sum()
        new_good = []
        for i, v in enumerate(views):
            others = np.delete(models, i, axis=0)
            # (clusters, other views): histogram intersection
            inter = np.minimum(stacks[i][:, None, :], others[None, :, :]).sum(axis=2)
            sup = np.median(inter, axis=1) if n - 1 >= 3 else inter.max(axis=1)
            sup = np.where(v.cluster_sizes > 0, sup, 0.0)
            v.support = sup
            best = sup.max() if sup.size else 0.0
            new_good.append(sup >= 0.5 * best if best > 0 else v.cluster_sizes > 0)
        for v, g in zip(views, new_good):
            v.good = g


_SHARED_WEIGHT = 0.5  # share of the other views in a view's object colour model (step 3)
_UNSUPPORTED = 0.1  # a view whose best cluster shares less than this with the others starts over


def _found_model(views, lost):
    """Colour histogram of the working masks of the views that were not lost."""
    acc = np.zeros((_NC, _NC, _NI))
    for v, gone in zip(views, lost):
        if not gone and v.mask_work is not None and v.mask_work.any():
            acc += _histogram(v.bins, v.mask_work)
    s = acc.sum()
    return acc / s if s > 0 else acc


def _llr_image(bins, fg, bg, diff=None):
    llr = _llr_lut(fg, bg)[bins]
    if diff is not None:
        d, sigma = diff
        llr = llr + np.clip((d * d - 9 * sigma * sigma) / (2 * sigma * sigma), -8, 8).astype(np.float32)
    return cv2.GaussianBlur(llr, (0, 0), 1.0)


def _grow(mask, bins, diff, holes, fg_model=None, shared=None, rounds=2):
    """Step 3: re-estimate object/background colours and keep the connected part.

    ``fg_model`` fixes the object's colour histogram (a view re-seeded from the
    other views keeps their model); otherwise it is re-estimated from the mask,
    half and half with ``shared``, the other views' object colours, so shades
    this view's first region missed (a box face turned from the light) can join.
    """
    prior = _centre_prior(*mask.shape)
    for _ in range(rounds):
        if not mask.any() or mask.all():
            break
        m = mask.astype(np.float32)
        if fg_model is not None:
            fg = fg_model
        else:
            fg = _histogram(bins, m)
            if shared is not None:
                fg = (1 - _SHARED_WEIGHT) * fg + _SHARED_WEIGHT * shared
        bg = _histogram(bins, 1 - m)
        cand = _llr_image(bins, fg, bg, diff) > 0
        if not cand.any():
            break
        mask = _best_component(cand, m + 1e-3 * prior)
    return fill_holes(mask) if holes == "fill" else mask


NEAREST_BOX = 3   # px: the side's nearest colour is the mean of its pixels in this box around its nearest one


def _nearest_colour(img, side, ys, xs):
    """(N, 3) the colour of ``side``'s (H, W float 0/1) pixels nearest each (ys, xs): their mean in a
    ``NEAREST_BOX`` box around the nearest one (one pixel's colour is noise and JPEG)."""
    if not side.any():
        return np.full((len(ys), img.shape[2]), np.inf)
    num = cv2.boxFilter(img * side[..., None], -1, (NEAREST_BOX, NEAREST_BOX), normalize=False)
    den = cv2.boxFilter(side, -1, (NEAREST_BOX, NEAREST_BOX), normalize=False)
    # OpenCV numbers the zero pixels (here: the side's) in raster order, 1 up
    _, label = cv2.distanceTransformWithLabels((side == 0).astype(np.uint8), cv2.DIST_L2, 5,
                                               labelType=cv2.DIST_LABEL_PIXEL)
    zy, zx = np.nonzero(side != 0)
    near = label[ys, xs] - 1
    iy, ix = zy[near], zx[near]
    return num[iy, ix] / np.maximum(den[iy, ix], 1e-9)[:, None]


def _refine(image, mask_work, background=None, holes="fill"):
    """Step 4: the outline at full resolution by the local mid-point rule."""
    H, W = image.shape[:2]
    h, w = mask_work.shape
    scale = max(W / w, H / h)
    soft = cv2.resize(mask_work.astype(np.float32), (W, H), interpolation=cv2.INTER_LINEAR)
    mask = soft > 0.5
    if not mask.any():
        return mask
    band = int(math.ceil(scale)) + 2
    ctx = 3 * band
    ys, xs = np.nonzero(mask)
    y0, y1 = max(int(ys.min()) - band - ctx, 0), min(int(ys.max()) + band + ctx + 1, H)
    x0, x1 = max(int(xs.min()) - band - ctx, 0), min(int(xs.max()) + band + ctx + 1, W)
    m = mask[y0:y1, x0:x1].astype(np.uint8)
    img = image[y0:y1, x0:x1].astype(np.float32)
    # OpenCV's distance transform counts pixels beyond the frame as far away, so an
    # object cut off by the image border has no outline (and no band) along it
    din = cv2.distanceTransform(m, cv2.DIST_L2, 3)
    dout = cv2.distanceTransform(1 - m, cv2.DIST_L2, 3)
    inner = (din > band).astype(np.float32)
    outer = (dout > band).astype(np.float32)
    near = (din <= band) & (dout <= band)
    ys, xs = np.nonzero(near)
    # box means of the inner and outer pixels around each band pixel, from
    # integral images (only the band is evaluated)
    hh, ww = m.shape
    ya, yb = np.clip(ys - ctx, 0, hh), np.clip(ys + ctx + 1, 0, hh)
    xa, xb = np.clip(xs - ctx, 0, ww), np.clip(xs + ctx + 1, 0, ww)

    def box(values):
        ii = cv2.integral(values, sdepth=cv2.CV_64F)
        if ii.ndim == 2:
            ii = ii[..., None]
        return ii[yb, xb] - ii[ya, xb] - ii[yb, xa] + ii[ya, xa]

    pix = img[ys, xs]
    n_in = box(inner)[:, 0]
    mean_in = box(img * inner[..., None]) / np.maximum(n_in, 1e-9)[:, None]
    d_in = np.minimum(((pix - mean_in) ** 2).sum(axis=1),
                      ((pix - _nearest_colour(img, inner, ys, xs)) ** 2).sum(axis=1))
    if background is not None:
        d_out = ((pix - background[y0:y1, x0:x1][ys, xs].astype(np.float64)) ** 2).sum(axis=1)
        ok = n_in > 0
    else:
        n_out = box(outer)[:, 0]
        mean_out = box(img * outer[..., None]) / np.maximum(n_out, 1e-9)[:, None]
        d_out = np.minimum(((pix - mean_out) ** 2).sum(axis=1),
                           ((pix - _nearest_colour(img, outer, ys, xs)) ** 2).sum(axis=1))
        ok = (n_in > 0) & (n_out > 0)
    decided = np.where(ok, d_in < d_out, m[ys, xs] > 0)
    out = m > 0
    out[ys, xs] = decided
    out = cv2.medianBlur(out.astype(np.uint8) * 255, 3) > 0
    full = np.zeros((H, W), bool)
    full[y0:y1, x0:x1] = out
    # keep the part that carries the working mask (drops specks the band produced)
    full = _best_component(full, mask.astype(np.float32))
    return fill_holes(full) if holes == "fill" else full


def segment_auto(images, backgrounds=None, holes="fill", progress=None):
    """Silhouettes of one object seen in several views, without tuned thresholds.

    images : list of (H, W, 3) uint8 BGR, one per view (sizes may differ)
    backgrounds : None, or a list of the same length with an image of the empty
        scene from the same pose (or None) per view
    holes : "fill" (default: a superquadric has no holes, and a false hole would
        carve away real volume) or "keep" (objects you can see through)
    progress : optional callback(i, n) after each view's silhouette is final
    Returns a list of (H, W) bool masks.
    """
    if holes not in HOLES:
        raise ShapesilError(f"auto: holes must be one of {', '.join(HOLES)}, got {holes!r}")
    images = [np.ascontiguousarray(im) for im in images]
    if backgrounds is None:
        backgrounds = [None] * len(images)
    if len(backgrounds) != len(images):
        raise ShapesilError(f"auto: {len(images)} images but {len(backgrounds)} backgrounds")
    rng = np.random.default_rng(0)
    views = []
    for im, bg in zip(images, backgrounds):
        if bg is not None and bg.shape != im.shape:
            raise ShapesilError(f"auto: background is {bg.shape[1]}x{bg.shape[0]}, image {im.shape[1]}x{im.shape[0]}")
        work = _resize_long(im, 320)
        thumb = _resize_long(work, 160)
        bg_thumb = None if bg is None else cv2.resize(bg, thumb.shape[1::-1], interpolation=cv2.INTER_AREA)
        region = _initial_region(thumb, bg_thumb)
        labels = _clusters(thumb, region, rng)
        tbins = _colour_bins(thumb)
        k = int(labels.max()) + 1
        hists = [_histogram(tbins, labels == c, _WIDE) for c in range(k)]
        sizes = np.array([(labels == c).sum() for c in range(k)], float)
        views.append(_ViewWork(im, bg, thumb, work, region, labels, hists, sizes, sizes > 0))
    _support(views)

    # steps 3-4: views step 2 supports first; a view without support then starts
    # from the object colours the others found
    lost = [len(views) > 1 and (v.support.max() if v.support is not None and v.support.size else 0.0) < _UNSUPPORTED
            for v in views]
    if all(lost):
        lost = [False] * len(views)
    for v in views:
        v.bins = _colour_bins(v.work)
        v.diff = None
        if v.background is not None:
            wh, ww = v.work.shape[:2]
            v.diff = _difference(v.work, cv2.resize(v.background, (ww, wh), interpolation=cv2.INTER_AREA))
    for i, v in enumerate(views):
        if not lost[i]:
            wh, ww = v.work.shape[:2]
            keep = np.isin(v.labels, np.flatnonzero(v.good))
            start = cv2.resize(keep.astype(np.uint8), (ww, wh), interpolation=cv2.INTER_NEAREST) > 0
            v.start = _best_component(start, _centre_prior(wh, ww)) if start.any() else start
            v.start_hist = _histogram(v.bins, v.start) if v.start.any() else None
    for i, v in enumerate(views):
        if lost[i]:
            continue
        others = [u.start_hist for j, u in enumerate(views) if j != i and not lost[j] and u.start_hist is not None]
        shared = sum(others) / len(others) if others else None
        v.mask_work = _grow(v.start, v.bins, v.diff, holes, shared=shared) if v.start.any() else v.start
    for i, v in enumerate(views):
        if not lost[i]:
            continue
        wh, ww = v.work.shape[:2]
        fg_model = _found_model(views, lost)
        llr = _llr_image(v.bins, fg_model, _histogram(v.bins), v.diff)
        start = _best_component(llr > 0, _centre_prior(wh, ww)) if (llr > 0).any() else np.zeros((wh, ww), bool)
        v.mask_work = _grow(start, v.bins, v.diff, holes, fg_model) if start.any() else start
    masks = []
    for i, v in enumerate(views):
        masks.append(_refine(v.image, v.mask_work, v.background, holes))
        if progress:
            progress(i + 1, len(views))
    return masks


# --- step 5: the views checked against each other through the cameras ----------------------

AGREE = 0.97        # a silhouette this much inside the others' hull projection agrees with them
HULL_MARGIN = 0.02  # the projection grown by this fraction of the image size (pose and segmentation slack)


def hull_region(masks, cameras, target, margin=HULL_MARGIN, points=600):
    """Where the object can be in view ``target`` by the other views' silhouettes: the
    projection of their visual hull (the convex hull of a carve's points), grown by
    ``margin`` x the image size. ``cameras``: [(Camera, world_from_camera)] per view.
    Returns an (H, W) bool mask, or None when the others cannot carve a hull."""
    from stages.carve import CarveOptions, carve_outlines, silhouette_outline
    from stages.geometry.poses import apply, invert

    others = [j for j in range(len(masks)) if j != target and masks[j] is not None and masks[j].any()]
    if len(others) < 2:
        return None
    try:
        outlines = [silhouette_outline(masks[j], cameras[j][0], f"view {j}") for j in others]
        pts, _ = carve_outlines(outlines, [cameras[j][1] for j in others], CarveOptions(points=points))
    except ShapesilError:
        return None
    cam, world_from_camera = cameras[target]
    pc = apply(invert(world_from_camera), pts)
    pc = pc[pc[:, 2] > 1e-9]
    if len(pc) < 3:
        return None
    uv = cam.project(pc)
    region = np.zeros((cam.height, cam.width), np.uint8)
    hull = cv2.convexHull(np.round(uv).astype(np.int32).reshape(-1, 1, 2))
    cv2.fillConvexPoly(region, hull, 1)
    grow = max(1, int(round(margin * max(cam.width, cam.height))))
    return cv2.dilate(region, _disk(grow)) > 0


def agreement(mask, region):
    """The fraction of ``mask`` inside ``region`` (0 for an empty mask or no region)."""
    n = int(np.count_nonzero(mask)) if mask is not None else 0
    if n == 0 or region is None:
        return 0.0
    return float(np.count_nonzero(mask & region)) / n


def view_agreements(masks, cameras):
    """Each view's ``agreement`` with the projection of the other views' hull (``hull_region``): (the agreements
    (V,), the regions (V,) of (H, W) bool or None)."""
    regions = [hull_region(masks, cameras, i) for i in range(len(masks))]
    return [agreement(m, r) for m, r in zip(masks, regions)], regions


def _view_colours(image, mask):
    """The brightness-tolerant colour histogram of ``mask``'s pixels on the 320-pixel image, or None if empty."""
    img = _resize_long(image, 320)
    m = cv2.resize(np.asarray(mask, np.uint8), img.shape[1::-1], interpolation=cv2.INTER_NEAREST) > 0
    return _histogram(_colour_bins(img), m, _WIDE) if m.any() else None


def _object_colours(images, masks, views):
    """The colour histogram of the object as ``views`` see it (their masked pixels)."""
    total = None
    for i in views:
        h = _view_colours(images[i], masks[i])
        if h is not None:
            total = h if total is None else total + h
    return None if total is None else total / total.sum()


def _segment_within(image, region, holes, colours=None):
    """A silhouette searched for inside ``region`` only: GrabCut on a crop around it,
    everything beyond the region background; inside, the pixels whose colour is more
    like ``colours`` (the object as the other views see it) than like the crop's
    probable object, the others probable background; then step 4's outline at full
    resolution."""
    H, W = image.shape[:2]
    ys, xs = np.nonzero(region)
    if len(ys) == 0:  # the others' hull projects wholly outside this view: nowhere to search
        return None
    pad = int(0.25 * max(ys.max() - ys.min(), xs.max() - xs.min())) + 4
    y0, y1 = max(int(ys.min()) - pad, 0), min(int(ys.max()) + pad + 1, H)
    x0, x1 = max(int(xs.min()) - pad, 0), min(int(xs.max()) + pad + 1, W)
    crop = np.ascontiguousarray(image[y0:y1, x0:x1])
    reg = region[y0:y1, x0:x1]
    scale = min(1.0, 320.0 / max(crop.shape[:2]))
    size = (max(8, int(round(crop.shape[1] * scale))), max(8, int(round(crop.shape[0] * scale))))
    small = cv2.resize(crop, size, interpolation=cv2.INTER_AREA)
    rs = cv2.resize(reg.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
    gc = np.where(rs, cv2.GC_PR_FGD, cv2.GC_BGD).astype(np.uint8)
    if not (gc == cv2.GC_BGD).any() or not rs.any():
        return None
    if colours is not None:
        bins = _colour_bins(small)
        llr = _llr_lut(colours, _histogram(bins, ~rs, _WIDE))[bins]
        likely = rs & (llr > 0)
        if likely.sum() >= 0.05 * rs.sum():
            gc[rs & ~likely] = cv2.GC_PR_BGD
    cv2.setRNGSeed(0x5EED)
    cv2.grabCut(small, gc, None, np.zeros((1, 65)), np.zeros((1, 65)), 4, cv2.GC_INIT_WITH_MASK)
    found = ((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)) & rs
    if not found.any():
        return None
    work = np.zeros((H, W), np.float32)
    work[y0:y1, x0:x1] = cv2.resize(found.astype(np.float32), (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR)
    work_mask = _best_component(work > 0.5, work)
    mask = _refine(image, work_mask, None, holes) if work_mask.any() else work_mask
    return mask & region if mask.any() else None


def cameras_of(viewset):
    """[(Camera, world_from_camera)] of a ViewSet's views, as ``segment_images`` takes them."""
    return [(v.camera, v.world_from_camera) for v in viewset.views]


def agree_across_views(images, masks, cameras, holes="fill", notes=None, names=None):
    """Step 5: a silhouette the other views' cameras say cannot be the object (it lies
    outside the projection of their visual hull: a distractor taken for the object, or
    a blob merged with it) is searched for again inside that projection, and the new
    one kept when it makes every view agree better; so is a silhouette that lies inside it but covers little of
    it (``_short_views``: part of the object taken for background), when found again it holds the old one; with
    four or more, views still far outside are searched for again inside the hull of the views that agree with
    one another (``_repair_by_consensus``). Needs three or more views and the cameras [(Camera,
    world_from_camera)]. Returns the masks; remarks go to ``notes``."""
    n = len(masks)
    if cameras is None or n < 3 or len(cameras) != n:
        return masks
    masks = [np.asarray(m, bool) for m in masks]

    score, regions = view_agreements(masks, cameras)
    for _ in range(n - 1):
        if min(score) >= AGREE:
            break
        best, short = None, {i for i in _short_views(masks, regions) if score[i] >= AGREE}
        for h in sorted(range(n), key=lambda i: score[i]):
            if (score[h] >= AGREE and h not in short) or regions[h] is None:
                continue
            colours = _object_colours(images, masks, [j for j in range(n) if j != h and score[j] >= 0.5])
            redo = _segment_within(images[h], regions[h], holes, colours)
            if redo is None or (h in short and agreement(masks[h], redo) < AGREE):
                continue   # (a short view's own silhouette was the object: found again, it holds it)
            trial = masks[:h] + [redo] + masks[h + 1:]
            s, r = view_agreements(trial, cameras)
            if best is None or min(s) > min(best[1]):
                best = (h, s, r, trial)
        if best is None or min(best[1]) <= min(score) + 0.05:
            break
        h, score, regions, masks = best
        if notes is not None and h in short:
            notes.append(f"view {(names or list(range(n)))[h]!r}: its silhouette covered little of where the other "
                         "views put the object (part of the object was taken for background) and was searched for "
                         f"again there (every view now agrees to {min(score):.2f})")
        elif notes is not None:
            notes.append(f"view {(names or list(range(n)))[h]!r}: its silhouette lay outside the other views' "
                         "visual hull (a distractor, or another object: several may be in view) and was searched "
                         f"for again inside it, so the object the other views agree on was taken (every view now "
                         f"agrees to {min(score):.2f}); to choose among several objects, give their silhouettes "
                         "(or use --segment-method nonblack or color, which keep every part) and --object "
                         "largest|nearest|X,Y,Z")
    if n >= 4 and min(score) < 0.5:
        masks, score, regions = _repair_by_consensus(images, masks, cameras, holes, score, regions, notes, names)
    # what is left sticking out of the others' hull (a blob merged with the object) is cut off, at half
    # the margin: the others' hull only ever over-estimates where the object is
    for i in range(n):
        if 0.5 <= score[i] < AGREE and regions[i] is not None:
            tight = hull_region(masks, cameras, i, margin=HULL_MARGIN / 2)
            inside = masks[i] & (tight if tight is not None else regions[i])
            cut = _best_component(inside, inside.astype(np.float32))
            if notes is not None:
                notes.append(f"view {(names or list(range(n)))[i]!r}: {100 * (1 - score[i]):.0f}% of its silhouette "
                             "lay outside the other views' visual hull and was cut off")
            masks[i] = fill_holes(cut) if holes == "fill" else cut
    return masks


SHORT = 0.65   # a silhouette covering under this fraction of the views' median cover of the others' hull is short


def _short_views(masks, regions):
    """The views whose silhouette covers less than SHORT x the views' median of the projection of the other
    views' hull (``hull_region``): part of the object taken for background. Its small silhouette cuts every
    other view's hull, and they, not it, then stick out of it (a stool on a table, five views, held-out seed
    1391: one view kept half the stool, covering 0.21 of its region where the others covered 0.65-0.82, and
    step 5 cut 7-12 % off three good views)."""
    cover = [0.0 if r is None or not r.any() else float(np.count_nonzero(m & r)) / np.count_nonzero(r)
             for m, r in zip(masks, regions)]
    return {i for i, c in enumerate(cover) if regions[i] is not None and c < SHORT * float(np.median(cover))}


CONSENSUS = 0.9   # three views agree with one another when each lies this much inside the hull of the other two


def _consensus(masks, cameras):
    """The views that see the same thing: the three whose silhouettes each lie CONSENSUS inside the hull of the
    other two, and every view that lies as much inside the hull of those three; the set with the most views
    (then the most agreement). None when no three agree. (Every other view's hull is the intersection of all
    their cones: two views that took distractors leave no view inside it, and step 5 had nothing to go on.)"""
    n, best = len(masks), None
    for trio in itertools.combinations(range(n), 3):
        only = [m if j in trio else None for j, m in enumerate(masks)]
        inner = [agreement(masks[i], hull_region(only, cameras, i)) for i in trio]
        if min(inner) < CONSENSUS:
            continue
        outer = {j: agreement(masks[j], hull_region(only, cameras, j)) for j in range(n) if j not in trio}
        members = sorted(set(trio) | {j for j, a in outer.items() if a >= CONSENSUS})
        key = (len(members), sum(inner) + sum(outer[j] for j in members if j in outer))
        if best is None or key > best[0]:
            best = (key, members)
    return None if best is None else best[1]


def _repair_by_consensus(images, masks, cameras, holes, score, regions, notes=None, names=None):
    """Four or more views, some far outside the others' hull after step 5: the views outside the largest set
    that agree with one another (``_consensus``) are searched for again inside that set's hull, and kept when
    every view then agrees better. A hammer in the air, five views, two of whose silhouettes took brighter
    neighbours (held-out seed 1250): every view lay wholly outside the hull of the other four. Returns
    (masks, score, regions)."""
    n = len(masks)
    members = _consensus(masks, cameras)
    if members is None or len(members) == n:
        return masks, score, regions
    only = [m if j in members else None for j, m in enumerate(masks)]
    colours = _object_colours(images, masks, members)
    trial = list(masks)
    for h in (j for j in range(n) if j not in members):
        region = hull_region(only, cameras, h)
        redo = None if region is None else _segment_within(images[h], region, holes, colours)
        if redo is not None:
            trial[h] = redo
    score_t, regions_t = view_agreements(trial, cameras)
    if min(score_t) <= min(score) + 0.05:
        return masks, score, regions
    if notes is not None:
        label = names or list(range(n))
        notes.append(f"views {', '.join(repr(label[j]) for j in range(n) if j not in members)}: their silhouettes "
                     f"lay outside the visual hull of the views that agree with one another "
                     f"({', '.join(repr(label[j]) for j in members)}) and were searched for again inside it (every "
                     f"view now agrees to {min(score_t):.2f})")
    return trial, score_t, regions_t


# --- step 6: the silhouettes' colours checked against each other ----------------------------

COLOUR_AGREE = 0.5   # views whose silhouettes share less colour than this (mean over views) took different things
COLOUR_GAIN = 0.15   # the central colours' silhouettes replace them when they share this much more colour
CENTRAL_PIXELS = 3.0  # a colour is in a view's central ellipse with at least this many thumbnail pixels there


def colour_agreements(images, masks):
    """(V,) how much colour each view's silhouette shares with the others': the intersection of its colour
    histogram (brightness-tolerant, on the 320-pixel image) with the mean of the other views'. One object seen
    from several sides shares most of its colours (0.69-0.96 on the multi-part suite's realistic renders); views
    that took different clutter share little (0.1-0.4). Empty or single: zeros."""
    hists = [_view_colours(im, m) for im, m in zip(images, masks)]
    out = np.zeros(len(hists))
    for i, h in enumerate(hists):
        others = [g for j, g in enumerate(hists) if j != i and g is not None]
        if h is not None and others:
            out[i] = float(np.minimum(h, sum(others) / len(others)).sum())
    return out


def central_colours(thumbs):
    """(NC, NC, NI) per colour, the least over the views of the share of its pixels that lie in the central
    ellipse; 0 for a colour some view's centre lacks. The cameras look at the object, so its colours are near
    the centre in every view; a table's or a wall's spread over the whole image, and a clutter piece's colour
    is near the centre of one view only."""
    score = None
    for t in thumbs:
        bins = _colour_bins(t)
        inside = _ellipse_r2(*bins.shape) < CENTRAL
        there = _counts(bins, inside, _WIDE)
        share = np.where(there >= CENTRAL_PIXELS, there / np.maximum(_counts(bins, None, _WIDE), 1e-9), 0.0)
        score = share if score is None else np.minimum(score, share)
    return score


def segment_central_colours(images, holes="fill"):
    """Silhouettes from the colours every view has near its centre (``central_colours``): in each view the
    central pixels of the colours scoring at least half the best, the component nearest the centre, grown with
    the colours those starts share (step 3) and outlined at full resolution (step 4). None when no colour is
    near every view's centre."""
    works = [_resize_long(im, 320) for im in images]
    score = central_colours([_resize_long(w, 160) for w in works])
    if score is None or score.max() <= 0:
        return None
    starts = []
    for w in works:
        bins = _colour_bins(w)
        seed = (score.ravel()[bins] >= 0.5 * score.max()) & (_ellipse_r2(*bins.shape) < CENTRAL)
        starts.append((bins, _best_component(seed, _centre_prior(*bins.shape)) if seed.any() else seed))
    if not any(s.any() for _, s in starts):
        return None
    fg = sum(_histogram(b, s) for b, s in starts if s.any())
    fg = fg / fg.sum()
    masks = []
    for im, (bins, start) in zip(images, starts):
        work = _grow(start, bins, None, holes, fg_model=fg) if start.any() else start
        masks.append(_refine(im, work, None, holes) if work.any() else np.zeros(im.shape[:2], bool))
    return masks


def agree_in_colour(images, masks, cameras=None, holes="fill", names=None):
    """Step 6: views whose silhouettes share little colour (``colour_agreements`` under COLOUR_AGREE on average)
    took different things, step 5 cannot mend that when every view is wrong (a thin magenta T handle among
    clutter, the multi-part suite's seeds 1669 and 1685: each view took the larger clutter piece beside it, and step 5 made
    them agree). The views are then segmented again from the colours all of them have near their centre
    (``segment_central_colours``, then step 5), and those silhouettes kept when they share COLOUR_GAIN more
    colour and, with cameras, agree with one another as well. Three or more views (two views of one object may
    show it from sides that share little colour: 0.51 on the confidence suite's two-view scenes). Returns (the
    masks, None when they are the ones given, else the remarks on the new ones: step 5's on them, then this
    step's)."""
    if len(masks) < 3:
        return masks, None
    before = colour_agreements(images, masks)
    if before.mean() >= COLOUR_AGREE:
        return masks, None
    redo = segment_central_colours(images, holes)
    if redo is None:
        return masks, None
    notes = []
    redo = agree_across_views(images, redo, cameras, holes, notes, names)
    after = colour_agreements(images, redo)
    if after.mean() < before.mean() + COLOUR_GAIN:
        return masks, None
    if cameras is not None and len(cameras) == len(masks):
        if min(view_agreements(redo, cameras)[0]) < min(view_agreements(masks, cameras)[0]) - 0.02:
            return masks, None
    notes.append(f"the views' silhouettes shared little colour ({before.mean():.2f}: each took something else) and "
                 "were segmented again from the colours every view has near its centre (they now share "
                 f"{after.mean():.2f})")
    return redo, notes


# --- checks ------------------------------------------------------------------------------

@dataclass(frozen=True)
class SilhouetteWarning:
    view: str
    check: str       # "empty", "border", "parts", "size"
    message: str

    def __str__(self):
        return self.message


def check_silhouettes(masks, names, size_ratio=3.0, part_fraction=0.1):
    """Warnings about silhouettes that look wrong, each naming its view.

    masks : list of (H, W) bool; names : the views' names
    size_ratio : a silhouette whose area is more than this factor above or below the
        median of the other views' areas is reported
    part_fraction : a second connected part at least this fraction of the largest
        counts as "several large parts"
    Returns a list of SilhouetteWarning (``check`` is "empty", "border", "parts" or
    "size"); ``carve`` refuses views with an "empty" one.
    """
    out = []
    areas = [int(np.count_nonzero(m)) for m in masks]
    for name, m, area in zip(names, masks, areas):
        m = np.asarray(m, bool)
        if area == 0:
            out.append(SilhouetteWarning(name, "empty", f"view {name!r}: the silhouette is empty"))
            continue
        edge = np.concatenate([m[0], m[-1], m[:, 0], m[:, -1]])
        if edge.any():
            out.append(SilhouetteWarning(
                name, "border", f"view {name!r}: the silhouette touches the image border along "
                f"{int(edge.sum())} px (object cut off?)"))
        n, _, stats = _components(m)
        if n > 2:
            sizes = np.sort(stats[1:, cv2.CC_STAT_AREA])[::-1]
            big = int((sizes >= part_fraction * sizes[0]).sum())
            if big > 1:
                out.append(SilhouetteWarning(
                    name, "parts", f"view {name!r}: the silhouette has {big} large separate parts "
                    f"({', '.join(str(int(s)) for s in sizes[:big])} px)"))
    if len(masks) >= 2:
        for i, (name, area) in enumerate(zip(names, areas)):
            others = [a for j, a in enumerate(areas) if j != i and a > 0]
            if area == 0 or not others:
                continue
            ref = float(np.median(others))
            ratio = area / ref
            if ratio > size_ratio or ratio < 1 / size_ratio:
                out.append(SilhouetteWarning(
                    name, "size", f"view {name!r}: the silhouette's area ({area} px) is {ratio:.2g} times "
                    f"the median of the other views' ({ref:.0f} px)"))
    return out


# --- options ------------------------------------------------------------------------------

def method_options(method, options=None):
    """The full option dict for ``method`` (defaults filled in); unknown keys are an error."""
    if method not in METHODS:
        raise ShapesilError(f"unknown segmentation method {method!r} (choose from {', '.join(METHODS)})")
    options = {k: v for k, v in (options or {}).items() if v is not None}
    allowed = METHOD_OPTIONS[method] + COMMON_OPTIONS
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ShapesilError(f"method {method!r} has no option {', '.join(map(repr, unknown))} "
                            f"(its options: {', '.join(sorted(allowed))})")
    for k, v in options.items():  # numpy integers are whole numbers too
        if isinstance(v, np.integer):
            options[k] = int(v)
    chosen = from_mapping(SegmentOptions, {**options, "method": method}, "segment")
    return chosen.method_options()


def segment_images(images, method="auto", options=None, backgrounds=None, names=None, progress=None, cameras=None):
    """Segment a list of BGR images with ``method``; returns (masks, notes).

    ``notes`` are remarks per image (e.g. the color method's seed falling off the
    object), as strings naming the image by ``names`` (default: its index).
    ``progress`` is an optional callback(i, n, name) after each image. ``cameras``
    [(Camera, world_from_camera)] per image lets ``auto`` check the views against
    each other (step 5, ``agree_across_views``; three or more views).
    """
    opts = method_options(method, options)
    names = names or [str(i) for i in range(len(images))]
    notes = []
    if backgrounds is not None and method != "auto":
        raise ShapesilError("a background image is only used by the auto method")

    def tick(i, n):
        if progress:
            progress(i, n, names[i - 1])

    if method == "auto":
        masks = segment_auto(images, backgrounds, opts["holes"], tick)
        step5 = []
        masks = agree_across_views(images, masks, cameras, opts["holes"], step5, names)
        redone = None
        if backgrounds is None:  # (the difference to an empty scene finds the object without the colours' help)
            masks, redone = agree_in_colour(images, masks, cameras, opts["holes"], names)
        notes += step5 if redone is None else redone
    else:
        masks = []
        for i, (name, im) in enumerate(zip(names, images)):
            if method == "color":
                m, info = segment_color(im, opts["hue_low"], opts["hue_high"], opts["sat_min"], opts["flood_range"])
                notes += [f"view {name!r}: {n}" for n in info["notes"]]
            else:
                m = segment_nonblack(im, opts["nonblack_threshold"])
            masks.append(m)
            tick(i + 1, len(images))
    masks = [postprocess(m, opts["dilate"], opts["erode"]) for m in masks]
    return masks, notes


# --- files -----------------------------------------------------------------------------------

def log_segment(method, names, masks, notes, seconds):
    """-v: what the segmentation decided and how long it took; -vv: each view's silhouette."""
    log.info("segment: %d silhouette(s) by %s, %d remark(s)%s, %.0f ms", len(masks), method, len(notes),
             "" if not notes else f" ({notes[0]}{' ...' if len(notes) > 1 else ''})", 1000 * seconds)
    for name, m in zip(names, masks):
        ys, xs = np.nonzero(m)
        box = f"x {xs.min()}-{xs.max()}, y {ys.min()}-{ys.max()}" if len(xs) else "empty"
        log.debug("segment: view %r: %d px (%.1f%% of the frame), %s", name, len(xs), 100 * len(xs) / m.size, box)


def mask_filenames(names):
    """One distinct, filesystem-safe PNG name per view."""
    return safe_file_names(names, ".png")


def load_backgrounds(background, views):
    """Per-view background images from a file (all views) or a folder (<view name>.*)."""
    if background is None:
        return None
    path = Path(background)
    out = []
    if path.is_dir():
        for v in views:
            found = sorted(p for p in path.iterdir() if p.stem == v.name and p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"))
            if not found:
                raise ShapesilError(f"{path}: no background image for view {v.name!r} (expected {v.name}.png or .jpg)")
            out.append(read_image(found[0], f"view {v.name!r} background"))
    elif path.is_file():
        img = read_image(path, "background")
        out = [img] * len(views)
    else:
        raise ShapesilError(f"{path}: no such file or folder (background)")
    for v, img in zip(views, out):
        if (img.shape[1], img.shape[0]) != (v.camera.width, v.camera.height):
            raise ShapesilError(f"{background}: background is {img.shape[1]}x{img.shape[0]} but the camera of view {v.name!r} is "
                                f"{v.camera.width}x{v.camera.height}")
    return out


def run_segment(views_path, out_dir, options=None, overwrite=False, progress=None):
    """Read a views.json (or a capture folder holding one), write OUT_DIR.

    OUT_DIR receives ``<view>.png`` per view and ``views.json``: the input's views
    with ``silhouette`` pointing at the new PNGs, paths relative to the new file,
    every other key kept, the capture's truth carried on (``truth``, see
    ``viewset.truth_of``), and a top-level ``"segment"`` record of the method,
    options and warnings. The input is never modified; OUT_DIR appears only when
    complete. Returns (path of the new views.json, list of SilhouetteWarning and
    note strings). ``options`` is a SegmentOptions (default: its defaults).
    """
    out_dir = Path(out_dir)
    options = options or SegmentOptions()
    method, background = options.method, options.background
    opts = options.method_options()
    viewset = read_views(views_path)
    if not viewset.views:
        raise ShapesilError(f"{viewset.path}: has no views")
    check_output(out_dir, overwrite, folder=True, inputs=viewset.files() + ([background] if background else []),
                 command="segment")
    images = []
    for v in viewset.views:
        if v.image is None:
            raise ShapesilError(f"{viewset.path}: view {v.name!r} has no image to segment")
        images.append(v.load_image())
    backgrounds = load_backgrounds(background, viewset.views)
    if backgrounds is not None and method != "auto":
        raise ShapesilError("--background is only used by the auto method")
    names = [v.name for v in viewset.views]
    log.info("segmenting %d view(s) of %s with method %s", len(images), viewset.path, method)
    t0 = time.perf_counter()
    masks, notes = segment_images(images, method, opts, backgrounds, names, progress, cameras_of(viewset))
    log_segment(method, names, masks, notes, time.perf_counter() - t0)
    warnings = check_silhouettes(masks, names)
    files = mask_filenames(names)
    with atomic_dir(out_dir, overwrite, command="segment") as tmp:
        new_views = []
        for v, m, fname in zip(viewset.views, masks, files):
            write_mask(tmp / fname, m)
            new_views.append(View(v.name, v.camera, v.world_from_camera, v.image, out_dir / fname, dict(v.extra)))
        extra = dict(viewset.extra)
        record = {"method": method, "options": opts, "source": rel(viewset.path, out_dir)}
        if background is not None:
            record["background"] = rel(background, out_dir)
        record["warnings"] = [str(w) for w in warnings] + list(notes)
        extra["segment"] = record
        write_views(tmp / "views.json", ViewSet(new_views, viewset.units, None, extra, truth=truth_of(viewset),
                                                support_plane=viewset.support_plane),
                    path_folder=out_dir)
    return out_dir / "views.json", list(warnings) + list(notes)
