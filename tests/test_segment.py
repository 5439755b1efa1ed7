"""The segment stage: methods, accuracy on realistic simulated and real images, checks, files, CLI."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from shapesil_cli.main import cli
from stages.errors import ShapesilError
from stages.formats.fileformats import read_mask, write_image
from stages.formats.viewset import read_views
from stages.segment import (
    SegmentOptions,
    check_silhouettes,
    colour_window,
    fill_holes,
    method_options,
    postprocess,
    run_segment,
    segment_auto,
    segment_color,
    segment_images,
    segment_nonblack,
)
from stages.sim import scenery
from stages.sim.simulate import orbit_views, render_view, scene_from_dict, simulate_capture

COLOURS = {
    "red": [200, 30, 30],
    "green": [40, 170, 60],
    "blue": [40, 70, 200],
    "yellow": [230, 200, 40],
    "grey": [190, 190, 185],
    "dark": [45, 40, 40],
}
OBJECTS = [
    {"type": "superquadric", "params": {"a1": 0.05, "a2": 0.035, "a3": 0.06, "e1": 0.5, "e2": 0.8,
                                        "phi": 0.3, "theta": 0.4, "psi": 0.2}},
    {"type": "box", "size": [0.09, 0.06, 0.07], "pose": {"euler_zyz_deg": [20, 30, 10]}},
]


def iou(a, b):
    return float((a & b).sum() / max((a | b).sum(), 1))


def scene_doc(color, obj, seed, size=(640, 480), views=None, render=None):
    return {
        "format": "shapesil.scene/1",
        "object": dict(obj, color=list(color)),
        "camera": {"width": size[0], "height": size[1], "fov_deg": 50},
        "views": views or orbit_views([20 * seed, 20 * seed + 120, 20 * seed + 240], [35, 20, 50], 0.35),
        "render": {"style": "realistic", "seed": seed, **(render or {})},
    }


def render_all(doc):
    sc = scene_from_dict(doc)
    rng = np.random.default_rng(doc["render"]["seed"])
    return [render_view(sc.solid, sc.camera, T, sc.render, rng) for _, T in sc.poses]


@pytest.fixture(scope="module")
def realistic():
    """colour -> list of (image, exact mask): 2 scenes x 3 views, 640x480, realistic style."""
    out = {}
    for name, color in COLOURS.items():
        out[name] = []
        for seed, obj in enumerate(OBJECTS):
            out[name] += render_all(scene_doc(color, obj, seed + 11))
    return out


# --- accuracy on realistic simulated images ------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("colour", list(COLOURS))
def test_auto_is_accurate_for_every_colour(realistic, colour):
    views = realistic[colour]
    for scene in (views[:3], views[3:]):
        masks = segment_auto([im for im, _ in scene])
        for m, (_, truth) in zip(masks, scene):
            assert iou(m, truth) >= 0.988    # the least of every colour 0.991 (dark) measured


@pytest.mark.slow
def test_color_method_is_accurate_on_red_objects(realistic):
    for image, truth in realistic["red"]:
        mask, info = segment_color(image)
        assert info["seed_on_object"] and not info["notes"]
        assert iou(mask, truth) >= 0.98


@pytest.mark.slow
def test_auto_copes_with_harsh_light_and_heavy_compression():
    views = render_all(scene_doc(COLOURS["blue"], OBJECTS[0], 5, render={"light_gradient": 1.0, "jpeg_quality": 40,
                                                                        "noise_sigma": 6.0, "distractors": 8}))
    masks = segment_auto([im for im, _ in views])
    assert min(iou(m, t) for m, (_, t) in zip(masks, views)) >= 0.985   # 0.990 measured


@pytest.mark.slow
def test_auto_with_an_empty_scene_image(monkeypatch):
    doc = scene_doc(COLOURS["grey"], OBJECTS[1], 4)
    views = render_all(doc)
    original = scenery.compose_realistic
    monkeypatch.setattr(scenery, "compose_realistic", lambda *a, **k: original(*a, **k, with_object=False))
    empties = [im for im, _ in render_all(doc)]
    masks = segment_auto([im for im, _ in views], empties)
    assert min(iou(m, t) for m, (_, t) in zip(masks, views)) >= 0.98
    # one view alone (no cross-view check) still finds the object with its background
    (single,) = segment_auto([views[1][0]], [empties[1]])
    assert iou(single, views[1][1]) >= 0.98


@pytest.mark.slow
def test_auto_at_full_size():
    views = render_all(scene_doc(COLOURS["green"], OBJECTS[0], 2, size=(1280, 960)))
    masks = segment_auto([im for im, _ in views])
    assert min(iou(m, t) for m, (_, t) in zip(masks, views)) >= 0.995   # 0.998 measured


def test_auto_keeps_a_shaded_flank_darker_than_the_lit_face_is_from_the_background():
    """A bar lit from above on a dull purple table, its colour falling to 0.3 of itself along its lower flank:
    that flank is nearer the table than the mean of the bar's lit face, but near the shade just inside it
    (step 4's nearest colour; with the local means alone the flank was lost: IoU 0.957-0.973)."""
    rng = np.random.default_rng(3)
    images, truths = [], []
    for _ in range(3):
        img = np.array([60.0, 30.0, 60.0]) + rng.normal(0, 10, (480, 640, 3))
        truth = np.zeros((480, 640), bool)
        truth[200:260, 160:480] = True
        shade = np.linspace(1.0, 0.3, 60)[:, None, None]
        img[200:260, 160:480] = np.array([150, 30, 200]) * shade + rng.normal(0, 4, (60, 320, 3))
        images.append(np.clip(img, 0, 255).astype(np.uint8))
        truths.append(truth)
    for m, t in zip(segment_auto(images), truths):
        assert iou(m, t) >= 0.99        # 0.996 measured
        assert m[255:260, 200:440].mean() > 0.9


def test_the_nearest_colour_is_the_colour_next_to_each_pixel():
    """Step 4's nearest colour: each query pixel gets the 3x3 mean of the side's pixels around the side pixel
    nearest it (OpenCV's labelled distance transform numbers the side's pixels in raster order)."""
    from stages.segment import _nearest_colour

    img = np.zeros((40, 60, 3), np.float32)
    img[:, :20] = [10, 20, 30]       # the side: three bands of colour
    img[:, 20:40] = [100, 0, 0]
    img[:, 40:] = [0, 0, 200]
    side = np.ones((40, 60), np.float32)
    side[10:30, 5:55] = 0            # a hole the query pixels lie in
    ys, xs = np.array([20, 20, 20, 11]), np.array([6, 30, 53, 30])
    got = _nearest_colour(img, side, ys, xs)
    np.testing.assert_allclose(got, [[10, 20, 30], [100, 0, 0], [0, 0, 200], [100, 0, 0]])
    assert np.isinf(_nearest_colour(img, np.zeros_like(side), ys, xs)).all()


def test_auto_on_one_view_of_a_textured_table():
    # one view has no cross-view check: fine without clutter touching the object
    (image, truth), = render_all(scene_doc(COLOURS["yellow"], OBJECTS[1], 6, size=(480, 360),
                                           views=orbit_views([30], [35], 0.35),
                                           render={"background_texture": "textured"}))
    (mask,) = segment_auto([image])
    assert iou(mask, truth) >= 0.97


# --- the real Middlebury photographs ---------------------------------------------------------------

def recipe(image):
    """The Middlebury authors' silhouettes: grey > 0.19, dilate 10 px, erode 7 px."""
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return postprocess(grey > 0.19 * 255, dilate=10, erode=7)


# In these three temple views the lit backdrop cloth touches the temple and passes
# the recipe's threshold, so the recipe's silhouette includes a patch of cloth
# (checked by eye); there ``auto`` must stay inside the recipe instead.
CLOTH_IN_RECIPE = {"templeSR0001.png", "templeSR0002.png", "templeSR0011.png"}


@pytest.mark.slow
@pytest.mark.parametrize("dataset", ["dinoSparseRing", "templeSparseRing"])
def test_auto_agrees_with_the_middlebury_recipe(shared_data, dataset):
    from stages.segment import colour_agreements

    files = sorted((shared_data / "middlebury" / dataset).glob("*.png"))
    assert len(files) == 16
    images = [cv2.imread(str(f)) for f in files]
    # real objects with see-through gaps (the temple's columns): keep holes, and
    # grow the silhouettes as the recipe does so like is compared with like
    masks, notes = segment_images(images, "auto", {"holes": "keep", "dilate": 10, "erode": 7})
    # one real object in every view shares its colours far above step 6's 0.5 (dino 0.83, temple 0.87)
    assert colour_agreements(images, masks).mean() > 0.8 and not any("shared little colour" in n for n in notes)
    for f, image, mask in zip(files, images, masks):
        ref = recipe(image)
        n, lab, stats, _ = cv2.connectedComponentsWithStats(ref.astype(np.uint8))
        ref = lab == 1 + np.argmax(stats[1:, cv2.CC_STAT_AREA])  # the object, not loose cloth specks
        if f.name in CLOTH_IN_RECIPE:
            assert (mask & ref).sum() / mask.sum() >= 0.98, f.name
            assert iou(mask, ref) >= 0.85, f.name
        else:
            assert iou(mask, ref) >= 0.95, f.name


# --- reconstruct loses little on segmented images ------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("colour,obj", [("red", OBJECTS[0]), ("green", OBJECTS[1])])
def test_reconstruct_from_segmented_images_loses_little(colour, obj):
    from stages.evaluate import evaluate_params
    from stages.formats.viewset import View, ViewSet
    from stages.reconstruct import reconstruct_viewset

    doc = scene_doc(COLOURS[colour], obj, 5, views=orbit_views([10, 100, 190, 280], [35, 50, 25, 40], 0.35))
    sc = scene_from_dict(doc)
    views = render_all(doc)
    vs = ViewSet([View(n, sc.camera, T) for n, T in sc.poses])
    exact = evaluate_params(reconstruct_viewset(vs, masks=[m for _, m in views]).params, sc.solid)["iou"]
    masks, _ = segment_images([im for im, _ in views], "auto")
    segmented = evaluate_params(reconstruct_viewset(vs, masks=masks).params, sc.solid)["iou"]
    assert exact > 0.95
    assert exact - segmented <= 0.02


# --- the methods on small synthetic images -----------------------------------------------------------

def disc_image(colour_bgr, background=(30, 90, 30), size=(160, 120), radius=30, centre=None):
    img = np.empty((size[1], size[0], 3), np.uint8)
    img[:] = background
    c = centre or (size[0] // 2, size[1] // 2)
    cv2.circle(img, c, radius, colour_bgr, -1)
    mask = np.zeros(img.shape[:2], np.uint8)
    cv2.circle(mask, c, radius, 1, -1)
    return img, mask > 0


def test_nonblack_is_any_lit_pixel():
    img = np.zeros((4, 5, 3), np.uint8)
    img[1, 2] = (0, 0, 1)
    img[3, 4] = (0, 9, 0)
    assert segment_nonblack(img).sum() == 2
    assert segment_nonblack(img, threshold=5).tolist() == (img.max(axis=2) > 5).tolist()


def test_colour_window_wraps_around_red():
    hues = np.array([[0, 10, 19, 20, 90, 160, 161, 179]], np.uint8)
    hsv = np.stack([hues, np.full_like(hues, 200), np.full_like(hues, 200)], axis=2)
    bgr = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)
    back = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)[..., 0]
    win = colour_window(bgr)
    assert win[0].tolist() == [bool(h < 20 or h > 160) for h in back[0]]
    assert win[0, 0] and win[0, -1] and not win[0, 4]
    pale = bgr.copy()
    pale[:] = cv2.cvtColor(np.stack([hues, np.full_like(hues, 100), np.full_like(hues, 200)], 2), cv2.COLOR_HSV2BGR)
    assert not colour_window(pale).any()  # saturation 100 < 150


def test_color_method_finds_a_red_disc_and_fills_its_holes():
    img, truth = disc_image((30, 30, 200))
    cv2.circle(img, (92, 60), 5, (30, 90, 30), -1)  # a green hole
    mask, info = segment_color(img)
    assert info["seed_on_object"] and info["notes"] == []
    assert abs(info["seed"][0] - 80) <= 2 and info["seed"][1] == 60
    assert iou(mask, truth) > 0.99


def test_color_method_says_when_the_seed_is_off_the_object():
    img = np.full((120, 160, 3), (30, 90, 30), np.uint8)
    cv2.circle(img, (80, 60), 40, (30, 30, 200), 12)  # a red ring: its centroid is the green middle
    mask, info = segment_color(img)
    assert not info["seed_on_object"]
    assert "not on the object" in info["notes"][0]
    ring = colour_window(img)
    assert ring[info["seed"][1], info["seed"][0]]
    assert mask.sum() >= ring.sum()  # the ring, with its hole filled


def test_color_method_with_nothing_in_the_window():
    img, _ = disc_image((200, 30, 30))  # blue
    mask, info = segment_color(img)
    assert not mask.any() and "no pixel is in the colour window" in info["notes"][0]


def test_color_flood_stops_at_a_colour_step():
    img, truth = disc_image((30, 30, 200))
    cv2.rectangle(img, (0, 0), (159, 10), (40, 40, 140), -1)  # another red thing, 60 levels darker, elsewhere
    mask, _ = segment_color(img, flood_range=45)
    assert iou(mask, truth) > 0.99


def test_auto_on_a_plain_image_and_empty_input_cases():
    img, truth = disc_image((40, 200, 230), size=(320, 240), radius=50)
    (mask,) = segment_auto([img])
    assert iou(mask, truth) > 0.97
    with pytest.raises(ShapesilError, match="holes"):
        segment_auto([img], holes="maybe")
    with pytest.raises(ShapesilError, match="backgrounds"):
        segment_auto([img], [img, img])


def test_fill_holes_and_postprocess():
    m = np.zeros((20, 20), bool)
    m[5:15, 5:15] = True
    m[9:11, 9:11] = False
    assert fill_holes(m)[9:11, 9:11].all()
    edge = np.zeros((20, 20), bool)
    edge[:, :5] = True
    edge[8:10, 1:3] = False  # a notch open to nothing: filled, since it does not reach the border
    assert fill_holes(edge)[8:10, 1:3].all()
    grown = postprocess(m, dilate=2)
    assert grown.sum() > m.sum() and grown[3, 10] and not grown[2, 10]
    closed = postprocess(m, dilate=3, erode=3)
    assert closed[9:11, 9:11].all() and not closed[3, 10]
    cut = np.zeros((20, 20), bool)
    cut[:, :6] = True
    assert postprocess(cut, erode=2)[:, 0].all()  # the frame does not eat an object cut off by it


# --- checks ----------------------------------------------------------------------------------------

def square(size=(60, 40), box=(20, 10, 40, 30)):
    m = np.zeros((size[1], size[0]), bool)
    x0, y0, x1, y1 = box
    m[y0:y1, x0:x1] = True
    return m


def test_check_silhouettes_names_each_problem_and_view():
    good = square()
    empty = np.zeros_like(good)
    border = square(box=(0, 10, 20, 30))
    parts = square() | square(box=(2, 2, 12, 8))
    small = square(box=(28, 18, 31, 21))
    warns = check_silhouettes([good, empty, border, parts, small, good], ["a", "b", "c", "d", "e", "f"])
    got = {(w.view, w.check) for w in warns}
    assert ("b", "empty") in got and ("c", "border") in got and ("d", "parts") in got and ("e", "size") in got
    assert not any(w.view in ("a", "f") for w in warns)
    text = {w.check: str(w) for w in warns}
    assert text["empty"] == "view 'b': the silhouette is empty"
    assert "touches the image border" in text["border"] and "'c'" in text["border"]
    assert "2 large separate parts" in text["parts"]
    assert "'e'" in text["size"] and "times the median" in text["size"]
    assert check_silhouettes([good, good, good], ["x", "y", "z"]) == []


def test_method_options_defaults_and_errors():
    assert method_options("color") == {"hue_low": 20, "hue_high": 160, "sat_min": 150, "flood_range": 45,
                                       "dilate": 0, "erode": 0}
    assert method_options("auto", {"holes": "keep"})["holes"] == "keep"
    with pytest.raises(ShapesilError, match="unknown segmentation method 'magic'"):
        method_options("magic")
    with pytest.raises(ShapesilError, match="has no option 'sat_min'"):
        method_options("auto", {"sat_min": 100})
    with pytest.raises(ShapesilError, match="hue_low must be at most 180"):
        method_options("color", {"hue_low": 200})
    with pytest.raises(ShapesilError, match="dilate must be at least 0"):
        method_options("nonblack", {"dilate": -1})


# --- files and the command line -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """A small realistic capture folder (3 views, 320x240) with an extra key per view."""
    root = tmp_path_factory.mktemp("seg")
    sc = scene_from_dict(scene_doc(COLOURS["red"], OBJECTS[0], 3, size=(320, 240)))
    path = simulate_capture(sc, root / "capture")
    doc = json.loads(path.read_text())
    for v in doc["views"]:
        v["robot"] = {"base_from_flange": "kept"}
    doc["x-note"] = "a key of its own (x-) is kept too"
    path.write_text(json.dumps(doc))
    return path


def copy_capture(capture, tmp_path):
    dst = tmp_path / "capture"
    shutil.copytree(capture.parent, dst)
    return dst / "views.json"


def invoke(*args):
    return CliRunner().invoke(cli, ["segment", *map(str, args)])


def test_cli_segments_a_capture(capture, tmp_path):
    views = copy_capture(capture, tmp_path)
    before = views.read_bytes()
    out = tmp_path / "seg"
    r = invoke(views.parent, "-o", out)  # a folder holding views.json works too
    assert r.exit_code == 0, r.output
    assert r.stdout.strip() == str(out / "views.json")
    assert views.read_bytes() == before
    vs = read_views(out / "views.json")
    doc = json.loads((out / "views.json").read_text())
    assert doc["segment"]["method"] == "auto" and doc["segment"]["options"]["holes"] == "fill"
    assert doc["segment"]["source"] == "../capture/views.json"
    assert doc["x-note"] == "a key of its own (x-) is kept too"
    for v, d in zip(vs.views, doc["views"]):
        assert d["silhouette"] == f"{v.name}.png" and d["image"] == f"../capture/images/{v.name}.png"
        assert d["robot"] == {"base_from_flange": "kept"}
        assert v.image.resolve() == (views.parent / "images" / f"{v.name}.png").resolve()
        truth = read_mask(views.parent / "silhouettes" / f"{v.name}.png")
        assert iou(v.load_silhouette(), truth) > 0.97
    assert sorted(p.name for p in out.iterdir()) == [".shapesil-output.json", "view_00.png", "view_01.png", "view_02.png", "views.json"]


def test_cli_color_and_nonblack_record_their_options(capture, tmp_path):
    views = copy_capture(capture, tmp_path)
    r = invoke(views, "-o", tmp_path / "c", "--segment-method", "color", "--sat-min", "120", "--dilate", "2", "-q")
    assert r.exit_code == 0, r.output
    seg = json.loads((tmp_path / "c" / "views.json").read_text())["segment"]
    assert seg == {"method": "color", "options": {"hue_low": 20, "hue_high": 160, "sat_min": 120, "flood_range": 45,
                                                  "dilate": 2, "erode": 0},
                   "source": "../capture/views.json", "warnings": []}
    r = invoke(views, "-o", tmp_path / "n", "--segment-method", "nonblack")
    assert r.exit_code == 0, r.output
    # a cluttered image is all "non-black": the thesis's rule is for plain renders
    assert "touches the image border" in r.stderr
    assert read_mask(tmp_path / "n" / "view_00.png").mean() > 0.99


def test_cli_refuses_to_overwrite_and_never_replaces_its_input(capture, tmp_path):
    views = copy_capture(capture, tmp_path)
    out = tmp_path / "seg"
    assert invoke(views, "-o", out, "-q").exit_code == 0
    stamp = (out / "views.json").read_bytes()
    r = invoke(views, "-o", out)
    assert r.exit_code == 1 and "already exists and is not empty (use --overwrite" in r.output
    assert (out / "views.json").read_bytes() == stamp
    r = invoke(views, "-o", out, "--overwrite", "--segment-method", "color", "-q")
    assert r.exit_code == 0 and json.loads((out / "views.json").read_text())["segment"]["method"] == "color"
    r = invoke(views, "-o", views.parent, "--overwrite")
    assert r.exit_code == 1 and "holds an input of this command" in r.output
    assert (views.parent / "images" / "view_00.png").is_file()


def test_cli_bad_input_is_a_clear_error_with_nothing_left_behind(capture, tmp_path):
    out = tmp_path / "seg"
    r = invoke(tmp_path / "nowhere.json", "-o", out)
    assert r.exit_code == 1 and "nowhere.json: no such file" in r.output and "Traceback" not in r.output
    views = copy_capture(capture, tmp_path)
    (views.parent / "images" / "view_01.png").write_bytes(b"not a png")
    r = invoke(views, "-o", out)
    assert r.exit_code == 1
    assert "view 'view_01' image" in r.output and "not a readable image" in r.output
    assert not out.exists() and not list(tmp_path.glob(".seg*"))


def test_odd_view_names_get_distinct_safe_files_and_a_view_without_image_is_named(capture, tmp_path):
    views = copy_capture(capture, tmp_path)
    doc = json.loads(views.read_text())
    doc["views"][0]["name"], doc["views"][1]["name"] = "left/top", "left_top"
    views.write_text(json.dumps(doc))
    path, _ = run_segment(views, tmp_path / "s", SegmentOptions(method="nonblack"))
    out = json.loads(path.read_text())
    assert [v["silhouette"] for v in out["views"]] == ["left_top.png", "left_top_2.png", "view_02.png"]
    assert [v["name"] for v in out["views"]] == ["left/top", "left_top", "view_02"]
    del doc["views"][2]["image"]
    views.write_text(json.dumps(doc))
    r = invoke(views, "-o", tmp_path / "t")
    assert r.exit_code == 1 and f"{views}: view 'view_02' has no image to segment" in r.output
    assert not (tmp_path / "t").exists()


def test_cli_usage_errors(capture, tmp_path):
    views = copy_capture(capture, tmp_path)
    r = invoke(views, "-o", tmp_path / "x", "--sat-min", "100")
    assert r.exit_code == 2 and "'--sat-min': only applies to --segment-method color, not auto" in r.output
    r = invoke(views, "-o", tmp_path / "x", "--segment-method", "color", "--background", views)
    assert r.exit_code == 2 and "'--background': only applies to --segment-method auto, not color" in r.output
    r = invoke(views, "-o", tmp_path / "x", "--segment-method", "color", "--hue-low", "300")
    assert r.exit_code == 2 and "--hue-low" in r.output
    r = invoke(views, "-o", tmp_path / "x", "--segment-method", "sharp")
    assert r.exit_code == 2 and "'sharp' is not one of" in r.output
    assert not (tmp_path / "x").exists()


def test_cli_background_images(capture, tmp_path):
    views = copy_capture(capture, tmp_path)
    small = tmp_path / "small.png"
    write_image(small, np.zeros((10, 10, 3), np.uint8))
    r = invoke(views, "-o", tmp_path / "x", "--background", small)
    assert r.exit_code == 1 and "background is 10x10 but the camera of view 'view_00' is 320x240" in r.output
    folder = tmp_path / "empty"
    folder.mkdir()
    r = invoke(views, "-o", tmp_path / "x", "--background", folder)
    assert r.exit_code == 1 and "no background image for view 'view_00'" in r.output
    for name in ("view_00", "view_01", "view_02"):  # the images themselves: every pixel "unchanged"
        shutil.copy(views.parent / "images" / f"{name}.png", folder / f"{name}.png")
    r = invoke(views, "-o", tmp_path / "x", "--background", folder, "-q")
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "x" / "views.json").read_text())["segment"]["background"] == "../empty"


def test_cli_warns_about_doubtful_silhouettes_naming_the_view(capture, tmp_path):
    views = copy_capture(capture, tmp_path)
    write_image(views.parent / "images" / "view_02.png", np.zeros((240, 320, 3), np.uint8))
    r = invoke(views, "-o", tmp_path / "n", "--segment-method", "nonblack")
    assert r.exit_code == 0
    assert "warning: view 'view_02': the silhouette is empty" in r.stderr
    assert r.stdout.strip() == str(tmp_path / "n" / "views.json")
    doc = json.loads((tmp_path / "n" / "views.json").read_text())
    assert "view 'view_02': the silhouette is empty" in doc["segment"]["warnings"]
    r = invoke(views, "-o", tmp_path / "q", "--segment-method", "nonblack", "-q")
    assert r.exit_code == 0 and r.stderr == ""


def test_cli_color_notes_a_seed_off_the_object(tmp_path, capture):
    views = copy_capture(capture, tmp_path)
    ring = np.full((240, 320, 3), (30, 90, 30), np.uint8)
    cv2.circle(ring, (160, 120), 80, (30, 30, 200), 20)
    for name in ("view_00", "view_01", "view_02"):
        write_image(views.parent / "images" / f"{name}.png", ring)
    r = invoke(views, "-o", tmp_path / "c", "--segment-method", "color")
    assert r.exit_code == 0
    assert "view 'view_00': the centroid of the colour-window pixels (160, 120) is not on the object" in r.stderr


def test_help_has_an_example():
    r = CliRunner().invoke(cli, ["segment", "--help"])
    assert r.exit_code == 0
    assert "Example" in r.output and "shapesil segment capture/views.json -o capture/seg" in r.output


def test_run_segment_returns_the_warnings(capture, tmp_path):
    views = copy_capture(capture, tmp_path)
    path, warnings = run_segment(views, tmp_path / "s", SegmentOptions(method="color"))
    assert path == tmp_path / "s" / "views.json" and warnings == []


def test_old_flag_names_still_work_with_a_deprecation_warning(capture, tmp_path):
    views = copy_capture(capture, tmp_path)
    r = invoke(views, "-o", tmp_path / "n", "--method", "nonblack", "--threshold", "3")
    assert r.exit_code == 0, r.output
    assert "--method is deprecated; use --segment-method" in r.stderr
    assert "--threshold is deprecated; use --nonblack-threshold" in r.stderr
    rec = json.loads((tmp_path / "n" / "views.json").read_text())["segment"]
    assert rec["method"] == "nonblack" and rec["options"]["nonblack_threshold"] == 3


# --- step 5: the views checked against each other through the cameras --------------------------

def _posed_views(doc, seed):
    """(images, exact masks, [(Camera, world_from_camera)]) of a scene, each camera off by a real arm's error."""
    from stages.sim.scene_suite import perturb_pose

    sc = scene_from_dict(doc)
    rng = np.random.default_rng(seed)
    images, exact, cams = [], [], []
    for name, T in sc.poses:
        img, m = render_view(sc.solid, sc.camera, T, sc.render, rng)
        images.append(img)
        exact.append(m)
        cams.append((sc.camera, perturb_pose(T, rng, 0.2, 0.002, sc.solid.centre, "rigid")))
    return images, exact, cams


@pytest.fixture(scope="module")
def three_views():
    return _posed_views(scene_doc(COLOURS["grey"], OBJECTS[1], 3), 4)


def test_a_distractor_taken_for_the_object_is_found_again_inside_the_others_hull(three_views):
    from stages.segment import agree_across_views

    images, exact, cams = three_views
    h, w = exact[0].shape
    wrong = np.zeros((h, w), bool)
    cv2.circle(wrong.view(np.uint8), (w // 6, h // 5), h // 10, 1, -1)   # something else, off to a corner
    masks = [wrong, exact[1].copy(), exact[2].copy()]
    notes = []
    got = agree_across_views(images, masks, cams, notes=notes, names=["a", "b", "c"])
    assert iou(got[0], exact[0]) > 0.94   # measured 0.947 (GrabCut inside the others' hull, realistic render)
    assert iou(got[1], exact[1]) > 0.99 and iou(got[2], exact[2]) > 0.99
    assert any("view 'a': its silhouette lay outside the other views' visual hull" in n for n in notes)


def test_a_blob_merged_with_the_object_is_cut_off(three_views):
    from stages.segment import agree_across_views

    images, exact, cams = three_views
    ys, xs = np.nonzero(exact[1])
    merged = exact[1].copy()
    merged[ys.min():ys.max(), xs.max():xs.max() + (xs.max() - xs.min()) // 2] = True   # a slab stuck to its side
    notes = []
    got = agree_across_views(images, [exact[0], merged, exact[2]], cams, notes=notes, names=["a", "b", "c"])
    assert iou(merged, exact[1]) < 0.8 and iou(got[1], exact[1]) > 0.93
    assert any("view 'b'" in n for n in notes)


def test_views_that_agree_are_left_alone_and_two_views_are_not_checked(three_views):
    from stages.segment import agree_across_views

    images, exact, cams = three_views
    masks = [m.copy() for m in exact]
    notes = []
    got = agree_across_views(images, masks, cams, notes=notes)
    assert all(np.array_equal(a, b) for a, b in zip(got, exact)) and notes == []
    wrong = np.zeros_like(exact[0])
    two = agree_across_views(images[:2], [wrong, exact[1]], cams[:2])
    assert not two[0].any()   # two views cannot tell which one is wrong


@pytest.fixture(scope="module")
def five_views():
    views = orbit_views([10, 80, 150, 220, 290], [35, 20, 50, 30, 45], 0.35)
    return _posed_views(scene_doc(COLOURS["grey"], OBJECTS[1], 3, views=views), 5)


def test_two_views_of_five_that_took_distractors_are_found_again_inside_the_hull_of_the_three_that_agree(five_views):
    """Each view then lies outside the hull of the other four (two wrong cones cut it away): the one-view-at-a-time
    search had nothing to go on, and the three that agree with one another are found first."""
    from stages.segment import agree_across_views

    images, exact, cams = five_views
    h, w = exact[0].shape
    masks = [m.copy() for m in exact]
    for i, (x, y) in ((1, (w // 6, h // 5)), (3, (5 * w // 6, 4 * h // 5))):   # something else, off to a corner
        masks[i] = np.zeros((h, w), bool)
        cv2.circle(masks[i].view(np.uint8), (x, y), h // 10, 1, -1)
    notes = []
    got = agree_across_views(images, masks, cams, notes=notes, names=list("abcde"))
    assert iou(got[1], exact[1]) > 0.94 and iou(got[3], exact[3]) > 0.94
    assert all(iou(got[i], exact[i]) > 0.99 for i in (0, 2, 4))
    assert any("views 'b', 'd': their silhouettes lay outside the visual hull of the views that agree" in n
               for n in notes)


def test_a_view_that_lost_half_the_object_is_found_again_and_does_not_cut_the_good_views(five_views):
    """Its small silhouette cuts the other views' hull, and they, not it, then stick out of it: step 5 had cut the
    good views to fit it (a stool on a table, five views, held-out seed 1391: 7-12 % off three good views)."""
    from stages.segment import agree_across_views

    images, exact, cams = five_views
    masks = [m.copy() for m in exact]
    ys, xs = np.nonzero(exact[2])
    masks[2][:, (xs.min() + xs.max()) // 2:] = False   # the right half taken for background
    notes = []
    got = agree_across_views(images, masks, cams, notes=notes, names=list("abcde"))
    assert iou(masks[2], exact[2]) < 0.6 and iou(got[2], exact[2]) > 0.99   # measured 0.996
    assert all(iou(got[i], exact[i]) > 0.99 for i in (0, 1, 3, 4))
    assert any("view 'c': its silhouette covered little of where the other views put the object" in n for n in notes)


def test_a_view_the_others_hull_falls_outside_of_is_left_alone(three_views):
    """The parts suite's seed 1194 (a hammer in the air, three views, segmented) ended in a traceback here: the
    other views' hull projected wholly outside one image, and the search inside it had no pixels."""
    from stages.geometry.rotations import matrix_from_axis_angle
    from stages.segment import agree_across_views

    images, exact, cams = three_views
    cam0, world_from_camera0 = cams[0]
    turned = world_from_camera0.copy()
    turned[:3, :3] = world_from_camera0[:3, :3] @ matrix_from_axis_angle([0, 1, 0], np.radians(70))   # looks away
    notes = []
    got = agree_across_views(images, [m.copy() for m in exact], [(cam0, turned)] + cams[1:], notes=notes)
    assert all(np.array_equal(a, b) for a, b in zip(got, exact)) and notes == []


# --- step 6: the silhouettes' colours checked against each other -------------------------------

@pytest.fixture(scope="module")
def thin_t_among_clutter():
    """The multi-part suite's T handle 1669 (magenta, 12-14 mm thick) in the air, three views among clutter
    (realistic renders, the poses off by 0.2 deg / 0.2 %); (the realistic capture, the exact silhouettes)."""
    from stages.sim import parts_suite as ps

    real = ps.parts_capture(1669, "realistic", "T handle", 3, "air")
    return real, ps.parts_capture(1669, "ideal", "T handle", 3, "air").masks


def test_views_that_each_took_other_clutter_are_segmented_again_from_the_colours_near_every_centre(
        thin_t_among_clutter, monkeypatch):
    """Steps 1-5 took, in every view, a larger clutter piece beside the thin T (a different one in each, so step 5
    could only make them agree): they share little colour, and the colours every view has near its centre are
    the T's."""
    import stages.segment as segment
    from stages.segment import cameras_of, colour_agreements

    real, exact = thin_t_among_clutter
    cams = cameras_of(real.views)
    masks, notes = segment_images(real.images, "auto", cameras=cams)
    assert [iou(m, e) > 0.94 for m, e in zip(masks, exact)] == [True] * 3   # measured 0.985, 0.968, 0.951
    assert any("shared little colour (0.19" in n and "near its centre (they now share 0.83)" in n for n in notes)
    assert colour_agreements(real.images, exact).mean() > 0.8   # the true T's views: 0.76, 0.87, 0.87
    monkeypatch.setattr(segment, "COLOUR_AGREE", -1.0)   # without step 6
    before, _ = segment_images(real.images, "auto", cameras=cams)
    assert max(iou(m, e) for m, e in zip(before, exact)) < 0.01
    assert colour_agreements(real.images, before).mean() < 0.25


def test_views_that_share_their_colours_are_left_alone(three_views):
    from stages.segment import agree_in_colour, colour_agreements

    images, exact, cams = three_views
    masks = [m.copy() for m in exact]
    assert colour_agreements(images, masks).mean() > 0.72   # a grey box's three sides: 0.86, 0.65, 0.75
    got, notes = agree_in_colour(images, masks, cams)
    assert got is masks and notes is None


def _flat_views(centres, backgrounds, size=(160, 120)):
    """Uniform-background images, each with its centre square (and its silhouette) of the given colour."""
    w, h = size
    images, masks = [], []
    for c, bg in zip(centres, backgrounds):
        img = np.empty((h, w, 3), np.uint8)
        img[:] = bg
        m = np.zeros((h, w), bool)
        m[h // 2 - 15:h // 2 + 15, w // 2 - 15:w // 2 + 15] = True
        img[m] = c
        images.append(img)
        masks.append(m)
    return images, masks


def test_the_central_colours_are_those_near_the_centre_of_every_view():
    """Each view: its own background, a magenta bar across the centre, a clutter square of its own colour beside
    it and a magenta speck in a corner. Only magenta is near every centre; the backgrounds spread out."""
    from stages.segment import _colour_bins, central_colours

    magenta, clutter = (150, 30, 170), [(40, 170, 60), (200, 200, 40), (40, 70, 200)]
    images, _ = _flat_views(clutter, [(60, 60, 60), (120, 110, 100), (30, 80, 40)])
    for img in images:
        img[56:64, 40:120] = magenta
        img[5:9, 5:9] = magenta
    score = central_colours(images)
    at_magenta = score.ravel()[_colour_bins(np.array([[magenta]], np.uint8))[0, 0]]
    assert 0.95 < at_magenta <= 1.0 and at_magenta > score.max() - 0.02   # 0.976: 16 of 656 px in the corner
    for c in clutter:
        assert score.ravel()[_colour_bins(np.array([[c]], np.uint8))[0, 0]] == 0   # one view's centre only


def test_silhouettes_that_share_no_colour_are_kept_when_no_colour_is_near_every_centre():
    from stages.segment import agree_in_colour, colour_agreements, segment_central_colours

    images, masks = _flat_views([(40, 170, 60), (200, 200, 40), (40, 70, 200)],
                                [(60, 60, 60), (120, 110, 100), (30, 80, 40)])
    assert colour_agreements(images, masks).max() < 0.1 and segment_central_colours(images) is None
    got, notes = agree_in_colour(images, masks)
    assert got is masks and notes is None
