"""Speed of the core stages on one core, and a voxel visual hull for comparison.

Three 1280x960 views, 2000 carved points, several simulated scenes; each stage
timed in-process (no process start, no image decoding) over repeated runs;
medians reported, with the ratio to the thesis's 0.3 s per reconstruction. Then
the refinement on the same scenes with spoilt silhouettes (+-2 px boundary
noise, specks, a hole: ``corrupt_silhouette``), several noise seeds each:
median and p90 (the issue's bars: 150 ms and 300 ms).

    .venv/bin/python bench/bench_core.py [--repeats 15]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from stages.carve import CarveOptions, carve_outlines, prepare_outlines  # noqa: E402
from stages.evaluate import evaluate_params  # noqa: E402
from stages.fit import fit_points  # noqa: E402
from stages.formats.viewset import View, ViewSet  # noqa: E402
from stages.geometry.poses import apply, invert  # noqa: E402
from stages.refine import RefineOptions, prepare_view, refine  # noqa: E402
from stages.sim.scene_suite import corrupt_silhouette, hardware_like, thesis_table1  # noqa: E402
from stages.sim.simulate import render_silhouette, scene_from_dict  # noqa: E402

THESIS_S = 0.3


def scenes():
    yield "table1 prism", thesis_table1("prism")
    yield "table1 cylinder", thesis_table1("cylinder")
    yield "table1 sphere", thesis_table1("sphere")
    for seed, kind in ((1, "superquadric"), (2, "box"), (3, "cylinder")):
        yield f"robot-like {kind}", hardware_like(seed, kind, views=3)


def voxel_hull(vs, masks, centre, radius, n=128):
    """Plain voxel carving: keep the voxels whose centres project inside every silhouette."""
    axis = np.linspace(-radius, radius, n)
    G = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3) + centre
    keep = np.ones(len(G), bool)
    for v, m in zip(vs.views, masks):
        uv = np.round(v.camera.project(apply(invert(v.world_from_camera), G[keep]))).astype(np.int64)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < m.shape[1]) & (uv[:, 1] >= 0) & (uv[:, 1] < m.shape[0])
        inside = np.zeros(len(uv), bool)
        inside[ok] = m[uv[ok, 1], uv[ok, 0]]
        idx = np.flatnonzero(keep)
        keep[idx[~inside]] = False
    return G, keep, (2 * radius / (n - 1)) ** 3


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--noise-seeds", type=int, default=5, help="noisy-silhouette runs per scene")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    rows = []
    for name, doc in scenes():
        sc = scene_from_dict(doc)
        masks = [render_silhouette(sc.solid, sc.camera, T) for _, T in sc.poses]
        vs = ViewSet([View(n, sc.camera, T) for n, T in sc.poses], units=sc.units)
        t_carve, t_fit, t_ref = [], [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            outlines, poses, _ = prepare_outlines(vs, CarveOptions(points=2000), masks)
            pts, info = carve_outlines(outlines, poses, CarveOptions(points=2000))
            t1 = time.perf_counter()
            x0, _ = fit_points(pts)
            t2 = time.perf_counter()
            sups = [prepare_view(m, v.camera, v.world_from_camera, v.name) for m, v in zip(masks, vs.views)]
            x, rinfo = refine(x0, sups, RefineOptions())
            t3 = time.perf_counter()
            t_carve.append(t1 - t0)
            t_fit.append(t2 - t1)
            t_ref.append(t3 - t2)
        ev = evaluate_params(x, sc.solid, 1_000_000)
        ev0 = evaluate_params(x0, sc.solid, 1_000_000)
        t4 = time.perf_counter()
        G, keep, cell = voxel_hull(vs, masks, info.sphere_centre, info.sphere_radius)
        t_vox = time.perf_counter() - t4
        truth_in = sc.solid.contains(G)
        vox_iou = np.count_nonzero(truth_in & keep) / np.count_nonzero(truth_in | keep)
        rows.append((name, np.median(t_carve), np.median(t_fit), np.median(t_ref), ev0["iou"], ev["iou"], ev["volume_fraction"], t_vox, vox_iou))
    print(f"one core, three 1280x960 views, 2000 points, median of {args.repeats} runs (ms)")
    print(f"{'scene':<24}{'carve':>8}{'fit':>8}{'refine':>8}{'total':>8}  {'IoU thesis':>10}{'IoU ours':>9}{'v_f':>7}  {'voxel128^3 ms':>14}{'IoU':>7}")
    for r in rows:
        tot = r[1] + r[2] + r[3]
        print(f"{r[0]:<24}{1e3 * r[1]:8.1f}{1e3 * r[2]:8.1f}{1e3 * r[3]:8.1f}{1e3 * tot:8.1f}  {r[4]:10.3f}{r[5]:9.3f}{r[6]:7.3f}  {1e3 * r[7]:14.0f}{r[8]:7.3f}")
    med = [float(np.median([r[i] for r in rows])) for i in (1, 2, 3)]
    total = sum(med)
    print(f"\nmedian over scenes: carve {1e3 * med[0]:.1f} ms (target <= 20), fit {1e3 * med[1]:.1f} ms (<= 50), "
          f"refine {1e3 * med[2]:.1f} ms (<= 150), total {1e3 * total:.1f} ms")
    r = THESIS_S / total
    print(f"ratio to the thesis's 0.3 s: {r:.2f} ({f'{r:.1f}x faster' if r >= 1 else f'{1 / r:.1f}x slower'})")
    print(f"voxel visual hull (128^3): median {1e3 * np.median([r[7] for r in rows]):.0f} ms, "
          f"median IoU {np.median([r[8] for r in rows]):.3f} vs ours {np.median([r[5] for r in rows]):.3f}")
    noisy_masks(args.noise_seeds)


def noisy_masks(seeds):
    """Refinement time and accuracy on spoilt silhouettes (+-2 px noise, specks, a hole)."""
    times, ious, starts, twice = [], [], [], 0
    for name, doc in scenes():
        sc = scene_from_dict(doc)
        exact = [render_silhouette(sc.solid, sc.camera, T) for _, T in sc.poses]
        vs = ViewSet([View(n, sc.camera, T) for n, T in sc.poses], units=sc.units)
        for seed in range(seeds):
            rng = np.random.default_rng(1000 + seed)
            masks = [corrupt_silhouette(m, rng, noise_px=2.0, blobs=3, hole_px=4) for m in exact]
            outlines, poses, _ = prepare_outlines(vs, CarveOptions(points=2000), masks)
            pts, _ = carve_outlines(outlines, poses, CarveOptions(points=2000))
            x0, _ = fit_points(pts)
            t0 = time.perf_counter()
            sups = [prepare_view(m, v.camera, v.world_from_camera, v.name) for m, v in zip(masks, vs.views)]
            x, rinfo = refine(x0, sups, RefineOptions())
            times.append(time.perf_counter() - t0)
            starts.append(len(rinfo.starts_refined))
            twice += bool(rinfo.searched_twice)
            ious.append(evaluate_params(x, sc.solid, 300_000)["iou"])
    t = np.array(times)
    print(f"\nspoilt silhouettes (+-2 px noise, specks, a hole), {len(t)} runs: refine median {1e3 * np.median(t):.0f} ms "
          f"(<= 150), p90 {1e3 * np.percentile(t, 90):.0f} ms (<= 300), max {1e3 * t.max():.0f} ms; "
          f"{np.mean(np.array(starts) > 1):.0%} retried, {twice} searched twice; IoU median {np.median(ious):.3f}, min {min(ious):.3f}")


if __name__ == "__main__":
    main()
