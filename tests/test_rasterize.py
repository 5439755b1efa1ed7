import numpy as np

from stages.geometry.rasterize import fill_polygons, fill_triangles


def circle(cx, cy, r, n=4000):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([cx + r * np.cos(t), cy + r * np.sin(t)])


def test_polygon_fill_selects_exactly_the_pixel_centres_inside():
    yy, xx = np.mgrid[0:480, 0:640]
    poly = circle(300.2, 200.7, 100.3)
    exact = (xx - 300.2) ** 2 + (yy - 200.7) ** 2 <= 100.3 ** 2
    for p in (poly, poly[::-1]):  # either orientation
        assert np.count_nonzero(fill_polygons([p], 640, 480) != exact) == 0


def test_union_of_overlapping_and_clipped_shapes():
    yy, xx = np.mgrid[0:480, 0:640]
    a, b = circle(300.2, 200.7, 100.3), circle(-20.0, 400.5, 90.0)[::-1]
    exact = ((xx - 300.2) ** 2 + (yy - 200.7) ** 2 <= 100.3 ** 2) | ((xx + 20) ** 2 + (yy - 400.5) ** 2 <= 90 ** 2)
    assert np.count_nonzero(fill_polygons([a, b, a + 0.0], 640, 480) != exact) == 0


def test_triangle_fan_equals_its_polygon():
    poly = circle(320.5, 240.25, 150.0, 300)
    c = np.array([320.5, 240.25])
    tri = np.stack([np.repeat(c[None], len(poly), 0), poly, np.roll(poly, -1, 0)], axis=1)
    assert np.array_equal(fill_triangles(tri, 640, 480), fill_polygons([poly], 640, 480))


def test_non_finite_vertices_are_left_out_and_the_polygon_closed_over_the_rest():
    """An outline point of a solid reaching behind the camera is NaN: without its vertex the
    polygon is drawn as the rest closes it, with no warning (the suite turns warnings into errors)."""
    poly = circle(320.5, 240.25, 150.0, 300)
    holed = poly.copy()
    holed[[10, 11, 200]] = np.nan
    holed[150] = np.inf
    keep = np.ones(len(poly), bool)
    keep[[10, 11, 150, 200]] = False
    assert np.array_equal(fill_polygons([holed], 640, 480), fill_polygons([poly[keep]], 640, 480))
    assert not fill_polygons([np.full((5, 2), np.nan)], 640, 480).any()
