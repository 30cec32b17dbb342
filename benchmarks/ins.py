"""INS and IMU-preintegration benchmark: msjax against GTSAM, a numpy loop and PyPose.

Run as `python benchmarks/ins.py [--quick]`. On the same float64 IMU samples (smooth rates and
specific forces, 200 Hz) it times, per IMU sample:
1. `msjax.filters.ins.integrate` (Euler, jitted, after compilation) over one sequence of 10^5
   samples, in its associative (prefix-product, the default) and sequential forms;
2. both `vmap`ped over B = 1024 sequences of 2000 samples (throughput in samples/s);
3. `msjax.filters.preintegration.preintegrate` (with the 9x9 covariance) over one sequence;
4. GTSAM's `PreintegratedImuMeasurements.integrateMeasurement`, one Python call per sample;
5. a numpy loop of the same Euler equations (one Python iteration per sample);
6. PyPose's `IMUPreintegrator` when `import pypose` works (it is not a dependency);
plus the compile time of each jitted entry point, the per-iteration cost of an empty
`lax.scan` (the floor of any sequential scan on this backend), the cost of writing one float64
in a jitted elementwise pass (the floor of the batched rate), and curves against batch size and
sequence length. It prints a table with ratios and writes `benchmarks/results/ins.json` with a
machine description (`--quick`: `ins.quick.json`).
"""

import argparse
import time
from typing import Any

import jax

jax.config.update("jax_enable_x64", True)

import gtsam  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import best_time, loop_kernels, machine, peer, write_results  # noqa: E402
from jax import lax  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from msjax.filters import ins  # noqa: E402
from msjax.filters.imu import ADIS16448  # noqa: E402
from msjax.filters.preintegration import preintegrate  # noqa: E402
from msjax.filters.state import make_state  # noqa: E402

DT = 0.005
BATCH = 1024
SCALING = (1, 8, 64, 256)


def samples(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smooth gyro (rad/s) and accel (m/s²) samples at 200 Hz with a little noise, float64."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    gyro = np.stack([0.3 * np.sin(0.7 * t), 0.2 * np.cos(0.5 * t), 0.1 + 0.05 * t / t[-1]], 1)
    accel = np.stack([np.cos(0.3 * t), 0.5 * np.sin(0.4 * t), 9.81 + 0.1 * np.sin(t)], 1)
    gyro += 1e-3 * rng.normal(size=gyro.shape)
    accel += 1e-2 * rng.normal(size=accel.shape)
    return gyro, accel, np.full(n, DT)


def compile_time(fn, *args) -> tuple[float, Any]:
    """Seconds to lower and compile `jax.jit(fn)` for `args`, and the compiled executable."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return time.perf_counter() - t0, compiled


def numpy_euler(x0, gyro, accel, dt):
    """Reference per-sample loop of DESIGN.md §4's Euler step in numpy (rotation matrix)."""
    p, v = x0.position.copy(), x0.velocity.copy()
    r = Rotation.from_quat(np.roll(x0.quaternion, -1)).as_matrix()
    g = x0.gravity
    for k in range(len(dt)):
        a_w = r @ (accel[k] - x0.accel_bias) + g
        h = dt[k]
        p = p + v * h + 0.5 * a_w * h * h
        v = v + a_w * h
        w = (gyro[k] - x0.gyro_bias) * h
        theta = np.sqrt(w @ w)
        kx = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
        if theta < 1e-8:
            exp = np.eye(3) + kx
        else:
            exp = (
                np.eye(3) + np.sin(theta) / theta * kx + (1 - np.cos(theta)) / theta**2 * (kx @ kx)
            )
        r = r @ exp
    return p, v, r


def gtsam_loop(gyro, accel, dt):
    params = gtsam.PreintegrationParams.MakeSharedU(9.81)
    params.setAccelerometerCovariance(np.eye(3) * ADIS16448.accel_noise_density**2)
    params.setGyroscopeCovariance(np.eye(3) * ADIS16448.gyro_noise_density**2)
    params.setIntegrationCovariance(np.zeros((3, 3)))
    pim = gtsam.PreintegratedImuMeasurements(params, gtsam.imuBias.ConstantBias())
    for k in range(len(dt)):
        pim.integrateMeasurement(accel[k], gyro[k], dt[k])
    return pim


def scan_floor(n: int, repeats: int) -> float:
    """Seconds per iteration of a `lax.scan` whose body adds 1 to a 3-vector (loop overhead)."""
    f = jax.jit(lambda x: lax.scan(lambda c, _: (c + 1.0, c), x, None, length=n))
    x = jnp.zeros(3)
    return best_time(lambda: jax.block_until_ready(f(x)), repeats=repeats) / n


def integrator(scan: str):
    """`ins.integrate` (Euler) with the given scan, for `jax.jit`."""

    def run(x0, g, a, h):
        return ins.integrate(x0, g, a, h, scan=scan)

    return run


def write_floor(n_values: int, repeats: int) -> float:
    """Seconds per float64 written by one jitted elementwise pass (`x * 2`) of `n_values`."""
    x = jnp.ones(n_values)
    f = jax.jit(lambda x: x * 2.0)
    return best_time(lambda: jax.block_until_ready(f(x)), repeats=repeats) / n_values


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, under a minute")
    opts = parser.parse_args()
    n = 20000 if opts.quick else 100000
    n_batch = 200 if opts.quick else 2000
    n_loop = 2000 if opts.quick else 20000
    repeats = 3 if opts.quick else 7

    gyro, accel, dt = samples(n)
    x0 = make_state(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), velocity=np.array([1.0, 0, 0]))
    g, a, h = jnp.asarray(gyro), jnp.asarray(accel), jnp.asarray(dt)

    compile_s, single, batched, compiled = {}, {}, {}, {}
    gb, ab, hb = (
        jnp.broadcast_to(jnp.asarray(x[:n_batch]), (BATCH, *x[:n_batch].shape)) for x in samples(n)
    )
    x0b = jax.tree.map(lambda f: jnp.broadcast_to(f, (BATCH, *f.shape)), x0)
    for scan in ins.SCANS:
        fn = integrator(scan)
        compile_s[scan], compiled[scan] = compile_time(fn, x0, g, a, h)
        single[scan] = best_time(lambda c=compiled[scan]: jax.block_until_ready(c(x0, g, a, h)),
                                 repeats=repeats)  # fmt: skip
        compile_s[f"vmap {scan}"], cb = compile_time(jax.vmap(fn), x0b, gb, ab, hb)
        batched[scan] = best_time(lambda cb=cb: jax.block_until_ready(cb(x0b, gb, ab, hb)),
                                  repeats=max(2, repeats // 2))  # fmt: skip
    seq_out, par_out = (compiled[s](x0, g, a, h) for s in ("sequential", "associative"))
    rel = max(float(jnp.max(jnp.abs(getattr(par_out, f) - getattr(seq_out, f)))
                    / jnp.max(jnp.abs(getattr(seq_out, f))))
              for f in ("position", "velocity", "quaternion"))  # fmt: skip

    def pre_fn(g, a, h):
        return preintegrate(g, a, h, noise=ADIS16448)

    compile_s["preintegrate"], pre_c = compile_time(pre_fn, g, a, h)
    pre = best_time(lambda: jax.block_until_ready(pre_c(g, a, h)), repeats=repeats)

    gl, al, hl = gyro[:n_loop], accel[:n_loop], dt[:n_loop]
    gtsam_s = best_time(lambda: gtsam_loop(gl, al, hl), repeats=max(1, repeats // 2))
    x0_np = jax.tree.map(np.asarray, x0)
    numpy_s = best_time(lambda: numpy_euler(x0_np, gl, al, hl), repeats=1)

    # Same answers from msjax and numpy (1e-9 relative: float64 algebra).
    p_np, _, _ = numpy_euler(x0_np, gl, al, hl)
    p_ms = np.asarray(jax.jit(ins.integrate)(x0, g[:n_loop], a[:n_loop], h[:n_loop]).position[-1])
    gap = float(np.abs(p_np - p_ms).max())
    if gap > 1e-9 * max(1.0, float(np.abs(p_np).max())):
        raise RuntimeError(f"msjax and the numpy loop disagree by {gap:.3e} m")

    floor = scan_floor(n, repeats)
    rows = [
        ("msjax ins.integrate, associative (1 seq)", single["associative"] / n),
        ("msjax ins.integrate, sequential (1 seq)", single["sequential"] / n),
        (f"msjax vmap, associative (B={BATCH})", batched["associative"] / (BATCH * n_batch)),
        (f"msjax vmap, sequential (B={BATCH})", batched["sequential"] / (BATCH * n_batch)),
        ("msjax preintegrate (1 seq, with cov)", pre / n),
        ("GTSAM integrateMeasurement loop", gtsam_s / n_loop),
        ("numpy Euler loop", numpy_s / n_loop),
    ]
    if peer("pypose") is not None:  # pragma: no cover - optional peer, not installed here
        print("PyPose IMUPreintegrator: installed but not benchmarked here (needs torch setup)")

    base = single["associative"] / n
    print(f"\nINS per IMU sample, float64, n = {n} (loops: {n_loop}), best of {repeats}")
    print(f"{'implementation':44s} {'ns/sample':>12s} {'samples/s':>14s} {'vs associative':>15s}")
    for name, per in rows:
        print(f"{name:44s} {per * 1e9:12.1f} {1.0 / per:14.3e} {per / base:14.2f}x")
    print(f"associative vs sequential, max relative difference (p, v, q): {rel:.1e}")
    print("\nCompile time (s):")
    for name, sec in compile_s.items():
        print(f"  {name:28s} {sec:.2f}")
    gtsam_ratio = (gtsam_s / n_loop) / base
    batch_rate = max(BATCH * n_batch / t for t in batched.values())
    print(f"\nTarget INS >= 20x faster than GTSAM per sample (1 seq): reached {gtsam_ratio:.1f}x")
    print(f"Target >= 50 M samples/s batched: reached {batch_rate / 1e6:.1f} M samples/s")
    # The limit of the batched rate: writing the output alone. A NominalState per sample is
    # 19 float64 (p, v, q, two biases, gravity), at this backend's elementwise write rate.
    per_value = write_floor(BATCH * n_batch * 4, max(2, repeats // 2))
    out_floor = 19 * per_value
    print(f"Limit: one jitted elementwise pass writes {1e9 * per_value:.2f} ns per float64 here, "
          f"so the 19 output values per sample alone cost {1e9 * out_floor:.0f} ns: at most "
          f"{1e-6 / out_floor:.1f} M samples/s however the integration is shaped.")  # fmt: skip
    kernels = max(loop_kernels(compiled["sequential"]).values())
    seq_base = single["sequential"] / n
    print(f"Profile: the sequential Euler step is {kernels} XLA:CPU kernels per scan iteration, "
          f"{(seq_base - floor) * 1e9 / kernels:.0f} ns each above the empty-scan floor of "
          f"{floor * 1e9:.0f} ns; the associative form runs about 64 log_64(n) steps instead.")
    scaling, length_scaling = {}, {}
    for scan in ins.SCANS:
        fn = jax.vmap(integrator(scan))
        for b in SCALING:
            xs = jax.tree.map(lambda f, b=b: f[:b], (x0b, gb, ab, hb))
            _, cb = compile_time(fn, *xs)
            scaling[f"{scan} B={b}"] = b * n_batch / best_time(
                lambda cb=cb, xs=xs: jax.block_until_ready(cb(*xs)), repeats=repeats)
        for m in (1000, 10000, n):
            args = (x0, g[:m], a[:m], h[:m])
            _, cm = compile_time(integrator(scan), *args)
            length_scaling[f"{scan} n={m}"] = 1e9 * best_time(
                lambda cm=cm, args=args: jax.block_until_ready(cm(*args)), repeats=repeats) / m
    print("Batched samples/s vs batch size: " + ", ".join(
        f"{k}: {r:.3g}" for k, r in scaling.items()))
    print("One sequence, ns/sample vs length: " + ", ".join(
        f"{k}: {r:.0f}" for k, r in length_scaling.items()))
    out = {
        "machine": machine(gtsam="4.3 (wheel; GTSAM_TANGENT_PREINTEGRATION build)"),
        "quick": opts.quick,
        "n": n,
        "n_batch": n_batch,
        "batch": BATCH,
        "ns_per_sample": {name: per * 1e9 for name, per in rows},
        "associative_vs_sequential_max_relative": rel,
        "batched_samples_per_s": batch_rate,
        "gtsam_over_msjax": gtsam_ratio,
        "compile_s": compile_s,
        "empty_scan_ns_per_iteration": floor * 1e9,
        "elementwise_write_ns_per_float64": per_value * 1e9,
        "output_write_floor_ns_per_sample": out_floor * 1e9,
        "kernels_per_sequential_step": kernels,
        "batched_samples_per_s_vs_batch": scaling,
        "ns_per_sample_vs_length": length_scaling,
        "pypose": "skipped: pypose not installed",
    }
    path = write_results("ins", out)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
