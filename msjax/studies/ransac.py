"""The `msjax ransac` study: seeded PnP-RANSAC trials in one vmapped call, summarised."""

import time

import jax
import jax.numpy as jnp
import numpy as np

from msjax.geometry.problems import DEFAULT_CAMERA, random_pnp_problems, solution_errors
from msjax.geometry.ransac import RansacStatus, pnp_ransac

CAMERA = DEFAULT_CAMERA


def pnp_ransac_study(
    *,
    trials: int,
    num_points: int,
    outlier_ratio: float,
    noise_px: float,
    num_hypotheses: int,
    threshold_px: float,
    seed: int,
) -> dict:
    """Run `trials` seeded problems through `pnp_ransac` and return a JSON-ready summary.

    Success means the status is `successful`, rotation error < 0.5 deg and translation error
    < 1% of the mean depth (the acceptance bar of the geometry layer).
    """
    problems = random_pnp_problems(
        seed, trials, num_points=num_points, outlier_ratio=outlier_ratio, noise_px=noise_px,
        camera=CAMERA,
    )
    keys = jax.random.split(jax.random.key(seed), trials)
    mask = jnp.ones((trials, num_points), bool)

    def solve(k, pw, px, m):
        return pnp_ransac(k, pw, px, CAMERA, m, num_hypotheses=num_hypotheses,
                          threshold_px=threshold_px)

    run = jax.jit(jax.vmap(solve))
    args = (keys, jnp.asarray(problems.points_w), jnp.asarray(problems.pixels), mask)
    start = time.perf_counter()
    jax.block_until_ready(run(*args))
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    result = jax.block_until_ready(run(*args))
    solve_s = time.perf_counter() - start

    rot_deg, t_pct = solution_errors(problems, result.pose.rotation, result.pose.translation)
    ok = np.asarray(result.status == RansacStatus.successful)
    success = ok & (rot_deg < 0.5) & (t_pct < 1.0)
    found = np.asarray(result.inliers) & problems.inliers
    recall = found.sum(axis=1) / np.maximum(problems.inliers.sum(axis=1), 1)

    def stats(x):
        x = x[ok]
        if x.size == 0:
            return {"median": None, "p95": None, "max": None}
        return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95)),
                "max": float(np.max(x))}

    return {
        "trials": trials,
        "points": num_points,
        "outlier_ratio": outlier_ratio,
        "noise_px": noise_px,
        "num_hypotheses": num_hypotheses,
        "threshold_px": threshold_px,
        "seed": seed,
        "dtype": str(jnp.asarray(problems.points_w).dtype),
        "status_successful": int(ok.sum()),
        "success_rate": float(success.mean()),
        "rotation_error_deg": stats(rot_deg),
        "translation_error_pct_depth": stats(t_pct),
        "inlier_recall_median": float(np.median(recall)),
        "required_iterations_median": float(np.median(np.asarray(result.required_iterations))),
        "samples_drawn_median": float(np.median(np.asarray(result.num_samples))),
        "compile_s": compile_s,
        "ms_per_problem": 1e3 * solve_s / trials,
    }


def format_report(r: dict) -> str:
    """A human-readable table of `pnp_ransac_study`'s result."""

    def num(x, fmt):
        return "-" if x is None else format(x, fmt)

    rot, tr = r["rotation_error_deg"], r["translation_error_pct_depth"]
    lines = [
        f"PnP-RANSAC study: {r['trials']} trials x {r['points']} points, "
        f"{100 * r['outlier_ratio']:.0f}% outliers, {r['noise_px']} px noise, "
        f"at most {r['num_hypotheses']} hypotheses, threshold {r['threshold_px']} px, "
        f"seed {r['seed']} "
        f"({r['dtype']})",
        f"  status successful        {r['status_successful']}/{r['trials']}",
        f"  success (<0.5 deg, <1%)  {100 * r['success_rate']:.1f}%",
        f"  rotation error deg       median {num(rot['median'], '.4f')}  "
        f"p95 {num(rot['p95'], '.4f')}  max {num(rot['max'], '.4f')}",
        f"  translation error %depth median {num(tr['median'], '.4f')}  "
        f"p95 {num(tr['p95'], '.4f')}  max {num(tr['max'], '.4f')}",
        f"  inlier recall (median)   {r['inlier_recall_median']:.3f}",
        f"  eq. 13 iterations needed {r['required_iterations_median']:.1f} (median)",
        f"  samples drawn            {r['samples_drawn_median']:.0f} (median)",
        f"  time                     {r['ms_per_problem']:.2f} ms/problem after "
        f"{r['compile_s']:.1f} s compile",
    ]
    return "\n".join(lines)
