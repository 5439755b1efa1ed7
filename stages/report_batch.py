"""A batch's report: index.html over summary.json, each dataset's page and thumbnail drawn
in worker processes, the histograms of the error metrics (see ``stages.report``)."""

from __future__ import annotations

from pathlib import Path

from stages import report_view3d
from stages.errors import ShapesilError
from stages.formats.fileformats import encode_png, load_json, resolve
from stages.report_html import METRIC_COLUMNS, batch_index_html
from stages.report_inputs import find_run_inputs
from stages.report_pictures import histograms_png
from stages.report_run import build_run_report, safe_name

# --- a batch ---------------------------------------------------------------------------------


def run_quality(run_dir):
    """(confidence or None, warnings list) from a run folder's superquadric.json."""
    try:
        doc = load_json(Path(run_dir) / "superquadric.json")
    except ShapesilError:
        return None, []
    if not isinstance(doc, dict):
        return None, []
    quality = doc.get("quality") if isinstance(doc.get("quality"), dict) else {}
    fit = doc.get("fit") if isinstance(doc.get("fit"), dict) else {}
    c = quality.get("confidence")
    return (float(c) if isinstance(c, (int, float)) else None), [str(w) for w in (fit.get("warnings") or [])]


def _dataset_page(job):
    """Draw one dataset's page and thumbnail (a picklable job for a worker pool).
    Returns (index, page path, thumbnail path or None, error or None), paths relative to the report."""
    k, name, run_dir, page_dir, views, truth, out_dir, resolution = job
    page_dir, out_dir = Path(page_dir), Path(out_dir)
    try:
        page_dir.mkdir(parents=True, exist_ok=True)
        inputs = find_run_inputs(run_dir, views, truth)
        res = build_run_report(inputs, page_dir, title=name, resolution=resolution,
                               view3d_assets=out_dir / report_view3d.ASSETS_DIR)
        thumb = None
        if res["overlay"] is not None:
            tp = out_dir / "thumbs" / f"{k:05d}.png"
            tp.parent.mkdir(parents=True, exist_ok=True)
            tp.write_bytes(encode_png(res["overlay"]))
            thumb = tp.relative_to(out_dir).as_posix()
        return k, (page_dir / "index.html").relative_to(out_dir).as_posix(), thumb, None
    except ShapesilError as exc:
        return k, None, None, f"report: {exc}"


def build_batch_report(results_dir, out_dir, pages=True, progress=None, resolution=96, jobs=None):
    """Write a batch's index.html (+ per-dataset pages under datasets/ when ``pages``,
    drawn by ``jobs`` worker processes)."""
    import os

    from stages.batch import read_summary

    results_dir = Path(results_dir)
    summary_path = results_dir / "summary.json"
    summary = read_summary(summary_path)
    rows = summary["datasets"]
    order = sorted(range(len(rows)), key=lambda i: (rows[i].get("status") != "failed", str(rows[i].get("name"))))
    out_dir = Path(out_dir)
    entries = []
    page_jobs = []
    for k, i in enumerate(order):
        r = rows[i]
        e = {"row": r}
        out_rel = r.get("output")
        run_dir = results_dir / out_rel if out_rel else None
        if r.get("log"):
            e["log"] = Path(os.path.relpath(results_dir / r["log"], out_dir)).as_posix()
        have_run = r.get("status") != "failed" and run_dir is not None and (run_dir / "superquadric.json").is_file()
        if have_run:
            e["confidence"], e["warnings"] = run_quality(run_dir)
        if pages and have_run:
            page_dir = out_dir / "datasets" / safe_name(r.get("name", f"dataset_{i}")).replace("/", "_")
            # the views are the run's own (superquadric.json's fit.views: the segmented copy when batch
            # segmented), not the row's original capture
            truth = str(resolve(summary_path, r["truth"])) if r.get("truth") else None
            page_jobs.append((k, str(r.get("name")), str(run_dir), str(page_dir), None, truth, str(out_dir), resolution))
        entries.append(e)

    def take(result, done):
        k, page, thumb, error = result
        if page:
            entries[k]["page"] = page
        if thumb:
            entries[k]["thumb"] = thumb
        if error:
            entries[k]["row"] = {**entries[k]["row"], "error": error}
        if progress:
            progress(done, len(page_jobs), entries[k]["row"].get("name"))

    if page_jobs:  # one copy of the 3D view's scripts for every dataset page
        report_view3d.write_assets(out_dir / report_view3d.ASSETS_DIR)
    jobs = jobs or os.cpu_count() or 1
    if jobs > 1 and len(page_jobs) > 1:
        from concurrent.futures import ProcessPoolExecutor, as_completed

        from stages.batch import process_context

        with ProcessPoolExecutor(max_workers=min(jobs, len(page_jobs)), mp_context=process_context()) as pool:
            futures = [pool.submit(_dataset_page, j) for j in page_jobs]
            for n, fut in enumerate(as_completed(futures), 1):
                take(fut.result(), n)
    else:
        for n, j in enumerate(page_jobs, 1):
            take(_dataset_page(j), n)
    cols = {m: [float((r.get("evaluation") or {})[m]) for r in rows
                if r.get("status") == "ok" and (r.get("evaluation") or {}).get(m) is not None]
            for m in METRIC_COLUMNS}
    cols = {m: v for m, v in cols.items() if v}
    hist = None
    if cols:
        (out_dir / "histograms.png").write_bytes(histograms_png(cols))
        hist = "histograms.png"
    title = f"shapesil batch: {summary.get('root', results_dir.name)}"
    (out_dir / "index.html").write_text(batch_index_html(summary, entries, hist, title), encoding="utf-8")
    return {"datasets": len(rows), "pages": sum(1 for e in entries if e.get("page")), "histograms": hist is not None}
