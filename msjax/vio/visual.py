"""Visual measurements: stereo VO over a sequence as body-frame `RelativePose` measurements.

The VO half of the pipeline (`msjax.vio.pipeline`, DESIGN.md §7): `visual_measurements` runs
`msjax.vision.Frontend(seq.rig, config).process` on every frame pair (k, k+1) (a Python loop
with a tqdm bar, on one thread per core), then `stereo_vo.estimate_motion` over the pairs in
chunks of `BATCH` (`vmap`ped on accelerators, a sequential `lax.map` on CPU). Each camera
motion `T_c = T_{c_k c_{k+1}}` and its covariance (of δ in `T_c = T̂_c Exp(δ)`) becomes the
body motion `T_b = T_bc T_c T_bc⁻¹` in the `RelativePose` measurement space
`z = [R_cᵀ(p - p_c), Log(R_cᵀ R)]`, its covariance `J C Jᵀ` with J the closed-form Jacobian of
the exact map (`body_measurement`). A pair whose front-end or VO status is not ok, whose result
is not finite or which has fewer than `MIN_INLIERS` BA inliers is not measured.

Also here: chaining body motions into a trajectory (`compose_trajectory`, thesis eq. 38-39 as
corrected in DESIGN.md §16) with the constant-velocity fill of unmeasured pairs, the chained
covariance of the absolute-pose model, and `fuse_vo`, the per-pair fusion of two
configurations' motions ("union").

A configuration whose VO rotations disagree with the gyroscope far beyond their covariance
(`GYRO_CONSISTENCY`, `gyro_nis`) gives no measurement at all: its pairs say
`inconsistent_with_gyro` and the EKF runs on the IMU alone.

The code lives in three modules, re-exported here: `msjax.vio.body_motion` (the container,
the conversion, the chaining and the union fusion), `msjax.vio.gyro_check` (the gyro check) and
`msjax.vio.vo_runner` (the front-end and the batched back-end).

Public names: `BATCH`, `GYRO_BIAS_SIGMA`, `GYRO_CONSISTENCY`, `GYRO_MIN_PAIRS`,
`GYRO_NOISE_DENSITY`, `INCONSISTENT_WITH_GYRO`, `MIN_INLIERS`, `VisualMeasurements`,
`body_measurement`, `body_measurements`, `chain_with_covariance`, `compose_trajectory`,
`fill_constant_velocity`, `from_body_motions`, `fuse_vo`, `gyro_consistency`, `gyro_gate`,
`gyro_nis`, `gyro_rotations`, `visual_measurements`.
"""

from msjax.vio.body_motion import (
    BATCH,
    VisualMeasurements,
    body_measurement,
    body_measurements,
    chain_with_covariance,
    compose_trajectory,
    fill_constant_velocity,
    from_body_motions,
    fuse_vo,
)
from msjax.vio.gyro_check import (
    GYRO_BIAS_SIGMA,
    GYRO_CONSISTENCY,
    GYRO_MIN_PAIRS,
    GYRO_NOISE_DENSITY,
    INCONSISTENT_WITH_GYRO,
    gyro_consistency,
    gyro_gate,
    gyro_nis,
    gyro_rotations,
)
from msjax.vio.vo_runner import MIN_INLIERS, visual_measurements

__all__ = [
    "BATCH",
    "GYRO_BIAS_SIGMA",
    "GYRO_CONSISTENCY",
    "GYRO_MIN_PAIRS",
    "GYRO_NOISE_DENSITY",
    "INCONSISTENT_WITH_GYRO",
    "MIN_INLIERS",
    "VisualMeasurements",
    "body_measurement",
    "body_measurements",
    "chain_with_covariance",
    "compose_trajectory",
    "fill_constant_velocity",
    "from_body_motions",
    "fuse_vo",
    "gyro_consistency",
    "gyro_gate",
    "gyro_nis",
    "gyro_rotations",
    "visual_measurements",
]
