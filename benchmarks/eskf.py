"""ESKF benchmark: msjax `eskf.run` vs filterpy `ExtendedKalmanFilter`, batched throughput.

Same inputs for both: a simulated 200 Hz IMU on the `traj1` trajectory with 10 Hz absolute-pose
updates. filterpy gets an 18-state EKF whose F (the analytic Solà Jacobian) and Q are computed in
numpy each step, so the comparison is of the filter machinery; msjax carries its 24-state error
(18 + the pose clone) and computes F and H by autodiff inside one `lax.scan`.

    python benchmarks/eskf.py [--quick]

Writes `benchmarks/results/eskf.json` with the machine description. Targets (issue 4, 2-core CPU,
float64): <= 8 µs per step for one filter inside `run`, >= 500 k filter-steps/s batched.
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import loop_kernels, machine, peer, write_results  # noqa: E402
from jax import lax  # noqa: E402

from msjax.filters import eskf, measurements  # noqa: E402
from msjax.studies import montecarlo  # noqa: E402


def _timed(fn, *args, repeats=3):
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return best


def _filterpy_steps(inputs, initial, model_dim, steps):
    from filterpy.kalman import ExtendedKalmanFilter

    kf = ExtendedKalmanFilter(dim_x=18, dim_z=model_dim)
    kf.P = np.asarray(initial.covariance)[:18, :18]
    q_noise = np.full(12, 1e-8)
    h = np.zeros((6, 18))
    h[0:3, 0:3] = np.eye(3)
    h[3:6, 6:9] = np.eye(3)
    nominal = jax.tree.map(np.asarray, initial.nominal)
    f_jac = jax.jit(eskf.analytic_transition_jacobian)
    f_jac(initial.nominal, inputs.gyro[0], inputs.accel[0], inputs.dt[0])  # compile outside
    gyro, accel, dt = (np.asarray(a) for a in (inputs.gyro, inputs.accel, inputs.dt))
    has, z, zc = (np.asarray(a) for a in (inputs.has_measurement, inputs.z, inputs.z_cov))
    t = time.perf_counter()
    for k in range(steps):
        # F and Q in numpy per step (the analytic Solà F, evaluated by numpy-side code).
        r = _quat_matrix(nominal.quaternion)
        a = accel[k] - nominal.accel_bias
        f = np.eye(18)
        f[0:3, 3:6] = np.eye(3) * dt[k]
        f[3:6, 6:9] = -r @ _hat(a) * dt[k]
        f[3:6, 9:12] = -r * dt[k]
        f[6:9, 6:9] = _rodrigues(-(gyro[k] - nominal.gyro_bias) * dt[k])
        f[6:9, 12:15] = -np.eye(3) * dt[k]
        kf.F = f
        qd = np.zeros((18, 18))
        qd[3:15, 3:15] = np.diag(q_noise * dt[k])
        kf.Q = qd
        kf.predict()
        if has[k]:
            kf.update(z[k], lambda x: h, lambda x: h @ x, R=zc[k])
    return (time.perf_counter() - t) / steps


def _hat(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def _rodrigues(w):
    th = np.linalg.norm(w)
    k = _hat(w)
    if th < 1e-12:
        return np.eye(3) + k
    return np.eye(3) + np.sin(th) / th * k + (1 - np.cos(th)) / th**2 * k @ k


def _quat_matrix(q):
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short run (< 1 min)")
    args = parser.parse_args()
    seconds = 2.0 if args.quick else 10.0
    batches = (1, 64) if args.quick else (1, 64, 1024)
    model = measurements.AbsolutePose()
    inputs_b, initial_b, _ = montecarlo.simulate_runs(
        jax.random.key(0), num_runs=max(batches), seconds=seconds, imu_rate=200.0,
        vo_rate=10.0, mode="absolute",
    )  # fmt: skip
    params = eskf.NoiseParams.from_imu_noise(montecarlo.imu.MTI_G_710)
    one_in, one_init = jax.tree.map(lambda x: x[0], (inputs_b, initial_b))
    n = one_in.dt.shape[0]
    results: dict = {"steps_per_run": n, "float": "float64"}

    run1 = jax.jit(lambda p, i, f: eskf.run(p, i, f, model=model))
    t = time.perf_counter()
    c1 = run1.lower(params, one_in, one_init).compile()
    results["compile_s"] = {"run": time.perf_counter() - t}
    results["msjax_us_per_step"] = 1e6 * _timed(c1, params, one_in, one_init) / n
    # Profile: the step without updates (every `cond` skips), a scan doing only the dense
    # covariance propagation F P Fᵀ + Q (24x24), and the kernels per step.
    no_meas = one_in._replace(has_measurement=one_in.has_measurement & False)
    results["msjax_us_per_step_predict_only"] = 1e6 * _timed(c1, params, no_meas, one_init) / n
    f_mat = jnp.eye(24) + 1e-3 * jnp.ones((24, 24))
    dense = jax.jit(lambda p0: lax.scan(
        lambda c, _: (f_mat @ c @ f_mat.T + 1e-9 * jnp.eye(24), None), p0, None, length=n)[0])
    results["dense_fpft_us_per_step"] = 1e6 * _timed(dense, jnp.eye(24)) / n
    results["kernels_per_step"] = max(loop_kernels(c1).values())
    for name, fn, a in (
        ("predict", jax.jit(eskf.predict), (one_init, one_in.gyro[0], one_in.accel[0],
                                            one_in.dt[0], params)),
        ("update", jax.jit(lambda f, z, r: eskf.update(f, model, z, r)),
         (one_init, one_in.z[19], one_in.z_cov[19])),
    ):  # fmt: skip
        t = time.perf_counter()
        fn.lower(*a).compile()
        results["compile_s"][name] = time.perf_counter() - t
    throughput, shared_throughput = {}, {}
    runb = jax.jit(jax.vmap(lambda i, f: eskf.run(params, i, f, model=model)))
    # The measurement schedule shared by all runs (as in `montecarlo.study`): unbatched, the
    # update's `lax.cond` stays a branch instead of becoming a select under `vmap`.
    axes = eskf.RunInputs(0, 0, 0, 0, 0, None, None)
    runs = jax.jit(jax.vmap(lambda i, f: eskf.run(params, i, f, model=model), in_axes=(axes, 0)))
    for b in batches:
        sub = jax.tree.map(lambda x, b=b: x[:b], (inputs_b, initial_b))
        t = time.perf_counter()
        cb = runb.lower(*sub).compile()
        results["compile_s"][f"vmap_run_B{b}"] = time.perf_counter() - t
        throughput[str(b)] = b * n / _timed(cb, *sub, repeats=2)
        shared = sub[0]._replace(
            has_measurement=sub[0].has_measurement[0], clone_after=sub[0].clone_after[0]
        )
        cs = runs.lower(shared, sub[1]).compile()
        shared_throughput[str(b)] = b * n / _timed(cs, shared, sub[1], repeats=2)
    results["msjax_filter_steps_per_s"] = throughput
    results["msjax_filter_steps_per_s_shared_schedule"] = shared_throughput
    steps = min(n, 400 if args.quick else 2000)
    if peer("filterpy") is not None:
        results["filterpy_us_per_step"] = 1e6 * _filterpy_steps(one_in, one_init, 6, steps)
        results["speedup_vs_filterpy"] = (
            results["filterpy_us_per_step"] / results["msjax_us_per_step"]
        )
    else:
        results["filterpy"] = 'skipped: not installed (pip install -e ".[bench]")'
    results["machine"] = machine()
    results["quick"] = args.quick
    print(f"{'entry':<28}{'value':>14}")
    print(f"{'msjax run, µs/step':<28}{results['msjax_us_per_step']:>14.2f}")
    if "filterpy_us_per_step" in results:
        print(f"{'filterpy EKF, µs/step':<28}{results['filterpy_us_per_step']:>14.2f}")
    for b, v in throughput.items():
        print(f"{'msjax B=' + b + ', steps/s':<28}{v:>14.3g}")
    for b, v in shared_throughput.items():
        print(f"{'  shared schedule B=' + b:<28}{v:>14.3g}")
    print(f"{'  of which predict only':<28}{results['msjax_us_per_step_predict_only']:>14.2f}")
    print(f"{'  dense F P Fᵀ + Q alone':<28}{results['dense_fpft_us_per_step']:>14.2f}")
    print(f"{'kernels per step':<28}{results['kernels_per_step']:>14d}")
    for k, v in results["compile_s"].items():
        print(f"{'compile ' + k + ', s':<28}{v:>14.2f}")
    out = write_results("eskf", results)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
