"""The ESKF on real data: EuRoC V1_02 gyro-bias estimation and KITTI 00 IMU + GPS (DESIGN.md §5).

Run as `python benchmarks/real_data.py [--quick] [--data DIR]`. It prints a table and writes
`benchmarks/results/real_data.json`. The experiments are library code, which
`tests/filters/test_eskf_real.py` also runs, so the test and this script measure the same thing:

1. EuRoC V1_02_medium (`msjax.studies.euroc_bias`): ESKF with `AbsolutePose` updates from the
   ground truth at 2 Hz, its gyro bias after 20 s against gt0's; pure INS drift over 10 s.
2. KITTI 00 (`msjax.studies.kitti_gps`): ESKF with every 1 Hz GPS fix as a `Position`
   measurement, scored with the folder README's protocol (position ATE against cam0 and against
   the IMU-frame ground truth), beside the raw GPS fixes and the INS alone.

Their module docstrings give the settings and the reasons for them.
"""

import argparse
import os
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from msjax.studies.euroc_bias import (  # noqa: E402
    EUROC,
    euroc_bias_run,
    euroc_ins_drift,
    euroc_load,
)
from msjax.studies.kitti_gps import (  # noqa: E402
    KITTI,
    KITTI_IMU_NOISE,
    kitti_cam0_lever_arm,
    kitti_eskf,
    kitti_gps_scores,
    kitti_ins,
    kitti_load,
)


def main(argv=None) -> None:
    """Run both experiments, print a table, write benchmarks/results/real_data.json."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="EuRoC + KITTI first 120 s only")
    parser.add_argument("--data", default=None, help="shared data folder (default ../shared/data)")
    args = parser.parse_args(argv)
    here = pathlib.Path(__file__).resolve().parents[1]
    default = here.parent / "shared" / "data"
    root = pathlib.Path(args.data or os.environ.get("MSJAX_DATA") or default)
    from _common import machine, write_results  # on sys.path when run as a script

    results: dict = {"machine": machine(), "quick": args.quick}
    t0 = time.perf_counter()

    ev = euroc_load(root / EUROC)
    results["euroc"] = {"bias_20s": euroc_bias_run(ev), "ins_10s": euroc_ins_drift(ev)}
    kd = kitti_load(root / KITTI)
    seconds = 120.0 if args.quick else None
    results["kitti"] = {
        "gps_raw": kitti_gps_scores(kd),
        "eskf": kitti_eskf(kd, seconds=seconds),
        "eskf_cam0_lever_arm": kitti_eskf(
            kd, seconds=seconds, lever_arm=tuple(kitti_cam0_lever_arm())
        ),
        "eskf_no_gate": kitti_eskf(kd, seconds=seconds, gate_p=None),
        "eskf_gtsam_sigmas": kitti_eskf(kd, seconds=seconds, noise=KITTI_IMU_NOISE),
        "eskf_gtsam_sigmas_no_gate": kitti_eskf(
            kd, seconds=seconds, noise=KITTI_IMU_NOISE, gate_p=None
        ),
        "ins": kitti_ins(kd),
    }
    if not args.quick:
        results["kitti"]["gps_sigma_scan"] = {
            f"{s:g}": kitti_eskf(kd, sigma=s) for s in (0.15, 0.5, 1.0)
        }
    results["seconds"] = time.perf_counter() - t0

    e, k = results["euroc"], results["kitti"]
    b = e["bias_20s"]
    print("EuRoC V1_02 (ADIS16448, AbsolutePose from gt0 at 2 Hz, 1 cm / 0.5 deg)")
    print(f"  gyro bias error after {b['seconds']:.1f} s: {np.round(b['gyro_bias_error'], 5)} "
          f"rad/s (max {b['gyro_bias_error_max']:.2e}, target < 2e-3)")
    print(f"  INS 10 s position error: with gt biases {e['ins_10s']['with_gt_biases']:.3f} m, "
          f"zero biases {e['ins_10s']['zero_biases']:.3f} m")
    print(f"KITTI 00 ({'first 120 s' if args.quick else 'full 469.6 s'}), position ATE RMSE (m)")
    print(f"  {'method':34s} {'vs cam0 GT':>10s} {'vs IMU GT':>10s} {'acc/fixes':>10s} {'NIS':>6s}")
    g = k["gps_raw"]
    label = "raw GPS fixes (whole drive)"
    print(f"  {label:34s} {g['vs_cam0']['rmse']:10.3f} {g['vs_imu']['rmse']:10.3f}")
    rows = [("eskf", "ESKF + GPS (lever arm 0)"),
            ("eskf_cam0_lever_arm", "ESKF + GPS (lever arm = cam0)"),
            ("eskf_no_gate", "ESKF + GPS (no gating)"),
            ("eskf_gtsam_sigmas", "ESKF, gtsam sigmas as given"),
            ("eskf_gtsam_sigmas_no_gate", "ESKF, gtsam sigmas, no gating")]
    scan = k.get("gps_sigma_scan", {})
    rows += [(f"gps_sigma_scan/{s}", f"ESKF + GPS sigma {s} m") for s in scan]
    for key, label in rows:
        r = k["gps_sigma_scan"][key.split("/")[1]] if "/" in key else k[key]
        print(f"  {label:34s} {r['vs_cam0']['rmse']:10.3f} {r['vs_imu']['rmse']:10.3f} "
              f"{r['accepted']:4d}/{r['fixes']:<5d} {r['mean_nis']:6.2f}")
    for name, errs in k["ins"].items():
        print(f"  INS alone {name}: " + ", ".join(f"{h} {v:.2f} m" for h, v in errs.items()))
    print(f"total {results['seconds']:.1f} s")
    out = write_results("real_data", results)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
