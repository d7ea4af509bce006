"""What the recomputed targets' next-value bootstraps save: `--preset brax` PPO with them and
with the value net on every next observation (the general path), in one process.

    python -m benchmarks.recompute_cost                       # ant, 128 envs (the CPU parity size)
    python -m benchmarks.recompute_cost --num-envs 4096       # Brax's ant size, on a GPU

Both programs are compiled first; then their chunks run interleaved (full, next-value, full, ...)
so that a drift in the machine's speed falls on both alike. Reports the update program's FLOPs
(XLA's cost analysis), compile time, each chunk's time and the median SPS of each; no file.
"""

import argparse
import json
import sys
import time
from dataclasses import replace


def measure(env: str, num_envs: int, iterations: int, reps: int) -> dict:
    import jax
    import numpy as np

    from o2v_jax import engine
    from o2v_jax.presets import brax_ppo

    config = brax_ppo(env)
    config = replace(config, num_envs=num_envs, iterations_per_chunk=iterations,
                     total_steps=num_envs * config.unroll_length * iterations * (reps + 1))
    shortcut = engine.Trainer.bootstraps_from_next_values
    runs = {}
    try:
        for name, prop in (("full", property(lambda self: False)), ("next_value", shortcut)):
            engine.Trainer.bootstraps_from_next_values = prop  # read at trace time only
            trainer = engine.make_train(config)
            state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
            t = time.perf_counter()
            chunk = jax.jit(trainer.train_chunk).lower(state).compile()
            compile_s = time.perf_counter() - t
            _, traj, _ = jax.jit(trainer.rollout)(state, jax.random.PRNGKey(1))
            batch = jax.jit(trainer.make_batch)(state, traj)
            cost = jax.jit(trainer.update).lower(state.params, state.opt_state, batch, state.hparams,
                                                 jax.random.PRNGKey(2)).compile().cost_analysis()
            cost = cost[0] if isinstance(cost, list) else cost
            state, _ = chunk(state)  # the first call pays any one-time work
            jax.block_until_ready(state)
            runs[name] = {"chunk": chunk, "state": state, "times": [], "compile_s": round(compile_s, 2),
                          "update_gflop": round(float(cost.get("flops", 0.0)) / 1e9, 3)}
    finally:
        engine.Trainer.bootstraps_from_next_values = shortcut
    for _ in range(reps):
        for run in runs.values():
            t = time.perf_counter()
            run["state"], _ = run["chunk"](run["state"])
            jax.block_until_ready(run["state"])
            run["times"].append(round(time.perf_counter() - t, 3))
    steps = num_envs * config.unroll_length * iterations
    out = {"env": env, "num_envs": num_envs, "device": jax.devices()[0].device_kind}
    for name, run in runs.items():
        out[name] = {k: run[k] for k in ("compile_s", "update_gflop", "times")}
        out[name]["sps"] = round(steps / float(np.median(run["times"])))
    out["sps_ratio"] = round(out["next_value"]["sps"] / out["full"]["sps"], 3)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.recompute_cost", description=__doc__.splitlines()[0])
    p.add_argument("--env", default="ant")
    p.add_argument("--num-envs", type=int, default=128)
    p.add_argument("--iterations", type=int, default=6, help="iterations per timed chunk")
    p.add_argument("--reps", type=int, default=4, help="timed chunks of each program")
    args = p.parse_args(argv)
    from o2v_jax.xla_setup import serialise_cpu_lapack_for

    serialise_cpu_lapack_for([args.env])
    if min(args.num_envs, args.iterations, args.reps) < 1:
        print("error: --num-envs, --iterations and --reps must be positive", file=sys.stderr)
        return 2
    from o2v_jax.config import ConfigError, validate
    from o2v_jax.envs import ENV_NAMES
    from o2v_jax.presets import brax_ppo

    if args.env not in ENV_NAMES:
        print(f"error: unknown env {args.env!r}; valid: {', '.join(ENV_NAMES)}", file=sys.stderr)
        return 2
    try:
        validate(replace(brax_ppo(args.env), num_envs=args.num_envs))
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(measure(args.env, args.num_envs, args.iterations, args.reps)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
