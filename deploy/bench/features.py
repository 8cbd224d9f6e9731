"""``vservo bench features``: our SURF against OpenCV's detectors on real photographs under
known homographies (and on Oxford-style sequences with ``--data``), 1000 strongest points each,
one thread: repeatability, matching score, precision, homographies recovered, time."""

from __future__ import annotations

import argparse
from functools import partial
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vservo.deploy.bench.common import machine_info, median_ms
from vservo.deploy.bench.evaluation import CORNER_ERROR_PX, PairScore, score_pair
from vservo.deploy.bench.photos import (
    N_FEATURES,
    PHOTOS,
    Pair,
    detectors,
    oxford_pairs,
    photo_pairs,
)
from vservo.deploy.output import write_json
from vservo.shared.vision import surf

# Homographies from every detector's matches: OpenCV's USAC_PROSAC (the reference, which
# decides "H ok") and ours, on the same matches.
ESTIMATORS = ("opencv-prosac", "prosac")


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
            s = score_pair(xa, da, xb, db, p.H, p.a.shape, p.b.shape, estimators=ESTIMATORS)
            rows.append({"source": p.source, "family": p.family, "case": p.name, **_row(s)})
        sources = {id(p.a): p.a for p in pairs}
        ms = [median_ms(partial(extract, img), repeats) for img in sources.values()]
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
        "estimators": {
            name: {
                "corner_error_px": e if np.isfinite(e) else None,
                "homography_ok": bool(e < CORNER_ERROR_PX),
                "ms": ms,
            }
            for name, (e, ms) in s.estimators.items()
        },
    }


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Means over pairs (precision pooled over all matches)."""
    matches = sum(r["matches"] for r in rows)
    estimators = {
        name: {
            "homography_ok": sum(
                r["estimators"].get(name, {}).get("homography_ok", False) for r in rows
            ),
            "ms_median": float(
                np.median(
                    [r["estimators"][name]["ms"] for r in rows if name in r["estimators"]]
                    or [np.nan]
                )
            ),
        }
        for name in ESTIMATORS
    }
    return {
        "estimators": estimators,
        "repeatability": float(np.mean([r["repeatability"] for r in rows])),
        "matching_score": float(np.mean([r["matching_score"] for r in rows])),
        "precision": sum(r["correct"] for r in rows) / matches if matches else 0.0,
        "correct": float(np.mean([r["correct"] for r in rows])),
        "homography_ok": sum(r["homography_ok"] for r in rows),
        "pairs": len(rows),
    }


def _print_tables(title: str, summaries: dict[str, Any]) -> None:
    """The tables of one set of pairs from each detector's ``summarise`` of all its pairs
    (with ``points_per_image``, ``ms_per_image`` and ``families``, ``by_family``'s)."""
    ref = summaries.get("sift", {}).get("ms_per_image")
    print(f"\n{title}")
    print(
        f"{'detector':<14}{'points':>7}{'repeat.':>9}{'m.score':>9}{'precis.':>9}"
        f"{'correct':>9}{'H ok':>9}{'ms/img':>9}{'× sift':>8}"
    )
    for name, s in summaries.items():
        ratio = s["ms_per_image"] / ref if ref else float("nan")
        print(
            f"{name:<14}{s['points_per_image']:>7.0f}{s['repeatability']:>9.3f}"
            f"{s['matching_score']:>9.3f}{s['precision']:>9.3f}{s['correct']:>9.1f}"
            f"{str(s['homography_ok']) + '/' + str(s['pairs']):>9}"
            f"{s['ms_per_image']:>9.1f}{ratio:>8.2f}"
        )
    print(f"\nhomographies within {CORNER_ERROR_PX:g} px, by estimator on the same matches")
    print(f"{'detector':<14}" + "".join(f"{e:>16}{'ms':>7}" for e in ESTIMATORS))
    for name, s in summaries.items():
        est = s["estimators"]
        print(
            f"{name:<14}"
            + "".join(
                f"{str(est[e]['homography_ok']) + '/' + str(s['pairs']):>16}"
                f"{est[e]['ms_median']:>7.2f}"
                for e in ESTIMATORS
            )
        )
    families = sorted({f for s in summaries.values() for f in s["families"]})
    for measure in ("repeatability", "matching_score", "homography_ok"):
        print(f"\n{measure.replace('_', ' ')} by family")
        print(f"{'detector':<14}" + "".join(f"{f[:12]:>13}" for f in families))
        for name, s in summaries.items():
            fams = s["families"]
            cells = [
                f"{fams[f]['homography_ok']}/{fams[f]['pairs']}"
                if measure == "homography_ok"
                else f"{fams[f][measure]:.3f}"
                for f in families
            ]
            print(f"{name:<14}" + "".join(f"{c:>13}" for c in cells))


def by_family(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """``summarise`` per kind of change, so that a regression in one family shows."""
    return {
        f: summarise([r for r in rows if r["family"] == f])
        for f in sorted({r["family"] for r in rows})
    }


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
        "machine": machine_info(),
        "n_features": N_FEATURES,
        "seed": args.seed,
        "sets": {},
    }
    for label, pairs in sets.items():
        print(f"{label}: {len(pairs)} pairs …", flush=True)
        results = evaluate(pairs, names, args.repeats)
        summaries = {
            name: {**{k: v for k, v in r.items() if k != "pairs"}, **summarise(r["pairs"])}
            | {"families": by_family(r["pairs"])}
            for name, r in results.items()
        }
        _print_tables(f"{label} ({len(pairs)} pairs)", summaries)
        out["sets"][label] = {
            name: summaries[name] | {"pairs": r["pairs"]} for name, r in results.items()
        }
    write_json(args.json, out)
    return 0


def add_parser(bsub: Any) -> None:
    p = bsub.add_parser("features", help="SURF vs OpenCV detectors under known homographies")
    p.add_argument("--data", default=None, help="folder of Oxford-style sequences")
    p.add_argument("--json", default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=5, help="timing repeats per image")
    p.add_argument("--detectors", nargs="+", default=None, metavar="NAME")
    p.add_argument("--photos", nargs="+", default=list(PHOTOS), metavar="NAME")
    p.set_defaults(func=cmd_features)
