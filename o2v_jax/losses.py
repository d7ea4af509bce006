"""Pure loss pieces shared by the agents: PPO's clipped surrogate, Gaussian log-likelihood."""

import math

import jax
import jax.numpy as jnp


def ppo_clip_objective(
    logp_new: jax.Array,  # [N]
    logp_old: jax.Array,  # [N]
    advantages: jax.Array,  # [N]
    clip_eps: float | jax.Array,
    mask: jax.Array | None = None,  # [N] 1 where the sample counts (e.g. a decision was taken)
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Negated clipped surrogate (a loss to minimise) and its diagnostics."""
    log_ratio = logp_new - logp_old
    ratio = jnp.exp(log_ratio)
    unclipped = ratio * advantages
    clipped = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantages
    if mask is None:
        mean = jnp.mean
    else:
        mask = mask.astype(logp_new.dtype)
        mean = lambda x: jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)
    loss = -mean(jnp.minimum(unclipped, clipped))
    # (ratio - 1) - log ratio: the low-variance, non-negative KL estimator (Schulman's k3).
    approx_kl = mean((ratio - 1.0) - log_ratio)
    clip_frac = mean((jnp.abs(ratio - 1.0) > clip_eps).astype(jnp.float32))
    return loss, {"approx_kl": approx_kl, "clip_frac": clip_frac}


def gaussian_log_prob(x: jax.Array, mean: jax.Array, std: jax.Array) -> jax.Array:
    """Diagonal Gaussian log-density summed over the last axis."""
    z = (x - mean) / std
    return jnp.sum(-0.5 * jnp.square(z) - jnp.log(std) - 0.5 * math.log(2 * math.pi), axis=-1)


def gaussian_entropy(std: jax.Array) -> jax.Array:
    return jnp.sum(jnp.log(std) + 0.5 * (1.0 + math.log(2 * math.pi)), axis=-1)


def select(values: jax.Array, index: jax.Array, axis: int = -1) -> jax.Array:
    """values[..., index, ...] along `axis` (values [..., K, ...], index [...]) as a one-hot
    product summed over K.

    The same values as take_along_axis for finite inputs, but its gradient is an elementwise
    product that fuses into its neighbours, where take_along_axis's is a scatter-add: a kernel of
    its own per use on a GPU (four of them per O2V minibatch step).
    """
    axis = axis % values.ndim
    one_hot = jax.nn.one_hot(index, values.shape[axis], dtype=values.dtype)
    one_hot = one_hot.reshape(one_hot.shape + (1,) * (values.ndim - axis - 1))
    return jnp.sum(values * one_hot, axis=axis)


def categorical_log_prob(logits: jax.Array, index: jax.Array) -> jax.Array:
    return select(jax.nn.log_softmax(logits, axis=-1), index)


def categorical_entropy(logits: jax.Array) -> jax.Array:
    logp = jax.nn.log_softmax(logits, axis=-1)
    return -jnp.sum(jnp.exp(logp) * logp, axis=-1)
