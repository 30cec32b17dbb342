"""The self-initialised filter against the VO and against the filter started from the ground truth.

For each world seed, the synthetic sequence's visible VO is computed once
(`vio.visual.visual_measurements`), then `pipeline.run_sequence` runs twice on it: with the
ground truth (INS and EKF started from the true state of frame 0) and without it (the filter
initialises itself, `msjax.vio.selfinit`, as `msjax run --bag` does). Every trajectory is then
scored against the ground truth by ATE RMSE after the 4-DoF `posyaw` alignment (the freedom a
self-initialised start leaves) and after SE(3). The start's own errors are printed beside:
its velocity (body frame) and tilt against the truth, and its gyro bias error.

    python benchmarks/self_init.py [--sequence NAME] [--seeds 0 1 2] [--duration S] [--quick]

Results: `benchmarks/results/self_init.json` (`--quick`: seed 0 only, 4 s, `.quick.json`).
"""

import argparse
import dataclasses

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
from _common import machine, write_results  # noqa: E402

from msjax.data import synthetic  # noqa: E402
from msjax.eval import metrics  # noqa: E402
from msjax.geometry import quaternion  # noqa: E402
from msjax.vio import pipeline, visual  # noqa: E402


def _ate(gt, traj, align: str) -> float:
    return float(metrics.ate(gt, traj, align=align).stats["rmse"])


def _start_errors(seq, gt, init: dict, ekf) -> dict:
    """The self-initialised start against the truth at frame 0."""
    r_est = np.asarray(quaternion.to_matrix(np.asarray(ekf.quaternions[0])))
    r_true = np.asarray(quaternion.to_matrix(np.asarray(gt.quaternions[0])))
    down = np.array([0.0, 0.0, -1.0])
    tilt = float(np.arccos(np.clip((r_est.T @ down) @ (r_true.T @ down), -1.0, 1.0)))
    truth = seq.groundtruth
    dv = r_est.T @ np.asarray(init["velocity"]) - r_true.T @ np.asarray(truth.velocities)[0]
    db = np.asarray(init["gyro_bias"]) - np.asarray(truth.gyro_bias)[0]
    return {"method": init["method"], "frames": init["frames"], "tilt_rad": tilt,
            "velocity_error_m_s": float(np.linalg.norm(dv)),
            "gyro_bias_error_rad_s": float(np.linalg.norm(db))}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", default="traj1-none-empty")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--duration", type=float, default=8.0)
    ap.add_argument("--quick", action="store_true", help="seed 0, 4 s")
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.duration = [0], 4.0
    rows = []
    head = (f"{'seed':>4}  {'start':>15}  {'VO':>7}  {'EKF self':>8}  {'EKF GT':>7}  "
            f"{'INS self':>8}  {'INS GT':>7}   start errors (tilt rad, |dv| m/s, |db| rad/s)")
    print(f"{args.sequence}, {args.duration:g} s, visible; ATE RMSE (m) after posyaw alignment")
    print(head)
    for seed in args.seeds:
        seq = synthetic.sequence(args.sequence, seed=seed, duration=args.duration)
        n = len(seq.cameras["visible_left"].timestamps)
        vm = visual.visual_measurements(seq, "visible", n, progress=False)
        def measure(config, vm=vm):
            return vm

        with_gt = pipeline.run_sequence(seq, ["visible"], measure=measure, progress=False)
        alone = pipeline.run_sequence(dataclasses.replace(seq, groundtruth=None), ["visible"],
                                      measure=measure, progress=False)  # fmt: skip
        gt = with_gt["groundtruth"]
        row: dict = {"seed": seed}
        for label, out in (("gt_start", with_gt), ("self_init", alone)):
            trajs = out["trajectories"]["visible"]
            row[label] = {m: {a: _ate(gt, t, a) for a in ("posyaw", "se3")}
                          for m, t in trajs.items()}  # fmt: skip
        init = alone["init"]["visible"]
        row["start"] = _start_errors(seq, gt, init, alone["trajectories"]["visible"]["ekf"])
        rows.append(row)
        g, s, st = row["gt_start"], row["self_init"], row["start"]
        print(f"{seed:>4}  {st['method']:>15}  {s['vo']['posyaw']:7.4f}  "
              f"{s['ekf']['posyaw']:8.4f}  {g['ekf']['posyaw']:7.4f}  {s['ins']['posyaw']:8.4f}  "
              f"{g['ins']['posyaw']:7.4f}   {st['tilt_rad']:.4f}, {st['velocity_error_m_s']:.4f}, "
              f"{st['gyro_bias_error_rad_s']:.5f}")  # fmt: skip
    payload = {"machine": machine(), "sequence": args.sequence, "duration": args.duration,
               "quick": args.quick, "rows": rows}  # fmt: skip
    print(f"wrote {write_results('self_init', payload)}")


if __name__ == "__main__":
    main()
