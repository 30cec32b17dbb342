"""Stereo matching of a rectified pair: epipolar-band descriptor matching, KLT refinement, NCC.

`StereoMatches` (the padded matches), `match` (descriptors in the epipolar band), `refine`
(sub-pixel right positions by Lucas-Kanade) and `match_ncc` (dense correlation along the row).
The matching rules are described in the module note of `msjax.vision.stereo`, which
re-exports these names; "module note" below means that one.
"""

from typing import NamedTuple

import cv2
import numpy as np

from msjax.vision.features import Features, check_gray, check_points, match_descriptors


class StereoMatches(NamedTuple):
    """Matched corners of a rectified pair, padded to the left capacity N.

    Attributes:
        left: (N, 2) float64 left pixels `(u, v)`.
        right: (N, 2) float64 right pixels.
        mask: (N,) bool.
    """

    left: np.ndarray
    right: np.ndarray
    mask: np.ndarray

    @property
    def num_valid(self) -> int:
        """Number of valid matches."""
        return int(np.count_nonzero(self.mask))


def match(
    left: Features,
    right: Features,
    *,
    band: float = 1.5,
    min_disparity: float = 0.5,
    max_disparity: float | None = None,
    ratio: float = 0.8,
    cross_check: bool = True,
    max_distance: float | None = 0.5,
) -> StereoMatches:
    """Match left to right corners of a rectified pair along epipolar lines.

    Args:
        left, right: features of the rectified left and right images.
        band: epipolar band half-width, `|v_l - v_r| < band` pixels (DESIGN.md §7: 1.5).
        min_disparity, max_disparity: allowed `d = u_l - u_r` in pixels (`None`: unbounded
            above). A positive lower bound rejects points at infinity and the degenerate
            zero-disparity pair.
        ratio: Lowe's ratio test among candidates.
        cross_check: left-right consistency (mutual nearest neighbours).
        max_distance: bound on the descriptor distance (unit 128-d descriptors, 0..2). On the
            synthetic visible pairs correct matches have a median distance of 0.15-0.3 and
            wrong ones (that pass the ratio test) about 0.6, so 0.5 separates them.

    Returns:
        `StereoMatches` of capacity N = left capacity; row i is left corner i and its match.
    """
    if not band > 0:
        raise ValueError(f"band must be positive, got {band}")
    if max_disparity is not None and max_disparity <= min_disparity:
        raise ValueError(
            f"max_disparity ({max_disparity}) must exceed min_disparity ({min_disparity})"
        )
    pl, pr = left.points, right.points
    dv = np.abs(pl[:, None, 1] - pr[None, :, 1])
    # The ratio and mutual tests run over the whole band, every disparity included, and the
    # winner must then have an allowed disparity: restricting candidates to the disparity range
    # first would let a wrong corner win when the true partner lies outside it (at zero
    # disparity, e.g. identical images, or in repeated texture).
    index, valid, _ = match_descriptors(
        left, right, allowed=dv < band, ratio=ratio, cross_check=cross_check,
        max_distance=max_distance,
    )  # fmt: skip
    d = pl[:, 0] - pr[index, 0]
    valid &= d >= min_disparity
    if max_disparity is not None:
        valid &= d <= max_disparity
    out_r = np.where(valid[:, None], pr[index], 0.0)
    return StereoMatches(np.where(valid[:, None], pl, 0.0), out_r, valid)


def _high_pass(image: np.ndarray) -> np.ndarray:
    # Image minus its local mean (9x9 box): OpenCV's KLT has no gain/bias term, and two
    # cameras' exposures differ (EuRoC cam0/cam1 by 16 grey levels on average), which biased
    # the refinement by about 1.5 px and made it drop half of the EuRoC matches.
    img = np.asarray(image)
    return cv2.addWeighted(img, 2.0, cv2.blur(img, (9, 9)), -2.0, 128.0)


def _gradient_magnitude(image: np.ndarray) -> np.ndarray:
    # Light smoothing first: thermal noise would otherwise dominate the gradient image.
    img = cv2.GaussianBlur(np.asarray(image), (0, 0), 1.0).astype(np.float32)
    mag = cv2.magnitude(cv2.Sobel(img, cv2.CV_32F, 1, 0), cv2.Sobel(img, cv2.CV_32F, 0, 1))
    return cv2.normalize(mag, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def refine(
    left_image: np.ndarray,
    right_image: np.ndarray,
    matches: StereoMatches,
    *,
    window: int = 11,
    band: float = 1.5,
    min_disparity: float = 0.5,
    max_shift: float = 1.5,
    max_error_ratio: float = 3.0,
    polarity_invariant: bool = False,
) -> StereoMatches:
    """Sub-pixel right positions of stereo matches by Lucas-Kanade from the left patch.

    Corners are detected independently in the two images, so their positions differ by up to
    a pixel of detector noise; one KLT step from the left corner's patch into the right image,
    started at the matched corner, finds where that same patch lies to sub-pixel accuracy
    (a `window` x `window` patch, no pyramid), on high-pass images (local mean removed, so an
    exposure difference between the cameras does not bias it). A match is dropped if the
    refinement moves more than `max_shift` pixels, leaves the epipolar band or the disparity
    range, or aligns badly (`max_error_ratio`).

    Args:
        left_image, right_image: (H, W) uint8 rectified images.
        matches: matches between them.
        window: odd KLT window width, pixels.
        band, min_disparity: the matching constraints, re-checked after refinement.
        max_shift: pixels.
        max_error_ratio: drop a match whose KLT residual exceeds this multiple of the median
            residual of all matches: a wrong match (a look-alike corner in repeated texture)
            aligns worse than the rest. On the synthetic plane correct matches stay below 2x
            the median and wrong ones mostly lie above 3x; on EuRoC 3x drops about 3 %.
        polarity_invariant: align gradient-magnitude images instead of intensities (for a
            cross-modal pair, whose intensities differ and may be inverted while the edges
            coincide).

    Returns:
        `StereoMatches` with refined right pixels (left unchanged) and the updated mask.
    """
    from msjax.vision.tracking import track

    prep = _gradient_magnitude if polarity_invariant else _high_pass
    left_image, right_image = prep(left_image), prep(right_image)
    right, ok, err = track(left_image, right_image, matches.left, matches.mask, window=window,
                           levels=0, initial=matches.right, backward=False,
                           return_error=True)  # fmt: skip
    if ok.any():
        ok &= err <= max_error_ratio * np.median(err[ok])
    ok &= np.all(np.abs(right - matches.right) <= max_shift, axis=1)
    ok &= np.abs(right[:, 1] - matches.left[:, 1]) < band
    ok &= matches.left[:, 0] - right[:, 0] >= min_disparity
    return StereoMatches(
        np.where(ok[:, None], matches.left, 0.0), np.where(ok[:, None], right, 0.0), ok
    )


def _textured(image: np.ndarray, window: int) -> np.ndarray:
    """(H, W) bool: the window centred on the pixel lies inside the image and its pixel
    variance exceeds 1 (float32 box filters, as OpenCV's own normalisation)."""
    h = window // 2
    size = (window, window)
    mean = cv2.boxFilter(image, cv2.CV_32F, size)  # the border rows are cleared below
    sq = cv2.sqrBoxFilter(image, cv2.CV_32F, size)
    out = (sq - mean * mean) > 1.0
    out[:h], out[-h:], out[:, :h], out[:, -h:] = False, False, False, False
    return out


def _row_scores(
    src: np.ndarray,
    dst: np.ndarray,
    dst_textured: np.ndarray,
    us: np.ndarray,
    vs: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    h: int,
    absolute: bool,
) -> np.ndarray:
    """(k, L) zero-mean NCC of the src windows at `(us, vs)` with dst windows on row `vs`.

    Column t of row i holds OpenCV's `TM_CCOEFF_NORMED` score of the dst window centred at
    `(lo_i + t, v_i)` (its absolute value with `absolute`), for `t <= hi_i - lo_i` (`L` is the
    longest range), and -inf past the range; a textureless dst window (variance at most 1:
    OpenCV returns 1 or NaN there, which must not win) scores 0. One `matchTemplate` call per
    row is the work.
    """
    k, length = len(us), int(np.max(hi - lo)) + 1
    s = np.full((k, length), -np.inf, np.float32)
    for i in range(k):
        u, v, a, b = int(us[i]), int(vs[i]), int(lo[i]), int(hi[i])
        template = src[v - h : v + h + 1, u - h : u + h + 1]
        strip = dst[v - h : v + h + 1, a - h : b + h + 1]
        r = cv2.matchTemplate(strip, template, cv2.TM_CCOEFF_NORMED)[0]
        r = np.where(dst_textured[v, a : b + 1] & np.isfinite(r), r, 0.0)
        s[i, : b - a + 1] = np.abs(r) if absolute else r
    return s.astype(np.float64)


def _peaks(
    s: np.ndarray, size: np.ndarray, exclude: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per row of `s` (`_row_scores`, `size` columns in range): best column, its score, the
    best score farther than `exclude` columns from it (0 if there is none), and the parabolic
    sub-pixel offset (0 at either end of the range)."""
    k, length = s.shape
    r = np.arange(k)
    j = np.argmax(s, axis=1)
    best = s[r, j]
    cols = np.clip(j[:, None] + np.arange(-exclude, exclude + 1)[None, :], 0, length - 1)
    rest = s.copy()
    rest[r[:, None], cols] = -np.inf
    second = rest.max(axis=1)
    second = np.where(np.isfinite(second), second, 0.0)
    interior = (j > 0) & (j < size - 1)
    s0 = np.where(interior, s[r, np.maximum(j - 1, 0)], 0.0)
    s2 = np.where(interior, s[r, np.minimum(j + 1, length - 1)], 0.0)
    den = s0 - 2.0 * best + s2
    curved = interior & (den < 0.0)
    off = np.where(curved, 0.5 * (s0 - s2) / np.where(curved, den, -1.0), 0.0)
    return j, best, second, np.clip(off, -0.5, 0.5)


def match_ncc(
    left_image: np.ndarray,
    right_image: np.ndarray,
    points: np.ndarray,
    mask: np.ndarray,
    *,
    window: int = 15,
    min_disparity: float | np.ndarray = 0.5,
    max_disparity: float | np.ndarray | None = None,
    min_score: float = 0.7,
    ratio: float | None = 0.95,
    absolute: bool = False,
    max_backcheck: float | None = 1.0,
) -> tuple[StereoMatches, np.ndarray]:
    """Right partners of left corners by correlation along the epipolar row (module note).

    Args:
        left_image, right_image: (H, W) uint8 rectified images.
        points: (N, 2) left pixels `(u, v)`; mask: (N,) bool.
        window: odd correlation window width, pixels.
        min_disparity, max_disparity: the searched disparities `d = u_l - u_r`, pixels, scalars
            or (N,) per point (e.g. a window around a predicted disparity); `None`: up to the
            left image border.
        min_score: least correlation of the winner (in [-1, 1]; its absolute value with
            `absolute`). On the synthetic cross-modal pair 0.7 keeps about a third of the
            visible corners, of which about 90 % lie within 1.5 px of the truth.
        ratio: the best score elsewhere on the row (more than 3 px away) must stay below
            `ratio` x the winner's (repeated texture); `None`: no test.
        absolute: rank by |NCC| (contrast inverted between the images, cross-modal pairs).
        max_backcheck: the right window searched back along the left row must land within
            this many pixels of the corner; `None`: no back-check.

    Returns:
        (`StereoMatches` of capacity N with sub-pixel right pixels, scores (N,) float64, 0 for
        rejected rows).

    A corner is matched only if its window lies inside the image and has a pixel variance above
    1, at least three window centres lie in its disparity range, and the winner is an interior
    maximum of that range (a maximum at either end is not a peak: the true one may lie outside
    it). The scores come from one `matchTemplate` call per corner (`_row_scores`); the tests on
    them are vectorised over all corners (`_peaks`).
    """
    left = check_gray(left_image, "left_image").astype(np.float32)
    right = check_gray(right_image, "right_image").astype(np.float32)
    pts, m = check_points(points, mask)
    if window < 3 or window % 2 == 0:
        raise ValueError(f"window must be an odd integer >= 3, got {window}")
    n = len(pts)
    h = window // 2
    height, width = left.shape
    lo_d = np.broadcast_to(np.asarray(min_disparity, np.float64), (n,))
    hi_d = np.broadcast_to(
        np.minimum(np.asarray(width if max_disparity is None else max_disparity, np.float64),
                   float(width)),
        (n,),
    )  # fmt: skip
    out = np.zeros((n, 2))
    score = np.zeros(n)
    ok = np.zeros(n, bool)
    u = np.rint(pts[:, 0]).astype(np.intp)
    v = np.rint(pts[:, 1]).astype(np.intp)
    tex_l = _textured(left, window)
    tex_r = _textured(right, window)
    cand = m & (v >= h) & (v < height - h) & (u >= h) & (u < width - h)
    lo = np.maximum(h, np.ceil(u - hi_d)).astype(np.intp)
    hi = np.minimum(width - h - 1, np.floor(u - lo_d)).astype(np.intp)
    cand &= hi - lo >= 2
    cand[cand] &= tex_l[v[cand], u[cand]]  # window std >= 1
    idx = np.flatnonzero(cand)
    if len(idx) == 0:
        return StereoMatches(np.zeros((n, 2)), out, ok), score
    s = _row_scores(left, right, tex_r, u[idx], v[idx], lo[idx], hi[idx], h, absolute)
    j, best, second, off = _peaks(s, hi[idx] - lo[idx] + 1, 3)
    keep = (j > 0) & (j < hi[idx] - lo[idx]) & (best >= min_score)
    if ratio is not None:
        keep &= second < ratio * best
    ur = lo[idx] + j
    if max_backcheck is not None:
        vi = v[idx]
        blo = np.maximum(h, np.ceil(ur + lo_d[idx])).astype(np.intp)
        bhi = np.minimum(width - h - 1, np.floor(ur + hi_d[idx])).astype(np.intp)
        back = keep & (bhi - blo >= 2) & (ur >= h) & (ur < width - h)
        back[back] &= tex_r[vi[back], ur[back]]
        sel = np.flatnonzero(back)
        if len(sel):
            sb = _row_scores(right, left, tex_l, ur[sel], vi[sel], blo[sel], bhi[sel], h,
                             absolute)  # fmt: skip
            jb, *_ = _peaks(sb, bhi[sel] - blo[sel] + 1, 3)
            back[sel] &= np.abs(blo[sel] + jb - u[idx][sel]) <= max_backcheck
        keep = back
    good = idx[keep]
    # The corner's own sub-pixel offset carries over to the right pixel.
    out[good, 0] = ur[keep] + off[keep] + (pts[good, 0] - u[good])
    out[good, 1] = pts[good, 1]
    score[good] = best[keep]
    ok[good] = True
    left_out = np.where(ok[:, None], pts, 0.0)
    return StereoMatches(left_out, np.where(ok[:, None], out, 0.0), ok), score
