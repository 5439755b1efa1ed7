"""One run's report: its pictures and index.html (see ``stages.report``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from stages import grasp_drawing, report_view3d
from stages.errors import ShapesilError
from stages.formats.fileformats import encode_png, read_ply
from stages.formats.superquadric_file import read_superquadric_parts
from stages.report_html import run_page_html
from stages.report_inputs import evaluation_for, truth_params
from stages.report_outline import parts_view_outline
from stages.report_pictures import cloud_figure_png, draw_view, outline_colours, part_names, thumbnail, view_scene

def corrected_view(view, fit, union=False):
    """``view`` seen from the camera the refinement corrected it to (as the quality block judged it): the
    one-part refinement's (fit.refine), or with ``union`` the parts' polish's (fit.parts; a file of a union
    without them was judged from the given poses)."""
    block = (fit or {}).get("parts" if union else "refine") or {}
    corr = (block.get("camera_corrections") or {}).get(view.name) or {}
    T = corr.get("world_from_camera")
    if T is None:
        return view
    return dataclasses.replace(view, world_from_camera=np.asarray(T, float))


# --- one run ---------------------------------------------------------------------------------

def build_run_report(inputs, out_dir, title=None, resolution=128, view3d_assets=None):
    """Write a run's pictures and index.html into ``out_dir`` (an existing folder); the 3D
    view's scripts into ``view3d_assets`` (default ``out_dir/view3d``) unless they are there.

    Returns a dict: files written, per-view agreement, each view's picture window
    and colours ("pictures"), the evaluation, and the first view's thumbnail
    (``thumbnail``) under "overlay".
    """
    from stages.evaluate import truth_in_form_of

    out_dir = Path(out_dir)
    X, doc = read_superquadric_parts(inputs.superquadric)
    x = X[0] if len(X) == 1 else X
    names = part_names(doc, len(X)) if len(X) > 1 else None
    units = doc.get("units", "m")
    fit = doc.get("fit") or {}
    truth_eq, truth_volume = truth_params(inputs.truth) if inputs.truth is not None else (None, None)
    truth_x = truth_in_form_of(x, truth_eq) if truth_eq is not None and len(X) == 1 else None
    evaluation = evaluation_for(inputs)
    grasps = grasp_drawing.grasps_for_run(inputs.run_dir, inputs.notes)  # RUN_DIR/grasps.json, if any
    files, view_rows, pictures, overlay = [], [], {}, None
    if inputs.views is not None:
        files, view_rows, pictures, overlay = _view_pictures(inputs, out_dir, X, doc, names, grasps, resolution)
    cloud_png = None
    if inputs.cloud is not None:
        pts, _ = read_ply(inputs.cloud)
        (out_dir / "cloud.png").write_bytes(cloud_figure_png(pts, x, units, truth_eq,
                                                             paint=grasp_drawing.axes_painter(grasps),
                                                             part_names=names))
        files.append(out_dir / "cloud.png")
        cloud_png = "cloud.png"
    view3d_html, view3d_files = report_view3d.build_panel(inputs, out_dir, grasps, view3d_assets)
    files += view3d_files
    sources = [("superquadric", str(inputs.superquadric.resolve())),
               ("cloud", str(inputs.cloud.resolve()) if inputs.cloud else None),
               ("views", str(Path(inputs.views).resolve()) if inputs.views else None),
               ("truth", str(Path(inputs.truth).resolve()) if inputs.truth else None)]
    page = run_page_html(title or inputs.run_dir.resolve().name, x, units, fit, doc.get("quality"), truth_x,
                         truth_volume, evaluation, view_rows, cloud_png, inputs.notes, sources,
                         grasp_drawing.html_section(grasps), view3d_html, names)
    (out_dir / "index.html").write_text(page, encoding="utf-8")
    files.append(out_dir / "index.html")
    return {"files": files, "views": {n: a for n, a, _, _ in view_rows}, "pictures": pictures,
            "evaluation": evaluation, "overlay": overlay, "notes": list(inputs.notes)}


def _view_pictures(inputs, out_dir, X, doc, names, grasps, resolution):
    """Each view's picture under ``out_dir/views``: (files, view rows for the page, pictures dict,
    the first view's thumbnail)."""
    from stages.formats.viewset import read_views

    fit = doc.get("fit") or {}
    files, view_rows, pictures = [], [], {}
    overlay = None
    viewset = read_views(inputs.views)
    drawn = []
    for v in viewset.views:
        sil = v.load_silhouette() if v.silhouette is not None else None
        img = v.load_image() if v.image is not None else None
        if sil is None and img is None:
            inputs.notes.append(f"view {v.name!r} has neither image nor silhouette: left out")
            continue
        judged = corrected_view(v, fit, union=len(X) > 1)  # the camera the quality block judged the view from
        try:
            polys, part_of, agr = parts_view_outline(X, judged, sil, resolution)
            q_iou = ((doc.get("quality") or {}).get("view_iou") or {}).get(v.name)
            if q_iou is not None:  # one IoU per view: the number the confidence was computed from
                agr = {**agr, "iou": float(q_iou)}
        except ShapesilError as exc:
            inputs.notes.append(f"view {v.name!r}: {exc}")
            continue
        drawn.append((v, view_scene(img, sil, polys, sq_part=part_of, part_names=names), agr,
                      (img, sil, polys, part_of)))
    colours = outline_colours([scene for _, scene, _, _ in drawn]) if drawn else None
    for v, scene, agr, inputs_of_view in drawn:
        info = f"IoU {agr['iou']:.4f}" if agr.get("iou") is not None else None
        pic = draw_view(scene, v.name, info, colours,
                        grasp_drawing.view_overlays(grasps, v.camera, v.world_from_camera))
        name = f"views/{safe_name(v.name)}.png"
        (out_dir / "views").mkdir(exist_ok=True)
        (out_dir / name).write_bytes(encode_png(pic.image))
        files.append(out_dir / name)
        view_rows.append((v.name, agr, name, pic.colours))
        pictures[v.name] = {"window": pic.window, "colours": pic.colours}
        if overlay is None:
            img_, sil_, polys_, part_of_ = inputs_of_view
            overlay = thumbnail(img_, sil_, polys_, colours, sq_part=part_of_, part_names=names)
    return files, view_rows, pictures, overlay


def safe_name(name):
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in str(name))
