"""``vservo bench matching``: the paper's Figure 6 — SIFT/SURF × RANSAC/PROSAC on real
photographs under viewpoint, scale, illumination and rotation changes."""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vservo.deploy.bench.common import machine_info
from vservo.deploy.bench.evaluation import corner_error
from vservo.deploy.bench.photos import (
    N_FEATURES,
    PHOTOS,
    SURF_THRESHOLD,
    Pair,
    _opencv,
    oxford_pairs,
    photo_pairs,
)
from vservo.deploy.output import write_json
from vservo.shared.geometry.homography import transfer
from vservo.shared.vision import robust, surf
from vservo.shared.vision.matching import match

MATCHING_FAMILIES = {
    "perspective": "viewpoint",
    "scale": "scale",
    "illumination": "illumination",
    "rotation": "rotation",
}
# The paper's Figure 6, as its text reports it (matching efficiency, %).
PAPER_FIGURE_6 = {
    ("surf", "prosac", "scale"): 84,
    ("surf", "prosac", "illumination"): 97,
    ("sift", "ransac", "rotation"): 86,
    ("sift", "prosac", "rotation"): 86,
    ("sift", "ransac", "scale"): 93,
    ("sift", "prosac", "scale"): 93,
}


def bench_matching(pairs: list[Pair], seed: int) -> list[dict[str, Any]]:
    """Per (detector, estimator, family): H success, inlier precision and recall, times."""
    sift = _opencv(lambda: cv2.SIFT.create(nfeatures=N_FEATURES))
    extract: dict[str, Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, Any]]] = {
        "sift": lambda gray: (*sift(gray), None),
        "surf": _surf_with_laplacian(),
    }
    rows: list[dict[str, Any]] = []
    for det, fn in extract.items():
        feats = {}
        for p in pairs:
            if id(p.a) not in feats:
                feats[id(p.a)] = fn(p.a)
        per: dict[tuple[str, str], dict[str, list[float]]] = {}
        for k, p in enumerate(pairs):
            fa = feats[id(p.a)]
            t0 = time.perf_counter()
            fb = fn(p.b)
            m = match(fa[1], fb[1], ratio=0.8, laplacian_a=fa[2], laplacian_b=fb[2])
            t_match = time.perf_counter() - t0
            src = fa[0][m.idx_a].astype(np.float64)
            dst = fb[0][m.idx_b].astype(np.float64)
            truth = np.linalg.norm(transfer(p.H, src) - dst, axis=1) < 3.0 if len(m) else None
            for est in ("ransac", "prosac"):
                r = robust.estimate_homography(
                    src, dst, method=est, threshold_px=3.0, confidence=0.99, rng=seed + k
                )
                d = per.setdefault(
                    (est, p.family),
                    {"ok": [], "prec": [], "rec": [], "eff": [], "ms": [], "ms_all": [], "hyp": []},
                )
                d["ok"].append(corner_error(r.H, p.H, p.a.shape[1], p.a.shape[0]) < 5.0)
                if truth is not None and r.inliers.any():
                    d["prec"].append(float(truth[r.inliers].mean()))
                    d["rec"].append(float(r.inliers[truth].mean()) if truth.any() else 0.0)
                    d["eff"].append(float((truth & r.inliers).sum() / len(m)))
                else:
                    d["prec"].append(0.0)
                    d["rec"].append(0.0)
                    d["eff"].append(0.0)
                d["ms"].append(r.time_s * 1e3)
                d["ms_all"].append((t_match + r.time_s) * 1e3)
                d["hyp"].append(float(r.iterations or 0))
        for (est, family), d in per.items():
            if family not in MATCHING_FAMILIES:
                continue
            label = MATCHING_FAMILIES[family]
            rows.append(
                {
                    "detector": det,
                    "estimator": est,
                    "change": label,
                    "pairs": len(d["ok"]),
                    "homography_success": float(np.mean(d["ok"])),
                    "inlier_precision": float(np.mean(d["prec"])),
                    "inlier_recall": float(np.mean(d["rec"])),
                    "efficiency": float(np.mean(d["eff"])),
                    "estimate_ms_median": float(np.median(d["ms"])),
                    "total_ms_median": float(np.median(d["ms_all"])),
                    "hypotheses_median": float(np.median(d["hyp"])),
                    "paper_percent": PAPER_FIGURE_6.get((det, est, label)),
                }
            )
    return rows


def _surf_with_laplacian() -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, Any]]:
    params = surf.SurfParams(threshold=SURF_THRESHOLD, max_features=N_FEATURES)

    def run(gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, Any]:
        f = surf.detect_and_describe(gray, params)
        return f.xy, f.descriptors, f.laplacian

    return run


def cmd_matching(args: argparse.Namespace) -> int:
    cv2.setNumThreads(1)
    surf.warm_up()
    robust.warm_up()
    sets = {
        "photos": [
            p for p in photo_pairs(args.seed, tuple(args.photos)) if p.family in MATCHING_FAMILIES
        ]
    }
    if args.data:
        sets["data"] = oxford_pairs(Path(args.data))
    out: dict[str, Any] = {
        "benchmark": "matching",
        "machine": machine_info(),
        "seed": args.seed,
        "sets": {},
    }
    for label, pairs in sets.items():
        print(f"{label}: {len(pairs)} pairs …", flush=True)
        rows = bench_matching(pairs, args.seed)
        out["sets"][label] = rows
        print(
            f"\n{label}: homography recovered (mean corner error < 5 px) / matching efficiency"
            " (correct inliers kept per putative match)"
        )
        changes = sorted({r["change"] for r in rows})
        print(f"{'method':<14}" + "".join(f"{c:>20}" for c in changes) + f"{'estimate ms':>13}")
        for det in ("sift", "surf"):
            for est in ("ransac", "prosac"):
                sel = [r for r in rows if r["detector"] == det and r["estimator"] == est]
                by = {r["change"]: r for r in sel}
                line = f"{det + '+' + est:<14}"
                for c in changes:
                    r = by.get(c)
                    paper = (
                        ""
                        if r is None or r["paper_percent"] is None
                        else f" [{r['paper_percent']}]"
                    )
                    if r is None:
                        line += f"{'':>20}"
                    else:
                        ok, eff = 100 * r["homography_success"], 100 * r["efficiency"]
                        line += f"{ok:>7.0f}% {eff:>5.1f}%{paper:>5}"
                ms = np.median([r["estimate_ms_median"] for r in sel]) if sel else float("nan")
                print(line + f"{ms:>13.2f}")
        print("[n]: the paper's Figure 6 figure for that cell, %")
    write_json(args.json, out)
    return 0


def add_parser(bsub: Any) -> None:
    m = bsub.add_parser("matching", help="the paper's Figure 6: SIFT/SURF × RANSAC/PROSAC")
    m.add_argument("--data", default=None, help="folder of Oxford-style sequences")
    m.add_argument("--photos", nargs="+", default=list(PHOTOS), metavar="NAME")
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--json", default=None)
    m.set_defaults(func=cmd_matching)
