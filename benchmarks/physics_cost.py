"""Why some MJX tasks step slower than ant, and what a cheaper solver setting costs in fidelity.

    python -m benchmarks.physics_cost                          # ant hopper halfcheetah walker2d, 4096 envs (GPU)
    python -m benchmarks.physics_cost --num-envs 128 --steps 100  # a CPU
    python -m benchmarks.physics_cost --envs halfcheetah --budget 4 8 --num-envs 64 --steps 100

For each task: the physics settings Brax's MJX model uses (substeps per agent step, timestep,
constraint-solver iterations and line-search iterations), the time of a batched env step with
those settings and with a cheaper solver budget (`--budget`; default Brax's ant/humanoid 1
iteration, 4 line-search iterations), how far the cheap solver's trajectory drifts from the
default one (max |qpos| difference after `--steps` steps of the same random actions from the
same states) and in how many envs the two trajectories are bit-identical, next to the drift
that a 1e-6 nudge of the initial qpos causes under the default solver (how chaotic the task is
anyway), and how many envs' states go non-finite within `--stability-steps` random-action
steps under each budget (a diverged env is a NaN in training).
Rows go to benchmarks/results/physics-<device>.json.
"""

import argparse
import json
import sys
import time

import numpy as np

from benchmarks.results_file import device_path, merge_rows

BRAX_CHEAP = (1, 4)  # Brax's solver iterations and line-search iterations for MJX ant and humanoid


def solver(env) -> dict:
    opt = env.sys.opt
    return {"n_frames": int(env._n_frames), "timestep": round(float(opt.timestep), 5),
            "iterations": int(opt.iterations), "ls_iterations": int(opt.ls_iterations)}


def rollout_fn(env, num_envs: int, steps: int):
    import jax

    def run(state, actions):
        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            return s, s.pipeline_state.qpos

        return jax.lax.scan(body, state, actions)

    return jax.jit(run)


def nonfinite_envs(env, state, steps: int) -> int:
    """Envs whose state goes non-finite within `steps` uniform random actions (a fixed key)."""
    import jax
    import jax.numpy as jnp

    num_envs = state.obs.shape[0]
    actions = jax.random.uniform(jax.random.PRNGKey(2), (steps, num_envs, env.action_size), minval=-1, maxval=1)
    _, qpos = rollout_fn(env, num_envs, steps)(state, actions)
    return int(jnp.sum(~jnp.all(jnp.isfinite(qpos), axis=(0, 2))))


def measure(name: str, num_envs: int, steps: int, repeats: int, budget=BRAX_CHEAP, stability_steps: int = 0) -> dict:
    import jax

    from o2v_jax.envs import make_env

    default = make_env(name)
    settings = solver(default)
    cheap = make_env(name, solver_iterations=budget[0], solver_ls_iterations=budget[1])
    keys = jax.random.split(jax.random.PRNGKey(0), num_envs)
    state = jax.jit(jax.vmap(default.reset))(keys)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (steps, num_envs, default.action_size), minval=-1, maxval=1)
    out = {"env": name, **settings, "cheap_iterations": budget[0], "cheap_ls_iterations": budget[1]}
    trajectories = {}
    for label, env in (("default", default), ("cheap", cheap)):
        run = rollout_fn(env, num_envs, steps)
        t0 = time.perf_counter()
        jax.block_until_ready(run(state, actions))  # compile + first run
        out[f"{label}_compile_s"] = round(time.perf_counter() - t0, 2)
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            _, qpos = jax.block_until_ready(run(state, actions))
            times.append(time.perf_counter() - t)
        out[f"{label}_ms_per_step"] = round(1e3 * float(np.median(times)) / steps, 3)
        trajectories[label] = np.asarray(qpos)
    nudged = state.replace(pipeline_state=state.pipeline_state.replace(qpos=state.pipeline_state.qpos + 1e-6))
    _, qpos_nudged = rollout_fn(default, num_envs, steps)(nudged, actions)
    drift = lambda a, b: float(np.nanmedian(np.max(np.abs(a - b)[-1], axis=-1)))
    out["cheap_vs_default_qpos_drift"] = round(drift(trajectories["cheap"], trajectories["default"]), 5)
    # a budget the solver never runs out of gives the default's physics bit for bit
    out["cheap_identical_envs"] = int(np.sum(np.all(trajectories["cheap"] == trajectories["default"], axis=(0, 2))))
    out["nudge_1e-6_qpos_drift"] = round(drift(np.asarray(qpos_nudged), trajectories["default"]), 5)
    out["speedup"] = round(out["default_ms_per_step"] / out["cheap_ms_per_step"], 2)
    if stability_steps:
        out["stability_steps"] = stability_steps
        for label, env in (("default", default), ("cheap", cheap)):
            out[f"{label}_nonfinite_envs"] = nonfinite_envs(env, state, stability_steps)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.physics_cost", description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["ant", "hopper", "halfcheetah", "walker2d"])
    p.add_argument("--num-envs", type=int, default=4096)
    p.add_argument("--steps", type=int, default=200, help="agent steps per timed rollout (and the drift horizon)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--budget", type=int, nargs=2, default=list(BRAX_CHEAP), metavar=("ITERATIONS", "LS_ITERATIONS"),
                   help="the cheaper solver budget to compare (default: Brax's ant/humanoid 1 4)")
    p.add_argument("--stability-steps", type=int, default=0,
                   help="also count the envs that go non-finite within this many random steps (0: skip)")
    p.add_argument("--out-dir", default="benchmarks/results")
    args = p.parse_args(argv)
    if min(args.budget) < 1:
        p.error(f"--budget takes two positive counts, got {args.budget}")
    from o2v_jax.xla_setup import serialise_cpu_lapack_for

    serialise_cpu_lapack_for(args.envs)
    import jax

    device = jax.devices()[0].device_kind
    from o2v_jax import provenance

    path = device_path(args.out_dir, "physics", device)
    # rows from before --budget compared Brax's 1 / 4
    key = lambda r: (r["env"], r["num_envs"], r["steps"], r.get("cheap_iterations", 1), r.get("cheap_ls_iterations", 4))
    for name in args.envs:
        row = dict(measure(name, args.num_envs, args.steps, args.repeats, tuple(args.budget), args.stability_steps),
                   num_envs=args.num_envs, steps=args.steps,
                   device=device, jax_version=jax.__version__, versions=provenance.versions())
        print(json.dumps(row), flush=True)
        rows = merge_rows(path, [row], key)  # written after each task, so a cut run keeps what it measured
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
