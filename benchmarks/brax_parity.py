"""Parity with Brax PPO: Brax's own trainer and our `--algo ppo --preset brax`, same env, same
settings, same number of steps, same evaluation (128 episodes of the stochastic policy, Brax's
default), one process.

    python -m benchmarks.brax_parity                              # GPU: ant, 60M steps, 3 seeds
    python -m benchmarks.brax_parity --env point_goals --steps 20480 --seeds 1 --num-envs 16 \
        --batch-size 16 --num-minibatches 4 --unroll-length 4 --evals 4 --eval-envs 16 --episode-length 50 --out /tmp/p.json   # CPU smoke

Writes OUT (default benchmarks/results/brax_parity.json) with every eval point of every seed,
the device and package versions, and `summary` = {device, return_ratio_30M, return_ratio_60M,
sps_ratio} (ours / Brax, medians over seeds), plus OUT.md (a table) and OUT.png (curves, when
matplotlib is installed: `pip install -e '.[bench]'`).
"""

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def brax_settings(args) -> dict:
    """Brax's PPO keyword arguments for `args`: the env's `--preset brax` settings (Brax's
    published ones) with the sizes of `args`, translated once by `brax_settings_for`."""
    return brax_settings_for(preset_config(args, 0), args.evals, args.eval_envs)


def preset_config(args, seed: int):
    """`presets.brax_ppo(env)` with the sizes of `args`: what both trainers are set to train."""
    from o2v_jax import presets

    steps_per_env = args.batch_size * args.num_minibatches * args.unroll_length // args.num_envs
    config = replace(presets.brax_ppo(args.env), num_envs=args.num_envs, unroll_length=steps_per_env,
                     num_minibatches=args.num_minibatches, gae_horizon=args.unroll_length,
                     episode_length=args.episode_length, total_steps=args.steps, seed=seed)
    return replace(config, iterations_per_chunk=max(1, config.num_iterations // args.evals))


def our_config(args, seed: int):
    """The preset config with the `--ours-set` changes (ablations touch ours, never Brax's)."""
    from o2v_jax.config import with_overrides

    return with_overrides(preset_config(args, seed), args.ours_set, flag="--ours-set")


def ours_record(args) -> dict:
    """Our config as JSON, seed left out: what an earlier "ours" run must match to be kept."""
    import dataclasses

    config = dataclasses.asdict(our_config(args, 0))
    config.pop("seed")
    return json.loads(json.dumps(config))


def run_brax(args, seed: int) -> dict:
    return train_brax(args.env, brax_settings(args), seed)


def train_brax(env: str, settings: dict, seed: int, progress=None) -> dict:
    """Brax's own PPO trainer on our registry's `env` with Brax keyword arguments `settings`;
    `progress(point)` sees each eval point as it comes (a cut run still shows how far it got)."""
    from benchmarks import brax_compat

    brax_compat.install()
    from brax.training.agents.ppo import train as brax_ppo

    from o2v_jax.envs import make_env

    curve, sps, t0 = [], [], time.perf_counter()

    def on_metrics(step, metrics):
        if "eval/episode_reward" in metrics:
            point = {"step": int(step), "eval_return": float(metrics["eval/episode_reward"]),
                     "wall_s": round(time.perf_counter() - t0, 2)}
            train = brax_training_diagnostics(metrics, settings.get("entropy_cost", BRAX_ENTROPY_COST))
            curve.append(dict(point, train=train) if train else point)
            if progress:
                progress(point)
        if "training/sps" in metrics:
            sps.append(float(metrics["training/sps"]))

    brax_ppo.train(environment=make_env(env), seed=seed, progress_fn=on_metrics, **settings)
    # Brax's first two epochs include its (double) compile: steady SPS is from the third on.
    steady = sps[2:] or sps[-1:]
    return {"curve": curve, "sps_per_epoch": sps, "sps_steady": float(np.median(steady)),
            "wall_s": round(time.perf_counter() - t0, 2)}


def brax_settings_for(config, evals: int, eval_envs: int) -> dict:
    """The Brax PPO keyword arguments that train what `config` (a `presets.brax_ppo` config)
    trains: Brax's unroll_length is our GAE horizon, its batch_size the unrolls per minibatch."""
    hp, horizon = config.hparams, config.gae_horizon or config.unroll_length
    return dict(num_timesteps=config.total_steps, num_evals=evals + 1, reward_scaling=hp.reward_scaling,
                episode_length=config.episode_length, normalize_observations=config.normalize_observations,
                action_repeat=config.action_repeat, unroll_length=horizon, num_minibatches=config.num_minibatches,
                num_updates_per_batch=config.num_epochs, discounting=hp.discount, learning_rate=hp.learning_rate,
                entropy_cost=hp.action_entropy_coef, num_envs=config.num_envs,
                batch_size=config.num_envs * config.unroll_length // (config.num_minibatches * horizon),
                num_eval_envs=eval_envs)


def run_ours(args, seed: int) -> dict:
    return train_ours(our_config(args, seed), args.eval_envs, seed)


def train_ours(config, eval_envs: int, seed: int, progress=None) -> dict:
    """Our engine on `config` (one seed), a Brax-style eval (`eval_envs` stochastic episodes)
    after every chunk: the eval curve, SPS per chunk, compile and wall time; `progress(point)`
    sees each eval point as it comes."""
    import jax

    from o2v_jax.engine import make_train
    from o2v_jax.evaluate import episode_rollout

    trainer = make_train(config)
    t0 = time.perf_counter()
    # As `o2v_jax.run.train`: one reset executable for init and for the refresh after each chunk.
    key = jax.random.PRNGKey(seed)
    reset, refresh = jax.jit(trainer.env.reset), jax.jit(trainer.refresh_resets)
    state = jax.jit(trainer.init_with_envs)(key, reset(trainer.env_key(key)))
    chunk = jax.jit(trainer.train_chunk, donate_argnums=() if jax.default_backend() == "cpu" else (0,))
    chunk = chunk.lower(state).compile()
    compile_s = time.perf_counter() - t0
    rollout = jax.jit(episode_rollout(trainer, eval_envs, deterministic=False))
    eval_key = jax.random.PRNGKey(10_000 + seed)
    steps_per_chunk = config.chunk_iterations * config.steps_per_iteration

    def evaluate(step):
        returns, _, _ = rollout(state.params, state.obs_stats, jax.random.fold_in(eval_key, step))
        point = {"step": step, "eval_return": float(np.mean(returns)), "wall_s": round(time.perf_counter() - t0, 2)}
        if progress:
            progress(point)
        return point

    curve, sps = [evaluate(0)], []
    for c in range(config.num_chunks):
        t = time.perf_counter()
        state, metrics = chunk(state)
        state = refresh(state, reset(trainer.reset_key(state)))
        jax.block_until_ready((state, metrics))
        sps.append(steps_per_chunk / (time.perf_counter() - t))
        curve.append(dict(evaluate((c + 1) * steps_per_chunk), train=training_diagnostics(metrics)))
    return {"curve": curve, "sps_per_epoch": sps, "sps_steady": float(np.median(sps[1:] or sps)),
            "compile_s": round(compile_s, 2), "wall_s": round(time.perf_counter() - t0, 2)}


# Logged beside each of our eval points, to tell a plateau's cause (a collapsing std, a
# stalled KL, a value net behind its targets) from the curve alone.
TRAIN_DIAGNOSTICS = ("episode_return", "action_std", "action_entropy", "action_approx_kl", "action_clip_frac",
                     "action_value_loss", "grad_norm")


def training_diagnostics(metrics: dict) -> dict:
    """A chunk's summarised metrics -> {name: float or None (no finished episode)}."""
    out = {}
    for k in TRAIN_DIAGNOSTICS:
        if k in metrics:
            v = float(metrics[k])
            out[k] = v if np.isfinite(v) else None
    return out


# brax.training.agents.ppo.train's default entropy_cost.
BRAX_ENTROPY_COST = 1e-4


def brax_training_diagnostics(metrics: dict, entropy_cost: float) -> dict:
    """Brax's logged training losses (of the epoch before an eval) in our diagnostics' terms,
    so the two trainers' curves can be compared point by point: Brax's entropy_loss is
    -entropy_cost * entropy (the same one-sample tanh-Gaussian estimate as ours), and its v_loss
    is 0.25 * mean squared error where our action_value_loss is 0.5 *; its policy_dist_mean_std
    is our action_std (the pre-tanh Gaussian's). Its kl_mean is the analytic KL to the acting
    policy, not our sampled approx_kl, so it keeps its own name. {} before any training."""
    out = {}
    if "training/policy_dist_mean_std" in metrics:
        out["action_std"] = float(metrics["training/policy_dist_mean_std"])
    if "training/entropy_loss" in metrics and entropy_cost > 0:
        out["action_entropy"] = -float(metrics["training/entropy_loss"]) / entropy_cost
    if "training/v_loss" in metrics:
        out["action_value_loss"] = 2.0 * float(metrics["training/v_loss"])
    for name in ("kl_mean", "policy_loss", "total_loss"):
        if f"training/{name}" in metrics:
            out[name] = float(metrics[f"training/{name}"])
    return {k: (v if np.isfinite(v) else None) for k, v in out.items()}


def return_at(curve: list[dict], step: float) -> float:
    """The eval return at `step`, linearly interpolated (the last point past the end)."""
    steps = np.array([p["step"] for p in curve], float)
    returns = np.array([p["eval_return"] for p in curve], float)
    return float(np.interp(step, steps, returns))


def summarize(results: dict, device: str, steps: int) -> dict:
    def ratio(fn):
        ours = np.median([fn(r) for r in results["ours"].values()])
        brax = np.median([fn(r) for r in results["brax"].values()])
        return float(ours / brax) if brax else None

    at = lambda s: (lambda r: return_at(r["curve"], min(s, steps)))
    return {"device": device, "return_ratio_30M": ratio(at(30e6)), "return_ratio_60M": ratio(at(60e6)),
            "sps_ratio": ratio(lambda r: r["sps_steady"])}


def write_report(record: dict, out: Path) -> None:
    # Ratio by the step it is read at; a run shorter than 30M reads both at its end: one column.
    s = record["summary"]
    ratio_at = {min(m, record["steps"]): s[k] for m, k in ((30e6, "return_ratio_30M"), (60e6, "return_ratio_60M"))}
    columns = " | ".join(f"return @{m / 1e6:g}M" for m in ratio_at)
    lines = [f"# Brax PPO parity: {record['env']}, {record['steps']:,} steps, {record['device']}", "",
             f"| trainer | seed | {columns} | final return | steady SPS |",
             "|---|---|" + "---|" * len(ratio_at) + "---|---|"]
    for who in ("ours", "brax"):
        for seed, r in record["results"][who].items():
            c = r["curve"]
            at = " | ".join(f"{return_at(c, m):.1f}" for m in ratio_at)
            lines.append(f"| {who} | {seed} | {at} | {c[-1]['eval_return']:.1f} | {r['sps_steady']:,.0f} |")
    ratios = ", ".join(f"return at {m / 1e6:g}M {v:.3f}" for m, v in ratio_at.items())
    lines += ["", f"ours / Brax (medians over seeds): {ratios}, steady SPS {s['sps_ratio']:.3f}"]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib missing: no plot (pip install -e '.[bench]')", file=sys.stderr)
        return
    # Beside the returns, the training diagnostics both trainers logged (older runs have none).
    logged = lambda name: any(name in p.get("train", {}) for rs in record["results"].values() for r in rs.values()
                              for p in r["curve"])
    panels = [("eval_return", "eval return")] + [(n, label) for n, label in DIAGNOSTIC_PANELS if logged(n)]
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4), squeeze=False)
    for ax, (name, label) in zip(axes.flat, panels):
        for who, color in (("ours", "tab:blue"), ("brax", "tab:orange")):
            labelled = False  # on the first line drawn: a trainer's first seed may lack this diagnostic
            for r in record["results"][who].values():
                points = [(p["step"], p[name] if name == "eval_return" else p.get("train", {}).get(name))
                          for p in r["curve"]]
                points = [(x, y) for x, y in points if y is not None]
                if points:
                    ax.plot(*zip(*points), color=color, alpha=0.8, label=None if labelled else f"{who} PPO")
                    labelled = True
        ax.set_xlabel("env steps")
        ax.set_ylabel(label)
        if ax.get_legend_handles_labels()[0]:
            ax.legend()
    axes.flat[0].set_title(f"{record['env']} on {record['device']}")
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=120)
    plt.close(fig)  # pyplot keeps every figure open otherwise; the tests write dozens


# Training diagnostics drawn beside the eval returns when the file has them.
DIAGNOSTIC_PANELS = (("action_std", "policy std (pre-tanh), training batch"),
                     ("action_entropy", "policy entropy estimate"))


def load_earlier(out: Path, record: dict) -> dict | None:
    """The finished runs of an earlier call with the same env, steps, device and settings, if any.

    Its "ours" runs are kept only when our config is the same too; otherwise they move to
    record["superseded"] (with the config they ran) and are run again, Brax's runs are kept."""
    if not out.exists():
        return None
    try:
        old = json.loads(out.read_text())
    except json.JSONDecodeError:
        return None
    if not all(old.get(k) == record[k] for k in ("env", "steps", "device", "brax_settings")):
        return None
    results = old.get("results", {"ours": {}, "brax": {}})
    record["superseded"] = old.get("superseded", [])
    if "ours_config" in record and not same_program(old.get("ours_config"), record["ours_config"]) \
            and results["ours"]:
        record["superseded"].append({"ours_config": old.get("ours_config"), "ours": results["ours"],
                                     "summary": old.get("summary")})
        results = dict(results, ours={})
    return results


def has_diagnostics(run: dict) -> bool:
    """Whether a run's eval points after the first carry its training diagnostics (`train`)."""
    return all("train" in point for point in run["curve"][1:])


def same_program(old: dict | None, new: dict) -> bool:
    """Whether an earlier run's config `old` trains what `new` does. A field `old` lacks was
    added to TrainConfig after it ran, with a default that keeps the earlier program, so it
    counts as that default (a new field that the preset sets off its default still differs)."""
    import dataclasses

    from o2v_jax.config import TrainConfig

    if old is None:
        return False
    defaults = json.loads(json.dumps(dataclasses.asdict(TrainConfig())))

    def filled(earlier: dict, default: dict) -> dict:
        return {k: filled(earlier.get(k, {}), v) if isinstance(v, dict) else earlier.get(k, v)
                for k, v in default.items()} | {k: v for k, v in earlier.items() if k not in default}

    return filled(old, defaults) == filled(new, defaults)


def save(record: dict, out: Path) -> None:
    results = record["results"]
    if results["ours"] and results["brax"]:
        record["summary"] = summarize(results, record["device"], record["steps"])
    out.write_text(json.dumps(record, indent=1))
    if "summary" in record:
        write_report(record, out)


def build_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m benchmarks.brax_parity", description=__doc__.splitlines()[0])
    p.add_argument("--env", default="ant")
    p.add_argument("--steps", type=int, default=60_000_000)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--first-seed", type=int, default=0,
                   help="run seeds first..first+seeds-1 (a deterministic CPU run replays a seed it already has)")
    p.add_argument("--evals", type=int, default=10, help="eval points after the initial one")
    p.add_argument("--num-envs", type=int, default=4096)
    p.add_argument("--batch-size", type=int, default=2048, help="Brax's batch_size (unrolls per minibatch)")
    p.add_argument("--num-minibatches", type=int, default=32)
    p.add_argument("--unroll-length", type=int, default=5, help="Brax's unroll_length (our GAE horizon)")
    p.add_argument("--eval-envs", type=int, default=128)
    p.add_argument("--episode-length", type=int, default=1000)
    p.add_argument("--only", choices=("ours", "brax"), default=None, help="run one trainer only")
    p.add_argument("--rerun-undiagnosed", action="store_true",
                   help="run again a seed already there whose curve has no training diagnostics (Brax's runs "
                        "before session 15); the old run moves to the record's superseded list")
    p.add_argument("--ours-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="change one TrainConfig field of ours (repeatable), e.g. kernel_init=orthogonal")
    p.add_argument("--out", default="benchmarks/results/brax_parity.json")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = build_args(argv)
    from o2v_jax.xla_setup import serialise_cpu_lapack_for

    serialise_cpu_lapack_for([args.env])
    if args.seeds < 1 or args.first_seed < 0:
        print("error: --seeds must be >= 1 and --first-seed >= 0", file=sys.stderr)
        return 2
    if (args.batch_size * args.num_minibatches) % args.num_envs:
        print("error: batch_size * num_minibatches must be a multiple of num_envs (Brax's rule)", file=sys.stderr)
        return 2
    from o2v_jax.config import ConfigError, validate

    try:
        validate(our_config(args, 0))
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    import jax

    from o2v_jax.provenance import host, versions

    device = jax.devices()[0].device_kind
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    record = {"env": args.env, "steps": args.steps, "device": device, "versions": versions(), "host": host(),
              "brax_settings": brax_settings(args), "ours_config": ours_record(args),
              "results": {"ours": {}, "brax": {}}}
    earlier = load_earlier(out, record)
    if earlier is not None:
        record["results"] = earlier
        done = [f"{who} {s}" for who in earlier for s in earlier[who]]
        print(f"continuing {out}: already there: {', '.join(done) or 'nothing'}", flush=True)
    results = record["results"]
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        for who, fn in (("ours", run_ours), ("brax", run_brax)):
            if args.only not in (None, who):
                continue
            old = results[who].get(f"seed_{seed}")
            if old is not None:
                if has_diagnostics(old) or not args.rerun_undiagnosed:
                    continue
                # kept, not dropped: its curve is still the record of what that run reached
                record.setdefault("superseded", []).append(
                    {"reason": "no training diagnostics", who: {f"seed_{seed}": old}})
            r = fn(args, seed)
            results[who][f"seed_{seed}"] = r
            print(f"{who} seed {seed}: final eval return {r['curve'][-1]['eval_return']:.1f}, "
                  f"steady SPS {r['sps_steady']:,.0f}, wall {r['wall_s']:.0f}s", flush=True)
            save(record, out)  # after every run: a call cut off by its time limit keeps what it finished
    save(record, out)
    if "summary" in record:
        print(json.dumps(record["summary"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
