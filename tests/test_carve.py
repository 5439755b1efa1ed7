
import json

import numpy as np
import pytest
from click.testing import CliRunner
from simulated import capture

from shapesil_cli.main import cli
from stages.carve import CarveOptions, carve_viewset, fibonacci_sphere
from stages.errors import ShapesilError
from stages.formats.fileformats import read_cloud
from stages.sim.scene_suite import hardware_like, thesis_table1
from stages.sim.simulate import scene_from_dict, simulate_capture


def inside_fraction(solid, pts, margin=0.01):
    """Fraction of points inside the object shrunk by ``margin`` (points on the surface don't count)."""
    c = solid.centre
    return solid.contains(c + (pts - c) * (1 + margin)).mean()


def test_the_carve_record_holds_arrays_and_writes_the_files_record():
    sc, vs, masks = capture(thesis_table1("cube"))
    pts, info = carve_viewset(vs, masks=masks, support_plane=np.array([0, 0, 1.0, 10.0]))
    assert isinstance(info.sphere_centre, np.ndarray) and info.sphere_centre.shape == (3,)
    assert isinstance(info.support_plane, np.ndarray)
    keys = ["sphere_centre", "sphere_radius", "sphere_growths", "view_radii", "unshrunk_points", "extreme_rays",
            "tolerance_px", "misses", "extremes", "silhouettes", "support_plane", "views", "border_views", "options"]
    doc = json.loads(json.dumps(info.to_json()))      # plain JSON: no arrays left in it
    assert list(doc) == keys + ["warnings", "units", "time_s"]
    assert doc["sphere_centre"] == info.sphere_centre.tolist() and doc["support_plane"] == [0, 0, 1.0, 10.0]
    assert list(info.to_json(warnings=False)) == keys + ["units", "time_s"]   # reconstruct reports them itself


def test_fibonacci_sphere_is_even():
    d = fibonacci_sphere(2000)
    assert np.allclose(np.linalg.norm(d, axis=1), 1)
    assert np.abs(d.mean(axis=0)).max() < 1e-3
    nn = np.sort(np.linalg.norm(d[:200, None] - d[None], axis=2), axis=1)[:, 1]
    assert nn.max() / nn.min() < 1.6


@pytest.mark.parametrize("name", ["prism", "cylinder", "cube", "sphere"])
def test_carved_points_lie_on_the_visual_hull_around_the_object(name):
    sc, vs, masks = capture(thesis_table1(name))
    pts, info = carve_viewset(vs, CarveOptions(tolerance_px=0), masks=masks)
    assert pts.shape == (2000, 3) and info.unshrunk_points == 0
    # the hull contains the object: carved points are outside it or on its surface ...
    assert inside_fraction(sc.solid, pts) < 0.005
    # ... the sphere encloses the object ...
    V, _ = sc.solid.mesh(64)
    centre, radius = info.sphere_centre, info.sphere_radius
    assert np.linalg.norm(V - centre, axis=1).max() < radius
    # ... and every point projects onto (or just inside) each silhouette's boundary in some view
    from stages.geometry.poses import apply, invert

    on_boundary = np.zeros(len(pts), bool)
    for v, m in zip(vs.views, masks):
        import cv2

        uv = np.round(v.camera.project(apply(invert(v.world_from_camera), pts))).astype(int)
        near = cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        inside = near[np.clip(uv[:, 1], 0, m.shape[0] - 1), np.clip(uv[:, 0], 0, m.shape[1] - 1)]
        assert inside.mean() > 0.995  # carved points project inside every silhouette (within a pixel)
        edge = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((5, 5), np.uint8)) > 0
        on_boundary |= edge[np.clip(uv[:, 1], 0, m.shape[0] - 1), np.clip(uv[:, 0], 0, m.shape[1] - 1)]
    assert on_boundary.mean() > 0.97


def test_lens_distortion_and_mm_units_are_handled():
    doc = hardware_like(3, "box", views=3, distortion=True)
    sc, vs, masks = capture(doc)
    pts, info = carve_viewset(vs, masks=masks)
    assert inside_fraction(sc.solid, pts) < 0.005
    V, _ = sc.solid.mesh(16)
    # the cloud hugs the object: its bounding box exceeds the object's by a fraction of its size
    over = np.maximum(pts.max(0) - V.max(0), V.min(0) - pts.min(0))
    size = (V.max(0) - V.min(0)).max()
    assert np.all(over > -0.03 * size) and np.all(over < 0.35 * size)  # 2000 points miss the very corners


def test_more_views_only_ever_carve_tighter():
    doc = hardware_like(5, "cylinder", views=5)
    sc, vs, masks = capture(doc)
    p5, i5 = carve_viewset(vs, masks=masks)
    from stages.formats.viewset import ViewSet

    sub = ViewSet(vs.views[:3], vs.units)
    p3, i3 = carve_viewset(sub, masks=masks[:3])
    # same sphere directions; with two more views every point ends nearer the centre or where it was
    c3, c5 = i3.sphere_centre, i5.sphere_centre
    d3, d5 = np.linalg.norm(p3 - c3, axis=1), np.linalg.norm(p5 - c5, axis=1)
    assert d5.mean() < d3.mean()
    assert inside_fraction(sc.solid, p5) < 0.005


def test_border_view_does_not_cut_away_the_hidden_part():
    # a camera so close that the prism's top leaves the frame in one view
    doc = thesis_table1("prism")
    doc["views"][0]["distance"] = 2.2
    sc, vs, masks = capture(doc)
    assert masks[0][0].any() or masks[0][-1].any()  # really cut off
    pts, info = carve_viewset(vs, masks=masks)
    assert "view_00" in info.border_views
    assert inside_fraction(sc.solid, pts) < 0.005  # nothing of the object was carved away
    top = pts[:, 2].max()
    assert 1.25 <= top < 1.25 * 1.5  # the other views bound the hidden top
    assert info.unshrunk_points == 0
    V, _ = sc.solid.mesh(32)  # the bounding sphere still encloses the object
    assert np.linalg.norm(V - info.sphere_centre, axis=1).max() < info.sphere_radius


def test_empty_silhouette_is_an_error_naming_the_view():
    sc, vs, masks = capture(thesis_table1("cube"))
    masks[1] = np.zeros_like(masks[1])
    with pytest.raises(ShapesilError, match="view 'view_01': the silhouette is empty"):
        carve_viewset(vs, masks=masks)


def test_small_blobs_are_ignored():
    sc, vs, masks = capture(thesis_table1("cube"))
    ref, _ = carve_viewset(vs, masks=masks)
    noisy = [m.copy() for m in masks]
    noisy[0][10:13, 10:13] = True  # a speck far from the object
    pts, _ = carve_viewset(vs, masks=noisy)
    assert np.abs(pts - ref).max() < 1e-9


def test_carve_cli(tmp_path):
    from stages.sim.simulate import scene_from_dict, simulate_capture

    simulate_capture(scene_from_dict(thesis_table1("cube", camera={"width": 320, "height": 240, "fov_deg": 50})), tmp_path / "cap")
    out = tmp_path / "cloud.ply"
    r = CliRunner().invoke(cli, ["carve", str(tmp_path / "cap" / "views.json"), "-o", str(out), "--points", "500"])
    assert r.exit_code == 0, r.output
    assert r.stdout.strip() == str(out)
    pts, meta, _ = read_cloud(out)
    assert pts.shape == (500, 3) and meta["units"] == "m" and meta["carve"]["options"]["points"] == 500
    r = CliRunner().invoke(cli, ["carve", str(tmp_path / "cap"), "-o", str(out)])
    assert r.exit_code == 1 and "already exists" in r.output
    r = CliRunner().invoke(cli, ["carve", str(tmp_path / "cap"), "-o", str(out), "--points", "5"])
    assert r.exit_code == 2


# --- tolerance, disagreeing views, thin tips, the support plane, few views ------------------------

def _px_outside(pts, vs, masks):
    """Per view, the largest distance (px) of a carved point outside the silhouette."""
    import cv2

    from stages.geometry.poses import apply, invert

    out = []
    for v, m in zip(vs.views, masks):
        dist = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, 5)
        uv = np.round(v.camera.project(apply(invert(v.world_from_camera), pts))).astype(int)
        uv = np.clip(uv, 0, [m.shape[1] - 1, m.shape[0] - 1])
        out.append(float(dist[uv[:, 1], uv[:, 0]].max()))
    return out


def test_the_tolerance_grows_every_silhouette_by_that_many_pixels():
    sc, vs, masks = capture(thesis_table1("cube"))
    tight, _ = carve_viewset(vs, CarveOptions(tolerance_px=0), masks=masks)
    loose, info = carve_viewset(vs, CarveOptions(tolerance_px=3), masks=masks)
    assert info.tolerance_px == 3
    assert max(_px_outside(tight, vs, masks)) <= 1.5 and 3.0 <= max(_px_outside(loose, vs, masks)) <= 4.5
    c = info.sphere_centre
    assert np.linalg.norm(loose - c, axis=1).mean() > np.linalg.norm(tight - c, axis=1).mean()


def test_with_many_views_one_wrong_silhouette_does_not_cut_the_object():
    doc = hardware_like(7, "box", views=7, distortion=False)
    sc, vs, masks = capture(doc)
    bad = [m.copy() for m in masks]
    ys, xs = np.nonzero(bad[2])
    bad[2][ys[ys < np.percentile(ys, 40)], xs[ys < np.percentile(ys, 40)]] = False  # a shadowed part lost
    pts, info = carve_viewset(vs, masks=bad)
    assert info.misses == 1                                  # default: one per six views
    assert inside_fraction(sc.solid, pts) < 0.005               # nothing of the object carved away
    strict, _ = carve_viewset(vs, CarveOptions(misses=0), masks=bad)
    assert inside_fraction(sc.solid, strict) > 0.05             # the plain intersection cuts it


def test_rays_reach_a_thin_parts_tip():
    """A 60 mm box with a 2 mm spike 50 mm long: 2000 rays from the centre rarely hit the spike;
    rays sent around the hull's extremes find its tip."""
    spike = {"type": "union", "parts": [
        {"type": "box", "size": [0.06, 0.06, 0.06], "pose": {"position": [0, 0, 0]}},
        {"type": "cylinder", "radius": 0.002, "height": 0.05, "pose": {"position": [0, 0, 0.055]}}]}
    from stages.sim.scene_suite import centred_orthogonal

    sc, vs, masks = capture(centred_orthogonal(spike, 0.5, camera={"width": 1280, "height": 960, "fov_deg": 40}))
    with_tips, info = carve_viewset(vs, masks=masks)
    without, _ = carve_viewset(vs, CarveOptions(extremes=0), masks=masks)
    assert len(with_tips) == len(without) == 2000 and info.extreme_rays > 0
    tip = 0.08
    assert with_tips[:, 2].max() >= tip - 0.003      # within 3 mm of the tip (a few rays' spacing there)
    assert without[:, 2].max() < with_tips[:, 2].max()


def test_nothing_is_carved_below_the_support_plane(tmp_path):
    from stages.formats.viewset import read_views, write_views
    from stages.sim.scene_suite import centred_orthogonal

    box = {"type": "box", "size": [0.06, 0.045, 0.09], "pose": {"position": [0.6, 0.1, 0.045], "euler_zyz_deg": [30, 0, 0]}}
    sc, vs, masks = capture(centred_orthogonal(box, 0.4))
    free, _ = carve_viewset(vs, masks=masks)
    assert free[:, 2].min() < -0.005                 # the views' shadows reach below the table
    on, info = carve_viewset(vs, masks=masks, support_plane=np.array([0, 0, 1.0, 0]))
    assert on[:, 2].min() >= -1e-9 and info.to_json()["support_plane"] == [0, 0, 1.0, 0]
    assert inside_fraction(sc.solid, on) < 0.005
    # from views.json, and the command line's overrides it
    from stages.formats.fileformats import write_mask

    for v, m in zip(vs.views, masks):
        v.silhouette = tmp_path / f"{v.name}.png"
        write_mask(v.silhouette, m)
    vs.support_plane = np.array([0, 0, 1.0, 0])
    write_views(tmp_path / "views.json", vs)
    assert np.allclose(read_views(tmp_path).support_plane, [0, 0, 1, 0])
    r = CliRunner().invoke(cli, ["carve", str(tmp_path), "-o", str(tmp_path / "a.ply")])
    assert r.exit_code == 0, r.output
    assert read_cloud(tmp_path / "a.ply")[0][:, 2].min() >= -1e-6
    r = CliRunner().invoke(cli, ["carve", str(tmp_path), "-o", str(tmp_path / "b.ply"), "--support-plane", "0,0,1,-0.02"])
    assert r.exit_code == 0, r.output
    assert read_cloud(tmp_path / "b.ply")[0][:, 2].min() >= 0.02 - 1e-6
    r = CliRunner().invoke(cli, ["carve", str(tmp_path), "-o", str(tmp_path / "c.ply"), "--support-plane", "0,0,1,-0.5"])
    assert r.exit_code == 1 and "support plane passes above the object" in r.output


def test_a_silhouette_that_is_object_everywhere_is_named():
    sc, vs, masks = capture(thesis_table1("cube"))
    masks[2] = np.ones_like(masks[2])
    with pytest.raises(ShapesilError, match="view 'view_02': the silhouette is object everywhere"):
        carve_viewset(vs, masks=masks)


def test_close_narrow_views_give_a_bounded_hull_and_say_so():
    """Two views 20 deg apart, the camera near the object: the hull is open along the line of sight;
    the sphere stops short of the cameras and at the depth prior, never an error."""
    doc = hardware_like(51, "cylinder", views=3)
    v0 = doc["views"][0]
    doc["views"] = [dict(v0, distance=200.0), dict(v0, name="view_01", azimuth_deg=v0["azimuth_deg"] + 20, distance=200.0)]
    sc, vs, masks = capture(doc)
    pts, info = carve_viewset(vs, masks=masks)
    cams = np.array([v.world_from_camera[:3, 3] for v in vs.views])
    c = info.sphere_centre
    assert info.sphere_radius < np.linalg.norm(cams - c, axis=1).min()
    assert info.sphere_radius <= 3.0 * max(info.view_radii) + 1e-9
    assert any("leave the hull open" in w for w in info.warnings)
    assert inside_fraction(sc.solid, pts) < 0.01


def test_given_silhouettes_carve_tight_and_segmented_ones_with_tolerance(tmp_path):
    """Silhouettes a views.json gives (no segmentation wrote them) are carved as the thesis does: no
    tolerance, no misses, no extra rays; a segmented capture keeps the tolerant defaults."""
    cap = tmp_path / "cap"
    simulate_capture(scene_from_dict(thesis_table1("cube", camera={"width": 320, "height": 240, "fov_deg": 50})), cap)
    r = CliRunner().invoke(cli, ["carve", str(cap), "-o", str(tmp_path / "given.ply")])
    assert r.exit_code == 0, r.output
    _, meta = read_ply_meta(tmp_path / "given.ply")
    assert (meta["tolerance_px"], meta["misses"], meta["extremes"]) == (0.0, 0, 0)
    assert meta["silhouettes"] == "given: carved tight"
    doc = json.loads((cap / "views.json").read_text())
    doc["segment"] = {"method": "auto", "options": {}, "source": "views.json"}  # as segment writes it
    (cap / "views.json").write_text(json.dumps(doc))
    r = CliRunner().invoke(cli, ["carve", str(cap), "-o", str(tmp_path / "seg.ply")])
    assert r.exit_code == 0, r.output
    _, meta = read_ply_meta(tmp_path / "seg.ply")
    assert (meta["tolerance_px"], meta["extremes"]) == (1.0, 3)
    r = CliRunner().invoke(cli, ["carve", str(cap), "-o", str(tmp_path / "opt.ply"), "--tolerance-px", "0.5"])
    assert read_ply_meta(tmp_path / "opt.ply")[1]["tolerance_px"] == 0.5  # an option given wins


def read_ply_meta(path):
    from stages.formats.fileformats import read_cloud

    pts, meta, _ = read_cloud(path)
    return pts, meta["carve"]
