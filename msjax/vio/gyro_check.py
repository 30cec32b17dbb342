"""The VO's gyro consistency check: a configuration whose rotations disagree with the gyroscope.

A configuration whose VO rotations disagree with the gyroscope far beyond their covariance
(`GYRO_CONSISTENCY`, `gyro_nis`) gives no measurement at all: its pairs say
`inconsistent_with_gyro` and the EKF runs on the IMU alone. `gyro_rotations` integrates the
gyroscope over each frame interval, `gyro_nis` compares each VO rotation with it,
`gyro_consistency` summarises the NIS and `gyro_gate` applies the verdict.

Re-exported by `msjax.vio.visual`.
"""

import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from msjax.geometry import so3
from msjax.vio.stereo_vo import VOStatus

__all__ = [
    "GYRO_BIAS_SIGMA",
    "GYRO_CONSISTENCY",
    "GYRO_MIN_PAIRS",
    "GYRO_NOISE_DENSITY",
    "INCONSISTENT_WITH_GYRO",
    "gyro_consistency",
    "gyro_gate",
    "gyro_nis",
    "gyro_rotations",
]

GYRO_CONSISTENCY = 2.0
"""A configuration whose VO rotations disagree with the gyroscope by more than this is not used.

The statistic is the median over the measured pairs of the rotation NIS
`r_kᵀ (C_k + Q_k)⁻¹ r_k`, `r_k = Log(R_gyro,kᵀ R_vo,k)`, divided by the median of a chi-square
with 3 degrees of freedom (2.366): about 1 for a VO whose covariance describes its errors, below 1
for a conservative one. The gyroscope integrated over one frame interval is a reference ten times
more accurate than the VO (0.07 mrad against 1-3 mrad per pair on the synthetic world), so the
ratio measures the VO's own overconfidence without ground truth. Above 2 (the median pair's
rotation error 1.4 times its stated standard deviation; a consistent VO's median exceeds it with
probability 1 % from 10 pairs, 7e-4 from 20, simulated) the configuration's covariances cannot
be trusted and every pair is reported `inconsistent_with_gyro`: the EKF then runs on the IMU
alone instead of following a confidently wrong VO. Measured on world seed 2
(traj1/traj3-none-empty, every configuration): 0.13-0.34, except the multispectral VO of
traj3-none-empty at 4.6, which is 31 % short in translation and whose EKF ended 2.4 times the
INS error."""

GYRO_MIN_PAIRS = 10
"""Fewer measured pairs than this and the gyro check does not decide (the median is too noisy)."""

GYRO_BIAS_SIGMA = 0.005
"""Gyroscope bias (rad/s) allowed for in the check: the VO runs before the EKF estimates the
bias, so an uncalibrated MEMS bias (a few hundred deg/h) must not look like a VO error."""

GYRO_NOISE_DENSITY = 2e-4
"""Gyroscope white noise (rad/√s) assumed by the check: above both IMUs msjax models (MTi-G-710
1.75e-4, ADIS16448 1.70e-4); over a 50 ms frame interval it is 0.05 mrad, small beside the VO."""

INCONSISTENT_WITH_GYRO = VOStatus.inconsistent_with_gyro
"""`VisualMeasurements.vo_status` of the pairs of a configuration failing the gyro check."""


def gyro_rotations(
    imu_times: ArrayLike, gyro: ArrayLike, frame_times: ArrayLike
) -> Float[np.ndarray, "m 3 3"]:
    """Body rotations `R_{b_k b_{k+1}}` between consecutive frames from the gyroscope alone.

    Zero-order hold: sample i turns the body by `Exp(w_i dt_i)` over `[t_i, t_{i+1})` clipped to
    the frame interval, so frames between IMU samples are handled (DESIGN.md §4's Euler step).
    No bias is removed (the check allows for it, `GYRO_BIAS_SIGMA`).

    Args:
        imu_times: (n,) seconds, increasing; gyro: (n, 3) rad/s in the body frame;
        frame_times: (N,) seconds.

    Returns:
        (N - 1, 3, 3) rotations (identity where the IMU does not cover the interval).
    """
    t = np.asarray(imu_times, np.float64)
    w = np.asarray(gyro, np.float64)
    f = np.asarray(frame_times, np.float64)
    if t.ndim != 1 or w.shape != (t.shape[0], 3):
        raise ValueError(f"gyro must be (n, 3) for n = {t.shape} imu_times, got {w.shape}")
    m = max(f.shape[0] - 1, 0)
    out = np.broadcast_to(np.eye(3), (m, 3, 3)).copy()
    if m == 0 or t.shape[0] < 2:
        return out
    # Pieces between consecutive breakpoints (IMU and frame times) inside the IMU's coverage
    # [t_0, t_{n-1}): each turns at its sample's rate; one `so3.exp` call for all of them.
    cuts = np.union1d(t, f)
    cuts = cuts[(cuts >= t[0]) & (cuts <= t[-1])]
    a, b = cuts[:-1], cuts[1:]
    sample = np.searchsorted(t, a, side="right") - 1
    frame = np.searchsorted(f, a, side="right") - 1
    keep = (frame >= 0) & (frame < m) & (b > a)
    if not keep.any():
        return out
    sample, frame, dt = sample[keep], frame[keep], (b - a)[keep]
    steps = np.asarray(so3.exp(jnp.asarray(w[sample] * dt[:, None])))
    starts = np.searchsorted(frame, np.arange(m), side="left")
    stops = np.searchsorted(frame, np.arange(m), side="right")
    for k in range(m):
        r = np.eye(3)
        for step in steps[starts[k] : stops[k]]:
            r = r @ step
        out[k] = r
    return out


def gyro_nis(
    z: ArrayLike,
    z_cov: ArrayLike,
    gyro_rotation: ArrayLike,
    dt: ArrayLike,
    *,
    gyro_noise_density: float,
    bias_sigma: float = GYRO_BIAS_SIGMA,
) -> Float[np.ndarray, " m"]:
    """Rotation NIS of each VO body motion against the gyroscope (`GYRO_CONSISTENCY`).

    `r = Log(R_gᵀ Exp(z_θ))` whitened by `C_θθ + (σ_g² dt + σ_b² dt²) I` (the VO's rotation
    covariance plus the gyroscope's white noise and an unknown constant bias over dt).

    Args:
        z: (m, 6) body motions, z_cov: (m, 6, 6) (`RelativePose` format);
        gyro_rotation: (m, 3, 3) `gyro_rotations`; dt: (m,) frame intervals (s);
        gyro_noise_density: rad/√s; bias_sigma: rad/s.

    Returns:
        (m,) NIS (3 degrees of freedom); inf where the covariance is not positive definite.
    """
    z, c = np.asarray(z, np.float64), np.asarray(z_cov, np.float64)
    rg, dt = np.asarray(gyro_rotation, np.float64), np.asarray(dt, np.float64)
    rel = np.einsum("kji,kjl->kil", rg, np.asarray(so3.exp(z[:, 3:])))
    r = np.asarray(so3.log(rel))
    q = gyro_noise_density**2 * dt + (bias_sigma * dt) ** 2
    s = c[:, 3:, 3:] + q[:, None, None] * np.eye(3)
    out = np.full(z.shape[0], np.inf)
    for k in range(z.shape[0]):
        try:
            chol = np.linalg.cholesky(s[k])
        except np.linalg.LinAlgError:
            continue
        white = np.linalg.solve(chol, r[k])
        out[k] = float(white @ white)
    return out


def gyro_consistency(nis: ArrayLike, ok: ArrayLike) -> float | None:
    """Median rotation NIS of the measured pairs over the chi-square(3) median (`GYRO_CONSISTENCY`);
    None with fewer than `GYRO_MIN_PAIRS` measured pairs."""
    n, good = np.asarray(nis, np.float64), np.asarray(ok, bool)
    if good.sum() < GYRO_MIN_PAIRS:
        return None
    return float(np.median(n[good]) / _CHI2_3_MEDIAN)


def gyro_gate(
    ok: ArrayLike, vo_status: ArrayLike, consistency: float | None, threshold: float
) -> tuple[np.ndarray, np.ndarray]:
    """`(ok, vo_status)` after the gyro check: unchanged unless `consistency > threshold`, then no
    pair is measured and the measured ones say `INCONSISTENT_WITH_GYRO`."""
    good, status = np.asarray(ok, bool), np.asarray(vo_status, int)
    if consistency is None or not consistency > threshold:
        return good, status
    return np.zeros_like(good), np.where(good, INCONSISTENT_WITH_GYRO, status)


_CHI2_3_MEDIAN = 2.365973884375338  # scipy.stats.chi2.ppf(0.5, 3)
