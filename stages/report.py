"""Reports a person can look at: pictures and an HTML page of a reconstruction, and
an index of a batch run.

For one run (a folder with ``superquadric.json``, ``cloud.ply`` and the views it
was made from):

* ``views/<name>.png`` per view (``draw_view``): a close-up of the object
  (``view_window``: the object spans 70% of it, with an inset of the whole frame
  marking where it is), VIEW_WIDTH pixels wide whatever the camera's size, under a
  header band naming the view and the colours. On it the silhouette's outline
  and, over it, the fitted superquadric's projected outline, lines scaled to the
  picture (``line_width``), in green and magenta unless those do not stand out on
  what lies under them in every view (``pick_colours``: then the palette pair
  that does). The outline is ``stages.geometry.outline``'s: a convex superquadric
  (exponents < 2) by the touching points of its support planes through the camera
  centre (exactly on the outline), densified to 1-pixel steps in the undistorted
  image plane and pushed through the lens distortion, so distorted views are drawn
  right; a non-convex one (an exponent >= 2) as the outline of the union of its
  projected triangles.
* ``cloud.png``: the point cloud and the superquadric's outline in three
  orthographic views (world x-y, x-z, y-z), matplotlib's Agg canvas (headless).
* ``index.html``: one page with the warnings, the quality block (confidence and
  what it means, per-view IoU and outline distances), those pictures, the
  parameters beside the truth's written in the fit's form where a truth exists
  (``stages.evaluate.truth_in_form_of``), the evaluation, the fit diagnostics; and
  the interactive 3D view (``stages.report_view3d``, its scripts in ``view3d/``).

Several parts (a superquadric.json of K > 1 parts): each part's outline is drawn
in its own colour (``PART_COLOURS``, defined once below; the first part keeps the
superquadric's picked colour), in the view pictures, their thumbnails and the
three orthographic views of ``cloud.png``; the legend names the parts (their
labels where the file has them). The union's outline in a view is the union of
the parts' projected outlines: its IoU is the union of their masks against the
silhouette, its outline distances those of the parts' outline points that no
other part's projection covers. The parameters are tabled per part.

For a batch results folder (``summary.json`` from ``shapesil batch``):
``index.html`` with the summary table (sortable by clicking a header; confidence
and warnings per dataset), a thumbnail per dataset linking to its own page
(drawn from the views its fit used: the segmented copy when batch segmented),
failures first, and histograms of the error metrics. Each dataset's page has its 3D
view; the pages share one copy of its scripts, the index's ``view3d/``.

The modules by job: ``report_outline`` (outlines in a view and their agreement with
the silhouette, on ``stages.geometry.outline``), ``report_pictures`` (the view
pictures, cloud.png, histograms, thumbnails), ``report_inputs`` (finding a run's
files), ``report_html`` (the pages), ``report_run`` (one run's report),
``report_batch`` (a batch's), ``report_view3d`` (the 3D view); this module is the
entry point (``run_report``) and keeps the names callers import from it.
"""

from __future__ import annotations

from pathlib import Path

from stages.errors import ShapesilError
from stages.formats.fileformats import atomic_dir, check_output
from stages.report_batch import build_batch_report, run_quality
from stages.report_html import METRIC_COLUMNS, batch_index_html, run_page_html
from stages.report_inputs import RunInputs, evaluation_for, find_run_inputs, truth_params
from stages.report_outline import (
    boundary_distances,
    outline_agreement,
    parts_view_outline,
    projected_outline,
    view_outline,
)
from stages.report_pictures import (
    MIN_CONTRAST,
    PALETTE,
    PART_COLOURS,
    SIL_COLOR,
    SQ_COLOR,
    THUMB_WIDTH,
    VIEW_WIDTH,
    ViewPicture,
    ViewScene,
    Window,
    cloud_figure_png,
    contrast,
    draw_view,
    histograms_figure,
    histograms_png,
    line_width,
    outline_colours,
    part_colours,
    pick_colours,
    thumbnail,
    view_scene,
    view_window,
)
from stages.report_run import build_run_report

__all__ = [
    "run_report", "build_run_report", "build_batch_report", "run_quality", "METRIC_COLUMNS", "batch_index_html",
    "run_page_html", "RunInputs", "evaluation_for", "find_run_inputs", "truth_params", "boundary_distances",
    "outline_agreement", "parts_view_outline", "projected_outline", "view_outline", "MIN_CONTRAST", "PALETTE",
    "PART_COLOURS", "SIL_COLOR", "SQ_COLOR", "THUMB_WIDTH", "VIEW_WIDTH", "ViewPicture", "ViewScene", "Window",
    "cloud_figure_png", "contrast", "draw_view", "histograms_figure", "histograms_png", "line_width",
    "outline_colours", "part_colours", "pick_colours", "thumbnail", "view_scene", "view_window",
]


def run_report(run_dir, out_dir, views=None, truth=None, overwrite=False, pages=True, progress=None, jobs=None):
    """Report on a run folder or a batch results folder (one with summary.json).

    Writes ``out_dir`` atomically (complete or not at all). Returns a summary dict.
    """
    run_dir = Path(run_dir)
    out_dir = Path(out_dir)
    if not run_dir.is_dir():
        raise ShapesilError(f"{run_dir}: no such folder")
    check_output(out_dir, overwrite, folder=True, command="report",
                 inputs=[run_dir / n for n in ("superquadric.json", "summary.json", "cloud.ply")] + [views, truth])
    if (run_dir / "summary.json").is_file() and not (run_dir / "superquadric.json").is_file():
        if views is not None or truth is not None:
            raise ShapesilError(f"{run_dir}: --views and --truth apply to a single run, not a batch folder")
        with atomic_dir(out_dir, overwrite, command="report") as tmp:
            res = build_batch_report(run_dir, tmp, pages, progress, jobs=jobs)
        res.update({"kind": "batch", "index": str(out_dir / "index.html")})
        return res
    inputs = find_run_inputs(run_dir, views, truth)
    with atomic_dir(out_dir, overwrite, command="report") as tmp:
        res = build_run_report(inputs, tmp)
    return {"kind": "run", "index": str(out_dir / "index.html"),
            "files": [str(out_dir / Path(f).relative_to(tmp)) for f in res["files"]],
            "views": res["views"], "pictures": res["pictures"], "evaluation": res["evaluation"], "notes": res["notes"]}
