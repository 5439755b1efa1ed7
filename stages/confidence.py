"""How far a planner can trust a reconstruction: the "quality" block of superquadric.json.

Per view, the superquadric's projected outline (seen from the refinement's
corrected camera pose) is compared with the silhouette:

- ``view_iou``: intersection over union of the two;
- ``view_recall``: the share of the silhouette the projection covers (low: the
  view shows something the superquadric does not explain, a second part, an arm
  of an L, a neighbouring blob the segmentation merged);
- ``view_precision``: the share of the projection inside the silhouette (low:
  the superquadric reaches past this silhouette, as when the segmentation lost a
  shadowed part of the object in that view while the other views show it);

and ``view_coverage`` says how evenly the views see every direction (1 for
three mutually orthogonal views, 0.75 for two orthogonal ones, near 0 when all
look from nearly one direction; see ``view_coverage``).

``confidence`` is the estimated **probability that the volumetric IoU between
the superquadric and the true object is at least 0.9**. It is a logistic model
of four measurable things, times a factor for the position error (below),

    confidence = 1 / (1 + exp(-z)) (halved when view_coverage < 0.2)
    z = B0 + B_RECALL log(1 - worst recall + 0.001)
           + B_SECOND log(1 - second-worst view IoU + 0.001)   (the worst, for two views)
           + B_CAMERAS log(largest camera correction / its prior + 0.1)
           + B_TWO [two views]

fitted (``bench/bench_realistic.py --suite confidence --fit``, ridge 0.5, the
rows kept in ``bench/confidence_fit_rows.json``) on seeds 0-11 of the confidence
suite (``stages.sim.realistic_suite.confidence_case``: realistic scenes, poses
off by 0.5 deg, spoilt masks, one view's silhouette wrong, two views, grey and
white objects, objects no single superquadric describes). On those seeds: min
0.63 where the IoU is 0.95 or more (two-view and 0.5-deg scenes; the constants
fitted on an earlier pipeline gave 0.71 there, but could not be reproduced), max
0.14 on L-shapes and two parts, Spearman 0.75; of the scenes at 0.7-0.95, 90 %
reach IoU 0.9. Which seeds were used for what: ``bench/seeds.md``.

What each term says: a view the superquadric
does not explain (recall) means the object is not one superquadric or a blob was
merged, which spoils the fit; one view alone disagreeing otherwise (the second
worst still agreeing) is usually that view's segmentation, which the robust fit
ignores; cameras corrected far beyond their prior mean the object's position
is as uncertain; two views cannot tell a round cross-section from a square one.
With every view from nearly one direction the depth is not observable at all,
so the confidence is halved there whatever else agrees.

The result is multiplied by the chance that the position error the cameras
leave (which no view shows) keeps the IoU at 0.9 (``position_factor``): about 1
for anything more than a few centimetres thick at the usual distances, well
under 1 for a plate or a disc a few millimetres thick, whose IoU a millimetre of
position error halves. On the confidence suite's thin group (plates, discs, flat
bars 3-15 % as thick as long; CENTRE_K was chosen on seeds 0-23 and 600-611)
the fresh seeds 2000-2011 give a mean confidence of 0.46 where 50 % reach IoU
0.9. ``reconstruct`` warns below 0.5.

**Several parts** (a union): the one-part model ranks unions well but is not
calibrated on them, and silhouettes that agree to 0.98 do not certify a union's
shape (from three views a phantom leg or a bar's wrong thickness agrees with every
silhouette). A union is scored by a second logistic model,

    z_u = M0 + M_ONE z + M_FEW [three views or fewer] + M_SPREAD log(position spread + 0.001)
             + M_PARTS (parts - 2) + M_RECALL log(1 - worst recall + 0.001)
    confidence = 1 / (1 + exp(-(z_u - M_MARGIN)))   (halved when view_coverage < 0.2)

fitted (``bench/bench_parts.py --fit-from``, ridge 0.5, the rows kept in
``bench/confidence_parts_rows.json``) on the results of several parts of the
multi-part suite's tuning seeds and its spent held-out sets, and moved down by
M_MARGIN: just above the largest z_u given to a row whose union IoU is under 0.85,
by the fit on all rows or by the fit without that row's seed set (what the model
gives a wrong union it has not seen). So it is an estimate of P(IoU >= 0.9) on the
cautious side, which reaches 0.5 only where no simulated union that wrong did (the
issue asks for both). Its figures are those of a fresh held-out range (README).
"""

from __future__ import annotations

import math

import numpy as np

from stages.formats.superquadric_file import as_parts
from stages.geometry import superquadric as sq
from stages.geometry.masks import mask_iou
from stages.geometry.rasterize import fill_polygons
from stages.refine import DEFAULT_POSE_SIGMA, outline_polygon

WARN_BELOW = 0.5
# Several parts: a second logistic model (see parts_logit_from), fitted on the rows of several parts of the
# multi-part suite (bench/confidence_parts_rows.json; ``bench_parts.py --fit-from`` reproduces these), then moved
# down by M_MARGIN: just above the largest logit given to a row whose union IoU is under 0.85, by this fit or by
# the fit without that row's seed set, so that a union is "more likely than not" only where no simulated union
# that wrong was.
M0, M_ONE, M_FEW, M_SPREAD, M_PARTS, M_RECALL, M_MARGIN = -8.2564, 0.1053, -1.448, -1.4704, -0.6123, -1.7188, 4.14
IOU_SHIFT_MARGIN = 0.105   # a shift of 0.105 half-sizes along one axis leaves IoU 0.9
CENTRE_K = 0.5             # the position error per axis over the cameras' RMS pose sigma (see position_spread)
NARROW_BELOW = 0.2          # view coverage below which the depth is not observable (views within ~30 deg)
# the logistic model of P(IoU >= 0.9); fitted on the confidence suite's fit seeds (0-11), ridge 0.5, on the rows
# in bench/confidence_fit_rows.json (``bench_realistic.py --suite confidence --fit-from`` reproduces these; --fit
# reconstructs the seeds again). Refitted after the refinement's polish and bounded search: the constants shipped
# before (-8.2603, -1.3131, -0.9804, -1.3683, -2.3741) came from the pipeline of that time and could not be reproduced
B0, B_RECALL, B_SECOND, B_CAMERAS, B_TWO = -7.7336, -1.2118, -0.9733, -1.8173, -3.2136
MEANING = ("estimated probability that the volumetric IoU with the true object is at least 0.9 (a logistic model of "
           "the views' agreement, the camera corrections and the number of views, calibrated on simulated scenes "
           "with segmentation errors, pose errors, two views and objects no single superquadric describes); "
           "below 0.5 do not trust the result without another look")


def view_coverage(poses, centre):
    """(coverage in [0, 1], the least seen direction (3,)) of the viewing directions.

    A view sees the object's extent across its line of sight, not along it, so a
    direction u is seen by the views in proportion to sum_v (1 - (u . d_v)^2). Its
    minimum over u is V - s1^2 (s1 the largest singular value of the unit viewing
    directions d_v), reached along the mean viewing direction; normalised by its
    value for evenly spread views (2V/3) it is 1 for three mutually orthogonal
    views, 0.75 for two orthogonal ones, about 0.06 for two views 23 deg apart and
    0 when every view looks the same way.
    """
    d = np.array([centre - T[:3, 3] for T in poses], dtype=float)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    _, s, vt = np.linalg.svd(d, full_matrices=True)
    V = len(d)
    return float(np.clip((V - s[0] ** 2) / (2.0 * V / 3.0), 0.0, 1.0)), vt[0]


def view_overlap(x, mask, camera, world_from_camera, k=512):
    """(IoU, precision, recall) of the superquadric's projection against a silhouette mask.

    ``x`` (11,) or several parts (K, 11): the union's projection is the union of the
    parts' outlines."""
    proj = fill_polygons([outline_polygon(xk, camera, world_from_camera, k) for xk in as_parts(x)],
                         camera.width, camera.height)
    inter = np.count_nonzero(proj & mask)
    return (mask_iou(proj, mask), inter / max(np.count_nonzero(proj), 1), inter / max(np.count_nonzero(mask), 1))


def camera_ratio(refine_info):
    """The largest camera correction over its prior (0 without a refinement or a prior);
    ``refine_info`` a ``refine.RefineInfo`` or None."""
    if not refine_info or not refine_info.camera_prior:
        return 0.0
    prior = refine_info.camera_prior
    ratios = [c.angle_deg / max(prior[name].rotation_deg, 1e-9)
              for name, c in refine_info.camera_corrections.items() if name in prior]
    return float(max(ratios)) if ratios else 0.0


def logit_from(features):
    """z of the one-part logistic model (see the module docstring) on ``features``."""
    return (B0 + B_RECALL * math.log(1.0 - features["worst_recall"] + 1e-3)
            + B_SECOND * math.log(1.0 - features["second_worst_view_iou"] + 1e-3)
            + B_CAMERAS * math.log(features["camera_correction_ratio"] + 0.1)
            + B_TWO * float(features["views"] == 2))


def parts_design(features, parts):
    """The several-part model's inputs from ``features`` and the number of parts: the one-part logit, three
    views or fewer, log of the position spread, parts beyond two, log(1 - worst recall)."""
    return [logit_from(features), float(features["views"] <= 3),
            math.log(features.get("position_spread", 0.0) + 1e-3), float(parts - 2),
            math.log(1.0 - features["worst_recall"] + 1e-3)]


def parts_logit_from(features, parts):
    """z of the several-part model, before its margin (see M_MARGIN)."""
    return M0 + float(np.dot([M_ONE, M_FEW, M_SPREAD, M_PARTS, M_RECALL], parts_design(features, parts)))


def confidence_from(features, parts=1):
    """The model (see the module docstring) on ``features`` as ``quality_block`` records them; ``parts``
    more than one: the several-part model, less its margin (the position spread is one of its inputs)."""
    if parts > 1:
        z = parts_logit_from(features, parts) - M_MARGIN
    else:
        z = logit_from(features)
    p = 1.0 / (1.0 + math.exp(-max(min(z, 50.0), -50.0)))
    if features["view_coverage"] < NARROW_BELOW:
        p *= 0.5
    return p if parts > 1 else p * position_factor(features.get("position_spread", 0.0))


def position_factor(spread):
    """The chance that the object's position error alone keeps the IoU at 0.9 or more.

    Shifting a solid by d along an axis of half-size a leaves IoU = (2a - d) / (2a + d),
    0.9 at d = 0.105 a; over all three axes the IoU lost is about sum_i |d_i| / a_i.
    ``spread`` is the standard deviation of that sum (``position_spread``), so the
    chance is erf(0.105 / (sqrt(2) spread)): 1 for anything thick, and the reason a
    5 mm plate is not trusted as a 5 cm box is (a millimetre of camera position error,
    which no view shows, moves it by a fifth of its thickness).
    """
    if not spread > 0:
        return 1.0
    return math.erf(IOU_SHIFT_MARGIN / (math.sqrt(2.0) * spread))


def position_spread(x, poses, camera_prior=None):
    """The standard deviation of sum_i |d_i| / a_i for the position error d the cameras leave.

    Each camera's pose prior (``camera_prior``: view name -> ``refine.CameraPrior``, the
    refinement's; else the default 0.2 deg / 0.2 %)
    moves what it sees by sigma_v = sqrt((rotation sigma * distance)^2 + shift
    sigma^2); the object's position per axis is off by about CENTRE_K * RMS(sigma_v)
    (measured on the realistic suite: 0.35-0.45 of it per axis, from the centre
    error alone; 0.5 covers the thickness error that comes with it).
    """
    a = np.maximum(np.asarray(x[0:3], float), 1e-12)
    centre = np.asarray(x[8:11], float)
    dists = [float(np.linalg.norm(np.asarray(T)[:3, 3] - centre)) for T in poses]
    prior = camera_prior or {}
    if prior and len(prior) == len(dists):
        sig = [math.hypot(math.radians(p.rotation_deg) * d, p.shift) for p, d in zip(prior.values(), dists)]
    else:
        deg, fraction = DEFAULT_POSE_SIGMA
        sig = [d * math.hypot(math.radians(deg), fraction) for d in dists]
    return float(CENTRE_K * math.sqrt(np.mean(np.square(sig))) * math.sqrt(np.sum(1.0 / a ** 2)))


def union_position_spread(X, poses, camera_prior=None):
    """``position_spread`` of the union of the (K, 11) parts: shifting the union by d loses
    about sum_k (V_k / V) sum_i |d_i| / a_ki of its IoU, so the parts' spreads weighted by
    their volumes (one part: its own spread)."""
    X = as_parts(X)
    if len(X) == 1:
        return position_spread(X[0], poses, camera_prior)
    w = np.array([sq.volume_of(x) for x in X])
    return float(sum(wk * position_spread(x, poses, camera_prior) for wk, x in zip(w / w.sum(), X)))


def union_centre(X):
    """(3,): the parts' centres weighted by their volumes (one part: its centre); where the
    views look from, for ``view_coverage``."""
    X = as_parts(X)
    if len(X) == 1:
        return X[0, 8:11]
    w = np.array([sq.volume_of(x) for x in X])
    return (w[:, None] * X[:, 8:11]).sum(axis=0) / w.sum()


def quality_block(x, masks, views, poses=None, refine_info=None):
    """The quality block for parameters x (11,), or several parts (K, 11), against the views'
    silhouettes (seen from ``poses``, default the views' own: the refinement's corrected ones);
    ``refine_info`` the ``refine.RefineInfo`` (its camera corrections and priors), or None.

    Several parts: each view's agreement is the union's projection's, the coverage is seen
    from ``union_centre``, the position spread is ``union_position_spread``; the confidence is
    the several-part model's (``confidence_from(features, parts)``)."""
    poses = poses if poses is not None else [v.world_from_camera for v in views]
    iou, prec, rec = {}, {}, {}
    for v, m, T in zip(views, masks, poses):
        iou[v.name], prec[v.name], rec[v.name] = (float(a) for a in view_overlap(x, m, v.camera, T))
    order = sorted(iou, key=iou.get)
    worst = order[0]
    coverage, weak_dir = view_coverage(poses, union_centre(x))
    features = {
        "worst_recall": min(rec.values()),
        "second_worst_view_iou": iou[order[1]] if len(order) > 2 else iou[worst],
        "camera_correction_ratio": camera_ratio(refine_info),
        "views": len(views),
        "view_coverage": coverage,
        "position_spread": union_position_spread(x, poses, refine_info.camera_prior if refine_info else None),
    }
    return {
        "view_iou": iou,
        "view_precision": prec,
        "view_recall": rec,
        "worst_view": worst,
        "worst_view_iou": iou[worst],
        "mean_view_iou": float(np.mean(list(iou.values()))),
        "view_coverage": coverage,
        "weakest_direction": weak_dir.tolist(),
        "features": features,
        "parts": len(as_parts(x)),
        "confidence": confidence_from(features, len(as_parts(x))),
        "meaning": MEANING if len(as_parts(x)) == 1 else MEANING + MULTI_PART_MEANING,
    }


MULTI_PART_MEANING = ("; several parts: a second model of the union's agreement, the number of views and parts and "
                      "the parts' thinness, calibrated on simulated multi-part scenes and cautious: 0.5 or more only "
                      "where no simulated union under IoU 0.85 was")


def quality_warnings(q):
    """Warnings a user should see for a quality block."""
    out = []
    d = ", ".join(f"{v:.2f}" for v in q["weakest_direction"])
    if q["view_coverage"] < NARROW_BELOW:
        out.append(f"the views do not span 3D (coverage {q['view_coverage']:.2f}): depth along ({d}) is weakly "
                   "constrained; add a view that looks across that direction")
    elif len(q["view_iou"]) == 2:
        out.append(f"only two views: depth along ({d}) is weakly constrained and a round cross-section looks like a "
                   "square one; add a third view")
    if q["confidence"] < WARN_BELOW:
        out.append(f"low confidence {q['confidence']:.2f} (the estimated chance that the IoU is 0.9 or better): "
                   f"{_low_confidence_reason(q)}")
    return out


def _low_confidence_reason(q):
    """Why a quality block's confidence is low, in the words of one superquadric or of several parts."""
    n = int(q.get("parts", 1))
    rec = q.get("view_recall") or {}
    low = min(rec, key=rec.get) if rec else q["worst_view"]
    agree = (not rec or rec[low] >= 0.97) and q["worst_view_iou"] >= 0.97
    if n > 1 and agree:
        v = len(q.get("view_iou") or {})
        return (f"the views agree with the {n} parts (IoU {q['worst_view_iou']:.3f} at worst), but "
                + (f"{v} views leave a union ambiguous (a part can agree with every silhouette and be wrong in depth "
                   "or thickness); five views or more make it surer" if v <= 3 else
                   "unions like this one were often wrong in simulation (thin or many parts)")
                + "; look at the parts in the report")
    if rec and rec[low] < 0.97:
        what = "the parts explain: a part may be missing" if n > 1 else (
            "the superquadric explains: the object may not be a single superquadric (an L, two parts, a handle)")
        return (f"the silhouette of view {low!r} holds {100 * (1 - rec[low]):.0f}% more than {what}, or the "
                "segmentation merged something into it")
    what = (f"the {n} parts only at IoU {q['worst_view_iou']:.3f}; a part may be missing or misplaced" if n > 1 else
            f"the superquadric only at IoU {q['worst_view_iou']:.3f}; the object may not be a single superquadric")
    return f"view {q['worst_view']!r} agrees with {what} (or its silhouette is wrong)"
