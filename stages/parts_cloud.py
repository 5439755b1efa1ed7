"""Several superquadric parts fitted to a cloud alone: ``shapesil fit CLOUD.ply --parts auto|N`` (issue 19).

``stages/parts.py`` decides the number of parts against the silhouettes; without
views only the points can decide. The chain, for both kinds of cloud
(``fit --cloud hull|surface``), starts from the kind's own one-part fit:

1. **Gate** (so a one-part object costs next to nothing). A *hull* cloud (carved:
   points on the visual hull, a closed surface) goes on only when its points lie
   deeper inside their convex hull than ``--parts-concavity`` (``parts.hull_concavity``'s measure:
   the visual hull of a convex object is convex). A *surface* cloud (a depth
   camera's points, one-sided or from several viewpoints, noisy, with strays) goes
   on only when the one part leaves at least ``--parts-gain-abs`` of its points
   unexplained (farther than ``tau`` from its surface, after setting isolated
   points aside): with fewer, the rule below could never accept a second part.
2. **Pieces** (EMS hierarchical's "split where one superquadric fits badly").
   *Hull*: the solid the carved cloud bounds is put on a voxel grid (``--parts-voxels``
   along its longest side, at most ``CLOUD_VOXELS``): the carve's cloud is star-shaped
   about its sphere's centre (the PLY header's ``carve.sphere_centre``), so a voxel is
   inside when it is nearer that centre than the point whose ray is nearest in
   direction (a carved cloud is too sparse in places for its surface to be closed and
   filled on a grid). ``parts.hull_pieces`` cuts that solid into convex pieces exactly
   as it cuts the silhouettes' visual hull; a carved cloud's copies of one point (rays
   shrunk all the way to the centre) count once. *Surface*: the cleaned points are split
   recursively by the plane (across one of the piece's principal or the grid's
   axes) that leaves the least concavity on its two sides (the points' depth,
   beyond the noise, inside each side's convex hull: a piece one superquadric
   describes has its points on its convex hull), the most concave piece first.
   For each number of pieces K there is one partition.
3. **Parts from pieces.** Every point goes to its piece, each piece is fitted with
   the kind's own fitter (``fit.fit_points``, ``fit_surface.fit_surface_points``
   with the sensors' viewpoints), then every point goes to the part whose surface
   is nearest and the parts are refitted, ``REASSIGN_ROUNDS`` times; a part left
   with too few points is dropped.
4. **Model selection** (the views path's rule, on the cloud's own evidence). The
   disagreement of a set of parts is, for a hull cloud, 1 - IoU of their union
   against the filled occupancy grid, and for a surface cloud the fraction of the
   cleaned points farther than ``tau`` (3 noise sigmas plus half the points'
   spacing) from the union's surface whose neighbours mostly are too (a stray point
   near the surface is not a missing part). K parts replace fewer only when the
   disagreement falls by at least ``--parts-gain`` of its value *and* by at least
   ``--parts-gain-abs``, and the Bayesian information criterion of the robust
   (soft-L1) point-to-surface distances of the union (11 parameters a part)
   prefers them; fewer parts that agree as well win; the search stops after two
   numbers of parts in a row that did not help, or at ``--max-parts``.

The distance of a point to a part is the surface fit's first-order distance
(``fit_surface.distance_terms``: the radial distance times the cosine to the
normal), to the union the smallest over its parts (the union's signed distance
outside it). A support plane is not given to the parts' surface fits: only some
parts of an object touch the table, and the fit would rest every part on it.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from stages.errors import ShapesilError
from stages.fit_surface import distance_terms
from stages.geometry import superquadric as sq
from stages.parts import PartsDecision, PartsOptions, VoxelHull, bic, hull_concavity, hull_pieces, rule_step

log = logging.getLogger("shapesil")

REASSIGN_ROUNDS = 2          # point reassignments (and refits) after the pieces' first fits
SAMPLE = 1200                # cleaned points that score a surface cloud's parts (seeded subsample)
NEIGHBOURS = 8               # neighbours of the isolation test
ISOLATION = 2.5              # a point whose k-th neighbour is this many times further than typical is a stray
MIN_PART_FRACTION = 0.03     # a part keeps at least this fraction of the points (and 20), else it is dropped
CLOUD_VOXELS = 32            # a carved cloud's solid is cut on at most this many voxels along its longest side
CUT_QUANTILES = np.linspace(0.15, 0.85, 8)


# --- distances -----------------------------------------------------------------------------------

def part_distance(x, points):
    """(N,) signed distance (first order, positive outside) of (N, 3) points to the superquadric x (11,)."""
    x = np.asarray(x, float)
    dr, c, _ = distance_terms(np.asarray(points, float), sq.rotation(x), np.log(np.maximum(x[0:3], 1e-12)),
                              np.clip(x[3:5], 1e-3, None), x[8:11], jac=False)
    return c * dr


def union_distance(X, points):
    """(N,) signed distance of the points to the union of the (K, 11) parts X, and (N,) the nearest part's index.

    The union's distance is the smallest of the parts' (exact outside, a bound inside);
    the nearest part is the one whose surface is closest (smallest absolute distance)."""
    D = np.stack([part_distance(x, points) for x in np.atleast_2d(X)])
    return D.min(axis=0), np.abs(D).argmin(axis=0)


def _robust_bic(d, scale, n_parts):
    return bic(np.asarray(d) / max(scale, 1e-300), 11 * n_parts)


# --- the hull cloud: its occupancy grid ----------------------------------------------------------------

def hull_occupancy(points, voxels=48, centre=None, pad=0.1):
    """The solid a carved cloud bounds, on a voxel grid (``voxels`` along its longest side): a VoxelHull.

    The carve shrinks each ray of a sphere towards its centre to the visual hull, so
    its cloud is star-shaped about that centre (``centre``, (3,): the PLY header's
    ``carve.sphere_centre``; default the middle of the cloud's box): a voxel is inside
    when it is nearer the centre than the point whose ray from the centre is nearest
    in direction. (A carved cloud is too sparse in places for its surface to be
    closed and filled on a grid.)"""
    P = np.asarray(points, float)
    lo, hi = P.min(axis=0), P.max(axis=0)
    c = 0.5 * (lo + hi) if centre is None else np.asarray(centre, float)
    span = float((hi - lo).max())
    size = max(span / voxels, 1e-12)
    lo, hi = lo - pad * span, hi + pad * span
    n = np.maximum(np.ceil((hi - lo) / size).astype(int), 1)
    origin = lo + 0.5 * size
    hull = VoxelHull(np.zeros(tuple(n), bool), origin, size)
    G = _grid_centres(hull)
    r = np.linalg.norm(P - c, axis=1)
    keep = r > 1e-12 * span
    tree = cKDTree((P[keep] - c) / r[keep, None])
    g = G - c
    s = np.linalg.norm(g, axis=1)
    nearest = tree.query(g / np.maximum(s, 1e-300)[:, None])[1]
    hull.occupied[...] = (s <= r[keep][nearest]).reshape(hull.occupied.shape)
    return hull


def _grid_centres(hull):
    idx = np.indices(hull.occupied.shape).reshape(3, -1).T
    return hull.centres(idx)


def _hull_disagreement(X, hull, centres):
    inside = sq.union_contains(X, centres)
    occ = hull.occupied.ravel()
    union = np.count_nonzero(inside | occ)
    return 1.0 - (np.count_nonzero(inside & occ) / union if union else 0.0)


# --- the surface cloud: cleaned sample, noise, and its concavity cuts ---------------------------------------

def clean_sample(points, n=SAMPLE, seed=0, k=12):
    """The cloud a surface cloud's parts are scored on: a seeded subsample of up to ``n`` points without
    the isolated ones (strays: their ``NEIGHBOURS``-th neighbour ``ISOLATION`` times further than typical).
    Returns (S (M, 3), neighbours (M, k) indices into S, the median distance to the nearest neighbour,
    the noise: the median smallest principal spread of the neighbourhoods)."""
    P = np.asarray(points, float)
    S = P if len(P) <= n else P[np.sort(np.random.default_rng(seed).choice(len(P), n, replace=False))]
    k = min(k, len(S) - 1)
    dist, nb = cKDTree(S).query(S, k + 1)
    rk = dist[:, min(NEIGHBOURS, k)]
    keep = rk <= ISOLATION * np.median(rk)
    if keep.sum() < 20:
        keep[:] = True
    Q = S[nb[keep]] - S[nb[keep]].mean(axis=1, keepdims=True)
    vals = np.linalg.eigvalsh(np.einsum("mki,mkj->mij", Q, Q) / (k + 1))
    # the kept points' neighbours, renumbered among the kept (a stray neighbour stands for its point itself)
    new = np.cumsum(keep) - 1
    own = np.arange(len(S))[keep]
    nbk = np.where(keep[nb[keep, 1:]], new[nb[keep, 1:]], new[own][:, None])
    return (S[keep], nbk, float(np.median(dist[keep, 1])), float(math.sqrt(max(np.median(vals[:, 0]), 1e-24))))


def unexplained(d, tau, nb):
    """(M,) bool: the points farther than ``tau`` from the surface whose neighbours (``nb`` (M, k)) mostly
    are too: a piece of surface the parts miss, not a stray point near the surface."""
    far = np.abs(d) > tau
    return far & (far[nb].mean(axis=1) >= 0.5)


def concavity_mass(Q, tau, cap=500):
    """How much of the (M, 3) points lies deeper than ``tau`` inside their own convex hull: sum of depth - tau."""
    if len(Q) < 8:
        return 0.0
    H = Q if len(Q) <= cap else Q[np.random.default_rng(0).choice(len(Q), cap, replace=False)]
    try:
        h = ConvexHull(H)
    except QhullError:
        return 0.0
    depth = -(Q @ h.equations[:, :3].T + h.equations[:, 3]).max(axis=1)
    return float(np.maximum(depth - tau, 0.0).sum())


def _best_point_cut(Q, tau, min_points):
    """The plane cut of the points Q (across a principal or grid axis, at a quantile) that leaves the least
    concavity on its two sides: (mass, (mask of one side)) or None."""
    c = Q.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((Q - c).T))
    best = None
    for axis in np.vstack([vecs.T, np.eye(3)]):
        s = (Q - c) @ axis
        for q in CUT_QUANTILES:
            side = s <= np.quantile(s, q)
            if min(side.sum(), (~side).sum()) < min_points:
                continue
            m = concavity_mass(Q[side], tau) + concavity_mass(Q[~side], tau)
            if best is None or m < best[0]:
                best = (m, side)
    return best


def surface_pieces(S, tau, max_parts, forced=False):
    """Partitions of the cleaned points S (M, 3) by recursive concavity cuts: a list whose entry K-1
    (when present) is a list of K index arrays into S."""
    min_points = max(20, int(MIN_PART_FRACTION * len(S)))
    pieces = [np.arange(len(S))]
    out = [list(pieces)]
    masses = [concavity_mass(S[pieces[0]], tau)]
    while len(pieces) < max_parts:
        order = np.argsort(masses)[::-1]
        done = False
        for i in order:
            if masses[i] <= 0 and not forced:
                break
            cut = _best_point_cut(S[pieces[i]], tau, min_points)
            if cut is None:
                continue
            a, b = pieces[i][cut[1]], pieces[i][~cut[1]]
            pieces = pieces[:i] + pieces[i + 1:] + [a, b]
            masses = masses[:i] + masses[i + 1:] + [concavity_mass(S[a], tau), concavity_mass(S[b], tau)]
            done = True
            break
        if not done:
            break
        out.append(list(pieces))
    return out


# --- parts from pieces ---------------------------------------------------------------------------------

def fit_assigned(points, labels, fit_one, rounds=REASSIGN_ROUNDS, keep=False):
    """Fit one part to each label's points, then reassign every point to the nearest part and refit,
    ``rounds`` times; with ``keep`` (a forced count) a reassignment that would leave a part too few
    points is not made. Returns ((K, 11) parts, (N,) labels, fits made)."""
    P = np.asarray(points, float)
    min_points = max(20, int(MIN_PART_FRACTION * len(P)))
    X, fits = None, 0
    for r in range(rounds + 1):
        X = []
        for k in np.unique(labels):
            own = labels == k
            if own.sum() < min_points:
                continue
            X.append(fit_one(P[own])[0])
            fits += 1
        if not X:
            raise ShapesilError("no part kept enough points")
        X = np.array(X)
        if r == rounds or len(X) == 1:
            break
        new = union_distance(X, P)[1]
        if (r and np.array_equal(new, labels)) or (keep and np.bincount(new, minlength=len(X)).min() < min_points):
            break
        labels = new
    return X, union_distance(X, P)[1], fits


def _selection_rule(opt, forced, kind):
    if forced:
        return f"forced: --parts {forced}"
    what = ("1 - IoU of the union against the filled hull (voxels)" if kind == "hull" else
            "the fraction of the cleaned points farther than tau from the union's surface, with most of their neighbours")
    return (f"auto: K parts replace fewer only when the disagreement ({what}) falls by >= {opt.gain:.0%} of its "
            f"value and by >= {opt.gain_abs:g}, and the BIC of the robust point-to-surface distances (11 parameters "
            "a part) prefers them; fewer parts that agree as well win")


def choose_cloud_parts(points, x1, kind, fit_one, options=None, progress=None, centre=None):
    """The parts that describe a cloud without views: from its one-part fit ``x1`` (11,).

    Parameters
    ----------
    points : (N, 3) float64
        The cloud (world frame).
    x1 : (11,) float64
        The kind's one-part fit of the whole cloud.
    kind : str
        "hull" (a carved cloud: points on the visual hull) or "surface" (points on the object's surface).
    fit_one : callable
        ``fit_one(points) -> (x (11,), info)``: the kind's fitter (the same options as ``x1``'s).
    options : PartsOptions, optional
        --parts, --max-parts, --parts-concavity, --parts-voxels, --parts-split-convexity,
        --parts-gain, --parts-gain-abs (default: the defaults).
    progress : callable, optional
        ``progress(message)`` hears of each number of parts tried.
    centre : (3,) float64, optional
        A hull cloud's carve centre (the PLY header's ``carve.sphere_centre``); default the
        middle of the cloud's box.

    Returns
    -------
    PartsDecision
        ``parts`` (K, 11) and ``info`` (the ``fit.parts`` block: rule, every candidate, the choice).
    """
    opt = options or PartsOptions()
    t0 = time.perf_counter()
    forced = opt.count()
    one = np.asarray(x1, float)[None]
    info = {"rule": _selection_rule(opt, forced, kind), "options": asdict(opt), "cloud_kind": kind,
            "method": ("filled hull cut into convex pieces" if kind == "hull" else "recursive concavity cuts") +
                      f", each piece fitted by the {kind} fit, points reassigned to the nearest part"}
    if forced == 1:
        info.update(chosen=1, reason="forced")
        return PartsDecision(one, info)
    P = np.asarray(points, float)
    scoring = (_hull_scoring(P, opt, forced, centre, info) if kind == "hull"
               else _surface_scoring(P, one, opt, forced, info))
    if scoring is None:   # the gate: one part, and why, is in info
        info["time_s"] = time.perf_counter() - t0
        return PartsDecision(one, info)
    best, tried, fits = _search_counts(one, scoring, fit_one, opt, forced, progress or (lambda message: None))
    if forced and len(best[0]) != forced:
        raise ShapesilError(f"--parts {forced}: the cloud gave no {forced} parts (tried up to "
                            f"{max((t.get('parts', 1) for t in tried), default=1)})")
    n = len(best[0])
    info.update(chosen=n, tried=tried, fits=fits, time_s=time.perf_counter() - t0, **scoring.pieces_info,
                reason="forced" if forced else ("one superquadric explains the cloud as well" if n == 1
                                                else f"{n} parts agree clearly better"))
    log.info("parts (cloud): %d chosen (%s; tried %s), %.0f ms", n, info["reason"],
             ", ".join(f"{t['parts']}: {t['disagreement']:.3f}" for t in tried if "parts" in t), 1000 * info["time_s"])
    return PartsDecision(best[0], info)


@dataclass
class _Scoring:
    """How a kind of cloud scores candidate parts: the disagreement of (K, 11) parts, the
    partitions of the cloud for each number of pieces, the points' owners under a partition,
    the points the BIC is taken on (``S``) and its distance scale, what the info records, and
    the points the parts are fitted to (a hull cloud's once each)."""
    disagree: object
    partitions: list
    labels_of: object
    S: np.ndarray
    scale: float
    pieces_info: dict
    points: np.ndarray


def _hull_scoring(P, opt, forced, centre, info):
    """The hull kind's ``_Scoring``, or None (recorded in ``info``) when the gate keeps one part."""
    info["concavity"] = conc = hull_concavity(P)
    if forced is None and conc < opt.concavity:
        info.update(chosen=1, reason=f"the hull cloud is convex (concavity {conc:.3f} < {opt.concavity:g})")
        return None
    # a ray the carve shrank all the way lands on the sphere's centre: many copies of one point that is on
    # no surface; each point counts once
    P = np.unique(P, axis=0)
    hull = hull_occupancy(P, min(opt.voxels, CLOUD_VOXELS), centre)
    centres = _grid_centres(hull)

    def labels_of(part_list):
        owner = np.concatenate([np.full(len(p), k) for k, p in enumerate(part_list)])
        tree = cKDTree(hull.centres(np.concatenate(part_list)))
        return owner[tree.query(P)[1]]

    return _Scoring(lambda X: _hull_disagreement(X, hull, centres),
                    hull_pieces(hull, forced or opt.max_parts, 1.01 if forced else opt.split_convexity),  # forced: cut any piece
                    labels_of, P, hull.size, {"voxel_size": hull.size, "filled_voxels": int(hull.occupied.sum())}, P)


def _surface_scoring(P, one, opt, forced, info):
    """The surface kind's ``_Scoring``, or None (recorded in ``info``) when the gate keeps one part."""
    S, nb, spacing, noise = clean_sample(P)
    tau = 3.0 * noise + 0.5 * spacing
    pieces_info = {"tau": tau, "noise": noise, "spacing": spacing, "scored_points": int(len(S))}

    def disagree(X):
        return float(np.mean(unexplained(union_distance(X, S)[0], tau, nb)))

    e1 = disagree(one)
    info["unexplained"] = e1
    if forced is None and e1 < opt.gain_abs:
        info.update(chosen=1, reason=f"one part leaves {e1:.3f} of the points unexplained (< --parts-gain-abs "
                                     f"{opt.gain_abs:g}: no second part could pass the rule)", **pieces_info)
        return None
    tree_s = cKDTree(S)

    def labels_of(part_list):
        owner = np.empty(len(S), int)
        for k, p in enumerate(part_list):
            owner[p] = k
        return owner[tree_s.query(P)[1]]

    return _Scoring(disagree, surface_pieces(S, tau, forced or opt.max_parts, forced=bool(forced)), labels_of, S,
                    max(noise, 1e-12), pieces_info, P)


def _search_counts(one, sc, fit_one, opt, forced, say):
    """Fit K = 2, 3, ... pieces of the cloud and weigh each by ``parts.rule_step``; returns
    (best (parts, disagreement, BIC), every candidate tried, the number of fits)."""
    e1 = sc.disagree(one)
    best = (one, e1, _robust_bic(union_distance(one, sc.S)[0], sc.scale, 1))
    tried = [{"parts": 1, "disagreement": e1, "bic": best[2]}]
    misses, fits = 0, 0
    for k in range(2, (forced or opt.max_parts) + 1):
        start = sc.partitions[k - 1] if k - 1 < len(sc.partitions) else None
        if misses >= 2 or start is None:
            break
        try:
            X, _, n_fit = fit_assigned(sc.points, sc.labels_of(start), fit_one, keep=bool(forced))
        except (ShapesilError, ArithmeticError, np.linalg.LinAlgError) as e:
            # a piece too small or too odd for its fit (the surface fit's volume term overflows on a blob's
            # fragment): this count has no candidate
            tried.append({"pieces": k, "failed": f"{type(e).__name__}: {e}"})
            if forced:
                raise ShapesilError(f"--parts {forced}: fitting {k} pieces of the cloud failed: {e}") from None
            misses += 1
            continue
        fits += n_fit
        ek = sc.disagree(X)
        bk = _robust_bic(union_distance(X, sc.S)[0], sc.scale, len(X))
        tried.append({"pieces": k, "parts": len(X), "disagreement": ek, "bic": bk})
        say(f"parts: {k} pieces -> {len(X)} parts, disagreement {ek:.3f}")
        # the BIC always asked: the clear fall that passes it was measured on silhouettes only
        best, misses = rule_step(best, (X, ek, bk), opt, forced, misses, clear=False)
    return best, tried, fits


def fit_cloud_parts(points, x, kind, meta, block, options, fit_options=None, surface_options=None, viewpoints=None,
                    progress=None):
    """``shapesil fit CLOUD`` without views: the parts of the cloud (``run_fit``'s one call).

    ``x`` (11,) is the kind's one-part result as ``run_fit`` writes it; ``block`` the
    fit block, which gains ``parts`` (the decision) and, for several parts, the method.
    Returns (x (11,) or (K, 11) parts largest first, block)."""
    from stages.fit import fit_points
    from stages.fit_surface import fit_surface_points

    opt = options.parts
    if opt.count() == 1:
        return x, block
    if kind == "hull":
        def fit_one(Q):
            return fit_points(Q, fit_options or options.fit)
    else:
        def fit_one(Q):
            return fit_surface_points(Q, viewpoints, None, surface_options)
    centre = ((meta or {}).get("carve") or {}).get("sphere_centre") if isinstance(meta, dict) else None
    decision = choose_cloud_parts(points, x, kind, fit_one, opt, progress, centre)
    block["parts"] = decision.info
    if len(decision.parts) == 1:
        return x, block
    X = np.array([sq.canonical(xk) for xk in decision.parts])
    X = X[np.argsort([-sq.volume_of(xk) for xk in X], kind="stable")]
    block["method"] += f" + {len(X)} parts (cloud split, each part fitted by the {kind} fit)"
    return X, block
