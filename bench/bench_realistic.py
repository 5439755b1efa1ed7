"""Accuracy under the conditions of a real cell (the realistic suite), and what the confidence predicts.

    .venv/bin/python bench/bench_realistic.py [--suite accuracy|confidence|tabletop] [--seeds held-out|tuning|700-723]
                                              [--limit N] [--jobs 2] [--fit]
                                              [--pose-error prior|half|twice|heavy-tailed]

``--suite accuracy`` (default), each scene of ``stages/sim/realistic_suite.py``:
realistic renders (clutter, shading, distractors, noise, JPEG), silhouettes by
``segment auto``, every camera pose off by 0.2 deg about its own centre and 0.2 %
of its distance, three views, default options. Per scene: volumetric IoU, shape
IoU (the recovered centre moved onto the true one: shape and size alone), centre
error as a fraction of the truth's largest half-extent, the confidence, the
refinement's time; and the same images with the exact poses, so the cost of the
pose error shows, and the renderer's exact silhouettes with the wrong poses, so
what the pose error leaves with perfect silhouettes shows too. ``--pose-error``
makes the cameras' error other than the refinement's prior assumes: half or
twice as large, or heavy-tailed (``realistic_suite.POSE_ERRORS``). Targets (issue
11, held-out seeds): IoU mean >= 0.965, every scene >= 0.94; shape IoU mean >=
0.985, every scene >= 0.97; centre error <= 3 % of the largest half-extent.

``--suite confidence``: the confidence suite (``confidence_case``: realistic
scenes, poses off by 0.5 deg / 0.5 %, spoilt masks, one view's silhouette wrong,
two views, grey and white objects, objects no single superquadric describes)
and separately three views within 25 deg and thin objects (plates, discs, flat
bars). Checks: confidence >= 0.7 on every scene with IoU >= 0.95, <= 0.3 on the
L-shapes and two parts, Spearman rank correlation with the IoU >= 0.6; on the
thin objects, whose IoU the cameras' unseen position error decides, the mean
confidence within two standard errors (at least 0.1) of the share that reaches IoU 0.9, and no confidence of
0.8 or more below it. ``--fit`` refits the logistic model (``confidence_fit.py``) on the
fit seeds (0-11, or the seeds given) and prints its coefficients beside the shipped
ones; ``--fit-from`` refits on the rows recorded in ``bench/confidence_fit_rows.json``
(what the shipped constants were fitted on). Seeds: ``bench/seeds.md``.

``--suite tabletop``: two views of a 16x6x21 cm box standing on a table, 0.55 m
away, optical axes 23 deg apart, realistic renders, pose errors, with the
support plane; every half-extent must be within 25 % of the truth.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from stages.reconstruct import ReconstructOptions, reconstruct_viewset  # noqa: E402
from stages.segment import SegmentOptions, cameras_of, segment_images  # noqa: E402
from stages.sim import realistic_suite as rs  # noqa: E402

from confidence_fit import FIT_ROWS, RIDGE, fit_model, load_rows, read_rows, write_rows  # noqa: E402  (bench/, beside this script)
from seed_lists import each, parse_seeds  # noqa: E402

POSE_ERROR_TEXT = {"prior": "0.2 deg / 0.2 %", "half": "0.1 deg / 0.1 % (half the prior)",
                   "twice": "0.4 deg / 0.4 % (twice the prior)",
                   "heavy-tailed": "heavy-tailed, |Student-t(3)| over its median times 0.2 deg / 0.2 %"}
TARGETS = {"iou_mean": 0.965, "iou_min": 0.94, "shape_mean": 0.985, "shape_min": 0.97, "centre_max": 0.03}
SEEDS = {
    "accuracy": {"tuning": rs.TUNING_SEEDS, "held-out": rs.HELD_OUT_SEEDS},
    "confidence": {"tuning": rs.CONFIDENCE_TUNING_SEEDS, "held-out": rs.CONFIDENCE_HELD_OUT_SEEDS,
                   "fit": rs.CONFIDENCE_FIT_SEEDS},
    "tabletop": {"tuning": rs.TABLETOP_TUNING_SEEDS, "held-out": rs.TABLETOP_HELD_OUT_SEEDS},
}


# --- accuracy --------------------------------------------------------------------------------

def accuracy_seed(seed, exact_poses=True, views=3, pose_error="prior"):
    deg, fraction, dof = rs.POSE_ERRORS[pose_error]
    t0 = time.perf_counter()
    cap = rs.realistic_capture(seed, views=views, angle_deg=deg, fraction=fraction, tail_dof=dof)
    t_render = time.perf_counter() - t0
    t0 = time.perf_counter()
    masks, _ = segment_images(cap.images, "auto", SegmentOptions().method_options(), cameras=cameras_of(cap.views))
    t_seg = time.perf_counter() - t0
    sil_iou = min(float((m & e).sum() / max((m | e).sum(), 1)) for m, e in zip(masks, cap.exact_masks))
    t0 = time.perf_counter()
    r = reconstruct_viewset(cap.views, ReconstructOptions(), masks=masks)
    t_rec = time.perf_counter() - t0
    row = rs.accuracy_row(r.parts, cap.scene.solid)
    turns = [math.degrees(math.acos(np.clip((np.trace(a.world_from_camera[:3, :3].T @ b.world_from_camera[:3, :3]) - 1) / 2,
                                            -1, 1))) for a, b in zip(cap.true_views.views, cap.views.views)]
    row.update({"seed": seed, "camera_turns_deg": turns, "kind": cap.doc["suite"]["kind"], "colour": cap.doc["suite"]["colour"],
                "confidence": r.quality["confidence"], "sil_iou_min": sil_iou, "t_render": t_render, "t_segment": t_seg,
                "t_reconstruct": t_rec, "t_refine": r.timings.get("refine", 0.0),
                "start": r.refine_info.start + (" [dogbox]" if r.refine_info.solver == "dogbox" else "")})
    if exact_poses:
        r0 = reconstruct_viewset(cap.true_views, ReconstructOptions(), masks=masks)
        row["iou_exact_poses"] = rs.accuracy_row(r0.parts, cap.scene.solid)["iou"]
        # the renderer's own silhouettes with the same (wrong) poses: what the pose error alone leaves
        r1 = reconstruct_viewset(cap.views, ReconstructOptions(), masks=cap.exact_masks)
        row["iou_exact_masks"] = rs.accuracy_row(r1.parts, cap.scene.solid)["iou"]
    return row


def run_accuracy(seeds, args):
    print(f"realistic suite, {args.seeds} seeds ({len(seeds)} scenes): realistic renders, segment auto, "
          f"poses off: {POSE_ERROR_TEXT[args.pose_error]} (the refinement's prior: 0.2 deg / 0.2 %), "
          f"{args.views} views, default options")
    print(f"{'seed':>5} {'kind':<13}{'colour':<8}{'IoU':>7}{'shape':>7}{'centre%':>8}{'conf':>6}{'exact':>7}{'ex.sil':>7}"
          f"{'sil min':>8}{'refine ms':>10}  start")
    rows = list(each(accuracy_seed, [(s, not args.no_exact, args.views, args.pose_error) for s in seeds], args.jobs, _print_accuracy))
    iou = np.array([r["iou"] for r in rows])
    shape = np.array([r["shape_iou"] for r in rows])
    centre = np.array([r["centre_error_relative"] for r in rows])
    t_ref = np.array([r["t_refine"] for r in rows])
    print(f"\n{len(rows)} scenes ({args.seeds} seeds)")
    print(f"IoU:        mean {iou.mean():.4f}, min {iou.min():.4f}   (targets: mean >= {TARGETS['iou_mean']}, "
          f"every >= {TARGETS['iou_min']})")
    print(f"shape IoU:  mean {shape.mean():.4f}, min {shape.min():.4f}   (targets: mean >= {TARGETS['shape_mean']}, "
          f"every >= {TARGETS['shape_min']})")
    print(f"centre:     max {100 * centre.max():.2f} %, median {100 * np.median(centre):.2f} % of the largest "
          f"half-extent   (target <= {100 * TARGETS['centre_max']:.0f} %)")
    if not args.no_exact:
        ex = np.array([r["iou_exact_poses"] for r in rows])
        print(f"exact poses (same silhouettes): IoU mean {ex.mean():.4f}, min {ex.min():.4f}")
        es = np.array([r["iou_exact_masks"] for r in rows])
        low = iou < TARGETS["iou_min"]
        print(f"exact silhouettes (same poses): IoU mean {es.mean():.4f}, min {es.min():.4f}; of the {int(low.sum())} "
              f"scene(s) under {TARGETS['iou_min']}, {int((low & (es < TARGETS['iou_min'])).sum())} are under it with "
              "the exact silhouettes too (the pose error alone)")
    turns = np.concatenate([r["camera_turns_deg"] for r in rows])
    print(f"cameras turned (the error given): median {np.median(turns):.2f} deg, p90 {np.percentile(turns, 90):.2f}, "
          f"max {turns.max():.2f}")
    print(f"confidence: min {min(r['confidence'] for r in rows):.2f}")
    print(f"refine:     median {1000 * np.median(t_ref):.0f} ms, p90 {1000 * np.percentile(t_ref, 90):.0f} ms")
    ok = (iou.mean() >= TARGETS["iou_mean"] and iou.min() >= TARGETS["iou_min"] and shape.mean() >= TARGETS["shape_mean"]
          and shape.min() >= TARGETS["shape_min"] and centre.max() <= TARGETS["centre_max"])
    print("targets:", "met" if ok else "NOT met")


def _print_accuracy(r):
    ex = f"{r['iou_exact_poses']:7.4f}{r['iou_exact_masks']:7.4f}" if "iou_exact_poses" in r else f"{'-':>7}{'-':>7}"
    print(f"{r['seed']:5d} {r['kind']:<13}{r['colour']:<8}{r['iou']:7.4f}{r['shape_iou']:7.4f}"
          f"{100 * r['centre_error_relative']:8.2f}{r['confidence']:6.2f}{ex}{r['sil_iou_min']:8.4f}"
          f"{1000 * r['t_refine']:10.0f}  {r['start']}")


# --- confidence ---------------------------------------------------------------------------------

def confidence_seed(group, seed):
    cap, masks = rs.confidence_case(group, seed)
    r = reconstruct_viewset(cap.views, ReconstructOptions(), masks=masks)
    row = rs.accuracy_row(r.parts, cap.scene.solid, 500_000)
    row.update({"group": group, "seed": seed, "kind": cap.doc["suite"]["kind"], "confidence": r.quality["confidence"],
                "features": r.quality["features"], "warnings": r.warnings, "found_parts": int(len(r.parts))})
    return row


def run_confidence(seeds, args):
    from scipy.stats import spearmanr

    print(f"confidence suite, {args.seeds} seeds ({len(seeds)} per group), default options")
    print(f"{'group':<22}{'seed':>5} {'kind':<13}{'IoU':>7}{'conf':>7}{'parts':>6}")
    groups = tuple(args.groups.split(",")) if args.groups else rs.CONFIDENCE_GROUPS + rs.CONFIDENCE_APART
    unknown = set(groups) - set(rs.CONFIDENCE_GROUPS + rs.CONFIDENCE_APART)
    if unknown:
        raise SystemExit(f"--groups: unknown {', '.join(sorted(unknown))} (known: "
                         f"{', '.join(rs.CONFIDENCE_GROUPS + rs.CONFIDENCE_APART)})")
    if args.rows_from:   # the recorded reconstructions, their confidence recomputed with today's constants
        from stages.confidence import confidence_from

        rows = [dict(r, confidence=confidence_from(r["features"])) for r in load_rows(args.rows_from)
                if r["seed"] in seeds]
        for r in rows:
            _print_confidence(r)
    else:
        work = [(g, s) for g in groups for s in seeds]
        rows = list(each(confidence_seed, work, args.jobs, _print_confidence))
    if args.dump:
        write_rows(args.dump, rows, seeds)
    main = [r for r in rows if r["group"] not in rs.CONFIDENCE_APART]
    iou = np.array([r["iou"] for r in main])
    conf = np.array([r["confidence"] for r in main])
    good = iou >= 0.95
    not_one = np.array([r["kind"] in ("L-shape", "two parts") for r in main], bool)
    rho = spearmanr(conf, iou).correlation if len(main) > 1 else float("nan")
    print(f"\n{len(main)} scenes in the confidence suite ({args.seeds} seeds), and {len(rows) - len(main)} "
          f"checked apart (narrow views, thin objects)")
    for g in rs.CONFIDENCE_GROUPS:
        sel = [r for r in main if r["group"] == g]
        if not sel:
            continue
        print(f"  {g:<22} IoU {np.mean([r['iou'] for r in sel]):.3f} (min {min(r['iou'] for r in sel):.3f})  "
              f"confidence {np.mean([r['confidence'] for r in sel]):.2f} (min {min(r['confidence'] for r in sel):.2f}, "
              f"max {max(r['confidence'] for r in sel):.2f})")
    narrow = [r for r in rows if r["group"] == "narrow views"]
    if narrow:
        print(f"  {'narrow views':<22} IoU {np.mean([r['iou'] for r in narrow]):.3f} (min {min(r['iou'] for r in narrow):.3f})  "
              f"confidence max {max(r['confidence'] for r in narrow):.2f}  (not observable: capped at 0.5)")
    thin = [r for r in rows if r["group"] == "thin"]
    if thin:
        ti, tc = np.array([r["iou"] for r in thin]), np.array([r["confidence"] for r in thin])
        share = float(np.mean(ti >= 0.9))
        worst = float(tc[ti < 0.9].max()) if (ti < 0.9).any() else 0.0
        # calibrated: the mean confidence within two standard errors of the share (12 scenes: +-0.25 at 0.75)
        tol = max(0.1, 2.0 * math.sqrt(max(share * (1 - share), 0.05) / len(thin)))
        print(f"  {'thin':<22} IoU {ti.mean():.3f} (min {ti.min():.3f})  confidence mean {tc.mean():.2f} where "
              f"{share:.0%} reach IoU 0.9 -> {'met' if abs(tc.mean() - share) <= tol else 'NOT met'} (within "
              f"{tol:.2f}, two standard errors); "
              f"max {worst:.2f} below IoU 0.9 -> {'met' if worst < 0.8 else 'NOT met'} (< 0.8)")
    if not good.any() or not not_one.any():   # a few groups only: the suite's checks need them all
        if args.fit:
            print_fit(main, f"seeds {args.seeds}")
        return
    print(f"confidence >= 0.7 on every scene with IoU >= 0.95: min {conf[good].min():.2f} over {good.sum()} scenes "
          f"-> {'met' if conf[good].min() >= 0.7 else 'NOT met'}")
    # the L-shapes and two parts, judged as what came back (the union of its parts): answered with one
    # superquadric they are wrong and must say so; answered with several, the several-part confidence speaks
    one = not_one & np.array([r.get("found_parts", 1) == 1 for r in main], bool)
    if one.any():
        print(f"confidence <= 0.3 on the L-shapes and two parts answered with one superquadric: max "
              f"{conf[one].max():.2f} over {one.sum()} -> {'met' if conf[one].max() <= 0.3 else 'NOT met'}")
    print(f"the L-shapes and two parts: {int((not_one & ~one).sum())} of {int(not_one.sum())} answered with several "
          f"parts, union IoU {', '.join(f'{v:.3f}' for v in iou[not_one])}")
    wrong = iou < 0.85
    several = np.array([r.get("found_parts", 1) > 1 for r in main], bool)
    for what, sel in (("", wrong), (" of several parts", wrong & several)):
        print(f"no confident wrong answer{what} (confidence < 0.5 wherever IoU < 0.85): max "
              f"{conf[sel].max(initial=0.0):.2f} over {int(sel.sum())} -> "
              f"{'met' if conf[sel].max(initial=0.0) < 0.5 else 'NOT met'}")
    print(f"Spearman rank correlation with the IoU: {rho:.3f} -> {'met' if rho >= 0.6 else 'NOT met'} (>= 0.6)")
    calib = [(lo, hi) for lo, hi in ((0, 0.3), (0.3, 0.7), (0.7, 0.95), (0.95, 1.01))]
    for lo, hi in calib:
        sel = (conf >= lo) & (conf < hi)
        if sel.any():
            print(f"  confidence in [{lo:.2f}, {min(hi, 1):.2f}): {sel.sum():3d} scenes, share with IoU >= 0.9: "
                  f"{np.mean(iou[sel] >= 0.9):.2f}")
    if args.fit:
        print_fit(main, f"seeds {args.seeds}")


def print_fit(rows, what):
    """Fit the model on ``rows`` and print its coefficients beside the shipped ones."""
    from stages import confidence as cf

    fitted = fit_model(rows)
    shipped = (cf.B0, cf.B_RECALL, cf.B_SECOND, cf.B_CAMERAS, cf.B_TWO)
    print(f"\nfitted on {what} ({len(rows)} rows), ridge {RIDGE}: B0, B_RECALL, B_SECOND, B_CAMERAS, B_TWO = "
          + ", ".join(f"{v:.4f}" for v in fitted))
    print("shipped (stages/confidence.py):                " + ", ".join(f"{v:.4f}" for v in shipped)
          + ("  -> the same" if fitted == shipped else "  -> DIFFERENT"))


def _print_confidence(r):
    print(f"{r['group']:<22}{r['seed']:5d} {r['kind']:<13}{r['iou']:7.3f}{r['confidence']:7.2f}"
          f"{r.get('found_parts', 1):6d}")


# --- the two-view table-top box ------------------------------------------------------------------

def tabletop_seed(seed):
    doc = rs.tabletop_two_views(seed)
    cap = rs.realistic_capture(seed, doc=doc)
    masks, _ = segment_images(cap.images, "auto", cameras=cameras_of(cap.views))
    t0 = time.perf_counter()
    r = reconstruct_viewset(cap.views, ReconstructOptions(support_plane=tuple(doc["support_plane"])), masks=masks)
    dt = time.perf_counter() - t0
    from stages.evaluate import evaluate_params

    ev = evaluate_params(r.parts, cap.scene.solid, 500_000)
    err = np.abs(np.array(ev["parameters"]["size_error_relative"]))
    return {"seed": seed, "iou": ev["iou"], "size_error": err.tolist(), "confidence": r.quality["confidence"],
            "time": dt, "warned": any("weakly constrained" in w or "two views" in w for w in r.warnings)}


def run_tabletop(seeds, args):
    print(f"two views of a 16x6x21 cm box on a table, 0.55 m away, axes 23 deg apart, realistic renders, "
          f"poses off by 0.2 deg / 0.2 %, support plane given; {args.seeds} seeds")
    rows = list(each(tabletop_seed, [(s,) for s in seeds], args.jobs,
                      lambda r: print(f"{r['seed']:5d}  half-extent errors {', '.join(f'{100 * e:.1f}%' for e in r['size_error'])}"
                                      f"  IoU {r['iou']:.3f}  confidence {r['confidence']:.2f}  warned {r['warned']}"
                                      f"  {r['time']:.1f} s")))
    worst = max(max(r["size_error"]) for r in rows)
    print(f"\nworst half-extent error {100 * worst:.1f}% (bound 25%) -> {'met' if worst <= 0.25 else 'NOT met'}; "
          f"median time {np.median([r['time'] for r in rows]):.1f} s")


# --- shared -------------------------------------------------------------------------------------------

def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", choices=("accuracy", "confidence", "tabletop"), default="accuracy")
    ap.add_argument("--seeds", default=None,
                    help="held-out (the default), tuning, fit (confidence: the fit's seeds, the default with --fit), or fresh seeds such as 700-723 or 700,705 (scenes nobody has looked at)")
    ap.add_argument("--limit", type=int, default=None, help="only the first N seeds of the set")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--no-exact", action="store_true", help="accuracy: skip the exact-pose comparison run")
    ap.add_argument("--views", type=int, default=3, help="accuracy: views per scene, spread evenly in azimuth "
                    "(the targets are for three)")
    ap.add_argument("--pose-error", choices=tuple(rs.POSE_ERRORS), default="prior",
                    help="accuracy: how far the cameras are off: as the refinement's prior assumes (0.2 deg / 0.2 %%), "
                    "half or twice that, or heavy-tailed (Student-t, 3 degrees of freedom, median the prior)")
    ap.add_argument("--fit", action="store_true", help="confidence: refit the model on these seeds (default: the "
                    "fit seeds, realistic_suite.CONFIDENCE_FIT_SEEDS, which reproduce the shipped constants)")
    ap.add_argument("--fit-from", metavar="FILE", nargs="?", const=str(FIT_ROWS),
                    help="confidence: refit on the rows of a --dump file (default: bench/confidence_fit_rows.json, "
                    "the rows the shipped constants were fitted on) without reconstructing anything")
    ap.add_argument("--groups", metavar="G1,G2", help="confidence: only these groups (e.g. thin)")
    ap.add_argument("--rows-from", metavar="FILE", help="confidence: take the reconstructions' features and IoUs "
                    "from a --dump file instead of reconstructing (the confidences recomputed with the shipped constants)")
    ap.add_argument("--dump", metavar="FILE", help="confidence: write every row (with the confidence's features) as JSON")
    args = ap.parse_args()
    if args.fit_from:
        print_fit(read_rows(args.fit_from), args.fit_from)
        return
    if args.seeds is None:   # the fit reproduces the shipped constants on its own seeds; figures are held-out
        args.seeds = "fit" if args.fit and args.suite == "confidence" else "held-out"
    if args.seeds in SEEDS[args.suite]:
        seeds = list(SEEDS[args.suite][args.seeds])
    else:
        try:
            seeds = parse_seeds(args.seeds)
        except ValueError:
            ap.error(f"--seeds: expected held-out, tuning or a list such as 700-723, not {args.seeds!r}")
    seeds = seeds[: args.limit]
    {"accuracy": run_accuracy, "confidence": run_confidence, "tabletop": run_tabletop}[args.suite](seeds, args)


if __name__ == "__main__":
    main()
