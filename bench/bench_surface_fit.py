"""Surface-cloud fits on simulated depth-camera clouds: accuracy, outliers, speed, EMS side by side.

    .venv/bin/python bench/bench_surface_fit.py [--seeds 100-111] [--ems-python PY --ems-src DIR] [--large]

The clouds (``stages/sim/depth_camera.py``): boxes, cylinders, ellipsoids and
superquadrics with mid exponents, every extent 30-150 mm, random orientation;
area-uniform samples kept where a z-buffer says a camera 0.6 m away sees them,
depth noise sigma 1 mm along the rays, 20 000 points; every other case with 10 %
of the points stray, uniform in 1.5x the cloud's bounding box; one camera, or two
90 degrees apart; the camera centres given to the fit. Each case is fitted

- by ``fit_surface_points`` (``fit --cloud surface``) with the viewpoints, and
  (one view) without them;
- by the thesis fit (``fit --cloud hull``, today's cost on such clouds);
- by EMS (Liu et al., CVPR 2022: its public Python implementation with its defaults,
  run in its own interpreter with numba, from outside this project: ``--ems-python``
  and ``--ems-src`` the folder holding its ``EMS`` package);

and scored by ``stages/evaluate.py``'s volumetric IoU against the truth solid. Each
case with outliers is also fitted on the same cloud without them (outlier cost).
The issue's bars: one view mean IoU >= 0.80; two views mean >= 0.93 and every case
>= 0.85; outliers cost at most 0.03 IoU; a fit of 20 000 points <= 100 ms (median).

``--large`` adds the large-cloud measurements: ``shapesil fit`` on 1 M and 5 M point
clouds of both kinds (a depth cloud and a carved hull) as a child process, its wall
time and peak memory, and the accuracy cost of the sub-sampling rule.
The default seeds (100-111) were not used to tune the fit (that was seeds 0-5).
"""

from __future__ import annotations

import sys

if "--ems-worker" in sys.argv:  # runs in EMS's own interpreter: numpy and EMS only
    import time

    import numpy as np

    if not hasattr(np, "int"):  # EMS_recovery uses np.int, gone from numpy >= 1.24
        np.int = int
    import importlib.util
    import types

    for top in ("mayavi", "plyfile"):  # EMS.utilities imports its viewer and PLY reader at the top; the fit uses neither
        if importlib.util.find_spec(top) is None:
            sys.modules[top] = types.ModuleType(top)
    if not hasattr(sys.modules.get("mayavi"), "__path__"):
        sys.modules["mayavi.mlab"] = sys.modules["mayavi"].mlab = types.ModuleType("mayavi.mlab")
    from EMS.EMS_recovery import EMS_recovery

    src, dst = sys.argv[sys.argv.index("--ems-worker") + 1: sys.argv.index("--ems-worker") + 3]
    data = np.load(src)
    names = [k for k in data.files]
    EMS_recovery(data[names[0]])  # compile (numba) before timing
    out = {}
    for k in names:
        t0 = time.perf_counter()
        try:
            s, _ = EMS_recovery(data[k])
            out[k] = np.concatenate([s.scale, s.shape, s.RotM.ravel(), s.translation, [time.perf_counter() - t0]])
        except Exception as exc:  # EMS stops on some clouds (e.g. "Residuals are not finite"): a failure, not a crash
            print(f"EMS failed on {k}: {exc}", file=sys.stderr)
            out[k] = np.full(18, np.nan)
    np.savez(dst, **out)
    sys.exit(0)

import argparse  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from stages.evaluate import evaluate_params  # noqa: E402
from stages.fit import fit_points  # noqa: E402
from stages.fit_surface import SurfaceFitOptions, fit_surface_points  # noqa: E402
from stages.geometry import superquadric as sq  # noqa: E402
from stages.sim.depth_camera import case_cloud, depth_suite  # noqa: E402

CELLS = 1_000_000


def parse_seeds(text):
    lo, _, hi = text.partition("-")
    return range(int(lo), int(hi or lo) + 1)


def iou(x, solid):
    return evaluate_params(x, solid, cells=CELLS)["iou"]


def run_ems(clouds, python, src):
    """{key: (params (11,), seconds)} from EMS in its own interpreter."""
    with tempfile.TemporaryDirectory() as tmp:
        np.savez(Path(tmp) / "in.npz", **clouds)
        env = dict(os.environ, PYTHONPATH=str(src))
        subprocess.run([python, __file__, "--ems-worker", str(Path(tmp) / "in.npz"), str(Path(tmp) / "out.npz")],
                       check=True, env=env)
        res = np.load(Path(tmp) / "out.npz")
        out = {}
        for k in res.files:
            v = res[k]
            if not np.all(np.isfinite(v)):
                out[k] = (None, float("nan"))
                continue
            a, e, R, t, dt = v[0:3], v[3:5], v[5:14].reshape(3, 3), v[14:17], v[17]
            out[k] = (sq.from_pose(a, e, R, t), float(dt))
        return out


def summary(label, vals):
    a = np.asarray(vals, float)
    return f"{label}: mean {a.mean():.3f}, min {a.min():.3f}, median {np.median(a):.3f}"


def accuracy(args):
    results = {}
    for views in (1, 2):
        cases = depth_suite(args.seeds, views)
        rows, ems_in = [], {}
        print(f"\n== {views} view{'s' if views > 1 else ''}: {len(cases)} cases (seeds {args.seeds.start}-"
              f"{args.seeds.stop - 1}), 20 000 points, sigma 1 mm, every other case 10 % outliers")
        print(f"{'case':<18}{'out':>4}{'surface':>9}{'clean':>7}{'no vp':>7}{'hull':>7}{'ems':>7}{'v_f':>7}{'ms':>7}")
        for c in cases:
            cloud = case_cloud(c)
            clean = cloud.clean() if c.outliers else None
            t0, c0 = time.perf_counter(), time.process_time()
            x, info = fit_surface_points(cloud.points, cloud.viewpoints)
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            ev = evaluate_params(x, c.solid, cells=CELLS)
            row = {"case": c.name, "outliers": c.outliers, "iou": ev["iou"], "vf": ev["volume_fraction"], "ms": 1000 * dt,
                   "cpu_ms": 1000 * dc}
            if clean is not None:
                row["iou_clean"] = iou(fit_surface_points(clean.points, clean.viewpoints)[0], c.solid)
            if views == 1 and not args.quick:
                row["iou_no_viewpoint"] = iou(fit_surface_points(cloud.points, None)[0], c.solid)
            if not args.quick:
                row["iou_hull"] = iou(fit_points(cloud.points)[0], c.solid)
            if args.ems_python:
                ems_in[c.name] = cloud.points
            rows.append(row)
            print(f"{c.name:<18}{'yes' if c.outliers else '':>4}{row['iou']:9.3f}{row.get('iou_clean', float('nan')):7.3f}"
                  f"{row.get('iou_no_viewpoint', float('nan')):7.3f}{row.get('iou_hull', float('nan')):7.3f}{'':>7}"
                  f"{row['vf']:7.2f}{row['ms']:7.0f}", flush=True)
        if args.ems_python:
            ems = run_ems(ems_in, args.ems_python, args.ems_src)
            for row, c in zip(rows, cases):
                xe, te = ems[c.name]
                row["iou_ems"] = iou(xe, c.solid) if xe is not None else 0.0   # a failed run counts as IoU 0
                row["ems_failed"] = xe is None
                if xe is not None:
                    row["ems_ms"] = 1000 * te
            print("EMS:", ", ".join(f"{r['case']} {r['iou_ems']:.3f}{' (failed)' if r['ems_failed'] else ''}"
                                    for r in rows))
        results[views] = rows
        report(views, rows)
    return results


def resting(args):
    """Solids standing on the table z = 0, one camera from above (15-45 deg): with and without --support-plane."""
    from stages.geometry.plane import horizontal
    from stages.sim.depth_camera import KINDS, resting_case

    print(f"\n== standing on a table, one camera from above, seeds {args.seeds.start}-{args.seeds.stop - 1}")
    rows = []
    for seed in args.seeds:
        for kind in KINDS:
            c = resting_case(seed, kind, outliers=(seed + KINDS.index(kind)) % 2 == 1)
            cloud = case_cloud(c)
            a = iou(fit_surface_points(cloud.points, cloud.viewpoints)[0], c.solid)
            b = iou(fit_surface_points(cloud.points, cloud.viewpoints, horizontal(0.0))[0], c.solid)
            rows.append({"case": c.name, "iou": a, "iou_plane": b})
    a, b = np.array([r["iou"] for r in rows]), np.array([r["iou_plane"] for r in rows])
    print(f"  without the plane: mean {a.mean():.3f}, min {a.min():.3f}; with --support-plane: mean {b.mean():.3f}, "
          f"min {b.min():.3f}")
    for kind in KINDS:
        k = [r for r in rows if f"-{kind}-" in r["case"]]
        print(f"    {kind:<13}{np.mean([r['iou'] for r in k]):.3f} -> {np.mean([r['iou_plane'] for r in k]):.3f}")
    return rows


def harsher(args):
    """A worse sensor: sigma 3 mm and 20 % stray points on every cloud (the first six seeds)."""
    print("\n== a worse sensor: sigma 3 mm along the rays, 20 % stray points on every cloud")
    out = {}
    for views in (1, 2):
        ious = []
        for c in depth_suite(range(args.seeds.start, args.seeds.start + 6), views):
            cloud = case_cloud(c, sigma_m=0.003, outlier_fraction=0.20, outliers=True)
            ious.append(iou(fit_surface_points(cloud.points, cloud.viewpoints)[0], c.solid))
        print(f"  {views} view{'s' if views > 1 else ''}: " + summary("IoU", ious) + f" ({len(ious)} clouds)")
        out[views] = ious
    return out


def report(views, rows):
    ious = [r["iou"] for r in rows]
    print(f"-- {views} view{'s' if views > 1 else ''}")
    print("  surface fit with viewpoints " + summary("IoU", ious))
    for kind in ("box", "cylinder", "ellipsoid", "superquadric"):
        k = [r["iou"] for r in rows if r["case"].startswith(kind)]
        print(f"    {kind:<13}" + summary("IoU", k))
    gaps = [r["iou_clean"] - r["iou"] for r in rows if "iou_clean" in r]
    if gaps:
        print(f"  outlier cost (IoU without outliers - with, {len(gaps)} cases): mean {np.mean(gaps):+.4f}, "
              f"max {np.max(gaps):+.4f}")
    for key, label in (("iou_no_viewpoint", "surface fit, no viewpoints"), ("iou_hull", "thesis fit (hull cost)"),
                       ("iou_ems", "EMS (its defaults)")):
        v = [r[key] for r in rows if key in r]
        if v:
            print(f"  {label} " + summary("IoU", v))
    ms = np.array([r["ms"] for r in rows])
    cpu = np.array([r["cpu_ms"] for r in rows])
    print(f"  surface fit time: median {np.median(ms):.0f} ms, p90 {np.percentile(ms, 90):.0f} ms, max {ms.max():.0f} ms "
          f"(CPU time of this process: median {np.median(cpu):.0f} ms, p90 {np.percentile(cpu, 90):.0f} ms)")
    for kind in ("box", "cylinder", "ellipsoid", "superquadric"):
        e = [r["iou_ems"] for r in rows if r["case"].startswith(kind) and "iou_ems" in r]
        if e:
            k = [r["iou"] for r in rows if r["case"].startswith(kind)]
            print(f"    {kind:<13}surface fit mean {np.mean(k):.3f}, EMS mean {np.mean(e):.3f} (min {np.min(e):.3f})")
    failed = sum(r.get("ems_failed", False) for r in rows)
    if failed:
        print(f"  EMS stopped with an error on {failed} cloud(s) (counted as IoU 0 above)")
    ems_ms = [r["ems_ms"] for r in rows if "ems_ms" in r]
    if ems_ms:
        print(f"  EMS time: median {np.median(ems_ms):.0f} ms ({np.median(ems_ms) / np.median(ms):.1f}x ours)")
    if views == 1:
        ok = np.mean(ious) >= 0.80
        print("  bar (mean >= 0.80):", "met" if ok else "NOT met")
    else:
        ok = np.mean(ious) >= 0.93 and np.min(ious) >= 0.85
        print("  bars (mean >= 0.93, every >= 0.85):", "met" if ok else "NOT met")
    if gaps:
        print("  bar (outliers cost <= 0.03):", "met" if np.max(gaps) <= 0.03 else "NOT met")
    print("  bar (20 000 points <= 100 ms, median):", "met" if np.median(ms) <= 100 else "NOT met")


PEAK_RSS = ("import resource, subprocess, sys; r = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL); "
            "print(r.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")


def timed_cli(args):
    """Wall time (s), peak RSS (MB) and the exit code of one shapesil command in a fresh process."""
    exe = str(Path(sys.executable).with_name("shapesil"))
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", PEAK_RSS, exe, "-q", *args], capture_output=True, text=True, check=True)
    dt = time.perf_counter() - t0
    code, kb = out.stdout.split()
    return dt, int(kb) / 1024.0, int(code)


def hull_cloud(points, path):
    """A carved cloud of about ``points`` points of a simulated capture (what carve writes); returns the truth."""
    from stages.carve import CarveOptions, carve_outlines, cloud_comment, prepare_outlines
    from stages.formats.fileformats import write_ply
    from stages.formats.viewset import View, ViewSet
    from stages.sim.scene_suite import hardware_like
    from stages.sim.simulate import render_silhouette, scene_from_dict

    sc = scene_from_dict(hardware_like(3, "cylinder", views=3))
    masks = [render_silhouette(sc.solid, sc.camera, T) for _, T in sc.poses]
    vs = ViewSet([View(n, sc.camera, T) for n, T in sc.poses], units=sc.units)
    opt = CarveOptions(points=points)
    outlines, poses, _ = prepare_outlines(vs, opt, masks)
    pts, info = carve_outlines(outlines, poses, opt)
    write_ply(path, pts, [cloud_comment(info, sc.units)])
    return sc.solid, pts


def large_clouds(args):
    """shapesil fit on 1 M and 5 M points of both kinds: wall time, peak memory, the sub-sampling's accuracy cost."""
    from stages.fit import FitOptions
    from stages.sim.depth_camera import depth_case, write_depth_ply
    from stages.sim.depth_camera import depth_cloud as make_depth_cloud

    print("\n== large clouds: shapesil fit in a fresh process (wall time includes start-up and reading the PLY)")
    case = depth_case(7, "cylinder", 1)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rows = []
        for n in (1_000_000, 5_000_000):
            cloud = make_depth_cloud(case.solid, case.cameras, n, 0.001, 0.10, rng=np.random.default_rng(n))
            write_depth_ply(tmp / "depth.ply", cloud)
            dt, rss, code = timed_cli(["fit", str(tmp / "depth.ply"), "-o", str(tmp / "depth.json"), "--overwrite"])
            from stages.formats.superquadric_file import read_superquadric

            x, doc = read_superquadric(tmp / "depth.json")
            rows.append(("surface", n, dt, rss, code, iou(x, case.solid), doc["fit"]["cloud_kind"]["kind"]))
            del cloud
            solid, pts = hull_cloud(n, tmp / "hull.ply")
            dt, rss, code = timed_cli(["fit", str(tmp / "hull.ply"), "-o", str(tmp / "hull.json"), "--overwrite"])
            x, doc = read_superquadric(tmp / "hull.json")
            rows.append(("hull", n, dt, rss, code, iou(x, solid), doc["fit"]["cloud_kind"]["kind"]))
            if n == 1_000_000:  # the sub-sampling's accuracy cost: the same clouds without it (in-process)
                t0 = time.perf_counter()
                x_all, _ = fit_points(pts, FitOptions(max_points=len(pts)))
                t_all = time.perf_counter() - t0
                hull_full = (iou(x_all, solid), t_all)
            del pts
        print(f"{'kind':<9}{'points':>10}{'wall s':>8}{'peak MB':>9}{'exit':>5}{'IoU':>7}  fitted as")
        for kind, n, dt, rss, code, v, got in rows:
            print(f"{kind:<9}{n:>10}{dt:8.2f}{rss:9.0f}{code:>5}{v:7.3f}  {got}")
        ok = all(r[4] == 0 and r[2] <= (3 if r[1] == 1_000_000 else 10) and r[3] < 1024 for r in rows)
        print("bars (1 M <= 3 s, 5 M <= 10 s, peak < 1 GB):", "met" if ok else "NOT met")
        h1 = next(r for r in rows if r[0] == "hull" and r[1] == 1_000_000)
        print(f"hull, 1 M points: subsampled to {FitOptions().max_points} IoU {h1[5]:.4f}; all points IoU "
              f"{hull_full[0]:.4f} in {hull_full[1]:.1f} s (cost of the rule {hull_full[0] - h1[5]:+.4f})")
    subsample_cost(args)
    reconstruct_million()


def subsample_cost(args):
    """What the surface fit's working set (about working_points of the cloud) costs: the same clouds, 5x the points."""
    cases = depth_suite(range(args.seeds.start, args.seeds.start + 3), 1) + depth_suite(
        range(args.seeds.start, args.seeds.start + 3), 2)
    base, more, t_base, t_more = [], [], [], []
    big = SurfaceFitOptions(working_points=5000)
    for c in cases:
        cloud = case_cloud(c)
        t0 = time.perf_counter()
        base.append(iou(fit_surface_points(cloud.points, cloud.viewpoints)[0], c.solid))
        t_base.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        more.append(iou(fit_surface_points(cloud.points, cloud.viewpoints, None, big)[0], c.solid))
        t_more.append(time.perf_counter() - t0)
    d = np.array(more) - np.array(base)
    print(f"\nsurface fit working set, {len(cases)} cases: {SurfaceFitOptions().working_points} points mean IoU "
          f"{np.mean(base):.4f} ({1000 * np.median(t_base):.0f} ms), 5000 points {np.mean(more):.4f} "
          f"({1000 * np.median(t_more):.0f} ms): cost of the rule mean {d.mean():+.4f}, max {d.max():+.4f}")


def reconstruct_million():
    """reconstruct --points 1000000 end to end on a simulated capture."""
    import json

    from stages.sim.scene_suite import hardware_like
    from stages.sim.simulate import scene_from_dict, simulate_capture

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        simulate_capture(scene_from_dict(hardware_like(3, "cylinder", views=3)), tmp / "cap")
        for n in (2000, 1_000_000):
            dt, rss, code = timed_cli(["reconstruct", str(tmp / "cap"), "-o", str(tmp / f"out{n}"), "--points", str(n)])
            doc = json.loads((tmp / f"out{n}" / "superquadric.json").read_text())
            t = doc["fit"]["time_s"]
            print(f"reconstruct --points {n}: {dt:.2f} s wall, peak {rss:.0f} MB, exit {code}; stages: "
                  + ", ".join(f"{k} {v:.2f} s" for k, v in t.items()))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=parse_seeds, default=parse_seeds("100-111"), help="first-last (default 100-111)")
    ap.add_argument("--ems-python", default=None, help="an interpreter with numba, numpy and scipy for EMS")
    ap.add_argument("--ems-src", default=None, help="folder that holds EMS's 'EMS' package (its Python/src)")
    ap.add_argument("--quick", action="store_true", help="only the surface fit (no hull, no ablation)")
    ap.add_argument("--large", action="store_true", help="also 1 M and 5 M point clouds through the CLI")
    ap.add_argument("--json", default=None, help="also write the per-case rows to this JSON file")
    args = ap.parse_args()
    if bool(args.ems_python) != bool(args.ems_src):
        ap.error("--ems-python and --ems-src go together")
    results = accuracy(args)
    results["resting"] = resting(args)
    results["harsher"] = harsher(args)
    if args.json:
        import json

        Path(args.json).write_text(json.dumps({str(k): v for k, v in results.items()}, indent=1))
    if args.large:
        large_clouds(args)


if __name__ == "__main__":
    main()
