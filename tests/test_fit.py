import numpy as np
import pytest
from click.testing import CliRunner

from shapesil_cli.main import cli
from stages.errors import ShapesilError
from stages.evaluate import evaluate_params
from stages.fit import FitOptions, cost_and_grad, fit_points
from stages.geometry import superquadric as sq
from stages.geometry.poses import make_transform, zyz_to_matrix
from stages.geometry.solids import Box, Cylinder, Ellipsoid, SuperquadricSolid
from stages.sim.scene_suite import random_rotation_deg


@pytest.mark.parametrize("w", [0.2, 1.0])
def test_analytic_gradient_matches_finite_differences(w):
    rng = np.random.default_rng(0)
    P = rng.normal(size=(300, 3)) * [1, 0.7, 0.5]
    R0 = zyz_to_matrix(0.3, 0.5, 0.2)
    th = np.array([0.9, 0.6, 0.45, 0.6, 1.3, 0.1, -0.2, 0.3, 0.05, -0.1, 0.02])
    _, g = cost_and_grad(th, P, R0, w)
    num = np.zeros(11)
    for k in range(11):
        d = np.zeros(11)
        d[k] = 1e-6
        num[k] = (cost_and_grad(th + d, P, R0, w)[0] - cost_and_grad(th - d, P, R0, w)[0]) / 2e-6
    assert np.abs(g - num).max() < 1e-6 * np.abs(num).max()


def surface_points(solid, n=2000, seed=0):
    """Points sampled uniformly on a solid's surface (from its fine mesh)."""
    V, F = solid.mesh(96)
    tri = V[F]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(F), n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    return tri[idx, 0] * (1 - s)[:, None] + tri[idx, 1] * (s * (1 - r2))[:, None] + tri[idx, 2] * (s * r2)[:, None]


def solids(seed):
    rng = np.random.default_rng(seed)
    T = make_transform(zyz_to_matrix(*np.radians(random_rotation_deg(rng))), rng.uniform(-1, 1, 3))
    return {
        "box": Box([0.6, 1.0, 1.8], T),
        "cylinder": Cylinder(0.5, 1.6, T),
        "ellipsoid": Ellipsoid([0.4, 0.7, 1.0], T),
        "superquadric": SuperquadricSolid(np.array([0.5, 0.8, 0.3, 0.5, 0.7, *np.radians(random_rotation_deg(rng)), 0.2, -0.3, 0.1])),
    }


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("kind, bar", [("box", 0.95), ("cylinder", 0.95), ("ellipsoid", 0.97), ("superquadric", 0.95)])
def test_converges_for_any_orientation_on_clean_surfaces(kind, bar, seed):
    solid = solids(seed)[kind]
    x, info = fit_points(surface_points(solid, seed=seed))
    ev = evaluate_params(x, solid, cells=300_000)
    assert ev["iou"] > bar, (kind, seed, ev["iou"], info)
    assert ev["centre_error_relative"] < 0.02
    assert 0.1 <= x[3] <= 2.0 and 0.1 <= x[4] <= 2.0


def test_units_do_not_change_the_result():
    solid = solids(1)["cylinder"]
    P = surface_points(solid)
    x_m, _ = fit_points(P)
    x_mm, _ = fit_points(P * 1000 + [880, -924, 865])
    assert np.allclose(x_mm[0:3], x_m[0:3] * 1000, rtol=1e-4)
    assert np.allclose(x_mm[3:5], x_m[3:5], atol=1e-4)
    assert np.allclose(x_mm[8:11], x_m[8:11] * 1000 + [880, -924, 865], atol=0.05)
    assert np.allclose(sq.rotation(x_mm), sq.rotation(x_m), atol=1e-4)


def test_bad_clouds():
    with pytest.raises(ShapesilError, match="at least 20 points"):
        fit_points(np.zeros((10, 3)))
    with pytest.raises(ShapesilError, match="NaN"):
        fit_points(np.full((30, 3), np.nan))
    with pytest.raises(ShapesilError, match="no extent"):
        fit_points(np.ones((30, 3)))


def test_fit_reports_diagnostics():
    x, info = fit_points(surface_points(solids(2)["box"]), FitOptions(outside_weight=0.2))
    assert info["converged"] and info["iterations"] > 0 and len(info["axis_trials"]) == 3
    assert info["options"]["outside_weight"] == 0.2 and info["options"]["e_min"] == 0.1


def test_fit_cli_with_and_without_views(tmp_path):
    import json

    from stages.sim.scene_suite import thesis_table1
    from stages.sim.simulate import scene_from_dict, simulate_capture

    simulate_capture(scene_from_dict(thesis_table1("cube", camera={"width": 480, "height": 360, "fov_deg": 50})), tmp_path / "cap")
    runner = CliRunner()
    assert runner.invoke(cli, ["carve", str(tmp_path / "cap"), "-o", str(tmp_path / "cloud.ply")]).exit_code == 0
    r = runner.invoke(cli, ["fit", str(tmp_path / "cloud.ply"), "-o", str(tmp_path / "thesis.json")])
    assert r.exit_code == 0, r.output
    thesis = json.loads(r.stdout)
    r = runner.invoke(cli, ["fit", str(tmp_path / "cloud.ply"), "--views", str(tmp_path / "cap" / "views.json"),
                            "-o", str(tmp_path / "refined.json")])
    assert r.exit_code == 0, r.output
    refined = json.loads(r.stdout)
    doc = json.loads((tmp_path / "refined.json").read_text())
    assert doc["fit"]["views"] == "cap/views.json" and "refine" in doc["fit"] and doc["quality"]["worst_view_iou"] > 0.97
    from stages.evaluate import run_evaluate

    e_t = run_evaluate(tmp_path / "thesis.json", tmp_path / "cap" / "truth.json")
    e_r = run_evaluate(tmp_path / "refined.json", tmp_path / "cap" / "truth.json")
    assert e_r["iou"] > e_t["iou"] and e_r["iou"] > 0.95
    assert thesis["parts"] != refined["parts"]


def test_large_clouds_are_subsampled_for_the_fit():
    solid = solids(3)["box"]
    P = surface_points(solid, n=30_000, seed=3)
    x, info = fit_points(P, FitOptions(max_points=5000))
    assert info["points"] == 30_000 and info["points_used"] == 5000
    assert info["subsampled"] == {"from": 30_000, "to": 5000, "rule": "uniform at random, seeded"}
    x_all, info_all = fit_points(P, FitOptions(max_points=30_000))
    assert info_all["subsampled"] is None
    a, b = evaluate_params(x, solid, cells=300_000)["iou"], evaluate_params(x_all, solid, cells=300_000)["iou"]
    assert abs(a - b) < 0.01 and a > 0.95
    heard = []
    fit_points(P, FitOptions(max_points=5000), progress=heard.append)
    assert heard[0] == "subsampled 30000 points to 5000" and heard[-1] == "axis choice 3/3 tried"
