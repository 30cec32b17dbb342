"""Latency per frame of the online estimator (`msjax.vio.Estimator`) against the batch path.

On the default synthetic sequence (traj1-none-empty, 640x480 visible pair, 20 Hz frames,
200 Hz IMU) the estimator is fed IMU samples and frames one at a time; each frame's front-end,
back-end and filter times are taken apart, the first pair (which compiles the one-pair
back-end and the interval filter) reported separately from the p50 / p99 over the others. In the
same process the batch path (`pipeline.run_sequence`, the front-end on one thread per core and
the back-end batched over the pairs) runs the same frames, twice so its second run is free of
compilation; the ratio is the online per-frame time over the batch's per-pair time. The online
trajectory's largest difference from the batch EKF is printed too (they are the same
functions).

    python benchmarks/online.py [--frames N] [--quick]

Results: `benchmarks/results/online.json` (`--quick`: 20 frames, `.quick.json`).
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
from _common import machine, write_results  # noqa: E402

from msjax.data import synthetic  # noqa: E402
from msjax.vio import params as vp  # noqa: E402
from msjax.vio import pipeline  # noqa: E402
from msjax.vio.estimator import Estimator  # noqa: E402
from msjax.vio.frames import initial_nominal, prepare  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--quick", action="store_true", help="20 frames")
    args = ap.parse_args()
    n = 20 if args.quick else args.frames
    seq = synthetic.sequence("traj1-none-empty", duration=max(8.0, n / 20.0))
    synthetic.render_all(seq, progress=False)  # rendering is not part of either path
    fr = prepare(seq, "visible_left", n)
    est = Estimator(seq.rig, "visible", params=vp.for_sequence(seq), start=initial_nominal(fr),
                    start_time=fr.times[0])  # fmt: skip
    t_imu = np.asarray(seq.imu.timestamps)
    gyro, accel = np.asarray(seq.imu.gyro), np.asarray(seq.imu.accel)
    frames = [seq.frame(k, est.frontend.cameras) for k in range(n)]  # read before timing
    i, out, wall = 0, [], []
    for k in range(n):
        while i < t_imu.size and t_imu[i] <= fr.times[k] + 1e-6:
            est.add_imu(t_imu[i], gyro[i], accel[i])
            i += 1
        t0 = time.perf_counter()
        res = est.add_frame(fr.times[k], frames[k])
        if res is not None:
            out.append(res)
            wall.append(time.perf_counter() - t0)
    stages = {s: np.array([o.timing[s] for o in out]) for s in ("frontend", "backend", "filter")}
    stages["total"] = np.array(wall)
    batch_s = []
    for _ in range(2):
        t0 = time.perf_counter()
        batch = pipeline.run_sequence(seq, ["visible"], frames=n, progress=False)
        batch_s.append(time.perf_counter() - t0)
    ekf = batch["trajectories"]["visible"]["ekf"]
    diff = float(np.abs(np.array([o.position for o in out]) - ekf.positions[1:]).max())
    per_pair = batch_s[1] / (n - 1)
    rows = {}
    print(f"online estimator, visible 640x480, {n - 1} frame pairs (ms per frame)")
    print(f"{'stage':>9}  {'first':>8}  {'p50':>8}  {'p99':>8}  {'max':>8}")
    for name, x in stages.items():
        rest = x[1:]
        rows[name] = {"first_s": float(x[0]), "p50_s": float(np.percentile(rest, 50)),
                      "p99_s": float(np.percentile(rest, 99)), "max_s": float(rest.max())}
        r = rows[name]
        print(f"{name:>9}  {1e3 * r['first_s']:8.1f}  {1e3 * r['p50_s']:8.1f}  "
              f"{1e3 * r['p99_s']:8.1f}  {1e3 * r['max_s']:8.1f}")  # fmt: skip
    ratio = rows["total"]["p50_s"] / per_pair
    print(f"batch path (second run): {1e3 * per_pair:.1f} ms per pair; online p50 / batch: "
          f"{ratio:.2f}x; largest position difference online vs batch EKF: {diff:.1e} m")
    payload = {"machine": machine(), "frames": n, "quick": args.quick, "stages": rows,
               "batch_seconds": batch_s, "batch_per_pair_s": per_pair,
               "online_over_batch": ratio, "max_position_difference_m": diff}  # fmt: skip
    print(f"wrote {write_results('online', payload)}")


if __name__ == "__main__":
    main()
