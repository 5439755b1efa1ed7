"""Bad input to the core commands: one-line errors naming the file, exit 1 (2 for usage), nothing left behind."""

import json
import os
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from shapesil_cli.main import cli
from stages.formats.fileformats import write_ply
from stages.sim.scene_suite import thesis_table1
from stages.sim.simulate import scene_from_dict, simulate_capture


@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cap") / "cap"
    simulate_capture(scene_from_dict(thesis_table1("cube", camera={"width": 320, "height": 240, "fov_deg": 50})), d)
    return d


@pytest.fixture
def work(tmp_path, capture_dir):
    """A fresh copy of the capture to spoil."""
    d = tmp_path / "cap"
    shutil.copytree(capture_dir, d)
    return d


def spoil(d, fn):
    doc = json.loads((d / "views.json").read_text())
    fn(doc)
    (d / "views.json").write_text(json.dumps(doc))
    return d / "views.json"


def run(args):
    r = CliRunner().invoke(cli, [str(a) for a in args])
    return r


def assert_clean_failure(r, out, *needles, code=1):
    assert r.exit_code == code, r.output
    assert "Traceback" not in r.output
    lines = [line for line in r.output.splitlines() if line.strip()]
    assert lines[-1].startswith("Error:"), r.output
    for n in needles:
        assert str(n) in r.output, (n, r.output)
    assert not os.path.exists(out)
    leftovers = [p for p in os.listdir(os.path.dirname(out)) if p.startswith(".")]
    assert leftovers == []


def nan_pose(doc):
    doc["views"][0]["world_from_camera"][0][3] = float("nan")


def skew_pose(doc):
    doc["views"][1]["world_from_camera"][0][0] = 1.5


def singular_k(doc):
    doc["views"][2]["camera"]["K"] = [[0, 0, 160], [0, 0, 120], [0, 0, 1]]


def wrong_size(doc):
    doc["views"][0]["camera"]["width"] = 640


def one_view(doc):
    doc["views"] = doc["views"][:1]


def newer(doc):
    doc["format"] = "shapesil.views/7"


def wrong_kind(doc):
    doc["format"] = "shapesil.scene/1"


def missing_sil(doc):
    doc["views"][1]["silhouette"] = "silhouettes/gone.png"


@pytest.mark.parametrize("command", ["carve", "reconstruct"])
@pytest.mark.parametrize("fn, needles", [
    (nan_pose, ["views/0/world_from_camera/0/3 is NaN, not a finite number"]),
    (skew_pose, ["view 'view_01' world_from_camera: rotation is not orthonormal"]),
    (singular_k, ["view 'view_02' camera: K is not invertible"]),
    (wrong_size, ["view_00.png: image is 320x240 but the camera of view 'view_00' is 640x240"]),
    (one_view, ["at least two views"]),
    (newer, ["newer than this shapesil reads"]),
    (wrong_kind, ["is a 'scene' file, expected 'views'"]),
    (missing_sil, ["gone.png: no such file"]),
])
def test_spoiled_views(work, command, fn, needles):
    views = spoil(work, fn)
    out = work.parent / ("cloud.ply" if command == "carve" else "out")
    r = run([command, views, "-o", out])
    assert_clean_failure(r, out, *needles)
    if fn not in (newer, wrong_kind):
        assert str(views) in r.output or "view_0" in r.output


@pytest.mark.parametrize("command", ["carve", "reconstruct"])
def test_missing_and_malformed_views(tmp_path, command):
    out = tmp_path / "o"
    r = run([command, tmp_path / "nope.json", "-o", out])
    assert_clean_failure(r, out, "nope.json: no such file")
    (tmp_path / "bad.json").write_text('{"format": "shapesil.views/1", "views": [')
    r = run([command, tmp_path / "bad.json", "-o", out])
    assert_clean_failure(r, out, "bad.json: malformed JSON")


def test_unreadable_silhouette(work):
    (work / "silhouettes" / "view_01.png").write_bytes(b"not a png")
    r = run(["carve", work / "views.json", "-o", work.parent / "c.ply"])
    assert_clean_failure(r, work.parent / "c.ply", "view_01.png: not a readable image")


def test_empty_silhouette_names_the_view(work):
    import cv2

    cv2.imwrite(str(work / "silhouettes" / "view_02.png"), np.zeros((240, 320), np.uint8))
    r = run(["reconstruct", work, "-o", work.parent / "out"])
    assert_clean_failure(r, work.parent / "out", "view 'view_02': the silhouette is empty")


@pytest.mark.parametrize("make, needles", [
    (lambda p: write_ply(p, np.random.default_rng(0).normal(size=(10, 3))), ["has 10 points, need at least 20"]),
    (lambda p: p.write_text("nonsense"), ["not a PLY file"]),
])
def test_bad_clouds_for_fit(tmp_path, make, needles):
    cloud = tmp_path / "cloud.ply"
    make(cloud)
    before = cloud.read_bytes()
    out = tmp_path / "sq.json"
    r = run(["fit", cloud, "-o", out])
    assert_clean_failure(r, out, str(cloud), *needles)
    assert cloud.read_bytes() == before  # input untouched


def test_fit_missing_cloud(tmp_path):
    r = run(["fit", tmp_path / "none.ply", "-o", tmp_path / "sq.json"])
    assert_clean_failure(r, tmp_path / "sq.json", "none.ply: no such file")


def test_evaluate_bad_inputs(tmp_path, capture_dir):
    truth = capture_dir / "truth.json"
    (tmp_path / "sq.json").write_text('{"format": "shapesil.superquadric/3", "parts": []}')
    r = run(["evaluate", tmp_path / "sq.json", "--truth", truth])
    assert r.exit_code == 1 and "newer than this shapesil reads" in r.output
    (tmp_path / "sq.json").write_text(json.dumps({"format": "shapesil.superquadric/1", "params": {"a1": 1}}))
    r = run(["evaluate", tmp_path / "sq.json", "--truth", truth])
    assert r.exit_code == 1 and "sq.json: invalid superquadric file at params" in r.output
    r = run(["evaluate", tmp_path / "sq.json"])
    assert r.exit_code == 2 and "--truth" in r.output


def test_outputs_are_not_overwritten_and_inputs_not_modified(work):
    before = {p: p.read_bytes() for p in work.rglob("*") if p.is_file()}
    out = work.parent / "cloud.ply"
    out.write_text("precious")
    r = run(["carve", work, "-o", out])
    assert r.exit_code == 1 and "already exists and shapesil did not write it" in r.output
    assert "use --overwrite" not in r.output  # --overwrite would not replace it either: no dead-end hint
    r = run(["carve", work, "-o", out, "--overwrite"])
    assert r.exit_code == 1 and out.read_text() == "precious"
    out.unlink()
    assert run(["carve", work, "-o", out]).exit_code == 0
    r = run(["carve", work, "-o", out])
    assert r.exit_code == 1 and "already exists (use --overwrite" in r.output
    r = run(["carve", work, "-o", out, "--overwrite"])  # its own cloud: replaced
    assert r.exit_code == 0
    assert out.read_bytes().startswith(b"ply")
    assert {p: p.read_bytes() for p in work.rglob("*") if p.is_file()} == before


def test_bad_usage_is_exit_code_2(work):
    assert run(["carve", work]).exit_code == 2                       # no -o
    assert run(["reconstruct", work, "-o", "x", "--points", "abc"]).exit_code == 2
    assert run(["fit"]).exit_code == 2
    assert run(["nonsense-command"]).exit_code == 2


# --- inputs that say what they mean ------------------------------------------------------------

def misspelt_silhouette(doc):
    doc["views"][1]["silhoutte"] = doc["views"][1].pop("silhouette")


def misspelt_plane(doc):
    doc["suport_plane"] = [0, 0, 1, 0]


def misspelt_camera_key(doc):
    doc["views"][0]["camera"]["distortion"] = doc["views"][0]["camera"].pop("dist", [0, 0, 0, 0, 0])


@pytest.mark.parametrize("command", ["carve", "reconstruct", "segment"])
@pytest.mark.parametrize("fn, needles", [
    (misspelt_silhouette, ["view 'view_01': unknown key 'silhoutte'; did you mean 'silhouette'?"]),
    (misspelt_plane, ["unknown key 'suport_plane'; did you mean 'support_plane'?"]),
    (misspelt_camera_key, ["view 'view_00' camera: unknown key 'distortion'"]),
])
def test_an_unknown_key_in_views_json_is_an_error_naming_the_closest_known_one(work, command, fn, needles):
    views = spoil(work, fn)
    out = work.parent / ("cloud.ply" if command == "carve" else "out")
    r = run([command, views, "-o", out])
    assert_clean_failure(r, out, str(views), *needles)


def test_a_key_of_its_own_is_kept(work, tmp_path):
    views = spoil(work, lambda d: d.update({"x-lab": {"bench": 3}}))
    r = run(["segment", views, "-o", tmp_path / "seg", "--segment-method", "nonblack"])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "seg" / "views.json").read_text())["x-lab"] == {"bench": 3}


def test_unit_names_are_normalised_on_read_so_every_command_agrees(work, tmp_path):
    views = spoil(work, lambda d: d.update({"units": "meter"}))
    truth = json.loads((work / "truth.json").read_text())
    truth["units"] = "metres"
    (work / "truth.json").write_text(json.dumps(truth))
    out = tmp_path / "out"
    r = run(["reconstruct", views, "-o", out, "--no-refine"])
    assert r.exit_code == 0, r.output
    assert json.loads((out / "superquadric.json").read_text())["units"] == "m"
    r = run(["evaluate", out / "superquadric.json", "--truth", work / "truth.json"])
    assert r.exit_code == 0, r.output
    bad = spoil(work, lambda d: d.update({"units": "furlong"}))
    r = run(["carve", bad, "-o", tmp_path / "c.ply"])
    assert_clean_failure(r, tmp_path / "c.ply", "units: unknown length unit 'furlong' (known: m, dm, cm, mm")


def test_nan_points_are_dropped_with_a_warning_giving_the_count(tmp_path):
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(300, 3)) * [0.03, 0.02, 0.01]
    pts[::10] = np.nan  # a depth camera's "no depth here"
    pts[5] = [np.inf, 0, 0]
    cloud = tmp_path / "depth.ply"
    write_ply(cloud, pts)
    r = run(["fit", cloud, "-o", tmp_path / "sq.json"])
    assert r.exit_code == 0, r.output
    assert f"{cloud}: dropped 31 of 300 point(s) with NaN or infinite coordinates" in r.stderr
    all_bad = tmp_path / "none.ply"
    write_ply(all_bad, np.full((30, 3), np.nan))
    r = run(["fit", all_bad, "-o", tmp_path / "sq2.json"])
    assert_clean_failure(r, tmp_path / "sq2.json", "has 0 points after dropping 30 with NaN or infinite")


def test_an_unknown_gripper_preset_is_a_usage_error_listing_the_presets(tmp_path, capture_dir):
    r = run(["grasp", tmp_path / "sq.json", "-o", tmp_path / "g.json", "--gripper", "robotiq-2f58"])
    assert r.exit_code == 2, r.output
    assert "'robotiq-2f58' is not a built-in gripper (did you mean 'robotiq-2f85'?)" in r.output
    assert "panda, robotiq-2f85, robotiq-2f140" in r.output and "no such file" not in r.output
