"""What one PPO minibatch step costs per algorithm: time and kernel count.

    python -m benchmarks.step_cost                  # GPU preset sizes (ant: minibatch 10,240)
    python -m benchmarks.step_cost --minibatch 64   # the paper's minibatch

An iteration of the GPU preset runs 4 epochs x 32 minibatch steps one after another, each a
forward and backward pass of small networks: on a GPU such a step is bound by how many kernels
it launches, not by its FLOPs. This compiles `Trainer.minibatch_step` alone for each algorithm
on a synthetic minibatch (random normalised observations, the agent's own `act` for the
extras, `targets` over one step), times it (median of repeated calls, after a warm-up), and
counts the instructions of the optimised program's entry computation that launch work
(fusions, library calls such as GEMMs, copies; not parameters, tuples or bitcasts) as a proxy
for kernels per step. Rows go to benchmarks/results/step_cost-<device>.json.
"""

import argparse
import json
import re
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks.results_file import device_path

ALGOS = ("ppo", "o2v", "dac", "ppoc", "ahp")
# Entry-computation instructions that launch nothing on their own.
_FREE = {"parameter", "tuple", "get-tuple-element", "bitcast", "constant", "after-all", "partition-id",
         "replica-id", "opt-barrier"}


def entry_ops(hlo_text: str) -> dict:
    """Counts of instruction kinds in the optimised module's ENTRY computation."""
    counts: dict[str, int] = {}
    in_entry = False
    for line in hlo_text.splitlines():
        if line.startswith("ENTRY "):
            in_entry = True
            continue
        if in_entry:
            if line.startswith("}"):
                break
            m = re.search(r"=\s*[^=]*?\s([a-z][a-z0-9\-]*)\(", line)
            if m:
                counts[m.group(1)] = counts.get(m.group(1), 0) + 1
    return counts


def launched(counts: dict) -> int:
    return sum(n for op, n in counts.items() if op not in _FREE)


def synthetic_batch(trainer, params, size: int, key):
    import jax
    import jax.numpy as jnp

    from o2v_jax.agents.base import Minibatch

    k_obs, k_act, k_rew = jax.random.split(key, 3)
    obs = jax.random.normal(k_obs, (size, trainer.obs_size))
    action, extras = trainer.agent.act(params, obs, trainer.agent.initial_carry(size), k_act)
    one_step = lambda x: x[None]
    rewards = jax.random.normal(k_rew, (1, size))
    zeros = jnp.zeros((1, size))
    targets = trainer.agent.targets(rewards, zeros, zeros, jax.tree.map(one_step, extras), zeros,
                                    trainer.config.hparams.as_arrays(), True)
    return Minibatch(obs=obs, action=action, extras=extras, targets=jax.tree.map(lambda x: x[0], targets))


def measure(algo: str, env: str, num_options: int, minibatch: int | None, repeats: int,
            hlo_dir: str | None = None, update_carry: str = "flat") -> list[dict]:
    import jax
    from jax.flatten_util import ravel_pytree

    from o2v_jax import presets
    from o2v_jax.engine import make_train

    config = replace(presets.preset(env, accelerator=True), algo=algo, num_options=num_options,
                     update_carry=update_carry)
    size = minibatch or config.minibatch_size
    trainer = make_train(config)
    # No env reset: the step needs only the parameters and the optimiser state.
    params = trainer.agent.init(jax.random.PRNGKey(0))
    flat_params, unravel = ravel_pytree(params)
    opt_state = trainer.optimizer.init(flat_params)
    batch = jax.jit(lambda p, k: synthetic_batch(trainer, p, size, k))(params, jax.random.PRNGKey(1))
    hparams = config.hparams.as_arrays()
    rows = []
    phases = [tuple(trainer.agent.loss_groups)] if config.update_mode == "joint" else \
        [(g,) for g in trainer.agent.loss_groups]
    for groups in phases:
        step = jax.jit(lambda c, xs, g=groups: trainer.minibatch_step(g, hparams, unravel, None, c, xs))
        carry = (flat_params if update_carry == "flat" else params, opt_state)
        xs = (batch, jax.random.PRNGKey(2))
        t0 = time.perf_counter()
        compiled = step.lower(carry, xs).compile()
        compile_s = time.perf_counter() - t0
        hlo_text = compiled.as_text()
        counts = entry_ops(hlo_text)
        if hlo_dir:
            # The optimised program itself, to see which fusions a step launches.
            # Plain names: the GPU machine returns no file whose name has a '+'.
            out_path = Path(hlo_dir) / f"{algo}-{'-'.join(groups)}-{update_carry}-{jax.devices()[0].platform}.hlo.txt"
            out_path.parent.mkdir(parents=True, exist_ok=True)
            out_path.write_text(hlo_text)
        out = compiled(carry, xs)
        jax.block_until_ready(out)
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            out = compiled(carry, xs)
            jax.block_until_ready(out)
            times.append(time.perf_counter() - t)
        dev = jax.devices()[0]
        rows.append({
            "algo": algo, "env": env, "groups": "+".join(groups), "num_options": num_options if algo != "ppo" else 0,
            "update_carry": update_carry, "minibatch": size, "params": int(sum(x.size for x in jax.tree.leaves(params))),
            "step_ms": round(1e3 * float(np.median(times)), 4), "compile_s": round(compile_s, 2),
            "kernels": launched(counts), "entry_ops": dict(sorted(counts.items(), key=lambda kv: -kv[1])),
            "device": dev.device_kind, "jax_version": jax.__version__,
        })
    return rows


def main(argv=None) -> int:
    from o2v_jax.config import UPDATE_CARRIES

    p = argparse.ArgumentParser(prog="python -m benchmarks.step_cost", description=__doc__.splitlines()[0])
    p.add_argument("--env", default="ant")
    p.add_argument("--algos", nargs="+", default=["ppo", "o2v", "dac"])
    p.add_argument("--options", type=int, default=4)
    p.add_argument("--minibatch", type=int, default=None, help="rows per step (default: the GPU preset's)")
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--out-dir", default=str(Path(__file__).parent / "results"))
    p.add_argument("--hlo-dir", default=None, help="also write each step's optimised HLO text here")
    p.add_argument("--update-carry", choices=UPDATE_CARRIES, default="flat",
                   help="what the minibatch loop carries (TrainConfig.update_carry)")
    args = p.parse_args(argv)
    from o2v_jax.xla_setup import serialise_cpu_lapack_for

    serialise_cpu_lapack_for([args.env])
    from o2v_jax.envs import ENV_NAMES

    bad = [a for a in args.algos if a not in ALGOS]
    if bad or args.env not in ENV_NAMES:
        print(f"error: unknown {'algo ' + str(bad) if bad else 'env ' + args.env}; algos: {', '.join(ALGOS)}; "
              f"envs: {', '.join(ENV_NAMES)}", file=sys.stderr)
        return 2
    if (args.minibatch is not None and args.minibatch < 1) or args.repeats < 1:
        print("error: --minibatch and --repeats must be positive", file=sys.stderr)
        return 2
    rows = []
    for algo in args.algos:
        for r in measure(algo, args.env, args.options, args.minibatch, args.repeats, args.hlo_dir,
                         args.update_carry):
            print(json.dumps({k: v for k, v in r.items() if k != "entry_ops"}), flush=True)
            rows.append(r)
    out = device_path(args.out_dir, "step_cost", rows[0]["device"])
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
