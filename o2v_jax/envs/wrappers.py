"""Vectorised, auto-resetting environments with stable dtypes.

Brax's own wrappers have two habits we change:
- `reset` returns `done`, `truncation` and some metrics as strong float32 while `step` returns
  them weak-typed, so a jitted function fed the state traces twice. Every state leaving these
  wrappers has its weak types stripped.
- `AutoResetWrapper` always resets an env to the first state it ever sampled. Here the cached
  reset states can be replaced (`with_initial_states`); the trainer does it between chunks
  with a fresh reset, so episodes keep seeing new initial states at no per-step cost and no
  reset is compiled into the training chunk.
The pre-reset observation of each step is kept as `info['final_obs']` so time limits can be
bootstrapped from the true last state.
"""

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper
from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper


def strip_weak_types(tree):
    return jax.tree.map(lambda x: jax.lax.convert_element_type(x, jnp.result_type(x)) if hasattr(x, "dtype") else x, tree)


def _where_done(done: jax.Array, reset_value: jax.Array, value: jax.Array) -> jax.Array:
    done = jnp.reshape(done, done.shape + (1,) * (value.ndim - done.ndim))
    return jnp.where(done, reset_value, value)


class AutoResetWrapper(Wrapper):
    """Resets finished envs to a cached initial state; keeps the final observation."""

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        state.info["first_pipeline_state"] = state.pipeline_state
        state.info["first_obs"] = state.obs
        state.info["final_obs"] = state.obs
        return strip_weak_types(state)

    def step(self, state: State, action: jax.Array) -> State:
        steps = jnp.where(state.done > 0, jnp.zeros_like(state.info["steps"]), state.info["steps"])
        state.info.update(steps=steps)
        state = state.replace(done=jnp.zeros_like(state.done))
        state = self.env.step(state, action)
        done = state.done
        state.info["final_obs"] = state.obs
        pipeline_state = jax.tree.map(
            lambda first, cur: _where_done(done, first, cur), state.info["first_pipeline_state"], state.pipeline_state
        )
        obs = _where_done(done, state.info["first_obs"], state.obs)
        return strip_weak_types(state.replace(pipeline_state=pipeline_state, obs=obs))

    def with_initial_states(self, state: State, fresh: State) -> State:
        """Finished envs restart from `fresh` (a reset state) from now on; envs mid-episode
        are untouched."""
        info = dict(state.info)
        info["first_pipeline_state"] = fresh.pipeline_state
        info["first_obs"] = fresh.obs
        return strip_weak_types(state.replace(info=info))


def wrap_for_training(env: Env, num_envs: int, episode_length: int, action_repeat: int) -> AutoResetWrapper:
    """Time limit -> vmap over num_envs -> auto-reset (the outermost layer)."""
    env = EpisodeWrapper(env, episode_length, action_repeat)
    env = VmapWrapper(env, batch_size=num_envs)
    return AutoResetWrapper(env)
