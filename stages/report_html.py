"""The report's HTML: a run's page (warnings, quality, views, parameters, evaluation, sources)
and a batch's index."""

from __future__ import annotations

import html
import json
import math

import numpy as np

from stages.formats.superquadric_file import as_parts
from stages.geometry import superquadric as sq
from stages.report_pictures import THUMB_WIDTH

# --- HTML -------------------------------------------------------------------------------------

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:1.5em;color:#222;max-width:1400px}
h1{font-size:1.4em;margin-bottom:.2em} h2{font-size:1.1em;margin-top:1.4em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;font-size:.85em;margin:.4em 0}
th,td{border:1px solid #ddd;padding:.25em .5em;text-align:right;vertical-align:top}
th{background:#f4f4f4;text-align:center} td.l,th.l{text-align:left}
tr.failed td{background:#fde8e8} tr.worst td{background:#fff6dc} .muted{color:#777}
.err{color:#b00020;white-space:pre-wrap;text-align:left}
td code{white-space:normal;overflow-wrap:anywhere}
img{max-width:100%;height:auto;border:1px solid #ccc}
.views{display:flex;flex-wrap:wrap;gap:14px} .views figure{margin:0;max-width:100%}
.views figcaption{font-size:.85em;color:#555}
.warnbox{background:#fff6dc;border:1px solid #e0b000;border-radius:4px;padding:.4em 1em;margin:.8em 0}
.warnbox ul{margin:.3em 0} ul.notes{margin:.3em 0}
.conf{display:inline-block;padding:.15em .6em;border-radius:4px;font-size:1.25em;color:#fff}
.conf.good{background:#2e7d32} .conf.fair{background:#a65f00} .conf.poor{background:#b00020}
.meaning{max-width:60em}
.scroll{overflow-x:auto;max-width:100%} img.thumb{max-width:none;display:block}
th.sortable{cursor:pointer} th.sortable:after{content:" \\2195";color:#999}
code{font-size:.9em}
"""

_SORT_JS = """
document.querySelectorAll('table.sortable').forEach(function(table){
  table.querySelectorAll('th').forEach(function(th, col){
    th.classList.add('sortable');
    th.addEventListener('click', function(){
      var body = table.tBodies[0], rows = Array.from(body.rows);
      var asc = th.dataset.dir !== 'asc'; th.dataset.dir = asc ? 'asc' : 'desc';
      rows.sort(function(a, b){
        var x = a.cells[col].dataset.v !== undefined ? a.cells[col].dataset.v : a.cells[col].textContent;
        var y = b.cells[col].dataset.v !== undefined ? b.cells[col].dataset.v : b.cells[col].textContent;
        var nx = parseFloat(x), ny = parseFloat(y);
        var r = (!isNaN(nx) && !isNaN(ny)) ? nx - ny : String(x).localeCompare(String(y));
        return asc ? r : -r;
      });
      rows.forEach(function(r){ body.appendChild(r); });
    });
  });
});
"""


def esc(v):
    return html.escape(str(v), quote=True)


def fmt(v, digits=6):
    if v is None:
        return '<span class="muted">–</span>'
    if isinstance(v, bool):
        return esc(v)
    if isinstance(v, (int, np.integer)):
        return esc(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if not math.isfinite(v):
            return esc(v)
        return esc(f"{v:.{digits}g}")
    if isinstance(v, (dict, list)):
        return f"<code>{esc(json.dumps(v, separators=(', ', ': ')))}</code>"
    return esc(v)


def html_page(title, body):
    return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{esc(title)}</title><style>{_CSS}</style></head>\n<body>\n{body}\n"
            f"<script>{_SORT_JS}</script>\n</body></html>\n")


def _kv_table(rows):
    out = ["<table>"]
    for k, v in rows:
        out.append(f'<tr><th class="l">{esc(k)}</th><td class="l">{fmt(v)}</td></tr>')
    out.append("</table>")
    return "\n".join(out)


def _flatten(d, prefix=""):
    rows = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v and len(json.dumps(v)) > 120:
            rows.extend(_flatten(v, key + "."))
        else:
            rows.append((key, v))
    return rows


def _warnings_html(warnings, notes):
    out = []
    if warnings:
        out.append(f'<div class="warnbox"><b>Warnings ({len(warnings)})</b><ul>'
                   + "".join(f"<li>{esc(w)}</li>" for w in warnings) + "</ul></div>")
    if notes:
        out.append('<ul class="notes">' + "".join(f'<li class="muted">report: {esc(n)}</li>' for n in notes) + "</ul>")
    return "\n".join(out)


def confidence_class(c):
    return "good" if c >= 0.8 else ("fair" if c >= 0.5 else "poor")


def confidence_inputs(quality):
    """What the confidence is computed from (stages.confidence: a logistic model of these, times a
    factor for the position error the cameras leave; for several parts the several-part model, which
    also takes their number), as one line for a page."""
    f = quality.get("features") or {}
    n = int(quality.get("parts") or 1)
    parts = [("worst view recall", f.get("worst_recall")), ("second-worst view IoU", f.get("second_worst_view_iou")),
             ("largest camera correction / its prior", f.get("camera_correction_ratio")),
             ("views", f.get("views")), ("view coverage", f.get("view_coverage")),
             ("position spread", f.get("position_spread"))] + ([("parts", n)] if n > 1 else [])
    shown = ", ".join(f"{k} {fmt(v)}" for k, v in parts if v is not None)
    model = ("the several-part logistic model (fitted on the multi-part suite)" if n > 1 else
             "a logistic model (fitted on the confidence suite)")
    return f"from {model} of {shown}" if shown else "its inputs are not recorded in this file"


def _quality_html(quality, warnings, view_rows):
    """The quality block: confidence with its meaning and parts, per-view IoU and
    the outline's distance to each silhouette, the worst view marked."""
    body = ["<h2>Quality</h2>"]
    agr = {name: a for name, a, _, _ in view_rows}
    if quality:
        c = float(quality.get("confidence", 0.0))
        body.append(f'<p><span class="conf {confidence_class(c)}">confidence {c:.2f}</span> '
                    "= the estimated probability that the volumetric IoU with the true object is 0.9 or more"
                    + ("" if warnings else ' &nbsp; <span class="muted">no warnings</span>') + "</p>")
        body.append(f'<p class="meaning"><b>What it means:</b> {esc(quality.get("meaning") or "")}. '
                    f'<span class="muted">{esc(confidence_inputs(quality))}; below 0.5 reconstruct '
                    "warns.</span></p>")
        ious = quality.get("view_iou") or {}
    else:
        body.append('<p class="muted">superquadric.json has no quality block (a fit without --views, or '
                    "reconstruct --no-quality): the IoU below is the report's own.</p>")
        ious = {}
    names = list(ious) + [n for n in agr if n not in ious]
    if not names:
        return "\n".join(body)
    worst = quality.get("worst_view") if quality else None
    body.append('<table><tr><th class="l">view</th><th>IoU</th><th>outline to silhouette, mean px</th>'
                "<th>95% px</th><th>max px</th></tr>")
    for n in names:
        a = agr.get(n, {})
        iou = ious.get(n, a.get("iou"))
        mark = ' <span class="muted">(worst)</span>' if n == worst else ""
        body.append(f'<tr class="{"worst" if n == worst else ""}"><td class="l">{esc(n)}{mark}</td><td>{fmt(iou, 4)}</td>'
                    + "".join(f"<td>{fmt(a.get(k), 3)}</td>" for k in ("outline_mean_px", "outline_p95_px", "outline_max_px"))
                    + "</tr>")
    body.append('</table><p class="muted">IoU: the superquadric\'s projected outline against the silhouette '
                + ("(the quality block reconstruct wrote)" if ious else "(measured by the report)")
                + "; distances from the drawn outline to the silhouette's boundary, in image pixels.</p>")
    return "\n".join(body)


def _views_html(view_rows):
    out = ['<h2>Views</h2><p class="muted">Close-ups of the object (the inset shows where in the frame); '
           "the silhouette's outline under the superquadric's, colours as each picture's legend says "
           "(green and magenta unless the scene is too much like them).</p><div class=\"views\">"]
    for name, agr, png, _ in view_rows:
        cap = f"{esc(name)}" + (f": IoU {agr['iou']:.4f}, outline {agr['outline_mean_px']:.2f} px mean"
                               if agr.get("iou") is not None and agr.get("outline_mean_px") is not None else "")
        out.append(f'<figure><a href="{esc(png)}"><img src="{esc(png)}" alt="{esc(name)}"></a>'
                   f"<figcaption>{cap}</figcaption></figure>")
    out.append("</div>")
    return "".join(out)


def _parts_parameters_html(X, names, union_volume, truth_volume):
    """Several parts: each part's fitted parameters in a column, the union's volume (and the truth's)."""
    head = ["parameter"] + list(names)
    body = ["<h2>Parameters</h2><table><tr>" + "".join(f"<th>{esc(h)}</th>" for h in head) + "</tr>"]
    for i, name in enumerate(sq.PARAM_NAMES):
        body.append(f'<tr><th class="l">{name}</th>' + "".join(f"<td>{fmt(x[i])}</td>" for x in X) + "</tr>")
    body.append('<tr><th class="l">volume</th>' + "".join(f"<td>{fmt(sq.volume_of(x))}</td>" for x in X) + "</tr>")
    body.append("</table>")
    body.append(_kv_table([("volume of the union", union_volume)]
                          + ([("volume of the truth", truth_volume)] if truth_volume is not None else [])))
    body.append(f'<p class="muted">The object as the union of {len(X)} superquadric parts; parameter errors '
                "against the truth are per matched part in the evaluation (n/a for the union as a whole).</p>")
    return "\n".join(body)


def _parameters_html(x, truth_x, truth_volume):
    """Fitted parameters beside the truth written in the fit's form, and the difference."""
    p = sq.vector_to_params(x)
    head = ["parameter", "fitted"] + (["truth (in the fit's form)", "difference"] if truth_x is not None else [])
    body = ["<h2>Parameters</h2><table><tr>" + "".join(f"<th>{esc(h)}</th>" for h in head) + "</tr>"]
    for i, name in enumerate(sq.PARAM_NAMES):
        cells = [f'<th class="l">{name}</th>', f"<td>{fmt(p[name])}</td>"]
        if truth_x is not None:
            d = x[i] - truth_x[i]
            if 5 <= i < 8:
                d = (d + math.pi) % (2 * math.pi) - math.pi
            cells += [f"<td>{fmt(truth_x[i])}</td>", f"<td>{fmt(d)}</td>"]
        body.append("<tr>" + "".join(cells) + "</tr>")
    body.append(f'<tr><th class="l">volume</th><td>{fmt(sq.volume_of(x))}</td>'
                + (f"<td>{fmt(truth_volume)}</td><td>{fmt(sq.volume_of(x) - truth_volume)}</td>"
                   if truth_x is not None else "") + "</tr></table>")
    if truth_x is not None:
        body.append('<p class="muted">The truth is its equivalent superquadric in the fitted result\'s form: of its '
                    "equal parameterisations (axes renamed or flipped, turned about a round axis) the one nearest the "
                    "fit, angles as the fit reports them, so a correct result reads equal to it. A box's exponents are "
                    "0 (sharp edges; a fit is bounded below).</p>")
    return "\n".join(body)


EVALUATION_HEADLINE = (("iou", "volumetric IoU"), ("volume_fraction", "volume fraction v_f"),
                       ("centre_error", "centre error"), ("centre_error_relative", "centre error / largest half-size"))


def _evaluation_html(evaluation):
    """The evaluation's headline figures (with the rotation error and what it is
    modulo), then every value it holds, folded."""
    params = evaluation.get("parameters") or {}
    rows = [(label, evaluation.get(k)) for k, label in EVALUATION_HEADLINE]
    if evaluation.get("parts", 1) != 1 or evaluation.get("truth_parts", 1) != 1:
        rows.append(("parts (found, in the truth)", f"{evaluation.get('parts')}, {evaluation.get('truth_parts')}"))
        rows.append(("parameter errors", evaluation.get("parameters_note")))
    if params:
        rows.append(("rotation error, degrees", params.get("rotation_error_deg")))
        rows.append(("rotation error is", params.get("rotation_symmetry", "modulo the axis sign flips")))
    return ("<h2>Evaluation against the truth</h2>" + _kv_table(rows)
            + "<details><summary>every value</summary>"
            + _kv_table(_flatten({k: v for k, v in evaluation.items() if k != "format"})) + "</details>")


def run_page_html(title, x, units, fit, quality, truth_x, truth_volume, evaluation, view_rows, cloud_png, notes,
                  sources, extra_html="", view3d_html="", part_labels=None):
    """The run's page. ``view_rows``: (view name, agreement dict, PNG path, colours); ``extra_html``
    a section of other drawings (the grasps); ``view3d_html`` the 3D view, after the quality block.
    ``x`` (11,) or several parts (K, 11), named by ``part_labels``."""
    warnings = list(fit.get("warnings") or []) if fit else []
    body = [f"<h1>{esc(title)}</h1>", f'<p class="muted">units: {esc(units)}; angles in radians; '
            f"world_from_sq = Rz(phi) Ry(theta) Rz(psi), centre (px, py, pz)</p>"]
    body.append(_warnings_html(warnings, notes))
    body.append(_quality_html(quality, warnings, view_rows))
    body.append(view3d_html)
    if view_rows:
        body.append(_views_html(view_rows))
    X = as_parts(x)
    if len(X) > 1:
        body.append(_parts_parameters_html(X, part_labels or [f"part {k}" for k in range(len(X))],
                                           sq.union_volume(X), truth_volume))
    else:
        body.append(_parameters_html(X[0], truth_x, truth_volume))
    if evaluation:
        body.append(_evaluation_html(evaluation))
    if cloud_png:
        body.append(f'<h2>Point cloud and superquadric</h2><img src="{esc(cloud_png)}" alt="point cloud">')
    body.append(extra_html)
    if fit:
        body.append("<h2>Fit diagnostics</h2>")
        body.append(_kv_table(_flatten(fit)))
    body.append("<h2>Sources</h2>" + _kv_table(sources))
    return html_page(title, "\n".join(b for b in body if b))


METRIC_COLUMNS = ("iou", "volume_fraction", "centre_error_relative", "centre_error", "rotation_error_deg")


def batch_index_html(summary, entries, hist_png, title):
    counts = summary.get("counts", {})
    body = [f"<h1>{esc(title)}</h1>"]
    body.append("<p>" + ", ".join(f"{esc(k)}: <b>{esc(v)}</b>" for k, v in counts.items()) + "</p>")
    agg = summary.get("aggregate") or {}
    if agg:
        found = {s for v in agg.values() if isinstance(v, dict) for s in v}
        stats = [s for s in ("n", "median", "mean", "p90", "min", "max") if s in found] + sorted(
            found - {"n", "median", "mean", "p90", "min", "max"})
        body.append("<h2>Aggregate statistics</h2><table><tr><th class=\"l\">metric</th>"
                    + "".join(f"<th>{esc(s)}</th>" for s in stats) + "</tr>")
        for k, v in agg.items():
            if isinstance(v, dict):
                body.append(f'<tr><td class="l">{esc(k)}</td>' + "".join(f"<td>{fmt(v.get(s))}</td>" for s in stats) + "</tr>")
        body.append("</table>")
    if hist_png:
        body.append(f'<h2>Error metrics</h2><img src="{esc(hist_png)}" alt="histograms">')
    metrics = [m for m in METRIC_COLUMNS if any((e["row"].get("evaluation") or {}).get(m) is not None for e in entries)]
    params = list(sq.PARAM_NAMES)
    # parts: how many superquadrics the object was described by (the params columns are the largest part's)
    head = (["", "dataset", "status", "confidence", "warnings", "parts"] + metrics + ["volume"] + params
            + ["time s", "message"])
    body.append('<h2>Datasets</h2><p class="muted">Click a header to sort. Failures first, their error in the '
                "status column. Confidence: the estimated probability that the volumetric IoU is 0.9 or more "
                "(each run's page shows its inputs); hover over a warnings count to read them.</p>")
    body.append('<div class="scroll"><table class="sortable"><thead><tr>'
                + "".join(f"<th>{esc(h)}</th>" for h in head) + "</tr></thead><tbody>")
    for e in entries:
        r = e["row"]
        status = r.get("status", "?")
        ev = r.get("evaluation") or {}
        pr = r.get("params") or {}
        thumb = f'<a href="{esc(e["page"])}"><img class="thumb" src="{esc(e["thumb"])}" width="{THUMB_WIDTH}" alt="{esc(r.get("name"))}"></a>' if e.get("thumb") else ""
        name = (f'<a href="{esc(e["page"])}">{esc(r.get("name"))}</a> <a class="muted" href="{esc(e["page"])}#view3d">3D</a>'
                if e.get("page") else esc(r.get("name")))
        msg = r.get("error") or ("skipped (unchanged)" if r.get("skipped") else "")
        if r.get("log") and status == "failed":
            msg = f'{esc(msg)} (<a href="{esc(e["log"])}">log</a>)' if e.get("log") else esc(msg)
        else:
            msg = esc(msg)
        total = (r.get("times") or {}).get("total")
        conf, warns = e.get("confidence"), e.get("warnings") or []
        # a failure's error goes where the eye lands, beside its name (the table scrolls sideways)
        state = f'{esc(status)}: <span class="err">{msg}</span>' if status == "failed" and msg else esc(status)
        cells = [f"<td>{thumb}</td>", f'<td class="l">{name}</td>', f'<td class="l">{state}</td>']
        cells.append(f'<td data-v="{esc("" if conf is None else conf)}">'
                     + (f'<span class="conf {confidence_class(conf)}">{conf:.2f}</span>' if conf is not None else fmt(None))
                     + "</td>")
        cells.append(f'<td title="{esc(chr(10).join(warns))}">{len(warns) if status != "failed" else fmt(None)}</td>')
        cells.append(f"<td>{fmt(r.get('parts'))}</td>")
        cells += [f'<td data-v="{esc(ev.get(m, ""))}">{fmt(ev.get(m))}</td>' for m in metrics]
        cells += [f"<td>{fmt(r.get('volume'))}</td>"] + [f"<td>{fmt(pr.get(k))}</td>" for k in params]
        cells += [f"<td>{fmt(total)}</td>", f'<td class="err">{msg}</td>']
        body.append(f'<tr class="{"failed" if status == "failed" else status}">' + "".join(cells) + "</tr>")
    body.append("</tbody></table></div>")
    return html_page(title, "\n".join(body))
