"""The superquadric's outline in a camera view, as polygons in pixels and as a mask.

A superquadric with exponents <= 2 is convex, so its outline is the convex hull of
its projected surface: the hull of the mesh's vertices in the undistorted image
plane, densified to 1-pixel steps and pushed through the lens distortion
(``stages.geometry.camera_model``), so distorted views are drawn right. A
non-convex one (an exponent > 2) is the outline of the union of its projected
triangles, traced through boundary pixel centres.
"""

from __future__ import annotations

import numpy as np

from stages.errors import ShapesilError
from stages.geometry import superquadric as sq
from stages.geometry.poses import apply, invert
from stages.geometry.rasterize import fill_polygons, fill_triangles


def densify(poly, step):
    """Closed polygon (M, 2) with extra points so no edge is longer than ``step``."""
    nxt = np.roll(poly, -1, axis=0)
    n = np.maximum(1, np.ceil(np.linalg.norm(nxt - poly, axis=1) / step).astype(int))
    t = np.concatenate([np.arange(k) / k for k in n])
    idx = np.repeat(np.arange(len(poly)), n)
    return poly[idx] + (nxt[idx] - poly[idx]) * t[:, None]


def mask_outlines(mask):
    """Outer and hole boundaries of a bool mask as a list of (M, 2) pixel polygons."""
    import cv2

    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    return [c.reshape(-1, 2).astype(float) for c in contours if len(c) >= 2]


def superquadric_outline(x, camera, world_from_camera, resolution=128):
    """(outline polygons, mask) of superquadric ``x`` (11,) seen by ``camera`` at ``world_from_camera``.

    polygons: a list of closed (M, 2) float64 polygons in (distorted) pixels; mask:
    (height, width) bool, the pixels whose centre the projection covers. Exact up to
    the mesh ``resolution``. Raises ShapesilError when the superquadric is not
    entirely in front of the camera.
    """
    from scipy.spatial import ConvexHull

    V, F = sq.mesh(x, resolution=resolution)
    Vc = apply(invert(world_from_camera), V)
    if Vc[:, 2].min() <= 1e-9 * max(1.0, float(np.abs(Vc).max())):
        raise ShapesilError("the superquadric is not entirely in front of the camera")
    xy = Vc[:, :2] / Vc[:, 2:3]
    if x[3] <= 2.0 and x[4] <= 2.0:
        hull = xy[ConvexHull(xy).vertices]
        polys = [camera.normalized_to_pixels(densify(hull, 1.0 / camera.focal))]
        return polys, fill_polygons(polys, camera.width, camera.height)
    mask = fill_triangles(camera.normalized_to_pixels(xy)[F], camera.width, camera.height)
    return mask_outlines(mask), mask
