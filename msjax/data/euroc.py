"""EuRoC / ASL folders (Burri et al., IJRR 2016): IMU, ground truth, camera YAMLs, images; writer.

Layout read (`<root>/mav0/...`, or the same folders directly under `<root>`):
- `imu0/data.csv[.gz]`: `timestamp [ns], w_RS_S_xyz [rad/s], a_RS_S_xyz [m/s²]` (body/IMU frame S).
- `camN/data.csv` (`timestamp [ns], filename`), `camN/data/<filename>` images, `camN/sensor.yaml`
  (OpenCV `%YAML:1.0`: `T_BS` camera-to-body 4x4, `rate_hz`, `resolution`, `intrinsics`
  `[fu, fv, cu, cv]`, `distortion_coefficients` radial-tangential `[k1, k2, p1, p2]`).
- ground truth: `state_groundtruth_estimate0/data.csv` (17 columns: ns, `p_RS_R` xyz, `q_RS` wxyz,
  `v_RS_R` xyz, `b_w` xyz, `b_a` xyz; or 8 columns: ns, p, q), else `gt0/data.csv`, else the one
  csv in `groundtruth/` (OpenVINS's refined EuRoC ground truth has the same 17 columns).
- `msjax.json` (written by `write_sequence`): sequence name, stereo pairs, ground-truth fields
  present, and plain-data metadata.

Timestamps: `seconds = ns / 1e9` (float64 division of the int64 value) and back
`ns = round(seconds * 1e9)`, which recovers every timestamp made as `ns / 1e9` exactly.

The reader is `msjax.data.euroc_reader`, the camera YAMLs `msjax.data.euroc_calib`, the writer
`msjax.data.euroc_writer`; this module re-exports their public names.

Public names: `CameraInfo`, `read_imu`, `read_groundtruth`, `read_camera_yaml`, `read_sequence`,
`write_sequence`.
"""

from msjax.data.euroc_calib import CameraInfo, read_camera_yaml
from msjax.data.euroc_reader import (
    ns_from_seconds,
    read_groundtruth,
    read_imu,
    read_sequence,
    seconds_from_ns,
)
from msjax.data.euroc_writer import write_sequence

__all__ = [
    "CameraInfo",
    "ns_from_seconds",
    "read_camera_yaml",
    "read_groundtruth",
    "read_imu",
    "read_sequence",
    "seconds_from_ns",
    "write_sequence",
]
