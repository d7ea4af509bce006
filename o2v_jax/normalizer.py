"""Running mean / variance of observations (parallel Welford), updated inside the jitted loop."""

import flax.struct
import jax
import jax.numpy as jnp


class RunningStats(flax.struct.PyTreeNode):
    count: jax.Array  # [] float32, samples seen
    mean: jax.Array  # [obs]
    m2: jax.Array  # [obs] sum of squared deviations

    @classmethod
    def create(cls, size: int) -> "RunningStats":
        return cls(
            count=jnp.zeros((), jnp.float32),
            mean=jnp.zeros((size,), jnp.float32),
            m2=jnp.zeros((size,), jnp.float32),
        )

    @property
    def std(self) -> jax.Array:
        return jnp.sqrt(self.m2 / jnp.maximum(self.count, 1.0))


def update(stats: RunningStats, batch: jax.Array) -> RunningStats:
    """Chan et al.'s pairwise merge of the batch's moments into the running ones."""
    batch = batch.reshape(-1, stats.mean.shape[-1]).astype(jnp.float32)
    n = jnp.asarray(batch.shape[0], jnp.float32)
    batch_mean = batch.mean(axis=0)
    batch_m2 = jnp.sum(jnp.square(batch - batch_mean), axis=0)
    total = stats.count + n
    delta = batch_mean - stats.mean
    mean = stats.mean + delta * (n / total)
    m2 = stats.m2 + batch_m2 + jnp.square(delta) * stats.count * n / total
    return RunningStats(count=total, mean=mean, m2=m2)


def normalize(stats: RunningStats, obs: jax.Array, clip: float = 10.0, eps: float = 1e-6) -> jax.Array:
    """(obs - mean) / std, clipped to +-clip (clip 0: unclipped)."""
    # Before any data the count is 0: pass observations through unchanged rather than divide by 0.
    std = jnp.where(stats.count > 0, stats.std, 1.0)
    normalized = (obs - stats.mean) / (std + eps)
    return jnp.clip(normalized, -clip, clip) if clip > 0 else normalized
