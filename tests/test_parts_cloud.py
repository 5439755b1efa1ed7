"""Several parts from a cloud alone: ``fit CLOUD --parts auto|N`` without views (stages/parts_cloud.py).

Hull clouds are carved by the real carve from the multi-part suite's exact
silhouettes (five views, the object in the air); surface clouds are the depth
camera's (stages/sim/depth_camera.py) of the suite's true unions, from two
viewpoints. The truth is the union solid and the IoU is ``evaluate``'s. Seeds
400-401 of the suite, 402 for the L's depth cameras and 410-412 of the depth families, recorded in
bench/parts_seeds.md; the bars sit just below what these very runs measured
(everything is seeded).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from shapesil_cli.main import cli
from stages.carve import CarveOptions, carve_outlines, cloud_comment, prepare_outlines
from stages.evaluate import evaluate_params
from stages.fit import fit_points
from stages.fit_surface import fit_surface_points
from stages.formats.fileformats import read_cloud, write_ply
from stages.formats.solid_file import solid_from_dict
from stages.formats.viewset import View, ViewSet
from stages.geometry import superquadric as sq
from stages.parts import PartsOptions
from stages.parts_cloud import choose_cloud_parts, hull_occupancy, surface_pieces
from stages.sim.depth_camera import camera_at, case_cloud, depth_case, depth_cloud, write_depth_ply
from stages.sim.parts_suite import ideal_capture
from stages.sim.scene_suite import centred_orthogonal
from stages.sim.simulate import render_silhouette, scene_from_dict

CAMERA = {"width": 1280, "height": 960, "fov_deg": 50}
ONE_PART = {
    "box": {"type": "box", "size": [0.09, 0.05, 0.07], "pose": {"euler_zyz_deg": [25, 35, 0]}},
    "cylinder": {"type": "cylinder", "radius": 0.025, "height": 0.11, "pose": {"euler_zyz_deg": [40, 70, 0]}},
    "ellipsoid": {"type": "ellipsoid", "radii": [0.05, 0.035, 0.02], "pose": {"euler_zyz_deg": [10, 50, 30]}},
}


def carve(views, masks, plane=None):
    outlines, poses, _ = prepare_outlines(views, CarveOptions(), masks)
    points, info = carve_outlines(outlines, poses, CarveOptions(), plane=plane, exact=True)
    return points, info.sphere_centre


def suite_hull(seed, family, views=5):
    cap = ideal_capture(seed, family, views, "air")
    points, centre = carve(cap.views, cap.masks)
    return points, centre, cap.scene.solid


def solid_hull(obj):
    sc = scene_from_dict(centred_orthogonal(obj, 0.5, camera=CAMERA))
    views = ViewSet([View(n, sc.camera, T) for n, T in sc.poses], units="m")
    points, centre = carve(views, [render_silhouette(sc.solid, sc.camera, T) for _, T in sc.poses])
    return points, centre, sc.solid


def L_shape(s=0.15, t=0.04):  # two 4 x 4 x 15 cm bars (tests/test_parts.py's L)
    return {"type": "union", "parts": [
        {"type": "box", "size": [s, t, t], "pose": {"position": [0, 0, t / 2]}},
        {"type": "box", "size": [t, t, s], "pose": {"position": [(s - t) / 2, 0, s / 2]}}]}


def suite_surface(seed, family, views=2, outliers=0.0, solid=None):
    """Depth clouds of the suite's union (or ``solid``) from ``views`` viewpoints 0.6 m away, 20-50 deg up."""
    solid = solid or ideal_capture(seed, family, 3, "air").scene.solid
    rng = np.random.default_rng(seed)
    c = solid.centre
    az0, cams = rng.uniform(0, 360), []
    for i in range(views):
        az, el = np.radians(az0 + i * 360 / views + rng.uniform(-10, 10)), np.radians(rng.uniform(20, 50))
        cams.append(camera_at(c + 0.6 * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]), c))
    return depth_cloud(solid, cams, 20000, 0.001, outliers, rng=rng)


# measured: an L (two 4 x 4 x 15 cm bars) from two depth views, one part 0.000 (the surface fit fails on it) -> 2 parts
# 0.940; a mug from two, 0.955 -> 2 parts 0.956
L_SURFACE_BOUND, MUG_SURFACE_BOUND = 0.93, 0.95


def iou(X, solid):
    return evaluate_params(X, solid, cells=300_000)["iou"]


def hull_parts(points, centre, parts="auto"):
    x1, _ = fit_points(points)
    return x1, choose_cloud_parts(points, x1, "hull", fit_points, PartsOptions(parts=parts), centre=centre)


def surface_parts(cloud, parts="auto"):
    def fit_one(Q):
        return fit_surface_points(Q, cloud.viewpoints)

    x1, _ = fit_one(cloud.points)
    return x1, choose_cloud_parts(cloud.points, x1, "surface", fit_one, PartsOptions(parts=parts))


# --- the pieces --------------------------------------------------------------------------------------

def test_a_star_shaped_cloud_fills_to_its_solid():
    d = np.random.default_rng(0).normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    points = d * [0.05, 0.03, 0.02]           # an ellipsoid's surface, star-shaped about its centre
    hull = hull_occupancy(points, 32, centre=[0.0, 0.0, 0.0])
    idx = np.indices(hull.occupied.shape).reshape(3, -1).T
    q = hull.centres(idx) / [0.05, 0.03, 0.02]
    truth = (q ** 2).sum(axis=1) <= 1
    occ = hull.occupied.ravel()
    assert (occ & truth).sum() / (occ | truth).sum() > 0.85


def test_an_L_of_points_is_cut_into_its_two_bars():
    rng = np.random.default_rng(1)

    def box_surface(lo, hi, n):  # points on the faces of an axis-aligned box
        p = lo + rng.random((n, 3)) * (np.array(hi) - lo)
        axis = rng.integers(3, size=n)
        p[np.arange(n), axis] = np.where(rng.random(n) < 0.5, np.array(lo)[axis], np.array(hi)[axis])
        return p

    foot = box_surface([0, 0, 0], [0.15, 0.04, 0.04], 1500)
    upright = box_surface([0.11, 0, 0.04], [0.15, 0.04, 0.15], 1000)
    upright = upright[upright[:, 2] > 0.0405]  # the faces inside the union are not surface
    S = np.concatenate([foot, upright])
    parts = surface_pieces(S, 0.002, 3)
    assert len(parts) >= 2 and len(parts[1]) == 2
    in_foot = np.zeros(len(S), bool)
    in_foot[:len(foot)] = True
    a, b = parts[1]
    purity = max((in_foot[a].mean() + (~in_foot[b]).mean()) / 2, ((~in_foot[a]).mean() + in_foot[b].mean()) / 2)
    assert purity > 0.85


# --- one-part objects stay one part, at no cost ---------------------------------------------------------

@pytest.mark.parametrize("name", sorted(ONE_PART))
def test_a_hull_cloud_of_one_superquadric_stays_one_part(name):
    points, centre, _ = solid_hull(ONE_PART[name])
    x1, d = hull_parts(points, centre)
    assert len(d.parts) == 1 and d.info["chosen"] == 1 and "convex" in d.info["reason"]
    assert np.array_equal(d.parts[0], x1)


@pytest.mark.parametrize("kind", ["box", "cylinder", "ellipsoid"])
def test_a_surface_cloud_of_one_superquadric_stays_one_part(kind):
    for seed, outliers in ((410, False), (411, True)):
        case = depth_case(seed, kind, views=2)
        x1, d = surface_parts(case_cloud(case, outliers=outliers))
        assert len(d.parts) == 1 and d.info["chosen"] == 1, d.info
        assert d.info["unexplained"] < 0.01


# --- objects of two parts ------------------------------------------------------------------------------

# measured (seeds and conditions above): hull clouds, one part -> chosen parts: two balls 0.679 -> 0.940 (2),
# L bracket 0.330 -> 0.453 (2), mug 0.824 -> 0.877 (3: the carved hull of a mug is three convex pieces to this rule)
@pytest.mark.slow
@pytest.mark.parametrize("family, seed, count, bound, one_below", [
    ("two balls", 400, 2, 0.93, 0.70), ("L bracket", 400, 2, 0.44, 0.34), ("mug", 400, 3, 0.86, 0.83)])
def test_hull_clouds_of_objects_of_several_parts(family, seed, count, bound, one_below):
    points, centre, solid = suite_hull(seed, family)
    x1, d = hull_parts(points, centre)
    k_iou, one_iou = iou(d.parts, solid), iou(x1, solid)
    print(f"\n{family} hull: {len(d.parts)} parts, IoU {one_iou:.3f} -> {k_iou:.3f}")
    assert len(d.parts) == count, d.info
    assert k_iou > bound and one_iou < one_below
    assert d.info["tried"][0]["parts"] == 1 and "BIC" in d.info["rule"]


@pytest.mark.slow
def test_a_surface_cloud_of_an_L_is_two_parts():
    cloud = suite_surface(402, None, solid=solid_from_dict(L_shape()))
    x1, d = surface_parts(cloud)
    k_iou, one_iou = iou(d.parts, cloud.solid), iou(x1, cloud.solid)
    print(f"\nL bracket surface: {len(d.parts)} parts, IoU {one_iou:.3f} -> {k_iou:.3f}")
    assert len(d.parts) == 2, d.info
    assert k_iou > L_SURFACE_BOUND


@pytest.mark.slow
def test_fit_cli_on_a_depth_cloud_of_a_mug_finds_two_parts(tmp_path):
    cloud = suite_surface(400, "mug")
    write_depth_ply(tmp_path / "mug.ply", cloud)
    runner = CliRunner()
    r = runner.invoke(cli, ["fit", str(tmp_path / "mug.ply"), "--cloud", "surface", "--parts", "auto",
                            "-o", str(tmp_path / "mug.json")])
    assert r.exit_code == 0, r.output
    assert len(json.loads(r.stdout)["parts"]) == 2
    doc = json.loads((tmp_path / "mug.json").read_text())
    assert doc["format"] == "shapesil.superquadric/2" and len(doc["parts"]) == 2
    block = doc["fit"]["parts"]
    assert block["chosen"] == 2 and block["cloud_kind"] == "surface" and "auto" in block["rule"]
    assert [t["parts"] for t in block["tried"]][:2] == [1, 2]
    X = np.array([sq.params_to_vector(p["params"]) for p in doc["parts"]])
    print(f"\nmug surface: {len(X)} parts, IoU {iou(X, cloud.solid):.3f}")
    assert iou(X, cloud.solid) > MUG_SURFACE_BOUND
    assert doc["volume"] == pytest.approx(sq.union_volume(X), rel=1e-6)


@pytest.mark.slow
def test_parts_1_is_todays_fit(tmp_path):
    cloud = suite_surface(401, "mug")
    write_depth_ply(tmp_path / "mug.ply", cloud)
    r = CliRunner().invoke(cli, ["fit", str(tmp_path / "mug.ply"), "--parts", "1", "-o", str(tmp_path / "one.json")])
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "one.json").read_text())
    points, _, viewpoints = read_cloud(tmp_path / "mug.ply")
    x, _ = fit_surface_points(points, viewpoints)   # today's one superquadric, directly on what fit reads
    assert len(doc["parts"]) == 1 and "parts" not in doc["fit"]
    assert sq.params_to_vector(doc["parts"][0]["params"]) == pytest.approx(sq.canonical(x), rel=0, abs=1e-15)


@pytest.mark.slow
def test_parts_3_forces_three_even_on_a_box(tmp_path):
    sc = scene_from_dict(centred_orthogonal(ONE_PART["box"], 0.5, camera=CAMERA))
    views = ViewSet([View(n, sc.camera, T) for n, T in sc.poses], units="m")
    outlines, poses, _ = prepare_outlines(views, CarveOptions(), [render_silhouette(sc.solid, sc.camera, T)
                                                                  for _, T in sc.poses])
    points, info = carve_outlines(outlines, poses, CarveOptions(), exact=True)
    write_ply(tmp_path / "box.ply", points, [cloud_comment(info, units="m")])
    r = CliRunner().invoke(cli, ["fit", str(tmp_path / "box.ply"), "--parts", "3", "-o", str(tmp_path / "three.json")])
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "three.json").read_text())
    block = doc["fit"]["parts"]
    assert len(doc["parts"]) == 3 and block["reason"] == "forced" and block["cloud_kind"] == "hull"
    assert block["rule"] == "forced: --parts 3" and "+ 3 parts" in doc["fit"]["method"]


def test_a_bad_parts_value_is_a_usage_error(tmp_path):
    case = depth_case(412, "box", views=2)
    write_depth_ply(tmp_path / "box.ply", case_cloud(case))
    r = CliRunner().invoke(cli, ["fit", str(tmp_path / "box.ply"), "--parts", "two", "-o", str(tmp_path / "x.json")])
    assert r.exit_code == 2
    assert "expected 'auto' or a whole number" in r.output and "--parts" in r.output
    assert not (tmp_path / "x.json").exists()
