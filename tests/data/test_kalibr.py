"""Tests of msjax.data.kalibr (issue 18 item 3): Kalibr's camchain and IMU files."""

import numpy as np
import pytest

from msjax.data import kalibr, synthetic_grid
from msjax.data.calibration import CameraCalibration, RigCalibration
from msjax.errors import InputError
from msjax.filters import imu
from msjax.geometry import se3

# The example of Kalibr's wiki ("yaml formats", camchain-imucam), as documented: cam1 there is
# an omnidirectional camera.
WIKI_CAMCHAIN = """\
cam0:
  camera_model: pinhole
  intrinsics: [461.629, 460.152, 362.680, 246.049]
  distortion_model: radtan
  distortion_coeffs: [-0.27695497, 0.06712482, 0.00087538, 0.00011556]
  T_cam_imu:
  - [0.01779318, 0.99967549,-0.01822936, 0.07008565]
  - [-0.9998017, 0.01795239, 0.00860714,-0.01771023]
  - [0.00893160, 0.01807260, 0.99979678, 0.00399246]
  - [0.0, 0.0, 0.0, 1.0]
  timeshift_cam_imu: -8.121e-05
  rostopic: /cam0/image_raw
  resolution: [752, 480]
cam1:
  camera_model: omni
  intrinsics: [0.80065662, 833.006, 830.345, 373.850, 253.749]
  distortion_model: radtan
  distortion_coeffs: [-0.33518750, 0.13211436, 0.00055967, 0.00057686]
  T_cn_cnm1:
  - [ 0.99998854, 0.00216014, 0.00427195,-0.11003785]
  - [-0.00221074, 0.99992702, 0.01187697, 0.00045792]
  - [-0.00424598,-0.01188627, 0.99992034,-0.00064487]
  - [0.0, 0.0, 0.0, 1.0]
  T_cam_imu:
  - [ 0.01567142, 0.99978002,-0.01393948,-0.03997419]
  - [-0.99966203, 0.01595569, 0.02052137,-0.01735854]
  - [ 0.02073927, 0.01361317, 0.99969223, 0.00326019]
  - [0.0, 0.0, 0.0, 1.0]
  timeshift_cam_imu: -8.681e-05
  rostopic: /cam1/image_raw
  resolution: [752, 480]
"""

# The same chain with cam1 a pinhole camera (its omni intrinsics minus the mirror parameter).
PINHOLE_CAMCHAIN = WIKI_CAMCHAIN.replace("camera_model: omni", "camera_model: pinhole").replace(
    "[0.80065662, 833.006, 830.345, 373.850, 253.749]", "[833.006, 830.345, 373.850, 253.749]")

# Kalibr's input imu.yaml (wiki), flat.
WIKI_IMU = """\
#Accelerometers
accelerometer_noise_density: 1.86e-03   #Noise density (continuous-time)
accelerometer_random_walk:   4.33e-04   #Bias random walk
#Gyroscopes
gyroscope_noise_density:     1.87e-04   #Noise density (continuous-time)
gyroscope_random_walk:       2.66e-05   #Bias random walk
rostopic:                    /imu0      #the IMU ROS topic
update_rate:                 200.0      #Hz (for discretization of the values above)
"""


def _matrix(rows):
    return np.array(rows, dtype=np.float64)


def test_reads_kalibrs_documented_camchain(tmp_path):
    path = tmp_path / "camchain-imucam.yaml"
    path.write_text(WIKI_CAMCHAIN)
    with pytest.raises(InputError, match="cam1: camera_model 'omni' is not supported"):
        kalibr.read_camchain(path)
    # The same chain with cam1 a pinhole camera reads; T_bc is the inverse of T_cam_imu.
    pinhole = PINHOLE_CAMCHAIN
    path.write_text(pinhole)
    chain = kalibr.read_camchain(path)
    cam0, cam1 = chain.rig.cameras["cam0"], chain.rig.cameras["cam1"]
    assert list(chain.rig.cameras) == ["cam0", "cam1"]
    assert chain.rig.stereo_pairs == {"visible": ("cam0", "cam1")}
    assert cam0.modality == cam1.modality == "visible" and cam0.resolution == (752, 480)
    np.testing.assert_allclose([float(v) for v in cam0.camera], [461.629, 460.152, 362.680,
                                                                 246.049])  # fmt: skip
    np.testing.assert_allclose(cam1.distortion, [-0.33518750, 0.13211436, 0.00055967, 0.00057686])
    t_cam_imu = _matrix([[0.01779318, 0.99967549, -0.01822936, 0.07008565],
                         [-0.9998017, 0.01795239, 0.00860714, -0.01771023],
                         [0.00893160, 0.01807260, 0.99979678, 0.00399246], [0, 0, 0, 1.0]])
    # To Kalibr's 8 digits (its R is a rotation to 2e-7; msjax takes the nearest rotation).
    np.testing.assert_allclose(se3.as_matrix(cam0.body_from_camera), np.linalg.inv(t_cam_imu),
                               atol=1e-6)  # fmt: skip
    r = np.asarray(cam0.body_from_camera.rotation)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-14)
    assert chain.timeshift == {"cam0": -8.121e-05, "cam1": -8.681e-05}
    assert chain.rostopic == {"cam0": "/cam0/image_raw", "cam1": "/cam1/image_raw"}
    assert chain.distortion_model == {"cam0": "radtan", "cam1": "radtan"}
    # Without its own T_cam_imu, cam1 chains T_cn_cnm1 from cam0: the same to Kalibr's 8 digits.
    chained = kalibr.read_camchain(_without_t_cam_imu_of_cam1(pinhole, tmp_path))
    np.testing.assert_allclose(se3.as_matrix(chained.rig.cameras["cam1"].body_from_camera),
                               se3.as_matrix(cam1.body_from_camera), atol=1e-6)  # fmt: skip


def _without_t_cam_imu_of_cam1(text, tmp_path):
    head, cam1 = text.split("cam1:\n")
    lines = cam1.splitlines(keepends=True)
    i = next(k for k, line in enumerate(lines) if line.startswith("  T_cam_imu:"))
    path = tmp_path / "chain.yaml"
    path.write_text(head + "cam1:\n" + "".join(lines[:i] + lines[i + 5:]))
    return path


def test_reads_kalibrs_documented_imu_file(tmp_path):
    path = tmp_path / "imu.yaml"
    path.write_text(WIKI_IMU)
    got = kalibr.read_imu(path)
    assert got.noise == imu.ImuNoise(1.86e-03, 1.87e-04, 4.33e-04, 2.66e-05)
    assert got.rostopic == "/imu0" and got.update_rate == 200.0
    # Kalibr's output files nest the same keys under imu0.
    nested = tmp_path / "imu-out.yaml"
    nested.write_text("imu0:\n" + "".join("  " + line + "\n" for line in WIKI_IMU.splitlines()))
    assert kalibr.read_imu(nested) == got
    path.write_text(WIKI_IMU.replace("gyroscope_random_walk", "gyro_walk"))
    with pytest.raises(InputError, match="missing gyroscope_random_walk"):
        kalibr.read_imu(path)


def synthetic_rig() -> RigCalibration:
    cams = {name: CameraCalibration(name, modality, cam, wh, t_bc)
            for name, (modality, cam, wh, t_bc) in synthetic_grid.rig((160, 120)).items()}
    return RigCalibration(cams)


def test_synthetic_rig_round_trip_and_parameter_route(tmp_path):
    rig = synthetic_rig()
    keys = kalibr.write_camchain(tmp_path / "camchain.yaml", rig,
                                 timeshift={"thermal_left": 0.002})  # fmt: skip
    assert keys == ["cam0", "cam1", "cam2", "cam3"]
    back = kalibr.read_camchain(tmp_path / "camchain.yaml")
    name_of = dict(zip(keys, rig.cameras, strict=True))
    for key, cam in back.rig.cameras.items():
        want = rig.cameras[name_of[key]]
        assert cam.modality == want.modality and cam.resolution == want.resolution
        np.testing.assert_allclose([float(v) for v in cam.camera],
                                   [float(v) for v in want.camera])  # fmt: skip
        np.testing.assert_allclose(se3.as_matrix(cam.body_from_camera),
                                   se3.as_matrix(want.body_from_camera), atol=1e-12)  # fmt: skip
    # The pair rule gives the synthetic data set's own pairs.
    pairs = {k: tuple(name_of[c] for c in v) for k, v in back.rig.stereo_pairs.items()}
    assert pairs == {"visible": ("visible_left", "visible_right"),
                     "thermal": ("thermal_left", "thermal_right"),
                     "multispectral": ("visible_left", "thermal_left")}  # fmt: skip
    assert back.timeshift["cam2"] == 0.002 and back.rostopic["cam0"] == "/visible_left/image_raw"
    # The IMU file and the filter's parameter route (VioParams.replace(imu_noise=...)).
    from msjax.vio import params as vio_params

    noise = imu.ImuNoise(2e-3, 1.7e-4, 3e-3, 2e-5)
    kalibr.write_imu(tmp_path / "imu.yaml", noise, update_rate=400.0)
    got = kalibr.read_imu(tmp_path / "imu.yaml")
    assert got.noise == noise and got.update_rate == 400.0
    params = vio_params.for_source("msjax.data.synthetic").replace(imu_noise=got.noise)
    np.testing.assert_allclose([float(v) for v in params.noise()], list(noise), rtol=1e-12)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda t: t.replace("0.07008565]", "0.07008565, 1]"), "T_cam_imu must be"),
    (lambda t: t.replace("[0.01779318, 0.99967549", "[0.5, 0.99967549"), "not a rigid transform"),
    (lambda t: t.replace("-0.11003785]", "-0.21003785]"), "T_cam_imu and T_cn_cnm1 disagree"),
    (lambda t: t.replace("distortion_model: radtan", "distortion_model: fov", 1),
     "distortion_model 'fov'"),
    (lambda t: t.replace("  T_cam_imu:\n  - [0.01779318", "  T_imu:\n  - [0.01779318"),
     "cam0 has no T_cam_imu"),
    (lambda t: "just text", "expected a mapping"),
    (lambda t: "cam0: [1, 2", "not YAML"),
])  # fmt: skip
def test_bad_camchains_are_refused_with_the_file_named(tmp_path, edit, message):
    pinhole = PINHOLE_CAMCHAIN
    path = tmp_path / "bad.yaml"
    path.write_text(edit(pinhole))
    with pytest.raises(InputError, match=message) as err:
        kalibr.read_camchain(path)
    assert str(path) in str(err.value)
    with pytest.raises(InputError, match="cannot read"):
        kalibr.read_camchain(tmp_path / "missing.yaml")
