"""calibrate intrinsics / handeye: real data, rendered boards with known truth, every error path.

Detections are cached per process (stages.calibrate.detect_images), and the
expensive inputs are session fixtures, so each image set is rendered and
searched once.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from shapesil_cli.main import cli
from stages.calibrate import (
    HANDEYE_METHODS,
    Board,
    axxb_error,
    calibrate_handeye,
    check_motion,
    detect_chessboard,
    parse_board_size,
    parse_length,
    solve_closed_form,
    spread,
    target_samples,
)
from stages.errors import ShapesilError
from stages.formats.calibration_files import read_camera, read_handeye
from stages.formats.fileformats import write_image, write_json
from stages.formats.robot_poses import write_e6pos_poses, write_matrix_poses
from stages.geometry.camera_model import Camera
from stages.geometry.poses import make_transform, rot_x, rot_y, rot_z
from stages.sim.chessboard_sim import BoardRenderer, board_views, handeye_poses, project_corners

# --- helpers ---------------------------------------------------------------------


def run(args):
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


def fail(args, code=1):
    """Run a command that must fail with ``code`` and a one-line message; returns the message."""
    r = CliRunner().invoke(cli, [str(a) for a in args])
    assert r.exit_code == code, (r.exit_code, r.output, r.exception)
    assert "Traceback" not in r.output
    lines = [line for line in r.stderr.splitlines() if line.startswith("Error")]
    assert len(lines) == 1, r.stderr
    return r.stderr


def rotation_deg(R1, R2):
    return math.degrees(math.acos(np.clip((np.trace(R1.T @ R2) - 1) / 2, -1, 1)))


def parse_matlab_matrices(text):
    out = {}
    for m in re.finditer(r"(\w+)\s*=\s*((?:\s*[-+0-9.eE]+(?:\s+[-+0-9.eE]+){3}\s*\n?){4})", text):
        out[m.group(1)] = np.array([float(v) for v in m.group(2).split()]).reshape(4, 4)
    return out


# --- parsing and the pure pieces ------------------------------------------------------

def test_parse_length_and_board():
    assert parse_length("20mm") == pytest.approx(0.02)
    assert parse_length("2.5 cm") == pytest.approx(0.025)
    assert parse_length("0.2m") == pytest.approx(0.2)
    for bad in ("20", "mm", "-3mm", "0mm", "20 inch"):
        with pytest.raises(ShapesilError):
            parse_length(bad)
    assert parse_board_size("9x6") == (9, 6) and parse_board_size(" 28 X 17 ") == (28, 17)
    for bad in ("9", "9x", "1x6", "a x b"):
        with pytest.raises(ShapesilError):
            parse_board_size(bad)


def test_board_object_points_and_checks():
    b = Board(4, 3, 0.02)
    pts = b.object_points("mm")
    assert pts.shape == (12, 3)
    np.testing.assert_allclose(pts[1], [20, 0, 0])
    np.testing.assert_allclose(pts[4], [0, 20, 0])  # row-major: cols vary fastest
    assert not b.symmetric and Board(4, 4, 0.02).symmetric
    assert Board.from_dict(b.to_dict()) == b
    ch = Board(5, 4, 0.03, "charuco", 0.02, "DICT_4X4_50")
    assert Board.from_dict(ch.to_dict()) == ch and ch.object_points().shape == (20, 3)
    with pytest.raises(ShapesilError, match="marker must be smaller"):
        Board(5, 4, 0.03, "charuco", 0.04)
    with pytest.raises(ShapesilError, match="unknown ArUco dictionary"):
        Board(5, 4, 0.03, "charuco", 0.02, "DICT_NOPE")
    legacy = Board(5, 5, 0.03, "charuco", 0.02, "DICT_4X4_50", legacy=True)
    assert legacy.cv_board().getLegacyPattern() and Board.from_dict(legacy.to_dict()) == legacy


def random_rigid(rng, t_scale):
    R = rot_z(rng.uniform(-3, 3)) @ rot_y(rng.uniform(-1.4, 1.4)) @ rot_x(rng.uniform(-3, 3))
    return make_transform(R, rng.uniform(-1, 1, 3) * t_scale)


def test_closed_form_methods_recover_an_exact_hand_eye():
    rng = np.random.default_rng(0)
    X = random_rigid(rng, 0.1)
    T = random_rigid(rng, 1.0)
    C = [make_transform(rot_x(rng.uniform(-0.5, 0.5)) @ rot_y(rng.uniform(-0.5, 0.5)) @ rot_z(rng.uniform(-1, 1)),
                        [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.4, 0.8)]) for _ in range(8)]
    B = handeye_poses(C, X, T)
    points = Board(5, 4, 0.03).object_points()
    for m in HANDEYE_METHODS:
        Xm = solve_closed_form(B, np.array(C), m)
        assert np.abs(Xm[:3, 3] - X[:3, 3]).max() < 1e-6, m
        assert rotation_deg(Xm[:3, :3], X[:3, :3]) < 1e-5, m
        s = spread(target_samples(B, Xm, np.array(C)), points, 1000.0)
        assert s["board_rms_mm"] < 1e-3 and s["rotation_max_deg"] < 1e-4
        assert axxb_error(B, np.array(C), Xm, 1000.0)["translation_mean_mm"] < 1e-3
    # a wrong X shows in both residuals
    bad = X @ make_transform(rot_z(0.01), [0.002, 0, 0])
    assert spread(target_samples(B, bad, np.array(C)), points, 1000.0)["board_rms_mm"] > 1.0
    assert axxb_error(B, np.array(C), bad, 1000.0)["rotation_mean_deg"] > 0.1


def test_check_motion():
    rng = np.random.default_rng(1)
    good = np.array([random_rigid(rng, 1.0) for _ in range(4)])
    assert check_motion(good, "p") > 5
    with pytest.raises(ShapesilError, match="p: 2 usable pose"):
        check_motion(good[:2], "p")
    translations = np.array([make_transform(None, [i, 0, 0]) for i in range(5)])
    with pytest.raises(ShapesilError, match="does not rotate"):
        check_motion(translations, "p")
    base = random_rigid(rng, 1.0)
    one_axis = np.array([base @ make_transform(rot_z(a), [0.1 * a, 0, 0]) for a in (0, 0.3, 0.7, 1.2)])
    with pytest.raises(ShapesilError, match="about one axis"):
        check_motion(one_axis, "p")


# --- real data: rwhe_kuka_1 -----------------------------------------------------------

@pytest.fixture(scope="session")
def kuka(shared_data, tmp_path_factory):
    folder = shared_data / "rwhe_kuka_1"
    out = tmp_path_factory.mktemp("kuka")
    cam = out / "camera.json"
    r = run(["calibrate", "intrinsics", folder, "--board", "28x17", "--square", "20mm", "-o", cam])
    assert r.exit_code == 0, r.output
    he = out / "handeye.json"
    r2 = run(["calibrate", "handeye", "--camera", cam, "--poses", folder / "RobotPosesVec.txt", folder, "-o", he])
    assert r2.exit_code == 0, r2.output
    return {"folder": folder, "camera": cam, "handeye": he, "out": out, "intrinsics_run": r, "handeye_run": r2}


@pytest.mark.slow
def test_kuka_intrinsics(kuka):
    r = kuka["intrinsics_run"]
    assert r.stdout.strip() == str(kuka["camera"])  # stdout: only the result
    assert "RMS" in r.stderr
    camera, doc = read_camera(kuka["camera"])
    assert (camera.width, camera.height) == (1928, 1208)
    assert doc["rms"] < 0.2
    found = [im for im in doc["images"] if im["used"]]
    assert len(found) >= 28 and doc["images_used"] == len(found) and len(doc["images"]) == 30
    cx, cy = camera.K[0, 2], camera.K[1, 2]
    assert abs(cx - (1928 - 1) / 2) < 0.05 * 1928 and abs(cy - (1208 - 1) / 2) < 0.05 * 1208
    assert camera.K[0, 0] == pytest.approx(camera.K[1, 1], rel=0.01)  # square pixels
    assert doc["board"] == {"type": "chessboard", "cols": 28, "rows": 17, "square_m": 0.02}
    assert doc["options"]["dist_model"] == "full"
    assert doc["images"][0]["path"].endswith("rwhe_kuka_1/01.png")
    assert (kuka["out"] / doc["images"][0]["path"]).resolve() == (kuka["folder"] / "01.png").resolve()


@pytest.mark.slow
def test_kuka_handeye(kuka):
    X, doc = read_handeye(kuka["handeye"])
    assert doc["units"] == "m" and doc["poses"]["kind"] == "matrix" and doc["poses"]["units"] == "m"
    assert doc["samples_used"] >= 28
    s = doc["residuals"]["spread"]
    # Measured 1.78 mm RMS (max 2.87 mm) and 0.064 deg RMS: the board's position in the base,
    # seen from 30 poses up to ~2.7 m away, agrees to the KUKA's absolute accuracy (~1-2 mm)
    # and the reprojection through the robot's poses is 2.4 px against 0.075 px per view,
    # i.e. the robot, not the camera, limits it. 2.5 mm RMS / 3 mm max leaves room for noise
    # but fails for a 1 mm error in X's translation or 0.05 deg in its rotation at 2.7 m.
    assert s["translation_rms_mm"] < 2.5 and s["translation_max_mm"] < 3.0
    assert s["rotation_rms_deg"] < 0.1
    assert doc["residuals"]["axxb"]["translation_mean_mm"] < 3.0
    assert doc["residuals"]["axxb"]["rotation_mean_deg"] < 0.15
    assert set(doc["methods"]) == set(HANDEYE_METHODS)
    best = min((m for m in doc["methods"] if not doc["methods"][m].get("failed")),
               key=lambda m: doc["methods"][m]["spread"]["board_rms_mm"])
    assert doc["method"] == best and doc["options"]["method"] == "auto"
    # the robot's error dominates: the camera was not re-fitted to it
    assert doc["refine"] == "pose" and doc["camera_refined"] is False
    camera, _ = read_camera(kuka["camera"])
    np.testing.assert_allclose(doc["camera"]["K"], camera.K, rtol=1e-9)
    # the camera sits ~0.27 m from the flange and looks along the flange's x axis
    assert 0.2 < np.linalg.norm(X[:3, 3]) < 0.35 and X[0, 2] > 0.99
    q = np.array(doc["flange_from_camera_pose"]["quaternion_xyzw"])
    from scipy.spatial.transform import Rotation
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), X[:3, :3], atol=1e-9)
    np.testing.assert_allclose(doc["flange_from_camera_pose"]["translation"], X[:3, 3])


@pytest.mark.slow
def test_kuka_handeye_in_mm_with_a_chosen_method(kuka, tmp_path):
    out = tmp_path / "he_mm.json"
    r = run(["calibrate", "handeye", "--camera", kuka["camera"], "--poses", kuka["folder"] / "RobotPosesVec.txt",
             kuka["folder"], "--method", "tsai", "--refine", "none", "--units", "mm", "-q", "-o", out])
    assert r.exit_code == 0 and r.stderr == ""
    X, doc = read_handeye(out)
    assert doc["units"] == "mm" and doc["method"] == "tsai" and doc["refine"] == "none"
    ref = json.loads(kuka["handeye"].read_text())
    np.testing.assert_allclose(X[:3, 3], np.array(ref["methods"]["tsai"]["flange_from_camera"])[:3, 3] * 1000, rtol=1e-9)


# --- rwhe_synthetic_1: ground truth from others -----------------------------------------

@pytest.fixture(scope="session")
def rwhe_synthetic(shared_data, tmp_path_factory):
    folder = shared_data / "rwhe_synthetic_1"
    out = tmp_path_factory.mktemp("rwhe_syn")
    cam, he = out / "camera.json", out / "handeye.json"
    r = run(["calibrate", "intrinsics", folder, "--board", "9x6", "--square", "200mm", "-o", cam])
    assert r.exit_code == 0, r.output
    r = run(["calibrate", "handeye", "--camera", cam, "--poses", folder / "RobotPosesVec.txt", folder, "-o", he])
    assert r.exit_code == 0, r.output
    truth = parse_matlab_matrices((folder / "GroundTruth.txt").read_text())
    return {"folder": folder, "camera": cam, "handeye": he, "truth": truth, "out": out}


@pytest.mark.slow
def test_rwhe_synthetic_matches_ground_truth(rwhe_synthetic):
    X, doc = read_handeye(rwhe_synthetic["handeye"])
    Xt = rwhe_synthetic["truth"]["hand2eye"]
    assert np.linalg.norm(X[:3, 3] - Xt[:3, 3]) * 1000 < 4.0
    assert rotation_deg(X[:3, :3], Xt[:3, :3]) < 0.1
    # at 8 m the camera's own focal length (from 15 distant views) is ~0.04% off, which
    # alone moves X by ~2-8 mm depending on the method (Andreff, the most consistent, is
    # 4.2 mm off without refinement); the robot's exact poses fix it, the default keeps that
    assert doc["refine"] == "camera" and doc["camera_refined"] is True
    assert doc["residuals"]["reprojection_rms_px"] < 0.1
    cam, _ = read_camera(rwhe_synthetic["camera"])
    assert doc["camera"]["K"][0][0] != cam.K[0, 0]


@pytest.mark.slow
def test_rwhe_synthetic_without_camera_refinement_is_worse(rwhe_synthetic, tmp_path):
    out = tmp_path / "he.json"
    r = run(["calibrate", "handeye", "--camera", rwhe_synthetic["camera"], "--poses",
             rwhe_synthetic["folder"] / "RobotPosesVec.txt", rwhe_synthetic["folder"], "--refine", "pose", "-o", out])
    assert r.exit_code == 0, r.output
    X, doc = read_handeye(out)
    best, _ = read_handeye(rwhe_synthetic["handeye"])
    Xt = rwhe_synthetic["truth"]["hand2eye"]
    assert doc["camera_refined"] is False and doc["refine"] == "pose"
    assert np.linalg.norm(X[:3, 3] - Xt[:3, 3]) > np.linalg.norm(best[:3, 3] - Xt[:3, 3])


# --- rendered boards with known truth ------------------------------------------------------

TRUE_K = np.array([[1150.0, 0.0, 645.3], [0.0, 1146.0, 473.6], [0.0, 0.0, 1.0]])
TRUE_DIST = [-0.24, 0.07, 0.0007, -0.0005, 0.0]


@pytest.fixture(scope="session")
def scene():
    """12 board views through a known lens, and robot poses that would have made them (no images)."""
    camera = Camera.checked(1280, 960, TRUE_K, TRUE_DIST)
    board = Board(9, 6, 0.03)
    views = board_views(camera, board, 12, seed=0, fill=(0.5, 0.9), max_tilt_deg=40)
    X = make_transform(rot_z(0.3) @ rot_x(-0.2), [0.035, -0.021, 0.094])  # metres
    T = make_transform(rot_z(2.0) @ rot_x(math.pi), [0.62, -0.15, 0.02])
    return {"camera": camera, "board": board, "views": views, "X": X, "T": T, "B": handeye_poses(views, X, T)}


@pytest.fixture(scope="session")
def rendered(scene, tmp_path_factory):
    """The scene's 12 views rendered at 1280x960 (the slow part: ~0.5 s an image)."""
    folder = tmp_path_factory.mktemp("rendered")
    renderer = BoardRenderer(scene["camera"], scene["board"], supersample=4)
    paths = []
    for i, T in enumerate(scene["views"]):
        p = folder / f"{i:02d}.png"
        write_image(p, renderer.render(T, blur_px=0.7, noise=1.0, seed=i))
        paths.append(p)
    return dict(scene, folder=folder, paths=paths)


@pytest.fixture(scope="session")
def small(tmp_path_factory):
    """6 small (640x480) rendered views, their poses, and a camera.json with the true camera: for error paths."""
    folder = tmp_path_factory.mktemp("small")
    K = np.array([[600.0, 0, 321.0], [0, 600.0, 238.0], [0, 0, 1]])
    camera = Camera.checked(640, 480, K, [-0.1, 0.01, 0, 0, 0])
    board = Board(9, 6, 0.03)
    views = board_views(camera, board, 6, seed=11, fill=(0.6, 0.9), max_tilt_deg=35)
    renderer = BoardRenderer(camera, board, supersample=3)
    paths = []
    for i, T in enumerate(views):
        paths.append(folder / f"s{i}.png")
        write_image(paths[-1], renderer.render(T, blur_px=0.7, seed=i))
    X = make_transform(rot_x(0.3), [0.02, 0.01, 0.05])
    B = handeye_poses(views, X, make_transform(rot_z(1.0), [0.5, 0.1, 0.0]))
    cam_json = folder / "camera.json"
    write_json(cam_json, {"format": "shapesil.camera/1", **camera.to_dict(), "board": board.to_dict()})
    return {"folder": folder, "camera": cam_json, "paths": paths, "B": B, "board": board}


@pytest.fixture(scope="session")
def rendered_camera(rendered):
    out = rendered["folder"] / "out" / "camera.json"
    r = run(["calibrate", "intrinsics", *rendered["paths"], "--board", "9x6", "--square", "30mm", "-o", out])
    assert r.exit_code == 0, r.output
    return out


@pytest.mark.slow
def test_rendered_chessboard_intrinsics(rendered, rendered_camera):
    camera, doc = read_camera(rendered_camera)
    got = camera.K[[0, 1, 0, 1], [0, 1, 2, 2]]
    want = TRUE_K[[0, 1, 0, 1], [0, 1, 2, 2]]
    assert np.abs(got / want - 1).max() < 0.005  # fx, fy, cx, cy within 0.5% (measured <= 0.09%)
    assert abs(camera.dist[0] - TRUE_DIST[0]) < 0.01  # k1 (measured within 0.003)
    assert doc["rms"] < 0.2 and doc["images_used"] == 12
    # the image paths are relative to the camera file
    assert doc["images"][0]["path"] == "../00.png"


@pytest.mark.slow
def test_rendered_charuco_intrinsics_and_handeye(scene, tmp_path):
    camera = Camera.checked(1280, 960, TRUE_K, TRUE_DIST)
    board = Board(9, 6, 0.03, "charuco", 0.022, "DICT_4X4_50")
    views = board_views(camera, board, 10, seed=4, fill=(0.5, 0.9), max_tilt_deg=40)
    renderer = BoardRenderer(camera, board, supersample=4)
    paths = []
    for i, T in enumerate(views):
        paths.append(tmp_path / f"c{i:02d}.png")
        write_image(paths[-1], renderer.render(T, blur_px=0.7, noise=1.0, seed=50 + i))
    out = tmp_path / "camera.json"
    r = run(["calibrate", "intrinsics", *paths, "--board", "9x6", "--square", "30mm", "--charuco",
             "--marker", "22mm", "--dictionary", "DICT_4X4_50", "-o", out])
    assert r.exit_code == 0, r.output
    got, doc = read_camera(out)
    assert np.abs(got.K[[0, 1, 0, 1], [0, 1, 2, 2]] / TRUE_K[[0, 1, 0, 1], [0, 1, 2, 2]] - 1).max() < 0.005
    assert abs(got.dist[0] - TRUE_DIST[0]) < 0.01
    assert doc["board"]["type"] == "charuco" and doc["board"]["dictionary"] == "DICT_4X4_50"
    # hand-eye from the same ChArUco views (board from camera.json)
    poses = tmp_path / "poses.txt"
    write_matrix_poses(poses, handeye_poses(views, scene["X"], scene["T"]))
    he = tmp_path / "handeye.json"
    r = run(["calibrate", "handeye", "--camera", out, "--poses", poses, *paths, "-o", he])
    assert r.exit_code == 0, r.output
    X, d = read_handeye(he)
    assert d["board"]["type"] == "charuco"
    assert np.linalg.norm(X[:3, 3] - scene["X"][:3, 3]) < 5e-4 and rotation_deg(X[:3, :3], scene["X"][:3, :3]) < 0.05


@pytest.mark.slow
def test_rendered_handeye_from_e6pos(rendered, rendered_camera, tmp_path):
    """Poses as a KUKA writes them (mm, deg): the stage converts, solves and says the unit."""
    poses = tmp_path / "e6pos.txt"
    write_e6pos_poses(poses, rendered["B"], units="m", digits=4)  # 0.1 um, 0.0001 deg: KUKA's own print
    out = tmp_path / "handeye.json"
    r = run(["calibrate", "handeye", "--camera", rendered_camera, "--poses", poses, *rendered["paths"], "-o", out])
    assert r.exit_code == 0, r.output
    X, doc = read_handeye(out)
    assert doc["units"] == "mm" and doc["poses"]["kind"] == "e6pos"
    assert doc["board"]["square_m"] == 0.03  # taken from camera.json
    err_mm = np.linalg.norm(X[:3, 3] - rendered["X"][:3, 3] * 1000)
    assert err_mm < 0.5 and rotation_deg(X[:3, :3], rendered["X"][:3, :3]) < 0.05
    T = np.array(doc["base_from_target"])
    assert np.linalg.norm(T[:3, 3] - rendered["T"][:3, 3] * 1000) < 1.0
    assert doc["residuals"]["spread"]["translation_rms_mm"] < 0.5
    assert doc["residuals"]["reprojection_rms_px"] < 0.2
    assert "flange_from_camera t =" in r.stderr and r.stdout.strip() == str(out)


@pytest.mark.slow
def test_rendered_handeye_from_views_json_with_a_failed_view(rendered, rendered_camera, tmp_path):
    """A capture's views.json carries poses (and images); a view without a board drops its pose."""
    blank = tmp_path / "blank.png"
    write_image(blank, np.full((960, 1280), 120, np.uint8))
    images = list(rendered["paths"]) + [blank]
    B = list(rendered["B"]) + [rendered["B"][0]]
    doc = {"format": "shapesil.views/1", "units": "m", "views": [
        {"name": f"v{i:02d}", "image": str(p), "base_from_flange": b.tolist(),
         "camera": {"width": 1280, "height": 960, "K": TRUE_K.tolist()}, "world_from_camera": np.eye(4).tolist()}
        for i, (p, b) in enumerate(zip(images, B))]}
    views = tmp_path / "views.json"
    write_json(views, doc)
    out = tmp_path / "he.json"
    r = run(["calibrate", "handeye", "--camera", rendered_camera, "--poses", views, "-o", out, "--units", "mm"])
    assert r.exit_code == 0, r.output
    assert "blank.png: board not found; dropping its pose (view 'v12')" in r.stderr
    X, d = read_handeye(out)
    assert d["samples_used"] == 12 and d["samples"][-1] == {"image": "blank.png", "pose": "view 'v12'",
                                                            "used": False, "reason": "board not found"}
    assert np.linalg.norm(X[:3, 3] - rendered["X"][:3, 3] * 1000) < 0.5


def test_calibrate_handeye_function_on_exact_detections(scene):
    """The library call, from exact corners: every method and refinement lands on the truth."""
    from stages.calibrate import Detection

    rendered = scene
    cam, board = rendered["camera"], rendered["board"]
    dets = [Detection(Path(f"{i}.png"), cam.width, cam.height, np.arange(board.n_corners),
                      project_corners(cam, board, C)) for i, C in enumerate(rendered["views"])]
    for refine in ("none", "pose", "camera"):
        res = calibrate_handeye(rendered["B"], dets, cam, board, "m", "auto", refine)
        assert np.abs(res["flange_from_camera"][:3, 3] - rendered["X"][:3, 3]).max() < 1e-6, refine
        assert res["reprojection_rms_px"] < 1e-4
        np.testing.assert_allclose(res["base_from_target"], rendered["T"], atol=1e-6)
    assert res["camera_refined"] and abs(res["camera"].K[0, 0] - cam.K[0, 0]) < 1e-3


def test_detect_chessboard_coarse_to_fine_and_fallback(small):
    """Large images: coarse search then full resolution in a crop; a board too small for
    the coarse image is found by the full-resolution search; corners keep their order."""
    import cv2

    from stages.calibrate import _match_order

    img = cv2.imread(str(small["paths"][0]), cv2.IMREAD_GRAYSCALE)
    ref, how = detect_chessboard(img, 9, 6)
    assert how == "full resolution"  # 640 px: no coarse pass
    up = cv2.resize(img, None, fx=2.5, fy=2.5, interpolation=cv2.INTER_CUBIC)
    c, how = detect_chessboard(up, 9, 6)
    assert how == "coarse-to-fine" and np.abs(c - (2.5 * (ref + 0.5) - 0.5)).max() < 0.5
    canvas = np.full((1500, 2000), 110, np.uint8)
    tiny = cv2.resize(img, None, fx=0.3, fy=0.3, interpolation=cv2.INTER_AREA)
    canvas[600:600 + tiny.shape[0], 900:900 + tiny.shape[1]] = tiny
    c, how = detect_chessboard(canvas, 9, 6)
    assert how == "full resolution" and np.abs(c - (0.3 * (ref + 0.5) - 0.5 + [900, 600])).max() < 0.5
    assert detect_chessboard(np.full((1500, 2000), 110, np.uint8), 9, 6) == (None, "")
    np.testing.assert_array_equal(_match_order(ref[::-1], ref + 0.1, 1.0), ref[::-1][::-1])
    assert _match_order(ref + 5.0, ref, 1.0) is None


# --- CLI errors: intrinsics ------------------------------------------------------------------

@pytest.fixture(scope="session")
def few_images(small, tmp_path_factory):
    """4 board images, one of another size, a blank one, an unreadable one."""
    d = tmp_path_factory.mktemp("few")
    import cv2

    boards = []
    for i, p in enumerate(small["paths"][:4]):
        q = d / f"b{i}.png"
        q.write_bytes(p.read_bytes())
        boards.append(q)
    small = d / "small.png"
    write_image(small, cv2.resize(cv2.imread(str(boards[0])), (320, 240)))
    blank = d / "blank.png"
    write_image(blank, np.full((480, 640), 128, np.uint8))
    broken = d / "broken.png"
    broken.write_bytes(b"not a png")
    return {"dir": d, "boards": boards, "small": small, "blank": blank, "broken": broken}


BOARD = ["--board", "9x6", "--square", "30mm"]


@pytest.mark.parametrize("args, message", [
    (["--board", "9", "--square", "30mm"], "is not COLSxROWS"),
    (["--board", "9x6", "--square", "30"], "is not a length with a unit"),
    (["--board", "9x6"], "Missing option '--square'"),
    (["--board", "9x6", "--square", "30mm", "--charuco"], "needs --marker"),
    (["--board", "9x6", "--square", "30mm", "--marker", "20mm"], "only for ChArUco"),
    (["--board", "9x6", "--square", "30mm", "--charuco", "--marker", "40mm"], "smaller than the square"),
    (["--board", "9x6", "--square", "30mm", "--charuco", "--marker", "20mm", "--dictionary", "DICT_X"],
     "unknown dictionary"),
    (["--board", "9x6", "--square", "30mm", "--dist-model", "fisheye"], "Invalid value for '--dist-model'"),
])
def test_intrinsics_usage_errors(few_images, tmp_path, args, message):
    out = tmp_path / "camera.json"
    err = fail(["calibrate", "intrinsics", few_images["boards"][0], *args, "-o", out], code=2)
    assert message in err
    assert not out.exists()


def test_intrinsics_needs_images(tmp_path):
    assert "Missing argument 'IMAGES...'" in fail(["calibrate", "intrinsics", *BOARD, "-o", tmp_path / "c.json"], 2)


@pytest.mark.parametrize("case, message", [
    ("missing", "nope.png: no such file"),
    ("broken", "broken.png: not a readable image"),
    ("sizes", "small.png: image is 320x240 but"),
    ("never", "was not found in any of the 2 images"),
    ("few", "found in only 4 of 5 images; need at least 5 usable images"),
    ("empty_dir", "folder has no images"),
])
def test_intrinsics_data_errors_name_the_file(few_images, tmp_path, case, message):
    f = few_images
    images = {
        "missing": [f["boards"][0], f["dir"] / "nope.png"],
        "broken": [*f["boards"], f["broken"]],
        "sizes": [*f["boards"], f["small"]],
        "never": [f["blank"], f["blank"]],
        "few": [*f["boards"], f["blank"]],
        "empty_dir": [tmp_path],
    }[case]
    out = tmp_path / "out" / "camera.json"
    err = fail(["calibrate", "intrinsics", *images, *BOARD, "-o", out])
    assert message in err
    assert not (tmp_path / "out").exists()


def test_intrinsics_refuses_to_overwrite(few_images, tmp_path):
    out = tmp_path / "camera.json"
    out.write_text('{"format": "shapesil.camera/1", "note": "keep me"}')  # a camera file shapesil wrote
    err = fail(["calibrate", "intrinsics", *few_images["boards"], *BOARD, "--min-images", "3", "-o", out])
    assert "camera.json: already exists (use --overwrite to replace it)" in err
    assert "keep me" in out.read_text()
    r = run(["calibrate", "intrinsics", *few_images["boards"], *BOARD, "--min-images", "3", "-o", out, "--overwrite"])
    assert r.exit_code == 0, r.output
    assert read_camera(out)[1]["images_used"] == 4
    assert [p.name for p in tmp_path.iterdir()] == ["camera.json"]  # no temporary file left


def test_intrinsics_rejects_an_outlier_view(few_images, tmp_path):
    """A view through another lens (strong pincushion) cannot fit: it is rejected, with its reason."""
    import cv2

    img = cv2.imread(str(few_images["boards"][0]), cv2.IMREAD_GRAYSCALE)
    h, w = img.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    x, y = (u - w / 2) / w, (v - h / 2) / w
    r2 = x * x + y * y
    bad = tmp_path / "other_lens.png"
    write_image(bad, cv2.remap(img, (w / 2 + x * w / (1 + 0.6 * r2)).astype(np.float32),
                               (h / 2 + y * w / (1 + 0.6 * r2)).astype(np.float32), cv2.INTER_LINEAR))
    out = tmp_path / "camera.json"
    r = run(["calibrate", "intrinsics", *few_images["boards"], bad, *BOARD, "--min-images", "3", "-o", out])
    assert r.exit_code == 0, r.output
    doc = read_camera(out)[1]
    last = doc["images"][-1]
    assert last["used"] is False and "reprojection error" in last["reason"] and last["rms_px"] > 1.0
    assert doc["images_used"] == 4 and all(im["used"] for im in doc["images"][:4])
    assert "other_lens.png: rejected" in r.stderr


# --- CLI errors: handeye --------------------------------------------------------------------------

def handeye_args(camera, poses, images, out):
    return ["calibrate", "handeye", "--camera", camera, "--poses", poses, *images, "-o", out]


def test_handeye_pose_count_mismatch(small, tmp_path):
    poses = tmp_path / "poses.txt"
    write_matrix_poses(poses, small["B"])
    out = tmp_path / "he.json"
    err = fail(handeye_args(small["camera"], poses, small["paths"][:-1], out))
    assert "poses.txt: has 6 poses but 5 images were given" in err and not out.exists()


def test_handeye_needs_three_poses(small, tmp_path):
    poses = tmp_path / "poses.txt"
    write_matrix_poses(poses, small["B"][:2])
    out = tmp_path / "he.json"
    err = fail(handeye_args(small["camera"], poses, small["paths"][:2], out))
    assert "poses.txt: 2 usable pose(s); hand-eye calibration needs at least 3" in err and not out.exists()


def test_handeye_drops_failed_views_then_needs_three(small, few_images, tmp_path):
    poses = tmp_path / "poses.txt"
    write_matrix_poses(poses, small["B"][:4])
    out = tmp_path / "he.json"
    images = [small["paths"][0], few_images["blank"], small["paths"][2], few_images["blank"]]
    r = CliRunner().invoke(cli, [str(a) for a in handeye_args(small["camera"], poses, images, out)])
    assert r.exit_code == 1 and "2 usable pose(s)" in r.stderr
    assert r.stderr.count("board not found; dropping its pose") == 2 and not out.exists()


def test_handeye_warns_about_a_symmetric_board(small, tmp_path):
    poses = tmp_path / "poses.txt"
    write_matrix_poses(poses, small["B"][:3])
    out = tmp_path / "he.json"
    args = handeye_args(small["camera"], poses, small["paths"][:3], out) + ["--board", "8x6", "--square", "30mm"]
    r = CliRunner().invoke(cli, [str(a) for a in args])
    assert "a 8x6 chessboard looks the same turned by 180 degrees" in r.stderr
    assert r.exit_code == 1 and "0 usable pose(s)" in r.stderr  # and a 9x6 board is not an 8x6 one


def test_handeye_rotations_about_one_axis(small, tmp_path):
    B = np.array([small["B"][0] @ make_transform(rot_z(0.2 * i), [0.01 * i, 0, 0]) for i in range(6)])
    poses = tmp_path / "poses.txt"
    write_matrix_poses(poses, B)
    out = tmp_path / "he.json"
    err = fail(handeye_args(small["camera"], poses, small["paths"], out))
    assert "poses.txt: all flange rotations between the poses are about one axis" in err and not out.exists()


def test_handeye_file_errors(small, tmp_path):
    poses = tmp_path / "poses.txt"
    write_matrix_poses(poses, small["B"])
    out = tmp_path / "he.json"
    imgs, cam = small["paths"], small["camera"]
    # a malformed pose line names the file and the line
    bad = tmp_path / "bad.txt"
    bad.write_text(poses.read_text().splitlines()[0] + "\n1 2 3\n")
    assert "bad.txt: line 2: expected 16 numbers" in fail(handeye_args(cam, bad, imgs[:2], out))
    assert "nofile.txt: no such file" in fail(handeye_args(cam, tmp_path / "nofile.txt", imgs, out))
    # a missing or wrong camera file
    assert "nocam.json: no such file" in fail(handeye_args(tmp_path / "nocam.json", poses, imgs, out))
    wrong = tmp_path / "wrong.json"
    wrong.write_text('{"format": "shapesil.camera/2", "width": 1, "height": 1, "K": []}')
    assert "newer than this shapesil reads" in fail(handeye_args(wrong, poses, imgs, out))
    # images from another camera
    other = tmp_path / "other.json"
    write_json(other, {"format": "shapesil.camera/1", "width": 1280, "height": 960,
                       "K": [[500, 0, 640], [0, 500, 480], [0, 0, 1]], "board": small["board"].to_dict()})
    assert "s0.png: image is 640x480 but the camera in" in fail(handeye_args(other, poses, imgs, out))
    # no board anywhere
    nob = tmp_path / "noboard.json"
    write_json(nob, {"format": "shapesil.camera/1", "width": 640, "height": 480,
                     "K": [[600, 0, 320], [0, 600, 240], [0, 0, 1]]})
    assert "records no board; give --board and --square" in fail(handeye_args(nob, poses, imgs, out))
    # no images for a text poses file
    assert "no images given" in fail(["calibrate", "handeye", "--camera", cam, "--poses", poses, "-o", out])
    assert not out.exists()


def test_handeye_usage_errors(small, tmp_path):
    poses = tmp_path / "poses.txt"
    write_matrix_poses(poses, small["B"])
    out = tmp_path / "he.json"
    base = handeye_args(small["camera"], poses, small["paths"], out)
    assert "Invalid value for '--method'" in fail(base + ["--method", "magic"], 2)
    assert "Invalid value for '--refine'" in fail(base + ["--refine", "all"], 2)
    assert "Invalid value for '--pose-units'" in fail(base + ["--pose-units", "ft"], 2)
    assert "give both --board and --square" in fail(base + ["--board", "9x6"], 2)
    assert "Missing option '--poses'" in fail(["calibrate", "handeye", "--camera", small["camera"], "-o", out], 2)
    assert "Missing option '--camera'" in fail(["calibrate", "handeye", "--poses", poses, "-o", out], 2)
    assert not out.exists()


def test_handeye_small_set_and_overwrite(small, tmp_path):
    """With the true camera and exact poses, even 6 small views give X to a fraction of a mm."""
    poses = tmp_path / "poses.txt"
    write_matrix_poses(poses, small["B"])
    out = tmp_path / "he.json"
    out.write_text('{"format": "shapesil.handeye/1", "note": "keep"}')  # a hand-eye file shapesil wrote
    err = fail(handeye_args(small["camera"], poses, small["paths"], out))
    assert "he.json: already exists (use --overwrite to replace it)" in err and "keep" in out.read_text()
    r = run(handeye_args(small["camera"], poses, small["paths"], out) + ["--overwrite", "-q"])
    assert r.exit_code == 0 and r.stderr == "" and r.stdout.strip() == str(out)
    X, doc = read_handeye(out)
    assert doc["units"] == "m" and doc["samples_used"] == 6
    assert np.linalg.norm(X[:3, 3] - [0.02, 0.01, 0.05]) < 5e-4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["he.json", "poses.txt"]


def test_readers_reject_bad_files(tmp_path):
    p = tmp_path / "he.json"
    p.write_text(json.dumps({"format": "shapesil.handeye/1", "flange_from_camera": (2 * np.eye(4)).tolist()}))
    with pytest.raises(ShapesilError, match="he.json: flange_from_camera: rotation is not orthonormal"):
        read_handeye(p)
    p.write_text(json.dumps({"format": "shapesil.handeye/1", "flange_from_camera": np.eye(4).tolist(), "units": "ft"}))
    with pytest.raises(ShapesilError, match="invalid handeye file at units"):
        read_handeye(p)
    c = tmp_path / "camera.json"
    c.write_text(json.dumps({"format": "shapesil.camera/1", "width": 10, "height": 10,
                             "K": [[0, 0, 5], [0, 10, 5], [0, 0, 1]]}))
    with pytest.raises(ShapesilError, match="camera.json: K is not invertible"):
        read_camera(c)


def test_help_has_examples():
    for sub in ("intrinsics", "handeye"):
        r = run(["calibrate", sub, "--help"])
        assert r.exit_code == 0 and "Example" in r.output and "shapesil calibrate " + sub in r.output
    assert "Example" in run(["calibrate", "--help"]).output


def test_handeye_records_the_boards_plane_as_the_support_plane(small, tmp_path):
    """--board-plane: the board's z = 0 plane in the base frame, its normal towards the cameras; the
    thickness moves it down; capture/reconstruct read it as [nx, ny, nz, d]."""
    poses = tmp_path / "poses.txt"
    write_matrix_poses(poses, small["B"])
    out = tmp_path / "he.json"
    r = run(handeye_args(small["camera"], poses, small["paths"], out) + ["--board-plane", "--board-thickness", "0.004"])
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    plane = np.array(doc["support_plane"])
    # small's board lies in the base's z = 0 plane (base_from_target is a turn about z), seen from the
    # cameras' side; 4 mm of board thickness put the table 4 mm further from them
    assert abs(plane[2]) == pytest.approx(1.0, abs=2e-3)
    cams = np.einsum("nij,jk->nik", small["B"], read_handeye(out)[0])[:, :3, 3]
    assert np.all(cams @ plane[:3] + plane[3] > 0)
    board_origin = np.array(doc["base_from_target"])[:3, 3]
    assert board_origin @ plane[:3] + plane[3] == pytest.approx(0.004, abs=1e-3)
    assert "--support-plane " in r.stderr
    r = run(handeye_args(small["camera"], poses, small["paths"], tmp_path / "he2.json"))
    assert "support_plane" not in json.loads((tmp_path / "he2.json").read_text())
