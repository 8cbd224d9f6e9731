"""Detector and descriptor quality under a known homography (the measures of
Mikolajczyk & Schmid, in the simple position-only form stated below).

For an image pair (A, B) with B = warp(A, H), H mapping A pixels to B pixels (3, 3):
- *common points*: A's keypoints whose H-image lies inside B, and B's keypoints whose
  H⁻¹-image lies inside A; ``n_common`` = the smaller of the two counts;
- *repeatability*: one-to-one pairs (greedy, closest first) of common A and B keypoints with
  ‖H(a) − b‖ < ``tolerance_px`` (in B's pixels), divided by ``n_common``;
- *matches*: ratio-test nearest neighbours A → B (``shared.vision.matching.match``);
  *correct* when ‖H(a) − b‖ < ``tolerance_px``; *matching score* = correct / ``n_common``;
  *precision* = correct / matches;
- *homography success*: a robust homography from the matches (best first) maps A's four image
  corners within ``corner_error_px`` (mean) of where H puts them.

Pure functions; pixels x right, y down, origin at the centre of the top-left pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from vservo.shared.geometry.homography import transfer
from vservo.shared.vision.matching import match
from vservo.shared.vision.robust import estimate_homography

TOLERANCE_PX = 3.0
CORNER_ERROR_PX = 5.0


@dataclass(frozen=True)
class Warp:
    """One synthetic test pair: ``image`` is the source warped by ``H`` (3, 3, source pixels
    to ``image`` pixels) and then changed photometrically; ``family`` groups the cases."""

    family: str
    name: str
    H: np.ndarray
    image: np.ndarray


def _about_centre(w: int, h: int, angle_deg: float = 0.0, scale: float = 1.0) -> np.ndarray:
    a = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), angle_deg, scale)
    return np.vstack([a, [0.0, 0.0, 1.0]])


def _perspective(w: int, h: int, squeeze: float) -> np.ndarray:
    """A view from the side: the right edge shrinks by ``squeeze`` of the height."""
    src = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float32)
    d = squeeze * h
    dst = np.array(
        [[0.05 * w, 0], [0.9 * w, d], [0.9 * w, h - 1 - d], [0.05 * w, h - 1]], np.float32
    )
    return cv2.getPerspectiveTransform(src, dst).astype(np.float64)


def defocus_kernel(radius: float) -> np.ndarray:
    """The point spread function of a defocused lens: a uniform disc of ``radius`` pixels
    (geometric optics), its edge pixels weighted by the share of their area inside (8×8
    supersampling); sums to 1."""
    n = int(math.ceil(radius))
    sub = (np.arange(8) + 0.5) / 8 - 0.5
    grid = np.arange(-n, n + 1)
    y = (grid[:, None, None, None] + sub[None, None, :, None]) ** 2
    x = (grid[None, :, None, None] + sub[None, None, None, :]) ** 2
    k = ((x + y) <= radius**2).mean(axis=(2, 3))
    return k / k.sum()


def motion_kernel(length: float, angle_deg: float) -> np.ndarray:
    """The blur of a camera moving ``length`` pixels at ``angle_deg`` (x right, y down) during
    the exposure: a line segment, drawn antialiased and normalised to sum 1."""
    n = int(math.ceil(length / 2)) + 1
    k = np.zeros((2 * n + 1, 2 * n + 1))
    t = np.linspace(-0.5, 0.5, 8 * int(math.ceil(length)) + 1)
    a = math.radians(angle_deg)
    for x, y in zip(n + t * length * math.cos(a), n + t * length * math.sin(a), strict=True):
        x0, y0 = int(math.floor(x)), int(math.floor(y))
        fx, fy = x - x0, y - y0
        k[y0, x0] += (1 - fx) * (1 - fy)
        k[y0, x0 + 1] += fx * (1 - fy)
        k[y0 + 1, x0] += (1 - fx) * fy
        k[y0 + 1, x0 + 1] += fx * fy
    return k / k.sum()


def jpeg(image: np.ndarray, quality: int) -> np.ndarray:
    """``image`` through a JPEG encoder at ``quality`` (0–100) and back (OpenCV's libjpeg)."""
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    decoded = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if ok else None
    if decoded is None:
        raise RuntimeError(f"JPEG round trip of a {image.shape} {image.dtype} image failed")
    return np.asarray(decoded)


def synthetic_warps(image: np.ndarray, seed: int = 0) -> list[Warp]:
    """The benchmark's test pairs for a (H, W) uint8 grey image: rotation 10–90°, scale
    0.5–2, two perspective views, illumination ×0.4–×1.6, Gaussian blur σ 1–3 px, Gaussian
    noise σ 5–20 grey levels (seeded), JPEG quality 90–30, defocus (a disc of radius 1.5–4
    px) and camera motion (5–11 px). Geometric warps use bilinear interpolation and leave
    black outside the source; blurs replicate the border."""
    h, w = image.shape
    rng = np.random.default_rng(seed)
    eye = np.eye(3)
    out: list[Warp] = []

    def geometric(family: str, name: str, H: np.ndarray) -> None:
        warped = cv2.warpPerspective(image, H, (w, h), flags=cv2.INTER_LINEAR)
        out.append(Warp(family, name, H, warped))

    for deg in (10, 30, 60, 90):
        geometric("rotation", f"{deg}°", _about_centre(w, h, angle_deg=deg))
    for s in (0.5, 0.7, 1.4, 2.0):
        geometric("scale", f"×{s:g}", _about_centre(w, h, scale=s))
    for squeeze in (0.1, 0.2):
        geometric("perspective", f"squeeze {squeeze:g}", _perspective(w, h, squeeze))
    for gain in (0.4, 0.7, 1.3, 1.6):
        lit = np.clip(image.astype(np.float64) * gain, 0, 255).round().astype(np.uint8)
        out.append(Warp("illumination", f"×{gain:g}", eye, lit))
    for sigma in (1.0, 2.0, 3.0):
        out.append(Warp("blur", f"σ {sigma:g}", eye, cv2.GaussianBlur(image, (0, 0), sigma)))
    for sigma in (5.0, 10.0, 20.0):
        noisy = image.astype(np.float64) + rng.normal(0.0, sigma, image.shape)
        out.append(
            Warp("noise", f"σ {sigma:g}", eye, np.clip(noisy, 0, 255).round().astype(np.uint8))
        )
    for quality in (90, 70, 50, 30):
        out.append(Warp("jpeg", f"q{quality}", eye, jpeg(image, quality)))

    def blurred(kernel: np.ndarray) -> np.ndarray:
        return cv2.filter2D(image, -1, kernel, borderType=cv2.BORDER_REPLICATE)

    for radius in (1.5, 2.5, 4.0):
        out.append(Warp("defocus", f"r {radius:g}", eye, blurred(defocus_kernel(radius))))
    for length, angle in ((5.0, 0.0), (9.0, 30.0), (11.0, 100.0)):
        out.append(
            Warp(
                "motion", f"{length:g} px at {angle:g}°", eye, blurred(motion_kernel(length, angle))
            )
        )
    return out


def _inside(xy: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    h, w = shape[:2]
    with np.errstate(invalid="ignore"):
        return (xy[:, 0] >= 0) & (xy[:, 0] <= w - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= h - 1)


@dataclass(frozen=True)
class PairScore:
    """Measures of one image pair (definitions in the module docstring)."""

    n_a: int
    n_b: int
    n_common: int
    repeated: int
    matches: int
    correct: int
    corner_error_px: float  # of the first estimator; inf when no homography was found
    # every estimator's: {name: (corner error px, inf without a homography; time ms)}
    estimators: dict[str, tuple[float, float]] = field(default_factory=dict)

    @property
    def repeatability(self) -> float:
        return self.repeated / self.n_common if self.n_common else 0.0

    @property
    def matching_score(self) -> float:
        return self.correct / self.n_common if self.n_common else 0.0

    @property
    def precision(self) -> float:
        return self.correct / self.matches if self.matches else 0.0

    @property
    def homography_ok(self) -> bool:
        return self.corner_error_px < CORNER_ERROR_PX


def _one_to_one(dist: np.ndarray, tolerance: float) -> int:
    """Greedy closest-first one-to-one pairing count of a (Na, Nb) distance matrix."""
    ia, ib = np.nonzero(dist < tolerance)
    if len(ia) == 0:
        return 0
    order = np.argsort(dist[ia, ib], kind="stable")
    used_a: set[int] = set()
    used_b: set[int] = set()
    for k in order:
        a, b = int(ia[k]), int(ib[k])
        if a not in used_a and b not in used_b:
            used_a.add(a)
            used_b.add(b)
    return len(used_a)


def score_pair(
    xy_a: np.ndarray,
    desc_a: np.ndarray,
    xy_b: np.ndarray,
    desc_b: np.ndarray,
    H: np.ndarray,
    shape_a: tuple[int, ...],
    shape_b: tuple[int, ...],
    *,
    ratio: float = 0.8,
    tolerance_px: float = TOLERANCE_PX,
    estimators: tuple[str, ...] = ("opencv-prosac",),
) -> PairScore:
    """Score keypoints ``xy_a`` (Na, 2) / descriptors ``desc_a`` of image A against those of
    B, for the true homography ``H`` (3, 3) from A to B pixels; the homography is estimated
    from the same matches by each of ``estimators``, the first deciding ``homography_ok``."""
    H = np.asarray(H, np.float64)
    Hinv = np.linalg.inv(H)
    a_in_b = transfer(H, xy_a)
    common_a = _inside(a_in_b, shape_b)
    common_b = _inside(transfer(Hinv, xy_b), shape_a)
    n_common = int(min(common_a.sum(), common_b.sum()))
    pa, pb = a_in_b[common_a], xy_b[common_b].astype(np.float64)
    repeated = 0
    if len(pa) and len(pb):
        dist = np.linalg.norm(pa[:, None, :] - pb[None, :, :], axis=2)
        repeated = _one_to_one(dist, tolerance_px)
    m = match(desc_a, desc_b, ratio=ratio)
    correct = 0
    found: dict[str, tuple[float, float]] = {}
    if len(m):
        err = np.linalg.norm(a_in_b[m.idx_a] - xy_b[m.idx_b], axis=1)
        correct = int(np.sum(err < tolerance_px))
        h, w = shape_a[:2]
        for estimator in estimators:
            result = estimate_homography(
                xy_a[m.idx_a].astype(np.float64),
                xy_b[m.idx_b].astype(np.float64),
                method=estimator,
                threshold_px=tolerance_px,
            )
            found[estimator] = (corner_error(result.H, H, w, h), result.time_s * 1e3)
    corner = found[estimators[0]][0] if found else math.inf
    return PairScore(
        n_a=len(xy_a),
        n_b=len(xy_b),
        n_common=n_common,
        repeated=repeated,
        matches=len(m),
        correct=correct,
        corner_error_px=corner,
        estimators=found,
    )


ORDERS = ("sorted", "random", "worst-first")


@dataclass(frozen=True)
class HomographyScene:
    """Synthetic correspondences for the estimators: ``src``, ``dst`` (N, 2) pixels in a
    640×480 view, listed in the scene's ``order`` of a SURF-like ratio ``score`` (N,);
    ``inlier`` (N,) bool ground truth; ``H`` (3, 3) true homography src → dst."""

    src: np.ndarray
    dst: np.ndarray
    score: np.ndarray
    inlier: np.ndarray
    H: np.ndarray


def random_homography(rng: np.random.Generator, w: int = 640, h: int = 480) -> np.ndarray:
    """A plausible view change about the image centre: rotation ±30°, scale 0.7–1.3, shift
    ±40 px, perspective up to 5e-4 /px."""
    a = cv2.getRotationMatrix2D(
        ((w - 1) / 2, (h - 1) / 2), rng.uniform(-30, 30), rng.uniform(0.7, 1.3)
    )
    H = np.vstack([a, [0.0, 0.0, 1.0]])
    H[:2, 2] += rng.uniform(-40, 40, 2)
    P = np.eye(3)
    P[2, :2] = rng.uniform(-5e-4, 5e-4, 2)
    c = np.array([[1, 0, -(w - 1) / 2], [0, 1, -(h - 1) / 2], [0, 0, 1]])
    return np.linalg.inv(c) @ P @ c @ H


def homography_scene(
    n: int,
    inlier_ratio: float,
    rng: np.random.Generator,
    *,
    order: str = "sorted",
    noise_px: float = 1.0,
) -> HomographyScene:
    """N matches, a share ``inlier_ratio`` of them consistent with a random H up to Gaussian
    ``noise_px``, the rest uniform in the view. Scores mimic SURF's ratio test: inliers
    ~ N(0.5, 0.15), outliers ~ N(0.72, 0.06), both clipped to [0.05, 0.8), so that sorting by
    score puts most inliers first, with overlap. ``order``: ``sorted`` (ascending score, as
    the matcher delivers), ``random``, or ``worst-first`` (adversarial)."""
    if order not in ORDERS:
        raise ValueError(f"unknown order {order!r} (available: {', '.join(ORDERS)})")
    w, h = 640, 480
    H = random_homography(rng, w, h)
    k = int(round(n * inlier_ratio))
    inlier = np.zeros(n, dtype=bool)
    inlier[:k] = True
    src = rng.uniform([0, 0], [w - 1, h - 1], (n, 2))
    dst = transfer(H, src) + rng.normal(0.0, noise_px, (n, 2))
    dst[k:] = rng.uniform([0, 0], [w - 1, h - 1], (n - k, 2))
    return _listed(src, dst, inlier, H, rng, order)


def _listed(
    src: np.ndarray,
    dst: np.ndarray,
    inlier: np.ndarray,
    H: np.ndarray,
    rng: np.random.Generator,
    order: str,
    inlier_score: float = 0.5,
    good: np.ndarray | None = None,
) -> HomographyScene:
    """The scene with SURF-like ratio scores (true matches, ``good`` (N,) or else the
    inliers, ~ N(``inlier_score``, 0.15); the others ~ N(0.72, 0.06); clipped to
    [0.05, 0.8)), listed in ``order``."""
    n = len(src)
    good = inlier if good is None else good
    score = np.where(good, rng.normal(inlier_score, 0.15, n), rng.normal(0.72, 0.06, n))
    score = np.clip(score, 0.05, 0.7999)
    if order == "sorted":
        idx = np.argsort(score, kind="stable")
    elif order == "worst-first":
        idx = np.argsort(-score, kind="stable")
    else:
        idx = rng.permutation(n)
    return HomographyScene(src[idx], dst[idx], score[idx], inlier[idx], H)


HARD_CASES = ("low inlier ratio", "wide baseline", "near-degenerate", "two planes")


def hard_scene(case: str, rng: np.random.Generator) -> HomographyScene:
    """The robust bench's hard family, listed best-first as the matcher delivers:
    ``low inlier ratio``: 500 matches, 8 % inliers, their scores overlapping the outliers';
    ``wide baseline``: 300 matches, 30 % inliers under rotation ±60°, scale 0.5–1.6 and
    perspective up to 1.5e-3 /px, 1.5 px noise; ``near-degenerate``: 300 matches, 40 %
    inliers whose sources lie within 25 px of a line across the view; ``two planes``: 300
    matches, 40 % on the plane sought, 30 % consistent with a second plane (another
    homography), the rest uniform."""
    w, h = 640, 480
    lo, hi = [0.0, 0.0], [w - 1.0, h - 1.0]
    if case == "low inlier ratio":
        n, k, noise, H = 500, 40, 1.0, random_homography(rng, w, h)
        src = rng.uniform(lo, hi, (n, 2))
    elif case == "wide baseline":
        n, k, noise = 300, 90, 1.5
        a = cv2.getRotationMatrix2D(
            ((w - 1) / 2, (h - 1) / 2), rng.uniform(-60, 60), rng.uniform(0.5, 1.6)
        )
        P = np.eye(3)
        P[2, :2] = rng.uniform(-1.5e-3, 1.5e-3, 2)
        c = np.array([[1, 0, -(w - 1) / 2], [0, 1, -(h - 1) / 2], [0, 0, 1]])
        H = np.linalg.inv(c) @ P @ c @ np.vstack([a, [0.0, 0.0, 1.0]])
        src = rng.uniform(lo, hi, (n, 2))
    elif case == "near-degenerate":
        n, k, noise, H = 300, 120, 1.0, random_homography(rng, w, h)
        src = rng.uniform(lo, hi, (n, 2))
        angle = rng.uniform(0, np.pi)
        along = rng.uniform(-300, 300, k)
        across = rng.uniform(-25, 25, k)
        d = np.array([np.cos(angle), np.sin(angle)])
        src[:k] = (
            np.array([(w - 1) / 2, (h - 1) / 2])
            + along[:, None] * d
            + across[:, None] * d[::-1] * [-1, 1]
        )
    elif case == "two planes":
        n, k, noise, H = 300, 120, 1.0, random_homography(rng, w, h)
        src = rng.uniform(lo, hi, (n, 2))
    else:
        raise ValueError(f"unknown hard case {case!r} (available: {', '.join(HARD_CASES)})")
    inlier = np.zeros(n, dtype=bool)
    inlier[:k] = True
    dst = transfer(H, src) + rng.normal(0.0, noise, (n, 2))
    dst[k:] = rng.uniform(lo, hi, (n - k, 2))
    good = inlier.copy()
    if case == "two planes":  # true matches too, as good as the plane's: only H tells
        other = k + 90
        dst[k:other] = transfer(random_homography(rng, w, h), src[k:other])
        dst[k:other] += rng.normal(0.0, noise, (other - k, 2))
        good[k:other] = True
    score_mean = 0.6 if case == "low inlier ratio" else 0.5
    return _listed(src, dst, inlier, H, rng, "sorted", score_mean, good)


def corner_error(H_est: np.ndarray | None, H_true: np.ndarray, w: int = 640, h: int = 480) -> float:
    """Mean distance (px) between the view's four corners mapped by the two homographies;
    inf without an estimate."""
    if H_est is None:
        return math.inf
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
    e = float(np.mean(np.linalg.norm(transfer(H_est, corners) - transfer(H_true, corners), axis=1)))
    return e if math.isfinite(e) else math.inf
