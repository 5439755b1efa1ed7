"""Fit a superquadric to a carved point cloud: the thesis's Section 4.4.

Initial guess: the centroid, the eigenvectors of the points' second-moment matrix
(the z axis rule below) and the half-extents of the points' bounding box in that
frame, e1 = e2 = 1. Then L-BFGS-B on the error-rejecting cost (Eq. 4.14):

    C = sum_i w_i (sqrt(a1 a2 a3) (F_i^e1 - 1))^2,   w_i = w (0.2) if F_i > 1 else 1

Points outside the superquadric (F > 1) are the carve's perspective "shadows" as
often as true surface, so they pull with weight w; points inside it (the shape
poking out of the carved hull, which a true object cannot do) push with full
weight. Exponents are bounded to [0.1, 2.0].

Guards against the known failure modes:
- bad initial axes: the three eigenvectors are each tried as the z axis (the
  first tried is the one whose eigenvalue stands most apart from the other two,
  the axis of symmetry of a cylinder or prism: the z axis rule), on a subsample,
  and the best is polished on all points;
- Euler singularities: rotation is optimised as a small X-Y-Z rotation composed
  onto the current frame (never near its own singularity) and converted to ZYZ
  only at the end;
- exponent saturation: if e2 ends at its upper bound (a diamond cross-section),
  the equivalent square rotated 45 degrees about z is tried as a restart;
- units: the cloud is centred and scaled to unit size before optimising, so
  metres and millimetres behave the same.
The cost and its gradient are analytic and evaluated in the log domain.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass

import numpy as np
from scipy.optimize import minimize

from stages.errors import ShapesilError
from stages.geometry import superquadric as sq
from stages.geometry.poses import rot_x, rot_y, rot_z
from stages.stage_options import option

log = logging.getLogger("shapesil")

_TINY = 1e-12


@dataclass
class FitOptions:
    SECTION = "fit"
    outside_weight: float = option(0.2, "Weight of carved points outside the superquadric in Eq. 4.14 (they may be shadows).",
                                   aliases=("--w",), min=0.0, max=1.0)
    e_min: float = option(0.1, "Fit: smallest exponent e1, e2 (thesis: 0.1).", prefixed=True, min=0.01, max=2.0)
    e_max: float = option(2.0, "Fit: largest exponent e1, e2 (2: a diamond / octahedron).", prefixed=True,
                          min=0.01, max=4.0)
    subsample: int = option(250, "Fit: points used to compare the initial axis choices.", prefixed=True,
                            min=10, max=1_000_000)
    trial_iterations: int = option(40, "Fit: L-BFGS-B iterations per axis choice on the subsample.",
                             prefixed=True, min=1, max=10_000)
    max_iterations: int = option(400, "Fit: L-BFGS-B iterations of the final fit.", prefixed=True,
                           min=1, max=100_000)
    ftol: float = option(1e-10, "Fit: L-BFGS-B relative cost tolerance.", prefixed=True, min=0.0, max=1.0)
    gtol: float = option(1e-7, "Fit: L-BFGS-B projected gradient tolerance.", prefixed=True, min=0.0, max=1.0)
    max_points: int = option(20_000, "Fit: larger clouds are subsampled at random (seeded) to this many points "
                             "(the cost is a mean over points; 20 000 carved points fix it to well below the "
                             "carve's own error).", prefixed=True, min=100, max=100_000_000)


def _drot(angle, axis):
    c, s = math.cos(angle), math.sin(angle)
    if axis == "x":
        return np.array([[0.0, 0.0, 0.0], [0.0, -s, -c], [0.0, c, -s]])
    if axis == "y":
        return np.array([[-s, 0.0, c], [0.0, 0.0, 0.0], [-c, 0.0, -s]])
    return np.array([[-s, -c, 0.0], [c, -s, 0.0], [0.0, 0.0, 0.0]])


def local_rotation(R0, ang):
    """R = R0 Rx(a) Ry(b) Rz(c) and its three partial derivatives."""
    a, b, c = ang
    Rx, Ry, Rz = rot_x(a), rot_y(b), rot_z(c)
    R = R0 @ Rx @ Ry @ Rz
    dR = (R0 @ _drot(a, "x") @ Ry @ Rz, R0 @ Rx @ _drot(b, "y") @ Rz, R0 @ Rx @ Ry @ _drot(c, "z"))
    return R, dR


def log_terms(q, a, e):
    """Shared log-domain pieces of F at local points q (N, 3)."""
    e1, e2 = e
    aq = np.maximum(np.abs(q), _TINY)
    lx, ly, lz = np.log(aq[:, 0] / a[0]), np.log(aq[:, 1] / a[1]), np.log(aq[:, 2] / a[2])
    u, v = (2.0 / e2) * lx, (2.0 / e2) * ly
    LA = np.logaddexp(u, v)
    g, h = (e2 / e1) * LA, (2.0 / e1) * lz
    L = np.logaddexp(g, h)
    return u, v, LA, g, h, L


def cost_and_grad(theta, P, R0, w):
    """Eq. 4.14 and its analytic gradient.

    theta = [a1, a2, a3, e1, e2, ax, ay, az, tx, ty, tz] with the rotation
    R0 Rx(ax) Ry(ay) Rz(az); P (N, 3) points (normalised frame).
    """
    a, e, ang, t = theta[0:3], theta[3:5], theta[5:8], theta[8:11]
    e1, e2 = e
    R, dR = local_rotation(R0, ang)
    d = P - t
    q = d @ R
    u, v, LA, g, h, L = log_terms(q, a, e)
    G = np.exp(np.minimum(e1 * L, 700.0))
    s = math.sqrt(a[0] * a[1] * a[2])
    r = s * (G - 1.0)
    wi = np.where(G > 1.0, w, 1.0)
    cost = float(np.sum(wi * r * r))
    c = 2.0 * wi * r  # dC/dr
    su, sv = np.exp(u - LA), np.exp(v - LA)
    sg, sh = np.exp(g - L), np.exp(h - L)
    cG = c * s * G  # dC/d(e1 L) per point
    aq = np.where(np.abs(q) < _TINY, np.where(q < 0, -_TINY, _TINY), q)
    kx, ky, kz = 2.0 * sg * su, 2.0 * sg * sv, 2.0 * sh  # d(e1 L)/d(log|q_k|)
    grad = np.empty(11)
    sum_c_gm1 = float(np.sum(c * (G - 1.0)))  # for the sqrt(a1 a2 a3) factor
    grad[0] = -np.dot(cG, kx) / a[0] + 0.5 * s * sum_c_gm1 / a[0]
    grad[1] = -np.dot(cG, ky) / a[1] + 0.5 * s * sum_c_gm1 / a[1]
    grad[2] = -np.dot(cG, kz) / a[2] + 0.5 * s * sum_c_gm1 / a[2]
    grad[3] = np.dot(cG, L - (sg * g + sh * h))
    grad[4] = np.dot(cG, sg * (LA - (su * u + sv * v)))
    Wq = np.column_stack([kx / aq[:, 0], ky / aq[:, 1], kz / aq[:, 2]]) * cG[:, None]  # dC/dq
    S = d.T @ Wq  # (3, 3): sum_i d_i Wq_i^T ; dq = dR^T d  ->  dC = sum(dR * S)
    for k in range(3):
        grad[5 + k] = float(np.sum(dR[k] * S))
    grad[8:11] = -R @ Wq.sum(axis=0)
    return cost, grad


def moment_frame(P):
    """Centroid, eigenvectors (columns) and eigenvalues of the points' covariance."""
    m = P.mean(axis=0)
    C = np.cov((P - m).T)
    vals, vecs = np.linalg.eigh(C)
    return m, vecs, vals


def z_axis_order(vals):
    """Eigenvector indices, the z-axis candidate first: the eigenvalue that stands
    most apart from the other two (the symmetry axis), then the others."""
    gaps = [abs(vals[i] - np.mean(np.delete(vals, i))) / max(vals.max(), 1e-300) for i in range(3)]
    return list(np.argsort(gaps)[::-1])


def initial_guesses(P):
    """Initial parameter sets (normalised frame): one per choice of z axis."""
    m, vecs, vals = moment_frame(P)
    out = []
    for zi in z_axis_order(vals):
        xi, yi = [i for i in range(3) if i != zi]
        R = np.column_stack([vecs[:, xi], vecs[:, yi], vecs[:, zi]])
        if np.linalg.det(R) < 0:
            R[:, 0] = -R[:, 0]
        q = (P - m) @ R
        lo, hi = np.percentile(q, 1, axis=0), np.percentile(q, 99, axis=0)
        centre = m + R @ ((lo + hi) / 2)
        a = np.maximum((hi - lo) / 2, 1e-3)
        out.append((R, np.array([*a, 1.0, 1.0, 0.0, 0.0, 0.0, *centre])))
    return out


def _bounds(opt):
    big = 1e3
    return [(1e-4, big)] * 3 + [(opt.e_min, opt.e_max)] * 2 + [(-math.pi, math.pi)] * 3 + [(-big, big)] * 3


def _optimise(P, R0, theta0, opt, max_iter=None):
    res = minimize(cost_and_grad, theta0, args=(P, R0, opt.outside_weight), jac=True, method="L-BFGS-B",
                   bounds=_bounds(opt), options={"maxiter": max_iter or opt.max_iterations, "ftol": opt.ftol, "gtol": opt.gtol})
    return res


def _to_params(R0, theta):
    R, _ = local_rotation(R0, theta[5:8])
    return R, theta


def fit_points(points, options=None, progress=None):
    """Fit the thesis's superquadric to a point cloud.

    Clouds larger than ``options.max_points`` are subsampled uniformly at random
    (seeded, so the result is repeatable).

    Parameters
    ----------
    points : (N, 3) float array
        Surface points (N >= 20), any frame; the result is in the same frame and unit.
    options : FitOptions, optional
        Bounds, starts and iterations (default: the defaults of ``shapesil fit``).
    progress : callable, optional
        ``progress(message)`` hears of each step.

    Returns
    -------
    x : (11,) float array
        ``[a1, a2, a3, e1, e2, phi, theta, psi, px, py, pz]``.
    info : dict
        The cost, iterations, the start that won and warnings.
    """
    opt = options or FitOptions()
    t0 = time.perf_counter()
    P0, n_given, subsampled = _cloud_to_fit(points, opt, progress)
    centre = P0.mean(axis=0)
    scale = float(np.sqrt(((P0 - centre) ** 2).sum(axis=1).mean()))
    if scale <= 0:
        raise ShapesilError("the point cloud has no extent (all points coincide)")
    P = (P0 - centre) / scale
    rng = np.random.default_rng(0)
    sub = P[rng.choice(len(P), size=min(opt.subsample, len(P)), replace=False)]
    trials, iters = _axis_trials(P, sub, opt, progress)
    best_cost, R0, th = trials[0]
    res = _optimise(P, R0, th, opt)
    iters += res.nit
    res, R0, restarts, more = _square_restart(P, R0, res, opt)
    iters += more
    R, theta = _to_params(R0, res.x)
    x = sq.from_pose(theta[0:3] * scale, theta[3:5], R, theta[8:11] * scale + centre)
    saturated = [name for name, val in (("e1", x[3]), ("e2", x[4])) if val <= opt.e_min + 1e-4 or val >= opt.e_max - 1e-4]
    info = {
        "method": "thesis Eq. 4.14 (error-rejecting), L-BFGS-B",
        "cost": float(res.fun),
        "cost_units": "normalised (cloud scaled to unit RMS radius)",
        "iterations": int(iters),
        "converged": bool(res.success),
        "message": str(res.message),
        "axis_trials": [float(t[0]) for t in trials],
        "restarts": restarts,
        "exponents_at_bound": saturated,
        "points": int(n_given),
        "points_used": int(len(P0)),
        "subsampled": subsampled,
        "time_s": time.perf_counter() - t0,
        "options": asdict(opt),
    }
    return x, info


def _cloud_to_fit(points, opt, progress=None):
    """The checked cloud, subsampled (seeded) to ``opt.max_points``: ((N, 3), points given, the
    subsampling's record or None)."""
    P0 = np.asarray(points, dtype=float)
    if len(P0) < 20:
        raise ShapesilError(f"fitting needs at least 20 points, got {len(P0)}")
    if not np.all(np.isfinite(P0)):
        raise ShapesilError("the point cloud contains NaN or infinite coordinates")
    n_given = len(P0)
    subsampled = None
    if n_given > opt.max_points:
        P0 = P0[np.sort(np.random.default_rng(1).choice(n_given, opt.max_points, replace=False))]
        subsampled = {"from": n_given, "to": int(opt.max_points), "rule": "uniform at random, seeded"}
        if progress:
            progress(f"subsampled {n_given} points to {opt.max_points}")
    return P0, n_given, subsampled


def _axis_trials(P, sub, opt, progress=None):
    """Each axis choice of cloud ``P`` fitted briefly on its subsample ``sub``: ([(cost, R0, theta)] lowest
    cost first, iterations)."""
    starts = initial_guesses(P)
    trials = []
    iters = 0
    for R0, th in starts:
        r = _optimise(sub, R0, th, opt, max_iter=opt.trial_iterations)
        iters += r.nit
        trials.append((r.fun, R0, r.x))
        if progress:
            progress(f"axis choice {len(trials)}/{len(starts)} tried")
    trials.sort(key=lambda t: t[0])
    return trials, iters


def _square_restart(P, R0, res, opt):
    """e2 at its upper bound (a diamond cross-section): try the square rotated by 45 degrees and keep the
    better: (result, its R0, the restarts' records, iterations)."""
    restarts = []
    R, theta = _to_params(R0, res.x)
    if theta[4] < opt.e_max - 1e-3:
        return res, R0, restarts, 0
    alt = theta.copy()
    alt[0] = alt[1] = 0.5 * (theta[0] + theta[1]) / math.sqrt(2)
    alt[4] = 0.5
    alt[5:8] = 0.0
    R45 = R @ rot_z(math.pi / 4)
    r2 = _optimise(P, R45, alt, opt)
    restarts.append({"kind": "e2 at bound: square rotated 45 deg", "cost": float(r2.fun), "better": bool(r2.fun < res.fun)})
    if r2.fun < res.fun:
        return r2, R45, restarts, r2.nit
    return res, R0, restarts, r2.nit


def log_fit(info, x, seconds):
    log.info("fit: cost %.4g after %d iterations, a = %s, e = %s, %.1f ms", info["cost"],
             info["iterations"], ", ".join(f"{v:.4g}" for v in x[:3]),
             ", ".join(f"{v:.3f}" for v in x[3:5]), 1000 * seconds)
    log.debug("fit: %s", {k: v for k, v in info.items() if k not in ("options",)})
