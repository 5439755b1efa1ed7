"""How far outside a silhouette a point of a view's normalized image plane lies, in pixels.

The union refinement (``stages.parts``) measures the silhouette's boundary points against the
union's outline; this field measures the other way, the union's outline against the silhouette,
so that a part reaching past the silhouette (a stool's leg drawn out along a ghost of the visual
hull) costs what it covers outside.
"""

from __future__ import annotations

import cv2
import numpy as np


class OutsideField:
    """The distance (pixels) from a point of the undistorted normalized plane to the silhouette
    ``mask`` (H, W) bool of ``camera``: 0 inside, growing outside, with its gradient.

    Sampled on a grid of one-pixel steps (1 / focal) over the silhouette's box padded by
    ``pad`` of its diagonal (and 8 pixels); beyond the grid the distance grows as the distance
    to the grid's nearest point."""

    def __init__(self, mask, camera, pad=0.35):
        mask = np.asarray(mask, bool)
        rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
        self.f = float(camera.focal)
        self.step = 1.0 / self.f
        self.empty = len(rows) == 0   # nothing to be outside of: every point costs nothing
        if self.empty:
            return
        margin = pad * float(np.hypot(rows[-1] - rows[0], cols[-1] - cols[0])) + 8.0
        x0, x1, y0, y1 = cols[0] - margin, cols[-1] + margin, rows[0] - margin, rows[-1] + margin
        t = np.linspace(0.0, 1.0, 33)
        edge = np.concatenate([np.column_stack([x0 + t * (x1 - x0), np.full_like(t, y0)]),
                               np.column_stack([x0 + t * (x1 - x0), np.full_like(t, y1)]),
                               np.column_stack([np.full_like(t, x0), y0 + t * (y1 - y0)]),
                               np.column_stack([np.full_like(t, x1), y0 + t * (y1 - y0)])])
        q = camera.pixels_to_normalized(edge)
        lo, hi = q.min(axis=0), q.max(axis=0)
        nx, ny = (np.ceil((hi - lo) / self.step).astype(int) + 1).tolist()
        inside = grid_cells_inside(mask, camera, lo, self.step, (nx, ny))
        # distance to the nearest inside cell, less half a cell: the outline runs midway between
        D = cv2.distanceTransform((~inside).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        self.D = np.maximum(D - 0.5, 0.0).astype(float) if inside.any() else np.zeros_like(D, float)
        self.origin = lo
        self.gy, self.gx = np.gradient(self.D)   # pixels per cell = pixels per pixel
        self._stack = np.stack([self.D, self.gx, self.gy], axis=-1)   # sampled at once (one set of weights)

    def __call__(self, q):
        """(distance (N,) pixels, gradient (N, 2) pixels per normalized unit) at (N, 2) normalized
        points; NaN points give 0 and no gradient."""
        q = np.asarray(q, float).reshape(-1, 2)
        if self.empty:
            return np.zeros(len(q)), np.zeros((len(q), 2))
        good = np.isfinite(q).all(axis=1)
        c = np.where(good[:, None], (q - self.origin) / self.step, 0.0)
        ny, nx = self.D.shape
        cc = np.column_stack([np.clip(c[:, 0], 0, nx - 1), np.clip(c[:, 1], 0, ny - 1)])
        beyond = c - cc
        both = sample_bilinear(self._stack, cc)
        d, g = _past_the_grid(both[:, 0], both[:, 1:], beyond, good)
        return d, g * self.f


class OutsideFields:
    """Several views' ``OutsideField`` sampled in one call: ``self(q, which)`` gives what field ``which[i]``
    gives at ``q[i]``, the same numbers. The union refinement samples every view's outline at every evaluation,
    a few hundred points, where a call a view cost more than the sampling (its grids are kept here, in one
    array; the fields themselves are not)."""

    def __init__(self, fields):
        self.empty = np.array([f.empty for f in fields])
        shapes = np.array([f.D.shape if not f.empty else (1, 1) for f in fields])
        self.ny, self.nx = shapes[:, 0], shapes[:, 1]
        self.start = np.concatenate([[0], np.cumsum(self.ny * self.nx)[:-1]])
        self.origin = np.array([f.origin if not f.empty else (0.0, 0.0) for f in fields], float).reshape(-1, 2)
        self.step = np.array([f.step for f in fields])
        self.f = np.array([f.f for f in fields])
        self.grid = np.concatenate([f._stack.reshape(-1, 3) if not f.empty else np.zeros((1, 3)) for f in fields]) \
            if fields else np.zeros((0, 3))

    def __call__(self, q, which):
        """(distance (N,) pixels, gradient (N, 2) pixels per normalized unit) at (N, 2) normalized points,
        point i in the view of field ``which[i]`` (N,); as ``OutsideField.__call__``."""
        q = np.asarray(q, float).reshape(-1, 2)
        w = np.asarray(which)
        good = np.isfinite(q).all(axis=1) & ~self.empty[w]
        c = np.where(good[:, None], (q - self.origin[w]) / self.step[w][:, None], 0.0)
        nx, ny = self.nx[w], self.ny[w]
        cc = np.column_stack([np.clip(c[:, 0], 0, nx - 1), np.clip(c[:, 1], 0, ny - 1)])
        beyond = c - cc
        x0 = np.clip(np.floor(cc[:, 0]).astype(int), 0, np.maximum(nx - 2, 0))
        y0 = np.clip(np.floor(cc[:, 1]).astype(int), 0, np.maximum(ny - 2, 0))
        x1, y1 = np.minimum(x0 + 1, nx - 1), np.minimum(y0 + 1, ny - 1)
        fx, fy = (cc[:, 0] - x0)[:, None], (cc[:, 1] - y0)[:, None]
        row0, row1 = self.start[w] + y0 * nx, self.start[w] + y1 * nx
        g = self.grid
        both = (g[row0 + x0] * (1 - fx) * (1 - fy) + g[row0 + x1] * fx * (1 - fy)
                + g[row1 + x0] * (1 - fx) * fy + g[row1 + x1] * fx * fy)
        d, grad = _past_the_grid(both[:, 0], both[:, 1:], beyond, good)
        return d, grad * self.f[w][:, None]


def _past_the_grid(d, g, beyond, good):
    """The samples' distances (N,) and gradients (N, 2), in place, for samples ``beyond`` (N, 2) cells past the
    grid's edge (the distance grows by as much, the gradient points away) and those not ``good`` (lost, or in an
    empty field: 0 and no gradient). Returns (d, g)."""
    out = np.linalg.norm(beyond, axis=1)
    far = out > 0
    d[far] += out[far]
    g[far] = beyond[far] / out[far, None]
    d[~good] = 0.0
    g[~good] = 0.0
    return d, g


TIE_PX = 1e-3   # pixels from halfway between two pixel centres: too near for a float32 map


def grid_cells_inside(mask, camera, origin, step, size):
    """(ny, nx) bool: whether the cell centres origin + step (i, j) (undistorted normalized plane, ``size`` =
    (nx, ny)) fall, through ``camera``'s lens and intrinsics, on a pixel of ``mask`` (H, W) bool (the nearest
    pixel centre; outside the image: no).

    OpenCV's undistortion map does the lens for every cell (a virtual pinhole camera with focal 1 / step whose
    pixels are the cells), ten times as fast as the model's own ``normalized_to_pixels`` on the half a million
    cells of a grasp-scale silhouette's grid, where it took 50-100 ms a view (5-10 % of a reconstruction). That
    map ignores K's skew, added after it (u = fx x + s y + cx, with y = (v - cy) / fy), and holds float32: the
    cells within TIE_PX of halfway between two pixels are projected by the model, so every cell is the model's."""
    K = np.asarray(camera.K, float)
    f = 1.0 / step
    cells_K = np.array([[f, 0.0, -origin[0] * f], [0.0, f, -origin[1] * f], [0.0, 0.0, 1.0]])
    no_skew = K.copy()
    no_skew[0, 1] = 0.0
    mx, my = cv2.initUndistortRectifyMap(no_skew, np.asarray(camera.dist, float), None, cells_K,
                                         (int(size[0]), int(size[1])), cv2.CV_32FC1)
    if K[0, 1] != 0.0:
        mx = (mx + K[0, 1] * (my - K[1, 2]) / K[1, 1]).astype(np.float32)
    mask = np.asarray(mask, bool)
    got = cv2.remap(mask.astype(np.uint8), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=0).astype(bool)
    # the map is float32 (3e-5 px at 1000 px): a centre that close to halfway between two pixels is projected again
    # by the model itself (a tuning drill's cell at 551.499996 px had gone to the other pixel, and its union then
    # to another local minimum: IoU 0.97 -> 0.84)
    near = (np.abs(mx - np.floor(mx) - 0.5) < TIE_PX) | (np.abs(my - np.floor(my) - 0.5) < TIE_PX)
    rows, cols = np.nonzero(near)
    if len(rows):
        q = np.column_stack([origin[0] + step * cols, origin[1] + step * rows])
        px = np.rint(camera.normalized_to_pixels(q)).astype(np.int64)
        H, W = mask.shape
        ok = (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
        got[rows, cols] = False
        got[rows[ok], cols[ok]] = mask[px[ok, 1], px[ok, 0]]
    return got


def sample_bilinear(field, xy):
    """Bilinear samples (N,) of a grid ``field`` (H, W) at (N, 2) points (x, y) in cell units (cell centres
    at integers), each within [0, W - 1] x [0, H - 1]; (N, C) of a stack of C grids (H, W, C)."""
    h, w = field.shape[:2]
    x0 = np.clip(np.floor(xy[:, 0]).astype(int), 0, max(w - 2, 0))
    y0 = np.clip(np.floor(xy[:, 1]).astype(int), 0, max(h - 2, 0))
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = xy[:, 0] - x0, xy[:, 1] - y0
    if field.ndim == 3:
        fx, fy = fx[:, None], fy[:, None]
    return (field[y0, x0] * (1 - fx) * (1 - fy) + field[y0, x1] * fx * (1 - fy)
            + field[y1, x0] * (1 - fx) * fy + field[y1, x1] * fx * fy)
