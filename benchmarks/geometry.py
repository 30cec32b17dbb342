"""Geometry benchmarks: SO(3) exp/log throughput and P3P-RANSAC, msjax against peers.

Run as `python benchmarks/geometry.py [--quick]`. In one process it times
1. batched `msjax.geometry.so3.exp` / `log` against jaxlie (jitted, vmapped) and scipy's
   `Rotation`, in float64, at several batch sizes (rotations per second, best of repeats);
2. `msjax.geometry.ransac.pnp_ransac` (jitted, after compilation; one problem per call, and a
   vmapped batch) against `cv2.solvePnPRansac` on the same 200-point problems (1 px noise, 50%
   outliers, threshold 2 px, confidence 0.9999), with accuracy and success rate,
then prints a table and writes `benchmarks/results/geometry.json` with a machine description.
"""

import argparse
import time
from functools import partial

import jax

jax.config.update("jax_enable_x64", True)

import cv2  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import jaxlie  # noqa: E402
import numpy as np  # noqa: E402
import scipy  # noqa: E402
from _common import best_time, machine, write_results  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from msjax.geometry import so3  # noqa: E402
from msjax.geometry.camera import PinholeCamera  # noqa: E402
from msjax.geometry.ransac import RansacStatus, pnp_ransac  # noqa: E402

CAM = PinholeCamera(500.0, 500.0, 320.0, 240.0)
K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
THRESHOLD_PX, CONFIDENCE, HYPOTHESES, N_POINTS = 2.0, 0.9999, 256, 200


def bench_so3(batches, repeats):
    """Rows of {op, batch, impl, rot_per_s}."""
    rng = np.random.default_rng(0)
    ms_exp, ms_log = jax.jit(so3.exp), jax.jit(so3.log)
    jl_exp = jax.jit(jax.vmap(lambda w: jaxlie.SO3.exp(w).as_matrix()))
    jl_log = jax.jit(jax.vmap(lambda r: jaxlie.SO3.from_matrix(r).log()))
    rows = []
    for b in batches:
        w = rng.normal(size=(b, 3))
        r = Rotation.from_rotvec(w).as_matrix()
        wj, rj = jnp.asarray(w), jnp.asarray(r)
        inner = max(1, 2000 // max(1, b // 50))
        impls = {
            "exp": {
                "msjax": lambda wj=wj: ms_exp(wj).block_until_ready(),
                "jaxlie": lambda wj=wj: jl_exp(wj).block_until_ready(),
                "scipy": lambda w=w: Rotation.from_rotvec(w).as_matrix(),
            },
            "log": {
                "msjax": lambda rj=rj: ms_log(rj).block_until_ready(),
                "jaxlie": lambda rj=rj: jl_log(rj).block_until_ready(),
                "scipy": lambda r=r: Rotation.from_matrix(r).as_rotvec(),
            },
        }
        # Same numbers from every implementation (1e-9: float64 algebra).
        np.testing.assert_allclose(ms_exp(wj), jl_exp(wj), atol=1e-9)
        np.testing.assert_allclose(ms_log(rj), Rotation.from_matrix(r).as_rotvec(), atol=1e-9)
        for op, fns in impls.items():
            for name, fn in fns.items():
                sec = best_time(fn, repeats=repeats, inner=inner)
                rows.append({"op": op, "batch": b, "impl": name, "rot_per_s": b / sec})
    return rows


def make_problems(count, seed=0):
    """`count` problems: 200 points 2-20 m in front of the camera, 1 px noise, 50% outliers."""
    rng = np.random.default_rng(seed)
    rot = Rotation.random(count, random_state=seed).as_matrix()
    t = rng.normal(size=(count, 3)) * 2.0
    uv = rng.uniform([0.0, 0.0], [640.0, 480.0], (count, N_POINTS, 2))
    z = rng.uniform(2.0, 20.0, (count, N_POINTS))
    xc = np.stack([(uv[..., 0] - 320.0) / 500.0 * z, (uv[..., 1] - 240.0) / 500.0 * z, z], -1)
    pw = np.einsum("bji,bnj->bni", rot, xc - t[:, None, :])
    px = uv + rng.normal(size=uv.shape)
    px[:, : N_POINTS // 2] = rng.uniform([0.0, 0.0], [640.0, 480.0], (count, N_POINTS // 2, 2))
    return pw, px, rot, t, z.mean(axis=1)


def accuracy(rot_est, t_est, ok, rot, t, depth):
    """Summary of rotation (deg) / translation (% of depth) errors and the success rate."""
    rel = np.einsum("bji,bjk->bik", rot_est, rot)
    rdeg = np.degrees(np.linalg.norm(Rotation.from_matrix(rel).as_rotvec(), axis=-1))
    tpct = 100.0 * np.linalg.norm(t_est - t, axis=-1) / depth
    good = ok & (rdeg < 0.5) & (tpct < 1.0)
    return {
        "rot_err_deg_median": float(np.median(rdeg)),
        "rot_err_deg_max": float(np.max(rdeg)),
        "trans_err_pct_median": float(np.median(tpct)),
        "trans_err_pct_max": float(np.max(tpct)),
        "success_rate": float(np.mean(good)),
    }


def bench_ransac(count, repeats):
    pw, px, rot, t, depth = make_problems(count)
    mask = np.ones((count, N_POINTS), bool)
    keys = jax.random.split(jax.random.key(0), count)
    rows = []

    single = partial(
        pnp_ransac, num_hypotheses=HYPOTHESES, threshold_px=THRESHOLD_PX, confidence=CONFIDENCE
    )
    t0 = time.perf_counter()
    jax.block_until_ready(single(keys[0], pw[0], px[0], CAM, mask[0]))
    compile_single = time.perf_counter() - t0
    args = [
        (keys[i], jnp.asarray(pw[i]), jnp.asarray(px[i]), jnp.asarray(mask[i]))
        for i in range(count)
    ]
    results = []

    def run_all():
        results.clear()
        for k, p, u, m in args:
            results.append(single(k, p, u, CAM, m))
        jax.block_until_ready(results)

    sec = best_time(run_all, repeats=repeats, inner=1) / count
    rot_est = np.stack([np.asarray(r.pose.rotation) for r in results])
    t_est = np.stack([np.asarray(r.pose.translation) for r in results])
    ok = np.array([bool(r.status == RansacStatus.successful) for r in results])
    rows.append(
        {
            "impl": "msjax pnp_ransac (1 problem/call)",
            "sec_per_problem": sec,
            "compile_s": compile_single,
            **accuracy(rot_est, t_est, ok, rot, t, depth),
        }
    )

    for dtype in (np.float64, np.float32):
        batched = jax.jit(jax.vmap(single, in_axes=(0, 0, 0, None, 0)))
        bargs = (keys, jnp.asarray(pw, dtype), jnp.asarray(px, dtype), CAM, jnp.asarray(mask))
        t0 = time.perf_counter()
        res = jax.block_until_ready(batched(*bargs))
        compile_b = time.perf_counter() - t0
        sec = best_time(
            lambda b=batched, a=bargs: jax.block_until_ready(b(*a)), repeats=repeats, inner=1
        )
        ok = np.asarray(res.status == RansacStatus.successful)
        acc = accuracy(
            np.asarray(res.pose.rotation, np.float64),
            np.asarray(res.pose.translation, np.float64),
            ok,
            rot,
            t,
            depth,
        )
        rows.append(
            {
                "impl": f"msjax pnp_ransac (vmap {count}, {np.dtype(dtype).name})",
                "sec_per_problem": sec / count,
                "compile_s": compile_b,
                **acc,
            }
        )

    for flag_name in ("SOLVEPNP_P3P", "SOLVEPNP_EPNP"):
        flag = getattr(cv2, flag_name)
        out = []

        def run_cv(flag=flag, out=out):
            out.clear()
            for i in range(count):
                out.append(
                    cv2.solvePnPRansac(
                        pw[i],
                        px[i],
                        K,
                        None,
                        iterationsCount=HYPOTHESES,
                        reprojectionError=THRESHOLD_PX,
                        confidence=CONFIDENCE,
                        flags=flag,
                    )
                )

        sec = best_time(run_cv, repeats=repeats, inner=1) / count
        ok = np.array([o[0] for o in out], bool)
        rot_est = np.stack([cv2.Rodrigues(o[1])[0] if o[0] else np.eye(3) for o in out])
        t_est = np.stack([o[2].ravel() if o[0] else np.zeros(3) for o in out])
        rows.append(
            {
                "impl": f"cv2.solvePnPRansac ({flag_name})",
                "sec_per_problem": sec,
                "compile_s": 0.0,
                **accuracy(rot_est, t_est, ok, rot, t, depth),
            }
        )
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, under a minute")
    opts = parser.parse_args()
    batches = [1, 1000, 10000] if opts.quick else [1, 1000, 100000]
    repeats = 3 if opts.quick else 7
    count = 40 if opts.quick else 200

    so3_rows = bench_so3(batches, repeats)
    print(f"\nSO(3) throughput, float64, rotations/s (best of {repeats})")
    print(
        f"{'op':<4} {'batch':>7} {'msjax':>12} {'jaxlie':>12} {'scipy':>12} "
        f"{'ms/jaxlie':>10} {'ms/scipy':>9}"
    )
    for op in ("exp", "log"):
        for b in batches:
            v = {r["impl"]: r["rot_per_s"] for r in so3_rows if r["op"] == op and r["batch"] == b}
            print(
                f"{op:<4} {b:>7} {v['msjax']:>12.3e} {v['jaxlie']:>12.3e} {v['scipy']:>12.3e} "
                f"{v['msjax'] / v['jaxlie']:>10.2f} {v['msjax'] / v['scipy']:>9.2f}"
            )

    ransac_rows = bench_ransac(count, 2 if opts.quick else 3)
    print(
        f"\nPnP-RANSAC, {count} problems x {N_POINTS} points, 1 px noise, 50% outliers, "
        f"threshold {THRESHOLD_PX} px, p = {CONFIDENCE}, {HYPOTHESES} hypotheses / max iterations"
    )
    print(
        f"{'implementation':<42} {'ms/problem':>10} {'compile s':>9} {'rot med':>8} "
        f"{'rot max':>8} {'t% med':>7} {'t% max':>7} {'success':>8}"
    )
    for r in ransac_rows:
        print(
            f"{r['impl']:<42} {1e3 * r['sec_per_problem']:>10.3f} {r['compile_s']:>9.2f} "
            f"{r['rot_err_deg_median']:>8.4f} {r['rot_err_deg_max']:>8.3f} "
            f"{r['trans_err_pct_median']:>7.4f} {r['trans_err_pct_max']:>7.3f} "
            f"{100 * r['success_rate']:>7.1f}%"
        )
    print(
        "(success: rotation < 0.5 deg and translation < 1% of the mean depth. cv2 samples 4\n"
        " points for P3P (3 + 1 to pick the solution) or 5 for EPnP, stops early once p is\n"
        " reached, and re-solves the final inliers with EPnP; msjax draws chunks of 32\n"
        " P3P samples until eq. 13 is met at p, then DLT + Gauss-Newton on the inliers)"
    )

    out = write_results(
        "geometry",
        {
            "machine": machine(
                cv2=cv2.__version__, cv2_threads=cv2.getNumThreads(), scipy=scipy.__version__,
                jaxlie=getattr(jaxlie, "__version__", "unknown"),
                dtype="float64 (jax_enable_x64), plus one float32 RANSAC row",
            ),
            "quick": opts.quick,
            "so3": so3_rows,
            "pnp_ransac": ransac_rows,
        },
    )  # fmt: skip
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
