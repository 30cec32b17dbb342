"""Stereo rectification from calibration, epipolar-band matching, triangulation from disparity.

Rectification rotates both cameras into one orientation whose x axis points from the left
optical centre to the right one, and resamples both images with one shared pinhole camera, so
that a scene point has the same row in both images and a positive disparity `d = u_l - u_r`.
Two constructions, picked by `method`:
- "opencv": `cv2.stereoRectify` (Bouguet's: each camera rotates half of the relative rotation;
  zero-disparity principal points, `alpha=0`, output size of the left image). It serves rigs
  whose baseline is mostly horizontal with the right camera on the right (visible, thermal,
  EuRoC). For the synthetic visible and thermal pairs (identical orientation, horizontal
  baseline, no distortion) its result is the identity, and `rectify` then copies no pixels.
- "fusiello": the x axis along the baseline, the y axis orthogonal to it and to the left
  optical axis, the z axis completing the frame (Fusiello, Trucco and Verri, "A compact
  algorithm for rectification of stereo pairs", MVA 2000). This serves any baseline
  direction (shared camera: the left camera's mean focal length, scaled to `size`). OpenCV's
  construction would turn the cross-modal pair of the synthetic rig
  (thermal_left 6.5 cm left of, 8 cm below and 3 cm behind visible_left) into a VERTICAL
  stereo pair, which a row-wise matcher cannot use; Fusiello's turns it into a horizontal pair,
  with both images rolled by about 129 degrees about the optical axis and the principal point
  moved so that the mean optical axis lands at the image centre. The thermal image
  (320x256) is resampled into the visible image's size (640x480), i.e. magnified about 1.6x,
  so the shared camera keeps the visible resolution; the rectified thermal image covers only
  the part of that view that its narrower field of view sees, the rest is black (`valid`).
- "auto" (default): "opencv" when it yields a horizontal pair with positive disparity, else
  "fusiello".

Matching (DESIGN.md §7): candidates in the band `|v_l - v_r| < band`, nearest descriptor with
Lowe's ratio test and the left-right (mutual) check, kept if its disparity lies in
`[min_disparity, max_disparity]`. Triangulation: `Z = f b / d`, `X = (u_l - c_x) Z / f_x`,
`Y = (v_l - c_y) Z / f_y` (thesis eq. 1).

Dense epipolar matching (`match_ncc`): for each left corner, the right pixel on the same row
whose window best correlates with the corner's window (zero-mean normalised cross-correlation,
`cv2.matchTemplate`), with a score threshold, a uniqueness (ratio) test against the best peak
elsewhere on the line, a right-to-left back-check and a parabolic sub-pixel fit. It needs no
corner in the right image. For a cross-modal pair, corners detected independently in the two
bands rarely coincide (on the synthetic rig 14 % of the visible corners have a thermal corner
within 2 px of their partner), while printed texture is inverted but present in LWIR; the
absolute value of the correlation (`absolute=True`) matches such inverted patches.

Public names: `Rectifier`, `StereoMatches`, `match`, `match_ncc`, `refine`, `triangulate`.
"""

from typing import NamedTuple

import cv2
import numpy as np

from msjax.data.sequence import CameraStream, Sequence
from msjax.geometry import se3
from msjax.geometry.camera import PinholeCamera
from msjax.vision.features import Features, check_gray, check_points, match_descriptors

_METHODS = ("auto", "opencv", "fusiello")


def _k(camera: PinholeCamera) -> np.ndarray:
    fx, fy, cx, cy = (float(np.asarray(v)) for v in camera)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _pose_np(pose: se3.Pose) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(pose.rotation, np.float64), np.asarray(pose.translation, np.float64)


def _numpy_pose(r: np.ndarray, t: np.ndarray) -> se3.Pose:
    return se3.Pose(np.asarray(r, np.float64), np.asarray(t, np.float64))  # type: ignore[arg-type]


def _distortion(stream: CameraStream) -> np.ndarray:
    d = np.asarray(stream.distortion, np.float64).reshape(-1)
    return np.zeros(4) if d.size == 0 else d


class Rectifier:
    """Rectification of one stereo pair (two `CameraStream`s), maps computed once.

    Attributes:
        camera: the shared rectified `PinholeCamera` (numpy floats).
        baseline: distance between the optical centres, metres (> 0).
        size: (width, height) of both rectified images.
        body_from_rectified_left: `T_b,rl`, the rectified left camera frame in the body frame.
        rect_from_left, rect_from_right: (3, 3) rotations from each original camera frame into
            the rectified frame.
        method: the construction used ("opencv" or "fusiello").
        identity: True when rectification changes no pixel (then `rectify` copies nothing).
        valid_left, valid_right: (H, W) bool, rectified pixels that come from inside the
            original images (eroded by a few pixels so that corners avoid the black border).
    """

    def __init__(
        self,
        left: CameraStream,
        right: CameraStream,
        *,
        method: str = "auto",
        size: tuple[int, int] | None = None,
    ):
        """Build the rectification of the pair (`left`, `right`).

        Args:
            left, right: the two cameras (intrinsics, radial-tangential distortion,
                `body_from_camera`, resolution).
            method: "auto", "opencv" or "fusiello" (module note).
            size: (width, height) of the rectified images; default the left resolution.
        """
        if not isinstance(left, CameraStream):
            raise ValueError(f"left must be a CameraStream, got {type(left).__name__}")
        if not isinstance(right, CameraStream):
            raise ValueError(f"right must be a CameraStream, got {type(right).__name__}")
        if method not in _METHODS:
            raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
        self.size = tuple(int(v) for v in (size or left.resolution))
        if len(self.size) != 2 or min(self.size) < 8:
            raise ValueError(f"size must be (width, height) >= 8, got {size}")
        r_bl, t_bl = _pose_np(left.body_from_camera)
        r_br, t_br = _pose_np(right.body_from_camera)
        # x_r = R x_l + T (right from left).
        rot = r_br.T @ r_bl
        trans = r_br.T @ (t_bl - t_br)
        if np.linalg.norm(trans) < 1e-9:
            raise ValueError(f"cameras {left.name} and {right.name} have no baseline")
        k_l, k_r = _k(left.camera), _k(right.camera)
        d_l, d_r = _distortion(left), _distortion(right)
        result = None
        if method in ("auto", "opencv"):
            result = self._opencv(k_l, d_l, k_r, d_r, left.resolution, rot, trans)
            if result is None and method == "opencv":
                raise ValueError(
                    f"method='opencv': cv2.stereoRectify makes {left.name}/{right.name} a "
                    "vertical pair or puts the right camera on the left; use 'fusiello'"
                )
        self.method = "opencv" if result is not None else "fusiello"
        if result is None:
            result = self._fusiello(k_l, left.resolution, rot, trans)
        r1, r2, k_new, baseline = result
        self.rect_from_left, self.rect_from_right = r1, r2
        self.k = k_new
        self.camera = PinholeCamera(
            float(k_new[0, 0]), float(k_new[1, 1]), float(k_new[0, 2]), float(k_new[1, 2])
        )
        self.baseline = float(baseline)
        self.body_from_rectified_left = _numpy_pose(r_bl @ r1.T, t_bl)
        self.left_name, self.right_name = left.name, right.name
        self.input_left, self.input_right = tuple(left.resolution), tuple(right.resolution)
        self.identity = (
            self.size == self.input_left == self.input_right
            and np.allclose(r1, np.eye(3), atol=1e-12) and np.allclose(r2, np.eye(3), atol=1e-12)
            and np.allclose(k_l, k_new, atol=1e-9) and np.allclose(k_r, k_new, atol=1e-9)
            and not np.any(d_l) and not np.any(d_r)
        )  # fmt: skip
        self._maps = []
        self.valid_left, self.valid_right = (np.ones(self.size[::-1], bool),) * 2
        if not self.identity:
            for k, d, r in ((k_l, d_l, r1), (k_r, d_r, r2)):
                m1, m2 = cv2.initUndistortRectifyMap(k, d, r, k_new, self.size, cv2.CV_16SC2)
                self._maps.append((m1, m2))
            ones = [np.full(s[::-1], 255, np.uint8) for s in (left.resolution, right.resolution)]
            kernel = np.ones((7, 7), np.uint8)
            valid = [
                cv2.erode(cv2.remap(o, m1, m2, cv2.INTER_NEAREST), kernel) > 0
                for o, (m1, m2) in zip(ones, self._maps, strict=True)
            ]
            self.valid_left, self.valid_right = valid

    def _opencv(self, k_l, d_l, k_r, d_r, res, rot, trans):
        r1, r2, p1, p2, *_ = cv2.stereoRectify(
            k_l, d_l, k_r, d_r, tuple(int(v) for v in res), rot, trans.reshape(3, 1),
            flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0, newImageSize=self.size,
        )  # fmt: skip
        horizontal = abs(p2[1, 3]) < 1e-9 * max(1.0, abs(p2[0, 3])) and p2[0, 3] < 0.0
        if not horizontal:
            return None
        return r1, r2, p1[:, :3].copy(), -p2[0, 3] / p2[0, 0]

    def _fusiello(self, k_l, res, rot, trans):
        centre_r = -rot.T @ trans  # right optical centre in the left camera frame
        x = centre_r / np.linalg.norm(centre_r)
        y = np.cross([0.0, 0.0, 1.0], x)
        if np.linalg.norm(y) < 1e-6:
            raise ValueError("baseline is along the optical axis: the pair cannot be rectified")
        y /= np.linalg.norm(y)
        z = np.cross(x, y)
        r1 = np.stack([x, y, z])  # rows: rectified axes in the left frame
        r2 = r1 @ rot.T  # x_l = R^T (x_r - T): right frame -> left -> rectified
        f = 0.5 * (k_l[0, 0] + k_l[1, 1]) * self.size[0] / float(res[0])
        # Principal point: where the mean of the two optical axes lands, put at the image
        # centre, so that the common field of view is centred (the rectified axis z is tilted
        # from both optical axes when the baseline has a forward component).
        axis = r1 @ np.array([0.0, 0.0, 1.0]) + r2 @ np.array([0.0, 0.0, 1.0])
        w, h = self.size
        cx = (w - 1) / 2.0 - f * axis[0] / axis[2]
        cy = (h - 1) / 2.0 - f * axis[1] / axis[2]
        k_new = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
        return r1, r2, k_new, float(np.linalg.norm(centre_r))

    @classmethod
    def from_sequence(cls, sequence: Sequence, pair: str, **kwargs) -> "Rectifier":
        """The rectifier of `sequence.stereo_pairs[pair]` (e.g. "visible", "multispectral")."""
        if pair not in sequence.stereo_pairs:
            raise ValueError(
                f"pair {pair!r} not in sequence {sequence.name!r}: {sorted(sequence.stereo_pairs)}"
            )
        left, right = sequence.stereo_pairs[pair]
        return cls(sequence.cameras[left], sequence.cameras[right], **kwargs)

    def _one(self, image: np.ndarray, side: int, name: str) -> np.ndarray:
        img = np.asarray(image)
        expected = (self.input_left, self.input_right)[side]
        if img.ndim != 2 or img.shape != (expected[1], expected[0]):
            raise ValueError(
                f"{name} must be a (H, W) = ({expected[1]}, {expected[0]}) grey image, "
                f"got shape {img.shape}"
            )
        if self.identity:
            return img
        m1, m2 = self._maps[side]
        return cv2.remap(img, m1, m2, cv2.INTER_LINEAR)

    def rectify_left(self, image: np.ndarray) -> np.ndarray:
        """The rectified left image (same dtype), shape (H, W) of `size`."""
        return self._one(image, 0, "left")

    def rectify_right(self, image: np.ndarray) -> np.ndarray:
        """The rectified right image (same dtype), shape (H, W) of `size`."""
        return self._one(image, 1, "right")

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Both images rectified: `(left_r, right_r)`, each (H, W) of `size`, dtype kept."""
        return self.rectify_left(left), self.rectify_right(right)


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


def triangulate(
    matches: StereoMatches,
    camera: PinholeCamera,
    baseline: float,
    *,
    min_depth: float = 0.1,
    max_depth: float = 50.0,
) -> tuple[np.ndarray, np.ndarray]:
    """3D points in the rectified left camera from stereo matches (thesis eq. 1).

    Args:
        matches: matches of a rectified pair.
        camera: the shared rectified camera.
        baseline: metres (> 0).
        min_depth, max_depth: depth limits in metres.

    Returns:
        points (N, 3) float64 `(X, Y, Z)`, `Z = f_x b / d`, and mask (N,) bool: valid match,
        disparity > 0 and depth within limits. Invalid rows are 0.
    """
    if not baseline > 0:
        raise ValueError(f"baseline must be positive, got {baseline}")
    fx, fy, cx, cy = (float(np.asarray(v)) for v in camera)
    ul, vl = matches.left[:, 0], matches.left[:, 1]
    d = ul - matches.right[:, 0]
    ok = matches.mask & (d > 0)
    z = fx * baseline / np.where(ok, d, 1.0)
    ok &= (z >= min_depth) & (z <= max_depth)
    pts = np.stack([(ul - cx) * z / fx, (vl - cy) * z / fy, z], axis=1)
    return np.where(ok[:, None], pts, 0.0), ok
