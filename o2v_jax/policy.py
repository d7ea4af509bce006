"""A trained run outside the trainer: `load_run` restores a checkpoint, `load_policy` turns it
into a jitted `policy(obs, prev_option, key) -> (action, option)`."""

from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from o2v_jax import checkpoint
from o2v_jax.config import TrainConfig


class LoadedRun(NamedTuple):
    config: TrainConfig
    trainer: Any  # o2v_jax.engine.Trainer built from the run's config
    state: Any  # the checkpointed TrainState, leaves [num_seeds, ...]
    step: int  # env steps per seed at the checkpoint

    def seed(self, index: int = 0):
        """(params, obs_stats) of one of the run's vmapped seeds."""
        pick = lambda tree: jax.tree.map(lambda x: x[index], tree)
        return pick(self.state.params), pick(self.state.obs_stats)


def load_run(run_dir, step: int | None = None) -> LoadedRun:
    """The run's config and its checkpoint at `step` (default: the latest); CheckpointError if
    the directory is missing, not a run, or its checkpoint is unreadable."""
    from o2v_jax.engine import make_train
    from o2v_jax.run import seed_keys

    config = checkpoint.load_resumable_config(run_dir)
    trainer = make_train(config)
    abstract = jax.eval_shape(jax.vmap(trainer.init), seed_keys(config))
    state, host = checkpoint.restore(Path(run_dir), abstract, step)
    return LoadedRun(config=config, trainer=trainer, state=state, step=int(host["step"]))


def make_policy(trainer, params, obs_stats, deterministic: bool) -> Callable:
    """policy(obs [B, obs] or [obs], prev_option [B] or [], key) -> (action, option); unjitted."""
    agent = trainer.agent

    def policy(obs, prev_option, key):
        single = obs.ndim == 1
        obs = jnp.atleast_2d(jnp.asarray(obs, jnp.float32))
        prev_option = jnp.broadcast_to(jnp.asarray(prev_option, jnp.int32), obs.shape[:1])
        obs = trainer.normalize(obs_stats, obs)
        action, extras = agent.act(params, obs, agent.carry_from_option(prev_option), key, deterministic)
        option = extras.get("option", jnp.full(obs.shape[:1], -1, jnp.int32))
        action = jnp.clip(action, -1.0, 1.0)  # what the environment was given in training
        return (action[0], option[0]) if single else (action, option)

    return policy


def load_policy(run_dir, deterministic: bool = False, seed_index: int = 0, step: int | None = None) -> Callable:
    """A jitted `policy(obs, prev_option, key) -> (action, option)` of a trained run.

    `obs` is the raw environment observation (normalised inside with the run's statistics),
    batched [B, obs] or single [obs]; `prev_option` is the option the policy returned at the
    previous step, or -1 at the start of an episode. `deterministic` takes the most likely
    option and the mean action. `seed_index` picks one of a multi-seed run's seeds.
    """
    run = load_run(run_dir, step)
    if not 0 <= seed_index < run.config.num_seeds:
        raise checkpoint.CheckpointError(f"seed_index {seed_index} out of range: the run has "
                                         f"{run.config.num_seeds} seed(s)")
    params, obs_stats = run.seed(seed_index)
    return jax.jit(make_policy(run.trainer, params, obs_stats, deterministic))
