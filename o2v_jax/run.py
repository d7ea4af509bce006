"""Host side of a run: output directory, compile, the chunk loop, logging, progress, params."""

import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from o2v_jax.config import TrainConfig, to_dict, validate


def seed_keys(config: TrainConfig) -> jax.Array:
    base = jax.random.PRNGKey(config.seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(config.num_seeds))


def _jsonable(value):
    value = float(value)
    return value if np.isfinite(value) else None


def log_record(config: TrainConfig, step: int, wall: float, sps: float, metrics: dict) -> dict:
    """One line of metrics.jsonl: seed-mean of every metric; returns per seed as well."""
    record = {"step": step, "wall_time_s": round(wall, 3), "sps": round(sps, 1)}
    for name, value in metrics.items():
        value = np.asarray(value)
        with np.errstate(all="ignore"):
            record[name] = _jsonable(np.nanmean(value)) if np.isfinite(value).any() else None
    record["episode_return_per_seed"] = [_jsonable(v) for v in np.asarray(metrics["episode_return"]).reshape(-1)]
    return record


def describe(config: TrainConfig) -> str:
    hp = config.hparams
    return (
        f"o2v_jax: algo={config.algo} env={config.env} device={jax.devices()[0].device_kind} "
        f"({jax.default_backend()})\n"
        f"  steps={config.steps_total:,} seeds={config.num_seeds} "
        f"num_envs={config.num_envs} unroll={config.unroll_length} batch={config.batch_size} "
        f"minibatch={config.minibatch_size} epochs={config.num_epochs} update={config.update_mode}\n"
        f"  options K={config.num_options} d={config.embed_dim} heads={config.num_heads} hidden={config.hidden} critic={config.critic_hidden}/{config.critic_activation} "
        f"detach_embeddings={config.detach_embeddings} dropout={config.dropout}\n"
        f"  lr={hp.learning_rate} clip={hp.clip_eps} discount={hp.discount} lambda={hp.gae_lambda} "
        f"reward_scaling={hp.reward_scaling} option_entropy={hp.option_entropy_coef} "
        f"action_entropy={hp.action_entropy_coef} max_grad_norm={hp.max_grad_norm}\n"
        f"  chunks={config.num_chunks} x {config.chunk_iterations} iterations"
    )


def train(config: TrainConfig, out_dir: str | os.PathLike, progress: bool = True, quiet: bool = False) -> dict:
    """Run `config` to completion, writing config.json, metrics.jsonl and params.msgpack."""
    from o2v_jax.engine import make_train

    validate(config)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(to_dict(config), indent=2))
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))
    say(describe(config))

    trainer = make_train(config)
    t_start = time.perf_counter()
    init = jax.jit(jax.vmap(trainer.init))
    state = init(seed_keys(config))
    jax.block_until_ready(state)
    t_init = time.perf_counter() - t_start
    # Ahead-of-time compile: the compile is timed apart, and a state whose types drifted would
    # be refused rather than silently traced again.
    t0 = time.perf_counter()
    donate = () if jax.default_backend() == "cpu" else (0,)  # CPU cannot donate buffers
    chunk = jax.jit(jax.vmap(trainer.train_chunk), donate_argnums=donate).lower(state).compile()
    t_compile = time.perf_counter() - t0
    say(f"  init {t_init:.1f}s (includes its compile), train-chunk compile {t_compile:.1f}s")

    steps_per_chunk = config.chunk_iterations * config.steps_per_iteration
    total = config.num_chunks * steps_per_chunk
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="step", unit_scale=True, dynamic_ncols=True, file=sys.stderr)
    t_train = time.perf_counter()
    last_record = None
    with open(out / "metrics.jsonl", "w") as log:
        for c in range(config.num_chunks):
            t_chunk = time.perf_counter()
            state, metrics = chunk(state)
            metrics = jax.device_get(metrics)
            now = time.perf_counter()
            sps = steps_per_chunk * config.num_seeds / (now - t_chunk)
            last_record = log_record(config, (c + 1) * steps_per_chunk, now - t_start, sps, metrics)
            log.write(json.dumps(last_record) + "\n")
            log.flush()
            if bar is not None:
                ret = last_record["episode_return"]
                bar.set_postfix(sps=f"{sps:,.0f}", ret="n/a" if ret is None else f"{ret:.1f}", refresh=False)
                bar.update(steps_per_chunk)
            elif not quiet:
                say(f"  step {last_record['step']:>12,}  sps {sps:>10,.0f}  return {last_record['episode_return']}")
    if bar is not None:
        bar.close()
    t_total = time.perf_counter() - t_start
    train_time = time.perf_counter() - t_train
    policy = {"params": state.params, "obs_stats": state.obs_stats}
    (out / "params.msgpack").write_bytes(serialization.to_bytes(jax.device_get(policy)))
    summary = {
        "env": config.env, "algo": config.algo, "device": jax.devices()[0].device_kind,
        "steps": total, "num_seeds": config.num_seeds, "wall_time_s": round(t_total, 2),
        "init_s": round(t_init, 2), "compile_s": round(t_compile, 2), "train_s": round(train_time, 2),
        "sps_train": round(total * config.num_seeds / train_time, 1),
        "final_episode_return": last_record["episode_return"],
        "final_episode_return_per_seed": last_record["episode_return_per_seed"],
        "jax_version": jax.__version__,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    say(f"done: {json.dumps(summary)}")
    return summary
