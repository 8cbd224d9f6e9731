"""``vservo bench lens``: what undistorting a frame's keypoints costs, per lens model and
number of points, against OpenCV's own ``undistortPoints`` with its default five iterations
(the reference, measured in the same run: faster, and wrong by up to a tenth of a pixel in a
wide-angle lens's corners), with the worst error of each (distorting the result back)."""

from __future__ import annotations

import argparse
from typing import Any

import cv2
import numpy as np

from vservo.deploy.bench.common import machine_info, median_ms
from vservo.deploy.output import write_json
from vservo.shared.geometry.lens import Lens

K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
LENSES = {
    "mild webcam (plumb_bob k1 −0.08)": ("plumb_bob", [-0.08, 0.0, 0.0, 0.0, 0.0]),
    "wide angle (plumb_bob k1 −0.25)": ("plumb_bob", [-0.25, 0.06, 0.001, -0.0015, 0.0]),
    "rational_polynomial": ("rational_polynomial", [-0.3, 0.1, 0.001, 0.001, 0.0, 0.05, 0.0, 0.01]),
    "fisheye (equidistant)": ("equidistant", [0.05, -0.01, 0.002, -0.0005]),
}
POINTS = (500, 1000, 2000)


def _time_ms(fn: Any, repeats: int) -> float:
    fn()  # warm: OpenCV's first call allocates
    return median_ms(fn, repeats)


def _reference(lens: Lens, uv: np.ndarray) -> np.ndarray:
    """OpenCV's points undistorted with its defaults (5 iterations; fisheye: its own)."""
    src = uv.reshape(-1, 1, 2)
    if lens.fisheye:
        out = cv2.fisheye.undistortPoints(src, lens.K, lens.coefficients, None, lens.K)
    else:
        out = cv2.undistortPoints(src, lens.K, lens.coefficients, None, None, lens.K)
    return out.reshape(-1, 2)


def bench_lens(repeats: int, seed: int) -> list[dict[str, Any]]:
    rows = []
    rng = np.random.default_rng(seed)
    for name, (model, d) in LENSES.items():
        lens = Lens(K, 640, 480, model, np.array(d))  # type: ignore[arg-type]
        for n in POINTS:
            uv = rng.uniform([0.0, 0.0], [639.0, 479.0], (n, 2))
            ours = lens.undistort(uv)
            ref = _reference(lens, uv)
            rows.append(
                {
                    "lens": name,
                    "points": n,
                    "ms": _time_ms(lambda uv=uv, lens=lens: lens.undistort(uv), repeats),
                    "reference_ms": _time_ms(
                        lambda uv=uv, lens=lens: _reference(lens, uv), repeats
                    ),
                    "error_px": float(np.nanmax(np.abs(lens.distort(ours) - uv))),
                    "reference_error_px": float(np.max(np.abs(lens.distort(ref) - uv))),
                    "refused": int(np.isnan(ours).any(axis=1).sum()),
                }
            )
    return rows


def cmd_lens(args: argparse.Namespace) -> int:
    rows = bench_lens(args.repeats, args.seed)
    print(
        f"{'lens':<34} {'points':>6} {'ms':>7} {'ref ms':>7} {'ratio':>6} "
        f"{'max err px':>11} {'ref err px':>11}"
    )
    for r in rows:
        print(
            f"{r['lens']:<34} {r['points']:>6} {r['ms']:>7.3f} {r['reference_ms']:>7.3f} "
            f"{r['ms'] / r['reference_ms']:>6.2f} {r['error_px']:>11.1e} "
            f"{r['reference_error_px']:>11.1e}"
        )
    write_json(args.json, {"machine": machine_info(), "rows": rows})
    return 0


def add_parser(bsub: Any) -> None:
    p = bsub.add_parser("lens", help="undistorting keypoints: time and error per lens model")
    p.add_argument("--repeats", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)
    p.set_defaults(func=cmd_lens)
