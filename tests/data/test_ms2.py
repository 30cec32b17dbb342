"""MS2 loader on a small fixture folder generated here (layout documented in msjax/data/ms2.py)."""

import cv2
import numpy as np
import pytest

from msjax.data._text import DataFormatError
from msjax.data.ms2 import read_sequence

SEQ = "_2021-08-06-11-23-45"


def _calib():
    eye, zero = np.eye(3), np.zeros((3, 1))
    k = lambda f, cx, cy: np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])  # noqa: E731
    return {
        "K_rgbL": k(764.5, 20.0, 15.0),
        "K_rgbR": k(764.5, 20.0, 15.0),
        "K_thrL": k(387.8, 8.0, 6.0),
        "K_thrR": k(387.8, 8.0, 6.0),
        "R_rgbR": eye,
        "T_rgbR": np.array([[-299.18420531], [0], [0]]),
        "R_thrR": eye,
        "T_thrR": np.array([[-303.89951424], [0], [0]]),
        "R_nir2rgb": eye,
        "T_nir2rgb": np.array([[53.9], [1.6], [22.5]]),
        "R_nir2thr": eye,
        "T_nir2thr": np.array([[65.3], [326.9], [590.7]]),
        "R_nir2imu": np.array([[0, 0, -1.0], [-1, 0, 0], [0, 1, 0]]),
        "T_nir2imu": zero,
    }


def _fixture(root, rng, n=3):
    sync = root / "sync_data" / SEQ
    images = {}
    for key, dtype, shape in (("rgb", np.uint8, (30, 40, 3)), ("thr", np.uint16, (12, 16))):
        for side in ("left", "right"):
            folder = sync / key / f"img_{side}"
            folder.mkdir(parents=True)
            for i in range(n):
                img = rng.integers(0, np.iinfo(dtype).max, shape, endpoint=True).astype(dtype)
                cv2.imwrite(str(folder / f"{i:06d}.png"), img)
                images[key, side, i] = img
    np.save(sync / "calib.npy", _calib(), allow_pickle=True)
    odom = root / "odom" / SEQ / "rgb"
    odom.mkdir(parents=True)
    for i in range(n):
        m = np.eye(4)
        m[2, 3] = 1.5 * i  # camera moves along its optical axis
        np.savetxt(odom / f"{i:06d}.txt", m)
    return images


def test_read_fixture(tmp_path, rng):
    images = _fixture(tmp_path, rng)
    seq = read_sequence(tmp_path, SEQ, rate_hz=10.0)
    assert dict(seq.stereo_pairs) == {
        "visible": ("visible_left", "visible_right"),
        "thermal": ("thermal_left", "thermal_right"),
    }
    thr = seq.cameras["thermal_right"]
    assert thr.modality == "thermal" and thr.resolution == (16, 12)
    np.testing.assert_array_equal(thr.images[2], images["thr", "right", 2])
    assert thr.images[2].dtype == np.uint16
    np.testing.assert_array_equal(seq.cameras["visible_left"].images[0], images["rgb", "left", 0])
    np.testing.assert_array_equal(thr.timestamps, [0.0, 0.1, 0.2])
    assert tuple(seq.cameras["visible_left"].camera) == (764.5, 764.5, 20.0, 15.0)
    # baselines from T_*R in mm; 1e-12: float64 algebra on metre-scale numbers
    assert float(seq.stereo_rig("visible").baseline) == pytest.approx(0.29918420531, abs=1e-12)
    assert float(seq.stereo_rig("thermal").baseline) == pytest.approx(0.30389951424, abs=1e-12)
    # camera z (forward) is body -x under R_nir2imu, so 1.5 m per frame along -x of the body
    gt = seq.groundtruth.trajectory
    np.testing.assert_allclose(gt.positions, [[0, 0, 0], [-1.5, 0, 0], [-3, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(gt.quaternions, np.tile([1.0, 0, 0, 0], (3, 1)), atol=1e-12)


def test_mismatched_left_right(tmp_path, rng):
    _fixture(tmp_path, rng)
    (tmp_path / "sync_data" / SEQ / "thr" / "img_right" / "000002.png").unlink()
    with pytest.raises(DataFormatError, match="different file names"):
        read_sequence(tmp_path, SEQ)


def test_calib_missing_key(tmp_path, rng):
    _fixture(tmp_path, rng)
    calib = _calib()
    del calib["K_thrL"]
    np.save(tmp_path / "sync_data" / SEQ / "calib.npy", calib, allow_pickle=True)
    with pytest.raises(DataFormatError, match=r"calib\.npy: missing key 'K_thrL'"):
        read_sequence(tmp_path, SEQ)


class _Evil:
    """Unpickling this would call os.system (the marker file shows whether it ran)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def test_malicious_calib_pickle_is_refused_and_runs_nothing(tmp_path, rng):
    _fixture(tmp_path, rng)
    marker = tmp_path / "pwned"
    calib = _calib()
    calib["K_rgbL"] = _Evil(marker)
    np.save(tmp_path / "sync_data" / SEQ / "calib.npy", calib, allow_pickle=True)
    with pytest.raises(DataFormatError, match=r"calib\.npy: not a plain calibration pickle: "
                                              r"refusing to load posix\.system"):
        read_sequence(tmp_path, SEQ)
    assert not marker.exists()
    # builtins.eval / getattr chains are refused the same way.
    import pickle

    class _Eval:
        def __reduce__(self):
            return (eval, ("1 + 1",))

    with open(tmp_path / "sync_data" / SEQ / "calib.npy", "wb") as f:
        np.lib.format.write_array_header_1_0(
            f, {"descr": "|O", "fortran_order": False, "shape": ()})
        pickle.dump(_Eval(), f, protocol=3)
    with pytest.raises(DataFormatError, match=r"refusing to load builtins\.eval"):
        read_sequence(tmp_path, SEQ)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [("R_rgbR", 2 * np.eye(3), "not a rotation"), ("K_thrL", np.full((3, 3), np.nan),
     "non-finite"), ("T_thrR", "abc", "not numeric"), ("K_rgbR", np.zeros((3, 3)), "focal")],
)
def test_calib_malformed_values(tmp_path, rng, key, value, message):
    _fixture(tmp_path, rng)
    calib = _calib()
    calib[key] = value
    np.save(tmp_path / "sync_data" / SEQ / "calib.npy", calib, allow_pickle=True)
    with pytest.raises(DataFormatError, match=rf"calib\.npy: '{key}'.*{message}"):
        read_sequence(tmp_path, SEQ)
