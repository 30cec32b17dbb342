"""The ESKF on EuRoC V1_02: gyro-bias estimation from pose updates and INS drift (DESIGN.md §5).

EuRoC V1_02_medium (`euroc_v102_imu_gt`, 200 Hz ADIS16448 IMU, Vicon ground truth at 40 Hz):
ESKF initialised at the ground-truth pose and velocity with zero biases, IMU noise preset
`ADIS16448`, `AbsolutePose` updates from the ground truth at 2 Hz (every 20th gt0 row, sigma
1 cm / 0.5 deg). Its gyro bias after 20 s is compared with gt0's `b_w` columns. Pure INS drift
over 10 s from the ground-truth state is reported with the ground-truth biases subtracted and
without.

Run by `benchmarks/real_data.py` and `tests/filters/test_eskf_real.py`; the helpers it shares
with the other experiment are in `msjax.studies.real_data`.
The experiments run in float64: enable `jax_enable_x64` before calling them (the tests' conftest
and `benchmarks/real_data.py` do).
"""

import math
import pathlib
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from msjax.data import euroc
from msjax.eval.metrics import chi2_ppf
from msjax.filters import eskf, measurements
from msjax.filters.imu import ADIS16448, ImuNoise
from msjax.filters.state import NominalState, make_state
from msjax.geometry import quaternion
from msjax.studies.real_data import ins_positions, make_inputs, run_filter

EUROC = "euroc_v102_imu_gt"


class Euroc(NamedTuple):
    """EuRoC V1_02 arrays on the IMU timeline from the first ground-truth stamp (numpy)."""

    t: np.ndarray  # (n,) IMU stamps, s, t[0] = first gt0 stamp inside the IMU record
    gyro: np.ndarray  # (n, 3) rad/s
    accel: np.ndarray  # (n, 3) m/s²
    gt_index: np.ndarray  # (n,) row of gt0 at each IMU stamp, -1 where none
    gt_p: np.ndarray  # (m, 3) gt0 positions, m (40 Hz)
    gt_q: np.ndarray  # (m, 4) gt0 q_wb [w, x, y, z]
    gt_v: np.ndarray  # (m, 3) gt0 velocities, m/s
    gt_bw: np.ndarray  # (m, 3) gt0 gyro bias b_w, rad/s
    gt_ba: np.ndarray  # (m, 3) gt0 accel bias b_a, m/s²


def euroc_load(root: pathlib.Path) -> Euroc:
    """Load V1_02's IMU and gt0, cut the IMU to start at the first gt0 stamp inside it.

    gt0 stamps are on the IMU's 5 ms grid (both rounded to 10 µs), so every gt0 row inside the
    record matches one IMU stamp exactly (checked to 1 µs).
    """
    imu = euroc.read_imu(root / "imu0_data.csv")
    gt = euroc.read_groundtruth(root / "gt0_data.csv")
    t_imu, t_gt = np.asarray(imu.timestamps), np.asarray(gt.trajectory.timestamps)
    j = np.clip(np.searchsorted(t_gt, t_imu), 0, len(t_gt) - 1)
    gt_index = np.where(np.abs(t_gt[j] - t_imu) < 1e-6, j, -1)
    first = int(np.argmax(gt_index >= 0))
    return Euroc(
        t_imu[first:],
        np.asarray(imu.gyro)[first:],
        np.asarray(imu.accel)[first:],
        gt_index[first:],
        *(np.asarray(a) for a in (gt.trajectory.positions, gt.trajectory.quaternions)),
        *(np.asarray(a) for a in (gt.velocities, gt.gyro_bias, gt.accel_bias)),
    )


def _euroc_state(data: Euroc, k: int, *, with_biases: bool) -> NominalState:
    j = int(data.gt_index[k])
    return make_state(
        jnp.asarray(data.gt_p[j]),
        jnp.asarray(data.gt_q[j]),
        velocity=jnp.asarray(data.gt_v[j]),
        accel_bias=jnp.asarray(data.gt_ba[j]) if with_biases else None,
        gyro_bias=jnp.asarray(data.gt_bw[j]) if with_biases else None,
    )


EUROC_INITIAL_SIGMAS = np.array(
    [0.01] * 3 + [0.05] * 3 + [math.radians(1.0)] * 3 + [0.2] * 3 + [0.05] * 3 + [1e-3] * 3
)
"""Initial standard deviations (δp m, δv m/s, δθ rad, δa_b m/s², δw_b rad/s, δg m/s²): the
state starts at the ground truth (Vicon: mm, about 1 cm/s), biases at zero with sigmas several
times the ADIS16448's typical turn-on bias (gt0: |b_w| 0.08 rad/s, |b_a| 0.14 m/s²)."""


def _euroc_inputs(data: Euroc, n: int, rate: float, sigma_p: float, sigma_deg: float):
    """(RunInputs over the first n IMU samples with gt0 `AbsolutePose` updates at `rate`,
    the update steps)."""
    t, gyro, accel, gidx = data.t[:n], data.gyro[:n], data.accel[:n], data.gt_index[:n]
    # gt0 rows every 1/rate s (40 Hz / rate), at steps k with t[k + 1] = gt time.
    every = int(round(40.0 / rate))
    rows = np.nonzero(gidx >= 0)[0]
    rows = rows[(gidx[rows] - gidx[0]) % every == 0]
    rows = rows[rows > 0]
    j = gidx[rows]
    rotvec = np.asarray(quaternion.log(jnp.asarray(data.gt_q[j])))
    z = np.concatenate([data.gt_p[j], rotvec], axis=1)
    cov = np.diag([sigma_p**2] * 3 + [math.radians(sigma_deg) ** 2] * 3)
    inputs = make_inputs(t, gyro, accel, rows - 1, z, np.tile(cov, (len(rows), 1, 1)))
    return inputs, rows


def euroc_bias_run(
    data: Euroc, *, seconds: float = 20.0, rate: float = 2.0, sigma_p: float = 0.01,
    sigma_deg: float = 0.5, noise: ImuNoise = ADIS16448, nis_after: float | None = None,
) -> dict:
    """ESKF with gt0 `AbsolutePose` updates at `rate`; gyro bias error after `seconds`.

    Returns a dict: `gyro_bias` (3,) estimate, `gyro_bias_gt` (3,), `gyro_bias_error` (3,)
    estimate minus gt0 `b_w` at the end (rad/s), same for the accel bias, `accepted`, `status`
    counts, the final 3-sigma of the gyro bias. With `nis_after` (s) also the NIS of the
    updates from then on: `nis_mean` (6 for a consistent filter) and `nis_inside_95` (the
    fraction inside the 95 % chi-square bound, 0.95 when consistent).
    """
    n = int(round(seconds * 200.0)) + 1
    t, gidx = data.t[:n], data.gt_index[:n]
    inputs, rows = _euroc_inputs(data, n, rate, sigma_p, sigma_deg)
    x0 = _euroc_state(data, 0, with_biases=False)
    initial = eskf.initial_state(x0, jnp.asarray(EUROC_INITIAL_SIGMAS))
    params = eskf.NoiseParams.from_imu_noise(noise)
    out = run_filter(params, inputs, initial, measurements.AbsolutePose())
    k_end = n - 2  # states[n - 2] lies at t[n - 1]; the last step (dt = 0) is a no-op
    bw = np.asarray(out.states.gyro_bias[k_end])
    ba = np.asarray(out.states.accel_bias[k_end])
    j_end = int(gidx[n - 1]) if gidx[n - 1] >= 0 else int(gidx[rows[-1]])
    bw_gt, ba_gt = data.gt_bw[j_end], data.gt_ba[j_end]
    sig = np.sqrt(np.asarray(out.covariance_diag[k_end]))
    status = np.asarray(out.status)
    extra = {}
    if nis_after is not None:
        later = rows[t[rows] >= t[0] + nis_after] - 1
        acc = np.asarray(out.accepted)[later]
        nis = np.asarray(out.nis)[later][acc]
        bound = float(chi2_ppf(0.95, 6))
        extra = {"nis_updates": int(acc.sum()), "nis_mean": float(nis.mean()),
                 "nis_inside_95": float(np.mean(nis <= bound))}  # fmt: skip
    return {
        **extra,
        "seconds": float(t[n - 1] - t[0]),
        "updates": int(len(rows)),
        "accepted": int(np.asarray(out.accepted).sum()),
        "status_nonzero": int((status != 0).sum()),
        "gyro_bias": bw.tolist(),
        "gyro_bias_gt": np.asarray(bw_gt).tolist(),
        "gyro_bias_error": (bw - bw_gt).tolist(),
        "gyro_bias_error_max": float(np.abs(bw - bw_gt).max()),
        "gyro_bias_3sigma": (3 * sig[eskf.WB]).tolist(),
        "accel_bias_error": (ba - ba_gt).tolist(),
        "accel_bias_3sigma": (3 * sig[eskf.AB]).tolist(),
        "finite": bool(np.all(np.isfinite(np.asarray(out.covariance_diag)))),
    }


def euroc_ins_drift(data: Euroc, *, seconds: float = 10.0) -> dict:
    """Pure INS (Euler, 200 Hz) from the gt0 state at the first stamp, position error vs gt0.

    Two runs: biases at gt0's `b_w`, `b_a` of the first stamp ("gt biases"), and biases zero.
    Returns the position error norm (m) after `seconds` for each.
    """
    n = int(round(seconds * 200.0)) + 1
    t = data.t[:n]
    dt = np.append(np.diff(t), 0.0)
    j_end = int(data.gt_index[n - 1])
    p_gt = data.gt_p[j_end]
    res = {"seconds": float(t[n - 1] - t[0])}
    for name, wb in (("with_gt_biases", True), ("zero_biases", False)):
        x0 = _euroc_state(data, 0, with_biases=wb)
        p = ins_positions(x0, data.gyro[:n], data.accel[:n], dt)
        res[name] = float(np.linalg.norm(p[n - 1] - p_gt))
    return res



def euroc_noise_fit(
    data: Euroc, *, fit_seconds: float = 20.0, seconds: float | None = None, rate: float = 2.0,
    steps: int = 40, burn_in: float = 0.0,
) -> dict:
    """Fit the IMU noise densities by the innovation likelihood on the first `fit_seconds`
    (2 Hz pose updates) and judge the filter after them (issue 16's real-data check).

    `tuning.fit(loss="nll", optimizer="lbfgs")` from the ADIS16448 preset on the first
    `fit_seconds`; then the filter runs to `seconds` (None: the whole record) with the preset
    and with the fitted densities, each reporting the NIS of the updates after `fit_seconds`
    (held out) and the gyro-bias error at the end (`euroc_bias_run`). With `burn_in` (s) the
    preset filter runs the first seconds (the biases' start-up transient, which the likelihood
    would otherwise explain by more process noise) and the fit starts from its state there.
    """
    import time

    import jax

    from msjax.filters import tuning

    t0 = time.perf_counter()
    n_fit = int(round(fit_seconds * 200.0)) + 1
    inputs, _ = _euroc_inputs(data, n_fit, rate, 0.01, 0.5)
    initial = eskf.initial_state(_euroc_state(data, 0, with_biases=False),
                                 jnp.asarray(EUROC_INITIAL_SIGMAS))  # fmt: skip
    if burn_in > 0:
        k = int(round(burn_in * 200.0))
        first = jax.tree.map(lambda x: x[:k], inputs)
        initial = run_filter(eskf.NoiseParams.from_imu_noise(ADIS16448), first, initial,
                             measurements.AbsolutePose()).final  # fmt: skip
        inputs = jax.tree.map(lambda x: x[k:], inputs)
    train = (inputs, initial, jnp.zeros((inputs.dt.shape[0], 3)))
    p0 = eskf.NoiseParams.from_imu_noise(ADIS16448)
    model = measurements.AbsolutePose()
    fitted, _ = tuning.fit(p0, train, loss="nll", steps=steps, optimizer="lbfgs", model=model)
    batch = tuning.as_batch(train)
    nll = {name: float(tuning.nll_loss(p, batch, model=model)) for name, p in
           (("preset", p0), ("fitted", fitted))}  # fmt: skip
    total = float(data.t[-1] - data.t[0]) - 0.01 if seconds is None else seconds
    noise = fitted.to_imu_noise()
    runs = {name: euroc_bias_run(data, seconds=total, rate=rate, noise=n, nis_after=fit_seconds)
            for name, n in (("preset", ADIS16448), ("fitted", noise))}  # fmt: skip
    return {
        "fit_seconds": fit_seconds,
        "burn_in": burn_in,
        "fitted": {k: float(v) for k, v in noise._asdict().items()},
        "preset": {k: float(v) for k, v in ADIS16448._asdict().items()},
        "nll": nll,
        "runs": runs,
        "seconds": time.perf_counter() - t0,
    }
