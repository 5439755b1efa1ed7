"""Accuracy of the whole chain on simulated scenes, and the reconstruct command."""

import json

import numpy as np
import pytest
from click.testing import CliRunner
from simulated import capture

from shapesil_cli.main import cli
from stages.evaluate import evaluate_params
from stages.reconstruct import ReconstructOptions, reconstruct_viewset
from stages.sim.scene_suite import THESIS_TABLE1, THESIS_TABLE1_VF, hardware_like, thesis_table1

CELLS = 1_000_000


@pytest.fixture(scope="module")
def table1():
    from stages.carve import CarveOptions

    out = {}
    for name in THESIS_TABLE1:
        sc, vs, masks = capture(thesis_table1(name))
        r = reconstruct_viewset(vs, ReconstructOptions(), masks=masks)
        # the thesis's method as the thesis describes it: the exact hull (no tolerance, no extra rays), its fit
        thesis = reconstruct_viewset(vs, ReconstructOptions(carve=CarveOptions(tolerance_px=0, extremes=0),
                                                            do_refine=False), masks=masks)
        out[name] = (sc, r, thesis)
    return out


# refined IoU measured (bench_accuracy.py): prism 0.990, cylinder 0.992, cube 0.989, sphere 0.999
REFINED_IOU_AT_LEAST = {"prism": 0.985, "cylinder": 0.987, "cube": 0.984, "sphere": 0.995}


# the thesis method measured here (this test's print, exact silhouettes, the exact hull): (v_f, IoU); the
# thesis's Table 1 reports v_f 1.077-1.092. The bounds are just outside these: v_f within 0.01, IoU 0.01 under
THESIS_METHOD_MEASURED = {"prism": (1.084, 0.919), "cylinder": (1.172, 0.817), "cube": (1.069, 0.931),
                          "sphere": (1.063, 0.923)}


@pytest.mark.parametrize("name", list(THESIS_TABLE1))
def test_thesis_method_alone_reproduces_table1(table1, name):
    sc, _, thesis = table1[name]
    ev = evaluate_params(thesis.thesis_params, sc.solid, CELLS)
    print(f"\n{name}: thesis method v_f = {ev['volume_fraction']:.3f} (thesis Table 1: {THESIS_TABLE1_VF[name]:.3f}, "
          f"range 1.077-1.092), IoU = {ev['iou']:.3f}")
    vf, iou = THESIS_METHOD_MEASURED[name]
    assert ev["iou"] >= iou - 0.01
    assert vf - 0.01 <= ev["volume_fraction"] <= vf + 0.01


@pytest.mark.parametrize("name", list(THESIS_TABLE1))
def test_refined_reconstruction_beats_the_thesis(table1, name):
    sc, r, thesis = table1[name]
    ev = evaluate_params(r.parts, sc.solid, CELLS)
    th = evaluate_params(thesis.thesis_params, sc.solid, CELLS)
    print(f"\n{name}: refined v_f = {ev['volume_fraction']:.3f}, IoU = {ev['iou']:.3f} (thesis method IoU {th['iou']:.3f})")
    assert 0.985 <= ev["volume_fraction"] <= 1.015
    assert ev["iou"] >= REFINED_IOU_AT_LEAST[name]
    assert ev["centre_error_relative"] <= 0.01
    assert ev["iou"] > th["iou"]


HARD = [(kind, seed, views) for kind in ("superquadric", "box", "cylinder", "ellipsoid") for seed, views in ((11, 3), (12, 5))]


@pytest.mark.parametrize("kind, seed, views", HARD)
def test_robot_like_scenes(kind, seed, views):
    """Rotated, mid-range exponents, approximately orthogonal off-centre views, distortion, mm near (880, -924, 865)."""
    doc = hardware_like(seed, kind, views=views)
    sc, vs, masks = capture(doc)
    assert sc.units == "mm" and sc.camera.has_distortion
    r = reconstruct_viewset(vs, ReconstructOptions(), masks=masks)
    ev = evaluate_params(r.parts, sc.solid, CELLS)
    print(f"\n{kind} seed {seed} {views} views: IoU {ev['iou']:.3f}, centre error {ev['centre_error']:.2f} mm "
          f"({100 * ev['centre_error_relative']:.2f}%)")
    assert ev["iou"] >= 0.985                       # measured 0.989-0.999
    assert ev["centre_error_relative"] <= 0.006     # measured at most 0.47 %


def test_reconstruct_cli_end_to_end(tmp_path):
    from stages.sim.scene_suite import centred_orthogonal
    from stages.sim.simulate import scene_from_dict, simulate_capture

    doc = centred_orthogonal({"type": "superquadric", "params": {"a1": 0.03, "a2": 0.02, "a3": 0.045, "e1": 0.5, "e2": 0.7,
                                                                "phi": 0.3, "theta": 0.8, "psi": -0.4, "px": 0.5, "py": -0.2, "pz": 0.1}},
                             0.3, camera={"width": 640, "height": 480, "fov_deg": 50})
    simulate_capture(scene_from_dict(doc), tmp_path / "cap")
    runner = CliRunner()
    r = runner.invoke(cli, ["reconstruct", str(tmp_path / "cap" / "views.json"), "-o", str(tmp_path / "out")])
    assert r.exit_code == 0, r.output
    printed = json.loads(r.stdout)
    doc = json.loads((tmp_path / "out" / "superquadric.json").read_text())
    assert printed["parts"] == [p["params"] for p in doc["parts"]] and len(doc["parts"]) == 1
    assert doc["format"] == "shapesil.superquadric/2" and doc["units"] == "m"
    fit = doc["fit"]
    for key in ("cost", "iterations", "time_s", "options", "thesis", "refine", "carve", "views"):
        assert key in fit
    assert fit["views"] == "../cap/views.json"
    part = doc["parts"][0]
    assert np.allclose(np.array(part["world_from_sq"])[:3, 3], [part["params"][k] for k in ("px", "py", "pz")])
    r = runner.invoke(cli, ["evaluate", str(tmp_path / "out" / "superquadric.json"), "--truth", str(tmp_path / "cap" / "truth.json")])
    assert r.exit_code == 0, r.output
    ev = json.loads(r.stdout)
    assert ev["iou"] > 0.95 and ev["format"] == "shapesil.evaluation/1"
    # --no-refine: the thesis's method alone
    r = runner.invoke(cli, ["reconstruct", str(tmp_path / "cap"), "-o", str(tmp_path / "thesis"), "--no-refine"])
    assert r.exit_code == 0, r.output
    doc2 = json.loads((tmp_path / "thesis" / "superquadric.json").read_text())
    assert "refine" not in doc2["fit"] and doc2["fit"]["method"].startswith("thesis")
    ev2 = json.loads(runner.invoke(cli, ["evaluate", str(tmp_path / "thesis" / "superquadric.json"), "--truth",
                                         str(tmp_path / "cap" / "truth.json")]).stdout)
    assert ev2["iou"] < ev["iou"]
    # existing output is kept
    r = runner.invoke(cli, ["reconstruct", str(tmp_path / "cap"), "-o", str(tmp_path / "out")])
    assert r.exit_code == 1 and "already exists" in r.output
    r = runner.invoke(cli, ["reconstruct", str(tmp_path / "cap"), "-o", str(tmp_path / "out"), "--overwrite", "-q"])
    assert r.exit_code == 0


# --- real-capture conditions: support plane, two close views, bad silhouettes, progress -----------

@pytest.mark.slow
@pytest.mark.parametrize("seed", [132, 135])  # held-out seeds (stages.sim.realistic_suite.TABLETOP_HELD_OUT_SEEDS)
def test_two_close_views_of_a_box_on_a_table_with_the_support_plane(seed):
    """Issue 11's case: a 16x6x21 cm box standing on a table, two realistic views 0.55 m away whose
    optical axes are 23 deg apart, poses off by 0.2 deg / 0.2 %, auto segmentation, the table's plane
    known: every half-extent within 25 % (bench_realistic.py --suite tabletop: 12 held-out seeds, worst
    23.4 %, 11 of 12 within 14 %; these two measured 0.9 % and 0.4 %), and the weak-direction warning."""
    from stages.segment import segment_images
    from stages.sim.realistic_suite import realistic_capture, tabletop_two_views

    doc = tabletop_two_views(seed)
    cap = realistic_capture(seed, doc=doc)
    masks, _ = segment_images(cap.images, "auto")
    r = reconstruct_viewset(cap.views, ReconstructOptions(support_plane=tuple(doc["support_plane"])), masks=masks)
    ev = evaluate_params(r.parts, cap.scene.solid, 500_000)
    err = np.abs(ev["parameters"]["size_error_relative"])
    print(f"\ntable-top seed {seed}: half-extent errors {np.round(100 * err, 1)} %, IoU {ev['iou']:.3f}")
    assert err.max() <= 0.03
    assert any("weakly constrained" in w for w in r.warnings)
    from stages.geometry import superquadric as sq
    from stages.refine import plane_gap

    x = r.params
    gap, _ = plane_gap(np.concatenate([x[:5], np.zeros(3), x[8:11]]), sq.rotation(x), (np.zeros((3, 3)),) * 3,
                       np.array(doc["support_plane"], float))
    assert abs(gap) < 1e-5                                    # rests on the table
    assert r.quality["confidence"] < 0.7  # two views 23 deg apart: do not over-trust


def test_reconstruct_takes_the_support_plane_from_views_json_or_the_flag(tmp_path):
    from stages.sim.scene_suite import centred_orthogonal
    from stages.sim.simulate import scene_from_dict, simulate_capture

    box = {"type": "box", "size": [0.06, 0.045, 0.09], "pose": {"position": [0.6, 0.1, 0.045], "euler_zyz_deg": [30, 0, 0]}}
    simulate_capture(scene_from_dict(centred_orthogonal(box, 0.4, camera={"width": 640, "height": 480, "fov_deg": 50})),
                     tmp_path / "cap")
    runner = CliRunner()
    r = runner.invoke(cli, ["reconstruct", str(tmp_path / "cap"), "-o", str(tmp_path / "out"), "--support-plane", "0,0,1,0"])
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "out" / "superquadric.json").read_text())
    assert doc["fit"]["support_plane"] == [0, 0, 1, 0] and doc["fit"]["carve"]["support_plane"] == [0, 0, 1, 0]
    p = doc["parts"][0]["params"]
    assert p["theta"] == pytest.approx(0, abs=1e-6) and p["pz"] - p["a3"] == pytest.approx(0, abs=2e-5)  # rests on it
    views = json.loads((tmp_path / "cap" / "views.json").read_text())
    views["support_plane"] = [0, 0, 1, -0.5]        # a plane above the object: an error naming it
    (tmp_path / "cap" / "views.json").write_text(json.dumps(views))
    r = runner.invoke(cli, ["reconstruct", str(tmp_path / "cap"), "-o", str(tmp_path / "o2")])
    assert r.exit_code == 1 and "support plane passes above the object" in r.output and not (tmp_path / "o2").exists()
    views["support_plane"] = [0, 0, 0, 1]
    (tmp_path / "cap" / "views.json").write_text(json.dumps(views))
    r = runner.invoke(cli, ["reconstruct", str(tmp_path / "cap"), "-o", str(tmp_path / "o3")])
    assert r.exit_code == 1 and "views.json: support_plane: the normal (nx, ny, nz) must not be zero" in r.output


def test_an_all_object_silhouette_says_what_is_wrong(tmp_path):
    from stages.formats.fileformats import write_mask
    from stages.sim.simulate import scene_from_dict, simulate_capture

    simulate_capture(scene_from_dict(thesis_table1("cube", camera={"width": 320, "height": 240, "fov_deg": 50})), tmp_path / "cap")
    write_mask(tmp_path / "cap" / "silhouettes" / "view_01.png", np.ones((240, 320), bool))
    r = CliRunner().invoke(cli, ["reconstruct", str(tmp_path / "cap"), "-o", str(tmp_path / "out")])
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert "view 'view_01': the silhouette is object everywhere" in r.output and "empty" not in r.output


def test_long_steps_report_progress_on_stderr_and_quiet_silences_it(tmp_path, monkeypatch):
    import stages.carve
    from stages.sim.simulate import scene_from_dict, simulate_capture

    simulate_capture(scene_from_dict(thesis_table1("cube", camera={"width": 320, "height": 240, "fov_deg": 50})), tmp_path / "cap")
    monkeypatch.setattr(stages.carve, "PROGRESS_AFTER_S", 0.0)  # every step counts as long
    r = CliRunner().invoke(cli, ["reconstruct", str(tmp_path / "cap"), "-o", str(tmp_path / "out")])
    assert r.exit_code == 0, r.output
    assert "carve 1/3: view view_00" in r.stderr and "refine 1/1:" in r.stderr
    assert "RuntimeWarning" not in r.stderr and "{" not in r.stderr     # results stay on stdout
    r = CliRunner().invoke(cli, ["reconstruct", str(tmp_path / "cap"), "-o", str(tmp_path / "q"), "-q"])
    assert r.exit_code == 0 and r.stderr == ""
    monkeypatch.setattr(stages.carve, "PROGRESS_AFTER_S", 1.0)
    r = CliRunner().invoke(cli, ["reconstruct", str(tmp_path / "cap"), "-o", str(tmp_path / "fast")])
    assert r.exit_code == 0 and "carve 1/3" not in r.stderr          # a fast run stays quiet


def test_a_segmented_copy_keeps_the_support_plane_and_finds_the_capture_calibration(tmp_path):
    from stages.formats.fileformats import write_json
    from stages.formats.viewset import read_views
    from stages.sim.simulate import scene_from_dict, simulate_capture

    simulate_capture(scene_from_dict(thesis_table1("cube", camera={"width": 320, "height": 240, "fov_deg": 50})), tmp_path / "cap")
    doc = json.loads((tmp_path / "cap" / "views.json").read_text())
    doc["support_plane"] = [0, 0, 1, 0.6]
    doc["capture"] = {"calibration": {"camera": "calibration/camera.json", "handeye": "calibration/handeye.json"}}
    (tmp_path / "cap" / "views.json").write_text(json.dumps(doc))
    (tmp_path / "cap" / "calibration").mkdir()
    write_json(tmp_path / "cap" / "calibration" / "handeye.json", {
        "format": "shapesil.handeye/1", "units": "m", "flange_from_camera": np.eye(4).tolist(),
        "residuals": {"spread": {"rotation_rms_deg": 0.1, "translation_rms_mm": 0.8}}})
    r = CliRunner().invoke(cli, ["segment", str(tmp_path / "cap"), "-o", str(tmp_path / "seg")])
    assert r.exit_code == 0, r.output
    seg = read_views(tmp_path / "seg")
    assert np.allclose(seg.support_plane, [0, 0, 1, 0.6])
    camera, handeye = seg.calibration_files()
    assert camera is None and handeye == tmp_path / "seg" / ".." / "cap" / "calibration" / "handeye.json"


def test_fit_and_batch_take_the_support_plane(tmp_path):
    from stages.sim.scene_suite import centred_orthogonal
    from stages.sim.simulate import scene_from_dict, simulate_capture

    box = {"type": "box", "size": [0.06, 0.045, 0.09], "pose": {"position": [0.6, 0.1, 0.045], "euler_zyz_deg": [30, 0, 0]}}
    simulate_capture(scene_from_dict(centred_orthogonal(box, 0.4, camera={"width": 640, "height": 480, "fov_deg": 50})),
                     tmp_path / "root" / "cap")
    runner = CliRunner()
    assert runner.invoke(cli, ["carve", str(tmp_path / "root" / "cap"), "-o", str(tmp_path / "cloud.ply")]).exit_code == 0
    r = runner.invoke(cli, ["fit", str(tmp_path / "cloud.ply"), "-o", str(tmp_path / "thesis.json"), "--support-plane", "0,0,1,0"])
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "thesis.json").read_text())
    from stages.geometry import superquadric as sq
    from stages.refine import plane_gap

    assert doc["fit"]["support_plane"] == [0, 0, 1, 0]
    x = sq.params_to_vector(doc["parts"][0]["params"])
    gap, _ = plane_gap(np.concatenate([x[:5], np.zeros(3), x[8:11]]), sq.rotation(x), (np.zeros((3, 3)),) * 3,
                       np.array([0, 0, 1.0, 0]))
    assert abs(gap) < 1e-6                                               # the thesis fit rests on the table too
    r = runner.invoke(cli, ["batch", str(tmp_path / "root"), "-o", str(tmp_path / "results"), "--jobs", "1",
                            "--support-plane", "0,0,1,0", "-q"])
    assert r.exit_code == 0, r.output
    out = json.loads((tmp_path / "results" / "cap" / "superquadric.json").read_text())
    assert out["fit"]["support_plane"] == [0, 0, 1, 0]
    assert out["parts"][0]["params"]["pz"] - out["parts"][0]["params"]["a3"] == pytest.approx(0.0, abs=2e-5)


@pytest.mark.slow
def test_hammer_lying_on_its_side_reconstructs_without_a_traceback(tmp_path):
    """Issue 19: a hammer-like union (a cylinder of radius 12 mm, 240 mm long, lying along x, a box
    across one end) seen from the 35.26-degree triad 0.5 m away ended in ``ValueError: array must
    not contain infs or NaNs`` from refine's solve. The one-part path must end with a result."""
    from stages.formats.viewset import read_views
    from stages.sim.simulate import orthogonal_views, scene_from_dict, simulate_capture

    scene = {"format": "shapesil.scene/1", "units": "m",
             "object": {"type": "union", "parts": [
                 {"type": "cylinder", "radius": 0.012, "height": 0.24,
                  "pose": {"position": [0, 0, 0.012], "euler_zyz_deg": [0, 90, 0]}},
                 {"type": "box", "size": [0.03, 0.10, 0.03], "pose": {"position": [0.105, 0, 0.015]}}]},
             "camera": {"width": 640, "height": 480, "fov_deg": 50},
             "views": orthogonal_views(0.5, focus=[0, 0, 0.012])}
    views = simulate_capture(scene_from_dict(scene), tmp_path / "cap")
    result = reconstruct_viewset(read_views(views))
    assert result.params.shape == (11,) and np.all(np.isfinite(result.params))
    assert np.isfinite(result.refine_info.residual_px.rms_after)


@pytest.mark.slow
@pytest.mark.parametrize("name, vf_at_most, iou_at_least", [("prism", 1.09, 0.915), ("cube", 1.075, 0.925)])
def test_the_thesis_path_on_given_silhouettes_reproduces_table1(tmp_path, name, vf_at_most, iou_at_least):
    """reconstruct --no-refine on a simulated capture's exact silhouettes carves tight, as the thesis does:
    measured v_f prism 1.084, cube 1.069 (thesis Table 1: 1.077-1.092; with the tolerant carve 1.115, 1.110)."""
    from stages.sim.simulate import scene_from_dict, simulate_capture

    simulate_capture(scene_from_dict(thesis_table1(name)), tmp_path / "cap")
    r = CliRunner().invoke(cli, ["-q", "reconstruct", str(tmp_path / "cap"), "-o", str(tmp_path / "out"), "--no-refine"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(cli, ["evaluate", str(tmp_path / "out" / "superquadric.json")])
    ev = json.loads(r.stdout)
    print(f"\n{name}: thesis path on given silhouettes v_f = {ev['volume_fraction']:.3f}, IoU = {ev['iou']:.3f}")
    assert 1.0 < ev["volume_fraction"] <= vf_at_most
    assert ev["iou"] >= iou_at_least


def test_given_silhouettes_retry_a_fit_that_misses_them_by_a_third_of_a_pixel(tmp_path):
    """bench/bench_batch.py's capture 18 (3 views of 1280x960, 2.5 m away): the tight carve's start,
    refined, stopped at 0.39 px (median, smoothed) from the exact silhouettes, IoU 0.964, under the
    segmented silhouettes' retry bar (0.5 px); given silhouettes are retried above 0.2 px: IoU 0.998."""
    from stages.sim.simulate import orthogonal_views, scene_from_dict, simulate_capture

    p = dict(zip(("a1", "a2", "a3", "e1", "e2", "phi", "theta", "psi", "px", "py", "pz"),
                 (0.2910425412447466, 0.22512938714588654, 0.15227466855387164, 1.3060780597683885,
                  1.485728877452307, -1.8800127351969798, 1.7124993780381579, -1.3682220681514248,
                  0.007435547053484495, 0.03913287534459278, -0.044218322598806564)))
    scene = {"format": "shapesil.scene/1", "units": "m", "object": {"type": "superquadric", "params": p},
             "camera": {"width": 1280, "height": 960, "fov_deg": 50},
             "views": orthogonal_views(2.5, azimuth0_deg=170.311195484285)}
    simulate_capture(scene_from_dict(scene), tmp_path / "cap")
    r = CliRunner().invoke(cli, ["-q", "reconstruct", str(tmp_path / "cap"), "-o", str(tmp_path / "out")])
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "out" / "superquadric.json").read_text())
    refine = doc["fit"]["options"]["refine"]
    assert refine["retry_px"] is None and refine["retry_done_px"] is None   # the defaults, as given
    used = doc["fit"]["refine"]["options"]                                   # and what they came to
    assert (used["retry_px"], used["retry_tail_px"], used["retry_done_px"]) == (0.2, 1.0, 0.1)
    assert len(doc["fit"]["refine"]["starts_refined"]) > 1                 # it was retried
    ev = json.loads(CliRunner().invoke(cli, ["evaluate", str(tmp_path / "out" / "superquadric.json")]).stdout)
    assert ev["iou"] >= 0.997


@pytest.fixture(scope="module")
def ball_and_block(tmp_path_factory):
    """A ball and a block half a metre apart, three views, the cameras nearer the ball."""
    from stages.sim.simulate import scene_from_dict, simulate_capture

    doc = {"format": "shapesil.scene/1", "units": "m",
           "object": {"type": "union", "parts": [
               {"type": "sphere", "radius": 0.04, "pose": {"position": [0.25, 0.0, 0.04]}},
               {"type": "box", "size": [0.08, 0.06, 0.1],
                "pose": {"position": [-0.25, 0.0, 0.05], "euler_zyz_deg": [20, 0, 0]}}]},
           "camera": {"width": 640, "height": 480, "fov_deg": 60},
           "views": [{"azimuth_deg": a, "elevation_deg": 35.26, "distance": 0.9, "focus": [0.15, 0, 0.05]}
                     for a in (10, 130, 250)],
           "render": {"style": "plain", "background": [0, 0, 0], "seed": 0}}
    cap = tmp_path_factory.mktemp("two") / "cap"
    simulate_capture(scene_from_dict(doc), cap)
    return cap


@pytest.mark.parametrize("rule, x_near, named", [("largest", -0.25, "--object largest"),
                                                 ("nearest", 0.25, "--object nearest"),
                                                 ("0.2,0.1,0", 0.25, "--object 0.2,0.1,0")])
def test_several_objects_in_view_are_said_and_the_rule_picks_one(ball_and_block, tmp_path, rule, x_near, named):
    out = tmp_path / "out"
    r = CliRunner().invoke(cli, ["reconstruct", str(ball_and_block), "-o", str(out), "--no-refine", "--object", rule])
    assert r.exit_code == 0, r.output
    assert "warning: 2 separate objects are in view; reconstructed the one at" in r.stderr
    assert named in r.stderr and "choose another with --object largest|nearest|X,Y,Z" in r.stderr
    doc = json.loads((out / "superquadric.json").read_text())
    assert doc["parts"][0]["params"]["px"] == pytest.approx(x_near, abs=0.01)
    assert any("2 separate objects" in w for w in doc["fit"]["warnings"])


def test_the_object_option_is_shared_and_checked(ball_and_block, tmp_path):
    r = CliRunner().invoke(cli, ["carve", str(ball_and_block), "-o", str(tmp_path / "c.ply"), "--object", "nearest"])
    assert r.exit_code == 0 and "2 separate objects are in view" in r.stderr, r.output
    pts = read_cloud_points(tmp_path / "c.ply")
    assert np.all(pts[:, 0] > 0.1)  # the ball's alone
    r = CliRunner().invoke(cli, ["reconstruct", str(ball_and_block), "-o", str(tmp_path / "o"), "--object", "bag"])
    assert r.exit_code == 2 and "expected largest, nearest or X,Y,Z" in r.output
    assert "--object" in CliRunner().invoke(cli, ["batch", "--help"]).output


def read_cloud_points(path):
    from stages.formats.fileformats import read_cloud

    return read_cloud(path)[0]


def test_each_stage_says_what_it_decided_and_how_long_at_v_and_more_at_vv(tmp_path):
    from stages.sim.simulate import scene_from_dict, simulate_capture

    cap = tmp_path / "cap"
    simulate_capture(scene_from_dict(thesis_table1("cube", camera={"width": 320, "height": 240, "fov_deg": 50})), cap)
    doc = json.loads((cap / "views.json").read_text())
    for v in doc["views"]:
        del v["silhouette"]  # images only: reconstruct segments them
    (cap / "views.json").write_text(json.dumps(doc))
    stages = ("segment", "carve", "fit", "refine", "quality")
    v1 = CliRunner().invoke(cli, ["-v", "reconstruct", str(cap), "-o", str(tmp_path / "a")])
    assert v1.exit_code == 0, v1.output
    for stage in stages:
        line = next((x for x in v1.stderr.splitlines() if x.startswith(f"INFO: {stage}:")), None)
        assert line is not None and " ms" in line, (stage, v1.stderr)
    v2 = CliRunner().invoke(cli, ["-vv", "reconstruct", str(cap), "-o", str(tmp_path / "b")])
    assert v2.exit_code == 0, v2.output
    for stage in ("segment", "carve", "fit", "refine"):
        assert any(x.startswith(f"DEBUG: {stage}:") for x in v2.stderr.splitlines()), (stage, v2.stderr)


def test_views_that_each_show_another_object_are_told(tmp_path):
    """view_00 sees only the ball, the other two only the block (as when each view's segmentation picked
    another of two objects): the carve says the views may not show the same object."""
    import shutil

    from stages.sim.simulate import scene_from_dict, simulate_capture

    parts = {"ball": {"type": "sphere", "radius": 0.04, "pose": {"position": [0.25, 0.0, 0.04]}},
             "block": {"type": "box", "size": [0.08, 0.06, 0.1], "pose": {"position": [-0.25, 0.0, 0.05]}}}
    for name, obj in parts.items():
        simulate_capture(scene_from_dict({
            "format": "shapesil.scene/1", "units": "m", "object": obj,
            "camera": {"width": 640, "height": 480, "fov_deg": 60},
            "views": [{"azimuth_deg": a, "elevation_deg": 35.26, "distance": 0.9, "focus": [0.15, 0, 0.05]}
                      for a in (10, 130, 250)]}), tmp_path / name)
    shutil.copy(tmp_path / "ball" / "silhouettes" / "view_00.png", tmp_path / "block" / "silhouettes" / "view_00.png")
    r = CliRunner().invoke(cli, ["carve", str(tmp_path / "block"), "-o", str(tmp_path / "c.ply")])
    assert "the views' silhouettes may not show the same object" in r.stderr, r.output
    r = CliRunner().invoke(cli, ["carve", str(tmp_path / "ball"), "-o", str(tmp_path / "d.ply")])
    assert r.exit_code == 0 and "may not show the same object" not in r.stderr
