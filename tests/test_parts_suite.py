"""The multi-part suite (stages/sim/parts_suite.py): valid, seeded scenes of the right families,
the object in every view, and the realistic condition's pose error as stated."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import ConvexHull
from scipy.spatial.distance import pdist

from stages.formats.solid_file import solid_from_dict
from stages.sim import parts_suite as ps
from stages.sim import realistic_suite as rs
from stages.sim.simulate import render_silhouette, scene_from_dict

# what each family is made of: (fewest, most) parts, and the part types it may use
EXPECTED = {
    "mug": ((2, 2), {"cylinder", "superquadric", "box"}),
    "bottle": ((2, 3), {"cylinder", "superquadric"}),
    "hammer": ((2, 2), {"cylinder", "box", "superquadric"}),
    "drill": ((3, 3), {"cylinder", "box", "superquadric"}),
    "L bracket": ((2, 2), {"box"}),
    "T handle": ((2, 2), {"cylinder", "box"}),
    "two balls": ((2, 2), {"sphere"}),
    "stool": ((4, 5), {"cylinder", "box"}),
}


def small(doc, width=320, height=240):
    """The same scene through a smaller sensor (same field of view): fast to render."""
    doc["camera"].update(width=width, height=height)
    return doc


def test_every_named_family_is_there():
    assert set(ps.FAMILIES) == set(EXPECTED)
    assert not set(ps.TUNING_SEEDS) & set(ps.HELD_OUT_SEEDS)
    # a spent held-out set is never reused
    for spent in (ps.FIRST_HELD_OUT_SEEDS, ps.SECOND_HELD_OUT_SEEDS, ps.THIRD_HELD_OUT_SEEDS,
                  ps.FOURTH_HELD_OUT_SEEDS, ps.FIFTH_HELD_OUT_SEEDS, ps.SIXTH_HELD_OUT_SEEDS,
                  ps.SEVENTH_HELD_OUT_SEEDS, ps.EIGHTH_HELD_OUT_SEEDS,
                  ps.NINTH_HELD_OUT_SEEDS, ps.TENTH_HELD_OUT_SEEDS, ps.ELEVENTH_HELD_OUT_SEEDS,
                  ps.TWELFTH_HELD_OUT_SEEDS, ps.THIRTEENTH_HELD_OUT_SEEDS, ps.FOURTEENTH_HELD_OUT_SEEDS,
                  ps.FIFTEENTH_HELD_OUT_SEEDS, ps.SIXTEENTH_HELD_OUT_SEEDS, ps.SEVENTEENTH_HELD_OUT_SEEDS):
        assert not set(spent) & set(ps.HELD_OUT_SEEDS)


@pytest.mark.parametrize("family", ps.FAMILIES)
def test_scenes_are_valid_with_the_true_part_count(family):
    for seed in (0, 1, 2):
        for placement in ps.PLACEMENTS:
            doc = ps.parts_scene(seed, family, 3, placement)
            sc = scene_from_dict(doc)   # the simulator accepts it
            parts = doc["object"]["parts"]
            (lo, hi), kinds = EXPECTED[family]
            assert doc["object"]["type"] == "union"
            assert lo <= len(parts) <= hi
            assert doc["suite"]["parts"] == len(parts) == len(sc.solid.parts())
            assert doc["suite"]["family"] == family
            assert {p["type"] for p in parts} <= kinds
            # grasp scale: largest dimension 8-30 cm (measured on the solid, in its own frame: the
            # parts' sizes, independent of the builder's bookkeeping)
            assert 0.08 - 1e-6 <= doc["suite"]["size_m"] <= 0.30 + 1e-6
            V, _ = sc.solid.mesh(48)
            span = float(pdist(V[ConvexHull(V).vertices]).max())   # the object's diameter, whatever its pose
            assert 0.99 * doc["suite"]["size_m"] <= span <= math.sqrt(3) * doc["suite"]["size_m"]
            # one connected object: every part overlaps another (points inside it inside another part)
            solids = [solid_from_dict(p) for p in parts]
            rng = np.random.default_rng(0)
            for i, s in enumerate(solids):
                Vi = s.mesh(24)[0]
                pts = Vi.min(0) + rng.random((40_000, 3)) * (Vi.max(0) - Vi.min(0))
                pts = pts[s.contains(pts)]
                others = [o for j, o in enumerate(solids) if j != i]
                assert any(o.contains(pts).any() for o in others), (family, seed, placement, i)


def test_same_seed_same_scene_and_seeds_differ():
    assert ps.parts_scene(7) == ps.parts_scene(7)
    assert ps.parts_scene(7, views=5, placement="air") == ps.parts_scene(7, views=5, placement="air")
    assert ps.parts_scene(7)["object"] != ps.parts_scene(15)["object"]   # same family (7 % 8), new object
    assert ps.parts_scene(7)["suite"]["family"] == ps.parts_scene(15)["suite"]["family"]


def test_one_seed_is_one_object_whatever_the_views_and_placement():
    def local_sizes(doc):
        return [{k: v for k, v in p.items() if k != "pose"} for p in doc["object"]["parts"]]

    base = ps.parts_scene(4, "drill", 3, "table")
    for views, placement in ((5, "table"), (3, "air"), (5, "air")):
        other = ps.parts_scene(4, "drill", views, placement)
        assert local_sizes(other) == local_sizes(base)
        assert len(other["views"]) == views


def test_default_family_cycles_with_the_seed():
    assert [ps.parts_scene(s)["suite"]["family"] for s in range(8)] == list(ps.FAMILIES)


@pytest.mark.parametrize("family", ps.FAMILIES)
def test_on_the_table_the_object_rests_on_z0(family):
    for seed in (0, 1, 2, 3):
        doc = ps.parts_scene(seed, family, 3, "table")
        V, _ = scene_from_dict(doc).solid.mesh(96)
        assert abs(V[:, 2].min()) < 1e-3 * doc["suite"]["size_m"]
        assert doc["support_plane"] == [0.0, 0.0, 1.0, 0.0]
        assert doc["suite"]["rest_pose"] in ps.REST_POSES[family]
        air = ps.parts_scene(seed, family, 3, "air")
        assert "support_plane" not in air and air["suite"]["rest_pose"] is None


def test_rest_poses_are_stable_low_centre():
    """Resting, the object's centroid sits over its footprint on the table (it does not tip over):
    the centroid's ground point lies inside the convex hull of the points within 1 mm of z = 0."""
    from scipy.spatial import Delaunay

    for family in ps.FAMILIES:
        for seed in range(3):
            doc = ps.parts_scene(seed, family, 3, "table")
            solid = scene_from_dict(doc).solid
            V, _ = solid.mesh(96)
            foot = V[V[:, 2] < 1e-3][:, :2]
            pts = V.min(0) + np.random.default_rng(1).random((200_000, 3)) * (V.max(0) - V.min(0))
            c = pts[solid.contains(pts)].mean(axis=0)[:2]   # the centroid (Monte Carlo)
            if len(foot) >= 3 and np.linalg.matrix_rank(foot - foot.mean(0)) == 2:
                inside = Delaunay(foot).find_simplex(c[None]) >= 0
            else:   # a line of contact (a cylinder on its side): the centroid above that line
                d = foot - foot.mean(0)
                axis = np.linalg.svd(d)[2][0]
                off = (c - foot.mean(0)) - axis * ((c - foot.mean(0)) @ axis)
                inside = np.linalg.norm(off) < 0.02 * doc["suite"]["size_m"]
            assert inside, (family, seed, doc["suite"]["rest_pose"])


@pytest.mark.parametrize("views", ps.VIEW_COUNTS)
@pytest.mark.parametrize("placement", ps.PLACEMENTS)
def test_every_family_renders_inside_every_view(views, placement):
    for family in ps.FAMILIES:
        doc = small(ps.parts_scene(11, family, views, placement))
        sc = scene_from_dict(doc)
        for name, T in sc.poses:
            m = render_silhouette(sc.solid, sc.camera, T, resolution=48)
            assert m.sum() > 100, (family, name)
            assert not (m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any()), (family, name)


def test_views_are_the_stated_geometry():
    for views in ps.VIEW_COUNTS:
        doc = ps.parts_scene(5, "stool", views, "air")
        assert doc["camera"]["width"] == 1280 and doc["camera"]["height"] == 960 and len(doc["camera"]["dist"]) == 5
        size = doc["suite"]["size_m"]
        for v in doc["views"]:
            assert 2.6 * size - 1e-9 <= v["distance"] <= 3.6 * size * 1.6
            if views == 3:
                assert abs(v["elevation_deg"] - 35.26) <= 6.01
            else:
                assert 20 <= v["elevation_deg"] <= 60
        az = np.sort(np.mod([v["azimuth_deg"] for v in doc["views"]], 360))
        gaps = np.diff(np.concatenate([az, az[:1] + 360]))
        assert gaps.min() >= 360 / views - 12.01


def test_ideal_capture_is_exact():
    cap = ps.ideal_capture(2, "hammer", 3, "air", doc=small(ps.parts_scene(2, "hammer", 3, "air")))
    assert cap.condition == "ideal" and cap.images is None and cap.support_plane is None
    for v, t, m, (_, T) in zip(cap.views.views, cap.true_views.views, cap.masks, cap.scene.poses):
        np.testing.assert_array_equal(v.world_from_camera, T)
        np.testing.assert_array_equal(m, render_silhouette(cap.scene.solid, v.camera, T))


@pytest.mark.slow
def test_realistic_capture_has_the_stated_pose_error_and_auto_silhouettes():
    doc = small(ps.parts_scene(3, "drill", 3, "table"), 480, 360)
    cap = ps.realistic_parts_capture(3, doc=doc)
    assert cap.condition == "realistic" and cap.support_plane == (0.0, 0.0, 1.0, 0.0)
    centre = cap.scene.solid.centre
    for told, true in zip(cap.views.views, cap.true_views.views):
        A, B = told.world_from_camera, true.world_from_camera
        ang = math.degrees(math.acos(np.clip((np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2, -1, 1)))
        assert ang == pytest.approx(rs.POSE_ERROR_DEG, abs=1e-6)
        moved = np.linalg.norm(A[:3, 3] - B[:3, 3]) / np.linalg.norm(B[:3, 3] - centre)
        assert moved == pytest.approx(rs.POSE_ERROR_FRACTION, rel=1e-6)
    assert len(cap.images) == 3 and cap.images[0].shape == (360, 480, 3)
    for m, e in zip(cap.masks, cap.exact_masks):   # segment auto's silhouettes, not the renderer's
        assert m.shape == e.shape and not np.array_equal(m, e)
        assert (m & e).sum() / (m | e).sum() > 0.8


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="placement"):
        ps.parts_scene(0, placement="shelf")
    with pytest.raises(ValueError, match="family"):
        ps.parts_scene(0, family="teapot")
    with pytest.raises(ValueError, match="condition"):
        ps.parts_capture(0, condition="dark")
