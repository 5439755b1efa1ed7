"""Fit a superquadric to points on an object's surface: a depth camera's cloud.

A depth camera sees only the side of the object that faces it, with noise along
each ray and stray points; two cameras see two such sides. The thesis's cost (in
``stages/fit.py``) is made for a carved visual hull and fits a larger solid that
merely contains such a cloud. This fit uses what a depth camera knows:

- **Distance to the surface.** The residual of point i is its distance to the
  superquadric, to first order: the radial distance ``|q| (1 - F^(-e1/2))`` (along
  the ray from the centre) times the cosine between that ray and the surface normal,
  which is ``2 (1 - F^(-e1/2)) / |grad log F^e1|`` (Sampson's distance for the
  function ``F^(e1/2) - 1``, homogeneous of degree one). Unlike the inside-outside
  value ``F^e1 - 1`` it is a length, equally strict along a long side and at an end.
- **An explicit outlier model** (as EMS, Liu et al. CVPR 2022): each point is on the
  surface with Gaussian noise (density ``N(d; sigma) / A`` per unit volume, A the
  area the cloud covers) or a stray point uniform in the cloud's bounding box
  (density ``1 / V``). EM alternates the posterior inlier probability of every point
  (E step), the outlier fraction and sigma, and a weighted least-squares fit (M step,
  Levenberg-Marquardt with an analytic Jacobian). Before that, points far from the
  others (their k-th neighbour ISOLATION times further than typical) or off the
  plane of their neighbours (OFF_SURFACE noise sigmas) are set aside, so the starts
  are not dragged; inside EM a point's influence falls to zero as its distance
  passes a few sigma.
- **Normals** estimated from each point's neighbours (the smallest principal axis of
  the neighbourhood) give the noise level, the candidate axes of the starts (a box's
  faces, a cylinder's axis) and the outside of a one-view cloud.
- **Free space.** With the sensor origins (``viewpoints``), the space between a
  sensor and what it measured is free, and so is every ray that met no object
  point: any part of the superquadric's surface that faces a sensor (a convex
  solid's front faces are exactly what the sensor sees) must lie within a tolerance
  of a measured point, else the sensor would have measured it. Surface seen at a
  grazing angle is exempt (sensors return few points there). So the solid can
  neither bulge towards a sensor nor reach sideways past what it saw.
- **The smallest solid.** What no sensor saw is bounded by a volume prior (its pull
  is ``volume_weight`` per point and unit of log volume): among the solids consistent
  with the visible surface and the free space the fit takes the smallest. A support
  plane (the object stands on it) puts the solid's lowest point on the plane.

Starts: the cloud's principal axes, the normals' principal axes and the dominant
normal directions (a box's faces); each is fitted on a few hundred points, the best
on the working set, and then EMS's similarity switch tries the solids a local search
cannot reach from it (another axis as z, the square/diamond dual of the cross
section); a common robust score decides. The cloud is centred and scaled to unit
size first (metres and millimetres behave the same); clouds larger than
``max_points`` are randomly subsampled to it (seeded), neighbourhoods are estimated
on a random ``BASE_FACTOR x working_points`` of it, and the fit works on about
``working_points`` of those, one per occupied voxel.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass

import numpy as np
from scipy.special import betaln, digamma

from stages.errors import ShapesilError
from stages.geometry import superquadric as sq
from stages.geometry.rotations import matrix_from_rotvec
from stages.stage_options import option

log = logging.getLogger("shapesil")

_TINY = 1e-12
QUICK_POINTS, QUICK_DIRECTIONS, QUICK_EM = 200, 100, (2, 6)   # each start: points, surface samples, (EM, LM) iterations
FULL_DIRECTIONS, FULL_EM = 300, (4, 6)                         # the best start on the working set
# a sensor returns few points from a surface seen at a grazing angle: the free-space term ignores model
# surface seen at cos < GRAZING_COS (81 deg) and ramps up to full weight over the next FACING_RAMP of cosine
GRAZING_COS, FACING_RAMP = 0.15, 0.35
MAX_OUTLIER_FRACTION = 0.9
# the support plane's residual (lowest point's height / sigma) weighs as much as this many sigmas on every point
PLANE_WEIGHT = 3.0
# a point is set aside as stray when its k-th neighbour is ISOLATION times further than typical, or when it lies
# OFF_SURFACE noise sigmas off the plane of its neighbours
ISOLATION, OFF_SURFACE = 2.5, 4.0
BASE_FACTOR = 4   # neighbourhoods are estimated on a random sample of BASE_FACTOR x working_points points
SCORE_CAP = 16.0
CLOUD_KINDS = ("auto", "hull", "surface")


@dataclass
class SurfaceFitOptions:
    SECTION = "surface"
    cloud: str = option("auto", "Kind of cloud: hull (carved: the thesis's cost), surface (points on the object's "
                        "surface, e.g. a depth camera's), auto (hull if carve wrote the cloud, else surface).",
                        flag="--cloud", choices=CLOUD_KINDS)
    e_min: float = option(0.05, "Surface fit: smallest exponent e1, e2.", prefixed=True, min=0.01, max=2.0)
    e_max: float = option(2.0, "Surface fit: largest exponent e1, e2.", prefixed=True, min=0.02, max=2.0)
    working_points: int = option(1000, "Surface fit: points the fit works on (a voxel grid reduces the cloud to "
                                 "about this many).", prefixed=True, min=100, max=100_000)
    max_points: int = option(200_000, "Surface fit: larger clouds are first subsampled at random to this many.",
                             prefixed=True, min=1000, max=100_000_000)
    neighbours: int = option(12, "Surface fit: neighbours per point for normals, noise and density.",
                             prefixed=True, min=5, max=100)
    outlier_ratio: float = option(0.1, "Surface fit: initial guess of the fraction of stray points (EM "
                                  "re-estimates it).", prefixed=True, min=0.0, max=0.9)
    free_space_weight: float = option(5.0, "Surface fit: weight of the free-space terms (needs viewpoints).",
                                      prefixed=True, min=0.0, max=1000.0)
    volume_weight: float = option(1.0, "Surface fit: weight of the smallest-solid prior.", prefixed=True,
                                  min=0.0, max=1000.0)


# --- the residual: distance to the surface ---------------------------------------------

def _logaddexp_softmax(a, b):
    """log(e^a + e^b) and the weights e^a / (e^a + e^b), e^b / (e^a + e^b), with one exp and one log1p."""
    x = np.exp(-np.abs(a - b))
    inv = 1.0 / (1.0 + x)
    big = a >= b
    wa = np.where(big, inv, x * inv)
    return np.maximum(a, b) + np.log1p(x), wa, 1.0 - wa


def distance_terms(P, R, la, e, t, jac=True):
    """Radial distance, Sampson factor and their pieces at (M, 3) points (normalised frame).

    State: rotation R (world_from_sq), log sizes la (3,), exponents e (2,), centre t (3,).
    Returns dr (M,) the signed radial distance |q| - r_surface (positive outside),
    c (M,) the cosine between the radial ray and the normal (dr * c is the distance
    to first order), n (M, 3) the outward normal direction in the local frame, and
    with ``jac`` J (M, 11): d dr / d delta for the step delta = [d la (3), d e (2),
    rotation increment w (3) (R <- R exp([w]x)), d t (3)]; exponents step in log e.
    """
    e1, e2 = float(e[0]), float(e[1])
    d = P - t
    q = d @ R
    nq = np.sqrt(np.einsum("ij,ij->i", q, q))
    lq = np.log(np.maximum(np.abs(q), _TINY))
    u = (2.0 / e2) * (lq[:, 0] - la[0])
    v = (2.0 / e2) * (lq[:, 1] - la[1])
    LA, su, sv = _logaddexp_softmax(u, v)          # log(e^u + e^v) and its two weights
    g = (e2 / e1) * LA
    h = (2.0 / e1) * (lq[:, 2] - la[2])
    L, sg, sh = _logaddexp_softmax(g, h)
    E = e1 * L                                  # log F^e1: homogeneous of degree 2 in q
    rs = np.exp(np.log(np.maximum(nq, _TINY)) - 0.5 * E)   # |q| F^(-e1/2): the surface along the ray
    dr = nq - rs
    k = np.empty((len(P), 3))
    k[:, 0], k[:, 1], k[:, 2] = 2.0 * sg * su, 2.0 * sg * sv, 2.0 * sh   # dE / d log|q_k|
    qs = np.where(np.abs(q) < _TINY, np.where(q < 0, -_TINY, _TINY), q)
    gq = k / qs                                  # dE / dq (outward normal direction)
    ng = np.sqrt(np.einsum("ij,ij->i", gq, gq))
    c = np.clip(2.0 / np.maximum(nq * ng, 2.0), 0.0, 1.0)
    if not jac:
        return dr, c, gq
    J = np.empty((len(P), 11))
    half = 0.5 * rs
    J[:, 0:3] = -half[:, None] * k
    J[:, 3] = (half * e1) * (L - (sg * g + sh * h))     # exponents step in log e
    J[:, 4] = (half * e2) * (sg * (LA - (su * u + sv * v)))
    J[:, 5] = half * (gq[:, 1] * q[:, 2] - gq[:, 2] * q[:, 1])   # (gq x q): d E / d w
    J[:, 6] = half * (gq[:, 2] * q[:, 0] - gq[:, 0] * q[:, 2])
    J[:, 7] = half * (gq[:, 0] * q[:, 1] - gq[:, 1] * q[:, 0])
    inv = 1.0 / np.maximum(nq, _TINY)
    J[:, 8:11] = -d * (inv * (1.0 - rs * inv))[:, None] - half[:, None] * (gq @ R.T)
    return dr, c, gq, J


def surface_samples(R, la, e, t, U, jac=True):
    """Points of the superquadric's surface along fixed local directions U (S, 3) (unit).

    Returns world points (S, 3), world outward unit normals (S, 3), area weights (S,)
    (the surface area each direction stands for, up to a constant) and with ``jac``
    the Jacobian (S, 3, 11) of the points for the step of :func:`distance_terms`.
    """
    dr, c, gq, J = distance_terms(U, np.eye(3), la, e, np.zeros(3))
    rs = 1.0 - dr                                 # |u| = 1
    s_loc = U * rs[:, None]
    n_loc = gq / np.linalg.norm(gq, axis=1, keepdims=True)
    area = rs * rs / np.maximum(c, 0.2)
    s_w = s_loc @ R.T + t
    n_w = n_loc @ R.T
    if not jac:
        return s_w, n_w, area, None
    Js = np.empty((len(U), 3, 11))
    Js[:, :, 0:5] = np.einsum("ab,ib,ik->iak", R, U, -J[:, 0:5])
    skew = np.zeros((len(U), 3, 3))   # d(R exp([w]x) s)/dw = R [-s]x
    skew[:, 0, 1], skew[:, 0, 2] = s_loc[:, 2], -s_loc[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = -s_loc[:, 2], s_loc[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = s_loc[:, 1], -s_loc[:, 0]
    Js[:, :, 5:8] = np.einsum("ab,ibk->iak", R, skew)
    Js[:, :, 8:11] = np.eye(3)
    return s_w, n_w, area, Js


def log_volume(la, e):
    """log of the closed-form volume and its gradient for the step of :func:`distance_terms`."""
    e1, e2 = float(e[0]), float(e[1])
    lv = math.log(2.0) + float(np.sum(la)) + math.log(e1 * e2) + betaln(e1 / 2, e1 + 1) + betaln(e2 / 2, e2 / 2 + 1)
    grad = np.zeros(11)
    grad[0:3] = 1.0
    grad[3] = e1 * (1 / e1 + 0.5 * digamma(e1 / 2) + digamma(e1 + 1) - 1.5 * digamma(1.5 * e1 + 1))
    grad[4] = e2 * (1 / e2 + 0.5 * digamma(e2 / 2) + 0.5 * digamma(e2 / 2 + 1) - digamma(e2 + 1))
    return lv, grad


def support_height(R, la, e, t, plane):
    """Signed distance from the support plane to the solid's lowest point (positive: above it)."""
    n_loc = (R.T @ plane[:3])[None, :]
    ee = np.minimum(e, 1.999)
    h = float(sq.support_local(n_loc, np.exp(la), ee)[0])
    return float(plane[:3] @ t + plane[3]) - h


def fibonacci_directions(n):
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    ph = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.column_stack([r * np.cos(ph), r * np.sin(ph), z])


# --- the cloud: working set, neighbourhoods, normals -----------------------------------

@dataclass
class Cloud:
    """The normalised cloud the fit works on."""

    P: np.ndarray           # (M, 3) working points (normalised)
    normals: np.ndarray     # (M, 3) unit normals (sign: see orient)
    spacing: float          # typical distance between working points
    sigma0: float           # noise estimate (normalised)
    views: np.ndarray       # (K, 3) viewpoints (normalised), maybe empty
    plane: np.ndarray | None  # (4,) support plane in the normalised frame
    bbox_volume: float      # volume of the cloud's bounding box (the outlier model's space)
    area: float             # surface area the inliers cover (the inlier model's density)
    v_ref: float            # log volume scale of the smallest-solid prior
    info: dict
    tree: object = None     # k-d tree of the working points


def voxel_reduce(P, target, rng):
    """Indices of about ``target`` points, one per occupied voxel, and each one's voxel count."""
    lo = P.min(axis=0)
    ext = np.maximum(P.max(axis=0) - lo, 1e-9)
    size = float(np.sqrt(np.sum(ext ** 2))) / math.sqrt(target)  # surface-like guess: count ~ (extent / size)^2
    order = rng.permutation(len(P))
    for _ in range(4):
        key = np.floor((P[order] - lo) / size).astype(np.int64)
        dims = key.max(axis=0) + 1
        flat = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
        _, first, counts = np.unique(flat, return_index=True, return_counts=True)
        ratio = len(first) / target
        if 0.8 <= ratio <= 1.25:
            break
        size *= math.sqrt(ratio)
    return order[first], counts, size


def prepare_cloud(points, viewpoints, plane, opt, rng):
    """Normalise, subsample, and estimate neighbourhoods of a surface cloud."""
    from scipy.spatial import cKDTree

    P_all = points
    centre = np.median(P_all, axis=0)
    scale = float(np.median(np.linalg.norm(P_all - centre, axis=1)))
    if not scale > 0:
        scale = float(np.sqrt(((P_all - centre) ** 2).sum(axis=1).mean()))
    if not scale > 0:
        raise ShapesilError("the point cloud has no extent (all points coincide)")
    Pn = (P_all - centre) / scale
    # neighbourhoods on a random sample of a few times the working size (density, normals, noise)
    base = rng.choice(len(Pn), size=BASE_FACTOR * opt.working_points, replace=False) \
        if len(Pn) > BASE_FACTOR * opt.working_points \
        else np.arange(len(Pn))
    B = Pn[base]
    tree = cKDTree(B)
    k = min(opt.neighbours, len(B) - 1)
    dist, nb = tree.query(B, k + 1)
    rk = dist[:, -1]
    Q = B[nb] - B[nb].mean(axis=1, keepdims=True)
    C = np.einsum("mki,mkj->mij", Q, Q) / (k + 1)
    vals, vecs = np.linalg.eigh(C)
    sigma0 = float(np.sqrt(max(np.median(vals[:, 0]), 1e-12)))
    off_plane = np.abs(np.einsum("ij,ij->i", Q[:, 0], vecs[:, :, 0]))   # the point from its neighbours' plane
    # stray: far from every other point, or off the surface its neighbours lie on (a point on the outline of
    # what the sensor saw has neighbours on one side only, so its neighbour distance alone would condemn it)
    isolated = (rk > ISOLATION * np.median(rk)) | (off_plane > OFF_SURFACE * sigma0)
    keep = np.flatnonzero(~isolated)
    if len(keep) < 20:
        keep = np.arange(len(B))
    if len(keep) > 1.5 * opt.working_points:
        sel, _, vsize = voxel_reduce(B[keep], opt.working_points, rng)
        keep = keep[sel]
    else:
        vsize = None
    W = B[keep]
    normals = vecs[keep, :, 0]
    # spacing of the working points: distance to their nearest working neighbour
    wt = cKDTree(W)
    sp = wt.query(W, 2)[0][:, 1]
    spacing = float(np.median(sp))
    area = float(len(W)) * spacing * spacing
    ext = Pn.max(axis=0) - Pn.min(axis=0)
    bbox_volume = float(np.prod(np.maximum(ext, 1e-6)))
    views = (np.asarray(viewpoints, float).reshape(-1, 3) - centre) / scale if viewpoints is not None and len(viewpoints) \
        else np.zeros((0, 3))
    nplane = None
    if plane is not None:  # n.x + d = 0 with x = centre + scale * y  ->  n.y + (d + n.centre) / scale = 0
        nplane = np.array([*plane[:3], (plane[3] + float(plane[:3] @ centre)) / scale])
    rms = float(np.sqrt(((W - W.mean(axis=0)) ** 2).sum(axis=1).mean()))
    v_ref = math.log(4.0 / 3.0 * math.pi * rms ** 3)
    info = {"points": int(len(P_all)), "working_points": int(len(W)),
            "isolated_fraction": float(isolated.mean()),
            "voxel": None if vsize is None else vsize * scale, "noise": sigma0 * scale, "spacing": spacing * scale}
    cloud = Cloud(W, normals, spacing, sigma0, views, nplane, bbox_volume, area, v_ref, info, wt)
    return cloud, centre, scale


def orient_normals(cloud, centre_guess=None):
    """Flip the normals outwards: towards the sensor (one viewpoint) or away from ``centre_guess``."""
    n, P = cloud.normals, cloud.P
    if len(cloud.views) == 1:
        s = np.einsum("ij,ij->i", n, cloud.views[0] - P)
    else:
        ref = P.mean(axis=0) if centre_guess is None else centre_guess
        s = np.einsum("ij,ij->i", n, P - ref)
    cloud.normals = n * np.where(s < 0, -1.0, 1.0)[:, None]


# --- the problem: residuals and their Jacobian ---------------------------------------------

@dataclass
class State:
    R: np.ndarray
    la: np.ndarray
    e: np.ndarray
    t: np.ndarray

    def step(self, delta, e_min, e_max):
        return State(self.R @ matrix_from_rotvec(delta[5:8]), self.la + delta[0:3],
                     np.clip(self.e * np.exp(np.clip(delta[3:5], -2.0, 2.0)), e_min, e_max),
                     self.t + delta[8:11])

    def params(self, centre, scale):
        return sq.from_pose(np.exp(self.la) * scale, self.e, self.R, self.t * scale + centre)


class Terms:
    """The cost of one M step: sum of squared residuals, weights held fixed.

    data: sqrt(p_i) c_i dr_i / sigma (p the inlier posterior, c the Sampson factor);
    unseen: for model surface samples facing a sensor, sqrt(w area) max(0, dist to the
    nearest point - tau) / sigma;
    volume: sqrt(lam V / V_ref); plane: the height of the solid's lowest point over the
    support plane / sigma (the object stands on it), weighted as PLANE_WEIGHT sigmas on
    every point.
    """

    def __init__(self, cloud, idx, p, c, sigma, opt, dirs, tree, tau, lv_ref=None):
        self.P = cloud.P[idx]
        self.s = np.sqrt(p) * c / sigma
        self.sigma = sigma
        self.cloud = cloud
        self.dirs, self.tree, self.tau = dirs, tree, tau
        n = len(idx)
        self.w_unseen = opt.free_space_weight * n / max(len(dirs), 1) if (dirs is not None and len(cloud.views)) else 0.0
        self.lam_v = opt.volume_weight * n
        self.lv_ref = lv_ref   # the volume term is lam V / V_ref: near V_ref its pull is that of lam log V
        self.w_plane = PLANE_WEIGHT * math.sqrt(n)

    def build(self, st, jac=True):
        """Residuals (and Jacobian) at ``st``; rows that are zero with a zero Jacobian are left out."""
        rs, Js = [], []
        out = distance_terms(self.P, st.R, st.la, st.e, st.t, jac)
        rs.append(self.s * out[0])
        if jac:
            Js.append(out[3] * self.s[:, None])
        if self.w_unseen > 0:
            sw, nw, area, _ = surface_samples(st.R, st.la, st.e, st.t, self.dirs, jac=False)
            facing = np.zeros(len(sw))
            for v in self.cloud.views:
                ray = v - sw
                cos = np.einsum("ij,ij->i", nw, ray) / np.linalg.norm(ray, axis=1)
                facing = np.maximum(facing, np.clip((cos - GRAZING_COS) / FACING_RAMP, 0.0, 1.0))
            idx = np.flatnonzero(facing > 0)
            if len(idx):
                dist, nn = self.tree.query(sw[idx])
                far = dist > self.tau
                idx, dist, nn = idx[far], dist[far], nn[far]
            if len(idx):
                wv = np.sqrt(self.w_unseen * facing[idx] * area[idx] / area.mean()) / self.sigma
                rs.append(wv * (dist - self.tau))
                if jac:
                    sw2, _, _, Jsw = surface_samples(st.R, st.la, st.e, st.t, self.dirs[idx])
                    dirv = (sw2 - self.tree.data[nn]) / np.maximum(dist, 1e-12)[:, None]
                    Js.append(np.einsum("ij,ijk->ik", dirv, Jsw) * wv[:, None])
        if self.lam_v > 0 and self.lv_ref is not None:
            lv, g = log_volume(st.la, st.e)
            rv = math.sqrt(self.lam_v) * math.exp(0.5 * (lv - self.lv_ref))
            rs.append(np.array([rv]))
            if jac:
                Js.append((0.5 * rv * g)[None, :])
        if self.cloud.plane is not None:   # the solid stands on the plane: its lowest point on it
            hgt = support_height(st.R, st.la, st.e, st.t, self.cloud.plane)
            rs.append(np.array([self.w_plane * hgt / self.sigma]))
            if jac:
                Js.append(self._plane_jac(st, hgt)[None, :])
        r = np.concatenate(rs)
        return (r, np.concatenate(Js)) if jac else r

    def _plane_jac(self, st, hgt, eps=1e-6):
        g = np.zeros(11)
        for k in range(11):
            d = np.zeros(11)
            d[k] = eps
            s2 = st.step(d, 1e-3, 10.0)
            g[k] = (support_height(s2.R, s2.la, s2.e, s2.t, self.cloud.plane) - hgt) / eps
        return self.w_plane * g / self.sigma


def levenberg_marquardt(terms, st, opt, iters, mu=1e-3, rtol=1e-4):
    """Minimise terms' sum of squares from ``st`` (Nielsen's damping); returns (state, cost, iterations).

    Stops after ``iters`` iterations, when a step lowers the cost by less than
    ``rtol`` of it (costs are in units of the noise, so less is noise), or when no
    step helps."""
    r, J = terms.build(st)
    cost = float(r @ r)
    nu = 2.0
    it = 0
    for it in range(1, iters + 1):
        A = J.T @ J
        b = J.T @ r
        D = np.maximum(np.diag(A), 1e-12)
        done = True
        for _ in range(12):
            try:
                delta = -np.linalg.solve(A + mu * np.diag(D), b)
            except np.linalg.LinAlgError:
                mu, nu = mu * nu, nu * 2.0
                continue
            pred = float(-delta @ b + mu * (delta * D) @ delta)
            cand = st.step(delta, opt.e_min, opt.e_max)
            r_n, J_n = terms.build(cand)
            cost_n = float(r_n @ r_n)
            rho = (cost - cost_n) / pred if pred > 0 else -1.0
            if np.isfinite(cost_n) and cost_n < cost and rho > 0:
                rel = (cost - cost_n) / max(cost, 1e-300)
                st, cost, r, J = cand, cost_n, r_n, J_n
                mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                done = rel < rtol
                break
            mu, nu = mu * nu, nu * 2.0
        if done:
            break
    return st, cost, it


# --- EM -------------------------------------------------------------------------------------

def posterior(cloud, idx, st, sigma, omega):
    """(p, c, d): inlier posteriors, Sampson factors and distances of the points ``idx``."""
    dr, c, gq = distance_terms(cloud.P[idx], st.R, st.la, st.e, st.t, jac=False)
    d = c * dr
    f_in = (1.0 - omega) * np.exp(-0.5 * (d / sigma) ** 2) / (math.sqrt(2.0 * math.pi) * sigma * cloud.area)
    f_out = omega / cloud.bbox_volume
    p = f_in / (f_in + f_out)
    return p, c, d, gq


def inlier_tree(cloud, p):
    """A k-d tree of the working points the model takes for surface (the free-space term's reference)."""
    from scipy.spatial import cKDTree

    keep = p > 0.5
    return cKDTree(cloud.P[keep] if keep.sum() >= 20 else cloud.P)


def em(cloud, idx, st, sigma, omega, opt, dirs, tau, outer, inner):
    """EM: posteriors (E), outlier fraction and sigma, then an LM fit of the weighted terms (M).

    Returns (state, sigma, omega, LM iterations, the inliers' k-d tree)."""
    iters = 0
    every = np.arange(len(cloud.P))
    subset = len(idx) < len(every)   # a quick run: the free-space reference is every working point
    tree = cloud.tree
    for _ in range(outer):
        if subset:
            p, c, d, _ = posterior(cloud, idx, st, sigma, omega)
        else:
            p, c, d, _ = posterior(cloud, every, st, sigma, omega)
            tree = inlier_tree(cloud, p)
        omega = float(np.clip(1.0 - p.mean(), 1e-3, MAX_OUTLIER_FRACTION))
        sigma = max(math.sqrt(float(np.sum(p * d * d) / max(p.sum(), 1e-9))), 0.5 * cloud.sigma0)
        terms = Terms(cloud, idx, p, c, sigma, opt, dirs, tree, tau, log_volume(st.la, st.e)[0])
        st_new, cost, it = levenberg_marquardt(terms, st, opt, inner)
        iters += it
        moved = np.abs(st_new.t - st.t).max() + np.abs(st_new.la - st.la).max() + np.abs(st_new.e - st.e).max()
        st = st_new
        if moved < 1e-4:
            break
    if not subset:
        tree = inlier_tree(cloud, posterior(cloud, every, st, sigma, omega)[0])
    return st, sigma, omega, iters, tree


def score(cloud, idx, st, opt, dirs, tree, tau, sigma):
    """A common robust score to compare solutions: truncated squared distances plus the other terms."""
    dr, c, _ = distance_terms(cloud.P[idx], st.R, st.la, st.e, st.t, jac=False)
    data = float(np.sum(np.minimum((c * dr / sigma) ** 2, SCORE_CAP)))
    terms = Terms(cloud, idx, np.zeros(len(idx)), np.ones(len(idx)), sigma, opt, dirs, tree, tau)
    rest = terms.build(st, jac=False)[len(idx):]
    prior = opt.volume_weight * len(idx) * (log_volume(st.la, st.e)[0] - cloud.v_ref)
    return data + float(rest @ rest) + prior


# --- starts ------------------------------------------------------------------------------------

def _right_handed(R):
    R = R.copy()
    if np.linalg.det(R) < 0:
        R[:, 0] = -R[:, 0]
    return R


def normal_modes(N, rng, cos_tol=math.cos(math.radians(20))):
    """Up to two dominant normal directions (unsigned), e.g. a box's most seen faces."""
    modes = []
    pool = N
    for _ in range(2):
        if len(pool) < 20:
            break
        cand = pool[rng.choice(len(pool), size=min(64, len(pool)), replace=False)]
        counts = (np.abs(pool @ cand.T) > cos_tol).sum(axis=0)
        m = cand[int(np.argmax(counts))]
        members = pool[np.abs(pool @ m) > cos_tol]
        if len(members) < 0.08 * len(N):
            break
        members = members * np.where(members @ m < 0, -1.0, 1.0)[:, None]
        m = members.mean(axis=0)
        m /= np.linalg.norm(m)
        if modes:
            m = m - modes[0] * (m @ modes[0])
            if np.linalg.norm(m) < 0.5:
                break
            m /= np.linalg.norm(m)
        modes.append(m)
        pool = pool[np.abs(pool @ m) < math.sin(math.radians(45))]
    return modes


def candidate_frames(cloud, rng):
    """Candidate rotations (columns: the superquadric's x, y, z): each axis set, every axis as z."""
    Pd, Nd = cloud.P, cloud.normals
    sets = []
    _, vecs = np.linalg.eigh(np.cov((Pd - Pd.mean(axis=0)).T))
    sets.append(("cloud axes", vecs))
    _, nvecs = np.linalg.eigh(Nd.T @ Nd)
    sets.append(("normal axes", nvecs))
    modes = normal_modes(Nd, rng)
    if len(modes) == 2:
        sets.append(("normal modes", np.column_stack([modes[0], modes[1], np.cross(modes[0], modes[1])])))
    frames, names = [], []
    for name, B in sets:
        for zi in range(1):
            xi, yi = [i for i in range(3) if i != zi]
            R = _right_handed(np.column_stack([B[:, xi], B[:, yi], B[:, zi]]))
            if any(abs(float(F[:, 2] @ R[:, 2])) > math.cos(math.radians(12)) and
                   np.all(np.abs(F.T @ R).max(axis=0) > math.cos(math.radians(12))) for F in frames):
                continue
            frames.append(R)
            names.append(f"{name}, z = axis {zi}")
    return frames, names


def start_state(cloud, R, e0):
    q = cloud.P @ R
    lo, hi = np.percentile(q, 2, axis=0), np.percentile(q, 98, axis=0)
    centre = R @ ((lo + hi) / 2)
    a = np.maximum((hi - lo) / 2, 0.05 * float((hi - lo).max()))
    return State(R, np.log(a), np.array([e0, e0]), centre)


def similar_states(st):
    """Solids like ``st`` that a local search cannot reach from it (EMS's similarity switch).

    Another axis as z (the exponents swapped: a superquadric with e1 = e2 looks alike
    along all three), and for every pair of near-equal sizes (ratio 0.6-1.4) the
    cross-section's dual: turned 45 degrees with e2 -> 2 - e2 and sizes scaled so the
    outline stays close.
    """
    out = []
    a = np.exp(st.la)
    frames = [("", st.R, a, st.e)]
    for k, perm in enumerate(([1, 2, 0], [2, 0, 1])):
        R = st.R[:, perm]
        ap = a[perm]
        ep = st.e[::-1].copy()
        out.append((f"z = axis {perm[2]}", State(R, np.log(ap), ep, st.t.copy())))
        frames.append((f"z = axis {perm[2]}, ", R, ap, ep))
    for label, R, ap, ep in frames[:1]:  # (the duals of the other axes' cross-sections were never better in tests)
        ratio = ap[0] / ap[1]
        if not 0.6 < ratio < 1.4:
            continue
        e2 = float(ep[1])
        f = (1 - math.sqrt(2)) * e2 + math.sqrt(2) if e2 <= 1 else (math.sqrt(2) / 2 - 1) * e2 + 2 - math.sqrt(2) / 2
        m = f * min(ap[0], ap[1])
        c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        out.append((f"{label}dual cross-section", State(R @ Rz, np.log(np.array([m, m, ap[2]])),
                                                         np.array([ep[0], min(max(2.0 - e2, 0.05), 2.0)]), st.t.copy())))
    return out


# --- the fit -------------------------------------------------------------------------------------

@dataclass
class Solution:
    state: State
    sigma: float
    omega: float
    score: float
    tree: object
    start: str


class Search:
    """Runs EM from starts at two sizes (a quick subset or every working point) and scores the results."""

    def __init__(self, cloud, opt, rng):
        self.cloud, self.opt = cloud, opt
        self.tau = 1.5 * cloud.spacing + 2.0 * cloud.sigma0   # the free-space term's tolerance
        self.sigma_s = max(cloud.sigma0, 0.25 * cloud.spacing)  # the score's noise unit
        n = len(cloud.P)
        self.idx = {"quick": np.sort(rng.choice(n, size=min(QUICK_POINTS, n), replace=False)), "full": np.arange(n)}
        self.dirs = {"quick": fibonacci_directions(QUICK_DIRECTIONS), "full": fibonacci_directions(FULL_DIRECTIONS)}
        self.iterations = 0

    def run(self, st, sigma, omega, size, name, outer=None):
        em_outer, em_inner = QUICK_EM if size == "quick" else FULL_EM
        st, sigma, omega, it, tree = em(self.cloud, self.idx[size], st, sigma, omega, self.opt, self.dirs[size],
                                        self.tau, outer or em_outer, em_inner)
        self.iterations += it
        return Solution(st, sigma, omega, self.score(st, size, tree), tree, name)

    def score(self, st, size, tree):
        return score(self.cloud, self.idx[size], st, self.opt, self.dirs[size], tree, self.tau, self.sigma_s)


def fit_surface_points(points, viewpoints=None, support_plane=None, options=None, progress=None):
    """Fit a superquadric to (N, 3) surface points; returns ((11,) params, info dict).

    viewpoints : (K, 3) sensor origins (world frame) or None;
    support_plane : (4,) [nx, ny, nz, d] (unit normal, object on the +n side) or None;
    progress : optional callback(message) told of each step.
    """
    say = progress or (lambda message: None)
    opt = options or SurfaceFitOptions()
    if opt.e_min >= opt.e_max:
        raise ShapesilError(f"surface fit: e_min ({opt.e_min:g}) must be below e_max ({opt.e_max:g})")
    t0 = time.perf_counter()
    P0 = np.asarray(points, dtype=float)
    if P0.ndim != 2 or P0.shape[1] != 3:
        raise ShapesilError(f"the point cloud must be (N, 3), got shape {P0.shape}")
    if len(P0) < 20:
        raise ShapesilError(f"fitting needs at least 20 points, got {len(P0)}")
    if not np.all(np.isfinite(P0)):
        raise ShapesilError("the point cloud contains NaN or infinite coordinates")
    rng = np.random.default_rng(0)
    subsampled = None
    if len(P0) > opt.max_points:
        subsampled = {"from": int(len(P0)), "to": int(opt.max_points), "rule": "uniform at random, seeded"}
        P0 = P0[np.sort(rng.choice(len(P0), opt.max_points, replace=False))]
        say(f"subsampled {subsampled['from']} points to {opt.max_points}")
    cloud, centre, scale = prepare_cloud(P0, viewpoints, support_plane, opt, rng)
    say(f"{len(cloud.P)} working points, {100 * cloud.info['isolated_fraction']:.1f} % isolated")
    orient_normals(cloud)
    search = Search(cloud, opt, rng)
    frames, names = candidate_frames(cloud, rng)
    trials = []
    for R, name in zip(frames, names):
        trials.append(search.run(start_state(cloud, R, 0.2 if name.startswith("normal modes") else 1.0),
                                 4.0 * search.sigma_s, opt.outlier_ratio, "quick", name))
        say(f"start {len(trials)}/{len(frames)} ({name})")
    trials.sort(key=lambda t: t.score)
    best = trials[0]
    finals = [search.run(best.state, best.sigma, best.omega, "full", best.start)]
    best = finals[0]
    # the similar solids (EMS's S step): another axis as z, and the square/diamond duals of near-equal pairs
    q_best = search.score(best.state, "quick", best.tree)
    switched, quick = [], []
    for name, cand in similar_states(best.state):
        q = search.run(cand, best.sigma, best.omega, "quick", name, outer=1)
        switched.append({"candidate": name, "score": float(q.score), "better": bool(q.score < q_best)})
        quick.append(q)
    say(f"{len(quick)} similar solids tried")
    q = min(quick, key=lambda q: q.score)
    if q.score < q_best:
        finals.append(search.run(q.state, q.sigma, q.omega, "full", f"{best.start}, then {q.start}"))
    best = min(finals, key=lambda f: f.score)
    st, sigma, omega = best.state, best.sigma, best.omega
    best_score, start, iters = best.score, best.start, search.iterations
    p = posterior(cloud, np.arange(len(cloud.P)), st, sigma, omega)[0]
    x = st.params(centre, scale)
    saturated = [n for n, v in (("e1", x[3]), ("e2", x[4])) if v <= opt.e_min + 1e-4 or v >= opt.e_max - 1e-4]
    info = {
        "method": "surface fit: distance to the surface, EM outlier model, free space, smallest solid; LM",
        "cost": float(best_score),
        "cost_units": "robust score (squared distances in noise sigmas, truncated at 3, plus the other terms)",
        "iterations": int(iters),
        "starts": [{"start": t.start, "score": float(t.score)} for t in trials],
        "similar_solids": switched,
        "start": start,
        "noise_sigma": float(sigma * scale),
        "outlier_fraction": float(omega),
        "stray_fraction": float(cloud.info["isolated_fraction"] + (1 - cloud.info["isolated_fraction"]) * omega),
        "working_inliers": int((p > 0.5).sum()),
        "viewpoints": int(len(cloud.views)),
        "support_plane": support_plane is not None,
        "exponents_at_bound": saturated,
        "cloud": cloud.info,
        "subsampled": subsampled,
        "time_s": time.perf_counter() - t0,
        "options": asdict(opt),
    }
    return x, info


def cloud_kind(choice, meta):
    """(kind, reason): the cost for a cloud, ``choice`` being "auto", "hull" or "surface".

    ``auto`` picks ``hull`` when the PLY header's shapesil record says ``carve`` made
    the cloud (``carve`` and ``reconstruct`` write one), else ``surface``."""
    if choice not in CLOUD_KINDS:
        raise ShapesilError(f"unknown cloud kind {choice!r} (known: {', '.join(CLOUD_KINDS)})")
    if choice != "auto":
        return choice, f"--cloud {choice}"
    if isinstance(meta, dict) and "carve" in meta:
        return "hull", "auto: the PLY header records a carve"
    return "surface", "auto: no carve record in the PLY header"


def log_surface_fit(info, x, seconds):
    log.info("fit (surface): %d points, %d working (%d inliers), noise sigma %.3g, stray points %.1f %%, "
             "%d viewpoint(s), a = %s, e = %s, %.1f ms", info["cloud"]["points"], info["cloud"]["working_points"],
             info["working_inliers"], info["noise_sigma"], 100 * info["stray_fraction"], info["viewpoints"],
             ", ".join(f"{v:.4g}" for v in x[:3]),
             ", ".join(f"{v:.3f}" for v in x[3:5]), 1000 * seconds)
    log.debug("fit (surface): %s", {k: v for k, v in info.items() if k != "options"})
