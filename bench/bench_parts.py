"""Multi-part reconstruction (issue 19) on the multi-part suite, a peer side by side, and the single-part check.

    .venv/bin/python bench/bench_parts.py [--seeds tuning|held-out|300-347] [--conditions ideal,3,table]
                                          [--families mug,stool] [--parts auto|N] [--max-parts N] [--jobs 2]
                                          [--json rows.json] [--peer-path EMS_CHECKOUT --peer-python PY]
    .venv/bin/python bench/bench_parts.py --single [--parts auto] [--jobs 2]

The scenes are ``stages/sim/parts_suite.py``'s: unions of 2-5 parts (mugs, bottles,
hammers, drills, L brackets, T handles, two stacked balls, stools), 8-30 cm, on a
table (resting in a stable pose, the support plane given to the pipeline) or in the
air (any orientation), three or five views, 1280x960 with lens distortion. Conditions
(``--conditions``: any of ideal, realistic, 3, 5, table, air; an axis left out means
all of it): ideal (the renderer's exact silhouettes, exact poses) or realistic
(realistic renders, ``segment auto``, every pose off by 0.2 deg / 0.2 %).

Per condition: union IoU (the recovered parts' union against the true union, by
stratified sampling of their joint box, ``stages/evaluate.grid_iou``'s method), shape
IoU (the recovered union moved so its centroid is the truth's), the parts found
against the true count (mean found, exact, over, under), the time of one
reconstruction (in-process, median and p90), and the confidence's "confident wrong"
(confidence >= 0.5 with union IoU < 0.85), and the planner's best grasp judged on the
true union (``stages/sim/grasp_judge.py``): top-1 and robust success over the scenes
the gripper can hold at all, and "no grasp" over those it cannot (the judge's own
search, ``grasp_judge.holding_grasp``, finds nothing that holds: e.g. two balls each
wider than the gripper opens, where planning nothing is right). ``--parts`` is handed to
``ReconstructOptions.parts`` when this checkout's reconstruct has it (otherwise every
result is one superquadric, and the header says so): ``--parts 1`` is the
single-superquadric baseline.

``--peer-path``: hierarchical EMS (Liu et al., CVPR 2022) run on the voxel visual
hull of the same captures (the boundary voxels of a 96^3 carve on the silhouettes
and the poses the pipeline is given). Its code is not part of shapesil: clone
https://github.com/bmlklwx/EMS-superquadric_fitting anywhere and give that folder;
its hierarchical mode (``hierarchical_ems`` in ``Python/tests/multiquadric_test.py``)
and ``EMS_recovery`` (``Python/src/EMS``) are imported from there, in the
interpreter ``--peer-python`` names (it needs numpy, scipy, numba and
scikit-learn), with its defaults, the cloud scaled to the size of its own demo
cloud (``dog.ply``) for its clustering distance. A failed run counts as IoU 0.

``--single``: the single-part suites with the same ``--parts``: the ideal suite
(``scene_suite.accuracy_suite``, as ``bench_accuracy.py``) and the realistic suite's
held-out seeds (as ``bench_realistic.py``): mean IoU, and how many came out with
more than one part (must be none).
"""

from __future__ import annotations

import sys

if "--peer-worker" in sys.argv:  # runs in the peer's own interpreter: numpy, scipy, numba, scikit-learn, EMS
    import ast
    import contextlib
    import importlib.util
    import io
    import time
    import types
    from pathlib import Path

    import numpy as np

    if not hasattr(np, "int"):  # EMS_recovery uses np.int, gone from numpy >= 1.24
        np.int = int
    for top in ("mayavi", "plyfile"):  # EMS.utilities imports its viewer and PLY reader at the top; the fit uses neither
        if importlib.util.find_spec(top) is None:
            sys.modules[top] = types.ModuleType(top)
    if not hasattr(sys.modules.get("mayavi"), "__path__"):
        sys.modules["mayavi.mlab"] = sys.modules["mayavi"].mlab = types.ModuleType("mayavi.mlab")
    i = sys.argv.index("--peer-worker")
    peer, src, dst = (Path(a) for a in sys.argv[i + 1: i + 4])
    sys.path.insert(0, str(peer / "Python" / "src"))
    from sklearn.cluster import DBSCAN

    from EMS.EMS_recovery import EMS_recovery

    # the hierarchical mode lives in the peer's test script (which also loads a file and plots at
    # import): take its function definition alone
    demo = peer / "Python" / "tests" / "multiquadric_test.py"
    tree = ast.parse(demo.read_text())
    fn = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "hierarchical_ems")
    ns = {"np": np, "EMS_recovery": EMS_recovery, "DBSCAN": DBSCAN}
    exec(compile(ast.Module(body=[fn], type_ignores=[]), str(demo), "exec"), ns)
    hierarchical_ems = ns["hierarchical_ems"]
    dog = peer / "MATLAB" / "example_scripts" / "data" / "multi_superquadrics" / "dog.ply"
    lines = dog.read_text().splitlines()
    dog_pts = np.loadtxt(lines[lines.index("end_header") + 1:])
    demo_extent = float((dog_pts.max(0) - dog_pts.min(0)).max())
    data = np.load(src)
    with contextlib.redirect_stdout(io.StringIO()):
        EMS_recovery(data[data.files[0]] / np.ptp(data[data.files[0]], axis=0).max())  # compile (numba) first
    out = {}
    for k in data.files:
        pts = data[k]
        c = (pts.max(0) + pts.min(0)) / 2
        scale = demo_extent / float((pts.max(0) - pts.min(0)).max())
        t0 = time.perf_counter()
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                _, _, quadrics = hierarchical_ems((pts - c) * scale)
            rows = [np.concatenate([q.scale / scale, q.shape, q.RotM.ravel(), q.translation / scale + c]) for q in quadrics]
            out[k] = np.vstack(rows + [np.full(17, time.perf_counter() - t0)])
        except Exception as exc:  # a stop on a cloud is the peer's failure, not the bench's
            print(f"peer failed on {k}: {exc}", file=sys.stderr)
            out[k] = np.full((1, 17), np.nan)
    np.savez(dst, **out)
    sys.exit(0)

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from stages.formats.gripper_file import preset  # noqa: E402
from stages.geometry import superquadric as sq  # noqa: E402
from stages.grasp import GraspOptions, plan_grasps  # noqa: E402
from stages.confidence import logit_from  # noqa: E402
from stages.parts import PartsOptions  # noqa: E402
from stages.reconstruct import ReconstructOptions, reconstruct_viewset  # noqa: E402
from stages.sim import parts_suite as ps  # noqa: E402
from stages.sim.grasp_judge import holding_grasp, judge_record, true_object  # noqa: E402

import confidence_fit  # noqa: E402  (bench/, beside this script)
from seed_lists import each, parse_seeds  # noqa: E402  (bench/, beside this script)

CELLS = 1_000_000
CONFIDENT = 0.5        # "confident": the confidence at or above this ...
WRONG_BELOW = 0.85     # ... and the union IoU below this
SEED_SETS = {"tuning": ps.TUNING_SEEDS, "held-out": ps.HELD_OUT_SEEDS, "first-held-out": ps.FIRST_HELD_OUT_SEEDS,
             "second-held-out": ps.SECOND_HELD_OUT_SEEDS, "third-held-out": ps.THIRD_HELD_OUT_SEEDS,
             "fourth-held-out": ps.FOURTH_HELD_OUT_SEEDS, "fifth-held-out": ps.FIFTH_HELD_OUT_SEEDS,
             "sixth-held-out": ps.SIXTH_HELD_OUT_SEEDS, "seventh-held-out": ps.SEVENTH_HELD_OUT_SEEDS,
             "eighth-held-out": ps.EIGHTH_HELD_OUT_SEEDS, "ninth-held-out": ps.NINTH_HELD_OUT_SEEDS,
             "tenth-held-out": ps.TENTH_HELD_OUT_SEEDS, "eleventh-held-out": ps.ELEVENTH_HELD_OUT_SEEDS,
             "twelfth-held-out": ps.TWELFTH_HELD_OUT_SEEDS, "thirteenth-held-out": ps.THIRTEENTH_HELD_OUT_SEEDS,
             "fourteenth-held-out": ps.FOURTEENTH_HELD_OUT_SEEDS, "fifteenth-held-out": ps.FIFTEENTH_HELD_OUT_SEEDS,
             "sixteenth-held-out": ps.SIXTEENTH_HELD_OUT_SEEDS, "seventeenth-held-out": ps.SEVENTEENTH_HELD_OUT_SEEDS}


# --- scoring -----------------------------------------------------------------------------------

def _grid(lo, hi, cells):
    ext = hi - lo
    step = (np.prod(ext) / cells) ** (1 / 3)
    n = np.maximum(8, np.ceil(ext / step).astype(int))
    return [lo[i] + np.arange(n[i]) * ext[i] / n[i] for i in range(3)], ext / n


def _cells(axes, cellsize, cells, rng):
    """Chunks of (M, 3) points, one seeded random point in each grid cell (bounded memory)."""
    X, Y = np.meshgrid(axes[0], axes[1], indexing="ij")
    xy = np.column_stack([X.ravel(), Y.ravel()])
    chunk = max(1, cells // (4 * len(axes[2])) + 1)
    for s in range(0, len(xy), chunk):
        part = xy[s:s + chunk]
        G = np.column_stack([np.repeat(part, len(axes[2]), axis=0), np.tile(axes[2], len(part))])
        yield G + rng.random(G.shape) * cellsize


def _parts_box(X):
    V = np.concatenate([sq.mesh(x, resolution=32)[0] for x in X])
    return V.min(axis=0), V.max(axis=0)


def union_iou(X, solid, cells=CELLS):
    """IoU of the union of the (K, 11) parts ``X`` against ``solid``: stratified sampling of the
    joint bounding box, one seeded random point per cell (``stages.evaluate.grid_iou``'s method)."""
    X = np.atleast_2d(X)
    Vt, _ = solid.mesh(48)
    lo_s, hi_s = _parts_box(X)
    lo, hi = np.minimum(Vt.min(axis=0), lo_s), np.maximum(Vt.max(axis=0), hi_s)
    pad = 0.01 * (hi - lo).max()
    axes, cellsize = _grid(lo - pad, hi + pad, cells)
    inter = union = 0
    for G in _cells(axes, cellsize, cells, np.random.default_rng(12345)):
        A, B = solid.contains(G), sq.union_contains(X, G)
        inter += np.count_nonzero(A & B)
        union += np.count_nonzero(A | B)
    return inter / union if union else 0.0


def union_centroid(X, cells=200_000):
    """(3,) the volume centroid of the union of the (K, 11) parts (one part: its centre)."""
    X = np.atleast_2d(X)
    if len(X) == 1:
        return X[0, 8:11].copy()
    lo, hi = _parts_box(X)
    axes, cellsize = _grid(lo, hi, cells)
    s, n = np.zeros(3), 0
    for G in _cells(axes, cellsize, cells, np.random.default_rng(54321)):
        inside = sq.union_contains(X, G)
        s += G[inside].sum(axis=0)
        n += int(inside.sum())
    return s / max(n, 1)


def score(X, solid, cells=CELLS):
    """Union IoU and shape IoU (the recovered union's centroid moved onto the truth's)."""
    X = np.atleast_2d(np.asarray(X, float))
    moved = X.copy()
    moved[:, 8:11] += solid.centre - union_centroid(X)
    return {"iou": float(union_iou(X, solid, cells)), "shape_iou": float(union_iou(moved, solid, cells))}


# --- the method under test ------------------------------------------------------------------------

def parse_parts(text):
    if text == "auto":
        return "auto"
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected auto or a number of parts, not {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError("the number of parts must be at least 1")
    return n


def has_parts_option():
    return "parts" in {f.name for f in dataclasses.fields(ReconstructOptions)}


def options(parts, max_parts=None, support_plane=None):
    """ReconstructOptions with ``--parts`` and ``--max-parts``."""
    po = PartsOptions(parts=str(parts))
    if max_parts is not None:
        po = dataclasses.replace(po, max_parts=int(max_parts))
    return ReconstructOptions(support_plane=support_plane, parts=po)


def parts_of(result):
    """(K, 11): the result's parts (one part where reconstruct does not give them)."""
    return np.atleast_2d(result.parts)


# --- one scene --------------------------------------------------------------------------------------

def surface_voxels(views, masks, centre, radius, n=96, keep_points=5000, seed=0):
    """(M, 3) the boundary voxels' centres of a plain n^3 voxel carve (the peer's input)."""
    from bench_core import voxel_hull   # bench/, beside this script

    G, keep, _ = voxel_hull(views, masks, np.asarray(centre, float), float(radius), n)
    k = keep.reshape(n, n, n)
    inner = k.copy()
    inner[1:-1, 1:-1, 1:-1] &= (k[:-2, 1:-1, 1:-1] & k[2:, 1:-1, 1:-1] & k[1:-1, :-2, 1:-1] & k[1:-1, 2:, 1:-1]
                                & k[1:-1, 1:-1, :-2] & k[1:-1, 1:-1, 2:])
    inner[[0, -1], :, :] = inner[:, [0, -1], :] = inner[:, :, [0, -1]] = False
    pts = G[(k & ~inner).ravel()]
    if len(pts) > keep_points:
        pts = pts[np.random.default_rng(seed).choice(len(pts), keep_points, replace=False)]
    return pts


def scene_row(seed, family, condition, views, placement, parts, max_parts, peer, cells):
    cap = ps.parts_capture(seed, condition, family, views, placement)
    opt = options(parts, max_parts, cap.support_plane)
    suite = cap.doc["suite"]
    row = {"seed": seed, "family": suite["family"], "true_parts": suite["parts"], "condition": condition,
           "views": views, "placement": placement, "rest_pose": suite["rest_pose"], "size_m": suite["size_m"]}
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        r = reconstruct_viewset(cap.views, opt, masks=cap.masks)
    except Exception as exc:   # the method stopped: counted as IoU 0, no parts, confidence 0, and said
        row.update(error=f"{type(exc).__name__}: {exc}", found_parts=0, confidence=0.0, iou=0.0, shape_iou=0.0,
                   t_reconstruct=time.perf_counter() - t0, cpu_reconstruct=time.process_time() - c0, parts=[])
        if peer:
            row["peer_cloud"] = np.zeros((0, 3)).tolist()
        return row
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    X = parts_of(r)
    row.update(found_parts=int(len(X)), confidence=float(r.quality["confidence"]), t_reconstruct=dt,
               cpu_reconstruct=dc, parts=X.tolist(), features=r.quality["features"],
               logit=float(logit_from(r.quality["features"])))
    # what the model selection tried (to replay a different rule on the same candidates) and where the time went
    pi = r.parts_info or {}
    keys = ("start", "pieces", "parts", "disagreement", "bic", "dropped_disagreement")
    row.update(tried=[{k: t.get(k) for k in keys} for t in pi.get("tried", [])],
               t_parts=float(pi.get("time_s", 0.0)), t_one_part=float(r.refine_info.time_s if r.refine_info else 0.0))
    row.update(score(X, cap.scene.solid, cells))
    row.update(grasp_top1(X, r.quality, cap, seed))
    if peer:
        row["peer_cloud"] = surface_voxels(cap.views, cap.masks, r.carve_info.sphere_centre,
                                           r.carve_info.sphere_radius, seed=seed).tolist()
    return row


def grasp_top1(X, quality, cap, seed):
    """The planner's best grasp on the reconstructed parts, judged on the TRUE union
    (stages.sim.grasp_judge: its mesh and surface samples, never a superquadric), with
    the built-in gripper and, on a table, the table as the obstacle; and whether the
    true union can be held at all (``holdable``: the planner's grasp holds, or the
    judge's own search, ``grasp_judge.holding_grasp``, finds one): where nothing
    holds it (two balls each wider than the gripper opens), planning no grasp is
    the right answer."""
    plane = None if cap.support_plane is None else np.asarray(cap.support_plane, float)
    plan = plan_grasps(X, preset(), plane, quality, GraspOptions(top=1))
    obj = true_object(cap.scene.solid, plane)
    out = {"grasp_ok": False, "grasp_robust": False, "grasp_part": None, "grasp_planned": bool(plan.grasps)}
    if plan.grasps:
        j = judge_record(obj, preset(), plan.grasps[0], np.random.default_rng(seed))
        out.update(grasp_ok=bool(j["ok"]), grasp_robust=bool(j["robust"]), grasp_part=plan.grasps[0].get("part"))
    out["holdable"] = out["grasp_ok"] or holding_grasp(obj, preset(), np.random.default_rng(seed)) is not None
    return out


def grasp_columns(g):
    """(top-1 ok, robust) over the holdable scenes and "no grasp" over the unholdable, as table cells."""
    hold = [r for r in g if r.get("holdable", True)]
    unhold = [r for r in g if not r.get("holdable", True)]

    def pct(rows, key, want=True):
        return f"{100 * np.mean([bool(r.get(key, False)) == want for r in rows]):.0f} % of {len(rows)}" if rows else "-"

    return pct(hold, "grasp_ok"), pct(hold, "grasp_robust"), pct(unhold, "grasp_planned", want=False)


def key(r):
    return f"{r['condition']}-{r['views']}-{r['placement']}-{r['seed']}-{r['family']}"


def run_peer(rows, peer_path, python, cells):
    """Hierarchical EMS on every row's voxel hull, in its own interpreter; adds peer_iou, peer_parts."""
    from stages.sim.simulate import scene_from_dict

    with tempfile.TemporaryDirectory() as tmp:
        np.savez(Path(tmp) / "in.npz", **{key(r): np.asarray(r["peer_cloud"]) for r in rows if len(r["peer_cloud"])})
        subprocess.run([python, __file__, "--peer-worker", str(peer_path), str(Path(tmp) / "in.npz"),
                        str(Path(tmp) / "out.npz")], check=True)
        res = np.load(Path(tmp) / "out.npz")
        for r in rows:
            if key(r) not in res.files:   # no cloud (the method under test stopped before carving)
                r.pop("peer_cloud")
                r.update(peer_iou=0.0, peer_parts=0, peer_failed=True)
                continue
            v = res[key(r)]
            r.pop("peer_cloud")
            if not np.all(np.isfinite(v)):
                r.update(peer_iou=0.0, peer_parts=0, peer_failed=True)
                continue
            X = np.array([sq.from_pose(q[0:3], q[3:5], q[5:14].reshape(3, 3), q[14:17]) for q in v[:-1]])
            solid = scene_from_dict(ps.parts_scene(r["seed"], r["family"], r["views"], r["placement"])).solid
            r.update(peer_iou=float(union_iou(X, solid, cells)), peer_parts=int(len(X)), peer_failed=False,
                     peer_time=float(v[-1, 0]))


# --- the report ------------------------------------------------------------------------------------

def condition_name(c, v, p):
    return f"{c}, {v} views, {p}"


def table(rows, peer):
    head = ("| condition | scenes | union IoU mean | min | shape IoU mean | min | parts found (mean) | exact | over | under "
            "| time median s | p90 s | CPU median s | confident wrong | grasp top-1 ok (holdable) | robust "
            "| no grasp (unholdable) |" + (" peer IoU mean | min | peer parts (mean) |" if peer else ""))
    print(head)
    print("|" + " --- |" * (head.count("|") - 1))
    groups = {}
    for r in rows:
        groups.setdefault((r["condition"], r["views"], r["placement"]), []).append(r)
    for (c, v, p), g in sorted(groups.items(), key=lambda kv: (ps.CONDITIONS.index(kv[0][0]), kv[0][1],
                                                                ps.PLACEMENTS.index(kv[0][2]))):
        print(summary_row(condition_name(c, v, p), g, peer))
    if len(groups) > 1:
        print(summary_row("all", rows, peer))


def summary_row(name, g, peer):
    iou = np.array([r["iou"] for r in g])
    shape = np.array([r["shape_iou"] for r in g])
    found = np.array([r["found_parts"] for r in g])
    true = np.array([r["true_parts"] for r in g])
    t = np.array([r["t_reconstruct"] for r in g])
    cpu = np.array([r["cpu_reconstruct"] for r in g])
    wrong = sum(r["confidence"] >= CONFIDENT and r["iou"] < WRONG_BELOW for r in g)
    out = (f"| {name} | {len(g)} | {iou.mean():.3f} | {iou.min():.3f} | {shape.mean():.3f} | {shape.min():.3f} "
           f"| {found.mean():.2f} (true {true.mean():.2f}) | {100 * np.mean(found == true):.0f} % "
           f"| {100 * np.mean(found > true):.0f} % | {100 * np.mean(found < true):.0f} % "
           f"| {np.median(t):.2f} | {np.percentile(t, 90):.2f} | {np.median(cpu):.2f} | {wrong} of {len(g)} "
           f"| {' | '.join(grasp_columns(g))} |")
    if peer:
        pi = np.array([r.get("peer_iou", np.nan) for r in g])
        pk = np.array([r.get("peer_parts", np.nan) for r in g])
        out += f" {np.nanmean(pi):.3f} | {np.nanmin(pi):.3f} | {np.nanmean(pk):.2f} |"
    return out


def family_table(rows, peer):
    head = ("| family | true parts | scenes | union IoU mean | min | shape IoU mean | parts found (mean) | exact "
            "| grasp top-1 ok (holdable) | no grasp (unholdable) |") + (
        " peer IoU mean |" if peer else "")
    print(head)
    print("|" + " --- |" * (head.count("|") - 1))
    for fam in ps.FAMILIES:
        g = [r for r in rows if r["family"] == fam]
        if not g:
            continue
        iou = np.array([r["iou"] for r in g])
        found = np.array([r["found_parts"] for r in g])
        true = np.array([r["true_parts"] for r in g])
        tp = f"{true.min()}" if true.min() == true.max() else f"{true.min()}-{true.max()}"
        line = (f"| {fam} | {tp} | {len(g)} | {iou.mean():.3f} | {iou.min():.3f} | "
                f"{np.mean([r['shape_iou'] for r in g]):.3f} | {found.mean():.2f} | {100 * np.mean(found == true):.0f} % "
                f"| {grasp_columns(g)[0]} | {grasp_columns(g)[2]} |")
        if peer:
            line += f" {np.mean([r.get('peer_iou', np.nan) for r in g]):.3f} |"
        print(line)


def show_row(r):
    print(f"{r['condition']:<10}{r['views']:>2} {r['placement']:<6}{r['seed']:5d} {r['family']:<10}"
          f"{r['true_parts']:>3}{r['found_parts']:>4}{r['iou']:8.3f}{r['shape_iou']:8.3f}{r['confidence']:6.2f}"
          f"{r['t_reconstruct']:7.2f}{r['cpu_reconstruct']:7.2f}", file=sys.stderr)


def parse_conditions(text):
    toks = [t.strip() for t in text.split(",") if t.strip()] if text != "all" else []
    known = set(ps.CONDITIONS) | {str(v) for v in ps.VIEW_COUNTS} | set(ps.PLACEMENTS)
    bad = [t for t in toks if t not in known]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown condition(s) {', '.join(bad)} (known: {', '.join(sorted(known))})")
    conds = [c for c in ps.CONDITIONS if c in toks] or list(ps.CONDITIONS)
    views = [v for v in ps.VIEW_COUNTS if str(v) in toks] or list(ps.VIEW_COUNTS)
    places = [p for p in ps.PLACEMENTS if p in toks] or list(ps.PLACEMENTS)
    return [(c, v, p) for c in conds for v in views for p in places]


def parse_families(text):
    fams = [f.strip() for f in text.split(",") if f.strip()]
    bad = [f for f in fams if f not in ps.FAMILIES]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown famil{'ies' if len(bad) > 1 else 'y'} {', '.join(bad)} "
                                         f"(known: {', '.join(ps.FAMILIES)})")
    return fams


def run_parts(args, seeds):
    peer = args.peer_path is not None
    fams = args.families
    work = [(s, f, c, v, p, args.parts, args.max_parts, peer, args.cells)
            for (c, v, p) in args.conditions for s in seeds
            for f in (fams if fams else [ps.FAMILIES[s % len(ps.FAMILIES)]])]
    note = "" if has_parts_option() else (" (this checkout's ReconstructOptions has no `parts`: one superquadric "
                                          "per object whatever --parts says)")
    print(f"multi-part suite, seeds {args.seeds} ({len(seeds)}), {len(work)} reconstructions, "
          f"--parts {args.parts}{note}\n")
    print(f"{'condition':<10}{'v':>2} {'place':<6}{'seed':>5} {'family':<10}{'tru':>3}{'fnd':>4}{'IoU':>8}{'shape':>8}"
          f"{'conf':>6}{'s':>7}{'cpu s':>7}", file=sys.stderr)
    rows = list(each(scene_row, work, args.jobs, show_row))
    if peer:
        run_peer(rows, args.peer_path, args.peer_python, args.cells)
    table(rows, peer)
    print()
    family_table(rows, peer)
    wrong = [r for r in rows if r["confidence"] >= CONFIDENT and r["iou"] < WRONG_BELOW]
    print(f"\nconfident wrong (confidence >= {CONFIDENT} with union IoU < {WRONG_BELOW}): {len(wrong)} of {len(rows)}"
          + ("".join(f"\n  {r['condition']}, {r['views']} views, {r['placement']}: seed {r['seed']} {r['family']} "
                     f"IoU {r['iou']:.3f} confidence {r['confidence']:.2f}" for r in wrong)))
    errors = [r for r in rows if "error" in r]
    if errors:
        print(f"\nreconstruction stopped with an error on {len(errors)} scene(s) (counted as IoU 0, confidence 0):"
              + "".join(f"\n  {r['condition']}, {r['views']} views, {r['placement']}: seed {r['seed']} {r['family']}: "
                        f"{r['error']}" for r in errors))
    if peer:
        failed = sum(r.get("peer_failed", False) for r in rows)
        if failed:
            print(f"the peer stopped with an error on {failed} scene(s) (counted as IoU 0)")
    return rows


# --- the single-part suites unchanged --------------------------------------------------------------

def single_ideal(name, doc, parts, max_parts, cells):
    from stages.formats.viewset import View, ViewSet
    from stages.sim.simulate import render_silhouette, scene_from_dict

    sc = scene_from_dict(doc)
    masks = [render_silhouette(sc.solid, sc.camera, T) for _, T in sc.poses]
    vs = ViewSet([View(n, sc.camera, T) for n, T in sc.poses], units=sc.units)
    r = reconstruct_viewset(vs, options(parts, max_parts), masks=masks)
    X = parts_of(r)
    return {"suite": "ideal", "scene": name, "found_parts": int(len(X)), "iou": float(union_iou(X, sc.solid, cells))}


def single_realistic(seed, parts, max_parts, cells):
    from stages.segment import SegmentOptions, cameras_of, segment_images
    from stages.sim import realistic_suite as rs

    cap = rs.realistic_capture(seed)
    masks, _ = segment_images(cap.images, "auto", SegmentOptions().method_options(), cameras=cameras_of(cap.views))
    r = reconstruct_viewset(cap.views, options(parts, max_parts), masks=masks)
    X = parts_of(r)
    return {"suite": "realistic", "scene": f"seed {seed} {cap.doc['suite']['kind']}", "found_parts": int(len(X)),
            "iou": float(union_iou(X, cap.scene.solid, cells))}


def run_single(args):
    from stages.sim import realistic_suite as rs
    from stages.sim.scene_suite import accuracy_suite

    note = "" if has_parts_option() else " (no `parts` option in this checkout: one superquadric each)"
    print(f"single-part suites with --parts {args.parts}{note}\n")
    work = [(single_ideal, (n, d, args.parts, args.max_parts, args.cells)) for n, d in accuracy_suite()]
    work += [(single_realistic, (s, args.parts, args.max_parts, args.cells)) for s in rs.HELD_OUT_SEEDS]
    rows = list(each(_call_pair, work, args.jobs, lambda r: print(f"{r['suite']:<10}{r['scene']:<36}{r['found_parts']:3d}"
                                                                      f"{r['iou']:8.3f}", file=sys.stderr)))
    print("| suite | scenes | IoU mean | min | more than one part |")
    print("| --- | --- | --- | --- | --- |")
    for s, label in (("ideal", "ideal (scene_suite.accuracy_suite)"),
                     ("realistic", f"realistic held-out ({rs.HELD_OUT_SEEDS[0]}-{rs.HELD_OUT_SEEDS[-1]})")):
        g = [r for r in rows if r["suite"] == s]
        iou = np.array([r["iou"] for r in g])
        many = [r for r in g if r["found_parts"] > 1]
        print(f"| {label} | {len(g)} | {iou.mean():.3f} | {iou.min():.3f} | {len(many)} |")
        for r in many:
            print(f"  {r['scene']}: {r['found_parts']} parts, IoU {r['iou']:.3f}")
    return rows


def _call_pair(fn, a):
    return fn(*a)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="tuning", help="tuning (0-15), held-out (1850-1897), first-held-out "
                    "(300-347), second-held-out (350-397), fourth-held-out (500-547; these three since looked at), "
                    "third-held-out (450-497), fifth-held-out (550-597), sixth-held-out (650-697), "
                    "seventh-held-out (750-797), eighth-held-out (850-897), ninth-held-out (950-997), "
                    "tenth-held-out (1050-1097), eleventh-held-out (1150-1197), twelfth-held-out (1250-1297), "
                    "thirteenth-held-out (1350-1397), fourteenth-held-out (1450-1497), fifteenth-held-out (1550-1597), "
                    "sixteenth-held-out (1650-1697), seventeenth-held-out (1750-1797; these fourteen spent), "
                    "or a list such as 450-453,460 (bench/parts_seeds.md)")
    ap.add_argument("--limit", type=int, default=None, help="only the first N seeds of the set")
    ap.add_argument("--conditions", type=parse_conditions, default=parse_conditions("all"),
                    help="comma-separated: any of ideal, realistic, 3, 5, table, air (an axis left out: all of it)")
    ap.add_argument("--families", type=parse_families, default=None,
                    help="comma-separated families (each seed then runs every one named); default: the seed's own")
    ap.add_argument("--parts", type=parse_parts, default="auto", help="auto, or a number of parts (1: today's single superquadric)")
    ap.add_argument("--max-parts", type=int, default=None)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--cells", type=int, default=CELLS, help="IoU sampling cells")
    ap.add_argument("--json", metavar="FILE", help="write every row as JSON")
    ap.add_argument("--single", action="store_true", help="the single-part suites instead (nothing there may split)")
    ap.add_argument("--peer-path", type=Path, default=None, help="a checkout of EMS-superquadric_fitting")
    ap.add_argument("--peer-python", default=sys.executable,
                    help="the interpreter for the peer (numpy, scipy, numba, scikit-learn); default: this one")
    ap.add_argument("--fit-confidence", action="store_true",
                    help="fit the several-part confidence constants (M0 .. M_MARGIN) on this run's rows of several "
                         "parts and keep the rows in bench/confidence_parts_rows.json (not on --seeds held-out)")
    ap.add_argument("--fit-from", metavar="ROWS", type=Path, nargs="+", default=None,
                    help="print the several-part constants fitted on kept rows or --json files and stop")
    ap.add_argument("--keep", action="store_true", help="with --fit-from: keep those rows in "
                    "bench/confidence_parts_rows.json")
    args = ap.parse_args()
    if args.fit_from is not None:
        rows = [{"set": f.stem, **r} for f in args.fit_from for r in confidence_fit.load_rows(f)
                if r.get("found_parts", 0) > 1]   # a kept row keeps its own set
        print_parts_fit(rows, ", ".join(str(f) for f in args.fit_from))
        if args.keep:
            confidence_fit.write_parts_rows(confidence_fit.PARTS_ROWS, rows, [f.name for f in args.fit_from])
        return
    if args.fit_confidence and args.seeds == "held-out":
        ap.error("--fit-confidence: the held-out seeds stay unfitted (fit on tuning or spent seed sets)")
    if args.peer_path is not None and not (args.peer_path / "Python" / "tests" / "multiquadric_test.py").is_file():
        ap.error(f"--peer-path {args.peer_path}: no Python/tests/multiquadric_test.py there (a checkout of "
                 "EMS-superquadric_fitting is expected)")
    if args.single:
        rows = run_single(args)
    else:
        if args.seeds in SEED_SETS:
            seeds = list(SEED_SETS[args.seeds])
        else:
            try:
                seeds = parse_seeds(args.seeds)
            except ValueError:
                ap.error(f"--seeds: expected a seed set's name or a list such as 450-453, not {args.seeds!r}")
        rows = run_parts(args, seeds[: args.limit])
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    if args.fit_confidence:
        confidence_fit.write_parts_rows(confidence_fit.PARTS_ROWS, [{"set": args.seeds, **r} for r in rows],
                                        [args.seeds])
        print_parts_fit(confidence_fit.load_rows(confidence_fit.PARTS_ROWS), confidence_fit.PARTS_ROWS.name)


def print_parts_fit(rows, what):
    """The several-part constants fitted on ``rows`` and what they give on those rows."""
    c = confidence_fit.fit_parts_model(rows)
    names = (*confidence_fit.PARTS_TERMS, "M_MARGIN")
    print(f"\nfitted on {len(rows)} rows of several parts ({what}), ridge {confidence_fit.RIDGE}:")
    print(", ".join(names), "=", ", ".join(f"{v}" for v in c))
    X = np.array([confidence_fit.parts_design(r) for r in rows])
    p = 1 / (1 + np.exp(-(c[0] + X @ np.array(c[1:6]))))
    q = 1 / (1 + np.exp(-(c[0] + X @ np.array(c[1:6]) - c[6])))
    iou = np.array([r["iou"] for r in rows])
    print(f"  before the margin: mean {p.mean():.3f} (share at IoU 0.9+ {np.mean(iou >= 0.9):.3f}); with it: "
          f"{np.sum(q >= 0.5)} of {len(rows)} at 0.5+, {np.mean(iou[q >= 0.5] >= 0.9):.1%} of them at IoU 0.9+, "
          f"least IoU {iou[q >= 0.5].min(initial=1.0):.3f}")


if __name__ == "__main__":
    main()
