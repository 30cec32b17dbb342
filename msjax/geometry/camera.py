"""Pinhole cameras and stereo rigs.

Camera frame: x right, y down, z forward (OpenCV). A pixel is `(u, v) = (fx X/Z + cx, fy Y/Z + cy)`.
Points at or behind the camera (`Z <= min_depth`) are projected with `Z` clamped to `min_depth`,
so the result is finite (never NaN or Inf, also in gradients) but meaningless: callers mask such
points with `points[..., 2] > min_depth` (see `in_front`).
"""

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from msjax.geometry import se3
from msjax.geometry.arrays import as_float, check_last_dims, lead


class PinholeCamera(NamedTuple):
    """Pinhole intrinsics in pixels.

    Each field is a scalar, or an array of exactly the batch shape of the points or pixels it is
    used with (no implicit rank promotion); for one camera per batch of n points, `vmap`.
    """

    fx: Float[ArrayLike, "*b"]
    fy: Float[ArrayLike, "*b"]
    cx: Float[ArrayLike, "*b"]
    cy: Float[ArrayLike, "*b"]

    @property
    def matrix(self) -> Float[Array, "*b 3 3"]:
        """The calibration matrix `K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`."""
        fx, fy, cx, cy = (as_float(v) for v in self)
        zero, one = jnp.zeros_like(fx), jnp.ones_like(fx)
        return jnp.stack(
            [
                jnp.stack([fx, zero, cx], -1),
                jnp.stack([zero, fy, cy], -1),
                jnp.stack([zero, zero, one], -1),
            ],
            -2,
        )

    @classmethod
    def from_matrix(cls, k: Float[ArrayLike, "3 3"]) -> "PinholeCamera":
        """Intrinsics from a 3x3 calibration matrix (skew is ignored)."""
        k = as_float(k)
        check_last_dims("k", k, (3, 3))
        return cls(k[..., 0, 0], k[..., 1, 1], k[..., 0, 2], k[..., 1, 2])


class StereoRig(NamedTuple):
    """Two cameras and the transform from the left camera frame into the right one.

    Attributes:
        left, right: intrinsics of each camera.
        right_from_left: `T_rl`, with `x_r = R_rl x_l + t_rl`. For a rectified rig of baseline
            `b` metres this is `(I, [-b, 0, 0])` (see `rectified`).
    """

    left: PinholeCamera
    right: PinholeCamera
    right_from_left: se3.Pose

    @classmethod
    def rectified(cls, camera: PinholeCamera, baseline: Float[ArrayLike, ""]) -> "StereoRig":
        """A rectified rig: equal intrinsics, right camera `baseline` metres along +x."""
        b = as_float(baseline)
        t = jnp.stack([-b, jnp.zeros_like(b), jnp.zeros_like(b)], axis=-1)
        eye = jnp.broadcast_to(jnp.eye(3, dtype=t.dtype), (*t.shape[:-1], 3, 3))
        return cls(camera, camera, se3.Pose(eye, t))

    @property
    def baseline(self) -> Float[Array, "*b"]:
        """Distance between the two optical centres, in metres."""
        t = as_float(self.right_from_left.translation)
        n2 = jnp.sum(t * t, axis=-1)
        ok = n2 > 0
        return jnp.where(ok, jnp.sqrt(jnp.where(ok, n2, 1.0)), 0.0)


def _intrinsics(camera: PinholeCamera, points: Array):
    fx, fy, cx, cy = (jnp.asarray(v, dtype=points.dtype) for v in camera)
    return fx, fy, cx, cy


def project(
    camera: PinholeCamera, points: Float[ArrayLike, "*b 3"], *, min_depth: float = 1e-9
) -> Float[Array, "*b 2"]:
    """Pixels `(u, v)` of camera-frame points (..., 3); see the module note on `Z <= min_depth`."""
    x = as_float(points)
    check_last_dims("points", x, (3,))
    fx, fy, cx, cy = _intrinsics(camera, x)
    z = x[..., 2]
    z = jnp.where(z > min_depth, z, min_depth)
    return jnp.stack([fx * x[..., 0] / z + cx, fy * x[..., 1] / z + cy], axis=-1)


def unproject(
    camera: PinholeCamera, pixels: Float[ArrayLike, "*b 2"], depth: Float[ArrayLike, "*b"]
) -> Float[Array, "*b 3"]:
    """Camera-frame points at depth `Z = depth` (not range) along the rays of `pixels`."""
    p = as_float(pixels)
    check_last_dims("pixels", p, (2,))
    d = jnp.asarray(depth, dtype=p.dtype)
    fx, fy, cx, cy = _intrinsics(camera, p)
    return jnp.stack([(p[..., 0] - cx) / fx * d, (p[..., 1] - cy) / fy * d, d], axis=-1)


def normalize_pixels(
    camera: PinholeCamera, pixels: Float[ArrayLike, "*b 2"]
) -> Float[Array, "*b 2"]:
    """Normalised image coordinates `((u - cx) / fx, (v - cy) / fy)` (the z = 1 plane)."""
    p = as_float(pixels)
    check_last_dims("pixels", p, (2,))
    fx, fy, cx, cy = _intrinsics(camera, p)
    return jnp.stack([(p[..., 0] - cx) / fx, (p[..., 1] - cy) / fy], axis=-1)


def bearings(camera: PinholeCamera, pixels: Float[ArrayLike, "*b 2"]) -> Float[Array, "*b 3"]:
    """Unit-norm ray directions in the camera frame for `pixels`."""
    n = normalize_pixels(camera, pixels)
    ray = jnp.concatenate([n, jnp.ones_like(n[..., :1])], axis=-1)
    return ray / jnp.linalg.norm(ray, axis=-1, keepdims=True)


def in_front(points: Float[ArrayLike, "*b 3"], *, min_depth: float = 1e-9) -> Bool[Array, "*b"]:
    """Mask of camera-frame points strictly in front of the camera (`Z > min_depth`)."""
    x = as_float(points)
    check_last_dims("points", x, (3,))
    return x[..., 2] > min_depth


def project_stereo(
    rig: StereoRig, points_left: Float[ArrayLike, "*b 3"], *, min_depth: float = 1e-9
) -> tuple[Float[Array, "*b 2"], Float[Array, "*b 2"]]:
    """Pixels in the left and right images of points given in the left camera frame."""
    x = as_float(points_left)
    check_last_dims("points_left", x, (3,))
    t = rig.right_from_left
    r = lead(jnp.asarray(t.rotation, x.dtype), x.ndim + 1)
    tt = lead(jnp.asarray(t.translation, x.dtype), x.ndim)
    x_r = jnp.einsum("...ij,...j->...i", r, x) + tt
    return project(rig.left, x, min_depth=min_depth), project(rig.right, x_r, min_depth=min_depth)
