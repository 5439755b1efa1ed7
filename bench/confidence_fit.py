"""How the confidence model's coefficients (``stages/confidence.py``: B0, B_RECALL, B_SECOND,
B_CAMERAS, B_TWO) are fitted, and the rows they were fitted on.

The model is a logistic regression of "IoU >= 0.9" on four measurable things of a
reconstruction (its quality block's ``features``), with a ridge penalty of 0.5 on the
standardised coefficients. ``bench_realistic.py --suite confidence --fit`` reconstructs the
fit seeds (``realistic_suite.CONFIDENCE_FIT_SEEDS``, the main groups), fits, and with
``--dump`` writes the rows; the rows the shipped constants were fitted on are kept in
``confidence_fit_rows.json`` beside this file, so ``--fit-from`` (and
``tests/test_confidence.py``) reproduce the shipped constants exactly whatever changes in
the pipeline later. A change to the pipeline that moves the features is followed by a refit:
``--fit --dump bench/confidence_fit_rows.json``, then the printed constants into confidence.py.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

FIT_ROWS = Path(__file__).with_name("confidence_fit_rows.json")
RIDGE = 0.5
DIGITS = 4   # the constants as confidence.py ships them


def design(features):
    """The model's four inputs from a quality block's ``features`` (as ``confidence_from`` uses them)."""
    return [math.log(1 - features["worst_recall"] + 1e-3), math.log(1 - features["second_worst_view_iou"] + 1e-3),
            math.log(features["camera_correction_ratio"] + 0.1), float(features["views"] == 2)]


def fit_model(rows, ridge=RIDGE):
    """(B0, B_RECALL, B_SECOND, B_CAMERAS, B_TWO) rounded to ``DIGITS``, fitted on ``rows``
    (dicts with ``iou`` and ``features``)."""
    from scipy.optimize import minimize

    X = np.array([design(r["features"]) for r in rows])
    t = np.array([r["iou"] >= 0.9 for r in rows], float)
    mu, sd = X.mean(0), X.std(0) + 1e-9
    Z = (X - mu) / sd

    def nll(b):
        z = b[0] + Z @ b[1:]
        # log(1 + exp(-z)) and log(1 + exp(z)), stable
        return float(np.sum(t * np.logaddexp(0, -z) + (1 - t) * np.logaddexp(0, z)) + ridge * np.sum(b[1:] ** 2))

    def grad(b):
        p = 1 / (1 + np.exp(-(b[0] + Z @ b[1:])))
        g = np.concatenate([[np.sum(p - t)], Z.T @ (p - t)])
        g[1:] += 2 * ridge * b[1:]
        return g

    b = minimize(nll, np.zeros(5), jac=grad, method="BFGS", options={"gtol": 1e-10, "maxiter": 1000}).x
    raw = b[1:] / sd
    b0 = b[0] - np.sum(b[1:] * mu / sd)
    return tuple(round(float(v), DIGITS) for v in [b0, *raw])


def write_rows(path, rows, seeds):
    """The rows (group, seed, kind, iou, features) as JSON, with the seeds they came from."""
    keep = [{k: r[k] for k in ("group", "seed", "kind", "iou", "features")} for r in rows]
    Path(path).write_text(json.dumps({"seeds": list(seeds), "ridge": RIDGE, "rows": keep}, indent=1) + "\n")


APART = ("narrow views", "thin")   # realistic_suite.CONFIDENCE_APART: checked apart, never fitted on


def load_rows(path):
    """Every row of a ``--dump`` file."""
    doc = json.loads(Path(path).read_text())
    return doc["rows"] if isinstance(doc, dict) else doc


def read_rows(path=FIT_ROWS):
    """The rows of a fit file, without the groups checked apart (never fitted on)."""
    return [r for r in load_rows(path) if r["group"] not in APART]


# --- several parts (issue 19) ------------------------------------------------------------------------
# A result of several parts is scored by a second logistic model (stages/confidence.py: M0 .. M_RECALL) on the
# one-part model's logit z and four things that tell unions apart: three views or fewer (a union seen from
# three can agree with every silhouette and still be wrong in depth: a phantom leg, a bar's thickness), the
# position spread the cameras leave over the parts' size (thin parts), the number of parts, and the worst
# recall; then moved down by a margin M_MARGIN so that it reaches 0.5 only above every row whose union IoU is
# under 0.85, scored by the fit on all rows and by the fit without that row's seed set (the issue asks for
# both: an estimated P(IoU >= 0.9), and never 0.5 or more under 0.85 on scenes the model has not seen).
# Fitted (bench_parts.py --fit-from ROWS...) on the rows of several parts of the tuning seeds and the spent
# held-out sets, run with the method of the day; the rows are kept in confidence_parts_rows.json so that the
# shipped constants are reproduced exactly; the figures are those of a fresh held-out range.

PARTS_ROWS = Path(__file__).with_name("confidence_parts_rows.json")
PARTS_TERMS = ("M0", "M_ONE", "M_FEW", "M_SPREAD", "M_PARTS", "M_RECALL")


def parts_design(row):
    """The union model's inputs (after the intercept) from a row's ``features`` and ``found_parts``
    (as ``confidence.parts_logit_from`` uses them)."""
    from stages.confidence import parts_design as design_of

    return design_of(row["features"], row["found_parts"])


def _parts_coefficients(rows, ridge):
    """(M0, M_ONE, M_FEW, M_SPREAD, M_PARTS, M_RECALL) rounded to ``DIGITS``: the ridge logistic fit."""
    from scipy.optimize import minimize

    X = np.array([parts_design(r) for r in rows], float)
    t = np.array([r["iou"] >= 0.9 for r in rows], float)
    mu, sd = X.mean(0), X.std(0) + 1e-9
    Z = (X - mu) / sd

    def nll(b):
        u = b[0] + Z @ b[1:]
        return float(np.sum(t * np.logaddexp(0, -u) + (1 - t) * np.logaddexp(0, u)) + ridge * np.sum(b[1:] ** 2))

    def grad(b):
        p = 1 / (1 + np.exp(-(b[0] + Z @ b[1:])))
        g = np.concatenate([[np.sum(p - t)], Z.T @ (p - t)])
        g[1:] += 2 * ridge * b[1:]
        return g

    b = minimize(nll, np.zeros(1 + X.shape[1]), jac=grad, method="BFGS",
                 options={"gtol": 1e-10, "maxiter": 1000}).x
    return [round(float(v), DIGITS) for v in [b[0] - np.sum(b[1:] * mu / sd), *(b[1:] / sd)]]


def _largest_wrong_logit(coef, rows):
    wrong = [r for r in rows if r["iou"] < 0.85]
    return max((coef[0] + float(np.dot(coef[1:], parts_design(r))) for r in wrong), default=-math.inf)


def fit_parts_model(rows, ridge=RIDGE):
    """(M0, M_ONE, M_FEW, M_SPREAD, M_PARTS, M_RECALL, M_MARGIN): the logistic fit of "union IoU >= 0.9"
    on ``parts_design`` (rows: dicts with ``iou``, ``features``, ``found_parts``, and ``set``, the seed set a
    row came from), ridge on the standardised coefficients, rounded to ``DIGITS``; and the margin, just above
    the largest logit given to a row under IoU 0.85 by the fit on all rows and by each fit without that row's
    set (what the model gives a wrong union it has not seen: a fresh set is such a set), to 0.01."""
    coef = _parts_coefficients(rows, ridge)
    top = _largest_wrong_logit(coef, rows)
    sets = sorted({r.get("set", "") for r in rows})
    for s in sets if len(sets) > 1 else []:
        fold = _parts_coefficients([r for r in rows if r.get("set", "") != s], ridge)
        top = max(top, _largest_wrong_logit(fold, [r for r in rows if r.get("set", "") == s]))
    margin = math.floor(top * 100) / 100 + 0.01 if math.isfinite(top) else 0.0   # just above the largest
    return (*coef, round(margin, 2))


def write_parts_rows(path, rows, sources):
    """The several-part rows (set, seed, family, condition, views, placement, found_parts, iou, features),
    with the seed sets or files they came from."""
    keys = ("set", "seed", "family", "condition", "views", "placement", "found_parts", "iou", "features")
    keep = [{k: r[k] for k in keys} for r in rows if r.get("found_parts", 0) > 1 and "features" in r]
    Path(path).write_text(json.dumps({"sources": list(sources), "ridge": RIDGE, "rows": keep}, indent=1) + "\n")
