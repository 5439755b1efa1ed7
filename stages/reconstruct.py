"""Carve + fit + refine in one call, and the file-level ``fit`` stage.

``reconstruct_viewset`` runs the whole chain in memory on a ViewSet (segmenting
first when the views have images but no silhouettes); ``run_reconstruct`` writes
``cloud.ply`` and ``superquadric.json`` (and, when it segmented, the silhouettes and
a ``views.json`` pointing at them); both name the capture's truth when it has one
(``fit.truth``, views.json's ``truth``). ``run_fit`` is the ``shapesil fit`` stage: a
cloud, optionally refined against the views.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from stages.carve import (CarveInfo, CarveOptions, StepProgress, carve_outlines, choose_object, cloud_comment, log_carve,
                          prepare_outlines, silhouettes_given)
from stages.confidence import quality_block, quality_warnings
from stages.errors import ShapesilError
from stages.fit import FitOptions, fit_points, log_fit
from stages.fit_surface import SurfaceFitOptions, cloud_kind, fit_surface_points, log_surface_fit
from stages.formats.calibration_files import calibration_uncertainty
from stages.formats.fileformats import (
    atomic_dir,
    check_output,
    read_cloud,
    rel,
    write_json,
    write_mask,
    write_ply,
)
from stages.formats.superquadric_file import superquadric_document
from stages.formats.viewset import read_views, truth_of, write_views
from stages.geometry import superquadric as sq
from stages.geometry.plane import parse_plane, plane_to_list
from stages.parts import PartsOptions, choose_parts, parts_gate
from stages.parts_cloud import fit_cloud_parts
from stages.refine import RefineInfo, RefineOptions, log_refine, prepare_view, refine, rest_on_plane
from stages.segment import SegmentOptions
from stages.stage_options import option

log = logging.getLogger("shapesil")

# what fit writes: a superquadric file, named .json
SUPERQUADRIC_OUTPUT = ("superquadric", (".json",))
REFINE_COST_UNITS = "px (RMS signed distance of silhouette boundary points to the outline)"


@dataclass
class ReconstructOptions:
    """The chain's own options, and each stage's (segment is used only when the
    views have images but no silhouettes)."""

    SECTION = "reconstruct"
    segment: SegmentOptions = field(default_factory=SegmentOptions)
    carve: CarveOptions = field(default_factory=CarveOptions)
    fit: FitOptions = field(default_factory=FitOptions)
    refine: RefineOptions = field(default_factory=RefineOptions)
    parts: PartsOptions = field(default_factory=PartsOptions)
    do_refine: bool = option(True, "Refine the thesis fit on the silhouettes (--no-refine: the thesis's method alone).",
                             flag="--refine")
    quality: bool = option(True, "Judge the result against every view's silhouette (the quality block).")
    # data, not an option (no flag of its own here; the commands' --support-plane sets it): the plane the
    # object stands on, (4,) floats [nx, ny, nz, d]; None: views.json's, if it has one
    support_plane: tuple | None = None

    def to_dict(self):
        return asdict(self)


@dataclass
class ReconstructResult:
    params: np.ndarray          # (11,) the largest part (the only one for a one-part result)
    points: np.ndarray          # (N, 3) carved cloud, world frame
    thesis_params: np.ndarray   # (11,) the thesis's fit before refinement
    fit_info: dict
    carve_info: CarveInfo       # its warnings are in ``warnings``
    refine_info: RefineInfo | None
    quality: dict | None
    timings: dict
    warnings: list
    masks: list | None = None   # the silhouettes used (when segmented here)
    parts: np.ndarray | None = None   # (K, 11) every part, largest first (K = 1: params[None])
    parts_info: dict | None = None    # how the number of parts was chosen (parts.choose_parts's JSON-shaped record)


def _masks_for(viewset, options, progress=None):
    """Load silhouettes, or segment the images when no view has one."""
    have_sil = [v.silhouette is not None for v in viewset.views]
    if all(have_sil):
        return [v.load_silhouette() for v in viewset.views], False, []
    have_img = [v.image is not None for v in viewset.views]
    if not all(s or i for s, i in zip(have_sil, have_img)):
        missing = [v.name for v, s, i in zip(viewset.views, have_sil, have_img) if not (s or i)]
        raise ShapesilError(f"{viewset.path}: view(s) {', '.join(missing)} have neither a silhouette nor an image")
    from stages.segment import cameras_of, check_silhouettes, load_backgrounds, log_segment, segment_images

    names = [v.name for v in viewset.views]
    seg = options.segment
    backgrounds = load_backgrounds(seg.background, viewset.views)
    t0 = time.perf_counter()
    masks, notes = segment_images([v.load_image() for v in viewset.views], seg.method, seg.method_options(),
                                  backgrounds, names, progress=StepProgress(progress, "segment"),
                                  cameras=cameras_of(viewset))
    log_segment(seg.method, names, masks, notes, time.perf_counter() - t0)
    return masks, True, list(notes) + [str(w) for w in check_silhouettes(masks, names)]


def support_plane_of(viewset, options):
    """The support plane in force: the options' (from --support-plane), else views.json's, else None."""
    if options.support_plane is not None:
        return parse_plane(options.support_plane, "support plane")
    return viewset.support_plane if viewset is not None else None


def calibration_of(viewset):
    """What the capture's recorded calibration says about its pose error (see calibration_uncertainty)."""
    camera, handeye = viewset.calibration_files() if viewset is not None else (None, None)
    return calibration_uncertainty(camera, handeye, viewset.units if viewset is not None else "m")


def carve_tolerance(calibration, views):
    """Pixels a silhouette may be off by, from the calibration (None: not known)."""
    if not calibration or (calibration.get("rotation_deg") is None and calibration.get("intrinsics_rms_px") is None):
        return None
    f = float(np.median([v.camera.focal for v in views]))
    rot = np.radians(calibration.get("rotation_deg") or 0.0) * f
    return float(np.hypot(rot, calibration.get("intrinsics_rms_px") or 0.0))


def refine_on_views(x_thesis, masks, views, opt, plane=None, calibration=None, progress=None, points=None,
                    given=False):
    """Refine the thesis fit on the silhouettes (if enabled), choose the parts (when the
    carved ``points`` are given), canonicalise, judge. ``given``: the silhouettes are
    exact, not segmented (``RefineOptions.for_silhouettes``).

    Returns (parts (K, 11), RefineInfo or None, parts_info (a JSON-shaped dict from
    ``parts.choose_parts``) or None, quality or None, warnings, timings)."""
    t = {}
    x, refine_info, parts_info = x_thesis, None, None
    start_note = None
    if opt.do_refine and points is not None and fit_diverged(x_thesis, points):
        # the refinement could only shrink a superquadric metres across towards the silhouettes
        x = cloud_box(points)
        start_note = (f"the thesis fit diverged (sizes {', '.join(f'{v:.3g}' for v in x_thesis[:3])} for a cloud "
                      f"{2 * _cloud_radius(points):.3g} across): the refinement started from the carved cloud's "
                      "principal box instead")
    if plane is not None:
        x = rest_on_plane(x, plane)
    X = union_poses = None
    opt = replace(opt, refine=opt.refine.for_silhouettes(given))
    if opt.do_refine:
        t0 = time.perf_counter()
        silhouettes = [prepare_view(m, v.camera, v.world_from_camera, v.name, opt.refine) for m, v in zip(masks, views)]
        gate = parts_gate(points, opt.parts)
        # a clearly concave hull: the one superquadric the parts are weighed against is refined from its best
        # start only (no retries, no second bounded search, two upright headings on a table, short probes: on
        # an object one superquadric cannot describe they spend most of the time and gain nothing); it is
        # refined in full only if one part is kept. A hull just past the gate (segmentation noise on a convex
        # object) is refined in full first, as it will most likely stay one part
        one_opt = (replace(opt.refine, retries=0, bounded_search=False, headings=2, probe_evals=10)
                   if gate.clearly_concave else opt.refine)
        x1, refine_info = refine(x, silhouettes, one_opt, progress=StepProgress(progress, "refine"), plane=plane,
                                 calibration=calibration)
        t["refine"] = time.perf_counter() - t0
        log_refine(refine_info, t["refine"])
        if gate.asked:
            t0 = time.perf_counter()
            decision = choose_parts(_canonical(x1, plane), points, masks, views, silhouettes, opt.parts, opt.refine,
                                    plane, concavity=gate.concavity, camera_sigma=_camera_sigma(refine_info, views),
                                    one_part_poses=_corrected_poses(refine_info, views))
            parts_info = decision.info
            t["parts"] = time.perf_counter() - t0
            if len(decision.parts) > 1:
                X, union_poses = decision.parts, decision.world_from_camera
        if X is None and one_opt is not opt.refine:
            t0 = time.perf_counter()
            x1, refine_info = refine(x, silhouettes, opt.refine, progress=StepProgress(progress, "refine"),
                                     plane=plane, calibration=calibration)
            t["refine"] += time.perf_counter() - t0
            log_refine(refine_info, time.perf_counter() - t0)
            if parts_info is not None:
                parts_info["one_part_refined_in_full"] = True
        x = x1
    elif opt.parts.count() not in (None, 1):
        raise ShapesilError(f"--parts {opt.parts.parts}: several parts are fitted on the silhouettes; "
                            "it needs the refinement (drop --no-refine)")
    X = _canonical(x, plane)[None] if X is None else _largest_first([_canonical(xk, None) for xk in X])
    quality, warnings = None, [start_note] if start_note else []
    if opt.quality:
        t0 = time.perf_counter()
        poses = [v.world_from_camera for v in views]
        if len(X) == 1:
            poses = _corrected_poses(refine_info, views) or poses
        elif union_poses is not None:
            poses = list(union_poses)
        quality = quality_block(X[0] if len(X) == 1 else X, masks, views, poses=poses, refine_info=refine_info)
        warnings += quality_warnings(quality)
        t["quality"] = time.perf_counter() - t0
        log.info("quality: worst view %s at IoU %.3f, coverage %.2f, confidence %.2f (%.0f ms)",
                 quality["worst_view"], quality["worst_view_iou"], quality["view_coverage"], quality["confidence"],
                 1000 * t["quality"])
    return X, refine_info, parts_info, quality, warnings, t


def _corrected_poses(refine_info, views):
    """[(4, 4)] world_from_camera of ``views`` as the one-part refinement corrected them; None if it corrected none."""
    if refine_info is None or not refine_info.camera_corrections:
        return None
    return list(refine_info.world_from_camera([v.name for v in views]))


def _camera_sigma(refine_info, views):
    """((V,) rad, (V,) view units): the one-part refinement's camera prior, for the union's; None if it had none."""
    prior = refine_info.camera_prior if refine_info is not None else None
    if not prior or any(v.name not in prior for v in views):
        return None
    return (np.radians([prior[v.name].rotation_deg for v in views]), np.array([prior[v.name].shift for v in views]))


def _cloud_radius(points):
    P = np.asarray(points, float)
    return float(np.linalg.norm(P - P.mean(axis=0), axis=1).max())


def fit_diverged(x, points):
    """Whether the fit ``x`` (11,) left the carved cloud (N, 3) behind: a size, or its centre's
    distance from the cloud's centroid, over twice the cloud's radius (a thin hammer's 12 mm
    handle drove the thesis fit to a3 = 23 m)."""
    r = _cloud_radius(points)
    c = np.asarray(points, float).mean(axis=0)
    return bool(not np.all(np.isfinite(x)) or np.max(x[0:3]) > 2 * r or np.linalg.norm(x[8:11] - c) > 2 * r)


def cloud_box(points):
    """(11,) the rounded box (exponents 0.5) on the cloud's principal axes, its half-sizes and centre
    the points' extent along them: a start that spans the carved hull (its corners rounded off)."""
    P = np.asarray(points, float)
    c = P.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((P - c).T))
    if np.linalg.det(vecs) < 0:
        vecs[:, 0] = -vecs[:, 0]
    local = (P - c) @ vecs
    lo, hi = local.min(axis=0), local.max(axis=0)
    return sq.from_pose(np.maximum(0.5 * (hi - lo), 1e-6), np.array([0.5, 0.5]), vecs, c + vecs @ (0.5 * (lo + hi)))


def _canonical(x, plane):
    x = sq.canonical(x)
    if plane is not None:  # the canonical form rounds a tilt under 0.5 deg to upright: rest it again
        x = rest_on_plane(x, plane)
    return x


def _largest_first(X):
    X = np.asarray(X, float)
    return X[np.argsort([-sq.volume_of(x) for x in X], kind="stable")]


def reconstruct_viewset(viewset, options=None, masks=None, progress=None, exact=None):
    """The whole chain in memory: silhouettes (segmented if none are given), carve, fit, refine, quality.

    Parameters
    ----------
    viewset : ViewSet
        The capture (``stages.formats.viewset.read_views``).
    options : ReconstructOptions, optional
        Every stage's options (default: the defaults, as the ``reconstruct`` command has them).
    masks : list of (H, W) bool arrays, optional
        One silhouette per view; default: the views' silhouette files, else ``segment`` on the images.
    progress : callable, optional
        Called as ``progress(step, i, n, label)`` during steps that run longer than a
        second (segment, carve, refine).
    exact : bool, optional
        The silhouettes are given, not segmented, so the carve is tight (default:
        ``carve.silhouettes_given``: read from a views.json no segmentation wrote).

    Returns
    -------
    ReconstructResult
        ``parts`` (K, 11) the superquadric's parts, largest first (K = 1 unless the
        object needs several: ``parts_info`` says how K was chosen), ``params`` (11,)
        the largest, ``thesis_params`` (11,) the thesis's fit
        before refinement, ``points`` (N, 3) the carved cloud (world frame),
        ``quality`` (with ``confidence``), ``fit_info``, ``carve_info`` (a
        ``carve.CarveInfo``), ``refine_info`` (a ``refine.RefineInfo``, None without the
        refinement; ``to_json()`` gives either's file record), ``timings`` (s), ``warnings``.
    """
    opt = options or ReconstructOptions()
    t = {}
    t0 = time.perf_counter()
    segmented, seg_warnings = False, []
    if exact is None:
        exact = silhouettes_given(viewset, masks)
    if masks is None:
        masks, segmented, seg_warnings = _masks_for(viewset, opt, progress)
    exact = exact and not segmented
    t["load_or_segment"] = time.perf_counter() - t0
    if len(masks) < 2:
        raise ShapesilError(f"{viewset.path or 'views'}: need at least two views with silhouettes, got {len(masks)}")
    plane = support_plane_of(viewset, opt)
    calibration = calibration_of(viewset)
    t1 = time.perf_counter()
    masks, several = choose_object(masks, viewset.views, opt.carve.object, opt.carve.min_blob)
    if several:
        seg_warnings = [several] + seg_warnings
    outlines, poses, warnings = prepare_outlines(viewset, opt.carve, masks)
    warnings = seg_warnings + warnings
    points, carve_info = carve_outlines(outlines, poses, opt.carve, plane=plane,
                                        tolerance_px=carve_tolerance(calibration, viewset.views),
                                        progress=StepProgress(progress, "carve"), exact=exact)
    warnings += carve_info.warnings
    t["carve"] = time.perf_counter() - t1
    log_carve(carve_info, len(points), t["carve"])
    t2 = time.perf_counter()
    x_thesis, fit_info = fit_points(points, opt.fit)
    t["fit"] = time.perf_counter() - t2
    log_fit(fit_info, x_thesis, t["fit"])
    X, refine_info, parts_info, quality, more, t_ref = refine_on_views(x_thesis, masks, viewset.views, opt, plane,
                                                                        calibration, progress, points=points,
                                                                        given=exact)
    t.update(t_ref)
    t["total"] = time.perf_counter() - t0
    log.info("reconstruct: %.0f ms in all", 1000 * t["total"])
    x_thesis = sq.canonical(x_thesis)
    if plane is not None:
        x_thesis = rest_on_plane(x_thesis, plane)
    return ReconstructResult(X[0], points, x_thesis, fit_info, carve_info, refine_info, quality, t,
                             warnings + more, masks if segmented else None, X, parts_info)


def fit_block(result, options, views_ref=None):
    """The superquadric.json "fit" diagnostics for a result."""
    block = {
        "method": "thesis fit + silhouette refinement" if result.refine_info else "thesis fit (Eq. 4.14)",
        "cost": result.fit_info["cost"],
        "iterations": result.fit_info["iterations"],
        "time_s": result.timings,
        "thesis": {**result.fit_info, "params": sq.vector_to_params(result.thesis_params)},
        "carve": result.carve_info.to_json(warnings=False),
        "options": options.to_dict(),
        "support_plane": result.carve_info.to_json()["support_plane"],
        "warnings": result.warnings,
    }
    if result.parts_info:
        block["parts"] = result.parts_info
        if len(result.parts) > 1:
            block["method"] += f" + {len(result.parts)} parts refined as a union"
    if result.refine_info:
        block["refine"] = result.refine_info.to_json()
        block["cost"] = result.refine_info.residual_px.rms_after
        block["cost_units"] = REFINE_COST_UNITS
    if views_ref:
        block["views"] = views_ref
    return block


def run_reconstruct(views_path, out_dir, options=None, overwrite=False, progress=None, replaces=()):
    """views.json -> OUT_DIR/{cloud.ply, superquadric.json}; returns the superquadric document."""
    opt = options or ReconstructOptions()
    out_dir = Path(out_dir)
    viewset = read_views(views_path)
    check_output(out_dir, overwrite, folder=True, inputs=viewset.files(), command="reconstruct", replaces=replaces)
    result = reconstruct_viewset(viewset, opt, progress=progress)
    truth = truth_of(viewset)
    with atomic_dir(out_dir, overwrite, command="reconstruct", replaces=replaces) as tmp:
        views_file = viewset.path
        if result.masks is not None:  # segmented here: keep the silhouettes beside the result
            from stages.segment import mask_filenames

            viewset.truth = truth     # and the capture's truth; its calibration is found through the source
            seg = opt.segment
            viewset.extra["segment"] = {"method": seg.method, "options": seg.method_options(),
                                        "source": rel(viewset.path, out_dir), "by": "reconstruct"}
            for v, m, fname in zip(viewset.views, result.masks, mask_filenames([v.name for v in viewset.views])):
                write_mask(tmp / "silhouettes" / fname, m)
                v.silhouette = out_dir / "silhouettes" / fname
            write_views(tmp / "views.json", viewset, path_folder=out_dir)
            views_file = out_dir / "views.json"
        write_ply(tmp / "cloud.ply", result.points, [cloud_comment(result.carve_info, viewset.units, warnings=False)])
        block = fit_block(result, opt, rel(views_file, out_dir))
        if truth is not None:
            block["truth"] = rel(truth, out_dir)
        doc = superquadric_document(result.parts, viewset.units, block, result.quality)
        write_json(tmp / "superquadric.json", doc)
    for w in result.warnings:
        log.warning("warning: %s", w)
    return doc


PROGRESS_AFTER_S = 1.0   # fit tells of its steps once a run has taken this long


class _Progress:
    """Passes progress messages on once a run has taken more than ``after`` seconds (quick runs stay quiet)."""

    def __init__(self, callback, after=None):
        after = PROGRESS_AFTER_S if after is None else after
        self.callback, self.after, self.t0 = callback, after, time.perf_counter()

    def __call__(self, message):
        elapsed = time.perf_counter() - self.t0
        if self.callback is not None and elapsed >= self.after:
            self.callback(f"fit: {message} ({elapsed:.1f} s)")


def run_fit(cloud_path, output, views_path=None, options=None, overwrite=False, surface=None, viewpoints=None,
            support_plane=None, progress=None):
    """``shapesil fit``: cloud.ply [+ views.json] -> superquadric.json; returns the document.

    ``surface.cloud`` picks the cost: ``hull`` the thesis's (a carved cloud), ``surface``
    the surface fit (points on the object's surface, e.g. a depth camera's), ``auto``
    hull when the PLY header records a carve, else surface. The surface fit uses the
    sensor origins ``viewpoints`` ((K, 3), else the PLY's ``shapesil viewpoint``
    comments) and ``support_plane`` ((4,) or None). ``progress(message)`` hears of the
    steps of a run that takes longer than a second.
    """
    opt = options or ReconstructOptions()
    surf = surface or SurfaceFitOptions()
    check_output(output, overwrite, inputs=[cloud_path, views_path], command="fit", writes=SUPERQUADRIC_OUTPUT)
    say = _Progress(progress)
    points, meta, ply_views = read_cloud(cloud_path)
    say(f"read {len(points)} points from {cloud_path}")
    units = meta.get("units", "m")
    kind, why = cloud_kind(surf.cloud, meta)
    viewset = read_views(views_path) if views_path is not None else None
    if viewset is not None:
        check_output(output, overwrite, inputs=viewset.files(), command="fit", writes=SUPERQUADRIC_OUTPUT)
    if viewset is not None and meta and viewset.units != units:
        raise ShapesilError(f"{viewset.path}: units {viewset.units!r} differ from the cloud's {units!r} ({cloud_path})")
    masks = [v.load_silhouette() for v in viewset.views] if viewset is not None else None
    plane = parse_plane(support_plane, "--support-plane") if support_plane is not None else support_plane_of(viewset, opt)
    given = viewpoints is not None and len(viewpoints) > 0
    views_used = np.asarray(viewpoints, float).reshape(-1, 3) if given else ply_views
    cloud_block = {"kind": kind, "chosen": why, "points": int(len(points))}
    warnings = []
    t0 = time.perf_counter()
    if kind == "surface":
        cloud_block.update({"viewpoints": views_used.tolist(),
                            "viewpoints_from": "--viewpoint" if given else ("PLY header" if len(ply_views) else None),
                            "support_plane": None if plane is None else plane_to_list(plane)})
        if not len(views_used):
            warnings.append("no viewpoints (--viewpoint or 'shapesil viewpoint' comments): the surface fit cannot "
                            "use the free space, and the hidden side is bounded by the smallest-solid prior alone")
        x_fit, fit_info = fit_surface_points(points, views_used, plane, surf, say)
        method, label = "surface fit", "surface"
        log_surface_fit(fit_info, x_fit, time.perf_counter() - t0)
    else:
        if given:
            warnings.append("--viewpoint is used by the surface fit only; ignored for a hull cloud")
        x_fit, fit_info = fit_points(points, opt.fit, say)
        method, label = "thesis fit (Eq. 4.14)", "thesis"
        log_fit(fit_info, x_fit, time.perf_counter() - t0)
    timings = {"fit": time.perf_counter() - t0}
    say(f"{method} done")
    block = {"method": method, "cost": fit_info["cost"], "iterations": fit_info["iterations"],
             "time_s": timings, "cloud_kind": cloud_block,
             label: {**fit_info, "params": sq.vector_to_params(sq.canonical(x_fit))},
             "cloud": rel(cloud_path, Path(output).parent), "warnings": warnings}
    if "cost_units" in fit_info:
        block["cost_units"] = fit_info["cost_units"]
    x, quality = sq.canonical(x_fit), None
    if plane is not None:
        x = rest_on_plane(x, plane)
    if viewset is not None:
        X, refine_info, parts_info, quality, more, t = refine_on_views(
            x_fit, masks, viewset.views, opt, plane, calibration_of(viewset), points=points, given=silhouettes_given(viewset))
        x = X if len(X) > 1 else X[0]
        timings.update(t)
        if parts_info:
            block["parts"] = parts_info
        method += " + silhouette refinement" + (f" + {len(X)} parts refined as a union" if len(X) > 1 else "")
        block.update({"method": method, "refine": refine_info.to_json(),
                      "cost": refine_info.residual_px.rms_after, "cost_units": REFINE_COST_UNITS,
                      "views": rel(viewset.path, Path(output).parent), "warnings": warnings + more})
    else:  # several parts from the cloud alone (issue 19)
        x, block = fit_cloud_parts(points, x, kind, meta, block, opt, surface_options=surf, viewpoints=views_used,
                                   progress=say)
    block["options"] = {"fit": asdict(opt.fit) if kind == "hull" else None, "surface": asdict(surf),
                        "refine": asdict(opt.refine) if viewset is not None else None}
    block["support_plane"] = None if plane is None else plane_to_list(plane)
    doc = superquadric_document(x, units, block, quality)
    write_json(output, doc)
    for w in block["warnings"]:
        log.warning("warning: %s", w)
    return doc
