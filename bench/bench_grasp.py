"""Grasps planned on reconstructed superquadrics, judged on the true objects (issue 13).

Grasp-scale scenes (``stages.sim.grasp_scenes``): objects resting on a table,
holdable ones with a narrowest width of 2-7 cm and ones no grasp of the 80 mm
Panda-like gripper can hold (too wide, too flat on the table); three views 0.4 m
away. Two conditions:

* realistic: realistic renders (clutter, uneven light, noise, JPEG), silhouettes by
  ``segment auto``, every camera turned 0.2 deg about its own centre and moved
  0.2 % of its distance;
* ideal: the same scenes with exact silhouettes and exact camera poses.

Each scene is reconstructed with the real pipeline (``reconstruct_viewset``),
grasps are planned on the superquadric with the table z = 0 as the support plane,
and every grasp is judged on the simulator's truth solid by
``stages.sim.grasp_judge`` (independent of the planner): nominal success, and
robust success (at least 13 of 25 trials pass with the pose perturbed by 5 mm and
0.05 rad, mu ~ N(0.5, 0.1)). Two baselines plan on the same superquadrics:
cardinal-points grasps (robotology's grasping sandbox, translated to parallel
jaws: side grasps from the four horizontal cardinal points and top grasps, ranked
side-first with its centre-of-gravity penalty) and random antipodal sampling
(Dex-Net/GPD style: random surface point, its antipodal partner along the normal,
a random approach angle, collision-filtered, ranked by the friction angle).

    .venv/bin/python bench/bench_grasp.py                  # tuning seeds 0-2, both conditions
    .venv/bin/python bench/bench_grasp.py --seeds 100-102  # other seeds
    .venv/bin/python bench/bench_grasp.py --conditions realistic --json out.json

Targets (holdable objects, realistic): top-1 success >= 95 %, robust top-1 >= 90 %,
precision of the top 5 >= 85 %; unholdable: no grasp with quality >= 0.5; the
planner <= 50 ms per object (median, in process).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from stages.evaluate import evaluate_params  # noqa: E402
from stages.formats.gripper_file import preset  # noqa: E402
from stages.geometry import superquadric as sq  # noqa: E402
from stages.geometry.poses import make_transform  # noqa: E402
from stages.grasp import (  # noqa: E402
    WIDTH_SLACK,
    GraspOptions,
    clear_of_boxes,
    gripper_boxes,
    line_intersection,
    lowest_corner,
    plan_grasps,
)
from stages.sim.grasp_judge import judge_record, true_object  # noqa: E402
from stages.sim.grasp_scenes import HOLDABLE, TABLE, UNHOLDABLE, reconstruct_scene, suite  # noqa: E402

from seed_lists import parse_seeds  # noqa: E402  (bench/, beside this script)

TOP_K = 5


# --- baselines -------------------------------------------------------------------------------

def _grasp(R, t, opening, approach_distance=0.05):
    return {"world_from_grasp": make_transform(R, t), "opening": float(opening), "approach_distance": approach_distance,
            "retreat": {"direction": TABLE[:3], "distance": 0.1}}


def cardinal_points(x, g, k=TOP_K):
    """The grasping sandbox's cardinal-points candidates, for parallel jaws, on the superquadric's box."""
    R_sq, c, a = sq.rotation(x), x[8:11], x[0:3]
    up = TABLE[:3]
    iz = int(np.argmax(np.abs(R_sq.T @ up)))
    ih = [i for i in range(3) if i != iz]
    ez = R_sq[:, iz] * np.sign(R_sq[:, iz] @ up)
    ex, ey = R_sq[:, ih[0]], R_sq[:, ih[1]]
    bx, by, bz = a[ih[0]], a[ih[1]], a[iz]
    max_b = max(bx, by, bz)
    offset = 0.02                                     # the sandbox's approach_min_distance
    reach = g.finger_length - g.pad_length / 2        # palm face to closing line
    cands = []
    for d, b, other, w in ((ex, bx, ey, 2 * by), (-ey, by, ex, 2 * bx), (-ex, bx, ey, 2 * by), (ey, by, ex, 2 * bx)):
        if w > g.max_opening - WIDTH_SLACK:
            continue
        z = -d
        y = other
        R = np.column_stack([np.cross(y, z), y, z])
        t = c + d * (b + offset - reach)
        cost = 0.0 if bz == max_b else 5.0 / 180.0
        cands.append((cost, len(cands), _grasp(R, t, g.max_opening)))
    for y, w in ((ey, 2 * by), (ex, 2 * bx)):
        if w > g.max_opening - WIDTH_SLACK:
            continue
        z = -ez
        R = np.column_stack([np.cross(y, z), y, z])
        t = c + ez * (bz + offset - reach)
        if t[2] - g.pad_length / 2 <= c[2] - bz:      # the fingers would reach below the object
            continue
        cost = 5.0 / 180.0 if bz == max_b else 0.0
        cands.append((cost, len(cands), _grasp(R, t, g.max_opening)))
    cands.sort(key=lambda r: (r[0], r[1]))
    return [r[2] for r in cands[:k]]


def random_antipodal(x, g, rng, k=TOP_K, samples=400, mu=0.5):
    """Random antipodal pairs on the superquadric, random approach angles, collision-filtered, best friction first."""
    a, e, R_sq, c = x[0:3], x[3:5], sq.rotation(x), x[8:11]
    grid, _, _ = sq.surface_grid(a, np.maximum(e, 1e-3), 48, 96)
    pts = grid.reshape(-1, 3)
    p = pts[rng.choice(len(pts), samples)]
    # the normal at p: the planner's line routine from the centre through p gives it
    _, _, _, _, n = line_intersection(np.zeros_like(p), p / np.linalg.norm(p, axis=1, keepdims=True), a, e)
    d = -n
    hit, s_lo, s_hi, n_lo, n_hi = line_intersection(p, d, a, e)
    cos_lim = 1 / math.sqrt(1 + mu * mu)
    good = hit & (np.einsum("ij,ij->i", -n_lo, d) >= cos_lim) & (np.einsum("ij,ij->i", n_hi, d) >= cos_lim)
    width = s_hi - s_lo
    good &= width <= g.max_opening - WIDTH_SLACK
    out = []
    for i in np.flatnonzero(good):
        y = R_sq @ d[i]
        mid = c + R_sq @ (p[i] + 0.5 * (s_lo[i] + s_hi[i]) * d[i])
        u = np.cross(y, [1.0, 0.0, 0.0] if abs(y[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        beta = rng.uniform(0, 2 * math.pi)
        z = math.cos(beta) * u + math.sin(beta) * np.cross(y, u)
        R = np.column_stack([np.cross(y, z), y, z])
        opening = min(g.max_opening, width[i] + 0.02)
        ang = max(np.degrees(np.arccos(np.clip(-(n_lo[i] @ d[i]), -1, 1))),
                  np.degrees(np.arccos(np.clip(n_hi[i] @ d[i], -1, 1))))
        out.append((ang, R, mid, opening, width[i]))
    keep = []
    for ang, R, t, opening, w in sorted(out, key=lambda r: r[0]):
        cg = R.T @ (c - t)
        Rl = R.T @ R_sq
        boxes = gripper_boxes(g, opening, 0.05)[None]
        if not clear_of_boxes(boxes, cg[None], Rl[None], a[None], e, 0.0)[0]:
            continue
        if lowest_corner(g, TABLE, R[None], t[None], np.array([opening]), np.array([w]), 0.05)[0] < 0.002:
            continue
        keep.append(_grasp(R, t, opening))
        if len(keep) >= k:
            break
    return keep


# --- the benchmark ------------------------------------------------------------------------------

def planner(x, g, quality):
    """shapesil's grasps and the median planning time (ms) over a few runs."""
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        plan = plan_grasps(x, g, TABLE, quality, GraspOptions(top=TOP_K))
        times.append(time.perf_counter() - t0)
    return plan, 1000 * float(np.median(times))


def run_scene(name, doc, condition, g, seed, sc, rec):
    t0 = time.perf_counter()
    ev = evaluate_params(rec.parts, sc.solid, 200_000)
    obj = true_object(sc.solid, TABLE)
    plan, ms = planner(rec.parts, g, rec.quality)
    rng = np.random.default_rng(seed)
    # the baselines plan on one superquadric: the result's largest part
    methods = {"shapesil": plan.grasps, "cardinal": cardinal_points(rec.params, g),
               "antipodal": random_antipodal(rec.params, g, np.random.default_rng(seed + 1))}
    row = {"name": name, "condition": condition, "holdable": doc["grasp_scene"]["holdable"],
           "kind": doc["grasp_scene"]["kind"], "iou": ev["iou"], "confidence": (rec.quality or {}).get("confidence"),
           "plan_ms": ms, "message": plan.message, "methods": {}}
    for m, grasps in methods.items():
        judged = [judge_record(obj, g, gr, rng) for gr in grasps[:TOP_K]]
        row["methods"][m] = {"n": len(grasps), "ok": [j["ok"] for j in judged], "robust": [j["robust"] for j in judged],
                             "robust_passed": [j["robust_passed"] for j in judged],
                             "quality": [float(gr["quality"]) for gr in grasps[:TOP_K]] if m == "shapesil" else None}
    row["seconds"] = time.perf_counter() - t0
    return row


def summarise(rows, method):
    hold = [r for r in rows if r["holdable"]]
    unhold = [r for r in rows if not r["holdable"]]
    top1 = [bool(r["methods"][method]["ok"][:1] == [True]) for r in hold]
    rob1 = [bool(r["methods"][method]["robust"][:1] == [True]) for r in hold]
    returned = sum(len(r["methods"][method]["ok"]) for r in hold)
    passed = sum(sum(r["methods"][method]["ok"]) for r in hold)
    out = {"holdable": len(hold), "top1": float(np.mean(top1)) if hold else None,
           "robust_top1": float(np.mean(rob1)) if hold else None,
           "precision_top5": passed / returned if returned else None,
           "no_grasp_on_holdable": sum(1 for r in hold if not r["methods"][method]["n"]),
           "unholdable": len(unhold)}
    if method == "shapesil":
        out["confident_on_unholdable"] = sum(1 for r in unhold if any(q >= 0.5 for q in r["methods"][method]["quality"]))
        out["wrong_confident_top1"] = sum(1 for r in rows if r["methods"][method]["quality"][:1]
                                          and r["methods"][method]["quality"][0] >= 0.5
                                          and not r["methods"][method]["ok"][0])
        conf = [r for r in hold if r["methods"][method]["quality"][:1] and r["methods"][method]["quality"][0] >= 0.5]
        out["confident_holdable"] = len(conf)
        out["confident_top1"] = float(np.mean([r["methods"][method]["ok"][0] for r in conf])) if conf else None
        out["abstained_on"] = [f"{r['name']} (IoU {r['iou']:.2f}, confidence {r['confidence'] or 0:.2f})"
                               for r in hold if r not in conf]
        q = [r["methods"][method]["quality"][0] for r in hold if r["methods"][method]["quality"]]
        rp = [r["methods"][method]["robust_passed"][0] / 25 for r in hold if r["methods"][method]["quality"]]
        out["mean_top1_quality"] = float(np.mean(q)) if q else None
        out["mean_top1_trial_pass"] = float(np.mean(rp)) if rp else None
    else:
        out["offered_on_unholdable"] = sum(1 for r in unhold if r["methods"][method]["n"])
        out["wrong_top1_on_unholdable"] = sum(1 for r in unhold if r["methods"][method]["ok"][:1] == [False])
    return out


def reliability(rows, bins=(0.0, 0.5, 0.8, 0.95, 1.0001)):
    """shapesil's top-5 grasps pooled, by quality: how many, mean quality, nominal success, mean trial pass rate."""
    q, ok, rp = [], [], []
    for r in rows:
        m = r["methods"]["shapesil"]
        q += m["quality"]
        ok += m["ok"]
        rp += [p / 25 for p in m["robust_passed"]]
    q, ok, rp = np.array(q), np.array(ok, float), np.array(rp)
    out = []
    for lo, hi in zip(bins[:-1], bins[1:]):
        sel = (q >= lo) & (q < hi)
        if sel.any():
            out.append({"bin": [lo, min(hi, 1.0)], "grasps": int(sel.sum()), "mean_quality": float(q[sel].mean()),
                        "success": float(ok[sel].mean()), "trial_pass": float(rp[sel].mean())})
    return out


def pct(v):
    return "   -  " if v is None else f"{100 * v:6.1f}%"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="0-2", help="seeds per object kind, e.g. 0-2 or 100,105 [default: 0-2]")
    ap.add_argument("--conditions", default="realistic,ideal")
    ap.add_argument("--kinds", default=",".join(HOLDABLE + UNHOLDABLE))
    ap.add_argument("--json", help="write every row and the summary here")
    args = ap.parse_args(argv)
    g = preset("panda")
    scenes = suite(parse_seeds(args.seeds), tuple(args.kinds.split(",")))
    conditions = args.conditions.split(",")
    rows = []
    for i, (name, doc) in enumerate(scenes):
        t0 = time.perf_counter()
        sc, recs = reconstruct_scene(doc, tuple(conditions))    # one render serves both conditions
        t_rec = (time.perf_counter() - t0) / len(conditions)
        for condition in conditions:
            r = run_scene(name, doc, condition, g, 1000 + i, sc, recs[condition])
            r["seconds"] += t_rec
            rows.append(r)
            m = r["methods"]
            print(f"[{condition}] {name:24s} iou {r['iou']:.3f} conf {r['confidence'] or 0:.2f} "
                  f"plan {r['plan_ms']:5.1f} ms | shapesil n={m['shapesil']['n']} q={m['shapesil']['quality'][:1]} "
                  f"ok={m['shapesil']['ok']} rob={m['shapesil']['robust_passed']} | cardinal ok={m['cardinal']['ok']} "
                  f"| antipodal ok={m['antipodal']['ok']} ({r['seconds']:.1f} s)", file=sys.stderr, flush=True)
    summary = {}
    print(f"\nGrasp benchmark: {len(scenes)} scenes per condition "
          f"({sum(d['grasp_scene']['holdable'] for _, d in scenes)} holdable), seeds {args.seeds}, gripper panda")
    for condition in conditions:
        cr = [r for r in rows if r["condition"] == condition]
        summary[condition] = {m: summarise(cr, m) for m in ("shapesil", "cardinal", "antipodal")}
        ms = np.array([r["plan_ms"] for r in cr])
        summary[condition]["plan_ms"] = {"median": float(np.median(ms)), "p90": float(np.percentile(ms, 90)),
                                         "max": float(ms.max())}
        print(f"\n== {condition}: IoU mean {np.mean([r['iou'] for r in cr]):.3f}, min {min(r['iou'] for r in cr):.3f}")
        print(f"{'method':10s} {'top-1':>7s} {'robust':>7s} {'prec@5':>7s} {'none':>5s}   unholdable")
        for m in ("shapesil", "cardinal", "antipodal"):
            s = summary[condition][m]
            tail = (f"confident (q >= 0.5) on {s['confident_on_unholdable']}/{s['unholdable']}"
                    if m == "shapesil" else
                    f"offered a grasp on {s['offered_on_unholdable']}/{s['unholdable']}")
            print(f"{m:10s} {pct(s['top1'])} {pct(s['robust_top1'])} {pct(s['precision_top5'])} "
                  f"{s['no_grasp_on_holdable']:5d}   {tail}")
        s = summary[condition]["shapesil"]
        print(f"shapesil: confident (q >= 0.5) on {s['confident_holdable']}/{s['holdable']} holdable objects, top-1 "
              f"success there {pct(s['confident_top1']).strip()}; confident top-1 grasps that fail: "
              f"{s['wrong_confident_top1']}; no confident grasp on: {', '.join(s['abstained_on']) or 'none'}")
        print(f"shapesil: mean top-1 quality {s['mean_top1_quality']:.3f} vs its top-1 grasps' mean pass rate in the "
              f"25 perturbed trials {s['mean_top1_trial_pass']:.3f}")
        summary[condition]["reliability"] = rel = reliability(cr)
        print("shapesil quality against the judge (top-5 grasps pooled): " + "; ".join(
            f"q in [{b['bin'][0]:.2f}, {b['bin'][1]:.2f}): {b['grasps']} grasps, mean q {b['mean_quality']:.2f}, "
            f"success {100 * b['success']:.0f}%, trials passed {100 * b['trial_pass']:.0f}%" for b in rel))
        p = summary[condition]["plan_ms"]
        print(f"grasp planning: median {p['median']:.1f} ms, p90 {p['p90']:.1f} ms, max {p['max']:.1f} ms per object "
              f"(target <= 50 ms median; in process, 1 thread)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "summary": summary}, f, indent=1)
    return summary


if __name__ == "__main__":
    main()
