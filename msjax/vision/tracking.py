"""Pyramidal Lucas-Kanade tracking with a forward-backward check (padded numpy arrays).

Points are tracked from one image into the next with OpenCV's pyramidal KLT (Bouguet, "Pyramidal
implementation of the Lucas Kanade feature tracker", Intel 2000), then tracked back; a point is
kept only if it returns within `fb_threshold` pixels of where it started (Kalal, Mikolajczyk and
Matas, "Forward-backward error", ICPR 2010). Occluded or drifting points fail that test, because
the backward track starts from wrong texture. (OpenCV's Python binding cannot take pyramids
built by `cv2.buildOpticalFlowPyramid`, so each call builds them.)

Public names: `track`.
"""

import cv2
import numpy as np

from msjax.vision.features import check_points

_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01)


def _check(image: np.ndarray, name: str) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise ValueError(f"{name} must be a (H, W) uint8 image, got {img.dtype} {img.shape}")
    return img


def _check_options(window: int, levels: int, fb_threshold: float) -> None:
    if window < 3 or window % 2 == 0:
        raise ValueError(f"window must be an odd integer >= 3, got {window}")
    if levels < 0:
        raise ValueError(f"levels must be >= 0, got {levels}")
    if not fb_threshold > 0:
        raise ValueError(f"fb_threshold must be positive, got {fb_threshold}")


def _inside(p: np.ndarray, shape: tuple, margin: float) -> np.ndarray:
    h, w = shape
    return (
        (p[:, 0] >= margin) & (p[:, 0] <= w - 1 - margin)
        & (p[:, 1] >= margin) & (p[:, 1] <= h - 1 - margin)
    )  # fmt: skip


def track(
    prev_image: np.ndarray,
    next_image: np.ndarray,
    points: np.ndarray,
    mask: np.ndarray,
    *,
    window: int = 21,
    levels: int = 3,
    fb_threshold: float = 1.0,
    initial: np.ndarray | None = None,
    backward: bool = True,
    return_error: bool = False,
):
    """Track points from one image into the next (pyramidal KLT + forward-backward check).

    Args:
        prev_image, next_image: (H, W) uint8 images of equal shape.
        points: (N, 2) pixels `(u, v)` in `prev_image`.
        mask: (N,) bool, which points to track.
        window: odd KLT window width in pixels.
        levels: pyramid levels above the full-resolution image (0: no pyramid).
        fb_threshold: maximum forward-backward distance in pixels.
        initial: optional (N, 2) starting guesses in `next_image`.
        backward: run the forward-backward check (False: the caller validates the tracks
            another way, e.g. by the epipolar constraint).
        return_error: also return OpenCV's per-point residual (mean absolute intensity
            difference of the window, grey levels; inf where not tracked).

    Returns:
        next_points (N, 2) float64 (0 where lost) and mask (N,) bool: tracked, inside the next
        image, and (with `backward`) back within `fb_threshold` of the start; with
        `return_error`, the (N,) float64 residuals third.
    """
    a = _check(prev_image, "prev_image")
    b = _check(next_image, "next_image")
    if a.shape != b.shape:
        raise ValueError(f"next_image shape {b.shape} differs from prev_image shape {a.shape}")
    _check_options(window, levels, fb_threshold)
    p, m = check_points(points, mask)
    if initial is not None and np.shape(initial) != p.shape:
        raise ValueError(f"initial must have shape {p.shape}, got {np.shape(initial)}")
    out = np.zeros_like(p)
    ok_out = np.zeros(p.shape[0], bool)
    err_out = np.full(p.shape[0], np.inf)
    idx = np.flatnonzero(m & np.all(np.isfinite(p), axis=1))
    if len(idx) == 0:
        return (out, ok_out, err_out) if return_error else (out, ok_out)
    p0 = p[idx].astype(np.float32).reshape(-1, 1, 2)
    win = (window, window)
    flags = 0
    guess = None
    if initial is not None:
        guess = np.asarray(initial, np.float32)[idx].reshape(-1, 1, 2).copy()
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    p1, st, err = cv2.calcOpticalFlowPyrLK(a, b, p0, guess, winSize=win, maxLevel=levels,
                                         criteria=_CRITERIA, flags=flags)  # fmt: skip
    ok = st.reshape(-1).astype(bool)
    p1f = p1.reshape(-1, 2).astype(np.float64)
    ok &= np.all(np.isfinite(p1f), axis=1) & _inside(p1f, b.shape, 0.0)
    if backward:
        # The backward track starts from the forward result, not from the known start: a
        # start guess would pull it back and hide a wrong forward track.
        pb, stb, _ = cv2.calcOpticalFlowPyrLK(b, a, p1, None, winSize=win, maxLevel=levels,
                                              criteria=_CRITERIA)  # fmt: skip
        fb = np.linalg.norm(pb.reshape(-1, 2).astype(np.float64) - p[idx], axis=1)
        ok &= stb.reshape(-1).astype(bool) & (fb < fb_threshold)
    out[idx] = np.where(ok[:, None], p1f, 0.0)
    ok_out[idx] = ok
    if return_error:
        # OpenCV leaves the error of a lost track undefined (seen as a signalling NaN, whose
        # cast warns): lost or non-finite errors become inf.
        with np.errstate(invalid="ignore"):
            e = err.reshape(-1).astype(np.float64)
        err_out[idx] = np.where(ok & np.isfinite(e), e, np.inf)
        return out, ok_out, err_out
    return out, ok_out
