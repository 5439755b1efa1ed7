"""The report's outlines: the superquadric's outline in a view (``stages.geometry.outline``),
the silhouette's, and how well they agree (IoU, outline distances in pixels).

See ``stages.report`` for what the pictures show."""

from __future__ import annotations

import numpy as np

from stages.formats.superquadric_file import as_parts
from stages.geometry.masks import mask_iou
from stages.geometry.outline import superquadric_outline
from stages.geometry.silhouette_field import sample_bilinear

def projected_outline(x, camera, world_from_camera, resolution=128):
    """The superquadric's outline in a view: a list of closed (M, 2) polygons in pixels.

    ``stages.geometry.outline.superquadric_outline``: convex (e1, e2 < 2), the touching
    points of its support planes, densified to 1-pixel steps in the undistorted plane
    before the lens distortion is applied; non-convex, the boundary of the union of the
    projected triangles, traced through boundary pixel centres. Raises
    ShapesilError when the superquadric is not entirely in front of the camera.
    """
    return superquadric_outline(x, camera, world_from_camera, resolution)[0]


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
    return np.abs(sample_bilinear(field, pts))


def outline_agreement(x, view, silhouette, resolution=128):
    """How well the superquadric's outline agrees with one silhouette: a dict of
    IoU (pixels), mean / 95th percentile / max outline distance (pixels)."""
    polys, mask = superquadric_outline(x, view.camera, view.world_from_camera, resolution)
    d = boundary_distances(polys, silhouette)
    return {
        "iou": mask_iou(mask, silhouette),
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
    projs = [superquadric_outline(x, view.camera, view.world_from_camera, resolution) for x in X]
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
    d = boundary_distances(boundary, silhouette)
    agr = {"iou": mask_iou(mask, silhouette),
           "outline_mean_px": float(d.mean()) if len(d) else None,
           "outline_p95_px": float(np.percentile(d, 95)) if len(d) else None,
           "outline_max_px": float(d.max()) if len(d) else None}
    return polys, part_of, agr


def view_outline(x, view, silhouette, resolution=128):
    """(superquadric outline polygons in image pixels, agreement dict; empty without
    a silhouette). Raises ShapesilError when the superquadric is not in front of
    the camera."""
    if silhouette is not None:
        agr, polys = outline_agreement(x, view, silhouette, resolution)
        return polys, agr
    return projected_outline(x, view.camera, view.world_from_camera, resolution), {}
