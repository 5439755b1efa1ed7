"""The grasp judge: does a parallel-jaw grasp hold the **true** object?

Test equipment for ``bench/bench_grasp.py`` and ``tests/test_grasp.py``, written
from the issue's definition of success and independent of the planner
(``stages.grasp``): it works on the simulator's truth solid
(``stages.geometry.solids``: its triangle mesh, surface samples and exact inside
test), never on a superquadric, and builds the gripper's boxes itself from the
gripper file's definition.

A grasp succeeds when, with friction coefficient ``mu``:

1. the closing line (the gripper frame's y axis through its origin) meets the
   object between the fingers (ray against every mesh triangle; the outermost
   hits within the pre-grasp opening are the contacts: a part further along the
   line, beyond a finger, is not between the pads; one that crosses a finger's
   path fails 4);
2. the contact width is at most the pre-grasp opening - 4 mm (and the opening at
   most the gripper's);
3. both contact normals (outward, of the hit triangles) lie within atan(mu) of the
   closing direction (pointing out of the object at each finger);
4. no true surface point, and no point of the solid, lies inside either finger's
   approach corridor (the finger box at the pre-grasp opening swept from the
   pre-grasp pose to the grasp) or inside the palm (swept likewise);
5. every gripper corner is at least 2 mm above the table, at the pre-grasp, at the
   grasp (fingers open and closed to the contact width) and after the retreat.

``robust``: 25 trials with the gripper pose perturbed by exactly 5 mm (random
direction) and 0.05 rad (random axis, about the grasp origin) and mu ~ N(0.5, 0.1);
the grasp is robust when at least half pass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

WIDTH_SLACK = 0.004
TABLE_CLEARANCE = 0.002
MU = 0.5


@dataclass
class TrueObject:
    solid: object            # stages.geometry.solids.Solid
    table: np.ndarray | None  # (4,) plane, object on +n
    tri: np.ndarray          # (T, 3, 3) mesh triangles, world
    tri_n: np.ndarray        # (T, 3) unit triangle normals (orientation arbitrary)
    surface: np.ndarray      # (P, 3) surface samples, world


def true_object(solid, table=None, resolution=160, spacing=0.0008, seed=0):
    """Mesh and dense surface samples (about ``spacing`` apart) of a truth solid."""
    V, F = solid.mesh(resolution)
    tri = V[F]
    cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cr, axis=1)
    keep = area > 0
    tri, cr, area = tri[keep], cr[keep], area[keep]
    n = cr / (2 * area[:, None])
    count = int(np.clip(area.sum() / spacing ** 2, 2000, 150_000))
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(tri), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    w0, w1, w2 = 1 - s, s * (1 - r2), s * r2
    pts = w0[:, None] * tri[pick, 0] + w1[:, None] * tri[pick, 1] + w2[:, None] * tri[pick, 2]
    pts = np.concatenate([pts, V])
    return TrueObject(solid, None if table is None else np.asarray(table, float), tri, n, pts)


def finger_and_palm_boxes(gripper, opening, back):
    """[(lo, hi)] in the gripper frame, by the gripper file's definition: the two fingers at ``opening`` and
    the palm behind them, each stretched ``back`` towards -z (its approach corridor)."""
    fw, ft, fl, pl = gripper.finger_width, gripper.finger_thickness, gripper.finger_length, gripper.pad_length
    tip, root = pl / 2, pl / 2 - fl
    boxes = []
    for side in (1.0, -1.0):
        ys = sorted((side * opening / 2, side * (opening / 2 + ft)))
        boxes.append((np.array([-fw / 2, ys[0], root - back]), np.array([fw / 2, ys[1], tip])))
    px, py, pz = gripper.palm
    boxes.append((np.array([-px / 2, -py / 2, root - pz - back]), np.array([px / 2, py / 2, root])))
    return boxes


def _corners(lo, hi):
    return np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])])


def closing_line_hits(obj, origin, direction):
    """Sorted line parameters t (origin + t direction) where the line crosses the mesh, and the triangle of each."""
    a, b, c = obj.tri[:, 0], obj.tri[:, 1], obj.tri[:, 2]
    e1, e2 = b - a, c - a
    p = np.cross(direction, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-18
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - a
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ direction) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    eps = 1e-9
    hit = ok & (u >= -eps) & (v >= -eps) & (u + v <= 1 + eps)
    idx = np.flatnonzero(hit)
    order = np.argsort(t[idx])
    return t[idx][order], idx[order]


def judge(obj, gripper, world_from_grasp, opening, approach_distance, retreat_direction=None, retreat_distance=0.0,
          mu=MU, stop_early=False):
    """Judge one grasp on the true object; returns a dict of the criteria (``ok`` is all of them;
    ``stop_early``: the corridors are not looked at once the line or the table fails it)."""
    T = np.asarray(world_from_grasp, float)
    R, o = T[:3, :3], T[:3, 3]
    y = R[:, 1]
    out = {"meets": False, "width": None, "width_ok": False, "friction_ok": False, "corridor_clear": False,
           "palm_clear": False, "table_clear": True, "normal_angles_deg": None}
    ts, idx = closing_line_hits(obj, o, y)
    between = np.abs(ts) <= opening / 2 + 1e-12     # where the pads close; beyond a finger is not held
    ts, idx = ts[between], idx[between]
    if len(ts) >= 2:
        out["meets"] = True
        width = float(ts[-1] - ts[0])
        out["width"] = width
        out["width_ok"] = width <= opening - WIDTH_SLACK + 1e-12 and opening <= gripper.max_opening + 1e-12
        n_lo, n_hi = obj.tri_n[idx[0]], obj.tri_n[idx[-1]]
        n_lo = n_lo if n_lo @ y <= 0 else -n_lo       # outward at the entry: against the line
        n_hi = n_hi if n_hi @ y >= 0 else -n_hi       # outward at the exit: along it
        ang = [math.degrees(math.acos(min(1.0, -(n_lo @ y)))), math.degrees(math.acos(min(1.0, n_hi @ y)))]
        out["normal_angles_deg"] = ang
        out["friction_ok"] = max(ang) <= math.degrees(math.atan(max(mu, 0.0)))
    if obj.table is not None:
        n, d = obj.table[:3], obj.table[3]
        moments = []
        for op, dz in ((opening, -approach_distance), (opening, 0.0), (out["width"] or opening, 0.0)):
            local = np.concatenate([_corners(lo, hi) for lo, hi in finger_and_palm_boxes(gripper, op, 0.0)])
            moments.append((local + [0.0, 0.0, dz]) @ R.T + o)
        lift = np.zeros(3) if retreat_direction is None else np.asarray(retreat_direction, float) * retreat_distance
        moments.append(moments[-1] + lift)             # after the retreat, fingers closed
        heights = np.concatenate(moments) @ n + d
        out["lowest_corner"] = float(heights.min())
        out["table_clear"] = bool(heights.min() >= TABLE_CLEARANCE - 1e-12)
    if stop_early and not (out["meets"] and out["width_ok"] and out["friction_ok"] and out["table_clear"]):
        out["ok"] = False
        return out
    boxes = finger_and_palm_boxes(gripper, opening, approach_distance)
    q = (obj.surface - o) @ R
    clear = []
    for lo, hi in boxes:
        inside = np.all((q >= lo) & (q <= hi), axis=1).any()
        if not inside:  # a box buried in the solid has no surface point inside: probe its own points
            g = np.stack(np.meshgrid(*[np.linspace(lo[i], hi[i], 4) for i in range(3)], indexing="ij"), -1)
            inside = bool(obj.solid.contains(g.reshape(-1, 3) @ R.T + o).any())
        clear.append(not inside)
    out["corridor_clear"] = clear[0] and clear[1]
    out["palm_clear"] = clear[2]
    out["ok"] = bool(out["meets"] and out["width_ok"] and out["friction_ok"] and out["corridor_clear"]
                     and out["palm_clear"] and out["table_clear"])
    return out


def _axis_rotation(axis, angle):
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def robust(obj, gripper, world_from_grasp, opening, approach_distance, retreat_direction=None, retreat_distance=0.0,
           rng=None, trials=25, shift=0.005, turn=0.05, mu_mean=MU, mu_sd=0.1):
    """(passed trials, trials): the grasp judged with its pose perturbed by ``shift`` and ``turn``."""
    rng = rng if rng is not None else np.random.default_rng(0)
    T = np.asarray(world_from_grasp, float)
    passed = 0
    for _ in range(trials):
        t = rng.normal(size=3)
        t *= shift / np.linalg.norm(t)
        D = np.eye(4)
        D[:3, :3] = _axis_rotation(rng.normal(size=3), turn)
        D[:3, 3] = t
        mu = max(0.0, rng.normal(mu_mean, mu_sd))
        passed += judge(obj, gripper, T @ D, opening, approach_distance, retreat_direction, retreat_distance, mu)["ok"]
    return passed, trials


def judge_record(obj, gripper, grasp, rng=None, trials=25):
    """Judge a grasp record (a grasps.json entry or a planner dict): nominal and robust."""
    T = np.asarray(grasp["world_from_grasp"], float)
    retreat = grasp.get("retreat") or {}
    args = (gripper, T, float(grasp["opening"]), float(grasp["approach_distance"]), retreat.get("direction"),
            float(retreat.get("distance", 0.0)))
    nominal = judge(obj, *args)
    passed, n = robust(obj, *args, rng=rng, trials=trials)
    return {"ok": nominal["ok"], "robust": passed >= (n + 1) // 2, "robust_passed": passed, "trials": n,
            "nominal": nominal}


def holding_grasp(obj, gripper, rng=None, lines=400, turns=8, depths=(0.0, 0.005), approach_distance=0.05,
                  retreat_distance=0.10):
    """Can the gripper hold the true object at all? A search by this judge alone (no
    planner, no superquadric): closing lines along the normals of ``lines`` surface
    triangles drawn by area, each closed at the midpoint of its outermost hits, and
    ``turns`` approach directions about it, the fingers reaching to it or ``depths``
    (m) short of it (a handle lying on a table is held above its axis); returns the
    first grasp that passes ``judge`` (a record ``judge_record`` reads) or None when
    none of them does (the object is too wide everywhere, or every narrow place is
    blocked by another part or the table)."""
    rng = rng if rng is not None else np.random.default_rng(0)
    area = 0.5 * np.linalg.norm(np.cross(obj.tri[:, 1] - obj.tri[:, 0], obj.tri[:, 2] - obj.tri[:, 0]), axis=1)
    picks = rng.choice(len(obj.tri), size=min(lines, len(obj.tri)), replace=False, p=area / area.sum())
    up = None if obj.table is None else obj.table[:3] / np.linalg.norm(obj.table[:3])
    for i in picks:
        y = obj.tri_n[i] / np.linalg.norm(obj.tri_n[i])
        c = obj.tri[i].mean(axis=0)
        ts, _ = closing_line_hits(obj, c, y)
        if len(ts) < 2 or ts[-1] - ts[0] > gripper.max_opening - WIDTH_SLACK:
            continue
        width = float(ts[-1] - ts[0])
        o = c + 0.5 * (ts[0] + ts[-1]) * y
        opening = min(gripper.max_opening, width + WIDTH_SLACK + 0.01)
        a = np.cross(y, [1.0, 0.0, 0.0] if abs(y[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(y, a)
        for k in range(turns):
            ang = 2 * math.pi * k / turns
            z = math.cos(ang) * a + math.sin(ang) * b
            lift = up if up is not None else -z
            for d in depths:
                T = np.eye(4)
                T[:3, :3] = np.column_stack([np.cross(y, z), y, z])
                T[:3, 3] = o - d * z
                if judge(obj, gripper, T, opening, approach_distance, lift, retreat_distance, stop_early=True)["ok"]:
                    return {"world_from_grasp": T, "opening": opening, "approach_distance": approach_distance,
                            "retreat": {"direction": lift, "distance": retreat_distance}}
    return None
