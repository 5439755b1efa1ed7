"""The report's pictures: a view's close-up with its outlines and colours, the cloud's three
orthographic views, the batch histograms and thumbnails (see ``stages.report``)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stages.formats.superquadric_file import as_parts
from stages.geometry import superquadric as sq
from stages.geometry.outline import mask_outlines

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
    sil_polys = mask_outlines(silhouette) if silhouette is not None else []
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
