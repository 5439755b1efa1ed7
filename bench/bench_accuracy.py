"""Accuracy on the seeded scene suite: refined and thesis-only side by side.

    .venv/bin/python bench/bench_accuracy.py

Ideal conditions: exact silhouettes, exact camera poses. Prints one row per scene
(IoU, v_f, centre error as % of the largest half-size, confidence) for the default
pipeline, and for the thesis's method as the thesis describes it (the exact hull:
``--tolerance-px 0 --extremes 0``, then the thesis fit), and the summary: mean IoU
>= 0.99 (issue 11: no worse than before), every IoU >= 0.98, centre error <= 1% of
the largest half-size. The realistic conditions are ``bench/bench_realistic.py``.
"""

from __future__ import annotations

import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from stages.carve import CarveOptions  # noqa: E402
from stages.evaluate import evaluate_params  # noqa: E402
from stages.formats.viewset import View, ViewSet  # noqa: E402
from stages.reconstruct import ReconstructOptions, reconstruct_viewset  # noqa: E402
from stages.sim.scene_suite import accuracy_suite  # noqa: E402
from stages.sim.simulate import render_silhouette, scene_from_dict  # noqa: E402


def run_scene(doc):
    sc = scene_from_dict(doc)
    masks = [render_silhouette(sc.solid, sc.camera, T) for _, T in sc.poses]
    vs = ViewSet([View(n, sc.camera, T) for n, T in sc.poses], units=sc.units)
    t0 = time.perf_counter()
    r = reconstruct_viewset(vs, ReconstructOptions(), masks=masks)
    dt = time.perf_counter() - t0
    thesis = reconstruct_viewset(vs, ReconstructOptions(carve=CarveOptions(tolerance_px=0, extremes=0), do_refine=False,
                                                        quality=False), masks=masks)
    return sc, r, thesis, dt


def main():
    rows = []
    print(f"{'scene':<34}{'IoU':>7}{'v_f':>7}{'centre%':>9}{'conf':>6}   {'thesis IoU':>10}{'v_f':>7}{'centre%':>9}{'time s':>8}")
    for name, doc in accuracy_suite():
        sc, r, thesis, dt = run_scene(doc)
        ev = evaluate_params(r.parts, sc.solid)
        ev0 = evaluate_params(thesis.thesis_params, sc.solid)
        rows.append((ev["iou"], ev["centre_error_relative"], ev0["iou"], ev0["centre_error_relative"], r.quality["confidence"]))
        print(f"{name:<34}{ev['iou']:7.3f}{ev['volume_fraction']:7.3f}{100 * ev['centre_error_relative']:9.2f}{r.quality['confidence']:6.2f}"
              f"   {ev0['iou']:10.3f}{ev0['volume_fraction']:7.3f}{100 * ev0['centre_error_relative']:9.2f}{dt:8.2f}")
        sys.stdout.flush()
    a = np.array(rows)
    print(f"\n{len(rows)} scenes")
    print(f"refined:     mean IoU {a[:, 0].mean():.3f}, min IoU {a[:, 0].min():.3f}, max centre error {100 * a[:, 1].max():.2f}%")
    print(f"thesis only: mean IoU {a[:, 2].mean():.3f}, min IoU {a[:, 2].min():.3f}, max centre error {100 * a[:, 3].max():.2f}%")
    print(f"confidence:  min {a[:, 4].min():.2f}, median {np.median(a[:, 4]):.2f}")
    ok = a[:, 0].mean() >= 0.99 and a[:, 0].min() >= 0.98 and a[:, 1].max() <= 0.01
    print("bars (mean >= 0.99, every >= 0.98, centre <= 1%):", "met" if ok else "NOT met")


if __name__ == "__main__":
    main()
