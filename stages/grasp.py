"""Parallel-jaw grasps from a superquadric (past the thesis, which leaves grasping as
future work).

``plan_grasps`` works on arrays: an (11,) superquadric, a ``Gripper``, an optional
support plane and the reconstruction's quality block; ``run_grasp`` reads and
writes the files (``shapesil.grasps/1``).

Gripper frame (``stages.formats.gripper_file``): z = approach (palm towards the
object), y = closing, x = y x z, the origin midway between the finger pads; a
grasp is ``world_from_grasp``.

How candidates are made (all analytic on the superquadric):

1. Closing directions along the superquadric's three axes and between each pair
   (every 22.5 deg in each axis plane). The closing line through the centre meets
   the surface at an antipodal pair (central symmetry); a direction is kept when
   both contact normals lie within ``max_normal_angle_deg`` of it and the width
   fits the gripper. In each axis plane the level direction (across the support
   plane's normal, or world z) is tried too (``_level_directions``).
2. Approach directions around each closing axis every 15 deg, starting from the
   most top-down one, plus the superquadric's axes perpendicular to it.
3. Depth: the closing line goes through the centre when the palm and the table
   allow, otherwise it moves towards the palm just enough that the palm clears
   the object and every gripper corner clears the support plane, each by
   ``margin`` (one, two or three of them; and a last variant with a fifth of a margin to
   the plane, for an object lying lower than the pads reach with more: its trials, whose
   errors put the fingertips on the table, give it a low quality); a candidate whose
   closing line would then leave the object, or
   whose pre-grasp opening (width + 2 ``clearance``, at most ``max_opening``)
   leaves less than 4 mm, is dropped. Nominal collisions (fingers' approach
   corridor, palm, plane) drop it too.
4. Quality: each survivor is tried under ``samples`` sampled perturbations (the
   same draws for every candidate): the gripper off by ``position_error`` and
   ``rotation_error_deg`` (RMS), the superquadric's centre, orientation and sizes
   off by amounts that grow as the reconstruction's confidence falls (sizes more
   along its weakly constrained direction), friction mu ~ N(``friction``,
   ``friction_sd``). A trial succeeds when the closing line meets the
   superquadric, both contact normals lie in the friction cone, the contact width
   is at most the opening - 4 mm, neither finger nor the palm touches the
   superquadric on the way in (a separating-axis test with the gripper's and the
   superquadric's axes, conservative), and every gripper corner stays 2 mm above
   the plane. quality = (successes + 1/2) / (samples + 1) x (1/2 + confidence/2):
   the estimated probability that the grasp holds, discounted by the chance that
   the superquadric does not describe the object at all (confidence 0: at most
   1/2, never a confident grasp).
5. Ranked by quality (near ties: top-down, through the centre, closing along a
   well-constrained direction, narrower first),
   near-duplicates (origins within 1 cm and axes within 15 deg) dropped.

Several parts (a (K, 11) stack, the object as their union): candidates are made on
each part as above and must also clear every other part, nominally and in every
trial (the object perturbed rigidly about the grasped part's centre): the closing
line between the open fingers (and the fingers' thickness beyond) meets no other
part, so no grasp closes through the handle into the body, and neither finger nor
the palm, along its approach corridor, touches another part (the same
separating-axis test). A blocked grasp is moved out of the way before it is given
up (``_moved_clear``: pulled back along -z, slid along x, alone and together, each
move checked again), so a mug wider than the gripper is held by its handle's outer
end. All parts' grasps are ranked together; each says which ``part`` it holds.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from stages.errors import ShapesilError
from stages.formats.fileformats import check_output, load_json, rel, resolve, write_json
from stages.formats.grasps_file import grasps_document, moveit_grasps, write_moveit
from stages.formats.gripper_file import UNIT_METRES, length_factor, load_gripper
from stages.formats.superquadric_file import as_parts, largest_part, read_superquadric_parts
from stages.geometry import superquadric as sq
from stages.geometry.plane import parse_plane
from stages.geometry.poses import invert, make_transform
from stages.geometry.rotations import matrix_from_rotvec
from stages.stage_options import option

log = logging.getLogger("shapesil")

CONFIDENT = 0.5          # a grasp at or above this quality is "confident"
WIDTH_SLACK = 0.004      # m: contact width must be at most the opening minus this
TABLE_CLEARANCE = 0.002  # m: every gripper corner at least this far above the plane
LOW_ROOM_DIVISOR = 5     # the last depth variant keeps margin / this to the plane (a low object on a table)
E_MAX = 1.98             # exponents are clipped below 2 (gradients stay finite)
FIRST_SAMPLES = 16       # every candidate is tried on this many draws first ...
PROMISING = 24           # ... and at least this many of the best on all of them


@dataclass
class GraspOptions:
    """The grasp stage's options (lengths in metres, converted to the superquadric's units)."""

    SECTION = "grasp"
    gripper: str = option("panda", "Gripper: a built-in name (panda, robotiq-2f85, robotiq-2f140) or a "
                          "gripper.json (shapesil.gripper/1).", kind="path")
    top: int = option(10, "How many grasps to write, best first.", min=1, max=10000)
    min_quality: float = option(0.0, "Leave out grasps below this quality.", min=0.0, max=1.0)
    approach_distance: float = option(0.05, "Pre-grasp stand-off behind the grasp along -z (m).", min=0.0, max=2.0)
    retreat_distance: float = option(0.10, "Lift after closing, along the support plane's normal (or -z) (m).",
                                     min=0.0, max=2.0)
    clearance: float = option(0.015, "Pre-grasp opening beyond the contact width, per side (m); at most the "
                              "gripper's max_opening.", min=0.0, max=1.0)
    margin: float = option(0.005, "Room kept between the palm and the object and between the gripper and the "
                           "support plane when choosing the depth (m); an object lying too low for it is also "
                           "tried with a fifth of it to the plane.", min=0.0, max=0.1)
    samples: int = option(48, "Perturbed trials per candidate for the quality estimate.", min=1, max=4096)
    position_error: float = option(0.005, "RMS gripper-to-object position error the quality assumes (m).",
                                   min=0.0, max=0.1)
    rotation_error_deg: float = option(3.0, "RMS gripper-to-object rotation error the quality assumes (deg).",
                                       min=0.0, max=45.0)
    friction: float = option(0.5, "Mean friction coefficient the quality assumes.", min=0.0, max=5.0)
    friction_sd: float = option(0.1, "Its standard deviation.", min=0.0, max=5.0)
    max_normal_angle_deg: float = option(15.0, "Closing directions whose contact normals are further off than "
                                         "this are not tried (deg).", min=0.0, max=89.0)
    seed: int = option(0, "Seed of the perturbation draws (the result is deterministic).", min=0)

    def to_dict(self):
        return asdict(self)


# --- superquadric geometry, vectorised over rows ------------------------------------------

def _log_f_parts(q, e):
    """(log|x|, log|y|, log|z|, log of the xy term, lA, log F) at (M, 3) points of the unit-size superquadric."""
    e1, e2 = e
    with np.errstate(divide="ignore", invalid="ignore"):
        lx, ly, lz = (np.log(np.abs(q[:, i])) for i in range(3))
        la = np.logaddexp(2.0 / e2 * lx, 2.0 / e2 * ly)
        lA = e2 / e1 * la
        lB = 2.0 / e1 * lz
        lF = np.logaddexp(lA, lB)
    return lx, ly, lz, la, lA, lF


def _log_f(q, e):
    """log F alone (as ``_log_f_and_grad`` gives it: -1e300 at the centre) at (M, 3) points."""
    lF = _log_f_parts(q, e)[5]
    return np.where(np.isneginf(lF) | np.isnan(lF), -1e300, lF)


def _log_f_and_grad(q, e):
    """log F and grad(log F) at (M, 3) points of the unit-size superquadric with exponents e (2,)."""
    e1, e2 = e
    lx, ly, lz, la, lA, lF = _log_f_parts(q, e)
    with np.errstate(divide="ignore", invalid="ignore"):
        gx = np.sign(q[:, 0]) * (2.0 / e1) * np.exp(lA - la + (2.0 / e2 - 1.0) * lx - lF)
        gy = np.sign(q[:, 1]) * (2.0 / e1) * np.exp(lA - la + (2.0 / e2 - 1.0) * ly - lF)
        gz = np.sign(q[:, 2]) * (2.0 / e1) * np.exp((2.0 / e1 - 1.0) * lz - lF)
    g = np.nan_to_num(np.column_stack([gx, gy, gz]))
    lF = np.where(np.isneginf(lF) | np.isnan(lF), -1e300, lF)
    return lF, g


def line_intersection(p0, d, a, e, iterations=8):
    """Where lines meet a superquadric, in its own frame.

    p0, d : (M, 3) a point on each line and its unit direction; a : (M, 3) or (3,)
    sizes; e : (2,) exponents (< 2). Returns (hit (M,) bool, s_lo (M,), s_hi (M,),
    n_lo (M, 3), n_hi (M, 3)): the line parameters of the two surface points
    (p0 + s d) and the unit outward normals there. The interior point is where the
    line comes closest to the centre in the superquadric's own scaled metric
    (exact for an ellipsoid), improved by a golden-section search when that point
    is outside; each root then follows from Newton's method on the gauge
    G = F^(e1/2), which is convex along the line, started from outside (monotone).
    """
    a = np.broadcast_to(np.asarray(a, float), p0.shape)
    e = np.minimum(np.asarray(e, float), E_MAX)
    P, D = p0 / a, d / a   # unit-size coordinates; s keeps its meaning
    dd = np.einsum("ij,ij->i", D, D)
    s_in = -np.einsum("ij,ij->i", P, D) / dd
    lg_in = 0.5 * e[0] * _log_f(P + s_in[:, None] * D, e)
    span = 2.0 * np.sqrt(3.0) / np.sqrt(dd)   # the unit superquadric lies in the cube |q| <= 1
    out = lg_in >= 0
    if out.any():  # golden-section search for the gauge's minimum along the line
        lo, hi = s_in[out] - span[out], s_in[out] + span[out]
        Po, Do = P[out], D[out]
        g = 0.5 * (math.sqrt(5) - 1)
        for _ in range(24):
            m1, m2 = hi - g * (hi - lo), lo + g * (hi - lo)
            f1 = _log_f(Po + m1[:, None] * Do, e)
            f2 = _log_f(Po + m2[:, None] * Do, e)
            left = f1 < f2
            hi = np.where(left, m2, hi)
            lo = np.where(left, lo, m1)
        s_best = 0.5 * (lo + hi)
        s_in[out] = s_best
        lg_in[out] = 0.5 * e[0] * _log_f(Po + s_best[:, None] * Do, e)
    hit = lg_in < 0
    roots, normals = [], []
    for sign in (-1.0, 1.0):
        s = s_in + sign * span
        for _ in range(iterations):
            lf, gr = _log_f_and_grad(P + s[:, None] * D, e)
            lg = 0.5 * e[0] * lf
            slope = 0.5 * e[0] * np.einsum("ij,ij->i", gr, D) * sign   # d log G / d(outward distance)
            step = -np.expm1(-lg) / np.maximum(slope, 1e-12)
            s = s - sign * np.where(lg > 0, step, 0.0)
        _, gr = _log_f_and_grad(P + s[:, None] * D, e)
        n = gr / a
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        roots.append(s)
        normals.append(n)
    return hit, roots[0], roots[1], normals[0], normals[1]


def support(n_local, a, e):
    """(M,) support h(n) = max over the solid of n . q, for (M, 3) local directions and (M, 3) or (3,) sizes."""
    a = np.broadcast_to(np.asarray(a, float), n_local.shape)
    return sq.support_local(n_local * a, np.ones(3), np.minimum(np.asarray(e, float), E_MAX))


# --- the gripper as boxes --------------------------------------------------------------------

def gripper_boxes(g, opening, back=0.0):
    """(3, 2, 3) boxes [lower corner, upper corner] in the gripper frame: the +y finger, the -y
    finger (at ``opening``) and the palm, each stretched ``back`` along -z (its approach corridor)."""
    f_lo, f_hi = g.palm_face, g.pad_length / 2
    hx, o = g.finger_width / 2, opening / 2
    px, py, pz = g.palm[0] / 2, g.palm[1] / 2, g.palm[2]
    return np.array([
        [[-hx, o, f_lo - back], [hx, o + g.finger_thickness, f_hi]],
        [[-hx, -o - g.finger_thickness, f_lo - back], [hx, -o, f_hi]],
        [[-px, -py, f_lo - pz - back], [px, py, f_lo]],
    ])


def gripper_boxes_at(g, openings, back=0.0):
    """(M, 3, 2, 3) ``gripper_boxes`` at each of the (M,) ``openings`` (the same numbers, in one go)."""
    o = np.asarray(openings, float) / 2
    out = np.repeat(gripper_boxes(g, 0.0, back)[None], len(o), axis=0)
    out[:, 0, :, 1] += o[:, None]
    out[:, 1, :, 1] -= o[:, None]
    return out


def clear_of_boxes(boxes, c, Rl, a, e, margin):
    """(M,) bool: the superquadric is clear of every box (separating-axis test, conservative).

    boxes (B, 2, 3) in the gripper frame (shared or (M, B, 2, 3)); c (M, 3) the
    superquadric's centre and Rl (M, 3, 3) its axes, in the gripper frame; a (M, 3).
    Axes tried: the gripper's three and the superquadric's three.
    """
    M = len(c)
    boxes = np.broadcast_to(boxes, (M,) + boxes.shape[-3:])
    axes = np.concatenate([np.broadcast_to(np.eye(3), (M, 3, 3)), np.swapaxes(Rl, 1, 2)], axis=1)  # (M, 6, 3)
    n_local = np.einsum("mji,mkj->mki", Rl, axes)   # each axis in the superquadric's frame
    h = support(n_local.reshape(-1, 3), np.repeat(a, 6, axis=0), e).reshape(M, 6)
    oc = np.einsum("mkj,mj->mk", axes, c)
    clear = np.ones(M, bool)
    for b in range(boxes.shape[1]):
        lo, hi = boxes[:, b, 0], boxes[:, b, 1]
        bc, bh = (lo + hi) / 2, (hi - lo) / 2
        proj_c = np.einsum("mkj,mj->mk", axes, bc)
        proj_h = np.einsum("mkj,mj->mk", np.abs(axes), bh)
        gap = np.abs(proj_c - oc) - proj_h - h
        clear &= (gap > margin).any(axis=1)
    return clear


# --- candidates ----------------------------------------------------------------------------

def closing_directions(step_deg=22.5):
    """(K, 3) closing directions in the superquadric's frame: its axes and between each pair."""
    dirs = [np.eye(3)[i] for i in range(3)]
    n = int(round(90 / step_deg))
    for i, j in ((0, 1), (1, 2), (0, 2)):
        for k in range(1, 2 * n):
            if k == n:
                continue
            t = math.radians(k * step_deg)
            v = np.zeros(3)
            v[i], v[j] = math.cos(t), math.sin(t)
            dirs.append(v)
    return np.array(dirs)


@dataclass
class Candidates:
    R: np.ndarray          # (N, 3, 3) world_from_grasp rotations
    t: np.ndarray          # (N, 3) origins
    width: np.ndarray      # (N,)
    opening: np.ndarray    # (N,)
    bite: np.ndarray       # (N,) closing line's depth below the object's near side
    depth: np.ndarray      # (N,) offset of the closing line from the centre along z
    normal_angle: np.ndarray  # (N,) deg, worst contact normal off the closing line
    contacts: np.ndarray   # (N, 2, 3) world
    normals: np.ndarray    # (N, 2, 3) world, outward
    rejected: dict = field(default_factory=dict)
    source: np.ndarray | None = None   # (N,) which of the rows given to _contact_checks each one is
    side: np.ndarray | None = None     # (N,) the origin slid along x off the central closing line (None: 0)


def _frames(c_world, down, step_deg, extra):
    """Approach directions around each closing direction: (z (N, 3), index of its closing direction (N,))."""
    zs, idx = [], []
    for k, c in enumerate(c_world):
        u = down - c * (down @ c)
        if np.linalg.norm(u) < 1e-6:
            u = np.cross(c, [1.0, 0.0, 0.0]) if abs(c[0]) < 0.9 else np.cross(c, [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(c, u)
        betas = np.radians(np.arange(0.0, 360.0, step_deg))
        z = np.cos(betas)[:, None] * u + np.sin(betas)[:, None] * v
        ex = [s * ax for ax in extra for s in (1.0, -1.0) if abs(ax @ c) < 1e-6]
        if ex:
            z = np.concatenate([z, ex])
        close = np.triu(z @ z.T >= math.cos(math.radians(2.0)), 1)   # a later direction near an earlier one
        keep = ~close.any(axis=0)
        zs.append(z[keep])
        idx += [k] * int(keep.sum())
    return np.concatenate(zs), np.array(idx)


def gripper_corners(g, opening, width, back):
    """(M, K, 3) gripper-frame corners of the fingers and the palm over the motion: at the pre-grasp
    (``back`` along -z) and the grasp with the fingers at ``opening``, and closed to ``width``."""
    opening, width = np.atleast_1d(opening), np.atleast_1d(width)
    hx, ft = g.finger_width / 2, g.finger_thickness
    f_lo, f_hi = g.palm_face, g.pad_length / 2
    px, py, pz = g.palm[0] / 2, g.palm[1] / 2, g.palm[2]
    palm = np.array([[sx * px, sy * py, z] for sx in (-1, 1) for sy in (-1, 1) for z in (f_lo - pz, f_lo)])
    out = []
    for o, dz in ((opening, -back), (opening, 0.0), (width, 0.0)):
        ys = np.stack([o / 2, o / 2 + ft, -o / 2, -o / 2 - ft], axis=1)              # (M, 4)
        xs, zs = np.array([-hx, hx]), np.array([f_lo, f_hi]) + dz
        c = np.zeros((len(o), 4, 2, 2, 3))
        c[..., 0] = xs[None, None, :, None]
        c[..., 1] = ys[:, :, None, None]
        c[..., 2] = zs[None, None, None, :]
        out.append(c.reshape(len(o), 16, 3))
        if dz != 0.0 or o is opening:
            out.append(np.broadcast_to(palm + [0.0, 0.0, dz], (len(o), 8, 3)))
    return np.concatenate(out, axis=1)


def lowest_corner(g, plane, R, t, opening, width, back):
    """(N,) the lowest plane distance of any gripper corner over the approach and the grasp
    (the retreat lifts along the plane's normal, so it only goes up)."""
    if plane is None:
        return np.full(len(t), np.inf)
    corners = gripper_corners(g, opening, width, back)
    Rn = np.einsum("nji,j->ni", R, plane[:3])            # the plane normal in each gripper frame
    return (np.einsum("nkj,nj->nk", corners, Rn) + (t @ plane[:3] + plane[3])[:, None]).min(axis=1)


def make_candidates(x, g, plane, opt, units_m):
    """Nominal candidates on superquadric ``x`` (N may be 0); lengths in the superquadric's units."""
    a, e = x[0:3], np.minimum(x[3:5], E_MAX)
    R_sq, centre = sq.rotation(x), x[8:11]
    rejected = {}
    grid = closing_directions()
    cl, width_c, narrowest = _closing_chords(np.concatenate([grid, _level_directions(R_sq, plane, grid)]), a, e, g,
                                             opt, units_m, rejected)
    if cl is None:
        return None, rejected, narrowest
    R, z, y, wc, opening, hz = _approach_frames(cl, width_c, R_sq, a, e, plane, g, opt, units_m)
    back = opt.approach_distance * units_m
    variants = _depth_variants(g, plane, R, z, centre, opening, wc, hz, back, opt.margin * units_m, units_m)
    rejected["no depth clears the palm and the support plane"] = int((~np.any([v[1] for v in variants], axis=0)).sum())
    sel = np.concatenate([np.flatnonzero(v[1]) for v in variants])
    depth = np.concatenate([v[0][v[1]] for v in variants])
    R, z, y, opening, wc, hz = R[sel], z[sel], y[sel], opening[sel], wc[sel], hz[sel]
    bite = hz + depth
    if not len(z):
        return None, rejected, narrowest
    t = centre + depth[:, None] * z
    cand = _contact_checks(a, e, R_sq, centre, g, plane, R, t, y, opening, bite, depth, back, opt, units_m,
                           rejected)
    return cand, rejected, narrowest


def _level_directions(R_sq, plane, grid):
    """(L, 3) superquadric-frame directions, one in each of its axis planes, that lie level (across the support
    plane's normal, or world z in the air) and are not already within 2 deg of one of ``grid`` (K, 3): a round
    bar lying on the table is closed on level, its fingers equally high, however it is turned about its axis."""
    up = R_sq.T @ (plane[:3] if plane is not None else np.array([0.0, 0.0, 1.0]))
    out = []
    for k in range(3):
        v = np.cross(np.eye(3)[k], up)
        n = np.linalg.norm(v)
        if n < 1e-6 or np.abs(grid @ (v / n)).max() >= math.cos(math.radians(2.0)):
            continue
        out.append(v / n)
    return np.array(out).reshape(-1, 3)


def _closing_chords(cl, a, e, g, opt, units_m, rejected):
    """Those of the closing directions ``cl`` (K, 3), superquadric frame, whose central antipodal chord the
    gripper can close on: (directions (M, 3) or None, chord widths (M,), the narrowest chord); counts the
    others in ``rejected``."""
    hit, s_lo, s_hi, n_lo, n_hi = line_intersection(np.zeros_like(cl), cl, a, e)
    cos_lo = -np.einsum("ij,ij->i", n_lo, cl)
    cos_hi = np.einsum("ij,ij->i", n_hi, cl)
    ang = np.degrees(np.arccos(np.clip(np.minimum(cos_lo, cos_hi), -1, 1)))
    width = s_hi - s_lo
    max_w = g.max_opening - WIDTH_SLACK * units_m
    ok = hit & (ang <= opt.max_normal_angle_deg)
    rejected["closing direction off the contact normals"] = int((~ok).sum())
    narrowest = float(width[ok].min()) if ok.any() else float(width.min())
    wide = ok & (width > max_w)
    rejected["wider than the gripper opens"] = int(wide.sum())
    ok &= ~wide
    if not ok.any():
        return None, None, narrowest
    return cl[ok], width[ok], narrowest


def _approach_frames(cl, width_c, R_sq, a, e, plane, g, opt, units_m):
    """Grasp frames about each closing direction (approaches every 15 deg and along the axes): (R (N, 3, 3),
    approach z (N, 3), closing y (N, 3), chord widths (N,), openings (N,), the object's half-extent along z (N,))."""
    c_world = cl @ R_sq.T
    down = -plane[:3] if plane is not None else np.array([0.0, 0.0, -1.0])
    z, k = _frames(c_world, down, 15.0, [R_sq[:, i] for i in range(3)])
    y = c_world[k]
    flip = np.einsum("ij,j->i", np.cross(y, z), -down) < -1e-9   # x = y x z towards "up" (a fixed handedness)
    y[flip] = -y[flip]
    xg = np.cross(y, z)
    R = np.stack([xg, y, z], axis=2)
    wc = width_c[k]
    opening = np.minimum(g.max_opening, wc + 2 * opt.clearance * units_m)
    hz = support(z @ R_sq, a, e)                        # object's half-extent along the approach
    return R, z, y, wc, opening, hz


def _depth_variants(g, plane, R, z, centre, opening, wc, hz, back, margin, units_m):
    """[(depth (N,), usable (N,) bool)] with one, two and three margins of room, and a last one with a
    fifth of a margin to the plane (for an object lying lower than the pads reach with more).

    Depth: the closing line through the centre, moved towards the palm as the palm and the plane need
    (the trials then choose between more bite and more room); a variant repeating an earlier depth is dropped."""
    h0 = slope = None
    if plane is not None:
        h0 = lowest_corner(g, plane, R, np.broadcast_to(centre, z.shape), opening, wc, back)
        slope = z @ plane[:3]                            # corner heights change by slope * depth
    variants = []
    for m, m_plane in ((margin, margin), (2 * margin, 2 * margin), (3 * margin, 3 * margin),
                       (margin, margin / LOW_ROOM_DIVISOR)):
        d_hi = (g.finger_length - g.pad_length / 2 - m) - hz
        d_lo = np.full(len(z), -np.inf)
        if plane is not None:
            need = TABLE_CLEARANCE * units_m + m_plane
            down_going, up_going = slope < -1e-9, slope > 1e-9
            d_hi = np.where(down_going, np.minimum(d_hi, (h0 - need) / np.where(down_going, -slope, 1.0)), d_hi)
            d_lo = np.where(up_going, (need - h0) / np.where(up_going, slope, 1.0), d_lo)
            d_hi = np.where(~(down_going | up_going) & (h0 < need), -np.inf, d_hi)
        depth = np.clip(0.0, d_lo, d_hi)
        ok_v = (d_lo <= d_hi) & (hz + depth >= max(margin, g.pad_length / 4)) & (depth <= hz - margin)
        for prev_depth, prev_ok in variants:
            ok_v &= ~(prev_ok & np.isclose(prev_depth, depth, rtol=0.0, atol=0.1 * margin + 1e-12))
        variants.append((depth, ok_v))
    return variants


def _contact_checks(a, e, R_sq, centre, g, plane, R, t, y, opening, bite, depth, back, opt, units_m, rejected):
    """The candidates at grasp origins ``t`` whose actual closing line meets the object inside the friction
    cone and the opening, with fingers, palm and plane clear (nominally): Candidates or None."""
    p0 = (t - centre) @ R_sq
    hit, s_lo, s_hi, n_lo, n_hi = line_intersection(p0, y @ R_sq, a, e)
    w = s_hi - s_lo
    cos_lo = -np.einsum("ij,ij->i", n_lo, y @ R_sq)
    cos_hi = np.einsum("ij,ij->i", n_hi, y @ R_sq)
    ang = np.degrees(np.arccos(np.clip(np.minimum(cos_lo, cos_hi), -1, 1)))
    good = hit & (w <= opening - WIDTH_SLACK * units_m) & (ang <= math.degrees(math.atan(opt.friction)))
    rejected["contacts off the friction cone or too wide at that depth"] = int((~good).sum())
    # nominal collisions: fingers and palm along the approach, and the plane
    Rl = np.einsum("nji,jk->nik", R, R_sq)               # grasp_from_sq rotations
    cg = np.einsum("nji,nj->ni", R, centre - t)
    boxes = gripper_boxes_at(g, opening, back)
    clear = clear_of_boxes(boxes, cg, Rl, np.broadcast_to(a, cg.shape), e, 0.0)
    rejected["fingers or palm hit the object"] = int((good & ~clear).sum())
    good &= clear
    if plane is not None:
        low = lowest_corner(g, plane, R, t, opening, w, back)
        under = low < TABLE_CLEARANCE * units_m
        rejected["gripper below the support plane"] = int((good & under).sum())
        good &= ~under
    if not good.any():
        return None
    sel = np.flatnonzero(good)
    contacts = np.stack([t[sel] + s_lo[sel, None] * y[sel], t[sel] + s_hi[sel, None] * y[sel]], axis=1)
    normals = np.stack([n_lo[sel] @ R_sq.T, n_hi[sel] @ R_sq.T], axis=1)
    return Candidates(R[sel], t[sel], w[sel], opening[sel], bite[sel], depth[sel], ang[sel], contacts, normals,
                      rejected, sel)


# --- quality -----------------------------------------------------------------------------

@dataclass
class Uncertainty:
    """What the quality assumes (lengths in the superquadric's units, angles in radians)."""

    gripper_position: float      # RMS, 3D
    gripper_rotation: float      # RMS, 3D
    object_position: float       # RMS, 3D
    object_rotation: float       # RMS, 3D
    object_size: np.ndarray      # (3,) relative size error (1 sigma) per superquadric axis
    friction: float
    friction_sd: float
    trust: float                 # probability the superquadric describes the object

    def to_dict(self, units):
        """Every quantity with its unit: lengths in ``units`` (say so in their ``units`` key), angles in
        degrees (``_deg``), the size error as a fraction of each half-extent (``_fraction``), the
        friction coefficient and the trust as plain numbers (dimensionless)."""
        return {"gripper_position_rms": self.gripper_position, "gripper_rotation_rms_deg": math.degrees(self.gripper_rotation),
                "object_position_rms": self.object_position, "object_rotation_rms_deg": math.degrees(self.object_rotation),
                "object_size_sd_fraction": self.object_size.tolist(), "friction_mean": self.friction,
                "friction_sd": self.friction_sd, "model_trust": self.trust, "units": units,
                "units_apply_to": ["gripper_position_rms", "object_position_rms"]}


def uncertainty_for(x, quality, opt, units_m):
    """The perturbation model from the options and the reconstruction's quality block."""
    conf = quality.get("confidence") if isinstance(quality, dict) else None
    conf = 0.5 if conf is None else float(np.clip(conf, 0.0, 1.0))
    lack = 1.0 - conf
    size = np.full(3, 0.02 + 0.08 * lack)
    weak = quality.get("weakest_direction") if isinstance(quality, dict) else None
    coverage = quality.get("view_coverage") if isinstance(quality, dict) else None
    if weak is not None and coverage is not None:
        w = np.asarray(weak, float)
        w /= max(np.linalg.norm(w), 1e-12)
        along = (sq.rotation(x).T @ w) ** 2           # how much each axis lies along the weak direction
        size *= 1.0 + 9.0 * (1.0 - float(np.clip(coverage, 0.0, 1.0))) * along
    return Uncertainty(opt.position_error * units_m, math.radians(opt.rotation_error_deg),
                       (0.001 + 0.004 * lack) * units_m, math.radians(1.0 + 4.0 * lack), size,
                       opt.friction, opt.friction_sd, 0.5 + 0.5 * conf)


@dataclass
class Draws:
    """S perturbations, drawn once and shared by every candidate (common random numbers)."""

    gt: np.ndarray    # (S, 3) gripper shift, gripper frame
    gR: np.ndarray    # (S, 3, 3) gripper turn about its origin
    ot: np.ndarray    # (S, 3) object shift, world
    oR: np.ndarray    # (S, 3, 3) object turn about its centre, world
    osz: np.ndarray   # (S, 3) object size factors per axis
    mu: np.ndarray    # (S,) friction coefficients

    def take(self, sl):
        return Draws(self.gt[sl], self.gR[sl], self.ot[sl], self.oR[sl], self.osz[sl], self.mu[sl])


def draw_perturbations(unc, samples, seed):
    rng = np.random.default_rng(seed)
    per_axis = 1.0 / math.sqrt(3.0)
    return Draws(rng.normal(size=(samples, 3)) * unc.gripper_position * per_axis,
                 matrix_from_rotvec(rng.normal(size=(samples, 3)) * unc.gripper_rotation * per_axis),
                 rng.normal(size=(samples, 3)) * unc.object_position * per_axis,
                 matrix_from_rotvec(rng.normal(size=(samples, 3)) * unc.object_rotation * per_axis),
                 np.clip(1.0 + rng.normal(size=(samples, 3)) * unc.object_size, 0.5, 1.5),
                 np.clip(rng.normal(unc.friction, unc.friction_sd, size=samples), 0.0, None))


def blocked_by_part(xj, R, t, opening, g, back, R_j=None, c_j=None, a_j=None):
    """(M,) bool: another part ``xj`` (11,) is in the way of grasps (R (M, 3, 3), t (M, 3), opening (M,)):
    it meets the closing line between the open fingers (their thickness included) or touches a finger
    or the palm along the approach corridor. ``R_j``, ``c_j``, ``a_j`` (M, ...) override its pose and
    sizes (a perturbed trial)."""
    M = len(t)
    e = np.minimum(xj[3:5], E_MAX)
    R_j = np.broadcast_to(sq.rotation(xj), (M, 3, 3)) if R_j is None else R_j
    c_j = np.broadcast_to(xj[8:11], (M, 3)) if c_j is None else c_j
    a_j = np.broadcast_to(xj[0:3], (M, 3)) if a_j is None else a_j
    p0 = np.einsum("mji,mj->mi", R_j, t - c_j)                 # the grasp origin in the part's frame
    d = np.einsum("mji,mj->mi", R_j, R[:, :, 1])               # the closing direction there
    hit, s_lo, s_hi, _, _ = line_intersection(p0, d, a_j, e)
    reach = opening / 2 + g.finger_thickness
    on_line = hit & (s_hi >= -reach) & (s_lo <= reach)
    boxes = gripper_boxes_at(g, opening, back)
    cg = np.einsum("mji,mj->mi", R, c_j - t)
    Rgl = np.einsum("mji,mjk->mik", R, R_j)                    # grasp_from_part
    return on_line | ~clear_of_boxes(boxes, cg, Rgl, a_j, e, 0.0)


def trial_success(x, g, plane, cand, draws, opt, units_m, rows=None, others=()):
    """(N, S) bool: which candidates (``rows`` of ``cand``, default all) succeed in which perturbed trial.

    ``others``: the object's other parts ((11,) each), moved with the grasped part (rigidly about its
    centre) and resized alike; a trial fails when one of them is in the way (``blocked_by_part``)."""
    rows = np.arange(len(cand.t)) if rows is None else np.asarray(rows)
    R_c, t_c, open_c, width_c = cand.R[rows], cand.t[rows], cand.opening[rows], cand.width[rows]
    gt, gR, ot, oR, osz, mu = draws.gt, draws.gR, draws.ot, draws.oR, draws.osz, draws.mu
    S, N = len(mu), len(rows)
    a, e = x[0:3], np.minimum(x[3:5], E_MAX)
    R_sq, centre = sq.rotation(x), x[8:11]
    # perturbed gripper poses (N, S): world_from_grasp @ delta (delta about the grasp origin)
    Rg = np.einsum("nij,sjk->nsik", R_c, gR).reshape(-1, 3, 3)
    tg = (t_c[:, None, :] + np.einsum("nij,sj->nsi", R_c, gt)).reshape(-1, 3)
    # perturbed object: rotated about its centre, moved, resized
    Ro = np.broadcast_to(np.einsum("sij,jk->sik", oR, R_sq), (N, S, 3, 3)).reshape(-1, 3, 3)
    co = np.broadcast_to(centre + ot, (N, S, 3)).reshape(-1, 3)
    ao = np.broadcast_to(a * osz, (N, S, 3)).reshape(-1, 3)
    mu_r = np.broadcast_to(mu, (N, S)).reshape(-1)
    # closing line in the object's frame
    Rl = np.einsum("mji,mjk->mik", Ro, Rg)                 # sq_from_grasp rotation
    p0 = np.einsum("mji,mj->mi", Ro, tg - co)
    dl = Rl[:, :, 1]
    hit, s_lo, s_hi, n_lo, n_hi = line_intersection(p0, dl, ao, e)
    cos_lim = 1.0 / np.sqrt(1.0 + mu_r ** 2)
    ok = hit & (-np.einsum("ij,ij->i", n_lo, dl) >= cos_lim) & (np.einsum("ij,ij->i", n_hi, dl) >= cos_lim)
    opening = np.repeat(open_c, S)
    ok &= (s_hi - s_lo) <= opening - WIDTH_SLACK * units_m
    # collisions along the approach (object in the grasp frame)
    back = opt.approach_distance * units_m
    boxes = gripper_boxes_at(g, open_c, back)
    cg = np.einsum("mji,mj->mi", Rg, co - tg)
    Rgl = np.einsum("mji,mjk->mik", Rg, Ro)                # grasp_from_sq
    ok &= clear_of_boxes(np.repeat(boxes, S, axis=0), cg, Rgl, ao, e, 0.0)
    if plane is not None:
        low = lowest_corner(g, plane, Rg, tg, opening, np.repeat(width_c, S), back)
        ok &= low >= TABLE_CLEARANCE * units_m
    for xj in others:                 # each other part checked on the trials still standing (row by row: the same)
        live = np.flatnonzero(ok)
        if not len(live):
            break
        R_j = np.broadcast_to(np.einsum("sij,jk->sik", oR, sq.rotation(xj)), (N, S, 3, 3)).reshape(-1, 3, 3)
        c_j = np.broadcast_to(centre + ot + np.einsum("sij,j->si", oR, xj[8:11] - centre), (N, S, 3)).reshape(-1, 3)
        a_j = np.broadcast_to(xj[0:3] * osz, (N, S, 3)).reshape(-1, 3)
        ok[live] = ~blocked_by_part(xj, Rg[live], tg[live], opening[live], g, back, R_j[live], c_j[live], a_j[live])
    return ok.reshape(N, S)


# --- planning --------------------------------------------------------------------------------

@dataclass
class Plan:
    grasps: list               # dicts, best first
    message: str
    uncertainty: Uncertainty
    candidates: int
    rejected: dict
    time_s: float


def _kind(z, down):
    c = float(z @ down)
    return "top" if c >= math.cos(math.radians(30)) else "side" if abs(c) <= math.sin(math.radians(30)) else "oblique"


def _near(Ri, ti, Rj, tj, dist):
    """Same grasp within ``dist`` and 15 deg (a half turn about z is the same grasp)."""
    if np.linalg.norm(ti - tj) > dist:
        return False
    zc = Ri[:, 2] @ Rj[:, 2]
    yc = abs(Ri[:, 1] @ Rj[:, 1])
    return zc >= math.cos(math.radians(15)) and yc >= math.cos(math.radians(15))


OTHER_PART = "closing line or gripper meets another part"
MOVE_BACK = (0.25, 0.5, 0.75, 1.0)   # a blocked grasp pulled back by these fractions of the pad length ...
MOVE_SIDE = (0.25, 0.5, 0.75, 1.0, 1.5)  # ... and slid sideways by these of the finger width (_moved_clear)


def _part_candidates(X, k, g, plane, opt, units_m):
    """make_candidates on part k of the (K, 11) stack, less those another part is in the way of."""
    cand, rejected, narrowest = make_candidates(X[k], g, plane, opt, units_m)
    if len(X) == 1:
        return cand, rejected, narrowest
    rejected[OTHER_PART] = 0
    if cand is None:
        return cand, rejected, narrowest
    blocked = _blocked_by_others(X, k, cand.R, cand.t, cand.opening, g, opt.approach_distance * units_m)
    moved, rescued = (_moved_clear(X, k, cand, blocked, g, plane, opt, units_m) if blocked.any()
                      else (None, np.zeros(0, bool)))
    rejected[OTHER_PART] = int(blocked.sum()) - int(rescued.sum())
    pieces = [_rows(cand, ~blocked)] + ([moved] if moved is not None else [])
    pieces = [c for c in pieces if len(c.t)]
    if not pieces:
        return None, rejected, narrowest
    return _joined(pieces, rejected), rejected, narrowest


def _blocked_by_others(X, k, R, t, opening, g, back):
    """(M,) bool: grasps of part k that another part of the stack is in the way of."""
    blocked = np.zeros(len(t), bool)
    for j in range(len(X)):           # each other part checked on the grasps still free (row by row: the same)
        free = np.flatnonzero(~blocked)
        if j != k and len(free):
            blocked[free] = blocked_by_part(X[j], R[free], t[free], opening[free], g, back)
    return blocked


def _rows(cand, sel):
    """The candidates ``sel`` (bool or indices) of ``cand``."""
    return Candidates(cand.R[sel], cand.t[sel], cand.width[sel], cand.opening[sel], cand.bite[sel],
                      cand.depth[sel], cand.normal_angle[sel], cand.contacts[sel], cand.normals[sel],
                      side=None if cand.side is None else cand.side[sel])


def _joined(cands, rejected):
    """Several Candidates as one (their rows in order)."""
    if len(cands) == 1:
        return cands[0]
    side = None if all(c.side is None for c in cands) else np.concatenate(
        [np.zeros(len(c.t)) if c.side is None else c.side for c in cands])
    return Candidates(*(np.concatenate([getattr(c, f) for c in cands]) for f in
                        ("R", "t", "width", "opening", "bite", "depth", "normal_angle", "contacts", "normals")),
                      rejected, side=side)


def _moved_clear(X, k, cand, blocked, g, plane, opt, units_m):
    """The ``blocked`` grasps of part k moved out of the other parts' way: each grasp origin pulled back
    along -z (a shallower bite: ``MOVE_BACK`` of the pad length, the bite kept at least a quarter pad and
    a margin) and slid along x (the pads' width: ``MOVE_SIDE`` of the finger width, either way), alone and
    together, each move checked again as a new candidate (contacts, friction cone, own part, plane) and
    against every other part. A handle that reaches out of a mug's body is held by its outer end this way,
    its fingertips short of the body. (Candidates of the moves that clear or None, (M,) bool: which
    blocked grasps have at least one.)"""
    x = X[k]
    a, e = x[0:3], np.minimum(x[3:5], E_MAX)
    R_sq, centre = sq.rotation(x), x[8:11]
    idx = np.flatnonzero(blocked)
    moves = [(b * g.pad_length, s * g.finger_width) for b in (0.0,) + MOVE_BACK
             for s in (0.0,) + tuple(v for m in MOVE_SIDE for v in (m, -m)) if (b, s) != (0.0, 0.0)]
    if not moves:
        return None, np.zeros(len(idx), bool)
    back_m, side_m = (np.repeat(np.array(v), len(idx)) for v in zip(*moves))
    src = np.tile(idx, len(moves))
    R = cand.R[src]
    bite, depth = cand.bite[src] - back_m, cand.depth[src] - back_m
    ok = bite >= max(opt.margin * units_m, g.pad_length / 4)
    src, R, bite, depth, back_m, side_m = src[ok], R[ok], bite[ok], depth[ok], back_m[ok], side_m[ok]
    if not len(src):
        return None, np.zeros(len(idx), bool)
    t = cand.t[src] - back_m[:, None] * R[:, :, 2] + side_m[:, None] * R[:, :, 0]
    back = opt.approach_distance * units_m
    moved = _contact_checks(a, e, R_sq, centre, g, plane, R, t, R[:, :, 1], cand.opening[src], bite, depth, back,
                            opt, units_m, {})
    if moved is None:
        return None, np.zeros(len(idx), bool)
    moved.side = side_m[moved.source]
    free = ~_blocked_by_others(X, k, moved.R, moved.t, moved.opening, g, back)
    rescued = np.isin(idx, src[moved.source][free])
    return (_rows(moved, free) if free.any() else None), rescued


def _score(x, others, g, plane, cand, unc, opt, units_m, down):
    """(successes, trials, quality estimate, near-tie preference) of part ``x``'s candidates."""
    draws = draw_perturbations(unc, opt.samples, opt.seed)
    first = min(opt.samples, FIRST_SAMPLES)
    succ = trial_success(x, g, plane, cand, draws.take(slice(0, first)), opt, units_m, others=others).sum(axis=1)
    tried = np.full(len(succ), first)
    if opt.samples > first:
        keep = max(PROMISING, 3 * opt.top)
        best = np.argsort(-succ, kind="stable")[:keep]
        more = trial_success(x, g, plane, cand, draws.take(slice(first, None)), opt, units_m, best, others)
        succ[best] += more.sum(axis=1)
        tried[best] = opt.samples
    quality_est = (succ + 0.5) / (tried + 1.0) * unc.trust
    z = cand.R[:, :, 2]
    hz = cand.bite - cand.depth
    # near ties: top-down, through the centre, closing along a well-constrained direction, narrower
    along = np.abs(cand.R[:, :, 1] @ sq.rotation(x))           # the closing direction on the superquadric's axes
    size_sd = np.sqrt((along ** 2) @ unc.object_size ** 2)
    centred = 1 - np.abs(cand.depth) / np.maximum(hz, 1e-12)
    if cand.side is not None:       # a grasp slid sideways (_moved_clear) is off the centre that way too
        hx = support(cand.R[:, :, 0] @ sq.rotation(x), x[0:3], np.minimum(x[3:5], E_MAX))
        centred = centred - np.abs(cand.side) / np.maximum(hx, 1e-12)
    pref = (0.35 * (1 + z @ down) / 2 + 0.25 * centred
            + 0.3 * unc.object_size.min() / size_sd + 0.1 * (1 - cand.width / g.max_opening))
    return succ, tried, quality_est, pref


def plan_grasps(x, gripper, plane=None, quality=None, options=None, units="m"):
    """Grasps for a superquadric, or the union of several parts, best first.

    Parameters
    ----------
    x : (11,) or (K, 11) float array
        The superquadric, or its K parts, in ``units``: then each grasp names the ``part``
        it holds, and clears every other part.
    gripper : Gripper
        In metres (``read_gripper``, ``preset``).
    plane : (4,) float array, optional
        ``[nx, ny, nz, d]`` (unit normal, object on the +n side): the table, which no
        finger may go through.
    quality : dict, optional
        The superquadric's quality block (confidence, view coverage): widens the margins.
    options : GraspOptions, optional
        Default: the defaults of ``shapesil grasp``.
    units : str, optional
        The superquadric's length unit (default "m").

    Returns
    -------
    Plan
        ``grasps`` (dicts with ``world_from_grasp`` (4, 4), ``width``, ``opening``,
        ``quality`` ...), ``message``, ``uncertainty``, ``candidates``, ``rejected``;
        every length in ``units``.
    """
    opt = options or GraspOptions()
    t0 = time.perf_counter()
    units_m = length_factor("m", units, "superquadric") if units in UNIT_METRES else None
    if units_m is None:
        raise ShapesilError(f"superquadric units {units!r}: the gripper (metres) cannot be converted "
                            f"(known: {', '.join(UNIT_METRES)})")
    g = gripper.in_units(units)
    X = as_parts(x)
    if np.any(X[:, 3:5] > 2.0):
        log.warning("warning: exponents above 2 (a non-convex, pinched superquadric) are planned on as %.2f", E_MAX)
    uncs = [uncertainty_for(xk, quality, opt, units_m) for xk in X]
    unc = uncs[largest_part(X)] if len(X) > 1 else uncs[0]
    per_part = [_part_candidates(X, k, g, plane, opt, units_m) for k in range(len(X))]
    rejected = {}
    for _, rej, _ in per_part:
        for key, v in rej.items():
            rejected[key] = rejected.get(key, 0) + v
    narrowest = min(n for _, _, n in per_part)
    down = -plane[:3] if plane is not None else np.array([0.0, 0.0, -1.0])
    if all(c is None for c, _, _ in per_part):
        return Plan([], _no_grasp_message(rejected, narrowest, g, plane, units_m), unc, 0, rejected,
                    time.perf_counter() - t0)
    cand, part_of, succ, tried, quality_est, pref = _scored(X, per_part, g, plane, uncs, opt, units_m, down, rejected)
    grasps = []
    for rank, i in enumerate(_chosen(cand, quality_est, pref, opt, units_m), 1):
        grasps.append(_grasp_record(cand, i, rank, quality_est, succ, tried, plane, down, opt, units_m))
        if len(X) > 1:
            grasps[-1]["part"] = int(part_of[i])
    msg = _plan_message(grasps, float(quality_est.max()), unc, opt, len(X))
    return Plan(grasps, msg, unc, len(cand.t), rejected, time.perf_counter() - t0)


def _no_grasp_message(rejected, narrowest, g, plane, units_m):
    """Why no candidate survived, from the rejection counts."""
    reasons = {k: v for k, v in rejected.items() if v}
    if narrowest > g.max_opening - WIDTH_SLACK * units_m:
        return (f"no grasp: the object is too wide for the {g.name} gripper (narrowest antipodal width "
                f"{narrowest / units_m * 1000:.0f} mm, the gripper opens {g.max_opening / units_m * 1000:.0f} mm)")
    if plane is not None and (reasons.get("no depth clears the palm and the support plane")
                              or reasons.get("gripper below the support plane")):
        return ("no grasp: the object is too flat on the support plane (every closing line that fits the gripper "
                "would put a finger or the palm below the plane or miss the object)")
    return "no grasp: every candidate collides or misses the friction cone (" + \
        ", ".join(f"{k}: {v}" for k, v in reasons.items()) + ")"


def _scored(X, per_part, g, plane, uncs, opt, units_m, down, rejected):
    """Every part's candidates scored by successive halving (every candidate on the first draws, the
    promising ones on all of them), pooled: (Candidates, part of each, successes, trials, quality, preference)."""
    parts, cands, scores = [], [], []
    for k, (cand, _, _) in enumerate(per_part):
        if cand is None:
            continue
        others = [X[j] for j in range(len(X)) if j != k]
        scores.append(_score(X[k], others, g, plane, cand, uncs[k], opt, units_m, down))
        cands.append(cand)
        parts.append(np.full(len(cand.t), k))
    cand = _joined(cands, rejected)
    part_of = np.concatenate(parts)
    succ, tried, quality_est, pref = (np.concatenate([sc[i] for sc in scores]) for i in range(4))
    return cand, part_of, succ, tried, quality_est, pref


def _chosen(cand, quality_est, pref, opt, units_m):
    """Indices of the best ``opt.top`` candidates at or above ``opt.min_quality``, none within 1 cm (and
    nearly the same orientation) of a better one."""
    order = np.lexsort((-pref, -np.round(quality_est, 9)))
    chosen = []
    dist = 0.01 * units_m
    for i in order:
        if quality_est[i] < opt.min_quality:
            break
        if any(_near(cand.R[i], cand.t[i], cand.R[j], cand.t[j], dist) for j in chosen):
            continue
        chosen.append(i)
        if len(chosen) >= opt.top:
            break
    return chosen


def _grasp_record(cand, i, rank, quality_est, succ, tried, plane, down, opt, units_m):
    """The plan's record of candidate ``i``."""
    T = make_transform(cand.R[i], cand.t[i])
    rdir = plane[:3] if plane is not None else -cand.R[i][:, 2]
    return {
        "rank": rank,
        "quality": float(quality_est[i]),
        "world_from_grasp": T,
        "width": float(cand.width[i]),
        "opening": float(cand.opening[i]),
        "approach_distance": float(opt.approach_distance * units_m),
        "approach": cand.R[i][:, 2],
        "closing": cand.R[i][:, 1],
        "pregrasp_world_from_grasp": T @ make_transform(None, [0.0, 0.0, -opt.approach_distance * units_m]),
        "retreat": {"direction": np.asarray(rdir, float), "distance": float(opt.retreat_distance * units_m)},
        "contacts": cand.contacts[i],
        "normals": cand.normals[i],
        "kind": _kind(cand.R[i][:, 2], down),
        "depth": float(cand.bite[i]),
        "normal_angle_deg": float(cand.normal_angle[i]),
        "trials": {"succeeded": int(succ[i]), "of": int(tried[i])},
    }


def _plan_message(grasps, best, unc, opt, n_parts):
    """The plan's one-line summary."""
    if not grasps:
        msg = f"no grasp at or above --min-quality {opt.min_quality:g} (the best has quality {best:.2f})"
    elif grasps[0]["quality"] < CONFIDENT:
        msg = (f"no confident grasp: the best has quality {grasps[0]['quality']:.2f} (below {CONFIDENT}); "
               + ("the reconstruction's confidence is low" if unc.trust < 0.75 else
                  "it fails too often under the assumed pose and friction errors"))
    else:
        n_conf = sum(1 for gr in grasps if gr["quality"] >= CONFIDENT)
        msg = f"{len(grasps)} grasp(s), {n_conf} confident; best quality {grasps[0]['quality']:.2f} ({grasps[0]['kind']})"
    if n_parts > 1 and grasps:
        msg += f" on the union of {n_parts} parts (part {grasps[0]['part']} best)"
    return msg


# --- flange targets --------------------------------------------------------------------------

def flange_targets(grasp, flange_from_grasp, world_from_base):
    """base_from_flange (4, 4) at the grasp, the pre-grasp and after the retreat."""
    base_from_world = invert(world_from_base)
    grasp_from_flange = invert(flange_from_grasp)
    T = grasp["world_from_grasp"]
    lift = make_transform(None, grasp["retreat"]["direction"] * grasp["retreat"]["distance"])
    return {"base_from_flange": base_from_world @ T @ grasp_from_flange,
            "pregrasp_base_from_flange": base_from_world @ grasp["pregrasp_world_from_grasp"] @ grasp_from_flange,
            "retreat_base_from_flange": base_from_world @ lift @ T @ grasp_from_flange}


def parse_tcp(text):
    """flange_from_grasp (4, 4) from "X,Y,Z[,A,B,C]": the gripper frame in the flange frame, lengths as given
    (the superquadric's units), angles in degrees, R = Rz(A) Ry(B) Rx(C) (KUKA's TOOL_DATA convention)."""
    from stages.geometry.poses import rot_x, rot_y, rot_z

    try:
        v = [float(p) for p in str(text).replace(" ", "").split(",") if p != ""]
    except ValueError:
        raise ShapesilError(f"--tcp: expected X,Y,Z or X,Y,Z,A,B,C (numbers), got {text!r}") from None
    if len(v) not in (3, 6) or not all(math.isfinite(c) for c in v):
        raise ShapesilError(f"--tcp: expected X,Y,Z or X,Y,Z,A,B,C (3 or 6 finite numbers), got {text!r}")
    A, B, C = (math.radians(c) for c in (v[3:] if len(v) == 6 else (0.0, 0.0, 0.0)))
    return make_transform(rot_z(A) @ rot_y(B) @ rot_x(C), v[:3])


# --- files --------------------------------------------------------------------------------------

def support_plane_of(sq_doc, sq_path):
    """The support plane a superquadric.json carries or points at (its views.json), or None."""
    for holder in (sq_doc, sq_doc.get("fit") or {}):
        if isinstance(holder, dict) and holder.get("support_plane") is not None:
            return parse_plane(holder["support_plane"], f"{sq_path}: support_plane")
    ref = (sq_doc.get("fit") or {}).get("views")
    if isinstance(ref, str):
        views = resolve(sq_path, ref)
        if Path(views).is_file():
            try:
                vdoc = load_json(views)
            except ShapesilError:
                return None
            if isinstance(vdoc, dict) and vdoc.get("support_plane") is not None:
                return parse_plane(vdoc["support_plane"], f"{views}: support_plane")
    return None


def run_grasp(superquadric, output, options=None, support_plane=None, handeye=None, tcp=None, moveit=None,
              moveit_frame="world", overwrite=False):
    """``shapesil grasp``: superquadric.json -> grasps.json (and a MoveIt grasp file). Returns the document."""
    opt = options or GraspOptions()
    output = Path(output)
    outputs = [output] + ([Path(moveit)] if moveit else [])
    if moveit and Path(moveit).resolve() == output.resolve():
        raise ShapesilError(f"{moveit}: the MoveIt file must differ from the grasps file")
    for p, writes in zip(outputs, [("grasps", (".json",)), ("moveit", (".yaml", ".yml", ".json"))]):
        check_output(p, overwrite, inputs=[superquadric, handeye, opt.gripper if Path(str(opt.gripper)).suffix else None],
                     command="grasp", writes=writes)
    X, sq_doc = read_superquadric_parts(superquadric)
    x = X[0] if len(X) == 1 else X
    units = sq_doc.get("units", "m")
    gripper = load_gripper(opt.gripper)
    plane, plane_source = support_plane, "--support-plane"
    if plane is None:
        plane, plane_source = support_plane_of(sq_doc, superquadric), "the superquadric's views"
    if plane is None:
        log.info("no support plane (give --support-plane): grasps from every side, below included")
        plane_source = None
    quality = sq_doc.get("quality")
    if not quality:
        log.info("%s has no quality block: the quality assumes a confidence of 0.5", superquadric)
    plan = plan_grasps(x, gripper, plane, quality, opt, units)
    log.info("grasp: %d candidates tried, %d written in %.0f ms", plan.candidates, len(plan.grasps),
             1000 * plan.time_s)
    flange = None
    if handeye is not None or tcp is not None:
        flange = _flange_setup(handeye, tcp, gripper, units)
        for gr in plan.grasps:
            gr["flange"] = flange_targets(gr, flange["flange_from_grasp"], flange["world_from_base"])
    doc = grasps_document(
        plan, gripper, x, units, superquadric=rel(superquadric, output.parent),
        plane=plane, plane_source=plane_source, options=opt.to_dict(), flange=flange)
    moveit_doc = None
    if moveit:
        tcp_T = flange["flange_from_grasp"] if flange else _tcp_in_units(gripper, units)
        if tcp_T is None:
            raise ShapesilError(f"--moveit: the gripper {gripper.name!r} has no flange_from_grasp; give --tcp")
        moveit_doc = moveit_grasps(doc, gripper, tcp_T, flange["world_from_base"] if flange else None, units,
                                   moveit_frame)
    write_json(output, doc)
    if moveit_doc is not None:
        write_moveit(moveit, moveit_doc)
    if plan.grasps and plan.grasps[0]["quality"] >= CONFIDENT:
        log.info("%s", plan.message)
    else:
        log.warning("warning: %s", plan.message)
    return doc


def _tcp_in_units(gripper, units):
    if gripper.flange_from_grasp is None:
        return None
    T = np.array(gripper.flange_from_grasp, float)
    T[:3, 3] *= length_factor(gripper.units, units, "gripper flange_from_grasp")
    return T


def _flange_setup(handeye, tcp, gripper, units):
    """{flange_from_grasp, world_from_base, source} in the superquadric's units."""
    world_from_base, he_path = np.eye(4), None
    if handeye is not None:
        from stages.formats.calibration_files import read_handeye
        from stages.geometry.poses import check_rigid

        _, he = read_handeye(handeye)
        he_path = str(handeye)
        if he.get("world_from_base") is not None:
            world_from_base = check_rigid(he["world_from_base"], f"{handeye}: world_from_base").copy()
            world_from_base[:3, 3] *= length_factor(he.get("units", "m"), units, f"{handeye}")
    if tcp is not None:
        T = parse_tcp(tcp)
        source = f"--tcp {tcp} ({units}, deg)"
    else:
        T = _tcp_in_units(gripper, units)
        if T is None:
            raise ShapesilError(f"flange targets need the tool centre point: give --tcp X,Y,Z[,A,B,C] (the gripper "
                                f"{gripper.name!r} has no flange_from_grasp)")
        source = f"the {gripper.name} gripper's flange_from_grasp"
    return {"flange_from_grasp": T, "world_from_base": world_from_base, "tcp_source": source, "handeye": he_path}
