"""``vservo bench robust``: every homography estimator on the same seeded synthetic scenes
(inlier ratio, ordering quality, N): success, time, hypotheses, inlier precision and recall."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from vservo.deploy.bench.common import machine_info
from vservo.deploy.bench.evaluation import (
    HARD_CASES,
    ORDERS,
    corner_error,
    hard_scene,
    homography_scene,
)
from vservo.deploy.output import write_json
from vservo.shared.vision import robust

ROBUST_RATIOS = (0.9, 0.5, 0.3, 0.15)
ROBUST_SIZES = (500, 50)
SUCCESS_CORNER_PX = 2.0  # a synthetic scene is solved when the corners are this close


def _stat(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def bench_robust(
    trials: int, seed: int, methods: tuple[str, ...], sizes: tuple[int, ...]
) -> list[dict[str, Any]]:
    """One row per (N, order, w, method); every method sees the same scenes."""
    rows = []
    for n in sizes:
        for oi, order in enumerate(ORDERS):
            for wi, w in enumerate(ROBUST_RATIOS):
                scenes = [
                    homography_scene(n, w, np.random.default_rng([seed, n, oi, wi, t]), order=order)
                    for t in range(trials)
                ]
                for method in methods:
                    ok, times, hyps, prec, rec = 0, [], [], [], []
                    for t, sc in enumerate(scenes):
                        r = robust.estimate_homography(
                            sc.src,
                            sc.dst,
                            method=method,
                            threshold_px=3.0,
                            confidence=0.995,
                            max_iterations=10000,
                            rng=t,
                        )
                        ok += corner_error(r.H, sc.H) < SUCCESS_CORNER_PX
                        times.append(r.time_s * 1e3)
                        if r.iterations is not None:
                            hyps.append(r.iterations)
                        kept = r.inliers
                        prec.append(float(sc.inlier[kept].mean()) if kept.any() else 0.0)
                        rec.append(float(kept[sc.inlier].mean()) if sc.inlier.any() else 0.0)
                    rows.append(
                        {
                            "n": n,
                            "order": order,
                            "inlier_ratio": w,
                            "method": method,
                            "success": ok / trials,
                            "ms_median": _stat(times, 50),
                            "ms_p90": _stat(times, 90),
                            "hypotheses_median": _stat(hyps, 50),
                            "precision": float(np.mean(prec)),
                            "recall": float(np.mean(rec)),
                        }
                    )
                print(f"  N={n} {order:<11} w={w:<5} done", flush=True)
    return rows


def bench_hard(trials: int, seed: int, methods: tuple[str, ...]) -> list[dict[str, Any]]:
    """One row per (hard case, method), every method on the same scenes: success within
    ``SUCCESS_CORNER_PX`` and within 5 px, median corner error and time."""
    rows = []
    for ci, case in enumerate(HARD_CASES):
        scenes = [hard_scene(case, np.random.default_rng([seed, 99, ci, t])) for t in range(trials)]
        for method in methods:
            errors, times = [], []
            for t, sc in enumerate(scenes):
                r = robust.estimate_homography(
                    sc.src,
                    sc.dst,
                    method=method,
                    threshold_px=3.0,
                    confidence=0.995,
                    max_iterations=10000,
                    rng=t,
                )
                errors.append(corner_error(r.H, sc.H))
                times.append(r.time_s * 1e3)
            rows.append(
                {
                    "case": case,
                    "method": method,
                    "success": float(np.mean(np.array(errors) < SUCCESS_CORNER_PX)),
                    "success_5px": float(np.mean(np.array(errors) < 5.0)),
                    "corner_px_median": float(np.median(errors)),
                    "ms_median": _stat(times, 50),
                }
            )
        print(f"  hard: {case} done", flush=True)
    return rows


def _robust_targets(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The targets on N = 500, sorted: success ≥ USAC_PROSAC's, median time ≤ 2× its,
    hypotheses ≤ 1/10 of own RANSAC's at w ≤ 0.3."""
    cell = {(r["n"], r["order"], r["inlier_ratio"], r["method"]): r for r in rows}
    out = []
    for w in ROBUST_RATIOS:
        own = cell.get((500, "sorted", w, "prosac"))
        cv = cell.get((500, "sorted", w, "opencv-prosac"))
        ran = cell.get((500, "sorted", w, "ransac"))
        if not (own and cv and ran):
            continue
        hyp_ratio = (
            own["hypotheses_median"] / ran["hypotheses_median"]
            if own["hypotheses_median"] is not None and ran["hypotheses_median"]
            else None
        )
        out.append(
            {
                "inlier_ratio": w,
                "success_own": own["success"],
                "success_opencv": cv["success"],
                "time_ratio": own["ms_median"] / cv["ms_median"],
                "hypotheses_ratio_vs_ransac": hyp_ratio,
                "met": own["success"] >= cv["success"]
                and own["ms_median"] <= 2 * cv["ms_median"]
                and (w > 0.3 or (hyp_ratio is not None and hyp_ratio <= 0.1)),
            }
        )
    return {"per_ratio": out, "all_met": bool(out) and all(o["met"] for o in out)}


def cmd_robust(args: argparse.Namespace) -> int:
    cv2.setNumThreads(1)
    methods = tuple(args.methods or robust.METHODS)
    unknown = sorted(set(methods) - set(robust.METHODS))
    if unknown:
        raise SystemExit(f"unknown method(s) {unknown} (available: {', '.join(robust.METHODS)})")
    robust.warm_up()
    print(f"{args.trials} scenes per cell, methods: {', '.join(methods)}", flush=True)
    rows = bench_robust(args.trials, args.seed, methods, tuple(args.sizes))
    print(f"\nsuccess % (corners within {SUCCESS_CORNER_PX:g} px) / median ms / median hypotheses")
    print(f"{'N':>4} {'order':<12}{'w':>5}" + "".join(f"{m:>22}" for m in methods))
    cells = {(r["n"], r["order"], r["inlier_ratio"], r["method"]): r for r in rows}
    for n in args.sizes:
        for order in ORDERS:
            for w in ROBUST_RATIOS:
                line = f"{n:>4} {order:<12}{w:>5}"
                for m in methods:
                    r = cells[(n, order, w, m)]
                    hyp = "-" if r["hypotheses_median"] is None else f"{r['hypotheses_median']:.0f}"
                    line += f"{100 * r['success']:>8.0f} {r['ms_median']:>7.2f} {hyp:>5}"
                print(line)
    hard = bench_hard(args.trials, args.seed, methods)
    print(f"\nhard family: success % within {SUCCESS_CORNER_PX:g} px / within 5 px / median ms")
    print(f"{'case':<18}" + "".join(f"{m:>22}" for m in methods))
    hcell = {(r["case"], r["method"]): r for r in hard}
    for case in HARD_CASES:
        line = f"{case:<18}"
        for m in methods:
            r = hcell[(case, m)]
            line += (
                f"{100 * r['success']:>8.0f} {100 * r['success_5px']:>5.0f} {r['ms_median']:>7.2f}"
            )
        print(line)
    targets = _robust_targets(rows)
    if targets["per_ratio"]:
        print("\ntargets (N = 500, sorted): own prosac vs opencv-prosac, hypotheses vs own ransac")
        for t in targets["per_ratio"]:
            hr = t["hypotheses_ratio_vs_ransac"]
            print(
                f"  w={t['inlier_ratio']:<5} success {100 * t['success_own']:.0f} % vs "
                f"{100 * t['success_opencv']:.0f} %, time ×{t['time_ratio']:.2f}, "
                f"hypotheses ×{'-' if hr is None else f'{hr:.3f}'}  "
                f"{'met' if t['met'] else 'NOT met'}"
            )
    out = {
        "benchmark": "robust",
        "machine": machine_info(),
        "trials": args.trials,
        "seed": args.seed,
        "threshold_px": 3.0,
        "confidence": 0.995,
        "max_iterations": 10000,
        "success_corner_px": SUCCESS_CORNER_PX,
        "rows": rows,
        "hard": hard,
        "targets": targets,
    }
    write_json(args.json, out)
    return 0


def add_parser(bsub: Any) -> None:
    r = bsub.add_parser("robust", help="homography estimators on seeded synthetic scenes")
    r.add_argument("--trials", type=int, default=100, help="scenes per (N, order, w) cell")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--methods", nargs="+", default=None, metavar="NAME")
    r.add_argument("--sizes", nargs="+", type=int, default=list(ROBUST_SIZES), metavar="N")
    r.add_argument("--json", default=None)
    r.set_defaults(func=cmd_robust)
