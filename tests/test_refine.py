import cv2
import numpy as np
import pytest
from simulated import capture

from stages.evaluate import evaluate_params
from stages.fit import local_rotation
from stages.geometry import superquadric as sq
from stages.geometry.poses import zyz_to_matrix
from stages.refine import (
    OutlineResiduals,
    Projector,
    RefineOptions,
    crack_points,
    directions,
    nearest_directions,
    outline_polygon,
    prepare_view,
    refine,
    support_with_grad,
    union_line_distances,
    view_agreement,
)
from stages.sim.scene_suite import hardware_like, thesis_table1


def numeric_jacobian(f, x, eps=1e-6):
    cols = []
    for k in range(len(x)):
        d = np.zeros_like(x)
        d[k] = eps
        cols.append((f(x + d) - f(x - d)) / (2 * eps))
    return np.column_stack(cols)


@pytest.mark.parametrize("e", [(1.0, 1.0), (0.5, 0.7), (0.05, 1.2), (1.8, 0.2)])
def test_support_function_derivatives(e):
    rng = np.random.default_rng(0)
    m = rng.normal(size=(30, 3))
    a = np.array([1.0, 0.6, 0.8])
    e = np.array(e)
    h, X, da, de = support_with_grad(m, a, e)
    assert np.allclose(numeric_jacobian(lambda v: support_with_grad(v.reshape(-1, 3), a, e)[0], m.ravel())
                       .reshape(30, 30, 3)[np.arange(30), np.arange(30)], X, atol=1e-6)
    assert np.allclose(numeric_jacobian(lambda v: support_with_grad(m, v, e)[0], a), da, atol=1e-6)
    assert np.allclose(numeric_jacobian(lambda v: support_with_grad(m, a, v)[0], e), de, atol=1e-6)


def _views(doc):
    sc, vs, masks = capture(doc)
    return sc, vs, masks, [prepare_view(m, v.camera, v.world_from_camera, v.name) for m, v in zip(masks, vs.views)]


def test_image_support_jacobian_matches_finite_differences():
    sc, vs, masks, views = _views(hardware_like(4, "superquadric"))
    x = sc.solid.equivalent_superquadric()
    P = Projector(views, x[8:11], 50.0)
    R0 = sq.rotation(x)
    th = np.concatenate([x[0:3] / 50 * 1.03, [0.6, 0.8], [0.01, -0.02, 0.03], [0.01, 0.02, -0.01]])
    vi = np.repeat(np.arange(3), 16)
    u = np.tile(directions(16), (3, 1))

    def h_of(t):
        R, _ = local_rotation(R0, t[5:8])
        return P.support(vi, u, t, R)[0]

    R, dR = local_rotation(R0, th[5:8])
    _, _, J = P.support(vi, u, th, R, dR)
    num = numeric_jacobian(h_of, th)
    assert np.abs(J - num).max() < 1e-6 * np.abs(num).max()


def test_outline_residual_jacobian_matches_finite_differences():
    sc, vs, masks, views = _views(hardware_like(5, "cylinder"))
    x = sc.solid.equivalent_superquadric()
    x[3] = 0.2
    model = OutlineResiduals(Projector(views, x[8:11], 40.0), views, 96)
    R0 = sq.rotation(x)
    th = np.concatenate([x[0:3] / 40 * 0.98, [0.2, 1.0], [0.02, 0.01, -0.01], [0.01, -0.01, 0.02]])
    r, J = model(th, R0, jac=True)
    model.reset()
    num = numeric_jacobian(lambda t: (model.reset(), model(t, R0))[1], th, eps=1e-7)
    ok = np.abs(r) < 50  # points whose nearest outline edge does not switch under the step
    assert np.median(np.abs(J[ok] - num[ok])) < 1e-3 * np.abs(num).max()


def test_nearest_directions_give_signed_distances_to_a_polygon():
    square = np.array([[1.0, -1.0], [1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0]])  # counter-clockwise in x-y
    u_poly = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], float)
    pts = np.array([[2.0, 0.0], [0.5, 0.2], [2.0, 2.0], [0.0, -0.9]])
    u, q, _ = nearest_directions(pts, square, u_poly)
    # signed distance = <u, p> - h(u) with the polygon's support h
    h = (u @ square.T).max(axis=1)
    sd = np.einsum("ij,ij->i", u, pts) - h
    assert np.allclose(sd, [1.0, -0.5, np.sqrt(2), -0.1])


def _segments_nearest(pts, poly):
    """Brute force: each point's nearest point on any edge segment of the closed polygon."""
    a, e = poly, np.roll(poly, -1, axis=0) - poly
    t = np.clip(np.einsum("pkj,kj->pk", pts[:, None] - a[None], e) / np.maximum(np.einsum("kj,kj->k", e, e), 1e-300), 0, 1)
    q = a[None] + t[..., None] * e[None]
    d = np.linalg.norm(pts[:, None] - q, axis=2)
    return q[np.arange(len(pts)), d.argmin(axis=1)]


def test_nearest_directions_find_the_nearest_edge_of_any_convex_outline():
    """The search starts at the edge whose line lies farthest from the point (exact for convex
    outlines): the same nearest points as every point against every edge, inside and out, also with
    several outlines at once (``group``)."""
    rng = np.random.default_rng(3)
    u_poly = directions(48)
    s = np.linspace(0, 2 * np.pi, 3000, endpoint=False)
    polys, pts, group = [], [], []
    for g in range(12):
        ax, ay, eps, ang = *rng.uniform(0.02, 3, 2), rng.uniform(0.05, 1.9), rng.uniform(0, np.pi)
        c, sn = np.cos(s), np.sin(s)
        B = np.column_stack([ax * np.sign(c) * np.abs(c) ** eps, ay * np.sign(sn) * np.abs(sn) ** eps])
        B = B @ np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]]).T + rng.normal(0, 1, 2)
        poly = B[np.argmax(B @ u_poly.T, axis=0)]          # a superellipse's touching points: convex
        p = B.mean(axis=0) + rng.normal(0, 1, (400, 2)) * rng.uniform(0.05, 4)
        _, q, _ = nearest_directions(p, poly, u_poly)
        assert np.abs(np.linalg.norm(p - q, axis=1) - np.linalg.norm(p - _segments_nearest(p, poly), axis=1)).max() < 1e-12
        polys.append(poly), pts.append(p), group.append(np.full(len(p), g))
    P, G = np.concatenate(pts), np.concatenate(group)
    order = rng.permutation(len(P))                        # the outlines' points interleaved
    u, q, _ = nearest_directions(P[order], np.stack(polys), u_poly, group=G[order])
    back = np.empty_like(q)
    back[order] = q
    for g, (poly, p) in enumerate(zip(polys, pts)):
        assert np.allclose(back[G == g], nearest_directions(p, poly, u_poly)[1], rtol=0, atol=1e-14)
    # the union's cheaper comparison of parts: the largest of a point's distances to an outline's edge lines, the
    # exact signed distance inside and within 1 % of it outside (beside a vertex); the 12 outlines as 3 parts seen
    # in 4 views, each view's points (those made about its 3 outlines) measured against all 3 of its outlines
    K, V = 3, 4
    view_pts = [np.concatenate([pts[j * V + i] for j in range(K)]) for i in range(V)]
    ends = np.cumsum([0] + [len(p) for p in view_pts])
    rows = [slice(a, b) for a, b in zip(ends[:-1], ends[1:])]
    P = np.concatenate(view_pts)
    d_line, edge = union_line_distances(P, rows, np.stack(polys).reshape(K, V, -1, 2), u_poly)
    assert d_line.shape == edge.shape == (K, len(P))
    n_in = n_out = 0
    for j in range(K):
        for i in range(V):
            poly, p = polys[j * V + i], P[rows[i]]
            inside = np.array([cv2.pointPolygonTest(poly.astype(np.float32)[:, None], tuple(map(float, q)), False) > 0
                               for q in p])
            exact = np.linalg.norm(p - _segments_nearest(p, poly), axis=1)
            exact = np.where(inside, -exact, exact)
            d = d_line[j, rows[i]]
            assert np.abs(d - exact)[inside].max(initial=0.0) < 1e-12
            assert np.all(d[~inside] <= exact[~inside] + 1e-12) and np.all(d[~inside] >= 0.99 * exact[~inside])
            n_in, n_out = n_in + inside.sum(), n_out + (~inside).sum()
            # the edge it returns is the hint that finds the nearest point the search over every edge finds
            hinted = nearest_directions(p, poly, u_poly, hint=edge[j, rows[i]], window=2)
            assert all(np.array_equal(a, b) for a, b in zip(hinted, nearest_directions(p, poly, u_poly)))
    assert n_in > 500 and n_out > 5000


def test_the_support_of_several_superquadrics_at_once_is_each_ones():
    """Projector.support with one superquadric per row (the union's refinement) gives, row by row,
    what each superquadric's own call gives: values, touching points and Jacobian."""
    sc, vs, masks, views = _views(hardware_like(4, "superquadric"))
    x = sc.solid.equivalent_superquadric()
    P = Projector(views, x[8:11], 50.0)
    R0 = sq.rotation(x)
    ths = [np.concatenate([x[0:3] / 50 * f, e, w, c]) for f, e, w, c in
           ((1.03, [0.6, 0.8], [0.01, -0.02, 0.03], [0.01, 0.02, -0.01]),
            (0.5, [0.1, 1.4], [0.3, 0.2, -0.1], [-0.2, 0.1, 0.05]))]
    vi = np.repeat(np.arange(3), 16)
    u = np.tile(directions(16), (3, 1))
    one = [P.support(vi, u, th, *local_rotation(R0, th[5:8])) for th in ths]
    rots = [local_rotation(R0, th[5:8]) for th in ths]
    k = np.repeat([0, 1], len(vi))
    R = np.stack([r for r, _ in rots])[k]
    dR = np.stack([np.stack(d) for _, d in rots])[k]
    h, touch, J = P.support(np.tile(vi, 2), np.tile(u, (2, 1)), np.stack(ths)[k], R, dR)
    assert np.allclose(h, np.concatenate([o[0] for o in one]), rtol=1e-12, atol=1e-14)
    assert np.allclose(touch, np.concatenate([o[1] for o in one]), rtol=1e-12, atol=1e-14)
    assert np.allclose(J, np.concatenate([o[2] for o in one]), rtol=1e-10, atol=1e-12)


def test_crack_points_are_unbiased_for_straight_edges():
    H, W = 200, 300
    yy, xx = np.mgrid[0:H, 0:W]
    n = np.array([np.cos(0.3), np.sin(0.3)])
    mask = (xx - 150) * n[0] + (yy - 100) * n[1] <= 20.37
    pts, border = crack_points(mask)
    inner = pts[~border]
    d = (inner[:, 0] - 150) * n[0] + (inner[:, 1] - 100) * n[1] - 20.37
    assert abs(d.mean()) < 0.02 and np.abs(d).max() <= 0.5 + 1e-9


def test_truth_outline_lies_on_the_silhouette():
    sc, vs, masks, views = _views(hardware_like(6, "superquadric"))
    x = sc.solid.equivalent_superquadric()
    for v, m in zip(vs.views, masks):
        assert view_agreement(x, m, v.camera, v.world_from_camera) > 0.995
        poly = outline_polygon(x, v.camera, v.world_from_camera)
        import cv2

        dist = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, 5) + cv2.distanceTransform(m.astype(np.uint8), cv2.DIST_L2, 5)
        ij = np.clip(np.round(poly).astype(int), 0, [m.shape[1] - 1, m.shape[0] - 1])
        assert np.median(dist[ij[:, 1], ij[:, 0]]) < 1.5


@pytest.mark.parametrize("kind", ["superquadric", "box", "cylinder"])
def test_refine_recovers_the_truth_from_a_perturbed_start(kind):
    sc, vs, masks, views = _views(hardware_like(7, kind))
    x = sc.solid.equivalent_superquadric()
    x[3:5] = np.clip(x[3:5], 0.3, 1.5)
    start = x.copy()
    start[0:3] *= [1.15, 0.9, 1.1]
    start[8:11] += 0.05 * x[0:3].max()
    R = sq.rotation(x) @ zyz_to_matrix(0.08, 0.1, -0.05)
    start = sq.from_pose(start[0:3], start[3:5], R, start[8:11])
    xr, info = refine(start, views)
    ev = evaluate_params(xr, sc.solid, 500_000)
    assert ev["iou"] > 0.98, (kind, ev["iou"], info)
    assert info.residual_px.rms_after < 0.5


def test_a_cut_off_view_does_not_shrink_the_result():
    doc = thesis_table1("prism")
    doc["views"][0]["distance"] = 2.2  # the top leaves the frame in this view
    sc, vs, masks, views = _views(doc)
    assert masks[0][0].any() or masks[0][-1].any()
    x = sc.solid.equivalent_superquadric()
    x[3:5] = 0.3
    xr, info = refine(x, views)
    assert evaluate_params(xr, sc.solid, 500_000)["iou"] > 0.97


def test_options_are_recorded():
    sc, vs, masks, views = _views(thesis_table1("sphere"))
    xr, info = refine(np.array([1.1, 0.9, 1.0, 0.8, 1.2, 0.1, 0.2, 0.3, 0.05, 0.0, -0.05]), views, RefineOptions(max_evals=30))
    assert info.options.max_evals == 30 and info.evaluations > 0
    assert set(info.per_view_rms_px) == {"view_00", "view_01", "view_02"}


REFINE_RECORD_KEYS = [   # superquadric.json's fit.refine, as it has always been written
    "method", "residual_px", "per_view_rms_px", "start", "starts_refined", "polished", "searched_twice", "solver",
    "start_costs", "evaluations", "status", "message", "boundary_points", "view_coverage", "shallow_prior",
    "support_plane", "camera_prior", "camera_prior_source", "camera_corrections", "camera_corrections_deg", "time_s",
    "options"]


def test_the_typed_record_holds_arrays_and_writes_the_files_record():
    import json

    sc, vs, masks, views = _views(thesis_table1("sphere"))
    xr, info = refine(np.array([1.1, 0.9, 1.0, 0.8, 1.2, 0.1, 0.2, 0.3, 0.05, 0.0, -0.05]), views,
                      RefineOptions(max_evals=30))
    T = info.world_from_camera(["view_00", "view_02"])
    assert isinstance(T, np.ndarray) and T.shape == (2, 4, 4) and np.allclose(T[:, 3], [0, 0, 0, 1])
    doc = json.loads(json.dumps(info.to_json()))      # plain JSON: no arrays left in it
    assert list(doc) == REFINE_RECORD_KEYS
    assert list(doc["residual_px"]) == ["rms_before", "rms_after", "median_abs_after", "max_abs_after",
                                        "systematic_after"]
    c = doc["camera_corrections"]["view_02"]
    assert list(c) == ["rotation_vector_deg", "angle_deg", "shift", "shift_length", "world_from_camera"]
    assert np.array_equal(np.array(c["world_from_camera"]), T[1])
    w = np.radians(c["rotation_vector_deg"])
    assert c["angle_deg"] == pytest.approx(np.degrees(np.linalg.norm(w)))
    assert doc["camera_corrections_deg"]["view_02"] == c["angle_deg"] == info.camera_corrections["view_02"].angle_deg
    assert doc["camera_prior"]["view_00"] == {"rotation_deg": pytest.approx(0.2), "shift": info.camera_prior["view_00"].shift}
    assert doc["residual_px"]["rms_after"] == info.residual_px.rms_after and doc["options"]["max_evals"] == 30


# --- camera corrections, their prior, the support plane, noisy masks -------------------------------

def _rigid_error(vs, centre, seed, deg=0.3, fraction=0.003):
    from stages.formats.viewset import View, ViewSet
    from stages.sim.realistic_suite import pose_error

    rng = np.random.default_rng(seed)
    return ViewSet([View(v.name, v.camera, pose_error(v.world_from_camera, rng, centre, deg, fraction)) for v in vs.views],
                   vs.units)


def _angle_deg(A, B):
    c = (np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


def test_camera_corrections_are_estimated_with_the_shape_and_reported_per_view():
    from stages.reconstruct import ReconstructOptions, reconstruct_viewset

    sc, vs, masks = capture(hardware_like(14, "ellipsoid"))
    told = _rigid_error(vs, sc.solid.centre, 14)
    r = reconstruct_viewset(told, ReconstructOptions(), masks=masks)
    info = r.refine_info
    assert set(info.camera_corrections) == {v.name for v in vs.views}
    assert info.camera_prior_source.startswith("default") and info.camera_prior["view_00"].rotation_deg == pytest.approx(0.2)
    # the superquadric explains every silhouette from the corrected cameras, and not from the told ones
    from stages.confidence import view_overlap

    fixed = list(info.world_from_camera([v.name for v in vs.views]))
    told_iou = [view_overlap(r.params, m, v.camera, v.world_from_camera)[0] for v, m in zip(told.views, masks)]
    fixed_iou = [view_overlap(r.params, m, v.camera, T)[0] for v, m, T in zip(told.views, masks, fixed)]
    print(f"\nview IoU from the told poses {np.round(told_iou, 4)}, from the corrected ones {np.round(fixed_iou, 4)}")
    assert min(fixed_iou) > 0.99 > min(told_iou)
    assert max(c.angle_deg for c in info.camera_corrections.values()) > 0.1
    shape = evaluate_params(np.concatenate([r.params[:8], sc.solid.centre]), sc.solid, 500_000)
    assert shape["iou"] >= 0.985


def test_the_pose_prior_comes_from_the_option_or_the_capture_calibration(tmp_path):
    from stages.formats.fileformats import write_json, write_mask
    from stages.formats.viewset import read_views, write_views
    from stages.reconstruct import ReconstructOptions, reconstruct_viewset

    sc, vs, masks = capture(hardware_like(15, "box"))
    for v, m in zip(vs.views, masks):
        v.silhouette = tmp_path / f"{v.name}.png"
        write_mask(v.silhouette, m)
    cam = vs.views[0].camera
    (tmp_path / "calibration").mkdir()
    write_json(tmp_path / "calibration" / "camera.json", {"format": "shapesil.camera/1", **cam.to_dict(), "rms": 0.5})
    write_json(tmp_path / "calibration" / "handeye.json", {
        "format": "shapesil.handeye/1", "units": "mm", "flange_from_camera": np.eye(4).tolist(),
        "residuals": {"spread": {"rotation_rms_deg": 0.35, "translation_rms_mm": 1.5}}})
    vs.extra["capture"] = {"calibration": {"camera": "calibration/camera.json", "handeye": "calibration/handeye.json"}}
    write_views(tmp_path / "views.json", vs)
    r = reconstruct_viewset(read_views(tmp_path), ReconstructOptions(), masks=masks)
    prior = r.refine_info.camera_prior["view_00"]
    assert r.refine_info.camera_prior_source.startswith("calibration")
    assert prior.rotation_deg == pytest.approx(np.hypot(0.35, np.degrees(0.5 / cam.focal)), rel=1e-6)
    assert prior.shift == pytest.approx(1.5)                      # the spread, in the capture's mm
    assert r.carve_info.tolerance_px == pytest.approx(np.hypot(np.radians(0.35) * cam.focal, 0.5), rel=1e-6)
    opt = ReconstructOptions()
    opt.refine = RefineOptions(pose_sigma=(0.5, 0.01))
    r = reconstruct_viewset(read_views(tmp_path), opt, masks=masks)
    assert r.refine_info.camera_prior_source == "--pose-sigma"
    assert r.refine_info.camera_prior["view_00"].rotation_deg == pytest.approx(0.5)
    opt.refine = RefineOptions(poses=False)
    r = reconstruct_viewset(read_views(tmp_path), opt, masks=masks)
    assert r.refine_info.camera_prior is None
    assert all(c.angle_deg == 0 for c in r.refine_info.camera_corrections.values())


def test_the_superquadric_rests_on_the_support_plane():
    from stages.reconstruct import ReconstructOptions, reconstruct_viewset
    from stages.refine import plane_gap
    from stages.sim.scene_suite import centred_orthogonal

    box = {"type": "box", "size": [0.06, 0.045, 0.09], "pose": {"position": [0.6, 0.1, 0.045], "euler_zyz_deg": [30, 0, 0]}}
    sc, vs, masks = capture(centred_orthogonal(box, 0.4))
    plane = np.array([0.0, 0.0, 1.0, 0.0])
    results = []
    for opt in (ReconstructOptions(support_plane=(0.0, 0.0, 1.0, 0.0)),
                ReconstructOptions(support_plane=(0.0, 0.0, 1.0, 0.0), do_refine=False)):
        r = reconstruct_viewset(vs, opt, masks=masks)
        results.append(r)
        for x in (r.params, r.thesis_params):
            R = sq.rotation(x)
            th = np.concatenate([x[0:3], x[3:5], np.zeros(3), x[8:11]])
            gap, _ = plane_gap(th, R, (np.zeros((3, 3)),) * 3, plane)
            assert abs(gap) < 1e-5                         # touches: its lowest point on the table (to 10 um)
        V, _ = sq.mesh(r.params, 64)
        assert V[:, 2].min() > -1e-4                       # and does not cross it
    assert evaluate_params(results[0].params, sc.solid, 500_000)["iou"] > 0.98
    # the upright starts: box-like and round at each of --headings turns, after the fit and its two
    # axis permutations; every start is probed on a plane
    info = results[0].refine_info
    assert info.start_costs and len(info.start_costs) == 3 + 2 * RefineOptions().headings
    fewer = refine(results[0].thesis_params, [prepare_view(m, v.camera, v.world_from_camera, v.name)
                                              for m, v in zip(masks, vs.views)],
                   RefineOptions(headings=2), plane=plane)[1]
    assert len(fewer.start_costs) == 3 + 2 * 2


def test_noisy_masks_do_not_make_the_refinement_retry():
    from stages.sim.scene_suite import corrupt_silhouette

    retried = 0
    for seed in range(3):
        sc, vs, masks, _ = _views(hardware_like(31 + seed, ("box", "cylinder", "superquadric")[seed]))
        rng = np.random.default_rng(seed)
        noisy = [corrupt_silhouette(m, rng, noise_px=2.0, blobs=3, hole_px=4) for m in masks]
        views = [prepare_view(m, v.camera, v.world_from_camera, v.name) for m, v in zip(noisy, vs.views)]
        from stages.carve import carve_viewset
        from stages.fit import fit_points

        x0, _ = fit_points(carve_viewset(vs, masks=noisy)[0])
        x, info = refine(x0, views)
        retried += len(info.starts_refined) > 1
        assert info.residual_px.rms_after < 1.5 and info.residual_px.systematic_after < 0.5
    assert retried == 0


def test_a_box_seen_by_disagreeing_cameras_is_polished_back_to_its_size():
    """Realistic box (tuning seed 8), cameras off by 0.2 deg / 0.2 %: with the 1 px robust scale alone it came
    out 2 % too big (shape IoU 0.973); the polish at 2 px brought it to 0.980. Since session 27's outline step
    of segment auto (a side's nearest colour: its silhouettes hold 108-186 background pixels, not 186-379) it
    is 0.985 either way: the polish runs and keeps it there. A silhouette a quarter short (one bad view) keeps
    the narrow scale: the polish would let it pull."""
    from dataclasses import replace as dc_replace

    from stages.reconstruct import ReconstructOptions, reconstruct_viewset
    from stages.segment import cameras_of, segment_images
    from stages.sim.realistic_suite import accuracy_row, confidence_case, realistic_capture

    cap = realistic_capture(8)
    masks, _ = segment_images(cap.images, "auto", cameras=cameras_of(cap.views))
    on = reconstruct_viewset(cap.views, ReconstructOptions(), masks=masks)
    o = ReconstructOptions()
    off = reconstruct_viewset(cap.views, dc_replace(o, refine=dc_replace(o.refine, polish_scale=0.0)), masks=masks)
    assert on.refine_info.polished and not off.refine_info.polished
    shape_on = accuracy_row(on.params, cap.scene.solid, 500_000)["shape_iou"]
    shape_off = accuracy_row(off.params, cap.scene.solid, 500_000)["shape_iou"]
    assert shape_on >= 0.983 and shape_on - shape_off >= -0.002      # 0.9848 and 0.9854 measured
    cap, masks = confidence_case("one bad view", 0)       # a quarter of one silhouette lost
    bad = reconstruct_viewset(cap.views, ReconstructOptions(), masks=masks)
    assert not bad.refine_info.polished


def test_a_box_under_pose_error_reaches_its_sharp_corners_by_the_bounded_search():
    """Realistic box (seed 1228 of the diagnosis set), cameras off by 0.2 deg / 0.2 %: the default solver
    stopped at rounded corners (exponents 0.06 / 0.08) and a box 4 % too big (shape IoU 0.958); the second
    search with the bounded solver lands the exponents on their bound (shape IoU 0.992). With the exact poses
    no camera needs turning and the second search is not run."""
    from dataclasses import replace as dc_replace

    from stages.reconstruct import ReconstructOptions, reconstruct_viewset
    from stages.segment import cameras_of, segment_images
    from stages.sim.realistic_suite import accuracy_row, realistic_capture

    cap = realistic_capture(1228)
    masks, _ = segment_images(cap.images, "auto", cameras=cameras_of(cap.views))
    o = ReconstructOptions()
    on = reconstruct_viewset(cap.views, o, masks=masks)
    off = reconstruct_viewset(cap.views, dc_replace(o, refine=dc_replace(o.refine, bounded_search=False)), masks=masks)
    assert on.refine_info.searched_twice and on.refine_info.solver == "dogbox"
    assert not off.refine_info.searched_twice and off.refine_info.solver == "trf"
    shape_on = accuracy_row(on.params, cap.scene.solid, 500_000)["shape_iou"]
    shape_off = accuracy_row(off.params, cap.scene.solid, 500_000)["shape_iou"]
    assert shape_on >= 0.99 and shape_off <= 0.965
    assert max(on.params[3:5]) < 0.02
    exact = reconstruct_viewset(cap.true_views, o, masks=cap.exact_masks)
    assert not exact.refine_info.searched_twice


def test_support_of_a_superquadric_reaching_behind_the_camera_is_nan_not_huge():
    """Issue 19: a wild start (a needle 35 m long from a diverged thesis fit) reached behind a
    camera; Newton's step for its image support then divided by a slope clamped to -1e-12 and threw
    h to ~1e143 and the Jacobian to ~1e155, which overflowed to NaN inside least_squares. Such a
    row has no support: NaN, which the residuals clip (and zero its Jacobian row)."""
    from types import SimpleNamespace

    from stages.refine import SupportResiduals

    view = SimpleNamespace(camera_from_world=np.eye(4), focal=500.0)  # at the origin, looking along +z
    P = Projector([view], np.zeros(3), 1.0)
    u = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    R, dR = local_rotation(np.eye(3), np.zeros(3))
    in_front = np.array([0.1, 0.1, 0.5, 1.0, 1.0, 0, 0, 0, 0, 0, 1.0])   # an ellipsoid, z from 0.5 to 1.5
    with np.errstate(all="ignore"):
        h, _, J = P.support(np.zeros(3, int), u, in_front, R, dR)
        # independent oracle for the ellipsoid in front: tangent plane x = h z through the camera,
        # h = a1 / sqrt(z0^2 - a3^2) for an ellipsoid centred at (0, 0, z0)
        assert np.allclose(h, 0.1 / np.sqrt(1.0 - 0.25), rtol=1e-6)
        assert np.all(np.isfinite(J))
        behind = in_front.copy()
        behind[2] = 2.0                                                    # z from -1 to 3: crosses the camera
        h, _, J = P.support(np.zeros(3, int), u, behind, R, dR)
        assert not np.isfinite(h).any()
        probe = SupportResiduals(P, [SimpleNamespace(u=u, h=np.full(3, 0.1), one_sided=np.zeros(3, bool))])
        r, J = probe(behind, np.eye(3), jac=True)
    assert np.all(np.abs(r) == 1e6) and np.all(J == 0)


def test_given_silhouettes_are_retried_sooner_unless_the_options_say():
    seg, given = RefineOptions().for_silhouettes(False), RefineOptions().for_silhouettes(True)
    assert (seg.retry_px, seg.retry_tail_px, seg.retry_done_px) == (0.5, 2.0, 0.0)
    assert (given.retry_px, given.retry_tail_px, given.retry_done_px) == (0.2, 1.0, 0.1)
    mine = RefineOptions(retry_px=0.7, retry_done_px=0.0).for_silhouettes(True)
    assert (mine.retry_px, mine.retry_tail_px, mine.retry_done_px) == (0.7, 1.0, 0.0)


def test_plane_gaps_of_several_superquadrics_are_each_ones_plane_gap():
    """The union's table hinge asks for every part's gap at once: the same gaps and gradients as one at a time."""
    from stages.refine import plane_gap, plane_gaps

    rng = np.random.default_rng(5)
    plane = np.array([0.1, -0.2, 0.97, 0.03])
    plane[:3] /= np.linalg.norm(plane[:3])
    th = np.column_stack([rng.uniform(0.02, 0.2, (6, 3)), rng.uniform(0.05, 1.9, (6, 2)), rng.normal(0, 0.3, (6, 3)),
                          rng.normal(0, 0.1, (6, 3))])
    rots = [local_rotation(zyz_to_matrix(*rng.uniform(-np.pi, np.pi, 3)), t[5:8]) for t in th]
    R = np.stack([r for r, _ in rots])
    dR = np.stack([np.stack(d) for _, d in rots])
    g, grad = plane_gaps(th, R, dR, plane)
    for j, (Rj, dRj) in enumerate(rots):
        gj, gradj = plane_gap(th[j], Rj, dRj, plane)
        assert abs(g[j] - gj) < 1e-15 and np.allclose(grad[j], gradj, rtol=0, atol=1e-14)
