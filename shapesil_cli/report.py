"""shapesil report RUN_DIR -o report/"""

from __future__ import annotations

import click

from stages.report import run_report

from .options import jobs_option, log, output_option, overwrite_option, progress_printer, shapesil_command


@shapesil_command("report")
@click.argument("run_dir", type=click.Path(file_okay=False))
@output_option("Report folder to create (index.html and PNGs).")
@click.option("--views", type=click.Path(dir_okay=False),
              help="views.json the run was made from [default: superquadric.json's fit.views, RUN_DIR/views.json].")
@click.option("--truth", type=click.Path(dir_okay=False),
              help="truth.json [default: RUN_DIR/truth.json, superquadric.json's fit.truth, the one the views name, "
                   "or beside the views].")
@click.option("--pages/--no-pages", default=True, show_default=True,
              help="Batch only: also draw each dataset's own page (thumbnails come from them).")
@jobs_option("Batch only: processes drawing the dataset pages")
@click.option("--open", "open", is_flag=True,
              help="Open index.html in the default web browser once written (a message when there is none).")
@overwrite_option
def report(run_dir, output, views, truth, pages, jobs, open, overwrite):  # noqa: A002 (the flag is --open)
    """Draw pictures and an HTML page of RUN_DIR.

    RUN_DIR is a `shapesil reconstruct` output (superquadric.json, cloud.ply): one
    PNG per view, a close-up of the object with the silhouette's outline and the
    superquadric's projected outline over it (green and magenta, unless the scene
    hides them), the cloud with the superquadric in three orthographic views, and
    index.html with the warnings, the confidence and what it means, per-view IoU,
    the parameters beside the truth's in the same form, fit diagnostics and,
    where truth exists, the evaluation; and a 3D view to turn in the hands (cloud,
    superquadric, cameras with their images and silhouettes, support plane, grasps,
    truth), which works from the file, offline.

    RUN_DIR may also be a `shapesil batch` results folder (summary.json): then
    index.html is a sortable table of every dataset, failures first, with
    confidence, warnings, thumbnails and histograms of the error metrics. Prints
    the path of index.html.

    \b
    Examples:
      shapesil report out/ -o out-report/
      shapesil report out/ --views capture/views.json --truth capture/truth.json -o out-report/
      shapesil report results/ -o results-report/
      shapesil report out/ -o out-report/ --open
    """
    res = run_report(run_dir, output, views, truth, overwrite, pages, progress_printer("report"), jobs)
    for note in res.get("notes", []):
        log.warning("note: %s", note)
    for name, agr in (res.get("views") or {}).items():
        if agr:
            log.info("view %s: IoU %.4f, outline %.2f px mean, %.2f px max", name, agr["iou"],
                     agr["outline_mean_px"] or 0, agr["outline_max_px"] or 0)
    click.echo(res["index"])
    if open:
        open_in_browser(res["index"])


def open_in_browser(path):
    """Open ``path`` in the default web browser; say so on stderr when there is none (not an error)."""
    import webbrowser
    from pathlib import Path

    url = Path(path).resolve().as_uri()
    try:
        opened = webbrowser.open(url)
    except webbrowser.Error:
        opened = False
    if not opened:
        click.echo(f"no web browser found to open the report: open {url} in one", err=True)
