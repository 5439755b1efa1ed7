import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from shapesil_cli.main import cli
from stages.formats.solid_file import solid_from_dict
from stages.geometry.camera_model import Camera, simple_camera
from stages.geometry.poses import orbit_pose, zyz_to_matrix
from stages.sim.simulate import render_silhouette, render_view

DIST = [-0.25, 0.08, 0.001, -0.0005, -0.01]


def exact_ellipsoid_mask(cam, T, centre, radii, R):
    """Per pixel: does the (undistorted) ray through the pixel centre hit the ellipsoid?"""
    rays = cam.pixel_grid_normalized().reshape(-1, 2)
    d_cam = np.column_stack([rays, np.ones(len(rays))])
    d = d_cam @ T[:3, :3].T @ R / radii            # ray direction in the unit-sphere frame
    o = (R.T @ (T[:3, 3] - centre)) / radii        # camera centre in that frame
    a, b, c = (d * d).sum(1), 2 * d @ o, o @ o - 1
    return (b * b - 4 * a * c >= 0).reshape(cam.height, cam.width)


@pytest.mark.parametrize("dist", [None, DIST])
@pytest.mark.parametrize("pos", [[0, 0, 0], [0.8, 0.5, 0.3]])
def test_sphere_and_ellipsoid_silhouettes_match_the_analytic_projection(dist, pos):
    cam = simple_camera(640, 480, 60, dist)
    T = orbit_pose(30, 20, 4.0, [0, 0, 0])
    for radii, ang in (([1, 1, 1], [0, 0, 0]), ([1.0, 0.6, 0.4], [0.4, 0.9, -0.3])):
        solid = solid_from_dict({"type": "ellipsoid", "radii": radii, "pose": {"position": pos, "euler_zyz": ang}})
        mask = render_silhouette(solid, cam, T)
        exact = exact_ellipsoid_mask(cam, T, np.array(pos, float), np.array(radii, float), zyz_to_matrix(*ang))
        area = exact.sum()
        assert abs(mask.sum() - area) / area < 0.002  # the issue asks for 1%
        assert np.count_nonzero(mask != exact) < 0.004 * area


def test_sphere_area_matches_the_closed_form():
    cam = simple_camera(1280, 960, 50)
    T = orbit_pose(10, 40, 5.0, [0, 0, 0])
    mask = render_silhouette(solid_from_dict({"type": "sphere", "radius": 1.0}), cam, T)
    f = cam.K[0, 0]
    expected = math.pi * (f * 1.0 / math.sqrt(5.0 ** 2 - 1.0)) ** 2  # centred: a circle
    assert mask.sum() == pytest.approx(expected, rel=0.003)


def test_plain_image_is_non_black_exactly_on_the_silhouette():
    cam = simple_camera(320, 240, 50, DIST)
    T = orbit_pose(0, 35, 3.0, [0, 0, 0])
    for obj in ({"type": "box", "size": [1, 0.8, 0.6], "pose": {"euler_zyz_deg": [20, 30, 0]}},
                {"type": "union", "parts": [{"type": "box", "size": [1, 0.3, 0.3]},
                                            {"type": "box", "size": [0.3, 0.3, 1], "pose": {"position": [0.35, 0, 0.35]}}]}):
        img, mask = render_view(solid_from_dict(obj), cam, T)
        assert np.array_equal(img.max(axis=2) > 0, mask)
        assert img[mask][:, 2].mean() > img[mask][:, 0].mean()  # red object (BGR)


def test_behind_camera_is_an_error():
    from stages.errors import ShapesilError

    cam = simple_camera(320, 240, 50)
    T = orbit_pose(0, 0, 1.0, [0, 0, 0])
    with pytest.raises(ShapesilError, match="in front of the camera"):
        render_silhouette(solid_from_dict({"type": "sphere", "radius": 2.0}), cam, T)


def scene_file(tmp_path, **over):
    doc = {"format": "shapesil.scene/1", "units": "mm",
           "object": {"type": "cylinder", "radius": 20, "height": 60, "pose": {"position": [880, -924, 865]}},
           "camera": {"width": 320, "height": 240, "fov_deg": 50, "dist": DIST},
           "views": [{"azimuth_deg": a, "elevation_deg": 35.26, "distance": 300, "focus": [880, -924, 865]} for a in (0, 120, 240)]
           + [{"name": "explicit", "world_from_camera": orbit_pose(60, 50, 300, [880, -924, 865]).tolist()}]}
    doc.update(over)
    p = tmp_path / "scene.json"
    p.write_text(json.dumps(doc))
    return p


def test_simulate_cli_writes_a_complete_capture(tmp_path):
    from stages.formats.solid_file import read_truth
    from stages.formats.viewset import read_views

    r = CliRunner().invoke(cli, ["simulate", str(scene_file(tmp_path)), "-o", str(tmp_path / "cap")])
    assert r.exit_code == 0, r.output
    assert r.stdout.strip() == str(tmp_path / "cap" / "views.json")
    vs = read_views(tmp_path / "cap" / "views.json")
    assert vs.units == "mm" and [v.name for v in vs.views] == ["view_00", "view_01", "view_02", "explicit"]
    solid, doc = read_truth(tmp_path / "cap" / "truth.json")
    assert doc["volume"] == pytest.approx(math.pi * 20 ** 2 * 60)
    assert doc["superquadric"]["e2"] == 1.0 and doc["superquadric"]["a3"] == 30
    for v in vs.views:
        mask = v.load_silhouette()
        assert mask.any() and v.load_image().shape == (240, 320, 3)
        # the truth silhouette re-rendered from the written files agrees exactly
        assert np.array_equal(mask, render_silhouette(solid, v.camera, v.world_from_camera))
    assert (tmp_path / "cap" / "scene.json").is_file()
    r = CliRunner().invoke(cli, ["simulate", str(scene_file(tmp_path)), "-o", str(tmp_path / "cap")])
    assert r.exit_code == 1 and "already exists and is not empty (use --overwrite" in r.output


@pytest.mark.parametrize("over, message", [
    ({"object": {"type": "torus"}}, "object/type"),
    ({"object": {"type": "box"}}, "missing 'size'"),
    ({"object": {"type": "box", "size": [1, -1, 1]}}, "size must be positive"),
    ({"views": [{"azimuth_deg": 0}]}, "missing elevation_deg, distance"),
    ({"camera": {"K": [[0, 0, 0], [0, 0, 0], [0, 0, 1]], "width": 10, "height": 10}}, "K is not invertible"),
    ({"object": {"type": "mesh", "path": "nope.stl"}}, "nope.stl: no such file"),
])
def test_bad_scenes_give_one_line_errors_and_no_output(tmp_path, over, message):
    r = CliRunner().invoke(cli, ["simulate", str(scene_file(tmp_path, **over)), "-o", str(tmp_path / "cap")])
    assert r.exit_code == 1
    assert message in r.output and "Traceback" not in r.output
    assert not (tmp_path / "cap").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["scene.json"]


def test_mesh_object_from_file(tmp_path):
    import trimesh

    trimesh.creation.icosphere(4, radius=20).export(tmp_path / "ball.stl")
    p = scene_file(tmp_path, object={"type": "mesh", "path": "ball.stl", "pose": {"position": [880, -924, 865]}})
    r = CliRunner().invoke(cli, ["simulate", str(p), "-o", str(tmp_path / "cap")])
    assert r.exit_code == 0, r.output
    from stages.formats.solid_file import read_truth

    solid, doc = read_truth(tmp_path / "cap" / "truth.json")
    assert doc["volume"] == pytest.approx(4 / 3 * math.pi * 20 ** 3, rel=0.01)
    assert solid.contains(np.array([[880, -924, 865], [880, -924, 890]])).tolist() == [True, False]


def test_the_simulators_lens_is_opencv_and_the_camera_model_agrees_with_it():
    """Simulated distortion goes through cv2.projectPoints (stages.sim.lens), an oracle
    independent of the camera model that carve and refine invert."""
    import inspect

    from stages.sim import lens
    from stages.sim import simulate as simmod

    assert "camera.normalized_to_pixels" not in inspect.getsource(simmod)
    cam = Camera.checked(1280, 960, [[1100.0, 0, 641.0], [0, 1105.0, 478.0], [0, 0, 1]],
                         [-0.25, 0.12, 0.001, -0.0015, -0.02])
    rng = np.random.default_rng(3)
    xy = rng.uniform([-0.55, -0.42], [0.55, 0.42], size=(2000, 2))
    ours = cam.normalized_to_pixels(xy)
    opencv = lens.normalized_to_pixels(cam, xy)
    assert np.abs(ours - opencv).max() < 1e-8
    back = cam.pixels_to_normalized(opencv)  # the pipeline's inverse recovers OpenCV's forward model
    assert np.abs(back - xy).max() < 1e-9


def test_the_realistic_suites_pose_error_conditions():
    """realistic_suite.POSE_ERRORS: "half" and "twice" turn every camera by exactly half and twice the
    prior's 0.2 deg and move it by 0.1 / 0.4 % of its distance; "heavy-tailed" scales each by |t_3| over
    its median, so half the cameras are off by less than the prior and a few by several times it."""
    from stages.geometry.poses import look_at
    from stages.sim.realistic_suite import POSE_ERRORS, pose_error

    target = np.array([0.6, 0.1, 0.05])
    T = look_at(target + [0.3, 0.0, 0.2], target)
    dist = float(np.linalg.norm(T[:3, 3] - target))

    def errors(name, n):
        deg, fraction, dof = POSE_ERRORS[name]
        rng = np.random.default_rng(11)
        out = []
        for _ in range(n):
            P = pose_error(T, rng, target, deg, fraction, dof)
            turn = math.degrees(math.acos(np.clip((np.trace(T[:3, :3].T @ P[:3, :3]) - 1) / 2, -1, 1)))
            out.append((turn, np.linalg.norm(P[:3, 3] - T[:3, 3]) / dist))
        return np.array(out)

    for name, (deg, frac) in {"prior": (0.2, 0.002), "half": (0.1, 0.001), "twice": (0.4, 0.004)}.items():
        e = errors(name, 20)
        assert np.allclose(e[:, 0], deg, atol=1e-6) and np.allclose(e[:, 1], frac, rtol=1e-9), name
    e = errors("heavy-tailed", 4000)
    assert np.median(e[:, 0]) == pytest.approx(0.2, rel=0.06) and np.median(e[:, 1]) == pytest.approx(0.002, rel=0.06)
    # one in ten more than 3.08 times the prior (|t_3|'s 0.95 quantile 2.353 over its median 0.765), one in fifty 5.94
    assert np.mean(e[:, 0] > 0.2 * 3.077) == pytest.approx(0.10, abs=0.015)
    assert np.mean(e[:, 0] > 0.2 * 5.936) == pytest.approx(0.02, abs=0.008)
