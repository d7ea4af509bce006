"""Throughput: raw MJX stepping vs Brax PPO vs our ppo / o2v / dac, one process, one device.

    python -m benchmarks.throughput                      # the base comparison at 4096 envs (GPU)
    python -m benchmarks.throughput --sweep envs options seeds
    python -m benchmarks.throughput --sweep options seeds envs --missing   # in this order, only what the record lacks
    python -m benchmarks.throughput --cpu-sizes --sweep base envs options seeds   # small sizes for a CPU

Every trainer row: compile time apart from run time (our chunk is compiled ahead of time; for
Brax PPO compile is its first two epochs' excess over the steady rate), steady training SPS
(median over chunks after the first), SPS over the whole measurement (init + compile + run),
the compiled program's memory (XLA's memory analysis: arguments + outputs + temporaries) and
the device's peak so far where the backend reports one. SPS counts env steps of all vmapped
seeds together. Rows go to benchmarks/results/throughput-<device>.json (appended by name, so
sweeps can run in separate calls) and a markdown table beside it; `--plot` draws SPS vs
num_envs and SPS vs K.
"""

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks.results_file import device_path, merge_rows

GPU_SIZES = {"base_envs": 4096, "envs": (1024, 4096, 16384, 32768), "options": (2, 4, 8, 16, 32, 64),
             "seeds": (1, 4, 16), "chunks": 6, "chunk_iterations": 4, "eval_envs": 128}
CPU_SIZES = {"base_envs": 128, "envs": (32, 128, 512), "options": (2, 4, 16, 64), "seeds": (1, 4),
             "chunks": 4, "chunk_iterations": 2, "eval_envs": 4}


BASE_ROWS = ("zero", "ppo", "o2v", "dac", "braxnet", "o2vtree", "o2vunroll", "o2vtreeunroll")


def device_info():
    import jax

    dev = jax.devices()[0]
    return dev.device_kind, jax.__version__


def peak_device_bytes():
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def program_bytes(compiled) -> int | None:
    try:
        m = compiled.memory_analysis()
        return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
                   - m.alias_size_in_bytes)
    except Exception:  # not every backend reports it
        return None


def row(name, algo, env, num_envs, num_options, num_seeds, compile_s, sps_steady, sps_overall, program_mem,
        **extra) -> dict:
    kind, version = device_info()
    return {"name": name, "algo": algo, "env": env, "num_envs": num_envs, "num_options": num_options,
            "num_seeds": num_seeds, "compile_s": round(compile_s, 2), "sps_steady": round(sps_steady, 1),
            "sps_overall": round(sps_overall, 1), "peak_mem_bytes": program_mem,
            "device_peak_bytes": peak_device_bytes(), "device": kind, "jax_version": version, **extra}


def env_row_name(random_actions: bool) -> str:
    return f"mjx_{'random' if random_actions else 'zero'}"


def preset_unroll(env: str) -> int:
    """The update loop's unroll of `env`'s GPU preset: what a row without `_unrollN` in its name ran."""
    from o2v_jax import presets

    return presets.preset(env, accelerator=True).update_unroll


def ours_row_name(algo: str, brax_networks: bool = False, update_carry: str = "flat", update_unroll: int | None = None,
                  preset_unroll: int = 1) -> str:
    """`_unrollN` names an unroll other than the preset's (preset_unroll): rows of the preset keep one name when
    the preset changes (since session 62 the GPU preset's is 2, before it 1; each row records its own)."""
    unrolled = update_unroll is not None and update_unroll != preset_unroll
    return (f"ours_{algo}" + ("_braxnet" if brax_networks else "") + ("_tree" if update_carry == "tree" else "")
            + (f"_unroll{update_unroll}" if unrolled else ""))


def row_options(algo: str, num_options: int) -> int:
    """The K a row records: flat PPO has no options, whatever K the sweep passed."""
    return num_options if algo != "ppo" else 0


def measure_env(env_name: str, num_envs: int, steps: int, random_actions: bool, repeats: int = 3) -> dict:
    """Raw stepping of the training-wrapped env (auto-reset included), scanned, no learning."""
    import jax
    import jax.numpy as jnp

    from o2v_jax.envs import make_env, wrap_for_training

    base = make_env(env_name)
    env = wrap_for_training(base, num_envs, 1000, 1)

    def run(state, key):
        def body(s, k):
            a = (jax.random.uniform(k, (num_envs, base.action_size), minval=-1, maxval=1) if random_actions
                 else jnp.zeros((num_envs, base.action_size)))
            return env.step(s, a), None

        state, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state

    t0 = time.perf_counter()
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    step = jax.jit(run)
    compiled = step.lower(state, jax.random.PRNGKey(1)).compile()
    compile_s = time.perf_counter() - t0
    state = jax.block_until_ready(compiled(state, jax.random.PRNGKey(1)))
    times = []
    for i in range(repeats):
        t = time.perf_counter()
        state = jax.block_until_ready(compiled(state, jax.random.PRNGKey(2 + i)))
        times.append(time.perf_counter() - t)
    overall = (repeats + 1) * steps * num_envs / (time.perf_counter() - t0)
    return row(env_row_name(random_actions), "env", env_name, num_envs, 0, 1, compile_s, steps * num_envs / np.median(times), overall,
               program_bytes(compiled), ms_per_batched_step=round(1e3 * np.median(times) / steps, 3))


def measure_ours(algo: str, env_name: str, num_envs: int, num_options: int, num_seeds: int, sizes: dict,
                 breakdown: bool = False, brax_networks: bool = False, update_carry: str = "flat",
                 update_unroll: int | None = None) -> dict:
    import jax

    from o2v_jax import presets
    from o2v_jax.engine import make_train
    from o2v_jax.run import seed_keys

    # Brax-scale settings whatever the device; brax_networks: `--preset brax` (Brax's PPO networks)
    config = presets.brax_ppo(env_name) if brax_networks else presets.preset(env_name, accelerator=True)
    unroll = config.unroll_length
    preset_loop_unroll = config.update_unroll
    config = replace(config, algo=algo, num_envs=num_envs, num_options=num_options, num_seeds=num_seeds,
                     iterations_per_chunk=sizes["chunk_iterations"], update_carry=update_carry,
                     update_unroll=preset_loop_unroll if update_unroll is None else update_unroll,
                     total_steps=sizes["chunks"] * sizes["chunk_iterations"] * num_envs * unroll)
    trainer = make_train(config)
    t0 = time.perf_counter()
    state = jax.block_until_ready(jax.jit(jax.vmap(trainer.init))(seed_keys(config)))
    t_init = time.perf_counter() - t0
    donate = () if jax.default_backend() == "cpu" else (0,)
    t1 = time.perf_counter()
    compiled = jax.jit(jax.vmap(trainer.train_chunk), donate_argnums=donate).lower(state).compile()
    compile_s = time.perf_counter() - t1
    mem = program_bytes(compiled)
    per_chunk = config.chunk_iterations * config.steps_per_iteration * num_seeds
    times = []
    for _ in range(config.num_chunks):
        t = time.perf_counter()
        state, metrics = compiled(state)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - t)
    overall = per_chunk * len(times) / (time.perf_counter() - t0)
    iteration_ms = 1e3 * np.median(times[1:] or times) / config.chunk_iterations
    extra = {"rollout_ms": None, "iteration_ms": round(iteration_ms, 3)}
    if breakdown:
        extra["rollout_ms"] = round(rollout_ms(trainer, state), 3)
    return row(ours_row_name(algo, brax_networks, update_carry, update_unroll, preset_loop_unroll), algo, env_name,
               num_envs, row_options(algo, num_options), num_seeds, compile_s,
               per_chunk / np.median(times[1:] or times), overall, mem, init_s=round(t_init, 2),
               unroll_length=unroll, first_chunk_s=round(times[0], 3), update_carry=config.update_carry,
               update_unroll=config.update_unroll, **extra)


def rollout_ms(trainer, state, repeats: int = 5) -> float:
    """Milliseconds of one iteration's rollout alone (unroll_length env + policy steps, seeds
    vmapped): the rest of an iteration (targets, epochs of minibatch updates) is the update."""
    import jax

    keys = jax.vmap(lambda k: jax.random.split(k, repeats))(state.key)  # [S, repeats, 2]
    roll = jax.jit(jax.vmap(lambda s, k: trainer.rollout(s, k)[1].reward))
    jax.block_until_ready(roll(state, keys[:, 0]))
    times = []
    for i in range(1, repeats):
        t = time.perf_counter()
        jax.block_until_ready(roll(state, keys[:, i]))
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


# Brax's ant PPO sizes at 4,096 envs (its published settings): each iteration is 32 minibatches of 2,048 unrolls
# of 5 steps; other env counts scale the unrolls per minibatch. measure_brax trains them, brax_rollout times their
# rollout.
BRAX_UNROLL, BRAX_MINIBATCHES, BRAX_BATCH_AT_4096 = 5, 32, 2048


def measure_brax(env_name: str, num_envs: int, sizes: dict, breakdown: bool = True) -> dict:
    """Brax's own PPO with its ant settings; epochs = our chunks, no evals in between; `breakdown`: its rollout
    timed alone too (`brax_rollout`)."""
    from benchmarks import brax_compat

    brax_compat.install()
    from brax.training.agents.ppo import train as brax_ppo

    from o2v_jax.envs import make_env

    batch = max(1, BRAX_BATCH_AT_4096 * num_envs // 4096)
    iteration = batch * BRAX_MINIBATCHES * BRAX_UNROLL
    per_epoch = sizes["chunk_iterations"] * iteration
    epochs = sizes["chunks"]
    sps, stamps = [], []
    t0 = time.perf_counter()

    def progress(step, metrics):
        stamps.append(time.perf_counter())
        if "training/sps" in metrics:
            sps.append(float(metrics["training/sps"]))

    brax_ppo.train(environment=make_env(env_name), num_timesteps=per_epoch * epochs, num_evals=epochs + 1,
                   reward_scaling=10.0, episode_length=1000, normalize_observations=True, unroll_length=BRAX_UNROLL,
                   num_minibatches=BRAX_MINIBATCHES, num_updates_per_batch=4, discounting=0.97, learning_rate=3e-4,
                   entropy_cost=1e-2, num_envs=num_envs, batch_size=batch, num_eval_envs=sizes["eval_envs"],
                   progress_fn=progress, seed=0)
    wall = time.perf_counter() - t0
    steady = float(np.median(sps[2:] or sps[-1:]))
    steps_done = per_epoch * epochs
    # What the first two epochs took beyond the steady rate: Brax's compile (twice, see README).
    first_two = sum(per_epoch / s for s in sps[:2])
    compile_s = max(0.0, first_two - 2 * per_epoch / steady)
    # Brax's iteration from its SPS, and its rollout timed alone: the split that ours has as rollout_ms
    extra = {"iteration_ms": round(1e3 * iteration / steady, 3), "rollout_ms": None}
    if breakdown:
        extra["rollout_ms"] = round(brax_rollout(env_name, num_envs, batch)["rollout_ms"], 3)
    return row("brax_ppo", "brax_ppo", env_name, num_envs, 0, 1, compile_s, steady, steps_done / wall, None,
               sps_per_epoch=[round(s, 1) for s in sps], **extra)


def brax_rollout(env_name: str, num_envs: int, batch_size: int, num_minibatches: int = BRAX_MINIBATCHES,
                 unroll_length: int = BRAX_UNROLL, episode_length: int = 1000, repeats: int = 5) -> dict:
    """Brax PPO's rollout alone, as its training step runs it: `batch_size * num_minibatches / num_envs` scanned
    `acting.generate_unroll`s of `unroll_length` steps with its default networks' stochastic policy on Brax's
    training wrappers, at initial parameters (Brax's physics costs the same before and after learning, README).
    Its time against Brax's iteration (steps / SPS) splits Brax's iteration into rollout and update, as
    `rollout_ms` splits ours. Returns {"rollout_ms", "steps", "compiles"}; timed after two warm calls, since the
    reset state's types differ from the step's (the weak-type retrace)."""
    import jax
    from brax import envs as brax_envs
    from brax.training import acting
    from brax.training.acme import running_statistics
    from brax.training.agents.ppo import networks as ppo_networks

    from o2v_jax.envs import make_env

    if (batch_size * num_minibatches) % num_envs:
        raise ValueError(f"batch_size x num_minibatches ({batch_size * num_minibatches}) must be a multiple of "
                         f"num_envs ({num_envs})")
    env = brax_envs.training.wrap(make_env(env_name), episode_length=episode_length, action_repeat=1)
    key_env, key_net, key = jax.random.split(jax.random.PRNGKey(0), 3)
    state = jax.jit(env.reset)(jax.random.split(key_env, num_envs))
    obs_size = state.obs.shape[-1]
    network = ppo_networks.make_ppo_networks(obs_size, env.action_size,
                                             preprocess_observations_fn=running_statistics.normalize)
    normalizer = running_statistics.init_state(jax.ShapeDtypeStruct((obs_size,), jax.numpy.float32))
    params = (normalizer, network.policy_network.init(key_net), network.value_network.init(key_net))
    make_policy = ppo_networks.make_inference_fn(network)
    scans = batch_size * num_minibatches // num_envs

    @jax.jit
    def roll(state, key, params):  # the parameters as an input, as in Brax's step: no constant-folded weights
        policy = make_policy(params)

        def unroll(carry, _):
            current, current_key = carry
            current_key, next_key = jax.random.split(current_key)
            current, data = acting.generate_unroll(env, current, policy, current_key, unroll_length,
                                                   extra_fields=("truncation", "episode_metrics", "episode_done"))
            return (current, next_key), data.reward

        (state, _), rewards = jax.lax.scan(unroll, (state, key), (), length=scans)
        return state, rewards

    times = []
    for i, k in enumerate(jax.random.split(key, repeats + 2)):
        t = time.perf_counter()
        state, rewards = jax.block_until_ready(roll(state, k, params))
        if i >= 2:
            times.append(time.perf_counter() - t)
    return {"rollout_ms": 1e3 * float(np.median(times)), "steps": int(rewards.size), "compiles": roll._cache_size()}


def run_sweeps(args, sizes, out_dir: Path, plan_for: str | None = None) -> list:
    """The sweeps in the order given; with `args.missing`, only the rows this device's record lacks.

    With `plan_for` (a device name) nothing is measured: the keys of the rows that device's record lacks come back,
    in the order a `--missing` run would measure them."""
    env, base = args.env, sizes["base_envs"]
    rows, lacking = [], []
    have = recorded_keys(out_dir, plan_for or device_info()[0]) if args.missing or plan_for else set()

    def wanted(name, num_envs, num_options=0, num_seeds=1) -> bool:
        if (name, env, num_envs, num_options, num_seeds) not in have:
            lacking.append((name, env, num_envs, num_options, num_seeds))
            return not plan_for
        if not plan_for:
            print(f"skip {name} envs={num_envs} K={num_options} seeds={num_seeds}: in the record (--missing)",
                  flush=True)
        return False

    def add(r):
        # rows from earlier runs stay in the file beside this run's: the date says which ran together
        r.setdefault("date", time.strftime("%Y-%m-%d", time.gmtime()))
        print(json.dumps({k: r.get(k) for k in ("name", "num_envs", "num_options", "num_seeds", "compile_s",
                                                 "sps_steady", "sps_overall", "peak_mem_bytes", "iteration_ms",
                                                 "rollout_ms")}), flush=True)
        rows.append(r)
        write([r], out_dir)  # row by row: a call cut off by its time limit keeps what it measured

    def ours(algo, num_envs, num_options, num_seeds, brax_networks=False, update_carry="flat", update_unroll=None,
             **kw):
        if wanted(ours_row_name(algo, brax_networks, update_carry, update_unroll, preset_unroll(env)), num_envs,
                  row_options(algo, num_options), num_seeds):
            add(measure_ours(algo, env, num_envs, num_options, num_seeds, sizes, brax_networks=brax_networks,
                             update_carry=update_carry, update_unroll=update_unroll, **kw))

    def raw(num_envs, random_actions=True):
        if wanted(env_row_name(random_actions), num_envs):
            add(measure_env(env, num_envs, steps, random_actions=random_actions))

    steps = 8 * sizes["chunk_iterations"] * 5
    for sweep in args.sweep:
        if sweep == "base":
            if "zero" in args.algos:
                raw(base, random_actions=False)
            raw(base)
            if not args.no_brax and wanted("brax_ppo", base):
                add(measure_brax(env, base, sizes))
            for algo in ("ppo", "o2v", "dac"):
                if algo in args.algos:
                    ours(algo, base, 4, 1, breakdown=True)
            if "braxnet" in args.algos:
                ours("ppo", base, 4, 1, breakdown=True, brax_networks=True)
            if "o2vtree" in args.algos:
                ours("o2v", base, 4, 1, breakdown=True, update_carry="tree")
            if "o2vunroll" in args.algos:
                for n in args.update_unroll:
                    ours("o2v", base, 4, 1, breakdown=True, update_unroll=n)
            # both changes to the update loop at once: with o2v, o2vtree and o2vunroll, a 2 x 2 in one process
            if "o2vtreeunroll" in args.algos:
                for n in args.update_unroll:
                    ours("o2v", base, 4, 1, breakdown=True, update_carry="tree", update_unroll=n)
        elif sweep == "envs":
            for n in sizes["envs"]:
                raw(n)
                ours("o2v", n, 4, 1)
        elif sweep == "options":
            # O2V's curve first: its K=64 / K=4 ratio is the target, DAC's curve the comparison.
            for algo in args.options_algos:
                for k in sizes["options"]:
                    ours(algo, base, k, 1)
        elif sweep == "seeds":
            # seed_envs: envs per seed; at 4096 one seed already fills a GPU, so the >= 10x target
            # for 16 seeds is about small per-seed batches (the paper protocol runs 256).
            for n_seeds in sizes["seeds"]:
                ours("o2v", sizes.get("seed_envs", base), 4, n_seeds)
    return lacking if plan_for else rows


def recorded_keys(out_dir: Path, device: str) -> set[tuple]:
    path = device_path(out_dir, "throughput", device)
    return {key(r) for r in json.loads(path.read_text())} if path.exists() else set()


def key(r: dict) -> tuple:
    return (r["name"], r["env"], r["num_envs"], r["num_options"], r["num_seeds"])


def write(rows: list[dict], out_dir: Path) -> Path:
    path = device_path(out_dir, "throughput", rows[0]["device"])
    table = sorted(merge_rows(path, rows, key),
                   key=lambda r: (r["env"], r["name"], r["num_envs"], r["num_options"], r["num_seeds"]))
    path.write_text(json.dumps(table, indent=1))
    lines = ["| name | env | envs | K | seeds | compile s | steady SPS | overall SPS | program MB | ms/iter | rollout ms |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in table:
        mem = "" if r["peak_mem_bytes"] is None else f"{r['peak_mem_bytes'] / 2**20:,.0f}"
        lines.append(f"| {r['name']} | {r['env']} | {r['num_envs']} | {r['num_options']} | {r['num_seeds']} | "
                     f"{r['compile_s']:.1f} | {r['sps_steady']:,.0f} | {r['sps_overall']:,.0f} | {mem} | "
                     f"{_ms(r.get('iteration_ms'))} | {_ms(r.get('rollout_ms'))} |")
    path.with_suffix(".md").write_text(f"Device: {rows[0]['device']}, jax {rows[0]['jax_version']}\n\n"
                                       + "\n".join(lines) + "\n")
    return path


def _ms(value) -> str:
    return "" if value is None else f"{value:.1f}"


def plot(path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = json.loads(path.read_text())
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for name in ("mjx_random", "ours_o2v"):
        pts = sorted((r["num_envs"], r["sps_steady"]) for r in rows if r["name"] == name and r["num_seeds"] == 1
                     and r["num_options"] in (0, 4))
        if pts:
            a.plot(*zip(*pts), marker="o", label=name)
    a.set(xscale="log", yscale="log", xlabel="num_envs", ylabel="steady env steps/s", title="SPS vs num_envs")
    a.legend()
    base = max((r["num_envs"] for r in rows if r["name"] == "ours_dac"), default=None)
    for name in ("ours_o2v", "ours_dac"):
        pts = sorted((r["num_options"], r["sps_steady"]) for r in rows if r["name"] == name
                     and r["num_envs"] == base and r["num_seeds"] == 1)
        if pts:
            b.plot(*zip(*pts), marker="o", label=name)
    b.set(xscale="log", xlabel="options K", ylabel="steady env steps/s", title=f"SPS vs K ({base} envs)")
    # log-scale minor labels overlap over 2..64; label the K values themselves
    ks = sorted({r["num_options"] for r in rows if r["name"] in ("ours_o2v", "ours_dac") and r["num_envs"] == base})
    b.set_xticks(ks, [str(k) for k in ks])
    b.minorticks_off()
    b.legend()
    fig.suptitle(rows[0]["device"])
    fig.tight_layout()
    fig.savefig(path.with_suffix(".png"), dpi=110)
    plt.close(fig)  # pyplot keeps every figure open otherwise; the tests write dozens


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.throughput", description=__doc__.splitlines()[0])
    p.add_argument("--env", default="ant")
    p.add_argument("--sweep", nargs="+", choices=("base", "envs", "options", "seeds"), default=["base"])
    p.add_argument("--cpu-sizes", action="store_true", help="small sizes a CPU measures in minutes")
    p.add_argument("--no-brax", action="store_true", help="skip Brax's PPO")
    p.add_argument("--algos", nargs="+", choices=BASE_ROWS, default=list(BASE_ROWS),
                   help="rows of the base sweep besides raw stepping with random actions and Brax PPO "
                        "(zero: raw stepping with zero actions; braxnet: our ppo with --preset brax; "
                        "o2vtree: o2v with update_carry='tree'; o2vunroll: o2v with each --update-unroll; "
                        "o2vtreeunroll: both)")
    p.add_argument("--update-unroll", type=int, nargs="+", default=[1],
                   help="minibatch steps per update-loop body of the o2vunroll rows (TrainConfig.update_unroll; "
                        "the o2v rows run the GPU preset's, 2): 1 is the rolled loop")
    p.add_argument("--options", type=int, nargs="+", default=None, help="K values of the options sweep")
    p.add_argument("--options-algos", nargs="+", choices=("o2v", "dac"), default=["o2v", "dac"],
                   help="algorithms of the options sweep, in this order")
    p.add_argument("--envs", type=int, nargs="+", default=None, help="num_envs values of the envs sweep")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="seed counts of the seeds sweep")
    p.add_argument("--seed-envs", type=int, default=None, help="envs per seed in the seeds sweep (default: the base)")
    p.add_argument("--plot", action="store_true", help="also draw the PNG (needs matplotlib)")
    p.add_argument("--out-dir", default="benchmarks/results")
    p.add_argument("--missing", action="store_true",
                   help="measure only the rows that this device's record in --out-dir lacks (a cut call's sweeps "
                        "go on where they stopped)")
    p.add_argument("--plan-for", metavar="DEVICE", default=None,
                   help="measure nothing: list the rows that DEVICE's record in --out-dir lacks, at GPU sizes "
                        "(what `--missing` would measure on that card), one per line")
    args = p.parse_args(argv)
    from o2v_jax.xla_setup import serialise_cpu_lapack_for

    serialise_cpu_lapack_for([args.env])
    from o2v_jax.envs import ENV_NAMES

    counts = [*(args.options or ()), *(args.envs or ()), *(args.seeds or ())]
    if any(k < 1 for k in counts + args.update_unroll) or (args.seed_envs is not None and args.seed_envs < 1):
        print("error: --options, --envs, --seeds, --seed-envs and --update-unroll take positive integers",
              file=sys.stderr)
        return 2
    if args.env not in ENV_NAMES:
        print(f"error: unknown env {args.env!r}; valid: {', '.join(ENV_NAMES)}", file=sys.stderr)
        return 2
    if any(a in args.algos for a in ("o2vunroll", "o2vtreeunroll")) and preset_unroll(args.env) in args.update_unroll:
        print(f"error: --update-unroll {preset_unroll(args.env)} is the GPU preset's: the o2v and o2vtree rows "
              "measure it", file=sys.stderr)
        return 2
    import jax

    gpu = not args.cpu_sizes and (args.plan_for is not None or jax.default_backend() != "cpu")
    sizes = dict(GPU_SIZES if gpu else CPU_SIZES)
    if args.options:
        sizes["options"] = tuple(args.options)
    if args.envs:
        sizes["envs"] = tuple(args.envs)
    if args.seeds:
        sizes["seeds"] = tuple(args.seeds)
    if args.seed_envs:
        sizes["seed_envs"] = args.seed_envs
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if args.plan_for:
        lacking = run_sweeps(args, sizes, out, plan_for=args.plan_for)
        for name, env, num_envs, k, seeds in lacking:
            print(f"{name} env={env} envs={num_envs} K={k} seeds={seeds}")
        print(f"{len(lacking)} rows lacking in {device_path(out, 'throughput', args.plan_for)}")
        return 0
    rows = run_sweeps(args, sizes, out)
    if not rows:
        print("nothing to measure: the record has every row of these sweeps (--missing)")
        return 0
    path = write(rows, out)
    if args.plot:
        plot(path)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
