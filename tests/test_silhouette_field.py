"""The distance outside a silhouette in a view's normalized plane (the union refinement's other side)."""

import numpy as np
import pytest

from stages.geometry.camera_model import simple_camera
from stages.geometry.silhouette_field import OutsideField


@pytest.fixture(scope="module")
def disc():
    cam = simple_camera(1280, 960, 50, [-0.1, 0.02, 0.0005, -0.0003, 0.0])
    v, u = np.mgrid[0:960, 0:1280]
    mask = (u - 700.0) ** 2 + (v - 400.0) ** 2 <= 100.0 ** 2
    return cam, mask, OutsideField(mask, cam)


def test_zero_inside_and_the_pixels_outside(disc):
    cam, mask, field = disc
    inside = cam.pixels_to_normalized(np.array([[700.0, 400.0], [780.0, 400.0], [700.0, 320.0]]))
    d, g = field(inside)
    assert d == pytest.approx(0.0, abs=1e-9) and not g.any()
    # 5, 20 and 60 pixels past the disc's edge, right, up and diagonally (the lens distortion in between)
    for step in (5.0, 20.0, 60.0):
        for direction in ([1.0, 0.0], [0.0, -1.0], [0.6, 0.8]):
            px = np.array([700.0, 400.0]) + (100.0 + step) * np.array(direction)
            d, g = field(cam.pixels_to_normalized(px[None]))
            assert d[0] == pytest.approx(step, abs=1.0 + 0.02 * step), (step, direction)
            # the gradient points away from the disc, about focal pixels per normalized unit
            assert g[0] @ np.array(direction) / np.linalg.norm(g[0]) > 0.97
            assert np.linalg.norm(g[0]) == pytest.approx(cam.focal, rel=0.12)


def test_beyond_its_grid_the_distance_keeps_growing(disc):
    cam, mask, field = disc
    # 900 focal-lengths' pixels right of the disc's edge in the normalized plane (the grid ends ~110 px out)
    far = cam.pixels_to_normalized(np.array([[800.0, 400.0]])) + [900.0 / cam.focal, 0.0]
    d, g = field(far)
    assert d[0] == pytest.approx(900.0, rel=0.03) and g[0, 0] > 0.95 * cam.focal
    d, g = field(np.array([[np.nan, 0.0]]))   # a sample behind the camera
    assert d[0] == 0.0 and not g.any()


def test_an_empty_silhouette_costs_nothing():
    cam = simple_camera(320, 240, 50)
    d, g = OutsideField(np.zeros((240, 320), bool), cam)(np.array([[0.0, 0.0], [0.2, 0.1]]))
    assert not d.any() and not g.any()
