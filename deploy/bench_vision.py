"""Vision benchmarks, one process, one thread, measures from ``shared.vision.evaluation``:

- ``features``: our SURF against OpenCV's detectors on real photographs under known
  homographies (and on Oxford-style sequences with ``--data``), 1000 strongest points each;
- ``robust``: every homography estimator on the same seeded synthetic scenes (inlier ratio,
  ordering quality, N): success, time, hypotheses, inlier precision and recall;
- ``matching``: the paper's Figure 6 — SIFT/SURF × RANSAC/PROSAC on real photographs under
  viewpoint, scale, illumination and rotation changes.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from deploy.bench import machine, write_json
from shared.vision import robust, surf
from shared.vision.evaluation import (
    ORDERS,
    PairScore,
    corner_error,
    homography_scene,
    score_pair,
    synthetic_warps,
)
from shared.vision.matching import match

N_FEATURES = 1000
PHOTO_SIZE = (640, 480)  # (width, height) the photos are resized to
PHOTOS = ("astronaut", "camera", "coffee", "chelsea", "rocket")
# Low enough that every photo offers more than N_FEATURES candidates: the cap decides.
SURF_THRESHOLD = 2e-5

Extract = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def _surf(upright: bool) -> Extract:
    params = surf.SurfParams(threshold=SURF_THRESHOLD, max_features=N_FEATURES, upright=upright)

    def run(gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        f = surf.detect_and_describe(gray, params)
        return f.xy, f.descriptors

    return run


def _opencv(create: Callable[[], Any], keep_strongest: bool = False) -> Extract:
    impl = create()

    def run(gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if keep_strongest:  # no nfeatures parameter: detect all, describe the strongest
            kps = impl.detect(gray, None)
            kps = sorted(kps, key=lambda k: -k.response)[:N_FEATURES]
            kps, desc = impl.compute(gray, kps)
        else:
            kps, desc = impl.detectAndCompute(gray, None)
        xy = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
        if desc is None:
            desc = np.zeros((0, 64), np.float32)
        return xy, desc

    return run


def detectors() -> dict[str, Extract]:
    """The detectors compared, by name; AKAZE only when the installed OpenCV has it."""
    out: dict[str, Extract] = {
        "surf": _surf(upright=False),
        "surf-upright": _surf(upright=True),
        "sift": _opencv(lambda: cv2.SIFT.create(nfeatures=N_FEATURES)),
        "orb": _opencv(lambda: cv2.ORB.create(nfeatures=N_FEATURES)),
    }
    if hasattr(cv2, "AKAZE"):
        out["akaze"] = _opencv(cv2.AKAZE.create, keep_strongest=True)
    return out


@dataclass(frozen=True)
class Pair:
    """Image A, the true homography H (3, 3, A → B pixels) and image B."""

    source: str
    family: str
    name: str
    a: np.ndarray
    H: np.ndarray
    b: np.ndarray


def photo_pairs(seed: int, names: tuple[str, ...] = PHOTOS) -> list[Pair]:
    """scikit-image's photographs ``names`` at 640×480 under ``synthetic_warps``."""
    try:
        import skimage.data
    except ImportError as exc:  # an optional dependency of the benchmark
        raise SystemExit(
            "bench features needs scikit-image for its photographs: "
            "pip install 'vservo[test]' (make setup does), or pass --data DIR"
        ) from exc
    pairs = []
    for name in names:
        img = getattr(skimage.data, name)()
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        img = cv2.resize(img, PHOTO_SIZE, interpolation=cv2.INTER_AREA)
        for w in synthetic_warps(img, seed=seed):
            pairs.append(Pair(name, w.family, w.name, img, w.H, w.image))
    return pairs


def _read_gray(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise SystemExit(f"cannot read image {path}")
    return img


def oxford_pairs(root: Path) -> list[Pair]:
    """Folders under ``root`` holding ``img1.*`` … ``img6.*`` and ``H1to2p`` … ``H1to6p``
    (the Oxford affine-covariant layout): pairs 1–k of each."""
    if not root.is_dir():
        raise SystemExit(f"--data {root}: not a directory")
    pairs = []
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        first = sorted(folder.glob("img1.*"))
        if not first:
            continue
        a = _read_gray(first[0])
        for k in range(2, 7):
            img = sorted(folder.glob(f"img{k}.*"))
            hfile = folder / f"H1to{k}p"
            if not img or not hfile.exists():
                continue
            try:
                H = np.loadtxt(hfile).reshape(3, 3)
            except ValueError as exc:
                raise SystemExit(f"{hfile}: not a 3×3 matrix ({exc})") from exc
            pairs.append(Pair(folder.name, folder.name, f"1–{k}", a, H, _read_gray(img[0])))
    if not pairs:
        raise SystemExit(f"--data {root}: no folders with img1.* and H1toKp files")
    return pairs


def _time_ms(extract: Extract, image: np.ndarray, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        extract(image)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) * 1e3


def evaluate(pairs: list[Pair], names: list[str], repeats: int) -> dict[str, Any]:
    """Score every detector on every pair; time each on every distinct source image."""
    dets = detectors()
    results: dict[str, Any] = {}
    for name in names:
        extract = dets[name]
        cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        rows = []
        for p in pairs:
            if id(p.a) not in cache:
                cache[id(p.a)] = extract(p.a)
            xa, da = cache[id(p.a)]
            xb, db = extract(p.b)
            s = score_pair(xa, da, xb, db, p.H, p.a.shape, p.b.shape)
            rows.append({"source": p.source, "family": p.family, "case": p.name, **_row(s)})
        sources = {id(p.a): p.a for p in pairs}
        ms = [_time_ms(extract, img, repeats) for img in sources.values()]
        results[name] = {
            "pairs": rows,
            "ms_per_image": float(np.median(ms)),
            "points_per_image": float(np.mean([len(cache[k][0]) for k in sources])),
        }
    return results


def _row(s: PairScore) -> dict[str, Any]:
    return {
        "n_common": s.n_common,
        "repeatability": s.repeatability,
        "matching_score": s.matching_score,
        "precision": s.precision,
        "matches": s.matches,
        "correct": s.correct,
        "corner_error_px": s.corner_error_px if np.isfinite(s.corner_error_px) else None,
        "homography_ok": s.homography_ok,
    }


def summarise(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Means over pairs (precision pooled over all matches)."""
    matches = sum(r["matches"] for r in rows)
    return {
        "repeatability": float(np.mean([r["repeatability"] for r in rows])),
        "matching_score": float(np.mean([r["matching_score"] for r in rows])),
        "precision": sum(r["correct"] for r in rows) / matches if matches else 0.0,
        "correct": float(np.mean([r["correct"] for r in rows])),
        "homography_ok": sum(r["homography_ok"] for r in rows),
        "pairs": len(rows),
    }


def _print_tables(title: str, results: dict[str, Any]) -> None:
    ref = results.get("sift", {}).get("ms_per_image")
    print(f"\n{title}")
    print(
        f"{'detector':<14}{'points':>7}{'repeat.':>9}{'m.score':>9}{'precis.':>9}"
        f"{'correct':>9}{'H ok':>9}{'ms/img':>9}{'× sift':>8}"
    )
    for name, r in results.items():
        s = summarise(r["pairs"])
        ratio = r["ms_per_image"] / ref if ref else float("nan")
        print(
            f"{name:<14}{r['points_per_image']:>7.0f}{s['repeatability']:>9.3f}"
            f"{s['matching_score']:>9.3f}{s['precision']:>9.3f}{s['correct']:>9.1f}"
            f"{str(s['homography_ok']) + '/' + str(s['pairs']):>9}"
            f"{r['ms_per_image']:>9.1f}{ratio:>8.2f}"
        )
    families = sorted({row["family"] for r in results.values() for row in r["pairs"]})
    print("\nmatching score by family")
    print(f"{'detector':<14}" + "".join(f"{f[:12]:>13}" for f in families))
    for name, r in results.items():
        cells = []
        for f in families:
            rows = [row for row in r["pairs"] if row["family"] == f]
            cells.append(f"{summarise(rows)['matching_score']:>13.3f}")
        print(f"{name:<14}" + "".join(cells))


def cmd_features(args: argparse.Namespace) -> int:
    cv2.setNumThreads(1)  # one thread for every detector, as the comparison requires
    names = list(detectors())
    if args.detectors:
        unknown = sorted(set(args.detectors) - set(names))
        if unknown:
            raise SystemExit(f"unknown detector(s) {unknown} (available: {', '.join(names)})")
        names = args.detectors
    warm = surf.warm_up()
    print(f"SURF kernels ready in {warm:.2f} s; detectors: {', '.join(names)}", flush=True)
    unknown = sorted(set(args.photos) - set(PHOTOS))
    if unknown:
        raise SystemExit(f"unknown photo(s) {unknown} (available: {', '.join(PHOTOS)})")
    sets = {"photos": photo_pairs(args.seed, tuple(args.photos))}
    if args.data:
        sets["data"] = oxford_pairs(Path(args.data))
    out: dict[str, Any] = {
        "benchmark": "features",
        "machine": machine(),
        "n_features": N_FEATURES,
        "seed": args.seed,
        "sets": {},
    }
    for label, pairs in sets.items():
        print(f"{label}: {len(pairs)} pairs …", flush=True)
        results = evaluate(pairs, names, args.repeats)
        _print_tables(f"{label} ({len(pairs)} pairs)", results)
        out["sets"][label] = {
            name: {**{k: v for k, v in r.items() if k != "pairs"}, **summarise(r["pairs"])}
            | {"pairs": r["pairs"]}
            for name, r in results.items()
        }
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
        print(f"\nwrote {args.json}")
    return 0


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


def _robust_targets(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The issue's targets on N = 500, sorted: success ≥ USAC_PROSAC's, median time ≤ 2× its,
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
        "machine": machine(),
        "trials": args.trials,
        "seed": args.seed,
        "threshold_px": 3.0,
        "confidence": 0.995,
        "max_iterations": 10000,
        "success_corner_px": SUCCESS_CORNER_PX,
        "rows": rows,
        "targets": targets,
    }
    write_json(args.json, out)
    return 0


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
            truth = np.linalg.norm(_through(p.H, src) - dst, axis=1) < 3.0 if len(m) else None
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


def _through(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    p = np.column_stack([xy, np.ones(len(xy))]) @ np.asarray(H, np.float64).T
    return p[:, :2] / p[:, 2:3]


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
        "machine": machine(),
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


def add_parsers(bsub: Any) -> None:
    p = bsub.add_parser("features", help="SURF vs OpenCV detectors under known homographies")
    p.add_argument("--data", default=None, help="folder of Oxford-style sequences")
    p.add_argument("--json", default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=5, help="timing repeats per image")
    p.add_argument("--detectors", nargs="+", default=None, metavar="NAME")
    p.add_argument("--photos", nargs="+", default=list(PHOTOS), metavar="NAME")
    p.set_defaults(func=cmd_features)

    r = bsub.add_parser("robust", help="homography estimators on seeded synthetic scenes")
    r.add_argument("--trials", type=int, default=100, help="scenes per (N, order, w) cell")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--methods", nargs="+", default=None, metavar="NAME")
    r.add_argument("--sizes", nargs="+", type=int, default=list(ROBUST_SIZES), metavar="N")
    r.add_argument("--json", default=None)
    r.set_defaults(func=cmd_robust)

    m = bsub.add_parser("matching", help="the paper's Figure 6: SIFT/SURF × RANSAC/PROSAC")
    m.add_argument("--data", default=None, help="folder of Oxford-style sequences")
    m.add_argument("--photos", nargs="+", default=list(PHOTOS), metavar="NAME")
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--json", default=None)
    m.set_defaults(func=cmd_matching)
