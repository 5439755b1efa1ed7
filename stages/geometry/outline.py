"""The superquadric's outline in a camera view, as polygons in pixels and as a mask.

A superquadric with exponents < 2 is convex, so its outline is traced by the planes
through the camera centre that touch it: for a direction u in the image plane, the
plane {p : u . p_xy = h p_z} (camera frame) that supports the solid touches it at one
point, found by Newton's method on h with the superquadric's support function
(``outline_points``); the projected touching points lie exactly on the outline. The
polygon of k of them is densified to 1-pixel steps in the undistorted image plane
and pushed through the lens distortion (``stages.geometry.camera_model``), so
distorted views are drawn right. A non-convex one (an exponent >= 2) is the outline
of the union of its projected mesh triangles, traced through boundary pixel centres.

The refinement (``stages.refine``) solves through the same Newton step
(``touching_points``) and adds the Jacobians and the cameras' corrections;
``refine.outline_polygon`` draws through ``outline_points``.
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


_TINY = 1e-12
CONVEX_E_MAX = 1.999      # exponents at or above 2 are not convex; the touching-point outline clamps them here
OUTLINE_POINTS = 1024     # touching points of a picture's outline (chords sag < 0.01 px on a 600 px object)


def support_point_local(m, a, e):
    """(h (N,), X (N, 3)): the support h(m) = max <m, q> of the local superquadric (sizes ``a``,
    exponents ``e`` < 2) for normals ``m`` (N, 3), and the point X where it is reached."""
    h, X, _, _ = support_with_grad(m, a, e)
    return h, X


def support_with_grad(m, a, e):
    """Support h(m) of the local superquadric and its derivatives (the refinement's Jacobian).

    m (N, 3) local normals; sizes ``a`` (3,) and exponents ``e`` (2,), or one row of each per normal
    ((N, 3), (N, 2): several superquadrics at once). Returns h (N,), dh/dm = the support point X*
    (N, 3), dh/da (N, 3), dh/de (N, 2).
    """
    return _support_grad(_support(m, a, e))


def _support(m, a, e):
    """h (N,), X (N, 3) and what ``_support_grad`` needs of them: Newton's steps on the outline need h and X
    only (the derivatives in a, e are a quarter of the work, and only the last step's are used)."""
    a = np.asarray(a)
    e = np.asarray(e)
    e1, e2 = e[..., 0], e[..., 1]
    q1, q2 = 2.0 / (2.0 - e1), 2.0 / (2.0 - e2)
    am = np.maximum(np.abs(m), _TINY)
    sm = np.where(m < 0, -1.0, 1.0)
    lx, ly, lz = np.log(am[:, 0] * a[..., 0]), np.log(am[:, 1] * a[..., 1]), np.log(am[:, 2] * a[..., 2])
    la = np.logaddexp(q2 * lx, q2 * ly) / q2
    Lh = np.logaddexp(q1 * la, q1 * lz) / q1
    tx, ty = np.exp(q2 * (lx - la)), np.exp(q2 * (ly - la))
    s1, s1z = np.exp(q1 * (la - Lh)), np.exp(q1 * (lz - Lh))
    h = np.exp(Lh)
    gx, gy, gz = s1 * tx, s1 * ty, s1z  # d Lh / d log|m_k|
    X = np.empty_like(m)
    X[:, 0] = h * gx / am[:, 0] * sm[:, 0]
    X[:, 1] = h * gy / am[:, 1] * sm[:, 1]
    X[:, 2] = h * gz / am[:, 2] * sm[:, 2]
    return h, X, (a, q1, q2, lx, ly, lz, la, Lh, tx, ty, s1, s1z, gx, gy, gz)


def _support_grad(support):
    """(h, X, dh/da (N, 3), dh/de (N, 2)) from ``_support``'s answer."""
    h, X, (a, q1, q2, lx, ly, lz, la, Lh, tx, ty, s1, s1z, gx, gy, gz) = support
    da = np.empty_like(X)
    da[:, 0], da[:, 1], da[:, 2] = h * gx / a[..., 0], h * gy / a[..., 1], h * gz / a[..., 2]
    de = np.empty((len(X), 2))
    de[:, 0] = h * (s1 * la + s1z * lz - Lh) * q1 / 2.0
    de[:, 1] = h * s1 * (tx * lx + ty * ly - la) * q2 / 2.0
    return h, X, da, de


def outline_directions(k):
    """(k, 2) unit directions in the image plane, evenly spread (half a step off the x axis)."""
    t = (np.arange(k) + 0.5) * (2 * np.pi / k)
    return np.column_stack([np.cos(t), np.sin(t)])


def to_local(v, R):
    """Vectors (N, 3) into the superquadric's frame: R^T v for one rotation (3, 3) or one per row (N, 3, 3)."""
    return v @ R if R.ndim == 2 else np.einsum("ni,nij->nj", v, R)


def to_world(X, R):
    """Local vectors (N, 3) back to world axes: R X, for one rotation (3, 3) or one per row (N, 3, 3)."""
    return X @ R.T if R.ndim == 2 else np.einsum("nij,nj->ni", R, X)


def touching_points(A, B, d, R, a, e, h_start=None, iterations=40):
    """The planes through the camera centre that support a superquadric, by Newton's method on h.

    A plane {p : n . p = 0} with n = A - h B (world axes, the camera at the origin) supports the
    solid (sizes ``a``, exponents ``e`` < 2, rotation ``R``, centre ``d`` relative to the camera; ``a``,
    ``e`` and ``R`` may also be one per row, (N, 3), (N, 2), (N, 3, 3): several solids at once)
    where g(h) = n . d + support(R^T n) = 0. ``A`` (N, 3) is Rcw^T (u, 0) for an image direction
    u, ``B`` (N, 3) is Rcw^T z. g is convex in h, so Newton from the centre's projection climbs
    monotonically to the root, and one step from any warm start ``h_start`` (N,) lands on that
    side too; a start whose step is not finite begins again from the centre.

    Returns h (N,), n (N, 3), and the support's value, point X (N, 3, local frame) and
    derivatives da (N, 3), de (N, 2) at n (``support_with_grad``), W = d + R X (N, 3): the
    touching point relative to the camera. Where the touching point is not in front of the
    camera (a solid reaching behind it, or a wild start) the outline has no support there: h
    is NaN (Newton's step over a slope clamped to -_TINY had thrown it to ~1e300).
    """
    h_centre = np.einsum("ij,ij->i", A, d) / np.maximum(np.einsum("ij,ij->i", B, d), _TINY)
    h = h_centre.copy() if h_start is None else np.where(np.isfinite(h_start), h_start, h_centre)
    with np.errstate(all="ignore"):
        at = None   # the support at the current h, once a step from it is below 1e-12: h stays there
        for _ in range(iterations):
            n = A - h[:, None] * B
            got = _support(to_local(n, R), a, e)
            W = d + to_world(got[1], R)
            g = np.einsum("ij,ij->i", n, d) + got[0]
            step = g / np.minimum(-np.einsum("ij,ij->i", B, W), -_TINY)   # g' = -depth of the touching point
            bad = ~np.isfinite(step)
            if bad.any():
                h = np.where(bad, h_centre, h - np.where(bad, 0.0, step))
                continue
            if np.abs(step).max(initial=0.0) < 1e-12:
                at = got
                break
            h = h - step
        if at is None:
            n = A - h[:, None] * B
            at = _support(to_local(n, R), a, e)
            W = d + to_world(at[1], R)
        hl, X, da, de = _support_grad(at)
        lost = ~(np.einsum("ij,ij->i", B, W) > _TINY)
        if lost.any():  # NaN on purpose from here: no warning for it
            h = np.where(lost, np.nan, h)
            n = A - h[:, None] * B
            hl, X, da, de = support_with_grad(to_local(n, R), a, e)
            W = d + to_world(X, R)
    return h, n, X, da, de, W


def outline_points(x, camera_from_world, k, iterations=40):
    """(k, 2) normalized (undistorted) image points where the planes through the camera centre
    that support superquadric ``x`` (11,) in ``outline_directions(k)`` touch it: points exactly on
    its outline, in order around it. Exponents are clamped to CONVEX_E_MAX. A touching point
    behind the camera (the solid reaches behind it) is NaN."""
    x = np.asarray(x, dtype=float)
    a, e = x[0:3], np.minimum(x[3:5], CONVEX_E_MAX)
    R = sq.rotation(x)
    Rcw = np.asarray(camera_from_world, float)[:3, :3]
    origin = -Rcw.T @ np.asarray(camera_from_world, float)[:3, 3]
    u = outline_directions(k)
    A = u[:, 0:1] * Rcw[0] + u[:, 1:2] * Rcw[1]     # Rcw^T (u, 0)
    B = np.broadcast_to(Rcw[2], A.shape)            # Rcw^T z
    d = np.broadcast_to(x[8:11] - origin, A.shape)  # the centre relative to the camera
    W = touching_points(A, B, d, R, a, e, iterations=iterations)[5]
    Xc = W @ Rcw.T
    return Xc[:, :2] / np.maximum(Xc[:, 2:3], _TINY)


def superquadric_outline(x, camera, world_from_camera, resolution=128, k=OUTLINE_POINTS):
    """(outline polygons, mask) of superquadric ``x`` (11,) seen by ``camera`` at ``world_from_camera``.

    polygons: a list of closed (M, 2) float64 polygons in (distorted) pixels; mask:
    (height, width) bool, the pixels whose centre the projection covers. Convex
    (e1, e2 < 2): the ``k`` touching points of ``outline_points``, densified to 1-pixel
    steps; non-convex: the outline of its mesh (``resolution``) triangles. Raises
    ShapesilError when the superquadric is not entirely in front of the camera.
    """
    x = np.asarray(x, dtype=float)
    camera_from_world = invert(world_from_camera)
    if x[3] < 2.0 and x[4] < 2.0:
        _check_in_front(x, camera_from_world)
        touch = outline_points(x, camera_from_world, k)
        polys = [camera.normalized_to_pixels(densify(touch, 1.0 / camera.focal))]
        return polys, fill_polygons(polys, camera.width, camera.height)
    V, F = sq.mesh(x, resolution=resolution)
    Vc = apply(camera_from_world, V)
    if Vc[:, 2].min() <= 1e-9 * max(1.0, float(np.abs(Vc).max())):
        raise ShapesilError("the superquadric is not entirely in front of the camera")
    xy = Vc[:, :2] / Vc[:, 2:3]
    mask = fill_triangles(camera.normalized_to_pixels(xy)[F], camera.width, camera.height)
    return mask_outlines(mask), mask


def in_front(x, camera_from_world):
    """Whether convex ``x`` (11,) lies entirely in front of the camera: its nearest point along the optical
    axis (from the support function) at depth > 0."""
    x = np.asarray(x, float)
    camera_from_world = np.asarray(camera_from_world, float)
    z = camera_from_world[2, :3]
    centre_depth = float(z @ x[8:11] + camera_from_world[2, 3])
    reach, _ = support_point_local((-z @ sq.rotation(x))[None], x[0:3], np.minimum(x[3:5], CONVEX_E_MAX))
    return bool(centre_depth - float(reach[0]) > 1e-9 * max(1.0, abs(centre_depth) + float(np.max(x[0:3]))))


def _check_in_front(x, camera_from_world):
    """ShapesilError unless convex ``x`` lies entirely in front of the camera (``in_front``)."""
    if not in_front(x, camera_from_world):
        raise ShapesilError("the superquadric is not entirely in front of the camera")
