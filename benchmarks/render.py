"""Render benchmark: seconds per 4-camera synthetic frame (visible 640x480 x2, thermal 320x256 x2).

Run as `python benchmarks/render.py [--quick]`. Renders frames of "traj1-both-objects" (frames
inside the interference windows, so glare and the heat source are on) through the single jitted
`msjax.data.render.render_frame` call per frame, in float32, after compilation; prints the
compile time and the best-of-N time per frame, and writes `benchmarks/results/render.json` with
a machine description. The target (DESIGN.md §8) is <= 0.2 s per frame on 2 CPU cores.
"""

import argparse
import time

import numpy as np
from _common import machine, write_results

from msjax.data import synthetic


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    args = parser.parse_args()
    repeats = 3 if args.quick else 10
    seq = synthetic.sequence("traj1-both-objects", cache=False)
    world = seq.metadata["world"]
    start = seq.metadata["interference_frames"]["visible"][0]
    t0 = time.perf_counter()
    world._render(start)
    compile_s = time.perf_counter() - t0
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        world._render(start + 1 + r)  # np.asarray inside: blocks until the images are ready
        times.append(time.perf_counter() - t0)
    best, median = min(times), float(np.median(times))
    print(f"compile + first frame: {compile_s:.2f} s")
    print(f"per 4-camera frame: best {best:.3f} s, median {median:.3f} s over {repeats}")
    out = {
        "machine": machine(dtype="float32 rendering"),
        "quick": args.quick,
        "cameras": {n: list(world.rig[n][2]) for n in world.rig},
        "compile_and_first_frame_s": compile_s,
        "frame_s_best": best,
        "frame_s_median": median,
        "frame_s_all": times,
        "target_s": 0.2,
    }
    path = write_results("render", out)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
