"""shapesil report: pictures and HTML of a run and of a batch. The drawn outline of a
perfect fit lies on the silhouette boundary; the pictures are close-ups with lines
one can see, in colours that stand out on the scene; the page shows the quality
block, the warnings and the truth in the fit's form; the pages are screenshot in
headless Chromium."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial import cKDTree

from shapesil_cli.main import cli
from stages import report as rp
from stages.formats.fileformats import read_json, write_json, write_ply
from stages.formats.superquadric_file import superquadric_document
from stages.formats.viewset import read_views
from stages.geometry import superquadric as sq
from stages.sim.simulate import orthogonal_views, scene_from_dict, simulate_capture
from silhouette_fields import boundary_field, sample

PROJECT = Path(__file__).resolve().parents[1]
W, H = 320, 240
X_TRUE = np.array([0.3, 0.2, 0.4, 0.5, 0.7, 0.4, 1.1, -0.6, 0.05, -0.02, 0.03])
DIST = [-0.12, 0.03, 0.001, -0.001, 0.0]


def make_capture(folder, x=X_TRUE, dist=DIST, width=W, height=H, obj=None, render=None, views=None):
    doc = {"format": "shapesil.scene/1", "units": "m",
           "object": obj or {"type": "superquadric", "params": sq.vector_to_params(x)},
           "camera": {"width": width, "height": height, "fov_deg": 50, "dist": dist},
           "views": views or orthogonal_views(2.5, focus=(0.05, 0, 0))}
    if render:
        doc["render"] = render
    return simulate_capture(scene_from_dict(doc), folder)


def make_run(run, x, views_ref=None, cloud=True, quality=None, warnings=None):
    """A run folder as `reconstruct` writes it: superquadric.json (+ fit.views) and cloud.ply."""
    run.mkdir(parents=True, exist_ok=True)
    fit = {"cost": 0.0, "iterations": 0, "options": {"refine": True}, "warnings": warnings or []}
    if views_ref:
        fit["views"] = views_ref
    write_json(run / "superquadric.json", superquadric_document(x, fit=fit, quality=quality))
    if cloud:
        V, _ = sq.mesh(x, resolution=40)
        write_ply(run / "cloud.ply", V)
    return run


@pytest.fixture(scope="module")
def perfect(tmp_path_factory):
    """A simulated capture with lens distortion and a run whose superquadric is the truth's."""
    root = tmp_path_factory.mktemp("perfect")
    views = make_capture(root / "capture")
    truth = read_json(root / "capture" / "truth.json", "truth")
    x = sq.params_to_vector(truth["superquadric"])
    run = make_run(root / "run", x, "../capture/views.json")
    return root, views, run, x


def read_png(path):
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, path
    return img


def drawn_pixels(png, window, colour):
    """Image coordinates (N, 2) of the pixels drawn in ``colour`` below the header band."""
    img = read_png(png)
    hit = np.all(img == np.array(colour, np.uint8), axis=2)
    hit[:window.band] = False
    vs, us = np.nonzero(hit)
    return window.to_image(np.column_stack([us, vs]).astype(float))


def drawn_outline_errors(png, window, colour, sil):
    """(distance of each drawn outline pixel to the silhouette boundary, distance of
    each boundary pixel to the nearest drawn pixel), in image pixels; only pixels
    near the object count (the inset is left out)."""
    pts = drawn_pixels(png, window, colour)
    ys, xs = np.nonzero(sil)
    near = (pts[:, 0] > xs.min() - 25) & (pts[:, 0] < xs.max() + 25) & (pts[:, 1] > ys.min() - 25) & (pts[:, 1] < ys.max() + 25)
    pts = pts[near]
    edge = (sil.astype(np.uint8) - cv2.erode(sil.astype(np.uint8), np.ones((3, 3), np.uint8))) > 0
    ey, ex = np.nonzero(edge)
    to_drawn, _ = cKDTree(pts).query(np.column_stack([ex, ey]).astype(float))
    return np.abs(sample(boundary_field(sil), pts)), to_drawn


def test_perfect_fit_outline_lies_on_silhouette_boundary(perfect, tmp_path):
    root, views_path, run, x = perfect
    out = tmp_path / "report"
    res = CliRunner().invoke(cli, ["report", str(run), "-o", str(out), "-v"])
    assert res.exit_code == 0, res.output
    assert res.stdout.strip() == str(out / "index.html")
    summary = rp.run_report(run, tmp_path / "again")
    views = read_views(views_path)
    for v in views.views:
        png = out / "views" / f"{v.name}.png"
        pic = summary["pictures"][v.name]
        window, colours = pic["window"], pic["colours"]
        assert colours == {"silhouette": rp.SIL_COLOR, "superquadric": rp.SQ_COLOR}  # plain scene: the usual colours
        img = read_png(png)
        assert img.shape == (window.band + 450, rp.VIEW_WIDTH, 3)
        on_boundary, coverage = drawn_outline_errors(png, window, rp.SQ_COLOR, v.load_silhouette())
        assert len(on_boundary) > 300
        # every drawn pixel is on the boundary: the outline's own error (<= 0.5 px) plus half the line (1 picture px)
        assert on_boundary.max() <= 0.5 + 1.0 / window.sx + 0.1, (v.name, on_boundary.max(), window.sx)
        assert np.percentile(coverage, 99) <= 1.5, v.name             # and the whole boundary is drawn
        assert f"view {v.name}: IoU 0.99" in res.stderr
    cloud = read_png(out / "cloud.png")
    assert cloud.shape[:2] == (420, 1200)
    page = (out / "index.html").read_text()
    for text in ("Quality", "Parameters", "Evaluation against the truth", "Fit diagnostics",
                 'src="views/view_00.png"', 'src="cloud.png"', f"{x[0]:.6g}"):
        assert text in page, text


def test_shifted_fit_is_seen_off_the_boundary(perfect, tmp_path):
    """The same check fails for a superquadric 5 pixels off: the test above can fail."""
    root, views_path, _, x = perfect
    focal = read_views(views_path).views[0].camera.focal
    y = x.copy()
    y[8:11] += 5.0 / focal * 2.5 * np.array([0, 0, 1.0])  # ~5 px up in every view (they all look from above)
    run = make_run(tmp_path / "run", y, str(views_path))
    out = tmp_path / "report"
    summary = rp.run_report(run, out)
    v = read_views(views_path).views[0]
    pic = summary["pictures"][v.name]
    on_boundary, _ = drawn_outline_errors(out / "views" / f"{v.name}.png", pic["window"], pic["colours"]["superquadric"],
                                          v.load_silhouette())
    assert on_boundary.max() > 3.0
    assert summary["views"][v.name]["outline_max_px"] > 3.0
    assert summary["views"][v.name]["iou"] < 0.98


def test_agreement_metrics_perfect_and_non_convex(tmp_path):
    # a non-convex superquadric (e > 2) takes the projected-triangle path
    x = np.array([0.3, 0.25, 0.35, 2.5, 2.4, 0.3, 0.7, 0.2, 0.0, 0.0, 0.0])
    views_path = make_capture(tmp_path / "cap", x=x, dist=None)
    for v in read_views(views_path).views:
        agr, polys = rp.outline_agreement(x, v, v.load_silhouette())
        assert agr["iou"] > 0.995 and agr["outline_mean_px"] < 0.7 and agr["outline_max_px"] < 1.5


# --- pictures one can see ------------------------------------------------------------------

def sample_run(tmp_path, sizes_e=(0.01, 0.01)):
    """The sample capture (1280 x 960, a red box on black) and a run of its truth."""
    truth = read_json(PROJECT / "sample_data" / "box" / "truth.json", "truth")
    p = dict(truth["superquadric"])
    p["e1"], p["e2"] = sizes_e
    x = sq.params_to_vector(p)
    return make_run(tmp_path / "run", x, str((PROJECT / "sample_data" / "box" / "views.json").resolve())), x


def test_full_size_frames_become_close_ups_with_lines_scaled_to_the_picture(tmp_path):
    """A 60 mm box in a 1280 x 960 frame: the picture is VIEW_WIDTH wide, the object
    spans about 70% of it (before: the whole frame, the box a fifth of it, 1-px
    lines), the superquadric's line is line_width() thick and the silhouette's shows
    beside it; the inset shows the whole frame."""
    run, x = sample_run(tmp_path)
    res = rp.run_report(run, tmp_path / "report")
    views = read_views(PROJECT / "sample_data" / "box" / "views.json")
    assert rp.line_width(rp.VIEW_WIDTH) == 2 and rp.line_width(1200) == 4
    for v in views.views:
        pic = res["pictures"][v.name]
        window = pic["window"]
        img = read_png(tmp_path / "report" / "views" / f"{v.name}.png")
        assert img.shape[1] == rp.VIEW_WIDTH and img.shape[0] == window.band + round(rp.VIEW_WIDTH * 960 / 1280)
        sil = v.load_silhouette()
        ys, xs = np.nonzero(sil)
        # the object's extent in the picture: 70% of the width or of the height
        span = max((xs.max() - xs.min() + 1) * window.sx / window.width, (ys.max() - ys.min() + 1) * window.sy / window.height)
        assert 0.65 <= span <= 0.72, span
        magenta = np.all(img == np.array(rp.SQ_COLOR, np.uint8), axis=2)
        green = np.all(img == np.array(rp.SIL_COLOR, np.uint8), axis=2)
        magenta[:window.band] = green[:window.band] = False
        perimeter = sum(cv2.arcLength(np.round(window.to_picture(p)).astype(np.float32).reshape(-1, 1, 2), True)
                        for p in rp.view_outline(x, v, sil)[0])
        assert magenta.sum() >= 1.6 * perimeter, (magenta.sum(), perimeter)   # a 2-px line, not a 1-px one
        assert green.sum() >= 0.5 * perimeter                                   # the silhouette's shows beside it
        # the inset: a small copy of the frame (black with the red box) in a corner, framed in light grey
        corner = img[-rp.VIEW_WIDTH // 4 - 6:, -rp.VIEW_WIDTH // 4 - 6:]
        assert (np.all(corner == (230, 230, 230), axis=2)).sum() > rp.VIEW_WIDTH // 4


def test_outline_colours_stand_out_on_a_magenta_scene(tmp_path):
    """A magenta cylinder among clutter: magenta is not used for its outline; each
    outline's colour stands out (contrast >= MIN_CONTRAST) in every view, and both
    are drawn. On the sample's black background the usual colours stay."""
    cap = make_capture(tmp_path / "cap", obj={"type": "cylinder", "radius": 0.3, "height": 0.9, "color": [200, 30, 200],
                                               "pose": {"euler_zyz_deg": [0, 0, 0]}},
                       render={"style": "realistic", "seed": 17}, dist=None, width=640, height=480)
    truth = read_json(tmp_path / "cap" / "truth.json", "truth")
    p = dict(truth["superquadric"])
    p["e1"] = 0.01
    x = sq.params_to_vector(p)
    res = rp.run_report(make_run(tmp_path / "run", x, str(cap)), tmp_path / "report")
    colours = next(iter(res["pictures"].values()))["colours"]
    assert colours["superquadric"] != rp.SQ_COLOR
    for v in read_views(cap).views:
        pic = res["pictures"][v.name]
        assert pic["colours"] == colours                       # one pair of colours for the whole run
        scene = rp.view_scene(v.load_image(), v.load_silhouette(), rp.view_outline(x, v, v.load_silhouette())[0])
        under = scene.under_lines()
        assert rp.contrast(rp.SQ_COLOR, under["superquadric"]) < rp.MIN_CONTRAST   # magenta would not show here
        assert rp.contrast(colours["superquadric"], under["superquadric"]) >= rp.MIN_CONTRAST
        assert rp.contrast(colours["silhouette"], under["silhouette"]) >= rp.MIN_CONTRAST
        img = read_png(tmp_path / "report" / "views" / f"{v.name}.png")
        for c in colours.values():
            assert np.all(img[pic["window"].band:] == np.array(c, np.uint8), axis=2).sum() > 200
    run, _ = sample_run(tmp_path / "plain")
    res = rp.run_report(run, tmp_path / "plain" / "report")
    assert next(iter(res["pictures"].values()))["colours"] == {"superquadric": rp.SQ_COLOR, "silhouette": rp.SIL_COLOR}


def test_pick_colours_keeps_the_usual_pair_unless_it_hides():
    black = [np.zeros((100, 3), np.uint8)]
    magenta = [np.tile(np.array([[200, 40, 210]], np.uint8), (100, 1))]
    green = [np.tile(np.array([[50, 200, 60]], np.uint8), (100, 1))]
    assert rp.pick_colours(black, black) == {"superquadric": rp.SQ_COLOR, "silhouette": rp.SIL_COLOR}
    got = rp.pick_colours(magenta, magenta)
    assert got["superquadric"] != rp.SQ_COLOR and got["silhouette"] == rp.SIL_COLOR
    got = rp.pick_colours(green, green)
    assert got["superquadric"] == rp.SQ_COLOR and got["silhouette"] != rp.SIL_COLOR
    for scene in (magenta, green):
        for c in rp.pick_colours(scene, scene).values():
            assert rp.contrast(c, scene[0]) >= rp.MIN_CONTRAST


def test_legend_is_plain_text_on_a_band(perfect, tmp_path):
    """The legend is white text on a dark band above the picture, never over it:
    every band pixel is a grey between the band and white (anti-aliased text), or a
    swatch of an outline's colour. (Before, a black shadow drawn thicker under
    coloured text over the image did not line up: "silhouettee".)"""
    root, views_path, run, x = perfect
    res = rp.run_report(run, tmp_path / "report")
    for name, pic in res["pictures"].items():
        img = read_png(tmp_path / "report" / "views" / f"{name}.png").astype(int)
        band = img[:pic["window"].band].reshape(-1, 3)
        grey = (np.ptp(band, axis=1) == 0) & (band[:, 0] >= 40)
        swatch = np.zeros(len(band), bool)
        for c in pic["colours"].values():
            swatch |= np.all(band == np.array(c), axis=1)
        assert np.all(grey | swatch), band[~(grey | swatch)][:5]
        assert (band[:, 0] > 200).sum() > 100 and swatch.sum() > 20   # the text and the swatches are there


# --- the page ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def two_view_run(tmp_path_factory):
    """A reconstruction from two views: it carries a quality block and a coverage warning."""
    root = tmp_path_factory.mktemp("twoview")
    views = make_capture(root / "cap", views=orthogonal_views(2.5, focus=(0.05, 0, 0))[:2])
    out = root / "out"
    res = CliRunner().invoke(cli, ["reconstruct", str(views), "-o", str(out), "-q"])
    assert res.exit_code == 0, res.output
    return root, out


def test_page_shows_confidence_meaning_per_view_iou_and_warnings(two_view_run, tmp_path):
    root, out = two_view_run
    doc = read_json(out / "superquadric.json", "superquadric")
    quality, warnings = doc["quality"], doc["fit"]["warnings"]
    assert warnings and any("only two views" in w for w in warnings)
    res = CliRunner().invoke(cli, ["report", str(out), "-o", str(tmp_path / "r"), "-q"])
    assert res.exit_code == 0, res.output
    page = (tmp_path / "r" / "index.html").read_text()
    assert f"confidence {quality['confidence']:.2f}" in page
    assert "What it means:" in page and "volumetric IoU with the true object is at least 0.9" in page  # the meaning
    assert f"view coverage {quality['view_coverage']:.6g}" in page
    # what the confidence is now, and its inputs; not the agreement x coverage formula it no longer uses
    assert f"confidence {quality['confidence']:.2f}</span> = the estimated probability that the volumetric IoU" in page
    assert "agreement" not in page.split("<h2>Quality</h2>")[1].split("</p>")[0]
    f = quality["features"]
    assert f"worst view recall {f['worst_recall']:.6g}" in page and f"views {f['views']}" in page
    assert f"second-worst view IoU {f['second_worst_view_iou']:.6g}" in page
    for name, iou in quality["view_iou"].items():                         # per-view IoU, the worst marked
        assert re.search(rf"<td class=\"l\">{name}( <span class=\"muted\">\(worst\)</span>)?</td><td>{iou:.4g}</td>", page), name
        assert f"{name}: IoU {iou:.4f}, outline" in page                   # one number per view: the caption too
    assert f"{quality['worst_view']} <span class=\"muted\">(worst)</span>" in page
    assert f"Warnings ({len(warnings)})" in page
    for w in warnings:
        assert f"<li>{w.replace('&', '&amp;').replace(chr(39), '&#x27;')}</li>" in page
    assert page.index("Warnings (") < page.index("<h2>Views</h2>")          # seen first


def test_the_page_names_the_model_its_confidence_came_from():
    """One part: the one-part model and its inputs; several parts: the several-part model (fitted on the
    multi-part suite), with the number of parts among its inputs (it had named the one-part model for both)."""
    from stages.report_html import confidence_inputs

    f = {"worst_recall": 0.99, "second_worst_view_iou": 0.98, "camera_correction_ratio": 1.5, "views": 3,
         "view_coverage": 0.98, "position_spread": 0.05}
    one = confidence_inputs({"features": f, "parts": 1})
    assert one.startswith("from a logistic model (fitted on the confidence suite) of worst view recall 0.99")
    assert "parts" not in one
    union = confidence_inputs({"features": f, "parts": 3})
    assert union.startswith("from the several-part logistic model (fitted on the multi-part suite) of worst view")
    assert union.endswith("position spread 0.05, parts 3")
    assert confidence_inputs({}) == "its inputs are not recorded in this file"


def test_truth_column_is_the_truth_in_the_fits_form(tmp_path):
    """A 50 x 80 x 30 mm box lying flat, its truth given with its axes in another
    order (a1 = 25 mm along the box's width): a correct fit reads equal to the truth
    parameter by parameter (before: the raw truth, "a1 0.040 vs 0.025")."""
    cap = tmp_path / "cap"
    views = make_capture(cap, obj={"type": "box", "size": [0.05, 0.08, 0.03],
                                   "pose": {"euler_zyz_deg": [25, 0, 0], "position": [0.0, 0.0, 0.015]}},
                         dist=None, views=orthogonal_views(0.4, focus=(0, 0, 0.015)))
    truth = read_json(cap / "truth.json", "truth")["superquadric"]
    assert truth["a1"] == pytest.approx(0.025)                 # the truth's own order
    fitted = sq.canonical(np.array([0.04, 0.025, 0.015, 0.02, 0.03, truth["phi"] + np.pi / 2, 0, 0, 0, 0, 0.015]))
    res = rp.run_report(make_run(tmp_path / "run", fitted, str(views)), tmp_path / "report")
    assert res["evaluation"]["parameters"]["rotation_error_deg"] == pytest.approx(0, abs=1e-6)
    page = (tmp_path / "report" / "index.html").read_text()
    rows = dict(re.findall(r'<tr><th class="l">(\w+)</th><td>[^<]*</td><td>([^<]*)</td><td>', page))
    for name, value in zip(sq.PARAM_NAMES, fitted):
        if name in ("e1", "e2"):
            assert float(rows[name]) == 0.0                    # a box's exponents
        else:
            assert float(rows[name]) == pytest.approx(value, abs=1e-5), (name, rows[name], value)   # 6 digits shown
    assert "truth (in the fit&#x27;s form)" in page


def test_histogram_tick_labels_do_not_overlap():
    """Values that differ in the fourth digit, and tiny ones: before, "1.0085 1.0090
    1.0095 ..." ran into each other."""
    cols = {"iou": [0.9883, 0.991, 0.9895, 0.9901], "volume_fraction": [1.0085, 1.011, 1.0097, 1.0102],
            "centre_error_relative": [0.00069, 0.0021, 0.0014, 0.0011], "centre_error": [3.1e-5, 1.08e-4, 7e-5, 5e-5],
            "rotation_error_deg": [0.01, 0.2, 0.05, 12.5]}
    fig = rp.histograms_figure(cols)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    boxes = []
    for ax in fig.axes:
        lo, hi = sorted(ax.get_xlim())
        labels = [t for t in ax.get_xticklabels() if t.get_text() and t.get_visible() and lo <= t.get_position()[0] <= hi]
        assert 2 <= len(labels) <= 5
        mine = [t.get_window_extent(renderer) for t in labels]
        for i in range(len(mine)):
            for j in range(i + 1, len(mine)):
                assert not mine[i].overlaps(mine[j]), (ax.get_title(), labels[i].get_text(), labels[j].get_text())
        boxes.append((ax, mine + [ax.title.get_window_extent(renderer)]))
    for ax, mine in boxes:  # nor with the labels or titles of the other histograms
        for other, theirs in boxes:
            if other is not ax:
                assert not any(a.overlaps(b) for a in mine for b in theirs), (ax.get_title(), other.get_title())
    width, height = fig.canvas.get_width_height()
    assert width <= 1200


def test_explicit_views_and_truth_and_no_views(perfect, tmp_path):
    root, views_path, _, x = perfect
    run = make_run(tmp_path / "run", x)  # no fit.views, no views.json, no truth nearby
    res = CliRunner().invoke(cli, ["report", str(run), "-o", str(tmp_path / "r1")])
    assert res.exit_code == 0, res.output
    assert "views not found (give --views)" in res.stderr
    assert sorted(p.name for p in (tmp_path / "r1").iterdir()) == [".shapesil-output.json", "cloud.png", "index.html", "view3d"]
    res = CliRunner().invoke(cli, ["report", str(run), "-o", str(tmp_path / "r2"), "-q",
                                   "--views", str(views_path), "--truth", str(root / "capture" / "truth.json")])
    assert res.exit_code == 0, res.output
    assert res.stderr == ""
    assert len(list((tmp_path / "r2" / "views").glob("*.png"))) == 3
    page = (tmp_path / "r2" / "index.html").read_text()
    assert "Evaluation against the truth" in page and "<th>truth (in the fit&#x27;s form)</th>" in page


def test_report_finds_the_truth_a_segmented_run_carries(perfect, tmp_path):
    """segment -> reconstruct: no truth.json beside the segmented views, yet the page
    evaluates against the capture's truth (before: the truth was silently lost)."""
    root, views_path, _, _ = perfect
    runner = CliRunner()
    assert runner.invoke(cli, ["segment", str(views_path), "-o", str(tmp_path / "seg"), "-q"]).exit_code == 0
    assert runner.invoke(cli, ["reconstruct", str(tmp_path / "seg"), "-o", str(tmp_path / "out"), "-q"]).exit_code == 0
    res = runner.invoke(cli, ["report", str(tmp_path / "out"), "-o", str(tmp_path / "rep"), "-q"])
    assert res.exit_code == 0, res.output
    page = (tmp_path / "rep" / "index.html").read_text()
    assert "Evaluation against the truth" in page and str((root / "capture" / "truth.json").resolve()) in page
    # a truth the run names but that has gone: a note, the rest of the report is drawn
    shutil.copytree(root / "capture", tmp_path / "capture")
    assert runner.invoke(cli, ["reconstruct", str(tmp_path / "capture"), "-o", str(tmp_path / "out2"), "-q"]).exit_code == 0
    (tmp_path / "capture" / "truth.json").unlink()
    res = runner.invoke(cli, ["report", str(tmp_path / "out2"), "-o", str(tmp_path / "rep2")])
    assert res.exit_code == 0, res.output
    assert "the truth the run names is missing" in res.stderr
    assert "Evaluation against the truth" not in (tmp_path / "rep2" / "index.html").read_text()


def test_bad_input_exit_1_and_nothing_left(perfect, tmp_path):
    root, views_path, run, x = perfect
    runner = CliRunner()
    out = tmp_path / "out"
    res = runner.invoke(cli, ["report", str(tmp_path / "nope"), "-o", str(out)])
    assert res.exit_code == 1 and "nope: no such folder" in res.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    res = runner.invoke(cli, ["report", str(empty), "-o", str(out)])
    assert res.exit_code == 1 and "has no superquadric.json" in res.stderr
    bad_views = tmp_path / "views.json"
    bad_views.write_text('{"format": "shapesil.views/1", "views": [{"name": 3}]}')
    res = runner.invoke(cli, ["report", str(run), "--views", str(bad_views), "-o", str(out)])
    assert res.exit_code == 1 and "views.json: invalid views file" in res.stderr
    assert "Traceback" not in res.output and len(res.stderr.strip().splitlines()) == 1
    assert not out.exists()
    # a silhouette whose size disagrees with its camera
    cap2 = tmp_path / "cap2"
    shutil.copytree(root / "capture", cap2)
    cv2.imwrite(str(cap2 / "silhouettes" / "view_01.png"), np.zeros((10, 10), np.uint8))
    res = runner.invoke(cli, ["report", str(run), "--views", str(cap2 / "views.json"), "-o", str(out)])
    assert res.exit_code == 1 and "view_01.png: image is 10x10 but the camera of view 'view_01' is 320x240" in res.stderr
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]
    res = runner.invoke(cli, ["report", str(run), "-o", str(run)])
    assert res.exit_code == 1 and "holds an input of this command" in res.stderr


def test_refuses_to_overwrite(perfect, tmp_path):
    _, _, run, _ = perfect
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    res = CliRunner().invoke(cli, ["report", str(run), "-o", str(out)])
    # no hint to --overwrite, which would be refused too: a hint never leads to a dead end
    assert res.exit_code == 1 and "holds files shapesil did not write (keep.txt); choose a new or empty folder" in res.stderr
    assert (out / "keep.txt").read_text() == "mine"
    res = CliRunner().invoke(cli, ["report", str(run), "-o", str(out), "--overwrite", "-q"])
    assert res.exit_code == 1 and "holds files shapesil did not write" in res.stderr  # a folder of someone's files
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
    res = CliRunner().invoke(cli, ["report", str(run), "-o", str(tmp_path / "rep"), "-q"])
    (tmp_path / "rep" / "keep.txt").write_text("mine too")
    res = CliRunner().invoke(cli, ["report", str(run), "-o", str(tmp_path / "rep"), "--overwrite", "-q"])
    assert res.exit_code == 0 and (tmp_path / "rep" / "index.html").is_file()
    assert (tmp_path / "rep" / "keep.txt").read_text() == "mine too"  # --overwrite replaces only the report's files


def test_help_has_example():
    res = CliRunner().invoke(cli, ["report", "--help"])
    assert res.exit_code == 0 and "shapesil report out/ -o out-report/" in res.output


# --- a batch that segmented ---------------------------------------------------------------------

@pytest.fixture(scope="module")
def segmented_batch(tmp_path_factory):
    """A batch over two images-only captures (batch segments them), and its report."""
    root = tmp_path_factory.mktemp("segbatch")
    for name, obj in (("box", {"type": "box", "size": [0.5, 0.4, 0.7], "pose": {"euler_zyz_deg": [20, 30, 0]}}),
                      ("cyl", {"type": "cylinder", "radius": 0.25, "height": 0.7, "pose": {"euler_zyz_deg": [0, 40, 10]}})):
        cap = root / "caps" / name
        make_capture(cap, obj=obj, dist=None)
        doc = json.loads((cap / "views.json").read_text())
        for v in doc["views"]:
            del v["silhouette"]
        (cap / "views.json").write_text(json.dumps(doc))
        shutil.rmtree(cap / "silhouettes")
    res = CliRunner().invoke(cli, ["batch", str(root / "caps"), "-o", str(root / "results"), "-q", "-j", "1"])
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(cli, ["report", str(root / "results"), "-o", str(root / "report"), "-q", "-j", "1"])
    assert res.exit_code == 0, res.output
    return root


def test_batch_report_draws_the_silhouettes_batch_segmented(segmented_batch):
    """The dataset pages read the views the fit used (the segmented copy in the
    results), not the images-only capture: the outline agreement has numbers and
    the silhouette's outline is drawn (before: "–" and no green)."""
    root = segmented_batch
    for name in ("box", "cyl"):
        page = (root / "report" / "datasets" / name / "index.html").read_text()
        assert str((root / "results" / name / "views.json").resolve()) in page
        rows = re.findall(r'<tr class="(?:worst)?"><td class="l">view_\d\d[^<]*(?:<span[^<]*</span>)?</td><td>([^<]*)</td>'
                          r'<td>([^<]*)</td>', page)
        assert len(rows) == 3 and all(float(iou) > 0.97 and float(mean_px) < 1.0 for iou, mean_px in rows), rows
        for png in (root / "report" / "datasets" / name / "views").glob("*.png"):
            img = read_png(png)
            assert np.all(img == np.array(rp.SIL_COLOR, np.uint8), axis=2).sum() > 200, png
    index = (root / "report" / "index.html").read_text()
    assert index.count('<span class="conf good">1.00</span>') == 2         # confidence per dataset
    assert "rotation_error_deg" in index


# --- in a browser ------------------------------------------------------------------------------

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync", "--hide-scrollbars"]


def chromium():
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.fail("chromium not found: the report tests screenshot the pages in headless Chromium "
                    "(apt-get install -y chromium; .ci/run installs it)")
    return exe


def browse(page, width=1280, height=2400, screenshot=None):
    """Load ``page`` in headless Chromium at ``width`` x ``height``; returns (the
    rendered DOM's title, which a script added to a copy of the page sets to the
    document's scroll width, and the screenshot as a BGR array or None)."""
    exe = chromium()
    page = Path(page)
    probe = page.with_name(".probe-" + page.name)
    probe.write_text(page.read_text().replace(
        "</body>", "<script>document.title = 'scrollWidth=' + document.documentElement.scrollWidth;</script></body>"))
    with tempfile.TemporaryDirectory() as profile:
        common = [exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--window-size={width},{height}"]
        dom = subprocess.run(common + ["--dump-dom", probe.as_uri()], capture_output=True, text=True, timeout=120)
        shot = None
        if screenshot:
            done = subprocess.run(common + [f"--screenshot={screenshot}", page.as_uri()], capture_output=True, timeout=120)
            assert done.returncode == 0, done.stderr[-2000:]
            shot = read_png(screenshot)
    probe.unlink()
    m = re.search(r"<title>scrollWidth=(\d+)</title>", dom.stdout)
    assert m, dom.stdout[:500] + dom.stderr[-2000:]
    return int(m.group(1)), shot


def colour_pixels(img, colour, tol=40):
    return int((np.abs(img[:, :, :3].astype(int) - np.array(colour)).sum(axis=2) < tol).sum())


def test_run_page_in_chromium(two_view_run, tmp_path):
    """The run page as a browser draws it: not blank, no wider than the window, the
    confidence badge and both outline colours on screen, two view pictures side by
    side."""
    root, out = two_view_run
    rp.run_report(out, tmp_path / "r")
    scroll_width, shot = browse(tmp_path / "r" / "index.html", screenshot=tmp_path / "run.png")
    assert scroll_width <= 1280
    assert shot.shape[:2] == (2400, 1280)
    assert shot.std() > 30                                             # not blank
    assert np.all(shot[:, -16:] == 255)                                # nothing runs off the right edge
    assert colour_pixels(shot, rp.SQ_COLOR) > 500 and colour_pixels(shot, rp.SIL_COLOR) > 500
    conf_class = re.search(r'class="conf (\w+)"', (tmp_path / "r" / "index.html").read_text()).group(1)
    badge = {"good": (50, 125, 46), "fair": (0, 95, 166), "poor": (32, 0, 176)}[conf_class]
    assert colour_pixels(shot, badge, tol=12) > 1000                    # the confidence badge
    # the two view pictures sit side by side: their header bands (40, 40, 40) start on one row
    dark = np.all(shot == 40, axis=2)
    rows = np.nonzero(dark.sum(axis=1) > 2 * rp.VIEW_WIDTH * 0.9)[0]
    assert len(rows) >= 10


def test_batch_pages_in_chromium(segmented_batch, tmp_path):
    """The batch index and a dataset page as a browser draws them: the index's wide
    table scrolls inside its box (the page stays as wide as the window), the
    thumbnails are close-ups with the outlines."""
    root = segmented_batch
    scroll_width, shot = browse(root / "report" / "index.html", screenshot=tmp_path / "index.png", height=1400)
    assert scroll_width <= 1280 and shot.std() > 20 and np.all(shot[:, -16:] == 255)
    assert colour_pixels(shot, rp.SQ_COLOR) > 40                        # the thumbnails' outlines
    scroll_width, shot = browse(root / "report" / "datasets" / "cyl" / "index.html", screenshot=tmp_path / "cyl.png")
    assert scroll_width <= 1280 and np.all(shot[:, -16:] == 255)
    assert colour_pixels(shot, rp.SQ_COLOR) > 500 and colour_pixels(shot, rp.SIL_COLOR) > 500


# --- several parts (issue 19) -----------------------------------------------------------------

MUG_PARTS = np.array([[0.3, 0.3, 0.4, 0.1, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                      [0.14, 0.04, 0.12, 0.1, 0.1, 0.0, 0.0, 0.0, 0.42, 0.0, 0.0]])


def test_several_parts_each_in_its_colour_on_the_unions_outline(tmp_path):
    obj = {"type": "union", "parts": [{"type": "superquadric", "params": sq.vector_to_params(x)} for x in MUG_PARTS]}
    views = make_capture(tmp_path / "capture", dist=None, obj=obj, views=orthogonal_views(3.0, azimuth0_deg=20.0))
    (tmp_path / "capture" / "truth.json").unlink()   # (the evaluation is tested in test_evaluate.py)
    run = tmp_path / "run"
    run.mkdir()
    write_json(run / "superquadric.json", superquadric_document(MUG_PARTS, fit={"views": "../capture/views.json"},
                                                                labels=["body", "handle"]))
    V = np.concatenate([sq.mesh(x, resolution=40)[0] for x in MUG_PARTS])
    write_ply(run / "cloud.ply", V)
    out = tmp_path / "report"
    res = CliRunner().invoke(cli, ["report", str(run), "-o", str(out)])
    assert res.exit_code == 0, res.output
    (tmp_path / "again").mkdir()
    result = rp.build_run_report(rp.find_run_inputs(run), tmp_path / "again")
    vs = read_views(views)
    for v in vs.views:
        assert result["views"][v.name]["iou"] > 0.97           # the union's projection is the silhouette
        pic = result["pictures"][v.name]
        colours = pic["colours"]
        assert set(colours) >= {"part 0 (body)", "part 1 (handle)"} and "superquadric" not in colours
        assert colours["part 0 (body)"] != colours["part 1 (handle)"]
        # the pixels drawn in a part's colour lie on that part's own projected outline
        for k, key in enumerate(("part 0 (body)", "part 1 (handle)")):
            own = np.concatenate(rp.projected_outline(MUG_PARTS[k], v.camera, v.world_from_camera))
            pts = drawn_pixels(tmp_path / "again" / "views" / f"{v.name}.png", pic["window"], colours[key])
            sil = v.load_silhouette()
            ys, xs = np.nonzero(sil)
            near = (pts[:, 0] > xs.min() - 25) & (pts[:, 0] < xs.max() + 25) & (pts[:, 1] > ys.min() - 25) & (pts[:, 1] < ys.max() + 25)
            assert near.sum() > 50
            d, _ = cKDTree(own).query(pts[near])
            assert np.percentile(d, 95) < 1.5
    page = (out / "index.html").read_text()
    assert "volume of the union" in page and "part 1 (handle)" in page
    assert (out / "cloud.png").is_file()


def test_a_unions_outlines_are_drawn_from_the_cameras_its_polish_corrected(tmp_path):
    """The quality block judges a union through the cameras its polish corrected (fit.parts.camera_corrections);
    the report draws its parts through the same cameras, not the given ones."""
    from stages.refine import corrected_pose

    obj = {"type": "union", "parts": [{"type": "superquadric", "params": sq.vector_to_params(x)} for x in MUG_PARTS]}
    views = make_capture(tmp_path / "capture", dist=None, obj=obj, views=orthogonal_views(3.0, azimuth0_deg=20.0))
    (tmp_path / "capture" / "truth.json").unlink()
    vs = read_views(views)
    turned = vs.views[1]
    T = corrected_pose(turned.camera_from_world, np.radians([0.0, 1.5, 0.0]), np.zeros(3))   # 1.5 deg: ~8 px here
    corrections = {turned.name: {"angle_deg": 1.5, "world_from_camera": T.tolist()}}
    run = tmp_path / "run"
    run.mkdir()
    fit = {"views": "../capture/views.json", "parts": {"chosen": 2, "camera_corrections": corrections}}
    write_json(run / "superquadric.json", superquadric_document(MUG_PARTS, fit=fit, labels=["body", "handle"]))
    write_ply(run / "cloud.ply", np.concatenate([sq.mesh(x, resolution=40)[0] for x in MUG_PARTS]))
    (tmp_path / "out").mkdir()
    result = rp.build_run_report(rp.find_run_inputs(run), tmp_path / "out")
    pic = result["pictures"][turned.name]
    pts = drawn_pixels(tmp_path / "out" / "views" / f"{turned.name}.png", pic["window"], pic["colours"]["part 0 (body)"])
    through = {name: np.concatenate(rp.projected_outline(MUG_PARTS[0], turned.camera, W)) for name, W in
               (("corrected", T), ("given", turned.world_from_camera))}
    d = {name: np.percentile(cKDTree(o).query(pts)[0], 50) for name, o in through.items()}
    assert d["corrected"] < 1.0 < 5.0 < d["given"], d
    # a view without a correction is drawn from its given pose
    other = vs.views[0]
    pts0 = drawn_pixels(tmp_path / "out" / "views" / f"{other.name}.png", result["pictures"][other.name]["window"],
                        result["pictures"][other.name]["colours"]["part 0 (body)"])
    own = np.concatenate(rp.projected_outline(MUG_PARTS[0], other.camera, other.world_from_camera))
    assert np.percentile(cKDTree(own).query(pts0)[0], 50) < 1.0


def test_a_failed_datasets_error_is_shown_beside_its_name():
    """The error sits in the status column, where the eye lands, not only in the last (off-screen) column."""
    entries = [{"row": {"name": "bad", "status": "failed", "error": "views.json: unknown key 'silhoutte'"},
                "page": None, "thumb": None, "confidence": None, "warnings": []},
               {"row": {"name": "good", "status": "ok", "params": {}}, "page": None, "thumb": None,
                "confidence": 0.9, "warnings": []}]
    page = rp.batch_index_html({"counts": {"failed": 1, "ok": 1}}, entries, None, "batch")
    row = page.split('<tr class="failed">')[1].split("</tr>")[0]
    cells = row.split("</td>")
    assert "failed: <span class=\"err\">views.json: unknown key &#x27;silhoutte&#x27;</span>" in cells[2]
    assert "estimated probability that the volumetric IoU is 0.9 or more" in page
    assert "0.85 or worse" not in page
