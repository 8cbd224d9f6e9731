"""What the vision benches measure on: scikit-image's photographs (and Oxford-style
sequences) under known homographies, and the detectors compared on them."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vservo.deploy.bench.evaluation import synthetic_warps
from vservo.shared.vision import surf

N_FEATURES = 1000
PHOTO_SIZE = (640, 480)  # (width, height) the photos are resized to
PHOTOS = ("astronaut", "camera", "coffee", "chelsea", "rocket")
# Low enough that every photo offers more than N_FEATURES candidates: the cap decides.
SURF_THRESHOLD = 2e-5

Extract = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def _surf(upright: bool, threads: int = 1) -> Extract:
    params = surf.SurfParams(
        threshold=SURF_THRESHOLD, max_features=N_FEATURES, upright=upright, threads=threads
    )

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
        "surf-2threads": _surf(upright=False, threads=2),  # the same features, on two threads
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
