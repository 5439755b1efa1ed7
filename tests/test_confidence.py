"""The confidence in every superquadric.json: high for one-superquadric objects, clearly lower otherwise."""

from pathlib import Path

import cv2
import numpy as np
import pytest
from simulated import capture

from stages.confidence import view_coverage
from stages.formats.recorded import read_middlebury
from stages.formats.viewset import View, ViewSet
from stages.geometry.camera_model import Camera
from stages.reconstruct import ReconstructOptions, reconstruct_viewset
from stages.sim.scene_suite import centred_orthogonal

BOX = {"type": "box", "size": [0.06, 0.045, 0.09], "pose": {"position": [0.6, 0.1, 0.045], "euler_zyz_deg": [30, 0, 0]}}
CUP = {"type": "cylinder", "radius": 0.04, "height": 0.1, "pose": {"position": [0.6, 0.1, 0.05]}}
L_SHAPE = {"type": "union", "pose": {}, "parts": [
    {"type": "box", "size": [0.12, 0.04, 0.04], "pose": {"position": [0.6, 0.1, 0.02]}},
    {"type": "box", "size": [0.04, 0.04, 0.12], "pose": {"position": [0.64, 0.1, 0.06]}}]}
TWO_PARTS = {"type": "union", "parts": [
    {"type": "sphere", "radius": 0.03, "pose": {"position": [0.56, 0.1, 0.03]}},
    {"type": "box", "size": [0.05, 0.05, 0.05], "pose": {"position": [0.66, 0.1, 0.025]}}]}


def reconstruct(obj, focus=(0.6, 0.1, 0.05)):
    doc = centred_orthogonal(obj, 0.4, camera={"width": 800, "height": 600, "fov_deg": 50})
    from stages.sim.simulate import orthogonal_views

    doc["views"] = orthogonal_views(0.4, focus, azimuth0_deg=20)
    sc, vs, masks = capture(doc)
    return reconstruct_viewset(vs, ReconstructOptions(), masks=masks)


@pytest.fixture(scope="module")
def results():
    return {name: reconstruct(obj) for name, obj in (("box", BOX), ("cup", CUP), ("L", L_SHAPE), ("two parts", TWO_PARTS))}


def test_one_superquadric_objects_score_high(results):
    for name in ("box", "cup"):
        q = results[name].quality
        assert q["confidence"] >= 0.9, (name, q)
        assert q["worst_view_iou"] >= 0.98
        assert not any("low confidence" in w for w in results[name].warnings)


def test_objects_no_superquadric_describes_score_clearly_lower_and_warn(results):
    """One superquadric on an L scores clearly lower than on a box, and warns; --parts auto finds the L's two
    parts (union IoU 0.967, measured; 0.975 before the parts' outlines were charged outside the silhouettes),
    scored by the several-part model: 0.61 from three views."""
    from test_parts import union_iou

    from stages.confidence import confidence_from
    from stages.parts import PartsOptions

    box = results["box"].quality["confidence"]
    doc = centred_orthogonal(L_SHAPE, 0.4, camera={"width": 800, "height": 600, "fov_deg": 50})
    from stages.sim.simulate import orthogonal_views

    doc["views"] = orthogonal_views(0.4, (0.6, 0.1, 0.05), azimuth0_deg=20)
    sc, vs, masks = capture(doc)
    one = reconstruct_viewset(vs, ReconstructOptions(parts=PartsOptions(parts="1")), masks=masks)
    print(f"\nL as one superquadric: confidence {one.quality['confidence']:.2f}, worst view IoU "
          f"{one.quality['worst_view_iou']:.3f} (box {box:.2f})")
    assert one.quality["confidence"] < 0.5 <= box - 0.4
    assert any("low confidence" in w and "may not be a single superquadric" in w for w in one.warnings)
    r = results["L"]
    V = sc.solid.mesh(24)[0]
    lo, hi = np.minimum(r.points.min(0), V.min(0)) - 0.02, np.maximum(r.points.max(0), V.max(0)) + 0.02
    iou = union_iou(r.parts, sc.solid, lo, hi)
    print(f"L as parts: {len(r.parts)}, union IoU {iou:.3f}, confidence {r.quality['confidence']:.2f}")
    assert len(r.parts) > 1 and r.quality["parts"] == len(r.parts) and iou > 0.96
    assert r.quality["confidence"] == confidence_from(r.quality["features"], len(r.parts)) > one.quality["confidence"]


def test_two_parts_apart_in_every_view_are_two_objects_one_taken_and_said(results):
    """A sphere and a box 4.5 cm apart never touch in any view: from the silhouettes they are two
    objects (issue 20: say so, take one by --object's rule). Before, both were fitted as one superquadric
    (confidence under 0.5, "may not be a single superquadric"); measured now: the box alone, confidence 0.93."""
    r = results["two parts"]
    assert any("2 separate objects are in view" in w and "--object largest" in w for w in r.warnings), r.warnings
    assert r.params[8] == pytest.approx(0.66, abs=0.005)   # the box (the larger), centre x 0.66
    assert r.quality["confidence"] >= 0.9


def recipe_silhouette(img):
    """The Middlebury README's recipe: threshold 0.19, dilate 10 px, erode 7 px."""
    m = (img.max(axis=2) > 0.19 * 255).astype(np.uint8)
    m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (21, 21)))
    m = cv2.erode(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (15, 15)))
    return m.astype(bool)


def test_the_middlebury_dinosaur_scores_below_a_simulated_box(shared_data, results):
    folder = shared_data / "middlebury" / "dinoSparseRing"
    good = set((folder / "dinoSR_good_silhouette_images.txt").read_text().split())
    views, masks = [], []
    for name, K, wfc in read_middlebury(folder / "dinoSR_par.txt"):
        if name not in good:
            continue
        img = cv2.imread(str(folder / name))
        views.append(View(name, Camera.checked(img.shape[1], img.shape[0], K), wfc))
        masks.append(recipe_silhouette(img))
    r = reconstruct_viewset(ViewSet(views, "m"), ReconstructOptions(), masks=masks)
    q = r.quality
    print(f"\ndinosaur: confidence {q['confidence']:.2f}, worst view {q['worst_view']} IoU {q['worst_view_iou']:.3f}, "
          f"mean view IoU {q['mean_view_iou']:.3f}")
    assert q["confidence"] < 0.5
    assert q["confidence"] < results["box"].quality["confidence"] - 0.4
    assert any("low confidence" in w for w in r.warnings)


def test_view_coverage_says_how_evenly_the_views_see_every_direction():
    from stages.geometry.poses import look_at

    c = np.zeros(3)
    ortho = [look_at(p, c) for p in ([1, 0, 0], [0, 1, 0], [0, 0.001, 1])]
    assert view_coverage(ortho, c)[0] == pytest.approx(1.0, abs=1e-3)
    # two orthogonal views still see every direction across one of their lines of sight
    assert view_coverage(ortho[:2], c)[0] == pytest.approx(0.75, abs=1e-3)
    # two views 23 deg apart leave the depth along their mean line of sight open
    a = np.radians(23.0)
    close = [look_at([np.cos(0), np.sin(0), 0.5], c), look_at([np.cos(a), np.sin(a), 0.5], c)]
    cov, weak = view_coverage(close, c)
    mean = np.array([1 + np.cos(a), np.sin(a), 1.0])
    assert cov < 0.1 and abs(weak @ mean) / np.linalg.norm(mean) == pytest.approx(1.0, abs=0.01)
    assert view_coverage([ortho[0], ortho[0]], c)[0] == pytest.approx(0.0, abs=1e-9)


# --- the confidence suite (held-out seeds) ------------------------------------------------------------

@pytest.fixture(scope="module")
def suite():
    from stages.sim.realistic_suite import CONFIDENCE_GROUPS, accuracy_row, confidence_case

    rows = []
    for group in CONFIDENCE_GROUPS:
        for seed in (600, 601):           # held out (stages.sim.realistic_suite.CONFIDENCE_HELD_OUT_SEEDS)
            cap, masks = confidence_case(group, seed)
            r = reconstruct_viewset(cap.views, ReconstructOptions(), masks=masks)
            rows.append((group, cap.doc["suite"]["kind"], accuracy_row(r.parts, cap.scene.solid, 500_000)["iou"],
                         r.quality["confidence"], len(r.parts)))
    return rows


@pytest.mark.slow
def test_the_confidence_predicts_on_held_out_scenes(suite):
    """What the confidence must do (issues 11 and 19), each result judged as the union of its parts:
    >= 0.7 wherever a one-part result's IoU is >= 0.95, under 0.5 below IoU 0.85 (one part or several),
    ranked with the IoU (Spearman >= 0.6).
    bench_realistic.py --suite confidence runs the whole held-out set."""
    from scipy.stats import spearmanr

    for g, kind, iou, conf, parts in suite:
        print(f"\n{g:<22} {kind:<13} IoU {iou:.3f} confidence {conf:.2f} parts {parts}")
    iou = np.array([row[2] for row in suite])
    conf = np.array([row[3] for row in suite])
    several = np.array([row[4] > 1 for row in suite])
    assert conf[(iou >= 0.95) & ~several].min() >= 0.7
    # an L-shape and two parts come back as several parts (issue 19), scored by the several-part model:
    # never 0.5 or more below IoU 0.85
    not_one = np.array([row[1] in ("L-shape", "two parts") for row in suite])
    # a one-part object stays one part; only a blob merged into one view's silhouette may come back as a
    # second part (the cylinder of seed 601 since session 27's segmentation: 2 parts at IoU 0.970, where one
    # superquadric pulled by the blob had 0.893), and then the union must still be right
    bad_view = np.array([row[0] == "one bad view" for row in suite])
    assert several[not_one].all() and not several[~not_one & ~bad_view].any()
    assert iou[several & ~not_one].min(initial=1.0) >= 0.95
    assert conf[iou < 0.85].max(initial=0.0) < 0.5
    assert spearmanr(conf, iou).correlation >= 0.6


def test_narrow_views_are_never_trusted_beyond_a_coin_flip():
    from stages.sim.realistic_suite import confidence_case

    cap, masks = confidence_case("narrow views", 600)
    r = reconstruct_viewset(cap.views, ReconstructOptions(), masks=masks)
    assert r.quality["view_coverage"] < 0.2 and r.quality["confidence"] <= 0.5
    assert any("do not span 3D" in w for w in r.warnings)


def test_the_position_factor_trusts_a_box_and_not_a_plate_a_few_millimetres_thick():
    """A millimetre of camera position error (which no view shows) halves a 5 mm plate's IoU and
    costs a 6 cm box almost nothing: the confidence's position factor says so, from the poses alone."""
    from stages.confidence import position_factor, position_spread
    from stages.refine import CameraPrior
    from stages.geometry.poses import look_at

    c = np.array([0.6, 0.1, 0.05])
    poses = [look_at(c + 0.3 * np.array(d) / np.linalg.norm(d), c) for d in ([1, 0, 0.7], [-0.5, 0.87, 0.7], [-0.5, -0.87, 0.7])]
    box = np.array([0.03, 0.025, 0.04, 0.1, 0.1, 0, 0, 0, *c])
    plate = np.array([0.05, 0.04, 0.0025, 0.1, 0.1, 0, 0, 0, *c])
    assert position_factor(position_spread(box, poses)) > 0.995
    assert 0.2 < position_factor(position_spread(plate, poses)) < 0.5
    # a tighter prior (a better-calibrated cell) trusts the plate more
    prior = {f"v{i}": CameraPrior(rotation_deg=0.05, shift=0.0002) for i in range(3)}
    assert position_factor(position_spread(plate, poses, prior)) > 0.85


@pytest.mark.slow
def test_thin_objects_get_the_odds_not_a_verdict():
    """Plates, discs and flat bars (fresh seeds 2000-2011 of the thin group, never tuned on: CENTRE_K was
    chosen on 0-23 and 600-611, see bench/seeds.md): their IoU is decided by the cameras' position error,
    which no view shows, so the confidence must be the odds, or below them. Measured (bench_realistic.py --suite
    confidence --groups thin --seeds 2000-2011): mean 0.46 where 6 of 12 reach IoU 0.9, at most 0.61 below 0.9,
    while the two of them that come back as two parts (a plate, 2007, IoU 0.941, and a flat bar, 2009, 0.892:
    pose error that two pieces absorb) were capped at 0.45; scored by the several-part model, cautious on thin
    parts, they get 0.23 and 0.05: mean 0.38."""
    from stages.sim.realistic_suite import accuracy_row, confidence_case

    rows = []
    for seed in range(2000, 2012):
        cap, masks = confidence_case("thin", seed)
        r = reconstruct_viewset(cap.views, ReconstructOptions(), masks=masks)
        rows.append((accuracy_row(r.parts, cap.scene.solid, 500_000)["iou"], r.quality["confidence"]))
        print(f"\nthin {seed} {cap.doc['suite']['kind']:<9} IoU {rows[-1][0]:.3f} confidence {rows[-1][1]:.2f}")
    iou, conf = np.array(rows).T
    share = np.mean(iou >= 0.9)
    assert share >= 5 / 12                       # the scenes are fair: half the thin objects are recovered well
    assert 0.36 <= conf.mean() <= 0.51 and share - 0.14 <= conf.mean() <= share + 0.1
    assert conf[iou < 0.9].max() <= 0.65


def test_the_shipped_constants_are_the_fit_of_the_recorded_rows():
    """The model's coefficients are what bench/confidence_fit.py fits on the rows recorded from the fit
    seeds (bench/confidence_fit_rows.json), to the digit; and the bench's inputs are the model's: the
    confidence recomputed from each row's features is the product's."""
    import math

    from stages import confidence as cf

    fit = _confidence_fit()
    rows = fit.read_rows()
    assert len(rows) == 84 and {r["seed"] for r in rows} == set(range(12))
    assert fit.fit_model(rows) == (cf.B0, cf.B_RECALL, cf.B_SECOND, cf.B_CAMERAS, cf.B_TWO)
    b = np.array([cf.B_RECALL, cf.B_SECOND, cf.B_CAMERAS, cf.B_TWO])
    for r in rows:
        f = r["features"]
        p = 1 / (1 + math.exp(-(cf.B0 + b @ fit.design(f))))
        p *= 0.5 if f["view_coverage"] < cf.NARROW_BELOW else 1.0
        assert cf.confidence_from(f) == pytest.approx(p * cf.position_factor(f["position_spread"]), rel=1e-12)


def _mug_views():
    """A mug made of two superquadric parts (a round body, a box-like handle) seen from the
    35.26-degree triad, its exact silhouettes, and the parts."""
    from types import SimpleNamespace

    from stages.geometry.camera_model import simple_camera
    from stages.geometry.solids import SuperquadricSolid, Union
    from stages.sim.simulate import orthogonal_views, poses_from_scene, render_silhouette

    X = np.array([[0.03, 0.03, 0.04, 0.1, 1.0, 0, 0, 0, 0, 0, 0.04],
                  [0.014, 0.004, 0.012, 0.1, 0.1, 0, 0, 0, 0.042, 0, 0.04]])
    camera = simple_camera(320, 240, 50.0)
    poses = poses_from_scene(orthogonal_views(0.35, focus=[0, 0, 0.04], azimuth0_deg=20.0), "test")
    solid = Union([SuperquadricSolid(x) for x in X])
    views = [SimpleNamespace(name=n, camera=camera, world_from_camera=T) for n, T in poses]
    masks = [render_silhouette(solid, camera, T) for _, T in poses]
    return X, views, masks


def test_quality_block_of_several_parts_is_the_unions_agreement():
    from stages.confidence import quality_block

    X, views, masks = _mug_views()
    both = quality_block(X, masks, views)
    body = quality_block(X[0], masks, views)
    assert both["worst_view_iou"] > 0.97 and min(both["view_recall"].values()) > 0.97
    # the body alone misses the handle in the views that see it beside the body
    assert min(body["view_recall"].values()) < min(both["view_recall"].values()) - 0.02
    # one part as a stack of one: the very same block
    assert quality_block(X[:1], masks, views) == body


def _confidence_fit():
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "bench" / "confidence_fit.py"
    spec = importlib.util.spec_from_file_location("confidence_fit", path)
    fit = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fit)
    return fit


def _union_features(rng, n):
    return [({"worst_recall": float(1 - 10 ** rng.uniform(-3, -1)),
              "second_worst_view_iou": float(rng.uniform(0.9, 0.999)),
              "camera_correction_ratio": float(rng.uniform(0, 4)), "views": int(rng.choice([3, 5])),
              "view_coverage": 0.9, "position_spread": float(rng.uniform(0.02, 0.25))}, int(rng.integers(2, 7)))
            for _ in range(n)]


def test_the_several_part_fit_recovers_a_known_calibration():
    """bench/confidence_fit.py's union model: on rows whose "IoU >= 0.9" follows a known logistic model of
    confidence.parts_design, it recovers the coefficients (the ridge pulls them in a little), and its margin is
    the largest logit of a row under IoU 0.85, rounded up: with it, no such row reaches 0.5."""
    from stages import confidence as cf

    fit = _confidence_fit()
    rng = np.random.default_rng(5)
    truth = np.array([-4.0, 0.3, -1.5, -1.0, -0.5, -1.0])
    rows = []
    for f, k in _union_features(rng, 6000):
        z = truth[0] + truth[1:] @ cf.parts_design(f, k)
        hit = rng.random() < 1 / (1 + np.exp(-z))
        rows.append({"features": f, "found_parts": k, "iou": 0.95 if hit else (0.88 if rng.random() < 0.5 else 0.6)})
    c = fit.fit_parts_model(rows)
    assert np.allclose(c[:6], truth, atol=0.25, rtol=0.1), c
    z = np.array([c[0] + np.dot(c[1:6], cf.parts_design(r["features"], r["found_parts"])) for r in rows])
    wrong = np.array([r["iou"] < 0.85 for r in rows])
    assert z[wrong].max() < c[6] <= z[wrong].max() + 0.011
    assert not np.any((z - c[6] >= 0) & wrong) and np.any((z - c[6] >= 0) & ~wrong)


CONFIDENT_UNIONS = 465   # of the 2035 kept rows, 470 reach 0.5 (99.8 % of them at IoU 0.9 or more)


def test_the_shipped_several_part_constants_are_the_fit_of_the_kept_rows():
    """M0 .. M_MARGIN are what bench/confidence_fit.py fits on the rows kept in
    bench/confidence_parts_rows.json (bench_parts.py --fit-from reproduces them), to the digit; the product's
    confidence of a union is that model less its margin; on those rows no union under IoU 0.85 reaches 0.5."""
    import math

    from stages import confidence as cf

    fit = _confidence_fit()
    rows = fit.load_rows(fit.PARTS_ROWS)
    assert len(rows) > 1000 and all(r["found_parts"] > 1 for r in rows)
    assert fit.fit_parts_model(rows) == (cf.M0, cf.M_ONE, cf.M_FEW, cf.M_SPREAD, cf.M_PARTS, cf.M_RECALL, cf.M_MARGIN)
    conf = []
    for r in rows:
        f, k = r["features"], r["found_parts"]
        z = cf.M0 + np.dot([cf.M_ONE, cf.M_FEW, cf.M_SPREAD, cf.M_PARTS, cf.M_RECALL], cf.parts_design(f, k))
        p = (1 / (1 + math.exp(-(z - cf.M_MARGIN)))) * (0.5 if f["view_coverage"] < cf.NARROW_BELOW else 1.0)
        assert cf.confidence_from(f, k) == pytest.approx(p, rel=1e-12)
        conf.append(p)
    conf, iou = np.array(conf), np.array([r["iou"] for r in rows])
    assert conf[iou < 0.85].max() < 0.5
    assert np.mean(iou[conf >= 0.5] >= 0.9) >= 0.99 and np.sum(conf >= 0.5) >= CONFIDENT_UNIONS
    # one part: the one-part model, as before
    f = {"worst_recall": 0.97, "second_worst_view_iou": 0.95, "camera_correction_ratio": 0.5, "views": 3,
         "view_coverage": 1.0, "position_spread": 0.0}
    assert math.isclose(1 / (1 + math.exp(-cf.logit_from(f))), cf.confidence_from(f), rel_tol=1e-12)


def test_a_unions_low_confidence_is_said_in_the_words_of_parts():
    """A union whose views agree but whose confidence is low is told why in the words of parts (it was told
    "the object may not be a single superquadric" of a three-part L whose views agreed to 0.988, then that a
    cap applied); where a view disagrees, its reasons name parts."""
    from stages.confidence import quality_warnings

    def block(conf, parts, recall=0.995, iou=0.988, views=3):
        return {"confidence": conf, "parts": parts, "view_recall": {"a": 0.999, "b": recall},
                "worst_view": "b", "worst_view_iou": iou, "view_coverage": 0.95,
                "view_iou": dict(zip("abcde", (0.99, iou, 0.99, 0.99, 0.99)[:views])),
                "weakest_direction": [0.0, 0.0, 1.0]}

    three = quality_warnings(block(0.3, 3))
    assert len(three) == 1 and "the views agree with the 3 parts (IoU 0.988 at worst)" in three[0]
    assert "3 views leave a union ambiguous" in three[0] and "five views or more" in three[0]
    assert "single superquadric" not in three[0] and "capped" not in three[0]
    five = quality_warnings(block(0.3, 4, views=5))[0]
    assert "the 4 parts" in five and "often wrong in simulation" in five and "five views" not in five
    assert not quality_warnings(block(0.8, 3, views=5))                # a confident union: nothing to say
    missing = quality_warnings(block(0.2, 2, recall=0.9))[0]
    assert "view 'b' holds 10% more than the parts explain: a part may be missing" in missing
    misplaced = quality_warnings(block(0.2, 2, iou=0.8))[0]
    assert "agrees with the 2 parts only at IoU 0.800; a part may be missing or misplaced" in misplaced
    one = quality_warnings(block(0.2, 1, iou=0.8))[0]                  # one superquadric: as before
    assert "agrees with the superquadric only at IoU 0.800; the object may not be a single superquadric" in one
    assert "may not be a single superquadric (an L" in quality_warnings(block(0.2, 1, recall=0.9))[0]
