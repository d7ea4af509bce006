import math

import jax.numpy as jnp
import numpy as np

from o2v_jax import losses


def test_gaussian_log_prob_and_entropy_by_hand():
    x = jnp.array([[0.5, -1.0]])
    mean = jnp.array([[0.0, 0.0]])
    std = jnp.array([[1.0, 2.0]])
    expected = sum(-0.5 * (xi / si) ** 2 - math.log(si) - 0.5 * math.log(2 * math.pi) for xi, si in ((0.5, 1.0), (-1.0, 2.0)))
    np.testing.assert_allclose(losses.gaussian_log_prob(x, mean, std), [expected], rtol=1e-6)
    ent = sum(0.5 * math.log(2 * math.pi * math.e * s * s) for s in (1.0, 2.0))
    np.testing.assert_allclose(losses.gaussian_entropy(std), [ent], rtol=1e-6)


def test_ppo_clip_objective_by_hand():
    logp_old = jnp.zeros(3)
    logp_new = jnp.log(jnp.array([1.5, 0.5, 1.1]))
    adv = jnp.array([1.0, 1.0, -2.0])
    loss, stats = losses.ppo_clip_objective(logp_new, logp_old, adv, 0.2)
    # min(r*A, clip(r)*A): 1.2*1, 0.5*1, min(1.1*-2, 1.1*-2)
    np.testing.assert_allclose(loss, -np.mean([1.2, 0.5, -2.2]), rtol=1e-6)
    np.testing.assert_allclose(stats["clip_frac"], 2 / 3, rtol=1e-6)
    r = np.array([1.5, 0.5, 1.1])
    np.testing.assert_allclose(stats["approx_kl"], np.mean(r - 1 - np.log(r)), rtol=1e-5)


def test_categorical_helpers():
    logits = jnp.log(jnp.array([[0.2, 0.3, 0.5]]))
    np.testing.assert_allclose(losses.categorical_log_prob(logits, jnp.array([2])), [math.log(0.5)], rtol=1e-6)
    np.testing.assert_allclose(losses.categorical_entropy(logits), [-sum(p * math.log(p) for p in (0.2, 0.3, 0.5))], rtol=1e-6)


def test_select_matches_indexing_and_its_gradient_without_a_scatter():
    import jax

    rng = np.random.default_rng(0)
    values = jnp.asarray(rng.normal(size=(5, 4, 3)), jnp.float32)  # [B, K, A]
    index = jnp.array([0, 3, 1, 3, 2])
    rows = np.arange(5)
    np.testing.assert_array_equal(losses.select(values, index, axis=1), np.asarray(values)[rows, np.asarray(index)])
    np.testing.assert_array_equal(losses.select(values[:, :, 0], index), np.asarray(values)[rows, np.asarray(index), 0])
    # Gradient: 1 at the chosen entry of each row, 0 elsewhere, as indexing's.
    grad = jax.grad(lambda v: losses.select(v, index, axis=1).sum())(values)
    expected = np.zeros(values.shape, np.float32)
    expected[rows, np.asarray(index)] = 1.0
    np.testing.assert_array_equal(grad, expected)
    hlo = jax.jit(jax.grad(lambda v: losses.select(v, index, axis=1).sum())).lower(values).as_text()
    assert "scatter" not in hlo
