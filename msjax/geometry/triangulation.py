"""Triangulation: rectified stereo depth (thesis eq. 1) and the linear DLT for general views.

Frames follow `camera.py` (x right, y down, z forward). Every function returns a validity mask
next to its points; invalid entries are set to zero (never NaN or Inf, also in gradients), so
callers can keep static shapes and mask. Non-finite inputs count as invalid.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from msjax.geometry.arrays import as_float, check_last_dims, lead
from msjax.geometry.camera import StereoRig


def _common_float(*xs: ArrayLike) -> list[Array]:
    """The inputs as arrays of one common floating dtype."""
    arrays = [as_float(x) for x in xs]
    dtype = jnp.result_type(*arrays)
    return [a.astype(dtype) for a in arrays]


def stereo_depth(
    x_left: Float[ArrayLike, "*#b"],
    x_right: Float[ArrayLike, "*#b"],
    focal: Float[ArrayLike, "*#b"],
    baseline: Float[ArrayLike, "*#b"],
    *,
    min_disparity: float = 1e-6,
) -> tuple[Float[Array, "*#b"], Bool[Array, "*#b"]]:
    """Depth `Z = f B / (x_l - x_r)` of a rectified stereo match (thesis eq. 1).

    Args:
        x_left, x_right: horizontal image coordinates of the match in the left and right image,
            in pixels, measured from the same principal point (subtract `cx` first if the two
            cameras' `cx` differ).
        focal: focal length `f` in pixels (> 0).
        baseline: baseline `B` (> 0); the depth comes out in the same unit.
        min_disparity: disparities `x_l - x_r <= min_disparity` (pixels) are rejected.

    All arguments broadcast with NumPy's trailing-axis rules (lower-rank arguments get leading
    singleton axes).

    Returns:
        `(depth, valid)`. `valid` is false where the disparity is `<= min_disparity` (zero or
        negative disparity: point at infinity or behind the rig), where `f B <= 0`, or where an
        input is not finite; `depth` is 0.0 there. Gradients are finite everywhere.
    """
    xl, xr, f, b = _common_float(x_left, x_right, focal, baseline)
    ndim = max(xl.ndim, xr.ndim, f.ndim, b.ndim)
    xl, xr, f, b = (lead(a, ndim) for a in (xl, xr, f, b))
    disparity = xl - xr
    fb = f * b
    valid = jnp.isfinite(disparity) & jnp.isfinite(fb) & (disparity > min_disparity) & (fb > 0)
    # Double where: the division never sees a zero or NaN, so gradients stay finite.
    depth = jnp.where(valid, jnp.where(valid, fb, 0.0) / jnp.where(valid, disparity, 1.0), 0.0)
    return depth, valid


def triangulate_stereo(
    rig: StereoRig,
    pixels_left: Float[ArrayLike, "*#b 2"],
    pixels_right: Float[ArrayLike, "*#b 2"],
    *,
    min_disparity: float = 1e-6,
    max_row_error: float | None = None,
) -> tuple[Float[Array, "*#b 3"], Bool[Array, "*#b"]]:
    """Left-camera-frame points of rectified stereo matches (thesis eq. 1 and the pinhole model).

    The rig must be rectified with the right camera `rig.baseline` along the left camera's +x
    axis (as `StereoRig.rectified` builds it; `right_from_left` is not otherwise inspected).
    Depth is `Z = fx B / d` with the disparity `d = (u_l - cx_l) - (u_r - cx_r)`, which is the
    plain `u_l - u_r` when both cameras share `cx`; then `X = (u_l - cx) Z / fx`,
    `Y = (v_l - cy) Z / fy` from the left intrinsics.

    Args:
        rig: a rectified `StereoRig`; its intrinsics broadcast against `pixels_left[..., 0]`.
        pixels_left, pixels_right: (..., 2) matched pixels `(u, v)` in the two images.
        min_disparity: matches with `d <= min_disparity` pixels are invalid (see `stereo_depth`).
        max_row_error: if given, matches with `|v_l - v_r| > max_row_error` pixels are invalid
            (the epipolar-band test of the front end).

    Returns:
        `(points_left, valid)`: (..., 3) points in the left camera frame, in the unit of the
        baseline, and the (...,) validity mask; invalid points are zeros.
    """
    pl, pr = _common_float(pixels_left, pixels_right)
    check_last_dims("pixels_left", pl, (2,))
    check_last_dims("pixels_right", pr, (2,))
    ndim = max(pl.ndim, pr.ndim) - 1

    def param(v: ArrayLike) -> Array:
        return lead(jnp.asarray(v, dtype=pl.dtype), ndim)

    fx, fy, cx, cy = (param(v) for v in rig.left)
    cx_r = param(rig.right.cx)
    baseline = param(rig.baseline)
    ul, vl = lead(pl[..., 0], ndim), lead(pl[..., 1], ndim)
    ur, vr = lead(pr[..., 0], ndim), lead(pr[..., 1], ndim)
    xl, xr = ul - cx, ur - cx_r
    z, valid = stereo_depth(xl, xr, fx, baseline, min_disparity=min_disparity)
    valid = valid & jnp.isfinite(vl) & jnp.isfinite(vr)
    if max_row_error is not None:
        valid = valid & (jnp.abs(vl - vr) <= max_row_error)
    points = jnp.stack([xl * z / fx, (vl - cy) * z / fy, z], axis=-1)
    return jnp.where(valid[..., None], points, 0.0), valid


def _dlt_single(projections: Array, pixels: Array, mask: Array) -> tuple[Array, Array]:
    """DLT for one point: (V, 3, 4) projections, (V, 2) pixels, (V,) mask -> (3,), ()."""
    dtype = pixels.dtype
    eps = jnp.finfo(dtype).eps
    n_views = projections.shape[0]
    finite = jnp.isfinite(pixels).all(-1) & jnp.isfinite(projections).all((-1, -2))
    scale2 = jnp.sum(jnp.where(finite[:, None, None], projections, 0.0) ** 2, axis=(-1, -2))
    mask = mask & finite & (scale2 > 0)
    p = jnp.where(mask[:, None, None], projections, 0.0)
    uv = jnp.where(mask[:, None], pixels, 0.0)
    # Each view's rows divided by its |P|_F, so a view's weight does not depend on the arbitrary
    # scale of its homogeneous projection matrix.
    pn = p / jnp.sqrt(jnp.where(mask, scale2, 1.0))[:, None, None]
    rows = jnp.stack(
        [uv[:, 0:1] * pn[:, 2] - pn[:, 0], uv[:, 1:2] * pn[:, 2] - pn[:, 1]], axis=1
    ).reshape(2 * n_views, 4)
    if 2 * n_views < 4:  # static: keep the SVD's V 4x4
        rows = jnp.concatenate([rows, jnp.zeros((4 - 2 * n_views, 4), dtype)], axis=0)
    enough = jnp.sum(mask) >= 2
    # With fewer than two views the system is replaced by a fixed well-conditioned one, so the
    # SVD (and its derivative, which divides by singular-value gaps) never sees a degenerate A.
    safe = jnp.zeros_like(rows).at[:4].set(jnp.diag(jnp.array([4.0, 3.0, 2.0, 1.0], dtype)))
    a = jnp.where(enough, rows, safe)
    _, s, vt = jnp.linalg.svd(a, full_matrices=False)
    xh = vt[-1]
    w = xh[3]
    w_ok = jnp.abs(w) > 100 * eps
    # Rank 3 (unique null vector); fails e.g. when all camera centres coincide.
    rank_ok = s[-2] > 64 * eps * s[0]
    x = xh[:3] / jnp.where(w_ok, w, 1.0)
    # Depth sign in each view (H&Z eq. 6.15): sign(det M) (P X)_3 with X = (x, 1).
    det_m = jnp.linalg.det(jax.lax.stop_gradient(p[:, :, :3]))
    depth = jnp.sign(det_m) * (p[:, 2, :3] @ x + p[:, 2, 3])
    front = jnp.all(jnp.where(mask, depth > 0, True))
    valid = enough & w_ok & rank_ok & front
    return jnp.where(valid, x, 0.0), valid


_dlt = jnp.vectorize(_dlt_single, signature="(v,r,c),(v,k),(v)->(d),()")


def triangulate_dlt(
    projections: Float[ArrayLike, "*#b V 3 4"],
    pixels: Float[ArrayLike, "*#b V 2"],
    *,
    mask: Bool[ArrayLike, "*#b V"] | None = None,
) -> tuple[Float[Array, "*#b 3"], Bool[Array, "*#b"]]:
    """Point seen in `V` views by the linear (homogeneous) DLT (Hartley & Zisserman §12.2).

    Each valid view `i` contributes the rows `u_i P_i3 - P_i1` and `v_i P_i3 - P_i2`, divided by
    `|P_i|_F`; masked views contribute zero rows. The point is the right singular vector of the
    smallest singular value of the stacked (2V, 4) system, dehomogenised.

    Args:
        projections: (..., V, 3, 4) camera matrices `P_i = K_i [R_i | t_i]` mapping points of the
            common (world) frame to pixels; may be shared across points ((V, 3, 4)): batch axes
            broadcast with NumPy's rules. Use `K = I` with normalised image coordinates.
        pixels: (..., V, 2) observations `(u, v)` in view i's pixel (or normalised) coordinates.
        mask: (..., V) boolean, which views to use; default all. Views with non-finite pixels or
            projections, or with `P = 0`, are dropped.

    Returns:
        `(points, valid)`: (..., 3) points in the common frame and the (...,) mask. `valid`
        holds when (a) at least 2 views are used, (b) the system has rank 3 (second smallest
        singular value `> 64 eps` times the largest: e.g. coincident camera centres fail),
        (c) the homogeneous coordinate of the unit null vector has `|w| > 100 eps` (not at
        infinity), and (d) the point is strictly in front of every used view:
        `sign(det M_i) (P_i [x; 1])_3 > 0` with `M_i` the left 3x3 block (H&Z eq. 6.15), which is
        invariant to the sign and scale of `P_i`. Invalid points are zeros.

    Not invariant to the world frame's origin and unit: keep coordinates of order one (e.g.
    express points relative to a nearby camera) for float32.
    """
    p, uv = _common_float(projections, pixels)
    check_last_dims("projections", p, (3, 4))
    check_last_dims("pixels", uv, (2,))
    if p.ndim < 3:
        raise ValueError(f"projections must have shape (..., V, 3, 4), got {p.shape}")
    if p.shape[-3] != uv.shape[-2]:
        raise ValueError(
            f"projections has {p.shape[-3]} views but pixels has {uv.shape[-2]}: "
            f"{p.shape} vs {uv.shape}"
        )
    m = jnp.ones(uv.shape[:-1], bool) if mask is None else jnp.asarray(mask, bool)
    if m.ndim < 1 or m.shape[-1] != uv.shape[-2]:
        raise ValueError(f"mask must have shape (..., {uv.shape[-2]}), got {m.shape}")
    batch = max(p.ndim - 3, uv.ndim - 2, m.ndim - 1)
    return _dlt(lead(p, batch + 3), lead(uv, batch + 2), lead(m, batch + 1))
