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


def test_running_stats_and_unclipped_normalize_match_brax_running_statistics():
    """Against Brax's own normaliser (what Brax PPO trains with): the same batches give the
    same mean, std and normalised observations once unclipped (Brax clips none)."""
    from brax.training.acme import running_statistics, specs

    rng = np.random.default_rng(1)
    ours = normalizer.RunningStats.create(3)
    theirs = running_statistics.init_state(specs.Array((3,), np.dtype("float32")))
    probe = jnp.asarray(rng.normal(size=(4, 3)) * 5.0, jnp.float32)
    np.testing.assert_allclose(normalizer.normalize(ours, probe, clip=0.0),
                               running_statistics.normalize(probe, theirs), rtol=1e-5)  # before any data
    for n, scale in ((64, 1.0), (128, 30.0), (16, 0.01)):
        batch = jnp.asarray(rng.normal(loc=[2.0, -1.0, 0.5], scale=scale, size=(n, 3)), jnp.float32)
        ours, theirs = normalizer.update(ours, batch), running_statistics.update(theirs, batch)
        np.testing.assert_allclose(ours.mean, theirs.mean, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(ours.std, theirs.std, rtol=1e-5)
        np.testing.assert_allclose(normalizer.normalize(ours, probe, clip=0.0),
                                   running_statistics.normalize(probe, theirs), rtol=1e-4, atol=1e-5)
