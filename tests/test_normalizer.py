import jax.numpy as jnp
import numpy as np

from o2v_jax import normalizer


def test_running_stats_match_numpy_over_batches():
    rng = np.random.default_rng(0)
    batches = [rng.normal(loc=3.0, scale=s, size=(n, 5)) for n, s in ((7, 1.0), (31, 4.0), (2, 0.1))]
    stats = normalizer.RunningStats.create(5)
    for b in batches:
        stats = normalizer.update(stats, jnp.asarray(b, jnp.float32))
    allx = np.concatenate(batches)
    np.testing.assert_allclose(stats.count, len(allx))
    np.testing.assert_allclose(stats.mean, allx.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats.std, allx.std(0), rtol=1e-4)


def test_normalize_identity_before_data_and_clips():
    stats = normalizer.RunningStats.create(2)
    x = jnp.array([[0.5, -2.0]])
    np.testing.assert_allclose(normalizer.normalize(stats, x), x, rtol=1e-5)
    stats = normalizer.update(stats, jnp.array([[0.0, 0.0], [2.0, 2.0]]))  # mean 1, std 1
    np.testing.assert_allclose(normalizer.normalize(stats, jnp.array([[3.0, 100.0]])), [[2.0, 10.0]], rtol=1e-4)


def test_normalize_without_clip_and_the_engine_passes_config_obs_clip():
    from dataclasses import replace

    from o2v_jax.config import TrainConfig
    from o2v_jax.engine import make_train

    stats = normalizer.update(normalizer.RunningStats.create(2), jnp.array([[0.0, 0.0], [2.0, 2.0]]))  # mean 1, std 1
    x = jnp.array([[3.0, 100.0]])
    np.testing.assert_allclose(normalizer.normalize(stats, x, clip=0.0), [[2.0, 99.0]], rtol=1e-4)
    np.testing.assert_allclose(normalizer.normalize(stats, x, clip=5.0), [[2.0, 5.0]], rtol=1e-4)
    base = TrainConfig(env="point_goals", num_envs=4, unroll_length=4, num_minibatches=1, total_steps=16)
    np.testing.assert_allclose(make_train(base).normalize(stats, x), [[2.0, 10.0]], rtol=1e-4)  # default 10
    np.testing.assert_allclose(make_train(replace(base, obs_clip=0.0)).normalize(stats, x), [[2.0, 99.0]], rtol=1e-4)
