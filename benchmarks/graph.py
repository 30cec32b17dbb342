"""The differentiable graph's cost: one forward pass and one gradient, compile and run.

On `traj1-none-empty` (8 s, 640x480, the `msjax run` default; rendered and cached first),
`visible`: `graph.prepare_batch` once (front-end + RANSAC, not timed as part of the graph),
then

- `estimate` (BA per pair + noise model + ESKF), jitted: first call (compile + run) and warm;
- `jax.grad(loss)` w.r.t. `VioParams` ("ate"), jitted: the same;
- the same two without BA (`estimate(params, batch, measurements)`: what `msjax tune` runs per
  step), and the BA half alone (`measure`);
- the same two with the RTS smoother (`estimate(..., smooth=True)`, the BA half given), and
  the smoother's ATE against the filter's.

Prints the times and the gradient / forward ratios (issue 16: gradient <= 4x the forward time)
and writes `benchmarks/results/graph.json` with the machine description.

    python benchmarks/graph.py [--duration S]
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

from _common import best_time, machine, write_results  # noqa: E402

from msjax.data import synthetic  # noqa: E402
from msjax.vio import graph  # noqa: E402
from msjax.vio import params as vp  # noqa: E402


def _first_and_warm(fn, *args) -> dict[str, float]:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    warm = best_time(lambda: jax.block_until_ready(fn(*args)), repeats=3)
    return {"first_s": first, "warm_s": warm, "compile_s": first - warm}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=8.0)
    args = ap.parse_args()
    seq = synthetic.sequence("traj1-none-empty", duration=args.duration)
    t0 = time.perf_counter()
    batch = graph.prepare_batch(seq, "visible")
    prepare_s = time.perf_counter() - t0
    params = vp.for_sequence(seq)
    res: dict = {"prepare_s": prepare_s, "pairs": int(batch.steps.shape[0]),
                 "imu_steps": int(batch.dt.shape[0])}  # fmt: skip
    res["estimate"] = _first_and_warm(jax.jit(graph.estimate), params, batch)
    res["grad"] = _first_and_warm(jax.jit(jax.grad(graph.loss)), params, batch)
    measure = jax.jit(graph.measure)
    res["measure"] = _first_and_warm(measure, batch)
    meas = measure(batch)

    def fixed(p, b, m):  # the batch as an argument, not a constant of the program
        return graph.estimate_loss(graph.estimate(p, b, m), b, "ate")

    res["filter_only"] = _first_and_warm(jax.jit(fixed), params, batch, meas)
    res["filter_only_grad"] = _first_and_warm(jax.jit(jax.grad(fixed)), params, batch, meas)

    def smoothed(p, b, m):
        return graph.estimate_loss(graph.estimate(p, b, m, smooth=True), b, "ate")

    res["smoothed"] = _first_and_warm(jax.jit(smoothed), params, batch, meas)
    res["smoothed_grad"] = _first_and_warm(jax.jit(jax.grad(smoothed)), params, batch, meas)
    res["ate_filter_m"] = float(fixed(params, batch, meas))
    res["ate_smoothed_m"] = float(smoothed(params, batch, meas))
    res["ratio_grad_forward"] = res["grad"]["warm_s"] / res["estimate"]["warm_s"]
    res["ratio_filter_grad_forward"] = (
        res["filter_only_grad"]["warm_s"] / res["filter_only"]["warm_s"]
    )
    print(f"traj1-none-empty {args.duration:g} s, visible: {res['pairs']} pairs, "
          f"{res['imu_steps']} IMU steps; prepare_batch {prepare_s:.1f} s")  # fmt: skip
    print(f"{'':<24}{'compile (s)':>12}{'warm (s)':>10}")
    for k in ("estimate", "grad", "measure", "filter_only", "filter_only_grad", "smoothed",
              "smoothed_grad"):
        print(f"{k:<24}{res[k]['compile_s']:>12.1f}{res[k]['warm_s']:>10.3f}")
    print(f"gradient / forward: {res['ratio_grad_forward']:.2f} (whole graph), "
          f"{res['ratio_filter_grad_forward']:.2f} (filter and noise model only)")
    print(f"ATE: filter {1e3 * res['ate_filter_m']:.2f} mm, smoother "
          f"{1e3 * res['ate_smoothed_m']:.2f} mm")
    path = write_results("graph", {"machine": machine(), **res})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
