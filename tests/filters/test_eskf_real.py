"""ESKF acceptance on real data (issue "INS and error-state EKF", DESIGN.md §5).

The experiments live in `msjax.studies.euroc_bias` and `msjax.studies.kitti_gps`
(`benchmarks/real_data.py` runs them and prints the full table); these tests run the same
functions on the shared data and skip when it is absent. One `eskf.run` compile per model type
and input length: EuRoC (AbsolutePose, 20 s) and KITTI (Position, whole drive).
"""

import numpy as np
import pytest

from msjax.studies import euroc_bias, kitti_gps


@pytest.fixture(scope="module")
def euroc_data():
    from tests.conftest import data_dir, missing_data

    root = data_dir()
    if root is None or not (root / euroc_bias.EUROC).is_dir():
        missing_data(euroc_bias.EUROC)
    return euroc_bias.euroc_load(root / euroc_bias.EUROC)


@pytest.fixture(scope="module")
def kitti_data():
    from tests.conftest import data_dir, missing_data

    root = data_dir()
    if root is None or not (root / kitti_gps.KITTI).is_dir():
        missing_data(kitti_gps.KITTI)
    return kitti_gps.kitti_load(root / kitti_gps.KITTI)


def test_euroc_gyro_bias_from_pose_updates(shared_data, euroc_data):
    """Gyro bias after 20 s of 2 Hz gt0 pose updates is within 2e-3 rad/s of gt0's b_w.

    2e-3 rad/s is the issue's acceptance bound. We measure 5.0e-4 (x), 2e-5 (y, z); the
    filter starts from zero bias (|b_w| = 0.078 rad/s), so the bound is 40x tighter than the
    initial error: an ESKF whose bias coupling (F_x's δθ-δw_b block) or update is wrong fails.
    """
    r = euroc_bias.euroc_bias_run(euroc_data, seconds=20.0, rate=2.0)
    assert r["finite"]
    assert r["updates"] == 40 and r["accepted"] == 40
    assert abs(r["seconds"] - 20.0) < 1e-6
    err = np.abs(np.asarray(r["gyro_bias_error"]))
    assert np.all(err < 2e-3), r["gyro_bias_error"]
    # The initial error was the whole bias: the estimate moved from 0 to gt0's value.
    assert np.linalg.norm(r["gyro_bias_gt"]) > 0.05


def test_euroc_ins_drift_10s(shared_data, euroc_data):
    """Pure INS over 10 s: gt biases subtracted drifts far less than zero biases.

    Measured 1.57 m with gt0's biases, 121 m without. Bounds: < 3 m (about 2x the measured
    value: Euler at 200 Hz on a 36 m flight, the gt0 biases are themselves estimates) and
    > 30 m without biases (|b_w| 0.078 rad/s tilts gravity by ~0.4 rad within 10 s).
    """
    r = euroc_bias.euroc_ins_drift(euroc_data, seconds=10.0)
    assert r["with_gt_biases"] < 3.0
    assert r["zero_biases"] > 30.0
    assert r["with_gt_biases"] < r["zero_biases"] / 10


def test_kitti_gps_eskf_beats_raw_gps(shared_data, kitti_data):
    """ESKF + 1 Hz GPS on the whole KITTI 00 drive scores below the raw GPS's 0.878 m.

    README protocol (0.05 s association, SE(3) alignment, position ATE against cam0 ground
    truth, estimated IMU poses moved to cam0 by the calibration). The raw GPS score is
    recomputed here (0.878 m, to 1e-3: the README's three digits). Measured ESKF: 0.620 m
    against cam0, 0.623 m against the IMU-frame ground truth; we assert the issue's target
    0.878 m and that at most 4 fixes were gated (the gated filter with a wrong noise model
    loses lock and gates every later fix, which this catches).
    """
    gps = kitti_gps.kitti_gps_scores(kitti_data)
    assert abs(gps["vs_cam0"]["rmse"] - 0.878) < 1e-3
    assert abs(gps["vs_imu"]["rmse"] - 0.638) < 1e-3
    r = kitti_gps.kitti_eskf(kitti_data)
    assert r["finite"]
    # 469 fixes is a fact of the drive's GPS file. Gating: the 99.9 % chi-square gate (3 dof)
    # rejects a fix of a consistent filter with probability 1e-3, so the gated count is about
    # Poisson(0.47) and P(5 or more) = 1.3e-4 (measured: none gated). A filter that loses lock
    # gates every later fix, hundreds, so at least 465 accepted still catches it.
    assert r["fixes"] == 469 and r["accepted"] >= r["fixes"] - 4
    # About 4540 ground-truth poses over 0.05 s nearest-stamp association (10 Hz GT, 100 Hz
    # estimate): the estimate covers the drive.
    assert r["vs_cam0"]["pairs"] > 4400
    assert r["vs_cam0"]["rmse"] < 0.878
    assert r["vs_imu"]["rmse"] < 0.878


@pytest.mark.slow  # L-BFGS through the ESKF over half the drive (~23 000 IMU steps)
def test_kitti_imu_noise_fitted_by_nll_replaces_the_hand_tuned_inflation(shared_data, kitti_data):
    """Issue 16's real-data check: the four IMU densities fitted by the innovation likelihood on
    the first half of KITTI 00 (no ground truth), from gtsam's sigmas as given (with which the
    gated filter loses lock: observed 36 of 469 fixes kept, 16 km ATE), keep every fix of the
    whole drive and score on the second half as the hand-tuned 30x inflation does (observed
    with 40 steps: 0.679 against 0.676 m vs cam0; a fitted training NLL of -1.93 per fix against
    the hand-tuned -1.30). Asserted: a better training likelihood than both, every fix kept,
    and a held-out ATE within 10 % of the hand-tuned filter's."""
    r = kitti_gps.kitti_noise_fit(kitti_data, steps=40)
    nll, held = r["nll"], r["heldout"]
    assert nll["fitted"] < nll["hand_tuned"] < nll["start"]
    assert held["start"]["accepted"] < 100  # the starting densities lose lock
    fit, hand = held["fitted"], held["hand_tuned"]
    assert fit["finite"] and fit["accepted"] >= fit["fixes"] - 4
    assert fit["vs_cam0"]["rmse"] < 1.1 * hand["vs_cam0"]["rmse"]


@pytest.mark.slow
def test_euroc_imu_noise_fitted_on_20_s(shared_data, euroc_data):
    """The IMU densities fitted by the likelihood on V1_02's first 20 s (2 Hz pose updates):
    a better training likelihood than the ADIS16448 preset, and on the 19 held-out seconds a
    filter that is finite, accepts every update and estimates the gyro bias to 1e-3 rad/s.
    Observed: the fit raises the gyro density 13x and the held-out NIS falls to 1.96 (mean,
    6 expected; preset 6.95), so the fit over-inflates on so short a record (README)."""
    r = euroc_bias.euroc_noise_fit(euroc_data, steps=40)
    assert r["nll"]["fitted"] < r["nll"]["preset"]
    fitted = r["runs"]["fitted"]
    assert fitted["finite"] and fitted["accepted"] == fitted["updates"]
    assert fitted["gyro_bias_error_max"] < 1e-3
    assert 0.5 < fitted["nis_mean"] < 12.0
