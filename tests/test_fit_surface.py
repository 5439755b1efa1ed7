"""The surface fit (``stages/fit_surface.py``), its depth-camera test equipment and ``fit --cloud``.

The accuracy bars sit just below what ``bench/bench_surface_fit.py`` measured on the
same seeds (100-102 of the bench's 100-111), which were not used to tune the fit
(that was seeds 0-5).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from shapesil_cli.main import cli
from stages.errors import ShapesilError
from stages.evaluate import evaluate_params
from stages.fit_surface import (
    State,
    SurfaceFitOptions,
    cloud_kind,
    distance_terms,
    fibonacci_directions,
    fit_surface_points,
    log_volume,
    surface_samples,
)
from stages.formats.fileformats import ply_viewpoints, read_cloud, viewpoint_comment, write_ply
from stages.geometry import superquadric as sq
from stages.geometry.plane import horizontal
from stages.geometry.poses import make_transform
from stages.geometry.rotations import matrix_from_rotvec
from stages.geometry.solids import Box, Ellipsoid
from stages.reconstruct import _Progress
from stages.sim.depth_camera import (
    KINDS,
    camera_at,
    case_cloud,
    depth_case,
    depth_cloud,
    depth_suite,
    resting_case,
    sample_surface,
    visible,
    write_depth_ply,
)

CELLS = 1_000_000   # as the bench
SEEDS = range(100, 103)
# bench/bench_surface_fit.py on these seeds (the same clouds and fits: everything is seeded) measured
# one view: mean IoU 0.956, worst 0.841, outliers cost at most 0.025; two views: mean 0.9915, worst 0.983,
# outliers cost at most 0.001; standing on a table with --support-plane (seed 101): mean 0.985
ONE_VIEW_MEAN, ONE_VIEW_MIN, ONE_VIEW_OUTLIER_COST = 0.95, 0.83, 0.03
TWO_VIEWS_MEAN, TWO_VIEWS_MIN, TWO_VIEWS_OUTLIER_COST = 0.985, 0.975, 0.01
PLANE_MEAN = 0.98


def iou(x, solid):
    return evaluate_params(x, solid, cells=CELLS)["iou"]


# --- the residual and its derivatives ---------------------------------------------------------

STATE = State(matrix_from_rotvec(np.array([0.3, -0.2, 0.5])), np.log([0.9, 0.6, 1.2]), np.array([0.6, 1.3]),
              np.array([0.1, -0.2, 0.05]))


def numeric(f, st, eps=1e-6):
    cols = []
    for k in range(11):
        d = np.zeros(11)
        d[k] = eps
        cols.append((f(st.step(d, 0.01, 4.0)) - f(st.step(-d, 0.01, 4.0))) / (2 * eps))
    return np.stack(cols, axis=-1)


def test_distance_jacobian_matches_finite_differences():
    P = np.random.default_rng(0).normal(size=(60, 3))
    J = distance_terms(P, STATE.R, STATE.la, STATE.e, STATE.t)[3]
    num = numeric(lambda s: distance_terms(P, s.R, s.la, s.e, s.t, jac=False)[0], STATE)
    assert np.abs(J - num).max() < 1e-7 * np.abs(num).max()


def test_surface_samples_and_volume_derivatives_match_finite_differences():
    U = fibonacci_directions(50)
    Js = surface_samples(STATE.R, STATE.la, STATE.e, STATE.t, U)[3]
    num = numeric(lambda s: surface_samples(s.R, s.la, s.e, s.t, U, jac=False)[0], STATE)
    assert np.abs(Js - num).max() < 1e-7 * np.abs(num).max()
    lv, g = log_volume(STATE.la, STATE.e)
    assert math.exp(lv) == pytest.approx(sq.volume(*np.exp(STATE.la), *STATE.e), rel=1e-12)
    assert np.allclose(g, numeric(lambda s: np.array(log_volume(s.la, s.e)[0]), STATE), atol=1e-7)


def test_the_residual_is_the_distance_where_the_inside_outside_value_is_not():
    """Points 0.01 off an ellipsoid 10:1:1, along its normals: the residual is their distance at the side and at
    the end alike; the inside-outside value F^e1 - 1 is about ten times smaller at the end than at the side."""
    a = np.array([10.0, 1.0, 1.0])
    V = np.concatenate([fibonacci_directions(400), [[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0]]])
    s = V / np.sqrt(((V / a) ** 2).sum(axis=1, keepdims=True))            # on the ellipsoid, ends included
    n = s / a ** 2
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    P = s + 0.01 * n
    dr, c, _ = distance_terms(P, np.eye(3), np.log(a), np.array([1.0, 1.0]), np.zeros(3), jac=False)
    assert np.allclose(dr * c, 0.01, rtol=0.03)
    F = ((P / a) ** 2).sum(axis=1) - 1
    assert F.max() / F.min() > 9


# --- the depth camera (test equipment) ----------------------------------------------------------

def test_a_sphere_shows_the_cap_its_tangent_cone_cuts():
    """Visible fraction of a sphere of radius r seen from distance D: (1 - r/D) / 2 (the tangent cone's cap)."""
    c = np.array([0.5, 0.0, 0.2])
    sphere = Ellipsoid([0.05, 0.05, 0.05], make_transform(np.eye(3), c))
    P = sample_surface(sphere, 100_000, np.random.default_rng(0))
    for D in (0.3, 0.6):
        cam = camera_at(c + D * np.array([0.6, 0.8, 0.0]), c)
        assert visible(P, sphere, cam).mean() == pytest.approx((1 - 0.05 / D) / 2, abs=0.005)


def test_a_box_shows_its_front_faces_and_hides_its_back_faces():
    c = np.array([0.5, 0.0, 0.2])
    box = Box([0.05, 0.08, 0.12], make_transform(np.eye(3), c))
    cam = camera_at(c + 0.6 * np.array([1.0, 1.0, 1.0]) / math.sqrt(3), c)
    P = sample_surface(box, 60_000, np.random.default_rng(1))
    v = visible(P, box, cam)
    q = P - c
    for axis, half in enumerate((0.025, 0.04, 0.06)):
        front, back = np.abs(q[:, axis] - half) < 1e-9, np.abs(q[:, axis] + half) < 1e-9
        assert v[front].mean() > 0.995 and v[back].mean() < 0.02   # the back faces' points on the outline


def test_depth_noise_lies_along_the_rays_and_the_stray_points_in_the_box():
    case = depth_case(5, "ellipsoid", 1)
    clean = depth_cloud(case.solid, case.cameras, 4000, 0.0, rng=np.random.default_rng(3))
    noisy = depth_cloud(case.solid, case.cameras, 4000, 0.001, rng=np.random.default_rng(3))
    d = noisy.points - clean.points
    ray = clean.points - case.cameras[0].origin
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    along = np.einsum("ij,ij->i", d, ray)
    assert np.abs(d - along[:, None] * ray).max() < 1e-12
    assert np.std(along) == pytest.approx(0.001, rel=0.05)
    stray = depth_cloud(case.solid, case.cameras, 4000, 0.001, 0.10, rng=np.random.default_rng(3))
    assert stray.outlier.sum() == 400 and len(stray.points) == 4000
    inl = stray.points[~stray.outlier]
    mid, half = (inl.min(axis=0) + inl.max(axis=0)) / 2, (inl.max(axis=0) - inl.min(axis=0)) / 2
    assert np.all(np.abs(stray.points[stray.outlier] - mid) <= 1.5 * half + 1e-12)
    assert np.array_equal(stray.clean().points, inl)


def test_the_viewpoint_comment_round_trips(tmp_path):
    cloud = case_cloud(depth_case(1, "box", 2), n_points=500)
    write_depth_ply(tmp_path / "c.ply", cloud)
    pts, meta, views = read_cloud(tmp_path / "c.ply")
    assert meta["units"] == "m" and "carve" not in meta
    assert np.allclose(views, cloud.viewpoints, atol=1e-8) and np.allclose(pts, cloud.points, atol=1e-6)
    assert ply_viewpoints([viewpoint_comment([1, 2.5, -3e-4]), "other"], "x") == \
        (pytest.approx(np.array([[1, 2.5, -3e-4]])), ["other"])
    with pytest.raises(ShapesilError, match=r"x\.ply: malformed viewpoint comment"):
        ply_viewpoints(["shapesil viewpoint 1 2"], "x.ply")


# --- accuracy on seeds the fit was not tuned on (the bench's figures, just below) --------------

def suite_ious(views):
    rows = []
    for c in depth_suite(SEEDS, views):
        cloud = case_cloud(c)
        x, _ = fit_surface_points(cloud.points, cloud.viewpoints)
        row = {"case": c.name, "iou": iou(x, c.solid)}
        if c.outliers:
            clean = cloud.clean()
            row["clean"] = iou(fit_surface_points(clean.points, clean.viewpoints)[0], c.solid)
        rows.append(row)
    return rows


@pytest.mark.slow
def test_one_view_accuracy_and_outlier_cost():  # the issue: mean >= 0.80, outliers cost <= 0.03
    rows = suite_ious(1)
    ious = [r["iou"] for r in rows]
    assert np.mean(ious) > ONE_VIEW_MEAN and np.min(ious) > ONE_VIEW_MIN, rows
    gaps = [r["clean"] - r["iou"] for r in rows if "clean" in r]
    assert max(gaps) < ONE_VIEW_OUTLIER_COST, rows


@pytest.mark.slow
def test_two_views_accuracy_and_outlier_cost():  # the issue: mean >= 0.93, every case >= 0.85
    rows = suite_ious(2)
    ious = [r["iou"] for r in rows]
    assert np.mean(ious) > TWO_VIEWS_MEAN and np.min(ious) > TWO_VIEWS_MIN, rows
    gaps = [r["clean"] - r["iou"] for r in rows if "clean" in r]
    assert max(gaps) < TWO_VIEWS_OUTLIER_COST, rows


def test_metres_and_millimetres_give_the_same_solid():
    fits = {}
    for units in ("m", "mm"):
        case = depth_case(104, "superquadric", 1, outliers=True, units=units)
        cloud = case_cloud(case, n_points=6000)
        fits[units] = fit_surface_points(cloud.points, cloud.viewpoints)[0]
    m, mm = fits["m"], fits["mm"]
    assert np.allclose(mm[0:3], 1000 * m[0:3], rtol=1e-3) and np.allclose(mm[3:5], m[3:5], atol=1e-3)
    assert np.allclose(mm[8:11], 1000 * m[8:11], atol=0.05)
    assert np.abs(sq.rotation(mm) - sq.rotation(m)).max() < 1e-3


def test_the_support_plane_puts_the_hidden_underside_on_the_table():
    """Solids on the table z = 0 seen from above: with --support-plane the lowest point is on it."""
    with_plane, without = [], []
    for kind in ("box", "ellipsoid", "superquadric"):
        case = resting_case(101, kind, outliers=(101 + KINDS.index(kind)) % 2 == 1)   # as the bench
        cloud = case_cloud(case)
        x0 = fit_surface_points(cloud.points, cloud.viewpoints)[0]
        x1 = fit_surface_points(cloud.points, cloud.viewpoints, horizontal(0.0))[0]
        V, _ = sq.mesh(x1, resolution=64)
        assert abs(V[:, 2].min()) < 0.0005, (kind, V[:, 2].min())
        without.append(iou(x0, case.solid))
        with_plane.append(iou(x1, case.solid))
    assert np.mean(with_plane) > PLANE_MEAN and np.mean(with_plane) > np.mean(without), (with_plane, without)


def test_bad_clouds():
    with pytest.raises(ShapesilError, match="at least 20 points"):
        fit_surface_points(np.zeros((10, 3)))
    with pytest.raises(ShapesilError, match="NaN"):
        fit_surface_points(np.full((30, 3), np.nan))
    with pytest.raises(ShapesilError, match="no extent"):
        fit_surface_points(np.ones((30, 3)))
    with pytest.raises(ShapesilError, match="e_min"):
        fit_surface_points(np.random.default_rng(0).normal(size=(100, 3)), options=SurfaceFitOptions(e_min=1.5,
                                                                                                     e_max=1.0))


def test_large_clouds_are_subsampled_and_say_so():
    case = depth_case(2, "cylinder", 1)
    cloud = case_cloud(case, n_points=30_000)
    x, info = fit_surface_points(cloud.points, cloud.viewpoints, options=SurfaceFitOptions(max_points=10_000))
    assert info["subsampled"] == {"from": 30_000, "to": 10_000, "rule": "uniform at random, seeded"}
    assert iou(x, case.solid) > 0.95


# --- the command ---------------------------------------------------------------------------------

def carved_cloud(tmp_path):
    from stages.sim.scene_suite import thesis_table1
    from stages.sim.simulate import scene_from_dict, simulate_capture

    simulate_capture(scene_from_dict(thesis_table1("cube", camera={"width": 480, "height": 360, "fov_deg": 50})),
                     tmp_path / "cap")
    r = CliRunner().invoke(cli, ["carve", str(tmp_path / "cap"), "-o", str(tmp_path / "hull.ply")])
    assert r.exit_code == 0, r.output
    return tmp_path / "hull.ply"


def test_auto_picks_the_cost_from_the_ply_header_and_records_it(tmp_path):
    case = depth_case(103, "box", 1, outliers=True)
    write_depth_ply(tmp_path / "depth.ply", case_cloud(case, n_points=8000))
    hull = carved_cloud(tmp_path)
    runner = CliRunner()
    r = runner.invoke(cli, ["fit", str(tmp_path / "depth.ply"), "-o", str(tmp_path / "d.json")])
    assert r.exit_code == 0, r.output
    d = json.loads((tmp_path / "d.json").read_text())
    ck = d["fit"]["cloud_kind"]
    assert np.allclose(ck.pop("viewpoints"), case.cameras[0].origin[None], atol=1e-8)   # 9 digits in the PLY
    assert ck == {"kind": "surface", "chosen": "auto: no carve record in the PLY header", "points": 8000,
                  "viewpoints_from": "PLY header", "support_plane": None}
    assert d["fit"]["method"] == "surface fit" and "surface" in d["fit"] and d["fit"]["warnings"] == []
    x, _ = sq.params_to_vector(d["parts"][0]["params"]), None
    assert iou(x, case.solid) > 0.95
    r = runner.invoke(cli, ["fit", str(hull), "-o", str(tmp_path / "h.json")])
    assert r.exit_code == 0, r.output
    h = json.loads((tmp_path / "h.json").read_text())
    assert h["fit"]["cloud_kind"]["kind"] == "hull" and h["fit"]["cloud_kind"]["chosen"].startswith("auto: the PLY")
    assert h["fit"]["method"].startswith("thesis")
    r = runner.invoke(cli, ["fit", str(hull), "--cloud", "surface", "-o", str(tmp_path / "hs.json")])
    assert r.exit_code == 0, r.output
    hs = json.loads((tmp_path / "hs.json").read_text())
    assert hs["fit"]["cloud_kind"]["chosen"] == "--cloud surface" and "no viewpoints" in hs["fit"]["warnings"][0]
    assert "no viewpoints" in r.stderr


def test_viewpoint_and_support_plane_flags(tmp_path):
    case = resting_case(102, "ellipsoid")
    cloud = case_cloud(case, n_points=6000)
    write_depth_ply(tmp_path / "nv.ply", cloud, viewpoints=False)
    vp = ",".join(f"{v:.9g}" for v in cloud.viewpoints[0])
    r = CliRunner().invoke(cli, ["fit", str(tmp_path / "nv.ply"), "--viewpoint", vp, "--support-plane", "0,0,1,0",
                                 "-o", str(tmp_path / "f.json")])
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "f.json").read_text())
    ck = doc["fit"]["cloud_kind"]
    assert ck["viewpoints_from"] == "--viewpoint" and np.allclose(ck["viewpoints"], cloud.viewpoints, atol=1e-8)
    assert ck["support_plane"] == [0.0, 0.0, 1.0, 0.0]
    V, _ = sq.mesh(sq.params_to_vector(doc["parts"][0]["params"]), resolution=64)
    assert abs(V[:, 2].min()) < 0.0005


@pytest.mark.parametrize("args, message", [
    (["--viewpoint", "1,2"], "expected X,Y,Z"),
    (["--viewpoint", "1,2,nan"], "(3 finite numbers)"),
    (["--support-plane", "0,0,0,1"], "must not be zero"),
    (["--cloud", "mesh"], "'mesh' is not one of"),
])
def test_bad_flags_are_usage_errors(tmp_path, args, message):
    write_depth_ply(tmp_path / "c.ply", case_cloud(depth_case(1, "box", 1), n_points=300))
    r = CliRunner().invoke(cli, ["fit", str(tmp_path / "c.ply"), *args, "-o", str(tmp_path / "o.json")])
    assert r.exit_code == 2 and message in r.output, r.output
    assert not (tmp_path / "o.json").exists()


def test_a_malformed_viewpoint_comment_names_the_file(tmp_path):
    write_ply(tmp_path / "c.ply", np.random.default_rng(0).normal(size=(50, 3)), ["shapesil viewpoint 1 2 x"])
    r = CliRunner().invoke(cli, ["fit", str(tmp_path / "c.ply"), "-o", str(tmp_path / "o.json")])
    assert r.exit_code == 1 and "c.ply: malformed viewpoint comment" in r.output
    assert "Traceback" not in r.output and not (tmp_path / "o.json").exists()


def test_viewpoints_on_a_hull_cloud_are_ignored_with_a_warning(tmp_path):
    hull = carved_cloud(tmp_path)
    r = CliRunner().invoke(cli, ["fit", str(hull), "--viewpoint", "1,2,3", "-o", str(tmp_path / "o.json")])
    assert r.exit_code == 0 and "ignored for a hull cloud" in r.stderr
    assert json.loads((tmp_path / "o.json").read_text())["fit"]["cloud_kind"]["kind"] == "hull"


def test_cloud_kind_rule():
    assert cloud_kind("auto", {"units": "m", "carve": {}})[0] == "hull"
    assert cloud_kind("auto", {"units": "m"})[0] == "surface" and cloud_kind("auto", {})[0] == "surface"
    assert cloud_kind("hull", {}) == ("hull", "--cloud hull")
    with pytest.raises(ShapesilError, match="unknown cloud kind"):
        cloud_kind("mesh", {})


def test_progress_is_told_only_once_a_run_takes_a_second():
    heard = []
    quiet = _Progress(heard.append, after=3600.0)
    quiet("read 10 points")
    assert heard == []
    loud = _Progress(heard.append, after=0.0)
    loud("read 5000000 points")
    assert len(heard) == 1 and heard[0].startswith("fit: read 5000000 points (")
    assert _Progress(None, after=0.0)("nothing to tell") is None


def test_fit_shows_its_steps_on_stderr_unless_quiet(tmp_path, monkeypatch):
    import stages.reconstruct as reconstruct

    monkeypatch.setattr(reconstruct, "PROGRESS_AFTER_S", 0.0)   # as if the cloud were big enough to take a second
    write_depth_ply(tmp_path / "c.ply", case_cloud(depth_case(1, "box", 1), n_points=3000))
    runner = CliRunner()
    r = runner.invoke(cli, ["fit", str(tmp_path / "c.ply"), "-o", str(tmp_path / "a.json")])
    assert r.exit_code == 0
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("fit: ")]
    assert lines[0].startswith("fit: read 3000 points from") and any("start 1/" in ln for ln in lines)
    assert lines[-1].startswith("fit: surface fit done") and json.loads(r.stdout)["units"] == "m"
    r = runner.invoke(cli, ["-q", "fit", str(tmp_path / "c.ply"), "-o", str(tmp_path / "b.json")])
    assert r.exit_code == 0 and r.stderr == ""
