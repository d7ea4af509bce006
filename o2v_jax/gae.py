"""Generalised advantage estimation, written as lambda-returns so that the bootstrap value of
step t may differ from the value of step t+1 (the case at episode ends, time limits, and for
the two augmented MDPs of Option2Vec)."""

from typing import NamedTuple

import jax
import jax.numpy as jnp


ADVANTAGES = ("gae", "brax")


class AdvantageEstimate(NamedTuple):
    advantages: jax.Array  # [T, B]
    returns: jax.Array  # [T, B] lambda-returns, the value targets


def gae(
    rewards: jax.Array,  # [T, B]
    values: jax.Array,  # [T, B] V(x_t) of the state the action was taken in
    bootstrap_values: jax.Array,  # [T, B] V(x'_t) of the true next state (pre-reset)
    terminations: jax.Array,  # [T, B] 1 where x'_t is terminal (no bootstrap)
    episode_ends: jax.Array,  # [T, B] 1 where x_{t+1} starts a new episode (terminated or truncated)
    discount: float | jax.Array,
    gae_lambda: float | jax.Array,
    advantage: str = "gae",
    truncations: jax.Array | None = None,  # [T, B] 1 where step t hit the time limit; None: keep those steps
) -> AdvantageEstimate:
    """lambda-return G_t = r_t + g_t [(1 - l_t) V'_t + l_t G_{t+1}], advantage G_t - V_t.

    g_t = discount * (1 - termination_t); l_t = lambda * (1 - episode_end_t), so the recursion
    never crosses an episode boundary and a time limit still bootstraps from V'_t. When
    V'_t == V_{t+1} inside episodes this is exactly the usual GAE recursion
    A_t = delta_t + discount * lambda * A_{t+1}.

    advantage="brax": Brax PPO's policy advantage r_t + g_t [(1 - c_t) V'_t + c_t G_{t+1}] - V_t
    with c_t = 1 - episode_end_t, i.e. delta_t + discount * A_{t+1} inside an episode: lambda
    is 1 for the first step of the recursion. The value targets stay G_t.

    truncations (Brax PPO's compute_gae truncation mask): a time-limit step t trains nothing:
    its advantage is 0 and its target its own value, and step t-1 bootstraps from V(x_t)
    instead of continuing into step t.
    """
    if advantage not in ADVANTAGES:
        raise ValueError(f"unknown advantage {advantage!r}; valid: {', '.join(ADVANTAGES)}")
    dtype = rewards.dtype
    if truncations is not None:
        dropped = truncations.astype(dtype)
        before_dropped = jnp.concatenate([dropped[1:], jnp.zeros_like(dropped[:1])], axis=0)
        episode_ends = jnp.maximum(episode_ends.astype(dtype), before_dropped)
    discounts = discount * (1.0 - terminations.astype(dtype))
    lambdas = gae_lambda * (1.0 - episode_ends.astype(dtype))

    def backward(next_return, xs):
        reward, disc, lam, boot, cont = xs
        ret = reward + disc * ((1.0 - lam) * boot + lam * next_return)
        if cont is None:
            return ret, (ret, ())
        return ret, (ret, reward + disc * ((1.0 - cont) * boot + cont * next_return))

    # The last step has no G_{T}: lambdas[-1] is forced to 0 so the initial carry is unused.
    lambdas = lambdas.at[-1].set(0.0)
    # Only Brax's advantage reads where the recursion continues (the default program is unchanged).
    continues = (1.0 - episode_ends.astype(dtype)).at[-1].set(0.0) if advantage == "brax" else None
    _, (returns, one_step) = jax.lax.scan(
        backward,
        jnp.zeros_like(rewards[0]),
        (rewards, discounts, lambdas, bootstrap_values, continues),
        reverse=True,
    )
    returns = jax.lax.stop_gradient(returns)
    base = returns if advantage == "gae" else jax.lax.stop_gradient(one_step)
    advantages = base - values
    if truncations is not None:
        returns = jnp.where(dropped > 0, jax.lax.stop_gradient(values), returns)
        advantages = jnp.where(dropped > 0, 0.0, advantages)
    return AdvantageEstimate(advantages=advantages, returns=returns)


def normalize(x: jax.Array, eps: float = 1e-8) -> jax.Array:
    return (x - x.mean()) / (x.std() + eps)
