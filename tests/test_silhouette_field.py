"""The distance outside a silhouette in a view's normalized plane (the union refinement's other side)."""

import numpy as np
import pytest

from stages.geometry.camera_model import simple_camera
from stages.geometry.silhouette_field import OutsideField, OutsideFields, grid_cells_inside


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


@pytest.mark.parametrize("skew", [0.0, 3.5])
def test_the_grids_cells_are_inside_where_the_camera_model_projects_them_on_the_mask(skew):
    # OpenCV's undistortion map against the camera model's own projection of every cell, a distorted lens
    cam = simple_camera(1280, 960, 50, [-0.12, 0.03, 0.0008, -0.0004, 0.002])
    cam = type(cam)(cam.width, cam.height, cam.K + np.array([[0.0, skew, 0.0], [0, 0, 0], [0, 0, 0]]), cam.dist)
    v, u = np.mgrid[0:960, 0:1280]
    mask = ((u - 900.0) ** 2 / 2.0 + (v - 250.0) ** 2 <= 180.0 ** 2) | ((abs(u - 300) < 40) & (v > 500))
    step, origin, size = 1.0 / cam.focal, np.array([-0.75, -0.6]), (1500, 1150)
    got = grid_cells_inside(mask, cam, origin, step, size)
    gx, gy = np.meshgrid(origin[0] + step * np.arange(size[0]), origin[1] + step * np.arange(size[1]))
    px = np.rint(cam.normalized_to_pixels(np.column_stack([gx.ravel(), gy.ravel()]))).astype(int)
    ok = (px[:, 0] >= 0) & (px[:, 0] < 1280) & (px[:, 1] >= 0) & (px[:, 1] < 960)
    want = np.zeros(len(px), bool)
    want[ok] = mask[px[ok, 1], px[ok, 0]]
    want = want.reshape(size[1], size[0])
    assert 0.05 < want.mean() < 0.5 and 0.5 < ok.mean() < 0.95   # the grid reaches past the image's edges too
    assert np.array_equal(got, want)


def test_several_views_fields_sampled_at_once_give_each_fields_numbers(disc):
    cam, mask, field = disc
    ring = np.zeros_like(mask)
    ring[600:700, 100:400] = True
    fields = [field, OutsideField(ring, cam), OutsideField(np.zeros_like(mask), cam)]   # the last one empty
    rng = np.random.default_rng(4)
    q = np.vstack([cam.pixels_to_normalized(rng.uniform([-400, -300], [1700, 1300], (600, 2))),
                   [[np.nan, 0.0], [0.0, np.inf]], rng.normal(0, 40, (20, 2))])   # lost samples, far past the grids
    which = rng.integers(0, 3, len(q))
    d, g = OutsideFields(fields)(q, which)
    for i, f in enumerate(fields):
        di, gi = f(q[which == i])
        assert np.array_equal(d[which == i], di) and np.array_equal(g[which == i], gi)
    assert (d[which == 0] > 0).sum() > 100 and (d[which == 1] > 0).sum() > 100 and not d[which == 2].any()


def test_a_cell_a_hair_short_of_halfway_between_pixels_goes_where_the_camera_model_puts_it():
    # no lens: pixel x = f q + cx. Column 0's centre at 101.5 - 2e-6 px belongs to pixel 101 (the model's np.rint);
    # a float32 map holds it as 101.5, which rounds to even, 102
    cam = simple_camera(320, 240, 50)
    f, cx = cam.K[0, 0], cam.K[0, 2]
    mask = np.zeros((240, 320), bool)
    mask[:, 101] = True
    origin = np.array([(101.5 - 2e-6 - cx) / f, -0.1])
    got = grid_cells_inside(mask, cam, origin, 1.0 / f, (4, 20))
    assert got[:, 0].all() and not got[:, 1:].any()
