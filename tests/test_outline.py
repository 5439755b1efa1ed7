"""stages.geometry.outline: the superquadric's outline in a view against a brute-force oracle.

The oracle samples the surface densely from the superquadric's parametric form
(written here, not the product's mesh or support function), projects the points
through a plain pinhole, and takes their convex hull (scipy): for a convex solid
that hull is the outline.
"""

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from stages.errors import ShapesilError
from stages.geometry import superquadric as sq
from stages.geometry.camera_model import Camera
from stages.geometry.outline import outline_points, superquadric_outline
from stages.geometry.poses import invert, look_at

K = np.array([[1000.0, 0, 320], [0, 1000.0, 240], [0, 0, 1]])
CAMERA = Camera(640, 480, K, np.zeros(5))


def _spow(b, p):
    return np.sign(b) * np.abs(b) ** p


def oracle_outline(x, world_from_camera, n=1500):
    """(M, 2) pixel polygon: the convex hull of n x 2n projected parametric surface points."""
    eta = np.linspace(-np.pi / 2, np.pi / 2, n)[:, None]
    omega = np.linspace(-np.pi, np.pi, 2 * n)[None, :]
    (a1, a2, a3), (e1, e2) = x[0:3], x[3:5]
    local = np.stack([a1 * _spow(np.cos(eta), e1) * _spow(np.cos(omega), e2),
                      a2 * _spow(np.cos(eta), e1) * _spow(np.sin(omega), e2),
                      a3 * _spow(np.sin(eta), e1) * np.ones_like(omega)], axis=-1).reshape(-1, 3)
    p = local @ sq.rotation(x).T + x[8:11]
    T = invert(world_from_camera)
    pc = p @ T[:3, :3].T + T[:3, 3]
    uv = pc[:, :2] / pc[:, 2:3] * 1000.0 + [320.0, 240.0]
    return uv[ConvexHull(uv).vertices]


def _distance_to_polygon(points, poly):
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    out = np.empty(len(points))
    for i, p in enumerate(points):
        t = np.clip(((p - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-18), 0, 1)
        out[i] = np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1))
    return out


CASES = [(0.1, 0.1), (0.5, 1.0), (1.0, 1.0), (1.5, 0.3), (1.9, 1.9)]
VIEW = look_at(np.array([0.25, 0.12, 0.18]), np.zeros(3))


@pytest.mark.parametrize("e", CASES, ids=str)
def test_outline_lies_on_the_brute_force_outline(e):
    x = np.r_[0.06, 0.045, 0.03, e, 0.3, 0.5, 0.2, 0.0, 0.0, 0.0]
    truth = oracle_outline(x, VIEW)
    polys, _ = superquadric_outline(x, CAMERA, VIEW)
    assert len(polys) == 1
    ours = polys[0]
    # both ways: our points lie on the oracle's outline, and the oracle's on ours (measured: 0.039 px at most,
    # at the sharp corners of e = 0.1, where the oracle's own sampling is coarsest)
    assert _distance_to_polygon(ours[::5], truth).max() < 0.05
    assert _distance_to_polygon(truth[:: max(1, len(truth) // 500)], ours).max() < 0.05


def test_touching_points_are_extreme_in_their_directions():
    x = np.r_[0.05, 0.04, 0.03, 0.7, 1.2, 0.4, 0.9, -0.3, 0.01, -0.02, 0.0]
    k = 64
    touch = outline_points(x, invert(VIEW), k)
    truth = (oracle_outline(x, VIEW) - [320.0, 240.0]) / 1000.0
    t = (np.arange(k) + 0.5) * (2 * np.pi / k)
    u = np.column_stack([np.cos(t), np.sin(t)])
    # the support of the oracle's outline in each direction is reached at our touching point
    assert np.abs(np.einsum("ij,ij->i", touch, u) - (truth @ u.T).max(axis=0)).max() * 1000.0 < 0.01


def test_mask_is_the_oracle_outline_filled_away_from_its_edge():
    import cv2

    x = np.r_[0.06, 0.045, 0.03, 0.5, 1.0, 0.3, 0.5, 0.2, 0.0, 0.0, 0.0]
    truth = oracle_outline(x, VIEW, n=600).astype(np.float32).reshape(-1, 1, 2)
    _, mask = superquadric_outline(x, CAMERA, VIEW)
    # signed distance of every pixel centre to the oracle's outline (OpenCV's, > 0 inside)
    (c0, r0), (c1, r1) = truth.reshape(-1, 2).min(axis=0).astype(int) - 2, truth.reshape(-1, 2).max(axis=0).astype(int) + 3
    signed = np.array([[cv2.pointPolygonTest(truth, (float(c), float(r)), True) for c in range(c0, c1)]
                       for r in range(r0, r1)])
    far = np.abs(signed) > 0.1
    box = mask[r0:r1, c0:c1]
    assert box.sum() > 10_000 and box.sum() == mask.sum() and (box[far] == (signed[far] > 0)).all()


def test_a_superquadric_reaching_behind_the_camera_is_refused():
    x = np.r_[0.5, 0.5, 0.5, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]   # the camera is 0.33 m from its centre
    for e in (1.0, 2.5):
        x[3:5] = e
        with pytest.raises(ShapesilError, match="not entirely in front of the camera"):
            superquadric_outline(x, CAMERA, VIEW)


def test_touching_points_behind_the_camera_are_nan_without_a_warning():
    """A part reaching behind a camera (a several-part refinement's wild probe, a confidence check of
    such a union) has no outline there: those touching points are NaN, on purpose, and quietly (the
    suite turns warnings into errors; the bench had printed numpy's)."""
    x = np.r_[0.5, 0.5, 0.5, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]   # the camera inside the solid's reach
    pts = outline_points(x, invert(VIEW), 64)
    assert pts.shape == (64, 2) and np.isnan(pts).any()
    assert np.isfinite(pts[~np.isnan(pts).any(axis=1)]).all()
