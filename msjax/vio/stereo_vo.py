"""Frame-to-frame stereo VO back-end: P3P-RANSAC, motion-only BA, camera motion + covariance.

Given points triangulated in the (rectified, left) camera at frame k and their pixels in the
same camera at k+1, `estimate_motion` finds `T_{k+1,k}` (`x_{k+1} = R x_k + t`) by
`msjax.geometry.ransac.pnp_ransac`, refines it by `msjax.ba.motion_only.solve` on the RANSAC
inliers (stereo residuals when the right pixels at k+1 are given), and returns the camera
motion `T_{k,k+1} = T_{k+1,k}⁻¹` (DESIGN.md §7, thesis §3.2). Poses then compose as
`T_{w,k+1} = T_{w,k} · T_{k,k+1}` (thesis eq. 38-39, corrected).

Covariance: BA gives `Σ` of `δ` in `T_{k+1,k} = T̂ · Exp(δ)`. Then
`T_{k,k+1} = Exp(-δ) · T̂⁻¹ = T̂⁻¹ · Exp(-Ad_{T̂} δ)`, so the motion's covariance (same right
perturbation convention, `[rho, phi]`) is `Ad_{T̂} Σ Ad_{T̂}ᵀ` with
`Ad_T = [[R, [t]x R], [0, R]]` (Barfoot 2017 eq. 7.48) — exact, no linearisation beyond BA's.

Motion priors (thesis §3.2.2): with `dt` and `max_speed` (m/s) and/or `max_rate` (rad/s), a
motion whose translation exceeds `max_speed · dt` or whose rotation angle exceeds
`max_rate · dt` is rejected. Every failure gives the identity motion, `1e6 · I` covariance and
a `VOStatus`, never NaN.
"""

import dataclasses
import functools
import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int, PRNGKeyArray

from msjax.ba import motion_only
from msjax.ba import robust as robust_lib
from msjax.ba.covariance import INVALID_VARIANCE
from msjax.errors import InputError, check_fields
from msjax.geometry import se3, so3
from msjax.geometry.camera import PinholeCamera
from msjax.geometry.ransac import RansacStatus, pnp_ransac
from msjax.status import Code, Status


class VOStatus(Status):
    """Outcome of `estimate_motion`; compare with `==`: `est.status == VOStatus.ok`.

    `inconsistent_with_gyro` is never set by `estimate_motion`: `msjax.vio.visual`'s gyro check
    sets it on every pair of a configuration whose motions disagree with the IMU.
    """

    ok = Code(0, "")
    too_few_points = Code(1, "Fewer valid correspondences than RANSAC needs.")
    ransac_failed = Code(2, "P3P-RANSAC found no consensus (e.g. all matches are outliers).")
    ba_failed = Code(3, "Motion-only BA did not give a valid pose and covariance.")
    rejected_by_prior = Code(4, "The motion exceeds the maximum speed or angular rate.")
    inconsistent_with_gyro = Code(5, "The configuration's rotations disagree with the gyro.")


@dataclasses.dataclass(frozen=True)
class VoOptions:
    """The options of `estimate_motion` a run fixes, validated (hashable: the batched back-end
    of `msjax.vio.visual` compiles once per value). Defaults are `estimate_motion`'s.

    Attributes:
        threshold_px: RANSAC inlier threshold, pixels (> 0).
        num_hypotheses: RANSAC minimal samples (>= 1).
        robust: BA kernel, "huber", "cauchy" or None.
        scale: BA pixel scale (> 0).
        max_speed, max_rate: motion priors (m/s, rad/s; > 0) or None.
        dt: frame interval of the priors (s, > 0); None: `visual_measurements` takes the
            frames' median interval.
        disparity_sigma: stereo disparity noise (pixels, >= 0) or None (exact points).
    """

    threshold_px: float = 2.0
    num_hypotheses: int = 128
    robust: str | None = "huber"
    scale: float = 1.0
    max_speed: float | None = None
    max_rate: float | None = None
    dt: float | None = None
    disparity_sigma: float | None = None

    def __post_init__(self) -> None:
        def positive(name: str, value: Any, *, optional: bool, zero: bool = False) -> None:
            if value is None and optional:
                return
            ok = isinstance(value, int | float) and math.isfinite(value)
            if not ok or value < 0 or (value == 0 and not zero):
                bound = ">= 0" if zero else "> 0"
                raise InputError(f"VoOptions.{name} must be a finite number {bound}, got {value!r}")

        positive("threshold_px", self.threshold_px, optional=False)
        positive("scale", self.scale, optional=False)
        for name in ("max_speed", "max_rate", "dt"):
            positive(name, getattr(self, name), optional=True)
        positive("disparity_sigma", self.disparity_sigma, optional=True, zero=True)
        if not isinstance(self.num_hypotheses, int) or self.num_hypotheses < 1:
            raise InputError(f"VoOptions.num_hypotheses must be an int >= 1, got "
                             f"{self.num_hypotheses!r}")  # fmt: skip
        if self.robust not in robust_lib.KERNELS:
            raise InputError(f"VoOptions.robust must be 'huber', 'cauchy' or None, got "
                             f"{self.robust!r}")  # fmt: skip

    @classmethod
    def of(cls, options: "VoOptions | Mapping[str, Any] | None") -> "VoOptions":
        """`options` itself, the defaults for None, or the options of a mapping of fields."""
        if options is None:
            return cls()
        if isinstance(options, VoOptions):
            return options
        check_fields(cls, options, "VO option")
        return cls(**options)

    def replace(self, **changes: Any) -> "VoOptions":
        """A copy with `changes` (validated)."""
        return dataclasses.replace(self, **changes)


class MotionEstimate(NamedTuple):
    """Camera motion between frames k and k+1.

    Attributes:
        motion: `T_{k,k+1}`, the pose of the camera at k+1 in the camera frame at k
            (`x_k = R x_{k+1} + t`), rotation (3, 3), translation (3,) in metres.
        covariance: (6, 6) covariance of `δ = [rho, phi]` in `motion = motion_hat · Exp(δ)`.
        num_inliers: BA inliers (0 when RANSAC failed).
        status: int `VOStatus` code.
        inliers: (n,) bool, the RANSAC inlier set BA refined on.
        cost: BA's final robust cost (`motion_only.BAResult.cost`).
    """

    motion: se3.Pose
    covariance: Float[Array, "6 6"]
    num_inliers: Int[Array, ""]
    status: Int[Array, ""]
    inliers: Bool[Array, " n"]
    cost: Float[Array, ""]


def refine_motion(
    pose0: se3.Pose,
    inliers: Bool[ArrayLike, " n"],
    points_k: Float[ArrayLike, "n 3"],
    pixels_k1: Float[ArrayLike, "n 2"],
    mask: Bool[ArrayLike, " n"],
    camera: PinholeCamera,
    *,
    pixels_right_k1: Float[ArrayLike, "n 2"] | None = None,
    mask_right: Bool[ArrayLike, " n"] | None = None,
    baseline: Float[ArrayLike, ""] | None = None,
    robust: str | None = "huber",
    scale: Float[ArrayLike, ""] = 1.0,
    disparity_sigma: Float[ArrayLike, ""] | None = None,
) -> tuple[se3.Pose, Float[Array, "6 6"], motion_only.BAResult]:
    """The BA half of `estimate_motion`: motion-only (stereo) BA from a RANSAC pose on its
    inliers, as the camera motion `T_{k,k+1}` and its covariance (module note).

    `estimate_motion` calls it after `pnp_ransac`; `msjax.vio.graph` calls it with the RANSAC
    pose and inlier set held fixed, so gradients w.r.t. the points and pixels flow through BA
    (`optimistix.ImplicitAdjoint`). Arguments as in `estimate_motion`. Returns `(motion,
    covariance, ba_result)`; no status handling (the caller's).
    """
    pk = jnp.asarray(points_k)
    px = jnp.asarray(pixels_k1)
    dtype = jnp.result_type(pk, px, float)
    pk, px = pk.astype(dtype), px.astype(dtype)
    m = jnp.asarray(mask, bool)
    inl = jnp.asarray(inliers, bool)
    depth_sigma = None
    if disparity_sigma is not None:
        focal_base = jnp.asarray(camera.fx, dtype) * jnp.asarray(baseline, dtype)
        depth_sigma = jnp.asarray(disparity_sigma, dtype) * pk[:, 2] / focal_base
    if pixels_right_k1 is not None:
        pr = jnp.asarray(pixels_right_k1, dtype)
        mr = m if mask_right is None else jnp.asarray(mask_right, bool) & m
        obs = jnp.stack([px[:, 0], pr[:, 0], px[:, 1]], axis=-1)
        ba = motion_only.solve(
            pose0, pk, obs, inl, camera, stereo=True, baseline=baseline,
            mask_right=mr & inl, robust=robust, scale=scale, depth_sigma=depth_sigma,
        )  # fmt: skip
    else:
        ba = motion_only.solve(pose0, pk, px, inl, camera, robust=robust, scale=scale,
                               depth_sigma=depth_sigma)  # fmt: skip
    motion = se3.inverse(ba.pose)
    ad = se3.adjoint(ba.pose)
    cov = ad @ ba.covariance @ ad.T
    return motion, 0.5 * (cov + cov.T), ba


@functools.partial(jax.jit, static_argnames=("num_hypotheses", "robust"))
def estimate_motion(
    key: PRNGKeyArray,
    points_k: Float[ArrayLike, "n 3"],
    pixels_k1: Float[ArrayLike, "n 2"],
    mask: Bool[ArrayLike, " n"],
    camera: PinholeCamera,
    *,
    pixels_right_k1: Float[ArrayLike, "n 2"] | None = None,
    mask_right: Bool[ArrayLike, " n"] | None = None,
    baseline: Float[ArrayLike, ""] | None = None,
    threshold_px: Float[ArrayLike, ""] = 2.0,
    num_hypotheses: int = 128,
    robust: str | None = "huber",
    scale: Float[ArrayLike, ""] = 1.0,
    max_speed: Float[ArrayLike, ""] | None = None,
    max_rate: Float[ArrayLike, ""] | None = None,
    dt: Float[ArrayLike, ""] | None = None,
    disparity_sigma: Float[ArrayLike, ""] | None = None,
) -> MotionEstimate:
    """Camera motion from frame k to k+1 by P3P-RANSAC and motion-only (stereo) BA.

    Args:
        key: PRNG key of the RANSAC samples.
        points_k: (n, 3) points in the left camera frame at k, metres.
        pixels_k1: (n, 2) their left pixels at k+1.
        mask: (n,) which correspondences are real.
        camera: rectified left intrinsics (scalars).
        pixels_right_k1: (n, 2) right pixels at k+1 (rectified; only the column is used,
            `u_R`), for stereo BA; None: mono BA on the left pixels.
        mask_right: (n,) which right pixels are real (default: where `mask`).
        baseline: rig baseline in metres (required with `pixels_right_k1`).
        threshold_px: RANSAC inlier threshold, pixels.
        num_hypotheses: RANSAC minimal samples (static).
        robust, scale: BA kernel and pixel scale (see `motion_only.solve`).
        max_speed, max_rate, dt: optional motion priors (m/s, rad/s, s); `dt` is required
            with either.
        disparity_sigma: optional standard deviation (pixels) of the stereo disparity the
            points at k were triangulated from (needs `baseline`). Each point's depth is then
            uncertain by `σ_Z / Z = σ_d Z / (f_x b)` and BA whitens its residuals accordingly
            (`motion_only.solve(depth_sigma=...)`): without it the far points' depth errors,
            which grow as Z², enter as exact and bias the translation (on the real KITTI clip
            the scale came out 0.4 % long). None: the points are exact (the thesis's BA).

    Returns:
        `MotionEstimate`; on failure identity motion, `1e6 · I` covariance and the status
        (`too_few_points`, `ransac_failed`, `ba_failed`, `rejected_by_prior`). Batched with
        `jax.vmap(..., in_axes=(0, 0, 0, 0, None))` (keyword arrays batched via `partial`
        of a vmapped wrapper, or all positional through a lambda).
    """
    if (max_speed is not None or max_rate is not None) and dt is None:
        raise ValueError("dt is required when max_speed or max_rate is given")
    stereo = pixels_right_k1 is not None
    if stereo and baseline is None:
        raise ValueError("baseline is required with pixels_right_k1")
    pk = jnp.asarray(points_k)
    px = jnp.asarray(pixels_k1)
    dtype = jnp.result_type(pk, px, float)
    pk, px = pk.astype(dtype), px.astype(dtype)
    m = jnp.asarray(mask, bool)
    n = pk.shape[0]

    if disparity_sigma is not None and baseline is None:
        raise ValueError("baseline is required with disparity_sigma")
    if pixels_right_k1 is not None and jnp.shape(pixels_right_k1) != (n, 2):
        raise ValueError(f"pixels_right_k1 must be ({n}, 2), got {jnp.shape(pixels_right_k1)}")
    rs = pnp_ransac(
        key, pk, px, camera, m, num_hypotheses=num_hypotheses, threshold_px=threshold_px
    )
    motion, cov, ba = refine_motion(
        rs.pose, rs.inliers, pk, px, m, camera, pixels_right_k1=pixels_right_k1,
        mask_right=mask_right, baseline=baseline, robust=robust, scale=scale,
        disparity_sigma=disparity_sigma,
    )  # fmt: skip

    ok_prior = jnp.asarray(True)
    if max_speed is not None:
        dist = jnp.sqrt(jnp.sum(motion.translation**2) + 1e-300)
        ok_prior = ok_prior & (dist <= jnp.asarray(max_speed, dtype) * jnp.asarray(dt, dtype))
    if max_rate is not None:
        angle = jnp.sqrt(jnp.sum(so3.log(motion.rotation) ** 2) + 1e-300)
        ok_prior = ok_prior & (angle <= jnp.asarray(max_rate, dtype) * jnp.asarray(dt, dtype))

    status = jnp.where(ok_prior, VOStatus.ok, VOStatus.rejected_by_prior)
    status = jnp.where(ba.status == motion_only.BAStatus.ok, status, VOStatus.ba_failed)
    status = jnp.where(rs.status == RansacStatus.no_consensus, VOStatus.ransac_failed, status)
    status = jnp.where(rs.status == RansacStatus.too_few_points, VOStatus.too_few_points, status)
    good = status == VOStatus.ok
    good = good & jnp.all(jnp.isfinite(cov)) & jnp.all(jnp.isfinite(motion.translation))
    ident = se3.identity((), dtype)
    motion = jax.tree.map(lambda a, b: jnp.where(good, a, b), motion, ident)
    cov = jnp.where(good, cov, INVALID_VARIANCE * jnp.eye(6, dtype=dtype))
    ransac_ok = rs.status == RansacStatus.successful
    return MotionEstimate(
        motion=motion,
        covariance=cov,
        num_inliers=jnp.where(ransac_ok, ba.num_inliers, 0),
        status=status,
        inliers=rs.inliers,
        cost=ba.cost,
    )
