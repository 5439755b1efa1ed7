"""Issue 6's bars on seeded scenes: accuracy subset, spoilt silhouettes, perturbed poses, 2 and 5 views."""

import dataclasses

import numpy as np
import pytest
from simulated import capture

from stages.evaluate import evaluate_params
from stages.formats.viewset import View, ViewSet
from stages.reconstruct import ReconstructOptions, reconstruct_viewset
from stages.sim.scene_suite import accuracy_suite, corrupt_silhouette, hardware_like, perturb_pose

CELLS = 600_000


def iou_of(sc, vs, masks):
    r = reconstruct_viewset(vs, ReconstructOptions(), masks=masks)
    return evaluate_params(r.parts, sc.solid, CELLS), r


SUBSET = [name for name, _ in accuracy_suite()][::3]  # every third scene: 11 of 32


@pytest.fixture(scope="module")
def suite_results():
    docs = dict(accuracy_suite())
    out = {}
    for name in SUBSET:
        sc, vs, masks = capture(docs[name])
        ev, r = iou_of(sc, vs, masks)
        out[name] = ev
    return out


@pytest.mark.slow
def test_accuracy_subset_meets_the_bars(suite_results):
    """Ideal conditions (exact silhouettes and poses); bench_accuracy.py measured on these 11 scenes
    IoU mean 0.993, min 0.986, centre error at most 0.67 % (all 32: 0.993 / 0.985 / 0.82 %)."""
    ious = np.array([ev["iou"] for ev in suite_results.values()])
    centre = np.array([ev["centre_error_relative"] for ev in suite_results.values()])
    for name, ev in suite_results.items():
        print(f"\n{name}: IoU {ev['iou']:.3f}, centre {100 * ev['centre_error_relative']:.2f}%")
    assert ious.mean() >= 0.99
    assert ious.min() >= 0.983
    assert centre.max() <= 0.009


def test_boxes_reach_sharp_corners():
    sc, vs, masks = capture(hardware_like(21, "box"))
    ev, r = iou_of(sc, vs, masks)
    assert ev["iou"] >= 0.97
    assert r.params[3] < 0.05 and r.params[4] < 0.05  # exponents well below the thesis's 0.1 bound


@pytest.mark.parametrize("kind, seed", [("box", 31), ("cylinder", 32), ("superquadric", 33)])
def test_spoilt_silhouettes_cost_little(kind, seed):
    sc, vs, masks = capture(hardware_like(seed, kind))
    clean, _ = iou_of(sc, vs, masks)
    rng = np.random.default_rng(seed)
    noisy = [corrupt_silhouette(m, rng, noise_px=2.0, blobs=3, hole_px=4) for m in masks]
    assert all(np.count_nonzero(n != m) > 100 for n, m in zip(noisy, masks))  # really spoilt
    spoilt, r = iou_of(sc, vs, noisy)
    print(f"\n{kind}: clean IoU {clean['iou']:.3f}, spoilt {spoilt['iou']:.3f}")
    assert clean["iou"] - spoilt["iou"] <= 0.03


@pytest.mark.parametrize("kind, seed", [("box", 72), ("cylinder", 70), ("superquadric", 73)])
def test_look_at_poses_off_by_half_a_degree_and_one_percent_keep_the_shape(kind, seed):
    """Each view's direction off by 0.5 deg (still looking at the object) and its distance by 1%, with
    the prior saying so (--pose-sigma 0.5,0.01): the shape is kept; the object's position is only as
    good as the cameras' (each is off by 0.5 deg of its distance sideways)."""
    sc, vs, masks = capture(hardware_like(seed, kind))
    clean, _ = iou_of(sc, vs, masks)
    rng = np.random.default_rng(seed)
    moved = ViewSet([View(v.name, v.camera, perturb_pose(v.world_from_camera, rng, 0.5, 0.01, sc.solid.centre, "orbit"))
                     for v in vs.views], vs.units)
    opt = ReconstructOptions()
    opt.refine = dataclasses.replace(opt.refine, pose_sigma=(0.5, 0.01))
    r = reconstruct_viewset(moved, opt, masks=masks)
    off = evaluate_params(r.parts, sc.solid, CELLS)
    shape = evaluate_params(np.concatenate([r.params[:8], sc.solid.centre]), sc.solid, CELLS)
    distance = np.linalg.norm(vs.views[0].world_from_camera[:3, 3] - sc.solid.centre)
    print(f"\n{kind}: exact poses IoU {clean['iou']:.3f}, perturbed {off['iou']:.3f}, shape {shape['iou']:.3f}, "
          f"centre error {off['centre_error']:.2f} (cameras off by {np.radians(0.5) * distance:.2f})")
    assert clean["iou"] - shape["iou"] <= 0.015
    assert off["centre_error"] <= np.radians(0.5) * distance


@pytest.mark.slow
@pytest.mark.parametrize("kind, seed", [("cylinder", 42), ("ellipsoid", 43)])
def test_rigidly_displaced_cameras_keep_the_shape_and_bound_the_position(kind, seed):
    """Each camera turned 0.5 deg about its own centre and moved 1% of the distance: the silhouettes no
    longer agree (pixels of disagreement), so the cameras are corrected with the shape; the object's
    position can be only as good as the cameras', so the shape is compared at the true centre."""
    sc, vs, masks = capture(hardware_like(seed, kind))
    clean, _ = iou_of(sc, vs, masks)
    rng = np.random.default_rng(seed)
    moved = ViewSet([View(v.name, v.camera, perturb_pose(v.world_from_camera, rng, 0.5, 0.01, sc.solid.centre, "rigid"))
                     for v in vs.views], vs.units)
    off, r = iou_of(sc, moved, masks)
    turns = [c.angle_deg for c in r.refine_info.camera_corrections.values()]
    assert max(turns) > 0.1  # the cameras were corrected, and the corrections are reported per view
    x = r.params.copy()
    x[8:11] = sc.solid.centre
    shape = evaluate_params(x, sc.solid, CELLS)
    distance = np.linalg.norm(vs.views[0].world_from_camera[:3, 3] - sc.solid.centre)
    print(f"\n{kind}: exact IoU {clean['iou']:.3f}; displaced cameras: IoU {off['iou']:.3f}, shape IoU {shape['iou']:.3f}, "
          f"centre error {off['centre_error']:.2f} mm (cameras off by {0.01 * distance:.1f} mm)")
    assert clean["iou"] - shape["iou"] <= 0.05
    assert off["centre_error"] <= 0.01 * distance


def test_two_views_far_apart_see_enough_and_close_ones_give_a_bounded_result_and_a_warning():
    doc = hardware_like(51, "cylinder", views=3)
    sc, vs, masks = capture(doc)
    two = ViewSet(vs.views[:2], vs.units)           # 120 deg apart: every direction is seen across
    ev, r = iou_of(sc, two, masks[:2])
    assert r.quality["view_coverage"] > 0.5 and any("two views" in w for w in r.warnings)
    assert ev["iou"] >= 0.63                         # measured 0.651
    close = dict(doc)
    close["views"] = [dict(doc["views"][0]), dict(doc["views"][0], name="view_01", azimuth_deg=doc["views"][0]["azimuth_deg"] + 20)]
    sc, vs, masks = capture(close)                   # 20 deg apart: the depth along the line of sight is open
    ev, r = iou_of(sc, vs, masks)
    assert r.quality["view_coverage"] < 0.1
    assert any("weakly constrained" in w for w in r.warnings), r.warnings
    assert any("leave the hull open" in w for w in r.warnings), r.warnings
    size = 2 * np.abs(sc.solid.equivalent_superquadric()[:3]).max()
    assert np.all(r.params[:3] < 2.0 * size)         # bounded (the shallow prior), if weak
    assert ev["iou"] >= 0.86                         # measured 0.883


@pytest.mark.parametrize("kind, seed", [("box", 61), ("superquadric", 62)])
def test_five_views_are_at_least_as_good_as_three(kind, seed):
    sc, vs, masks = capture(hardware_like(seed, kind, views=5))
    five, _ = iou_of(sc, vs, masks)
    three, _ = iou_of(sc, ViewSet(vs.views[::2], vs.units), masks[::2])
    assert five["iou"] >= three["iou"] - 0.003


# --- the realistic suite (issue 11): renders, auto segmentation, pose errors, held-out seeds ----------

REALISTIC_SUBSET = (500, 501, 502, 503, 504, 505)   # held-out seeds (never tuned on); the bench runs all 24


@pytest.fixture(scope="module")
def realistic_results():
    from stages.segment import cameras_of, segment_images
    from stages.sim.realistic_suite import accuracy_row, realistic_capture

    out = {}
    for seed in REALISTIC_SUBSET:
        cap = realistic_capture(seed)
        masks, _ = segment_images(cap.images, "auto", cameras=cameras_of(cap.views))
        r = reconstruct_viewset(cap.views, ReconstructOptions(), masks=masks)
        out[seed] = (accuracy_row(r.parts, cap.scene.solid), r)
    return out


@pytest.mark.slow
def test_realistic_conditions_meet_the_targets(realistic_results):
    """Realistic renders, segment auto, every pose off by 0.2 deg / 0.2 %: bench_realistic.py measured on
    these six held-out scenes IoU mean 0.968 (min 0.954), shape IoU mean 0.991 (min 0.980), centre error
    at most 2.43 % of the largest half-extent (all 24 held-out scenes: 0.969 / 0.953, 0.992 / 0.980, 2.69 %)."""
    rows = [row for row, _ in realistic_results.values()]
    for seed, (row, r) in realistic_results.items():
        print(f"\nrealistic {seed}: IoU {row['iou']:.4f}, shape {row['shape_iou']:.4f}, centre "
              f"{100 * row['centre_error_relative']:.2f} %, confidence {r.quality['confidence']:.2f}")
    iou = np.array([r["iou"] for r in rows])
    shape = np.array([r["shape_iou"] for r in rows])
    centre = np.array([r["centre_error_relative"] for r in rows])
    assert iou.mean() >= 0.965 and iou.min() >= 0.95
    assert shape.mean() >= 0.988 and shape.min() >= 0.977
    assert centre.max() <= 0.027
    assert all(r.quality["confidence"] >= 0.9 for _, r in realistic_results.values())
