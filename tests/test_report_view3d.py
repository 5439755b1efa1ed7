"""The report's 3D view: the scene it is given (cameras where they stood, silhouettes on
their image planes, every part in the pictures' colours, a cloud decimated and
quantised), a page under 3 MB, `report --open`, and the page in the system's headless
Chromium with WebGL on SwiftShader: it loads from the file with no console error and
no network request, draws, a layer switched off changes the pixels, a picked grasp is
highlighted, reset restores the view."""

from __future__ import annotations

import base64
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from shapesil_cli.main import cli
from stages import palette
from stages import report as rp
from stages import report_view3d as v3
from stages.formats.fileformats import read_json, write_json, write_ply
from stages.formats.superquadric_file import superquadric_document
from stages.formats.viewset import read_views
from stages.geometry import superquadric as sq
from stages.geometry.poses import apply, invert
from stages.sim.simulate import orthogonal_views, scene_from_dict, simulate_capture
from silhouette_fields import boundary_field, sample

PROJECT = Path(__file__).resolve().parents[1]
X_TRUE = np.array([0.3, 0.2, 0.4, 0.5, 0.7, 0.4, 1.1, -0.6, 0.05, -0.02, 0.03])
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"]
BACKGROUND = np.array([245, 247, 247])  # the canvas's clear colour #f7f7f5, BGR


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """A small simulated capture with lens distortion (truth.json beside it)."""
    root = tmp_path_factory.mktemp("v3cap")
    doc = {"format": "shapesil.scene/1", "units": "m",
           "object": {"type": "superquadric", "params": sq.vector_to_params(X_TRUE)},
           "camera": {"width": 320, "height": 240, "fov_deg": 50, "dist": [-0.12, 0.03, 0.001, -0.001, 0.0]},
           "views": orthogonal_views(2.5, focus=(0.05, 0, 0))}
    return simulate_capture(scene_from_dict(doc), root / "capture")


def test_quantised_points_come_back_within_half_a_step():
    rng = np.random.default_rng(3)
    p = rng.normal(size=(5000, 3)) * [0.1, 2.0, 0.01] + [0.6, -3, 0.05]
    q = v3.quantise(p)
    back = v3.dequantise(q)
    step = np.asarray(q["step"])
    assert np.all(step <= np.ptp(p, axis=0) / 65535 * (1 + 1e-9))
    assert np.all(np.abs(back - p) <= step / 2 + 1e-12)
    assert len(base64.b64decode(q["data"])) == 6 * len(p)              # 16 bits a coordinate


def test_a_large_cloud_is_decimated_to_a_seeded_subset_of_itself():
    p = np.random.default_rng(0).uniform(size=(100_000, 3))
    d = v3.decimate(p)
    assert len(d) == v3.MAX_POINTS
    assert len({tuple(r) for r in d} - {tuple(r) for r in p}) == 0
    assert np.array_equal(d, v3.decimate(p)) and np.array_equal(v3.decimate(p[:500]), p[:500])


def test_cameras_stand_where_the_views_say_and_their_silhouettes_lie_on_the_image_plane(capture):
    """Each frustum starts at the camera's centre; its image plane's corners are the image's
    corners seen through the pinhole at 0.3 of the distance to the object; the silhouette's
    outline drawn on it, seen back through the camera (with its lens distortion), lies on
    the silhouette's boundary."""
    views = read_views(capture)
    target = X_TRUE[8:11]
    worst = 0.0
    for v in views.views:
        sil = v.load_silhouette()
        c = v3.camera_frustum(v, v.load_image(), sil, target)
        T, K, W, H = v.world_from_camera, v.camera.K, v.camera.width, v.camera.height
        assert np.allclose(c["centre"], T[:3, 3], atol=1e-6)
        cam = apply(invert(T), np.array(c["corners"]))
        depth = 0.3 * np.dot(target - T[:3, 3], T[:3, 2])
        assert np.allclose(cam[:, 2], depth, atol=1e-5)
        px = (K @ (cam / cam[:, 2:3]).T).T[:, :2]
        assert np.allclose(px, [[-0.5, -0.5], [W - 0.5, -0.5], [W - 0.5, H - 0.5], [-0.5, H - 0.5]], atol=1e-3)
        img = cv2.imdecode(np.frombuffer(base64.b64decode(c["image"].split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (round(v3.IMAGE_WIDTH * H / W), v3.IMAGE_WIDTH, 3)
        field = boundary_field(sil)
        assert len(c["outline"]) >= 1
        for loop in c["outline"]:
            uv = v.camera.project(apply(invert(T), np.array(loop)))
            worst = max(worst, float(np.abs(sample(field, uv)).max()))
    assert worst <= 0.6, worst          # measured 0.5 px: the outline runs through the boundary pixels' centres


def test_every_part_is_drawn_in_its_own_colour_from_the_pictures_palette():
    X = np.array([X_TRUE, X_TRUE + np.array([0, 0, 0, 0, 0, 0, 0, 0, 0.5, 0.1, 0])])
    scene = v3.scene_data(X)
    assert [p["colour"] for p in scene["parts"]] == [palette.part_colour_hex(0), palette.part_colour_hex(1)]
    assert palette.part_colour_bgr(0) == rp.SQ_COLOR                      # part 1 is the pictures' magenta
    assert len(set(palette.PART_COLOURS_HEX)) == len(palette.PART_COLOURS_HEX)
    for p, x in zip(scene["parts"], X):
        V, F = sq.mesh(x, resolution=v3.MESH_RESOLUTION)
        back = v3.dequantise(p["V"])
        assert p["F"]["n"] == len(F) and np.all(np.abs(back - V) <= np.asarray(p["V"]["step"]) / 2 + 1e-12)
    # the grid is under the object, a round step, its label in the units
    g = scene["ground"]
    assert not g["known"] and g["step_label"].endswith("cm")
    assert g["centre"][2] <= min(v3.dequantise(p["V"])[:, 2].min() for p in scene["parts"]) + 1e-6


def test_a_name_that_closes_a_script_cannot_break_out_of_the_data():
    scene = v3.scene_data(X_TRUE[None])
    scene["units"] = "</script><script>alert(1)</script>"
    html = v3.panel_html(scene, "view3d")
    data = html.split('<script type="application/json" id="view3d-data">', 1)[1].split("</script>", 1)[0]
    assert json.loads(data)["units"] == scene["units"]


def write_run(folder, capture, x=X_TRUE):
    """A run folder as reconstruct writes it, the truth's superquadric as its result."""
    folder.mkdir(parents=True, exist_ok=True)
    fit = {"cost": 0.0, "iterations": 0, "options": {}, "warnings": [],
           "views": str(Path(capture).resolve())}
    write_json(folder / "superquadric.json", superquadric_document(x, fit=fit))
    write_ply(folder / "cloud.ply", sq.mesh(x, resolution=40)[0])
    return folder


def test_the_run_page_carries_the_panel_and_its_scripts_with_the_licence(capture, tmp_path):
    run = write_run(tmp_path / "run", capture)
    res = rp.run_report(run, tmp_path / "rep")
    page = (tmp_path / "rep" / "index.html").read_text()
    assert '<div class="view3d" data-scene="view3d-data">' in page
    assert '<script src="view3d/three.min.js"></script><script src="view3d/view3d.js"></script>' in page
    for name in ("three.min.js", "view3d.js", "LICENSE-three.txt"):
        assert (tmp_path / "rep" / "view3d" / name).is_file() and str(tmp_path / "rep" / "view3d" / name) in res["files"]
    assert "MIT" in (tmp_path / "rep" / "view3d" / "LICENSE-three.txt").read_text()
    assert "three.js 0.182.0" in (tmp_path / "rep" / "view3d" / "three.min.js").read_text()[:300]
    scene = json.loads(page.split('id="view3d-data">', 1)[1].split("</script>", 1)[0])
    assert [c["name"] for c in scene["cameras"]] == [v.name for v in read_views(capture).views]
    assert scene["truth"]["label"] == "truth (superquadric)" and "cloud" in scene
    # the static pictures stay
    assert (tmp_path / "rep" / "cloud.png").is_file() and len(list((tmp_path / "rep" / "views").glob("*.png"))) == 3


def test_report_open_opens_the_page_or_says_there_is_no_browser(capture, tmp_path, monkeypatch):
    import webbrowser

    run = write_run(tmp_path / "run", capture)
    opened = []
    monkeypatch.setattr(webbrowser, "open", lambda url, *a, **k: opened.append(url) or True)
    res = CliRunner().invoke(cli, ["report", str(run), "-o", str(tmp_path / "a"), "--open", "-q"])
    assert res.exit_code == 0, res.output
    assert res.stdout.strip() == str(tmp_path / "a" / "index.html")
    assert opened == [(tmp_path / "a" / "index.html").resolve().as_uri()]
    monkeypatch.setattr(webbrowser, "open", lambda url, *a, **k: False)
    res = CliRunner().invoke(cli, ["report", str(run), "-o", str(tmp_path / "b"), "--open"])
    assert res.exit_code == 0 and "no web browser found to open the report" in res.stderr
    assert (tmp_path / "b" / "index.html").resolve().as_uri() in res.stderr
    res = CliRunner().invoke(cli, ["report", str(run), "-o", str(tmp_path / "c")])   # no --open: nothing opened
    assert res.exit_code == 0 and len(opened) == 1


# --- the sample run, in a browser ------------------------------------------------------------

@pytest.fixture(scope="module")
def sample_page(tmp_path_factory):
    """The sample capture reconstructed, grasped on the table and reported: the page's path."""
    root = tmp_path_factory.mktemp("v3sample")
    run, rep = root / "run", root / "report"
    for args in (["reconstruct", str(PROJECT / "sample_data" / "box"), "-o", str(run)],
                 ["grasp", str(run / "superquadric.json"), "-o", str(run / "grasps.json"), "--support-plane", "0,0,1,0"],
                 ["report", str(run), "-o", str(rep)]):
        res = CliRunner().invoke(cli, [*args, "-q"])
        assert res.exit_code == 0, res.output
    return rep / "index.html"


@pytest.mark.slow
def test_a_typical_run_page_stays_under_3_mb(sample_page):
    total = sample_page.stat().st_size + sum(p.stat().st_size for p in (sample_page.parent / "view3d").iterdir())
    assert total < 3e6, total                  # measured 0.69 MB: page 0.13 MB, three.js 0.55 MB


@pytest.fixture(scope="module")
def browser():
    from playwright import sync_api   # the test extra; it drives the system's Chromium, never its own download

    if not Path(CHROMIUM).is_file():
        pytest.fail("chromium not found: the 3D view's tests drive the system's headless Chromium "
                    "(apt-get install -y chromium; .ci/run installs it)")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


def open_page(browser, path):
    """(page, console errors, requests) with ``path`` loaded from the file and the 3D view drawn."""
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    errors, requests = [], []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("request", lambda r: requests.append(r.url))
    page.goto(Path(path).resolve().as_uri())
    page.wait_for_selector("div.view3d[data-ready='1']", timeout=90_000)
    return page, errors, requests


def canvas(page):
    """The 3D canvas as a BGR array, after the frame the last change asked for is drawn."""
    page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
    png = page.locator("div.view3d canvas").screenshot()
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).astype(int)


def changed(a, b, tol=24):
    """Pixels whose colour differs by more than ``tol`` (sum over channels)."""
    return int((np.abs(a - b).sum(axis=2) > tol).sum())


@pytest.mark.slow
def test_the_sample_page_in_chromium(browser, sample_page, tmp_path):
    page, errors, requests = open_page(browser, sample_page)
    shot = canvas(page)
    drawn = changed(shot, BACKGROUND[None, None, :])
    assert drawn > 0.10 * shot.shape[0] * shot.shape[1], drawn        # measured 0.133 of the canvas
    # a layer switched off changes the pixels; on again, they come back
    for layer in ("cameras", "superquadric", "cloud", "grasps", "plane"):
        page.locator(f"input[data-layer='{layer}']").uncheck()
        assert changed(canvas(page), shot) > 1000, layer               # measured 1532 (cloud) to 40928 (plane)
        page.locator(f"input[data-layer='{layer}']").check()
    assert changed(canvas(page), shot) == 0
    # picking a grasp in the list highlights it (the others fade)
    item = page.locator("ol.v3-grasps li[data-grasp='1']")
    item.click()
    assert item.get_attribute("aria-pressed") == "true" and "picked" in item.get_attribute("class")
    picked = canvas(page)
    assert changed(picked, shot) > 4000                                  # measured 8280
    item.click()                                                         # again: all as drawn
    assert item.get_attribute("aria-pressed") == "false" and changed(canvas(page), shot) == 0
    # orbit with the mouse, then reset
    box = page.locator("div.view3d canvas").bounding_box()
    page.mouse.move(box["x"] + 300, box["y"] + 300)
    page.mouse.down()
    page.mouse.move(box["x"] + 450, box["y"] + 250, steps=5)
    page.mouse.up()
    assert changed(canvas(page), shot) > 30000                           # measured 77678
    page.locator("button[data-action='reset']").click()
    assert changed(canvas(page), shot) <= 10                             # measured 0
    page.locator("ol.v3-grasps li[data-grasp='0']").click()
    page.locator("div.view3d").screenshot(path=str(tmp_path / "report-3d.png"))
    assert not errors, errors
    assert requests and all(u.startswith(("file://", "data:")) for u in requests), requests
    # the picture in docs/ is this view (make docs-view3d re-shoots it); compared loosely
    docs = cv2.imread(str(PROJECT / "docs" / "img" / "report-3d.png")).astype(int)
    mine = cv2.imread(str(tmp_path / "report-3d.png")).astype(int)
    assert docs.shape == mine.shape
    assert changed(docs, mine) < 0.02 * docs.shape[0] * docs.shape[1]   # measured 0: SwiftShader draws the same pixels each time
    page.close()


@pytest.mark.slow
def test_a_batch_dataset_page_shares_the_index_scripts(browser, capture, tmp_path):
    caps = tmp_path / "caps"
    shutil.copytree(Path(capture).parent, caps / "one")
    res = CliRunner().invoke(cli, ["batch", str(caps), "-o", str(tmp_path / "results"), "-q", "-j", "1"])
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(cli, ["report", str(tmp_path / "results"), "-o", str(tmp_path / "rep"), "-q", "-j", "1"])
    assert res.exit_code == 0, res.output
    rep = tmp_path / "rep"
    assert (rep / "view3d" / "three.min.js").is_file() and not (rep / "datasets" / "one" / "view3d").exists()
    assert 'href="datasets/one/index.html#view3d">3D</a>' in (rep / "index.html").read_text()
    page, errors, requests = open_page(browser, rep / "datasets" / "one" / "index.html")
    assert changed(canvas(page), BACKGROUND[None, None, :]) > 30_000     # measured 42133
    assert not errors and all(u.startswith(("file://", "data:")) for u in requests), (errors, requests)
    page.close()
