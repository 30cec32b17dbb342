"""Network benchmarks: training steps/s and inference frames/s of every small model, jit vs not.

Run as `python benchmarks/nets.py [--quick] [--models a,b]`. For each `msjax train` model in
its `small` configuration (96 x 72 inputs), on random `Pairs` of the right shapes
(`msjax.nets.data.random_pairs`, batch 8, IMU windows of 10 samples), in one process:
1. the training step of `msjax.nets.train.fit` (the model's last stage: loss, filter spec,
   clipped Adam) compiled with `eqx.filter_jit`: compile time, then steps/s (best of repeats);
2. the same step function run without jit (`jax.disable_jit()`, every primitive dispatched
   eagerly, which is what a plain Python training loop over these modules costs): s/step, and
   the ratio to the jitted step;
3. inference: the model's `evaluate` (inference mode, jitted) on the batch: frames/s (pairs
   per second).
Prints a table and writes `benchmarks/results/nets.json` with the machine's description.
`--quick` times three models (`QUICK`: flow, fusenet, latentnet) with fewer repeats; compile
time dominates (tens of seconds per model on 2 cores, minutes for the first eager step, which
compiles every primitive once), so even `--quick` takes minutes on a small CPU.
The peer of the jit column is the eager step of the same function, not another library.
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)  # as `msjax train` runs; the networks stay float32

import equinox as eqx  # noqa: E402
import optax  # noqa: E402
from _common import best_time, machine, write_results  # noqa: E402

from msjax.nets import data, registry, train  # noqa: E402

BATCH = 8
QUICK = ("flow", "fusenet", "latentnet")


def bench_model(name: str, *, repeats: int, eager_repeats: int) -> dict:
    """One row: compile s, jitted s/step, eager s/step, inference frames/s, parameter count."""
    entry = registry.REGISTRY[name]
    stage = entry.stages[-1]
    make, loss_fn, evaluate_fn = registry.stage_functions(stage, name)
    recipe = entry.recipes["small"]
    key = jax.random.key(0)
    model, state = make("small", key=key)
    spec = registry.stage_filter_spec(stage, model, name)
    params, rest = train.partition_trainable(model, spec)
    optimizer = registry.optimizer_for(recipe, 1000)
    opt_state = optimizer.init(params)
    batch = data.random_pairs(BATCH, key=jax.random.key(1), resolution=recipe.resolution)
    step_key = jax.random.key(2)

    jitted = train.make_step(loss_fn, optimizer)
    t0 = time.perf_counter()
    jax.block_until_ready(jitted(params, rest, state, opt_state, batch, step_key))
    compile_s = time.perf_counter() - t0
    sec_jit = best_time(
        lambda: jax.block_until_ready(jitted(params, rest, state, opt_state, batch, step_key)),
        repeats=repeats,
        inner=3,
    )

    eager = train.step_function(loss_fn, optimizer)

    def run_eager():
        with jax.disable_jit():
            jax.block_until_ready(eager(params, rest, state, opt_state, batch, step_key))

    sec_eager = best_time(run_eager, repeats=eager_repeats, inner=1)

    evaluate = eqx.filter_jit(evaluate_fn)
    jax.block_until_ready(evaluate(model, state, batch))
    sec_inf = best_time(
        lambda: jax.block_until_ready(evaluate(model, state, batch)), repeats=repeats, inner=3
    )
    n_params = sum(x.size for x in jax.tree.leaves(eqx.filter(model, eqx.is_inexact_array)))
    n_train = sum(x.size for x in jax.tree.leaves(params))
    return {
        "model": name,
        "stage": stage.name,
        "parameters": int(n_params),
        "trainable": int(n_train),
        "compile_s": compile_s,
        "step_s_jit": sec_jit,
        "steps_per_s_jit": 1.0 / sec_jit,
        "step_s_eager": sec_eager,
        "eager_over_jit": sec_eager / sec_jit,
        "inference_frames_per_s": BATCH / sec_inf,
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="three models, fewer repeats")
    parser.add_argument("--models", default=None, help="comma-separated subset of the models")
    opts = parser.parse_args()
    default = list(QUICK) if opts.quick else list(registry.REGISTRY)
    names = default if opts.models is None else opts.models.split(",")
    repeats, eager_repeats = (2, 1) if opts.quick else (5, 2)
    rows = []
    for name in names:
        rows.append(bench_model(name, repeats=repeats, eager_repeats=eager_repeats))
        r = rows[-1]
        print(f"  {name}: {r['steps_per_s_jit']:.2f} steps/s", flush=True)

    print(f"\nsmall models, batch {BATCH}, 96x72 (best of {repeats}; eager best of "
          f"{eager_repeats}); training step = loss + grad + clipped Adam")  # fmt: skip
    print(
        f"{'model':<22} {'stage':<9} {'params':>8} {'compile s':>9} {'steps/s':>8} "
        f"{'ms/step':>8} {'eager s':>8} {'eager/jit':>9} {'infer fps':>9}"
    )
    for r in rows:
        print(
            f"{r['model']:<22} {r['stage']:<9} {r['parameters']:>8} {r['compile_s']:>9.2f} "
            f"{r['steps_per_s_jit']:>8.2f} {1e3 * r['step_s_jit']:>8.1f} "
            f"{r['step_s_eager']:>8.2f} {r['eager_over_jit']:>9.1f} "
            f"{r['inference_frames_per_s']:>9.1f}"
        )
    out = write_results(
        "nets",
        {
            "machine": machine(
                equinox=eqx.__version__, optax=optax.__version__,
                dtype="float32 networks (x64 enabled, as msjax train runs)",
            ),
            "quick": opts.quick,
            "batch": BATCH,
            "rows": rows,
        },
    )  # fmt: skip
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
