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
# A result of several parts keeps the one-part model's inputs (the union's views' agreement, the camera
# corrections, the number of views) but not its calibration: the union is scored on the same features by a
# second logistic fit on the one-part model's z (Platt scaling: two constants, MULTI_A + MULTI_B z), fitted
# on the multi-part suite's tuning seeds (bench_parts.py --seeds tuning --json ROWS, the rows of several
# parts kept in confidence_parts_rows.json) so that its figures on the held-out seeds are not fitted on.

PARTS_ROWS = Path(__file__).with_name("confidence_parts_rows.json")


def fit_parts_model(rows, ridge=RIDGE):
    """(MULTI_A, MULTI_B) rounded to ``DIGITS``: the logistic fit of "union IoU >= 0.9" on the one-part
    model's logit ``z`` (rows: dicts with ``iou`` and ``logit``), ridge on the standardised slope."""
    from scipy.optimize import minimize

    z = np.array([r["logit"] for r in rows], float)
    t = np.array([r["iou"] >= 0.9 for r in rows], float)
    mu, sd = z.mean(), z.std() + 1e-9
    Z = (z - mu) / sd

    def nll(b):
        u = b[0] + b[1] * Z
        return float(np.sum(t * np.logaddexp(0, -u) + (1 - t) * np.logaddexp(0, u)) + ridge * b[1] ** 2)

    def grad(b):
        p = 1 / (1 + np.exp(-(b[0] + b[1] * Z)))
        return np.array([np.sum(p - t), Z @ (p - t) + 2 * ridge * b[1]])

    b = minimize(nll, np.zeros(2), jac=grad, method="BFGS", options={"gtol": 1e-10, "maxiter": 1000}).x
    return round(float(b[0] - b[1] * mu / sd), DIGITS), round(float(b[1] / sd), DIGITS)


def write_parts_rows(path, rows, seeds):
    """The several-part rows (seed, family, condition, views, placement, found_parts, iou, features, logit)."""
    keys = ("seed", "family", "condition", "views", "placement", "found_parts", "iou", "features", "logit")
    keep = [{k: r[k] for k in keys} for r in rows if r.get("found_parts", 0) > 1 and "features" in r]
    Path(path).write_text(json.dumps({"seeds": list(seeds), "ridge": RIDGE, "rows": keep}, indent=1) + "\n")
