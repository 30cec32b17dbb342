"""Latency per frame of the online estimator (`msjax.vio.Estimator`) against the batch path.

On the default synthetic sequence (traj1-none-empty, 640x480 visible pair, 20 Hz frames,
200 Hz IMU) the estimator is fed IMU samples and frames one at a time; each frame's front-end,
back-end and filter times are taken apart, the first pair (which compiles the one-pair
back-end and the interval filter) reported separately from the p50 / p99 over the others. In the
same process the batch path (`pipeline.run_sequence`, the front-end on one thread per core and
the back-end batched over the pairs) runs the same frames, twice so its second run is free of
compilation; the ratio is the online per-frame time over the batch's per-pair time. The online
trajectory's largest difference from the batch EKF is printed too (they are the same
functions). The estimator runs twice, its front-end on two threads (the default,
`frontend_threads=2`: a frame's right corners beside its left ones) and on one, and the ratio
of their p50 latencies is printed.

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


def _online(seq, fr, n: int, threads: int):
    """Feed the estimator the first n frames and their IMU samples; its estimates, the stage
    times per frame and the wall time of each `add_frame`."""
    est = Estimator(seq.rig, "visible", params=vp.for_sequence(seq), start=initial_nominal(fr),
                    start_time=fr.times[0], frontend_threads=threads)  # fmt: skip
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
    return out, stages


def _table(title: str, stages: dict) -> dict:
    rows = {}
    print(title)
    print(f"{'stage':>9}  {'first':>8}  {'p50':>8}  {'p99':>8}  {'max':>8}")
    for name, x in stages.items():
        rest = x[1:]
        rows[name] = {"first_s": float(x[0]), "p50_s": float(np.percentile(rest, 50)),
                      "p99_s": float(np.percentile(rest, 99)), "max_s": float(rest.max())}
        r = rows[name]
        print(f"{name:>9}  {1e3 * r['first_s']:8.1f}  {1e3 * r['p50_s']:8.1f}  "
              f"{1e3 * r['p99_s']:8.1f}  {1e3 * r['max_s']:8.1f}")  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--quick", action="store_true", help="20 frames")
    args = ap.parse_args()
    n = 20 if args.quick else args.frames
    seq = synthetic.sequence("traj1-none-empty", duration=max(8.0, n / 20.0))
    synthetic.render_all(seq, progress=False)  # rendering is not part of either path
    fr = prepare(seq, "visible_left", n)
    out, stages = _online(seq, fr, n, threads=2)  # the first run also compiles
    out1, stages1 = _online(seq, fr, n, threads=1)
    same = all(np.array_equal(a.position, b.position) for a, b in zip(out, out1, strict=True))
    batch_s = []
    for _ in range(2):
        t0 = time.perf_counter()
        batch = pipeline.run_sequence(seq, ["visible"], frames=n, progress=False)
        batch_s.append(time.perf_counter() - t0)
    ekf = batch["trajectories"]["visible"]["ekf"]
    diff = float(np.abs(np.array([o.position for o in out]) - ekf.positions[1:]).max())
    per_pair = batch_s[1] / (n - 1)
    rows = _table(f"online estimator, visible 640x480, {n - 1} frame pairs (ms per frame)",
                  stages)  # fmt: skip
    rows1 = _table("the same, the front-end on one thread (frontend_threads=1)", stages1)
    # The first pair of the second run has nothing to compile: its first row is not a
    # compile time.
    threads_ratio = rows1["total"]["p50_s"] / rows["total"]["p50_s"]
    print(f"two front-end threads: p50 {threads_ratio:.2f}x faster than one; same estimates: "
          f"{same}")  # fmt: skip
    ratio = rows["total"]["p50_s"] / per_pair
    print(f"batch path (second run): {1e3 * per_pair:.1f} ms per pair; online p50 / batch: "
          f"{ratio:.2f}x; largest position difference online vs batch EKF: {diff:.1e} m")
    payload = {"machine": machine(), "frames": n, "quick": args.quick, "stages": rows,
               "one_frontend_thread": rows1, "threads_speedup_p50": threads_ratio,
               "same_estimates": same, "batch_seconds": batch_s, "batch_per_pair_s": per_pair,
               "online_over_batch": ratio, "max_position_difference_m": diff}  # fmt: skip
    print(f"wrote {write_results('online', payload)}")


if __name__ == "__main__":
    main()
