"""Accuracy of a recovered superquadric against the ground truth.

- ``volume_fraction`` v_f = V_recovered / V_true (the thesis's metric; 1 is exact);
- ``iou``: volumetric intersection over union of the two solids, estimated by
  stratified sampling of their joint bounding box (about 2 million cells, one
  seeded random point in each, so a boundary between grid planes is not missed),
  and so invariant to the superquadric's many equal parameterisations;
- ``centre_error``: distance between the centres, and ``centre_error_relative``
  the same divided by the truth's largest half-extent. A centre is the centroid
  of the solid's volume: a superquadric's own centre for one part (it is
  centrally symmetric), sampled over the union for several parts (and for a
  union truth, ``Union.centre``);
- ``parameters``: per-parameter errors where they mean something, modulo
  symmetry (``orientation_match``). The recovered axes are renamed where they are
  interchangeable (x and y always, all three when either side's exponents are
  alike, the rule ``sq.canonical`` uses) to best match the truth's; then
  ``rotation_error_deg`` is the angle between the frames for a general
  superquadric (modulo its sign flips), modulo the 24 axis permutations for a
  box (its 90-degree symmetries), the angle between the axis directions only
  for a truth round about an axis (a cylinder, a solid of revolution, a1 = a2),
  and None for a sphere; ``rotation_symmetry`` says which. Half-sizes and
  exponents are compared through the same renaming, and the truth is also given
  in the recovered result's form (``truth_in_recovered_form``), so a correct
  result reads equal to it parameter by parameter.

Several parts (a superquadric.json with K > 1 parts, or a union truth): the IoU,
``volume_fraction`` and centre are the union's; ``parameters`` is None with
``parameters_note`` saying why, and ``part_matches`` pairs each recovered part
with a truth part (nearest centres, one-to-one: ``linear_sum_assignment``),
each pair with its own ``parameters`` (None where the truth part has no
equivalent superquadric). ``parts`` and ``truth_parts`` count both sides.

``find_truth`` finds the truth a result was made from: superquadric.json's
``fit.truth``, the truth its views.json names, or ``truth.json`` beside the views.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np

from stages.formats.fileformats import format_string
from stages.formats.solid_file import read_truth
from stages.formats.superquadric_file import as_parts, read_superquadric_parts
from stages.geometry import superquadric as sq
from stages.geometry.poses import matrix_to_zyz


def grid_iou(x, solid, cells=2_000_000):
    """(iou, recovered volume by grid, true volume by grid) on a joint bounding box.

    ``x`` is one superquadric (11,) or the union of parts (K, 11); one part draws
    the very same samples as a (1, 11) stack, so its figures do not depend on the form.
    """
    parts = as_parts(x)
    Vt, _ = solid.mesh(48)
    Vs = np.concatenate([sq.mesh(xk, resolution=48)[0] for xk in parts])
    lo = np.minimum(Vt.min(axis=0), Vs.min(axis=0))
    hi = np.maximum(Vt.max(axis=0), Vs.max(axis=0))
    pad = 0.01 * (hi - lo).max()
    lo, hi = lo - pad, hi + pad
    ext = hi - lo
    step = (np.prod(ext) / cells) ** (1 / 3)
    n = np.maximum(8, np.ceil(ext / step).astype(int))
    axes = [lo[i] + np.arange(n[i]) * ext[i] / n[i] for i in range(3)]
    cellsize = ext / n
    inter = union = a_cnt = b_cnt = 0
    X, Y = np.meshgrid(axes[0], axes[1], indexing="ij")
    xy = np.column_stack([X.ravel(), Y.ravel()])
    chunk = max(1, cells // (4 * len(axes[2])) + 1)
    rng = np.random.default_rng(12345)
    for s in range(0, len(xy), chunk):  # bounded memory
        part = xy[s:s + chunk]
        G = np.column_stack([np.repeat(part, len(axes[2]), axis=0), np.tile(axes[2], len(part))])
        G += rng.random(G.shape) * cellsize  # one random point per cell
        A = solid.contains(G)
        B = sq.union_contains(parts, G)
        inter += np.count_nonzero(A & B)
        union += np.count_nonzero(A | B)
        a_cnt += np.count_nonzero(A)
        b_cnt += np.count_nonzero(B)
    cell = float(np.prod(ext / n))
    return (inter / union if union else 0.0), b_cnt * cell, a_cnt * cell


# --- orientation modulo symmetry ---------------------------------------------------------

SIZE_TOL = 1e-3   # relative: two of the truth's half-sizes are equal (the truth is exact)
ROUND_TOL = 1e-3  # an exponent of the truth is 1 (a round section)


def _signed_permutations(keep_z):
    """Proper signed permutation matrices P (3, 3): renamings of a frame's axes,
    column j of ``R @ P`` being +-column perm[j] of R. All 24, or the 8 that keep z
    as the z axis (up to sign)."""
    out = []
    for perm in itertools.permutations(range(3)):
        if keep_z and perm[2] != 2:
            continue
        for signs in itertools.product((1.0, -1.0), repeat=3):
            P = np.zeros((3, 3))
            P[list(perm), [0, 1, 2]] = signs
            if np.linalg.det(P) > 0:
                out.append(P)
    return out


def _frame_angle_deg(A, B):
    """The angle (degrees) of the rotation taking frame A to frame B."""
    return math.degrees(math.acos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1)))


def _axis_angle_deg(u, v):
    """The angle (degrees, 0..90) between two lines through the origin."""
    return math.degrees(math.acos(np.clip(abs(float(u @ v)), 0, 1)))


def symmetry_of(eq):
    """What of an orientation means something for the truth's equivalent
    superquadric ``eq`` (11,): ("sphere", None), ("axis", k) (round about its
    axis k, or a1 = a2: the direction of axis k only), ("box", None) (its axes are
    alike: modulo the 24 rotations that permute them, its 90-degree symmetries) or
    ("general", None) (modulo its axis sign flips)."""
    a, e = eq[0:3], eq[3:5]
    same = [abs(a[i] - a[j]) <= SIZE_TOL * max(a[i], a[j]) for i, j in ((1, 2), (0, 2), (0, 1))]  # pair opposite k
    alike = sq.exponents_alike(e[0], e[1])
    if alike and abs(e[0] - 1) <= ROUND_TOL and abs(e[1] - 1) <= ROUND_TOL:  # an ellipsoid: every section round
        if all(same):
            return "sphere", None
        if any(same):
            return "axis", same.index(True)
        return "box", None
    if alike:
        return "box", None
    if same[2]:
        return "axis", 2
    return "general", None


SYMMETRY_TEXT = {
    "sphere": "a sphere: every rotation is a symmetry, there is no rotation error",
    "axis": "round (or a1 = a2) about its {axis} axis: the angle between the axis directions only",
    "box": "axes alike (a box, or an ellipsoid with three different axes): modulo the 24 rotations that "
           "permute its axes, its 90-degree symmetries",
    "general": "modulo its axis sign flips (and naming x, y the other way round with a1, a2)",
}


def orientation_match(x, eq):
    """The symmetry-aware rotation error between a recovered superquadric ``x`` and
    the truth's equivalent superquadric ``eq`` (both (11,)).

    The recovered frame may be renamed where its axes are interchangeable: x and y
    always (with a1, a2), all three when the truth's or the fit's exponents are
    alike (``sq.exponents_alike``, the rule ``sq.canonical`` applies), with any
    sign flips. Over those renamings the error is the angle between the frames,
    or, for a truth round about an axis, between that axis's directions; a
    sphere has none. Returns (degrees or None, symmetry kind, axis or None, P):
    ``R_sq @ P`` is the recovered frame named like the truth's.
    """
    kind, k = symmetry_of(eq)
    R_true, R_sq = sq.rotation(eq), sq.rotation(x)
    keep_z = kind == "general" or (kind == "axis" and not sq.exponents_alike(*eq[3:5]))
    keep_z = keep_z and not sq.exponents_alike(*x[3:5])
    cands = _signed_permutations(keep_z)
    full = [_frame_angle_deg(R_true, R_sq @ P) for P in cands]
    if kind == "axis":
        axis = [_axis_angle_deg(R_true[:, k], (R_sq @ P)[:, k]) for P in cands]
        best = min(range(len(cands)), key=lambda i: (round(axis[i], 9), full[i]))
        return axis[best], kind, k, cands[best]
    best = int(np.argmin(full))
    return (None if kind == "sphere" else full[best]), kind, k, cands[best]


def truth_in_form_of(x, eq):
    """The truth's equivalent superquadric ``eq`` (11,) written in the form of the
    recovered ``x``: of the truth's own equal parameterisations (axis sign flips,
    x and y swapped with a1, a2, all renamings when its exponents are alike, any
    turn about a round axis) the one whose frame is nearest x's, angles as
    ``sq.canonical`` reports them (theta within 0.5 deg of upright: theta = psi =
    0, phi the heading). A correct result then reads equal to it, parameter by
    parameter. Returns (11,)."""
    eq = np.asarray(eq, float)
    kind, k = symmetry_of(eq)
    R_true, R_sq = sq.rotation(eq), sq.rotation(x)
    cands = _signed_permutations(keep_z=not sq.exponents_alike(*eq[3:5]))
    Q = min(cands, key=lambda Q: _frame_angle_deg(R_sq, R_true @ Q))
    R, a, e = R_true @ Q, np.abs(Q).T @ eq[0:3], eq[3:5].copy()
    if abs(Q[2, 2]) != 1:
        e = e[::-1]  # renamed z between alike exponents: as sq.canonical does
    if kind == "sphere":
        R = R_sq.copy()
    elif kind == "axis":  # any turn about the round axis: face the recovered frame
        kq = int(np.argmax(np.abs(Q[k])))   # the renamed index of the truth's axis k
        z = R[:, kq]
        o0, o1 = [i for i in range(3) if i != kq]
        u = R_sq[:, o0] - z * (R_sq[:, o0] @ z)
        if np.linalg.norm(u) > 1e-9:
            u /= np.linalg.norm(u)
            R = R.copy()
            R[:, o0] = u
            R[:, o1] = np.cross(z, u) if (o1 - o0) % 3 == 1 else -np.cross(z, u)  # right-handed
    phi, theta, psi = matrix_to_zyz(R)
    if theta < sq.UPRIGHT_SNAP_RAD:
        phi, theta, psi = math.atan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1]), 0.0, 0.0
    return np.array([*a, *e, phi, theta, psi, *eq[8:11]])


def parameter_errors(x, solid):
    """Per-parameter errors where meaningful (None where the truth has no equivalent)."""
    eq = solid.equivalent_superquadric()
    if eq is None:
        return None
    angle, kind, k, P = orientation_match(x, eq)
    sizes = np.abs(P).T @ x[0:3]  # recovered half-sizes along the truth's axes
    same_z = abs(P[2, 2]) == 1
    e_rec = x[3:5] if same_z else x[3:5][::-1]
    text = SYMMETRY_TEXT[kind].format(axis="xyz"[k] if k is not None else "")
    out = {
        "canonical_true": sq.vector_to_params(sq.canonical(np.where(np.arange(11) < 5, np.maximum(eq, 1e-9), eq))),
        "canonical_recovered": sq.vector_to_params(sq.canonical(x)),
        "truth_in_recovered_form": sq.vector_to_params(truth_in_form_of(x, eq)),
        "size_true": eq[0:3].tolist(),
        "size_recovered_matched": sizes.tolist(),
        "size_error": (sizes - eq[0:3]).tolist(),
        "size_error_relative": ((sizes - eq[0:3]) / eq[0:3]).tolist(),
        "rotation_error_deg": angle,
        "rotation_symmetry": text,
        "exponents_true": eq[3:5].tolist(),
        "exponents_recovered": x[3:5].tolist(),
    }
    if np.all(eq[3:5] > 0):
        out["exponent_error"] = (e_rec - eq[3:5]).tolist()
    else:
        out["exponents_note"] = "the truth is a limit case (exponent 0: sharp edges); the fit is bounded below"
    return out


def union_centroid(X, samples_per_part=32768, seed=0):
    """(3,) centroid of the volume of the union of the (K, 11) parts ``X``.

    One part: its centre (a superquadric is centrally symmetric). Several: each
    part's world box sampled with a seeded scrambled Sobol sequence, a sample
    counted for part k only when it lies in part k and in no earlier part (the
    shares ``sq.union_volume`` sums), weighted by the box's volume.
    """
    X = as_parts(X)
    if len(X) == 1:
        return X[0, 8:11].copy()
    from scipy.stats import qmc

    m = int(math.ceil(math.log2(max(samples_per_part, 2))))
    moment, volume = np.zeros(3), 0.0
    for k, x in enumerate(X):
        lo, hi = sq.world_box(x)
        pts = lo + qmc.Sobol(3, scramble=True, seed=seed + k).random_base2(m) * (hi - lo)
        own = sq.contains(x, pts)
        if k:
            own[own] = ~sq.union_contains(X[:k], pts[own])
        w = float(np.prod(hi - lo)) / len(pts)
        moment += w * pts[own].sum(axis=0)
        volume += w * np.count_nonzero(own)
    return moment / volume


def match_parts(X, solid):
    """Pairs (recovered part, truth part) by nearest centres, one-to-one (as many pairs as the
    smaller side has parts), each with its centre distance and ``parameter_errors``."""
    from scipy.optimize import linear_sum_assignment

    truth = solid.parts()
    C = np.array([[float(np.linalg.norm(x[8:11] - t.centre)) for t in truth] for x in X])
    out = []
    for i, j in zip(*linear_sum_assignment(C)):
        out.append({"part": int(i), "truth_part": int(j), "truth_kind": truth[j].kind,
                    "centre_distance": float(C[i, j]), "parameters": parameter_errors(X[i], truth[j])})
    return out


def evaluate_params(x, solid, cells=2_000_000):
    """Compare a superquadric, or the union of several parts, with a truth.

    Parameters
    ----------
    x : (11,) or (K, 11) float array
        The recovered superquadric, or its K parts (their union is compared).
    solid : Solid
        The truth (``read_truth``; itself possibly a union).
    cells : int, optional
        Grid cells of the IoU's stratified sampling (default 2 000 000).

    Returns
    -------
    dict
        ``iou``, ``volume_fraction`` (V_recovered / V_true), ``centre_error`` (and
        relative to the truth's largest half-extent), ``parameters`` (errors modulo
        the truth's symmetries, or None; None for several parts, see ``part_matches``).
    """
    X = as_parts(x)
    iou, _, _ = grid_iou(X, solid, cells)
    v_true = float(solid.volume)
    v_rec = float(sq.union_volume(X))
    Vt, _ = solid.mesh(48)
    ext = (Vt.max(axis=0) - Vt.min(axis=0)) / 2
    eq = solid.equivalent_superquadric()
    largest_half = float(eq[0:3].max()) if eq is not None else float(ext.max())
    centre = union_centroid(X)
    centre_err = float(np.linalg.norm(centre - solid.centre))
    truth_parts = len(solid.parts())
    out = {
        "iou": float(iou),
        "volume_fraction": v_rec / v_true,
        "volume_recovered": v_rec,
        "volume_true": v_true,
        "centre_error": centre_err,
        "centre_error_relative": centre_err / largest_half,
        "largest_half_extent": largest_half,
        "centre_recovered": centre.tolist(),
        "centre_true": solid.centre.tolist(),
        "parameters": None,
        "parts": len(X),
        "truth_parts": truth_parts,
    }
    if len(X) == 1 and truth_parts == 1:
        out["parameters"] = parameter_errors(X[0], solid)
    else:
        out["parameters_note"] = (f"n/a for several parts ({len(X)} recovered, {truth_parts} in the truth): "
                                  "IoU, volume fraction and centre are the unions'; per-part errors in part_matches "
                                  "(parts paired by nearest centres)")
        out["part_matches"] = match_parts(X, solid)
    return out


def find_truth(superquadric_path):
    """The truth.json a result was made from, or None: superquadric.json's
    ``fit.truth`` (reconstruct writes it), else the truth of the views it names
    (``fit.views``: the one that views.json names, else a truth.json beside it).
    A named truth is returned even if it is missing, so reading it says so."""
    from stages.formats.fileformats import load_json, resolve
    from stages.formats.viewset import truth_reference

    superquadric_path = Path(superquadric_path)
    doc = load_json(superquadric_path)
    fit = (doc.get("fit") if isinstance(doc, dict) else None) or {}
    if isinstance(fit.get("truth"), str) and fit["truth"]:
        return resolve(superquadric_path, fit["truth"])
    if isinstance(fit.get("views"), str) and fit["views"]:
        return truth_reference(resolve(superquadric_path, fit["views"]))
    return None


def run_evaluate(superquadric_path, truth_path, cells=2_000_000):
    """File-level entry: returns the evaluation document (shapesil.evaluation/1)."""
    x, doc = read_superquadric_parts(superquadric_path)
    solid, tdoc = read_truth(truth_path)
    units = doc.get("units", "m")
    if tdoc.get("units", "m") != units:
        from stages.errors import ShapesilError

        raise ShapesilError(f"{truth_path}: units {tdoc.get('units')!r} differ from {superquadric_path}'s {units!r}")
    out = {"format": format_string("evaluation"), "units": units}
    out.update(evaluate_params(x, solid, cells))
    out["superquadric"] = str(superquadric_path)
    out["truth"] = str(truth_path)
    out["options"] = {"cells": int(cells)}   # what the IoU was sampled with, so the figure can be reproduced
    return out
