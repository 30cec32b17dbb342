"""Corner detection with grid bucketing, 128-d gradient-histogram descriptors, descriptor matching.

Detection is OpenCV's GoodFeaturesToTrack (Shi and Tomasi, "Good features to track", CVPR
1994) with grid bucketing so that corners spread over the image instead of clustering on the
strongest texture (DESIGN.md §7). Descriptors are the thesis's "HOG" (section 3.1): a 4x4 grid
of cells around the corner, an 8-bin histogram of gradient orientation per cell weighted by
gradient magnitude and a Gaussian window, L2-normalised, clipped at 0.2 and renormalised: the
construction of SIFT's descriptor (Lowe, IJCV 2004, §6.1) at a fixed scale and orientation.
`method="sift"` computes OpenCV's SIFT descriptor at the same points instead (the same
construction with trilinear interpolation; about 70 ms per 640x480 image on 2 cores, because
OpenCV builds the whole Gaussian pyramid, against about 1 ms here, so it is not the default).
`polarity_invariant=True` folds orientations modulo pi, so an edge whose contrast is inverted
between modalities (dark-on-bright in visible, warm-on-cool in thermal) keeps its descriptor.

All outputs are numpy arrays padded to a fixed capacity N with a boolean mask.

Public names: `Features`, `detect`, `describe`, `extract`, `match_descriptors`.
"""

import functools
from typing import NamedTuple

import cv2
import numpy as np

DESCRIPTOR_SIZE = 128
_CELLS = 4
_BINS = 8  # a power of two (bin indices wrap with a bit mask)
# A corner of any cell must score at least this fraction of the global GFTT threshold.
_GLOBAL_FLOOR = 0.1


class Features(NamedTuple):
    """Corners of one image and their descriptors, padded to capacity N.

    Attributes:
        points: (N, 2) float64 pixels `(u, v)`; padding rows are 0.
        descriptors: (N, 128) float32, unit L2 norm (0 for padding and textureless patches).
        mask: (N,) bool, True for real corners.
    """

    points: np.ndarray
    descriptors: np.ndarray
    mask: np.ndarray

    @property
    def num_valid(self) -> int:
        """Number of valid corners."""
        return int(np.count_nonzero(self.mask))


def check_gray(image: np.ndarray, name: str) -> np.ndarray:
    """`image` as a (H, W) uint8 array, or a `ValueError` naming it."""
    img = np.asarray(image)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise ValueError(f"{name} must be a (H, W) uint8 image, got {img.dtype} {img.shape}")
    return img


def check_points(points: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`points` as (N, 2) float64 and `mask` as (N,) bool, or a `ValueError` naming them."""
    p = np.asarray(points, dtype=np.float64)
    m = np.asarray(mask)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2), got {p.shape}")
    if m.shape != (p.shape[0],) or m.dtype != np.bool_:
        raise ValueError(
            f"mask must be a bool array of shape ({p.shape[0]},), got {m.dtype} {m.shape}"
        )
    return p, m


def detect(
    image: np.ndarray,
    *,
    capacity: int = 300,
    grid: tuple[int, int] = (8, 6),
    quality: float = 0.01,
    min_distance: float = 8.0,
    border: int = 12,
    region: np.ndarray | None = None,
    subpixel: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Good-features-to-track corners with grid bucketing, padded to `capacity`.

    GFTT's construction (Shi-Tomasi minimum-eigenvalue score, `cv2.cornerMinEigenVal`, local
    maxima, quality threshold, minimum distance), vectorised and bucketed: the quality level is
    relative to the best corner of each of the `cols x rows` cells (never below a tenth of the
    global threshold, so a cell of pure noise next to textured ones gets no noise corners);
    every cell's best corner is taken first, then every cell's second best, and so on, until
    `capacity` (so each cell gets its share and a half-textured image still fills up).
    Corners are local maxima in a `(min_distance + 1)` square window.

    Args:
        image: (H, W) uint8.
        capacity: N, the padded output size.
        grid: (cols, rows) bucketing cells.
        quality: GFTT quality level (fraction of the cell's best corner score).
        min_distance: corner spacing in pixels: each corner is the maximum of the square of
            half-width `min_distance / 2` around it.
        border: corners closer than this to the image edge are dropped (descriptor patches and
            KLT windows need the margin).
        region: optional (H, W) bool/uint8 mask of pixels where corners may lie (e.g. the valid
            area of a rectified image).
        subpixel: refine corners with `cv2.cornerSubPix` (5x5 window); stereo depth needs
            sub-pixel disparities.

    Returns:
        points (N, 2) float64 `(u, v)` and mask (N,) bool. A blank image gives an all-False mask.
    """
    img = check_gray(image, "image")
    if capacity < 1:
        raise ValueError(f"capacity must be >= 1, got {capacity}")
    if len(grid) != 2 or min(grid) < 1:
        raise ValueError(f"grid must be (cols, rows) with positive entries, got {grid}")
    h, w = img.shape
    allowed = np.zeros((h, w), np.uint8)
    if h > 2 * border and w > 2 * border:
        allowed[border : h - border, border : w - border] = 255
    if region is not None:
        reg = np.asarray(region)
        if reg.shape != img.shape:
            raise ValueError(f"region must have the image's shape {img.shape}, got {reg.shape}")
        allowed[reg == 0] = 0
    out_p = np.zeros((capacity, 2), np.float64)
    out_m = np.zeros(capacity, bool)
    cols, rows = grid
    eig = cv2.cornerMinEigenVal(img, 3)  # GFTT's score (block 3, Sobel 3)
    eig[allowed == 0] = 0.0
    top = float(eig.max())
    if not top > 0.0:
        return out_p, out_m
    # A corner is a maximum of its (2r+1)^2 neighbourhood, r = min_distance / 2 (GFTT keeps
    # 3x3 maxima, then enforces the distance greedily; one square dilation does both at once,
    # and a half-width window keeps about as many corners as GFTT's greedy pass).
    r = max(1, int(round(min_distance / 2)))
    peak = (eig >= cv2.dilate(eig, np.ones((2 * r + 1, 2 * r + 1), np.uint8))) & (
        eig > _GLOBAL_FLOOR * quality * top
    )
    vs, us = np.nonzero(peak)
    if len(vs) == 0:
        return out_p, out_m
    score = eig[vs, us]
    cell = np.minimum(us * cols // w, cols - 1) + cols * np.minimum(vs * rows // h, rows - 1)
    # Sort by cell, then by decreasing score: rank within the cell, and each cell's best.
    order = np.lexsort((-score, cell))
    cell, score, us, vs = cell[order], score[order], us[order], vs[order]
    start = np.searchsorted(cell, cell, side="left")
    rank = np.arange(len(cell)) - start
    keep = score >= quality * score[start]  # quality relative to the cell's best corner
    cell, score, rank, us, vs = cell[keep], score[keep], rank[keep], us[keep], vs[keep]
    # Rank 0 of every cell first (by score), then rank 1, ...: each cell gets its share
    # ceil(capacity / cells), and cells with more corners fill what poorer cells leave.
    pick = np.lexsort((-score, rank))[:capacity]
    sel = np.stack([us[pick], vs[pick]], axis=1).astype(np.float64)
    if subpixel and len(sel):
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 10, 0.03)
        ref = sel.astype(np.float32).reshape(-1, 1, 2)
        cv2.cornerSubPix(img, ref, (2, 2), (-1, -1), crit)
        ref64 = ref.reshape(-1, 2).astype(np.float64)
        # cornerSubPix can wander on weak corners; keep the refinement only where it is small.
        ok = np.all(np.abs(ref64 - sel) < 1.5, axis=1)
        sel = np.where(ok[:, None], ref64, sel)
    out_p[: len(sel)] = sel
    out_m[: len(sel)] = True
    return out_p, out_m


@functools.lru_cache(maxsize=8)
def _layout(size: int, cell: int) -> tuple[np.ndarray, np.ndarray]:
    # Gaussian window of sigma = half the descriptor width (Lowe 2004, section 6.1), and the
    # cell of each patch pixel.
    r = np.arange(size, dtype=np.float32) - (size - 1) / 2.0
    win = np.exp(-(r[:, None] ** 2 + r[None, :] ** 2) / (2.0 * (size / 2.0) ** 2))
    cells = np.arange(size) // cell
    return win.astype(np.float32), (cells[:, None] * _CELLS + cells[None, :]).astype(np.intp)


def _hog(img: np.ndarray, points: np.ndarray, cell: int, fold: bool) -> np.ndarray:
    n = points.shape[0]
    size = _CELLS * cell
    h, w = img.shape
    # Patch of size+2 pixels centred on the rounded corner (one extra pixel each side for the
    # central-difference gradient), the image border replicated.
    half = (size + 2) // 2
    pad = cv2.copyMakeBorder(img, half, half, half, half, cv2.BORDER_REPLICATE)
    windows = np.lib.stride_tricks.sliding_window_view(pad, (size + 2, size + 2))
    c = np.rint(points).astype(np.intp)
    cy = np.clip(c[:, 1], 0, h - 1)
    cx = np.clip(c[:, 0], 0, w - 1)
    patch = windows[cy, cx].astype(np.float32)  # (n, s+2, s+2) centred on the corner
    gx = patch[:, 1:-1, 2:] - patch[:, 1:-1, :-2]
    gy = patch[:, 2:, 1:-1] - patch[:, :-2, 1:-1]
    # OpenCV's SIMD cartToPolar is several times faster than numpy's arctan2 here.
    mag, ang = cv2.cartToPolar(np.ascontiguousarray(gx.reshape(-1, size)),
                               np.ascontiguousarray(gy.reshape(-1, size)))  # fmt: skip
    mag, ang = mag.reshape(n, size, size), ang.reshape(n, size, size)  # angle in [0, 2 pi)
    # Angle in [0, 2 pi) -> bin position in [0, BINS) (folded: [0, 2 BINS), i.e. orientation
    # modulo pi after the wrap below). BINS = 8, so "& 7" is the cyclic wrap of bin indices.
    # Everything stays float32 / in place until the histogram (this function is the front-end's
    # largest numpy cost).
    pos = ang.reshape(n, size * size) * np.float32(_BINS / (np.pi if fold else 2.0 * np.pi))
    b0f = np.floor(pos)
    win, cell_idx = _layout(size, cell)
    w0 = mag.reshape(n, size * size) * win.reshape(1, -1)  # Gaussian-weighted magnitude
    w1 = pos - b0f  # the upper bin's share
    w1 *= w0
    w0 -= w1
    b0 = b0f.astype(np.intp)
    b1 = b0 + 1
    b0 &= _BINS - 1
    b1 &= _BINS - 1
    base = (np.arange(n, dtype=np.intp)[:, None] * (_CELLS * _CELLS) + cell_idx.reshape(1, -1))
    base *= _BINS
    b0 += base
    b1 += base
    hist = np.bincount(b0.ravel(), w0.ravel(), n * DESCRIPTOR_SIZE)
    hist += np.bincount(b1.ravel(), w1.ravel(), n * DESCRIPTOR_SIZE)
    d = hist.reshape(n, DESCRIPTOR_SIZE).astype(np.float32)
    return d


def _normalise(d: np.ndarray) -> np.ndarray:
    # SIFT normalisation: unit length, clip at 0.2 (damps large gradient magnitudes from
    # non-linear illumination), unit length again. A zero vector stays zero.
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    d = np.minimum(d, 0.2)
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return d.astype(np.float32)


def describe(
    image: np.ndarray,
    points: np.ndarray,
    mask: np.ndarray,
    *,
    method: str = "hog",
    cell: int = 5,
    polarity_invariant: bool = False,
) -> np.ndarray:
    """128-d gradient-histogram descriptors at given points (the thesis's HOG, section 3.1).

    Args:
        image: (H, W) uint8.
        points: (N, 2) pixels `(u, v)`.
        mask: (N,) bool, which points are real.
        method: "hog" (this module's vectorised construction) or "sift" (OpenCV SIFT at the
            points, size `4 * cell`, orientation 0).
        cell: cell width in pixels (the patch is `4 * cell` pixels wide).
        polarity_invariant: fold gradient orientations modulo pi (cross-modal matching); "hog"
            only.

    Returns:
        (N, 128) float32 with unit L2 norm; rows of masked-out points and of textureless patches
        are 0.
    """
    img = check_gray(image, "image")
    p, m = check_points(points, mask)
    if method not in ("hog", "sift"):
        raise ValueError(f"method must be 'hog' or 'sift', got {method!r}")
    if cell < 1:
        raise ValueError(f"cell must be >= 1, got {cell}")
    out = np.zeros((p.shape[0], DESCRIPTOR_SIZE), np.float32)
    idx = np.flatnonzero(m)
    if len(idx) == 0:
        return out
    if method == "sift":
        if polarity_invariant:
            raise ValueError("polarity_invariant is only available with method='hog'")
        kps = [cv2.KeyPoint(float(u), float(v), float(4 * cell), 0.0) for u, v in p[idx]]
        kps_out, d = cv2.SIFT_create().compute(img, kps)  # type: ignore[attr-defined]
        if d is None or len(kps_out) != len(kps):
            # OpenCV drops keypoints it cannot describe; match them back by position.
            got = {(round(k.pt[0], 3), round(k.pt[1], 3)): i for i, k in enumerate(kps_out)}
            for j, (u, v) in zip(idx, p[idx], strict=True):
                i = got.get((round(float(u), 3), round(float(v), 3)))
                if i is not None and d is not None:
                    out[j] = d[i]
        else:
            out[idx] = d
        return _normalise(out)
    out[idx] = _hog(img, p[idx], cell, polarity_invariant)
    return _normalise(out)


def extract(
    image: np.ndarray,
    *,
    capacity: int = 300,
    grid: tuple[int, int] = (8, 6),
    quality: float = 0.01,
    min_distance: float = 8.0,
    region: np.ndarray | None = None,
    polarity_invariant: bool = False,
) -> Features:
    """`detect` then `describe` ("hog"): the `Features` of one image."""
    pts, m = detect(image, capacity=capacity, grid=grid, quality=quality,
                    min_distance=min_distance, region=region)  # fmt: skip
    d = describe(image, pts, m, polarity_invariant=polarity_invariant)
    # A corner whose patch has no gradient at all cannot be matched: drop it.
    m = m & np.any(d != 0, axis=1)
    return Features(pts, d, m)


def match_descriptors(
    a: Features,
    b: Features,
    *,
    allowed: np.ndarray | None = None,
    ratio: float = 0.8,
    cross_check: bool = True,
    max_distance: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest-neighbour descriptor matching with Lowe's ratio test and a mutual check.

    Args:
        a, b: features of two images (capacities Na, Nb).
        allowed: optional (Na, Nb) bool, candidate pairs (epipolar band, disparity range,
            search radius); the ratio and mutual checks run among candidates only.
        ratio: keep a match if its distance is below `ratio` times the second-best candidate's
            (Lowe 2004, §7.1); a single candidate has no second-best and passes.
        cross_check: also require a to be b's nearest candidate.
        max_distance: optional absolute bound on the descriptor distance (unit descriptors: 0..2).

    Returns:
        index (Na,) int64 into b (0 where invalid), valid (Na,) bool, distance (Na,) float32.
    """
    if not 0.0 < ratio <= 1.0:
        raise ValueError(f"ratio must be in (0, 1], got {ratio}")
    na, nb = a.points.shape[0], b.points.shape[0]
    if allowed is not None and np.shape(allowed) != (na, nb):
        raise ValueError(f"allowed must have shape ({na}, {nb}), got {np.shape(allowed)}")
    index = np.zeros(na, np.int64)
    valid = np.zeros(na, bool)
    dist = np.full(na, np.inf, np.float32)
    ia, ib = np.flatnonzero(a.mask), np.flatnonzero(b.mask)
    if len(ia) == 0 or len(ib) == 0:
        return index, valid, dist
    da, db = a.descriptors[ia], b.descriptors[ib]
    # cv2.gemm rather than numpy's matmul: OpenBLAS's threads made this 300x600 product take
    # 25 ms on a busy 2-core machine, OpenCV's takes a few ms.
    cross = cv2.gemm(np.ascontiguousarray(da, np.float32), np.ascontiguousarray(db, np.float32),
                     -2.0, None, 0.0, flags=cv2.GEMM_2_T)  # type: ignore[call-overload]  # fmt: skip
    d2 = cross + np.sum(da * da, 1)[:, None] + np.sum(db * db, 1)[None, :]
    d = np.sqrt(np.maximum(d2, 0.0))
    if allowed is not None:
        d = np.where(np.asarray(allowed, bool)[np.ix_(ia, ib)], d, np.inf)
    best = np.argmin(d, axis=1)
    rows = np.arange(len(ia))
    d1 = d[rows, best]
    if d.shape[1] > 1:
        second = np.partition(d, 1, axis=1)[:, 1]
    else:
        second = np.full(len(ia), np.inf, np.float32)
    ok = np.isfinite(d1) & (d1 < ratio * second)
    if max_distance is not None:
        ok &= d1 <= max_distance
    if cross_check:
        back = np.argmin(d, axis=0)
        ok &= back[best] == rows
    index[ia] = np.where(ok, ib[best], 0)
    valid[ia] = ok
    dist[ia] = np.where(ok, d1, np.inf)
    return index, valid, dist
