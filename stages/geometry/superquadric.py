"""Superquadric (superellipsoid) math: the 11 parameters, inside-outside function,
volume, support function, surface sampling and triangle mesh.

Parameters, in this order: sizes ``a1, a2, a3`` (half-extents along the
superquadric's own x, y, z), exponents ``e1`` (north-south, along z) and ``e2``
(east-west, the x-y cross-section), ZYZ Euler angles ``phi, theta, psi`` (radians)
and centre ``px, py, pz``:

    world_from_sq = [Rz(phi) @ Ry(theta) @ Rz(psi) | (px, py, pz)]
    F(x, y, z) = (|x/a1|^(2/e2) + |y/a2|^(2/e2))^(e2/e1) + |z/a3|^(2/e1)

with F < 1 inside, F = 1 on the surface. Everything here evaluates F in the log
domain, so exponents down to 0.02 (2/e = 100) neither overflow nor lose precision.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import betaln

from stages.errors import ShapesilError
from stages.geometry.poses import make_transform, matrix_to_zyz, rot_z, zyz_to_matrix

PARAM_NAMES = ("a1", "a2", "a3", "e1", "e2", "phi", "theta", "psi", "px", "py", "pz")


def params_to_vector(params, what="superquadric"):
    """(11,) float64 from a dict with the 11 named parameters."""
    try:
        x = np.array([float(params[k]) for k in PARAM_NAMES])
    except KeyError as exc:
        raise ShapesilError(f"{what}: missing parameter {exc.args[0]!r}") from None
    except (TypeError, ValueError):
        raise ShapesilError(f"{what}: parameters must be numbers") from None
    if not np.all(np.isfinite(x)):
        raise ShapesilError(f"{what}: parameters contain non-finite numbers")
    if np.any(x[:5] <= 0):
        raise ShapesilError(f"{what}: sizes a1..a3 and exponents e1, e2 must be positive")
    return x


def vector_to_params(x):
    return {k: float(v) for k, v in zip(PARAM_NAMES, x)}


def rotation(x):
    """(3, 3) world_from_sq rotation of a parameter vector."""
    return zyz_to_matrix(x[5], x[6], x[7])


def world_from_sq(x):
    return make_transform(rotation(x), x[8:11])


def from_pose(a, e, R, t):
    """Parameter vector from sizes (3,), exponents (2,), a rotation (3, 3) and centre (3,)."""
    phi, theta, psi = matrix_to_zyz(R)
    return np.array([*a, *e, phi, theta, psi, *t], dtype=float)


def square_diamond_dual(a, e, R):
    """(sizes (3,), exponents (2,), rotation (3, 3)) of the superquadric turned 45 deg about its z axis
    with the dual cross-section: a diamond (e2 near 2) is a square (e2 near 0) so turned, its side the
    diamond's mean half-width scaled by (1 / sqrt 2)^(e2 - 1). The classic wrong minimum of a box fitted
    to silhouettes is its diamond; the refinements start again from this."""
    a, e = np.asarray(a, float), np.asarray(e, float)
    m = 0.5 * (a[0] + a[1]) * (1 / math.sqrt(2)) ** (e[1] - 1)
    return np.array([m, m, a[2]]), np.array([e[0], 2 - e[1]]), np.asarray(R, float) @ rot_z(math.pi / 4)


def to_local(x, points):
    """(N, 3) world points -> (N, 3) in the superquadric's frame."""
    R = rotation(x)
    return (np.asarray(points, dtype=float) - x[8:11]) @ R


def log_inside_outside(q, a, e):
    """log F at (N, 3) local points q for sizes a (3,) and exponents e (2,)."""
    with np.errstate(divide="ignore", invalid="ignore"):  # a degenerate part (a size 0) is inside nowhere
        lx = np.log(np.abs(q[:, 0]) / a[0])
        ly = np.log(np.abs(q[:, 1]) / a[1])
        lz = np.log(np.abs(q[:, 2]) / a[2])
    e1, e2 = e
    with np.errstate(invalid="ignore"):
        la = np.logaddexp(2.0 / e2 * lx, 2.0 / e2 * ly)
        out = np.logaddexp(e2 / e1 * la, 2.0 / e1 * lz)
    return np.where(np.isneginf(out), -1e300, out)  # the centre itself


def inside_outside(x, points):
    """F at (N, 3) world points (float64; inf-safe)."""
    with np.errstate(over="ignore"):
        return np.exp(log_inside_outside(to_local(x, points), x[0:3], x[3:5]))


def contains(x, points):
    """(N,) bool: which world points lie inside (F <= 1)."""
    return log_inside_outside(to_local(x, points), x[0:3], x[3:5]) <= 0.0


def volume(a1, a2, a3, e1, e2):
    """Closed-form volume: 2 a1 a2 a3 e1 e2 B(e1/2, e1 + 1) B(e2/2, e2/2 + 1)."""
    return 2.0 * a1 * a2 * a3 * e1 * e2 * math.exp(betaln(e1 / 2, e1 + 1) + betaln(e2 / 2, e2 / 2 + 1))


def volume_of(x):
    return volume(*x[:5])


# --- unions of parts: (K, 11) stacks ------------------------------------------------------

def world_box(x):
    """(2, 3): the world-axis box around one superquadric (its a-box turned into the world)."""
    half = np.abs(rotation(x)) @ np.asarray(x[0:3], dtype=float)
    return np.stack([x[8:11] - half, x[8:11] + half])


def union_contains(X, points):
    """(N,) bool: which world points lie inside any part of the (K, 11) stack ``X``."""
    X = np.atleast_2d(X)
    pts = np.asarray(points, dtype=float)
    inside = np.zeros(len(pts), dtype=bool)
    for x in X:
        todo = ~inside
        if todo.any():
            inside[todo] = contains(x, pts[todo])
    return inside


def union_volume(X, samples_per_part=32768, seed=0):
    """Volume of the union of the (K, 11) parts ``X``.

    Exact for one part. For several, each part's box is sampled with a scrambled Sobol
    sequence (seeded, so a file always gets the same figure) and a sample counts for part
    k only when it lies in part k and in no earlier part: the sum of these shares is the
    union's volume without double counting the overlaps (about 0.4 % standard error).
    """
    X = np.atleast_2d(np.asarray(X, dtype=float))
    if len(X) == 1:
        return volume_of(X[0])
    from scipy.stats import qmc

    total = 0.0
    m = int(math.ceil(math.log2(max(samples_per_part, 2))))
    for k, x in enumerate(X):
        lo, hi = world_box(x)
        u = qmc.Sobol(3, scramble=True, seed=seed + k).random_base2(m)
        pts = lo + u * (hi - lo)
        own = contains(x, pts)
        if k:
            own[own] = ~union_contains(X[:k], pts[own])
        total += float(np.prod(hi - lo)) * own.mean()
    return total


def _spow(base, expo):
    """Signed power sign(b) |b|^expo (exact 0 at b = 0)."""
    return np.sign(base) * np.abs(base) ** expo


def support_local(n, a, e):
    """Support function h(n) = max over the solid of <n, q>, n (N, 3) in the local frame.

    The superellipsoid is the unit ball of a nested l_p norm, so its support is the
    nested dual norm with exponents 2 / (2 - e): exact for 0 < e < 2.
    """
    e1, e2 = e
    q1, q2 = 2.0 / (2.0 - e1), 2.0 / (2.0 - e2)
    with np.errstate(divide="ignore"):
        lx = np.log(np.abs(n[:, 0] * a[0]))
        ly = np.log(np.abs(n[:, 1] * a[1]))
        lz = np.log(np.abs(n[:, 2] * a[2]))
    la = np.logaddexp(q2 * lx, q2 * ly) / q2
    return np.exp(np.logaddexp(q1 * la, q1 * lz) / q1)


def surface_grid(a, e, n_eta=64, n_omega=128):
    """Parametric surface samples (local frame): returns ((n_eta, n_omega, 3), eta, omega).

    eta in [-pi/2, pi/2] (poles included), omega in [-pi, pi) with the signed power
    parameterisation x = a1 c(eta)^e1 c(omega)^e2, y = a2 c(eta)^e1 s(omega)^e2,
    z = a3 s(eta)^e1.
    """
    eta = np.linspace(-np.pi / 2, np.pi / 2, n_eta)
    omega = np.linspace(-np.pi, np.pi, n_omega, endpoint=False)
    ce, se = np.cos(eta), np.sin(eta)
    ce[0] = ce[-1] = 0.0
    co, so = np.cos(omega), np.sin(omega)
    co[np.abs(co) < 1e-15] = 0.0
    so[np.abs(so) < 1e-15] = 0.0
    e1, e2 = e
    fe, fo = _spow(ce, e1), _spow(co, e2)
    X = a[0] * np.outer(fe, fo)
    Y = a[1] * np.outer(fe, _spow(so, e2))
    Z = a[2] * np.outer(_spow(se, e1), np.ones_like(omega))
    return np.stack([X, Y, Z], axis=-1), eta, omega


def _angle_nodes(e, n, half):
    """Angles in [0, pi/2] spaced so that the signed-power curve is evenly sampled.

    Samples are uniform in the curve's own arc length (computed on a fine grid),
    which keeps the flat faces and rounded edges of low-exponent shapes equally
    resolved; ``half`` returns n + 1 nodes from 0 to pi/2 inclusive.
    """
    t = np.linspace(0.0, np.pi / 2, 4097)
    c, s = np.cos(t), np.sin(t)
    c[-1] = 0.0
    x, y = c ** e, s ** e
    seg = np.hypot(np.diff(x), np.diff(y))
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    target = np.linspace(0.0, arc[-1], n + 1)
    return np.interp(target, arc, t)


def mesh(x=None, a=(1, 1, 1), e=(1, 1), resolution=64, frame="world"):
    """A closed, watertight triangle mesh of the superquadric.

    Returns ``(vertices (V, 3), faces (F, 3) int)`` with outward (counter-clockwise)
    faces. ``resolution`` is the number of segments per quarter turn times 4 around
    the z axis; latitude uses half as many. Angles are spaced evenly along the
    surface's arc length per quadrant, with single vertices at the poles and a
    shared seam, so there are no cracks and the mesh converges to the solid.
    """
    if x is not None:
        a, e = x[0:3], x[3:5]
    a = np.asarray(a, dtype=float)
    # exponent 0 (a box or a cylinder's flat ends, as truth files give them) is the
    # limit of a tiny exponent; 1e-3 is sharp to 0.1% of the size and keeps the
    # arc-length spacing well defined
    e1, e2 = max(float(e[0]), 1e-3), max(float(e[1]), 1e-3)
    nq = max(2, int(round(resolution / 4)))
    # omega: four quadrants of arc-length nodes; eta: two halves
    q_om = _angle_nodes(e2, nq, True)
    omega = np.concatenate([q_om[:-1], np.pi - q_om[::-1][:-1], np.pi + q_om[:-1], 2 * np.pi - q_om[::-1][:-1]])
    q_eta = _angle_nodes(e1, nq, True)
    eta = np.concatenate([-q_eta[::-1], q_eta[1:]])  # from -pi/2 to pi/2 through 0
    ce, se = np.cos(eta), np.sin(eta)
    ce[0] = ce[-1] = 0.0
    co, so = np.cos(omega), np.sin(omega)
    co[np.abs(co) < 1e-15] = 0.0
    so[np.abs(so) < 1e-15] = 0.0
    fe, ze = _spow(ce, e1), _spow(se, e1)
    fo, go = _spow(co, e2), _spow(so, e2)
    rings = eta[1:-1]
    n_om = len(omega)
    verts = [np.array([[0.0, 0.0, -a[2]]])]
    for i in range(1, len(eta) - 1):
        verts.append(np.column_stack([a[0] * fe[i] * fo, a[1] * fe[i] * go, np.full(n_om, a[2] * ze[i])]))
    verts.append(np.array([[0.0, 0.0, a[2]]]))
    V = np.concatenate(verts)
    n_rings = len(rings)
    faces = []
    j = np.arange(n_om)
    jn = (j + 1) % n_om
    ring0 = 1
    faces.append(np.column_stack([np.zeros(n_om, int), ring0 + jn, ring0 + j]))  # south cap
    for r in range(n_rings - 1):
        b0, b1 = 1 + r * n_om, 1 + (r + 1) * n_om
        faces.append(np.column_stack([b0 + j, b0 + jn, b1 + jn]))
        faces.append(np.column_stack([b0 + j, b1 + jn, b1 + j]))
    top = len(V) - 1
    last = 1 + (n_rings - 1) * n_om
    faces.append(np.column_stack([np.full(n_om, top), last + j, last + jn]))  # north cap
    F = np.concatenate(faces).astype(np.int64)
    if x is not None and frame == "world":
        V = V @ rotation(x).T + x[8:11]
    return V, F


# --- canonical parameters ----------------------------------------------------------

UPRIGHT_SNAP_RAD = math.radians(0.5)
# Exponents are "alike" (all three axes interchangeable) when the two profiles they
# shape differ by at most this fraction of the size where they differ most: the
# point on the diagonal of a unit superellipse |u|^(2/e) + |v|^(2/e) = 1 lies at
# 2^(-e/2). 0.015 is |de| <= 0.043 for sharp boxes (e near 0), 0.061 at e = 1.
# Boxes fitted from three views come back with e1, e2 in [0.01, 0.064] whose
# difference reaches 0.0098 (64 seeded boxes, `hardware_like`, ideal masks and
# realistic renders with auto segmentation; bench/bench_canonical.py): the
# tolerance is 1.5 times that, and well below the 0.056 of e = (0.5, 0.7).
EXPONENT_SHAPE_TOL = 0.015


def exponent_shape_difference(e1, e2):
    """How differently exponents e1 and e2 shape a profile: |2^(-e1/2) - 2^(-e2/2)|,
    the distance between the two unit superellipses on their diagonal (a fraction
    of the size, 0 when e1 = e2)."""
    return abs(2.0 ** (-float(e1) / 2) - 2.0 ** (-float(e2) / 2))


def exponents_alike(e1, e2, tol=EXPONENT_SHAPE_TOL):
    """True when e1 and e2 are equal within what silhouettes tell apart
    (``exponent_shape_difference`` <= ``tol``): the solid's three axes are then
    alike and any of them may be its z."""
    return exponent_shape_difference(e1, e2) <= tol


def canonical(x, tol=1e-3, upright_snap=UPRIGHT_SNAP_RAD, exponent_tol=EXPONENT_SHAPE_TOL):
    """One canonical parameter vector for the solid ``x`` describes.

    A superquadric has many equal parameterisations: sign flips of its axes,
    swapping x and y (with a1, a2), any permutation of the axes when e1 = e2,
    turns about z when the cross-section is square or round, and Euler angle
    wraps. The canonical form, applied in this order:
    1. z axis: fixed by the exponents (e1 shapes the profile along z); when the
       exponents are alike (``exponents_alike`` with ``exponent_tol``: equal
       within what the silhouettes resolve, as a fitted box's two small
       exponents are) all axes are alike and z is the one nearest world vertical
       (the thesis's rule of taking z along the object's height, made
       deterministic). The exponents keep their roles, so when they are alike
       but not equal this step reshapes the solid a little (e1 and e2 swap when
       z moves, which keeps two of the three principal sections): at the
       default tolerance its surface moves by at most 2.3% of the largest
       half-size along any ray from the centre, the volumes differ by at most
       2.5% (median 0.5%; 1500 random alike pairs, bench/bench_canonical.py);
    2. x axis: the longer of the other two (a1 >= a2). When a1 and a2 agree to
       a relative ``tol`` the cross-section has a 90-degree symmetry and x is the
       candidate nearest world +x; when it is also round (|e2 - 1| <= tol) any
       turn about z is equal and x is world +x projected onto the cross-section;
    3. signs: z points up (R[2, 2] >= 0), then x towards +world x (R[0, 0] >= 0,
       or R[1, 0] >= 0 when R[0, 0] = 0);
    4. angles: theta in [0, pi/2] (z up), phi and psi in (-pi, pi]. A tilt under
       ``upright_snap`` (0.5 deg) is reported as upright: theta = psi = 0 and phi
       the heading of x. ZYZ cannot split phi from psi there, and half a degree
       is below what three views resolve; this is the only step that may turn
       the solid (by less than that), besides step 1's reshaping.
    The e2 = 2 square/diamond duality is not applied: it is exact only at the bound.
    """
    x = np.asarray(x, dtype=float).copy()
    a, e, R = x[0:3].copy(), x[3:5].copy(), rotation(x)
    if exponents_alike(e[0], e[1], exponent_tol):
        zi = int(np.argmax(np.abs(R[2])))
        if zi != 2:
            order = [i for i in range(3) if i != zi] + [zi]
            R, a = R[:, order], a[order]
            if np.linalg.det(R) < 0:
                R[:, 0] = -R[:, 0]
            # the section across the new z had exponent e1, and so does the one
            # through it and the old z: swapping keeps two of the three principal
            # sections as they were (keeping the roles would keep one)
            e = e[::-1]
    if a[1] > a[0]:
        R = R[:, [1, 0, 2]]
        R[:, 2] = -R[:, 2]
        a = a[[1, 0, 2]]
    if R[2, 2] < 0:
        R[:, 1:] = -R[:, 1:]   # a half turn about x: flips y and z
    z = R[:, 2]
    if abs(a[0] - a[1]) <= tol * a[0]:
        if abs(e[1] - 1.0) <= tol:  # round: any turn about z
            ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
            xa = ref - z * (ref @ z)
            xa /= np.linalg.norm(xa)
        else:  # square: quarter turns about z
            cands = [R[:, 0], R[:, 1], -R[:, 0], -R[:, 1]]
            xa = max(cands, key=lambda c: (round(c[0], 12), c[1]))
        R = np.column_stack([xa, np.cross(z, xa), z])
    if R[0, 0] < 0 or (R[0, 0] == 0 and R[1, 0] < 0):
        R[:, :2] = -R[:, :2]   # a half turn about z
    phi, theta, psi = matrix_to_zyz(R)
    if theta < upright_snap:
        phi, theta, psi = math.atan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1]), 0.0, 0.0
    return np.array([*a, *e, phi, theta, psi, *x[8:11]])
