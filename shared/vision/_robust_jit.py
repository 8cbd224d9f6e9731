"""numba kernel of the hypothesise-and-verify loop shared by our PROSAC and RANSAC
(Chum & Matas, CVPR 2005; Fischler & Bolles 1981).

One loop, two samplers: ``progressive=True`` draws PROSAC's semi-random samples from a growing
pool of the best-ranked correspondences and stops by the paper's non-randomness and
maximality rule; ``progressive=False`` draws uniform samples from all N and stops by the
classic RANSAC bound. Everything else — minimal solver, degeneracy checks, scoring — is the
same code, so comparing the two compares samplers and nothing else. Works on normalised
coordinates (the caller's Hartley normalisation); compiled once, cached on disk.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

SAMPLE_SIZE = 4  # minimal sample of a homography
# Local optimisation of each so-far-best model (Lebeda, Matas & Chum, BMVC 2012, "LO+"):
LO_INNER = 5  # inner samples drawn from the model's inliers
LO_SAMPLE = 14  # their size (at most half of the inliers)
LO_STEPS = 4  # reweighted least squares per inner sample, the threshold shrinking …
LO_WIDE = 3.0  # … from LO_WIDE × the threshold down to the threshold
LO_MIN = 5  # inliers a model needs before it is optimised (4 fit it exactly)

STOP_MAXIMALITY = 0  # PROSAC: t reached k_{n*} (non-randomness and maximality hold)
STOP_CONFIDENCE = 1  # RANSAC: t reached log(η0)/log(1 − w^m)
STOP_CAP = 2  # max_iterations drawn first
STOP_NO_MODEL = 3  # no sample gave a model with 4 or more inliers


@njit(cache=True, nogil=True)
def growth_schedule(n_points: int, t_n: float, out: np.ndarray) -> None:
    """PROSAC's integer growth schedule (Chum & Matas: T'_m = 1, T'_{n+1} = T'_n + ⌈T_{n+1} − T_n⌉,
    T_n = T_N·Π_{i<m}(n − i)/(N − i)) into ``out`` (N + 1,) int64, indexed by n (entries
    below m are 0). ``t_n``: T_N, the samples after which PROSAC has become RANSAC."""
    out[:] = 0
    if n_points < SAMPLE_SIZE:
        return
    tn = t_n
    for i in range(SAMPLE_SIZE):
        tn *= (SAMPLE_SIZE - i) / (n_points - i)
    out[SAMPLE_SIZE] = 1
    for n in range(SAMPLE_SIZE, n_points):
        nxt = tn * (n + 1) / (n + 1 - SAMPLE_SIZE)
        out[n + 1] = out[n] + int(math.ceil(nxt - tn))
        tn = nxt


@njit(cache=True, nogil=True)
def minimum_inliers(n_points: int, beta: float, psi: float, out: np.ndarray) -> None:
    """Non-randomness (spec): ``out[n]`` (N + 1,) int64 is I_min(n), the smallest j with
    Σ_{i≥j} C(n − m, i − m) β^{i−m} (1 − β)^{n−i+m} < ψ, i.e. the support a wrong model
    reaches among the top n with probability under ψ (the m sample points support it by
    construction). Entries below m are m."""
    for n in range(min(n_points + 1, SAMPLE_SIZE)):
        out[n] = SAMPLE_SIZE
    for n in range(SAMPLE_SIZE, n_points + 1):
        trials = n - SAMPLE_SIZE
        pmf = (1.0 - beta) ** trials  # P(X = 0), X ~ Bin(n − m, β)
        tail = 1.0  # P(X ≥ k) for k = 0
        k = 0
        while tail >= psi and k <= trials:
            tail -= pmf  # P(X ≥ k + 1)
            pmf *= (trials - k) / (k + 1) * beta / (1.0 - beta)
            k += 1
        out[n] = k + SAMPLE_SIZE


@njit(cache=True, nogil=True)
def termination(
    support: np.ndarray, imin: np.ndarray, n_floor: int, eta0: float
) -> tuple[float, int, int]:
    """PROSAC's stopping rule (spec): ``support`` (N + 1,) holds I_n, the best model's
    inliers among the top n; ``imin`` (N + 1,) I_min(n). Among lengths n ≥ ``n_floor``
    passing non-randomness (I_n ≥ I_min(n)), n* minimises the maximality bound
    k_n = log η0 / log(1 − (I_n/n)^m). Returns (k_{n*}, n*, I_min(n*)); (inf, N, 0) when no
    length passes."""
    n_points = support.shape[0] - 1
    k_best = np.inf
    n_star = n_points
    imin_star = 0
    for length in range(max(n_floor, SAMPLE_SIZE), n_points + 1):
        count = support[length]
        if count < imin[length]:
            continue
        eps = count / length
        k = 0.0 if eps >= 1.0 else math.log(eta0) / math.log(1.0 - eps**SAMPLE_SIZE)
        if k < k_best:
            k_best = k
            n_star = length
            imin_star = imin[length]
    return k_best, n_star, imin_star


@njit(cache=True, nogil=True)
def _solve(a: np.ndarray, b: np.ndarray) -> bool:
    """Solve a·x = b in place (b becomes x) by Gaussian elimination with partial pivoting;
    False when a is numerically singular."""
    n = b.shape[0]
    for col in range(n):
        piv = col
        big = abs(a[col, col])
        for r in range(col + 1, n):
            if abs(a[r, col]) > big:
                big = abs(a[r, col])
                piv = r
        if big < 1e-12:
            return False
        if piv != col:
            for c in range(n):
                tmp = a[col, c]
                a[col, c] = a[piv, c]
                a[piv, c] = tmp
            tmp = b[col]
            b[col] = b[piv]
            b[piv] = tmp
        for r in range(col + 1, n):
            f = a[r, col] / a[col, col]
            if f != 0.0:
                for c in range(col, n):
                    a[r, c] -= f * a[col, c]
                b[r] -= f * b[col]
    for r in range(n - 1, -1, -1):
        acc = b[r]
        for c in range(r + 1, n):
            acc -= a[r, c] * b[c]
        b[r] = acc / a[r, r]
    return True


@njit(cache=True, nogil=True)
def _cross(p: np.ndarray, i: int, j: int, k: int) -> float:
    return (p[j, 0] - p[i, 0]) * (p[k, 1] - p[i, 1]) - (p[j, 1] - p[i, 1]) * (p[k, 0] - p[i, 0])


@njit(cache=True, nogil=True)
def sample_is_degenerate(src: np.ndarray, dst: np.ndarray, idx: np.ndarray) -> bool:
    """A sample (4 indices) is degenerate when any three of its points are collinear in
    either image (twice the triangle area under 1e-6, in normalised units) or when a triangle
    changes orientation between the images (no homography of a plane seen from its front
    side flips one)."""
    for a in range(4):
        # the triple without idx[a]
        i, j, k = idx[(a + 1) % 4], idx[(a + 2) % 4], idx[(a + 3) % 4]
        cs = _cross(src, i, j, k)
        cd = _cross(dst, i, j, k)
        if abs(cs) < 1e-6 or abs(cd) < 1e-6 or (cs > 0) != (cd > 0):
            return True
    return False


@njit(cache=True, nogil=True)
def homography_from_4(src: np.ndarray, dst: np.ndarray, idx: np.ndarray, h: np.ndarray) -> bool:
    """Exact H (3, 3) into ``h`` with dst ~ H·src at the 4 samples (h33 = 1, 8×8 system)."""
    a = np.zeros((8, 8))
    b = np.zeros(8)
    for r in range(4):
        x, y = src[idx[r], 0], src[idx[r], 1]
        u, v = dst[idx[r], 0], dst[idx[r], 1]
        a[2 * r, 0] = x
        a[2 * r, 1] = y
        a[2 * r, 2] = 1.0
        a[2 * r, 6] = -u * x
        a[2 * r, 7] = -u * y
        b[2 * r] = u
        a[2 * r + 1, 3] = x
        a[2 * r + 1, 4] = y
        a[2 * r + 1, 5] = 1.0
        a[2 * r + 1, 6] = -v * x
        a[2 * r + 1, 7] = -v * y
        b[2 * r + 1] = v
    if not _solve(a, b):
        return False
    for q in range(8):
        h[q // 3, q % 3] = b[q]
    h[2, 2] = 1.0
    for q in range(8):
        if not math.isfinite(b[q]):
            return False
    return True


@njit(cache=True, nogil=True)
def transfer_errors(src: np.ndarray, dst: np.ndarray, h: np.ndarray, out: np.ndarray) -> None:
    """Squared transfer error ‖H·src − dst‖² in the destination image into ``out`` (N,);
    inf for points that H maps to infinity."""
    for p in range(src.shape[0]):
        x, y = src[p, 0], src[p, 1]
        w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
        if abs(w) > 1e-12:
            u = (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / w - dst[p, 0]
            v = (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / w - dst[p, 1]
            out[p] = u * u + v * v
        else:
            out[p] = np.inf


@njit(cache=True, nogil=True)
def msac(e2: np.ndarray, thr2: float, mask: np.ndarray) -> tuple[int, float]:
    """MSAC's score of squared errors ``e2`` (N,) (Torr & Zisserman, CVIU 2000): inliers are
    those under ``thr2`` (into ``mask``, counted), and the cost is Σ min(e², thr2), lower is
    better: among models with as many inliers, the one that fits them closer wins."""
    count = 0
    cost = 0.0
    for p in range(e2.shape[0]):
        ok = e2[p] < thr2
        mask[p] = ok
        if ok:
            count += 1
            cost += e2[p]
        else:
            cost += thr2
    return count, cost


@njit(cache=True, nogil=True)
def score(
    src: np.ndarray, dst: np.ndarray, h: np.ndarray, thr2: float, mask: np.ndarray, e2: np.ndarray
) -> tuple[int, float]:
    """``msac`` of H's transfer errors (``e2`` (N,) is scratch, left holding them)."""
    transfer_errors(src, dst, h, e2)
    return msac(e2, thr2, mask)


@njit(cache=True, nogil=True)
def local_optimisation(
    src: np.ndarray,
    dst: np.ndarray,
    thr2: float,
    h: np.ndarray,
    mask: np.ndarray,
    count: int,
    cost: float,
    e2: np.ndarray,
    weight: np.ndarray,
    trial: np.ndarray,
    trial_mask: np.ndarray,
    pool: np.ndarray,
) -> tuple[int, float]:
    """LO+ of Lebeda, Matas & Chum (BMVC 2012) on the so-far-best model ``h`` (3, 3) with
    inliers ``mask`` (N,), ``count`` and MSAC ``cost``: ``LO_INNER`` samples of ``LO_SAMPLE``
    of its inliers, each fitted by least squares and then refined by ``LO_STEPS`` rounds of
    iteratively reweighted least squares (Tukey's biweight) under a threshold shrinking from
    ``LO_WIDE``·θ to θ. A result with a lower MSAC cost replaces ``h`` and ``mask``; returns
    the (count, cost) kept. The rest of the arguments are scratch of length N."""
    m = 0
    for p in range(src.shape[0]):
        if mask[p]:
            pool[m] = p
            m += 1
    if m < LO_MIN:
        return count, cost
    # Inner samples of at most half the inliers, and of 8 points at least (twice the minimal
    # sample); with fewer inliers than 16, one least-squares start on all of them.
    size = min(LO_SAMPLE, m // 2) if m >= 16 else m
    inner = LO_INNER if size < m else 1
    for _ in range(inner):
        weight[:] = 0.0
        for q in range(size):  # a partial Fisher–Yates shuffle of the pool
            r = q + np.random.randint(0, m - q)  # noqa: NPY002 (numba's state, seeded per call)
            pool[q], pool[r] = pool[r], pool[q]
            weight[pool[q]] = 1.0
        if not refit(src, dst, weight, trial):
            continue
        fitted = True
        for k in range(LO_STEPS):
            wide = LO_WIDE - k * (LO_WIDE - 1.0) / (LO_STEPS - 1)
            tau2 = thr2 * wide * wide
            transfer_errors(src, dst, trial, e2)
            used = 0
            for p in range(src.shape[0]):
                if e2[p] < tau2:
                    b = 1.0 - e2[p] / tau2
                    weight[p] = b * b
                    used += 1
                else:
                    weight[p] = 0.0
            if used < LO_MIN or not refit(src, dst, weight, trial):
                fitted = False
                break
        if not fitted:
            continue
        trial_count, trial_cost = score(src, dst, trial, thr2, trial_mask, e2)
        if trial_cost < cost:
            count, cost = trial_count, trial_cost
            h[:, :] = trial
            mask[:] = trial_mask
    return count, cost


@njit(cache=True, nogil=True)
def _distinct(idx: np.ndarray, upto: int, pool: int) -> None:
    """idx[0:upto] ← distinct uniform draws from range(pool)."""
    for q in range(upto):
        while True:
            c = np.random.randint(0, pool)  # noqa: NPY002 (numba's state, seeded per call)
            fresh = True
            for r in range(q):
                if idx[r] == c:
                    fresh = False
                    break
            if fresh:
                idx[q] = c
                break


@njit(cache=True, nogil=True)
def search(
    src: np.ndarray,
    dst: np.ndarray,
    thr2: float,
    confidence: float,
    max_iterations: int,
    progressive: bool,
    t_n: float,
    beta: float,
    psi: float,
    n_floor: int,
    seed: int,
    best_h: np.ndarray,
    best_mask: np.ndarray,
) -> tuple[int, int, int, int, int, int]:
    """Hypothesise and verify on normalised (N, 2) ``src``/``dst`` sorted best-first.
    Writes the best model into ``best_h`` (3, 3) and its inliers into ``best_mask`` (N,).
    Returns (samples drawn, models verified, best inlier count, n*, I_min(n*), stop code);
    n* and I_min are N and 0 for RANSAC."""
    np.random.seed(seed)  # noqa: NPY002 — seeds numba's own per-thread state, not numpy's
    n_points = src.shape[0]
    eta0 = 1.0 - confidence
    schedule = np.zeros(n_points + 1, np.int64)
    imin = np.zeros(n_points + 1, np.int64)
    if progressive:
        growth_schedule(n_points, t_n, schedule)
        minimum_inliers(n_points, beta, psi, imin)
    h = np.zeros((3, 3))
    mask = np.zeros(n_points, np.bool_)
    idx = np.zeros(SAMPLE_SIZE, np.int64)
    cum = np.zeros(n_points + 1, np.int64)
    e2 = np.zeros(n_points)
    weight = np.zeros(n_points)
    lo_h = np.zeros((3, 3))
    lo_mask = np.zeros(n_points, np.bool_)
    pool = np.zeros(n_points, np.int64)
    best = 0
    best_cost = np.inf
    verified = 0
    n = SAMPLE_SIZE  # PROSAC's sampling pool U_n
    n_star = n_points
    imin_star = 0
    k_max = np.inf
    t = 0
    while t < max_iterations:
        t += 1
        if progressive:
            # The pool grows to N whatever n* is (OpenCV does the same): after T_N samples
            # PROSAC is RANSAC, its worst-case guarantee.
            if t > schedule[n] and n < n_points:
                n += 1
            if t <= schedule[n]:
                # The paper's semi-random sample: u_n forced, m − 1 more from U_{n−1}.
                _distinct(idx, SAMPLE_SIZE - 1, n - 1)
                idx[SAMPLE_SIZE - 1] = n - 1
            else:
                _distinct(idx, SAMPLE_SIZE, n)
        else:
            _distinct(idx, SAMPLE_SIZE, n_points)
        if sample_is_degenerate(src, dst, idx):
            continue
        if not homography_from_4(src, dst, idx, h):
            continue
        verified += 1
        count, cost = score(src, dst, h, thr2, mask, e2)
        if not cost < best_cost:
            if t >= k_max:
                break
            continue
        best_h[:, :] = h
        best_mask[:] = mask
        best, best_cost = local_optimisation(
            src, dst, thr2, best_h, best_mask, count, cost, e2, weight, lo_h, lo_mask, pool
        )
        if progressive:
            cum[0] = 0
            for p in range(n_points):
                cum[p + 1] = cum[p] + (1 if best_mask[p] else 0)
            k_max, n_star, imin_star = termination(cum, imin, n_floor, eta0)
        else:
            eps = best / n_points
            k_max = 0.0 if eps >= 1.0 else math.log(eta0) / math.log(1.0 - eps**SAMPLE_SIZE)
        if t >= k_max:
            break
    if best < SAMPLE_SIZE:
        return t, verified, best, n_star, imin_star, STOP_NO_MODEL
    if t >= k_max:
        return (
            t,
            verified,
            best,
            n_star,
            imin_star,
            (STOP_MAXIMALITY if progressive else STOP_CONFIDENCE),
        )
    return t, verified, best, n_star, imin_star, STOP_CAP


STOP_FEW_DISTINCT = 4  # fewer than 4 distinct points in either image
STOP_COLLINEAR = 5  # all points on one line in either image
STOP_BAD_MODEL = 6  # the refitted model is not a usable homography


@njit(cache=True, nogil=True)
def _distinct_at_least_4(p: np.ndarray) -> bool:
    reps = np.empty((4, 2))
    found = 0
    for i in range(p.shape[0]):
        new = True
        for r in range(found):
            if abs(p[i, 0] - reps[r, 0]) <= 1e-6 and abs(p[i, 1] - reps[r, 1]) <= 1e-6:
                new = False
                break
        if new:
            reps[found, 0] = p[i, 0]
            reps[found, 1] = p[i, 1]
            found += 1
            if found == 4:
                return True
    return False


@njit(cache=True, nogil=True)
def _normalise(p: np.ndarray, out: np.ndarray) -> tuple[float, float, float, bool]:
    """Hartley normalisation of (N, 2) ``p`` into ``out``: centroid to the origin, mean
    distance √2. Returns (k, cx, cy, collinear): out = k·(p − c); ``collinear`` when the
    smaller principal axis of the spread is ~0."""
    n = p.shape[0]
    cx = 0.0
    cy = 0.0
    for i in range(n):
        cx += p[i, 0]
        cy += p[i, 1]
    cx /= n
    cy /= n
    sxx = 0.0
    syy = 0.0
    sxy = 0.0
    dist = 0.0
    for i in range(n):
        dx = p[i, 0] - cx
        dy = p[i, 1] - cy
        sxx += dx * dx
        syy += dy * dy
        sxy += dx * dy
        dist += math.sqrt(dx * dx + dy * dy)
    tr = sxx + syy
    det = sxx * syy - sxy * sxy
    disc = math.sqrt(max(tr * tr / 4 - det, 0.0))
    small = max(tr / 2 - disc, 0.0)
    collinear = small <= 1e-12 * max(tr / 2 + disc, 1e-24)
    k = math.sqrt(2.0) * n / dist if dist > 0 else 1.0
    for i in range(n):
        out[i, 0] = k * (p[i, 0] - cx)
        out[i, 1] = k * (p[i, 1] - cy)
    return k, cx, cy, collinear


@njit(cache=True, nogil=True)
def refit(src: np.ndarray, dst: np.ndarray, weight: np.ndarray, h: np.ndarray) -> bool:
    """Weighted least squares H (h33 = 1; the normal equations of the 8-parameter DLT on
    normalised coordinates) with ``weight`` (N,) ≥ 0 per point (0 leaves it out) into ``h``;
    False when singular. A point's two DLT rows are [a, 0, −u·p] and [0, a, −v·p] with
    a = (x, y, 1) and p = (x, y), so the normal equations are accumulated as the blocks
    Σ w·a·aᵀ, Σ w·u·a·pᵀ, Σ w·v·a·pᵀ and Σ w·(u² + v²)·p·pᵀ."""
    saa = np.zeros((3, 3))
    sua = np.zeros((3, 2))
    sva = np.zeros((3, 2))
    spp = np.zeros((2, 2))
    bu = np.zeros(3)
    bv = np.zeros(3)
    bp = np.zeros(2)
    a = np.ones(3)
    for q in range(src.shape[0]):
        w = weight[q]
        if w == 0.0:
            continue
        x, y = src[q, 0], src[q, 1]
        u, v = dst[q, 0], dst[q, 1]
        a[0], a[1] = x, y
        r2 = w * (u * u + v * v)
        for i in range(3):
            wa = w * a[i]
            for j in range(i, 3):
                saa[i, j] += wa * a[j]
            sua[i, 0] += wa * u * x
            sua[i, 1] += wa * u * y
            sva[i, 0] += wa * v * x
            sva[i, 1] += wa * v * y
            bu[i] += wa * u
            bv[i] += wa * v
        spp[0, 0] += r2 * x * x
        spp[0, 1] += r2 * x * y
        spp[1, 1] += r2 * y * y
        bp[0] += r2 * x
        bp[1] += r2 * y
    ata = np.zeros((8, 8))
    atb = np.zeros(8)
    for i in range(3):
        for j in range(i, 3):
            ata[i, j] = ata[j, i] = saa[i, j]
            ata[3 + i, 3 + j] = ata[3 + j, 3 + i] = saa[i, j]
        for j in range(2):
            ata[i, 6 + j] = ata[6 + j, i] = -sua[i, j]
            ata[3 + i, 6 + j] = ata[6 + j, 3 + i] = -sva[i, j]
        atb[i] = bu[i]
        atb[3 + i] = bv[i]
    ata[6, 6] = spp[0, 0]
    ata[6, 7] = ata[7, 6] = spp[0, 1]
    ata[7, 7] = spp[1, 1]
    atb[6] = -bp[0]
    atb[7] = -bp[1]
    if not _solve(ata, atb):
        return False
    for q in range(8):
        if not math.isfinite(atb[q]):
            return False
        h[q // 3, q % 3] = atb[q]
    h[2, 2] = 1.0
    return True


@njit(cache=True, nogil=True)
def estimate(
    src_px: np.ndarray,
    dst_px: np.ndarray,
    threshold_px: float,
    confidence: float,
    max_iterations: int,
    progressive: bool,
    t_n: float,
    psi: float,
    n_floor: int,
    refit_rounds: int,
    seed: int,
    h_out: np.ndarray,
    mask_out: np.ndarray,
) -> tuple[int, int, int, int, int]:
    """The whole estimator on finite (N ≥ 4, 2) pixel arrays sorted best-first: degeneracy
    of the input, normalisation, ``search``, then refits on the inliers while their set
    grows (at most ``refit_rounds``). Writes H (3, 3, pixels, h33 = 1) and the inlier mask;
    returns (samples drawn, models verified, n*, I_min(n*), stop code)."""
    n = src_px.shape[0]
    if not (_distinct_at_least_4(src_px) and _distinct_at_least_4(dst_px)):
        return 0, 0, n, 0, STOP_FEW_DISTINCT
    s = np.empty((n, 2))
    d = np.empty((n, 2))
    ks, csx, csy, col_s = _normalise(src_px, s)
    kd, cdx, cdy, col_d = _normalise(dst_px, d)
    if col_s or col_d:
        return 0, 0, n, 0, STOP_COLLINEAR
    # β: a random point supports a wrong model with the chance that it falls in the
    # threshold disc, over the area the destination points span.
    wx = 0.0
    wy = 0.0
    lo_x, hi_x, lo_y, hi_y = dst_px[0, 0], dst_px[0, 0], dst_px[0, 1], dst_px[0, 1]
    for i in range(n):
        lo_x = min(lo_x, dst_px[i, 0])
        hi_x = max(hi_x, dst_px[i, 0])
        lo_y = min(lo_y, dst_px[i, 1])
        hi_y = max(hi_y, dst_px[i, 1])
    wx = hi_x - lo_x
    wy = hi_y - lo_y
    disc = math.pi * threshold_px * threshold_px
    beta = min(0.5, max(1e-9, disc / max(wx * wy, disc)))
    thr2 = (threshold_px * kd) ** 2
    hn = np.zeros((3, 3))
    mask = np.zeros(n, np.bool_)
    drawn, verified, best, n_star, i_min, code = search(
        s,
        d,
        thr2,
        confidence,
        max_iterations,
        progressive,
        t_n,
        beta,
        psi,
        n_floor,
        seed,
        hn,
        mask,
    )
    if code == STOP_NO_MODEL:
        return drawn, verified, n_star, i_min, code
    trial = np.zeros((3, 3))
    trial_mask = np.zeros(n, np.bool_)
    e2 = np.zeros(n)
    for _ in range(refit_rounds):
        if not refit(s, d, mask.astype(np.float64), trial):
            break
        count, _ = score(s, d, trial, thr2, trial_mask, e2)
        if count < best:
            break
        grew = count > best
        hn[:, :] = trial
        mask[:] = trial_mask
        best = count
        if not grew:
            break
    # Back to pixels: H = Td⁻¹ · Hn · Ts.
    ts = np.array([[ks, 0.0, -ks * csx], [0.0, ks, -ks * csy], [0.0, 0.0, 1.0]])
    td_inv = np.array([[1.0 / kd, 0.0, cdx], [0.0, 1.0 / kd, cdy], [0.0, 0.0, 1.0]])
    h = td_inv @ hn @ ts
    if abs(h[2, 2]) < 1e-12:
        return drawn, verified, n_star, i_min, STOP_BAD_MODEL
    for i in range(3):
        for j in range(3):
            h_out[i, j] = h[i, j] / h[2, 2]
    mask_out[:] = mask
    return drawn, verified, n_star, i_min, code


@njit(cache=True, nogil=True)
def check_input(src_px: np.ndarray, dst_px: np.ndarray) -> int:
    """0 when finite (N ≥ 4, 2) arrays can define a homography, else the stop code of why
    not (``STOP_FEW_DISTINCT``, ``STOP_COLLINEAR``)."""
    if not (_distinct_at_least_4(src_px) and _distinct_at_least_4(dst_px)):
        return STOP_FEW_DISTINCT
    scratch = np.empty((src_px.shape[0], 2))
    if _normalise(src_px, scratch)[3] or _normalise(dst_px, scratch)[3]:
        return STOP_COLLINEAR
    return 0
