"""Rotation vectors (axis times angle, radians) and the matrices they stand for.

One Rodrigues formula for the whole package: ``R = I + sin(t) [k]x + (1 - cos(t)) [k]x^2``
with ``t = |w|`` and ``k = w / t``. Below ``TINY_ANGLE`` the first-order ``I + [w]x``
is exact to double precision (the dropped term is ``t^2 / 2 < 1e-30``), so a zero or
tiny vector gives no NaN. The inverse ``rotvec_from_matrix`` goes through the unit
quaternion (largest-component choice), well conditioned at every angle, pi included.
"""

from __future__ import annotations

import math

import numpy as np

TINY_ANGLE = 1e-15   # rad; below it Rodrigues' axis w / |w| is not formed


def _skew(k):
    """(3, 3) cross-product matrix [k]x of a (3,) vector."""
    return np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])


def matrix_from_axis_angle(axis, angle):
    """(3, 3) rotation by ``angle`` (radians, right-handed) about ``axis`` ((3,), any non-zero length)."""
    axis = np.asarray(axis, dtype=float)
    return _unit_axis_angle(axis / np.linalg.norm(axis), float(angle))


def _unit_axis_angle(k, t):
    K = _skew(k)
    return np.eye(3) + math.sin(t) * K + (1 - math.cos(t)) * K @ K


def matrix_from_rotvec(w):
    """Rotation matrices of rotation vectors (Rodrigues).

    w : (3,) or (M, 3) float, radians (direction: the axis, length: the angle).
    Returns (3, 3) or (M, 3, 3) float64.
    """
    w = np.asarray(w, dtype=float)
    if w.ndim == 1:
        t = float(np.linalg.norm(w))
        if t < TINY_ANGLE:
            return np.eye(3) + _skew(w)
        return _unit_axis_angle(w / t, t)
    th = np.linalg.norm(w, axis=1)
    tiny = th < TINY_ANGLE
    k = w / np.where(tiny, 1.0, th)[:, None]     # tiny: [w]x itself, with sin -> 1 and 1 - cos -> 0
    K = np.zeros((len(w), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s = np.where(tiny, 1.0, np.sin(th))[:, None, None]
    c = np.where(tiny, 0.0, 1 - np.cos(th))[:, None, None]
    return np.eye(3) + s * K + c * K @ K


def rotvec_from_matrix(R):
    """Rotation vectors of rotation matrices: the inverse of ``matrix_from_rotvec``.

    R : (3, 3) or (M, 3, 3) float, proper rotations. Returns (3,) or (M, 3) float64
    with angle |w| in [0, pi] (at pi either of the two opposite vectors).
    """
    R = np.asarray(R, dtype=float)
    one = R.ndim == 2
    R = R.reshape(-1, 3, 3)
    q = _quaternions(R)
    q *= np.where(q[:, 3] < 0, -1.0, 1.0)[:, None]       # w >= 0: the angle in [0, pi]
    s = np.linalg.norm(q[:, :3], axis=1)
    angle = 2.0 * np.arctan2(s, q[:, 3])
    # angle / sin(angle / 2): exact in floating point down to the smallest s; its limit 2 at s = 0
    scale = np.where(s > 0, angle / np.where(s > 0, s, 1.0), 2.0)
    w = q[:, :3] * scale[:, None]
    return w[0] if one else w


def _quaternions(R):
    """(M, 4) unit quaternions [x, y, z, w] of (M, 3, 3) rotations, each from its largest component."""
    tr = np.trace(R, axis1=1, axis2=2)
    d = np.stack([R[:, 0, 0], R[:, 1, 1], R[:, 2, 2], tr], axis=1)
    choice = np.argmax(d, axis=1)
    q = np.empty((len(R), 4))
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        m = choice == i
        q[m, i] = 1 - tr[m] + 2 * R[m, i, i]
        q[m, j] = R[m, j, i] + R[m, i, j]
        q[m, k] = R[m, k, i] + R[m, i, k]
        q[m, 3] = R[m, k, j] - R[m, j, k]
    m = choice == 3
    q[m, 0] = R[m, 2, 1] - R[m, 1, 2]
    q[m, 1] = R[m, 0, 2] - R[m, 2, 0]
    q[m, 2] = R[m, 1, 0] - R[m, 0, 1]
    q[m, 3] = 1 + tr[m]
    return q / np.linalg.norm(q, axis=1)[:, None]
