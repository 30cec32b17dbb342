"""Noise-tuning study: identifiability of the ESKF noise densities and recovery from 10x off.

Run as `python benchmarks/tuning.py [--quick]`. On simulated relative-pose (cloning) runs of the
`traj1` trajectory (50 Hz IMU, 10 Hz VO with 1 mm / 1 mrad noise) it prints:
1. the Cramér-Rao standard deviations of the four log densities (`tuning.identifiability`) for
   short runs with a quiet bias (4 runs x 4 s, walks 1e-3 / 1e-4) and long runs with a noisy
   bias (8 runs x 30 s, walks 1e-2 / 1e-3);
2. on the long runs, a fit from 10x off by Adam (50 steps, lr 0.15) and by L-BFGS (20 steps):
   fitted / true density ratios, and the held-out innovation NLL per update against the true
   parameters' (its peer is the other optimiser).
`--quick` skips the Adam fit. Writes `benchmarks/results/tuning.json`. Takes 10-20 minutes.
"""

import argparse
import math
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
from _common import machine, write_results  # noqa: E402

from msjax.filters import eskf, imu, tuning  # noqa: E402
from msjax.studies import montecarlo  # noqa: E402

QUIET = imu.ImuNoise(0.02, 2e-3, 1e-3, 1e-4)
WALK = imu.ImuNoise(0.02, 2e-3, 1e-2, 1e-3)


def runs(seed: int, num_runs: int, seconds: float, noise: imu.ImuNoise) -> tuning.Batch:
    data = montecarlo.simulate_runs(
        jax.random.key(seed), num_runs=num_runs, seconds=seconds, imu_rate=50.0, vo_rate=10.0,
        noise=noise, vo_sigma=(1e-3, 1e-3),
    )  # fmt: skip
    return tuning.as_batch(data)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="skip the Adam fit")
    args = parser.parse_args()
    out: dict = {"identifiability": {}, "fits": {}}
    studies = {"short_quiet": (4, 4.0, QUIET), "long_walk": (8, 30.0, WALK)}
    for name, (n, sec, noise) in studies.items():
        t = time.perf_counter()
        params = eskf.NoiseParams.from_imu_noise(noise)
        ident = tuning.identifiability(params, runs(0, n, sec, noise))
        std = np.asarray(ident.std)
        out["identifiability"][name] = {"runs": n, "seconds": sec, "noise": list(map(float, noise)),
                                        "crb_std_log": std.tolist()}  # fmt: skip
        print(f"{name:12s} {n} runs x {sec:g} s: Cramér-Rao std of log densities "
              f"(accel, gyro, accel walk, gyro walk) = {np.round(std, 3)} "
              f"({time.perf_counter() - t:.0f} s)", flush=True)  # fmt: skip
    true = eskf.NoiseParams.from_imu_noise(WALK)
    training, held_out = runs(0, 8, 30.0, WALK), runs(1, 8, 30.0, WALK)
    ten = math.log(10.0)
    start = eskf.NoiseParams(*(t + s * ten for t, s in zip(true, (1, -1, 1, -1), strict=True)))
    nll_true = float(tuning.evaluate(true, held_out)["nll"])
    nll_start = float(tuning.evaluate(start, held_out)["nll"])
    print(f"held-out NLL per update: true {nll_true:.4f}, start (10x off) {nll_start:.4f}")
    fits = {"lbfgs": dict(steps=20, optimizer="lbfgs")}
    if not args.quick:
        fits["adam"] = dict(steps=50, optimizer="adam", learning_rate=0.15)
    for name, kw in fits.items():
        t = time.perf_counter()
        params, _ = tuning.fit(start, training, loss="nll", **kw)
        ratio = [float(np.exp(float(a) - float(b))) for a, b in zip(params, true, strict=True)]
        nll = float(tuning.evaluate(params, held_out)["nll"])
        secs = time.perf_counter() - t
        out["fits"][name] = {**{k: v for k, v in kw.items()}, "ratio": ratio, "held_out_nll": nll,
                             "seconds": secs}  # fmt: skip
        print(f"{name:6s} fitted/true = {np.round(ratio, 3)}, held-out NLL {nll:.4f} "
              f"({secs:.0f} s with compile)", flush=True)  # fmt: skip
    out.update(nll_true=nll_true, nll_start=nll_start, machine=machine(), quick=args.quick)
    print(f"wrote {write_results('tuning', out)}")


if __name__ == "__main__":
    main()
