"""Exact scanline rasterisation of polygons and triangles into boolean masks.

A pixel belongs to a shape when its centre lies inside it (pixel (0, 0) is the
centre of the top-left pixel, as in OpenCV). Shapes are unioned: every polygon is
counted with positive orientation and a pixel is set where the coverage count is
non-zero. Used by the simulator for exact silhouettes and by ``report`` and
``refine`` to draw a superquadric's outline.
"""

from __future__ import annotations

import numpy as np


def _edges_to_mask(x0, y0, x1, y1, sign, width, height):
    """Accumulate signed edge crossings at pixel-centre rows into a coverage mask."""
    ylo, yhi = np.minimum(y0, y1), np.maximum(y0, y1)
    r0 = np.clip(np.ceil(ylo), 0, height).astype(np.int64)
    r1 = np.clip(np.ceil(yhi), 0, height).astype(np.int64)  # rows r with ylo <= r < yhi
    counts = np.maximum(r1 - r0, 0)
    total = int(counts.sum())
    if total == 0:
        return np.zeros((height, width), dtype=bool)
    idx = np.repeat(np.arange(len(x0)), counts)
    starts = np.repeat(r0, counts)
    offsets = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    rows = starts + offsets
    ex0, ey0, ex1, ey1 = x0[idx], y0[idx], x1[idx], y1[idx]
    xs = ex0 + (rows - ey0) * (ex1 - ex0) / (ey1 - ey0)
    cols = np.ceil(xs)
    keep = cols < width
    cols = np.clip(cols[keep], 0, width).astype(np.int64)
    rows = rows[keep]
    w = (np.where(ey1 > ey0, 1.0, -1.0) * sign[idx])[keep]
    diff = np.bincount(rows * (width + 1) + cols, weights=w, minlength=height * (width + 1))
    cover = np.cumsum(diff.reshape(height, width + 1)[:, :width], axis=1)
    return np.abs(cover) > 0.5


def _signed_area(poly):
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def fill_polygons(polygons, width, height):
    """(H, W) bool mask of the union of simple polygons, each (M, 2) in pixels (x, y).

    Polygons may overlap and have either orientation; each is counted once. Vertices that
    are not finite (an outline point of a solid reaching behind the camera is NaN) are left
    out, and the polygon is closed over the rest.
    """
    xs0, ys0, xs1, ys1, signs = [], [], [], [], []
    for poly in polygons:
        poly = np.asarray(poly, dtype=float).reshape(-1, 2)
        poly = poly[np.isfinite(poly).all(axis=1)]
        if len(poly) < 3:
            continue
        s = 1.0 if _signed_area(poly) >= 0 else -1.0
        nxt = np.roll(poly, -1, axis=0)
        xs0.append(poly[:, 0]); ys0.append(poly[:, 1]); xs1.append(nxt[:, 0]); ys1.append(nxt[:, 1])
        signs.append(np.full(len(poly), s))
    if not xs0:
        return np.zeros((height, width), dtype=bool)
    cat = np.concatenate
    return _edges_to_mask(cat(xs0), cat(ys0), cat(xs1), cat(ys1), cat(signs), width, height)


def fill_triangles(tri, width, height):
    """(H, W) bool mask of the union of triangles ``tri`` (T, 3, 2) in pixels."""
    tri = np.asarray(tri, dtype=float).reshape(-1, 3, 2)
    if len(tri) == 0:
        return np.zeros((height, width), dtype=bool)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    area2 = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    keep = np.abs(area2) > 1e-12
    tri, area2 = tri[keep], area2[keep]
    s = np.where(area2 >= 0, 1.0, -1.0)
    p = tri
    q = np.roll(tri, -1, axis=1)
    sign = np.repeat(s, 3)
    mask = _edges_to_mask(p[..., 0].ravel(), p[..., 1].ravel(), q[..., 0].ravel(), q[..., 1].ravel(), sign, width, height)
    return mask
