"""Pipeline benchmark: frames per second per camera configuration at 640x480, and compile time.

On the synthetic `traj1-none-empty` sequence (rendered first and cached, so rendering is not
timed; the front-end does read the cached PNGs, as `msjax run` does), for each configuration:

- front-end (OpenCV, `vision.Frontend.process` over all frame pairs, on one thread per core as
  `visual_measurements` runs it) frames/s;
- back-end (`stereo_vo.estimate_motion` over chunks of `visual.BATCH` pairs: `lax.map` on CPU,
  `vmap` on accelerators; plus the body-frame conversion) frames/s, warm (after its
  compilation);
- EKF (`eskf.run` over the IMU samples with the VO measurements) frames/s, warm;
- total = pairs / (front-end + back-end + EKF) seconds.

"union" runs the visible and the thermal front-end and back-end and one two-slot EKF. The
first-call compile time is measured in this fresh process as first-call minus warm time of the
back-end, the EKF, the INS, the VO fusion / chain and the metrics, i.e. what `msjax run` pays
once. Target (issue 5): >= 20 frames/s per configuration, compile <= 15 s.

    python benchmarks/pipeline.py [--quick]

Writes `benchmarks/results/pipeline.json` with the machine description.
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

from _common import machine, write_results  # noqa: E402

from msjax.data import synthetic  # noqa: E402
from msjax.vio import pipeline, visual  # noqa: E402


def _stage_times(seq, config, n):
    vm = visual.visual_measurements(seq, config, n, progress=False)
    return vm, vm.timing["frontend_s"], vm.timing["backend_s"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="40 frames instead of 200")
    parser.add_argument("--sequence", default="traj1-none-empty")
    args = parser.parse_args()
    duration = 2.0 if args.quick else 10.0
    seq = synthetic.sequence(args.sequence, duration=duration)
    synthetic.render_all(seq, progress=False)
    n = len(seq.cameras["visible_left"].timestamps)
    pairs = n - 1
    fr = pipeline.prepare(seq, "visible_left")

    compile_s: dict[str, float] = {}

    def first_and_warm(name, fn):
        t0 = time.perf_counter()
        out = fn()
        t1 = time.perf_counter()
        fn()
        t2 = time.perf_counter()
        compile_s[name] = max((t1 - t0) - (t2 - t1), 0.0)
        return out, t2 - t1

    ins, _ = first_and_warm("ins", lambda: pipeline.integrate_ins(fr))
    _, _ = first_and_warm("metrics", lambda: pipeline.evaluate(fr.groundtruth, ins))

    per_config: dict[str, dict] = {}
    base: dict[str, visual.VisualMeasurements] = {}
    for config in ("visible", "thermal", "multispectral", "fourway"):
        vm, fe_first, be_first = _stage_times(seq, config, n)
        vm, fe_s, be_s = _stage_times(seq, config, n)
        if "backend" not in compile_s:
            compile_s["backend"] = max(be_first - be_s, 0.0)
        base[config] = vm
        per_config[config] = {"frontend_s": fe_s, "backend_s": be_s,
                              "measured_pairs": int(vm.ok.sum())}  # fmt: skip
    per_config["union"] = {
        "frontend_s": per_config["visible"]["frontend_s"] + per_config["thermal"]["frontend_s"],
        "backend_s": per_config["visible"]["backend_s"] + per_config["thermal"]["backend_s"],
        "measured_pairs": int((base["visible"].ok | base["thermal"].ok).sum()),
    }
    slots = {c: [base[c]] for c in base} | {"union": [base["visible"], base["thermal"]]}
    _, ekf_s = first_and_warm("ekf", lambda: pipeline.run_filter(fr, slots["visible"]))
    _, _ = first_and_warm("vo_fuse_chain", lambda: visual.compose_trajectory(
        jax.tree_util.tree_map(lambda x: x[0], fr.groundtruth.poses()),
        visual.fuse_vo(slots["union"], 22.46)[0]))  # fmt: skip
    for config, s in slots.items():
        t0 = time.perf_counter()
        pipeline.run_filter(fr, s)
        ekf = time.perf_counter() - t0
        row = per_config[config]
        row["ekf_s"] = ekf
        total = row["frontend_s"] + row["backend_s"] + ekf
        row.update(
            frontend_fps=pairs / row["frontend_s"], backend_fps=pairs / row["backend_s"],
            ekf_fps=pairs / ekf, total_fps=pairs / total,
        )  # fmt: skip
    compile_total = float(sum(compile_s.values()))

    print(f"{args.sequence}, 640x480, {pairs} frame pairs (float64, {jax.devices()[0]})")
    print(f"{'config':<14}{'front-end fps':>15}{'back-end fps':>14}{'EKF fps':>10}"
          f"{'total fps':>11}{'measured':>10}")  # fmt: skip
    for config, row in per_config.items():
        print(f"{config:<14}{row['frontend_fps']:>15.1f}{row['backend_fps']:>14.1f}"
              f"{row['ekf_fps']:>10.0f}{row['total_fps']:>11.1f}"
              f"{row['measured_pairs']:>6}/{pairs}")  # fmt: skip
    print("first-call compile (s): " + ", ".join(f"{k} {v:.1f}" for k, v in compile_s.items())
          + f"; total {compile_total:.1f}")  # fmt: skip
    path = write_results("pipeline", {
        "machine": machine(), "quick": args.quick, "sequence": args.sequence,
        "resolution": [640, 480],
        "frame_pairs": pairs, "per_config": per_config, "compile_s": compile_s,
        "compile_total_s": compile_total,
        "targets": {"fps_per_config": 20.0, "compile_s": 15.0},
        "meets_fps": {c: r["total_fps"] >= 20.0 for c, r in per_config.items()},
        "meets_compile": compile_total <= 15.0,
    })  # fmt: skip
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
