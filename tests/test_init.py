"""Orthogonal initialisation without LAPACK (see o2v_jax/agents/init.py for why)."""

import jax
import numpy as np
import pytest

from o2v_jax.agents.init import orthogonal
from o2v_jax.config import TrainConfig
from o2v_jax.engine import make_train


@pytest.mark.parametrize("shape", [(4, 40), (40, 4), (64, 64), (27, 256), (3, 5, 7)])
def test_matches_jax_orthogonal_initializer(shape):
    key = jax.random.PRNGKey(7)
    ours = orthogonal(1.3)(key, shape)
    np.testing.assert_allclose(ours, jax.nn.initializers.orthogonal(1.3)(key, shape), atol=2e-6)
    flat = np.asarray(ours).reshape(-1, shape[-1]) / 1.3
    gram = flat.T @ flat if flat.shape[0] >= flat.shape[1] else flat @ flat.T
    np.testing.assert_allclose(gram, np.eye(len(gram)), atol=1e-5)


@pytest.mark.parametrize("algo", ["o2v", "ppo", "dac", "ppoc", "ahp"])
def test_no_lapack_call_in_any_seed_vmapped_init(algo):
    """A batched LAPACK QR in the init can deadlock XLA:CPU's pool; none may be left."""
    trainer = make_train(TrainConfig(env="point_goals", algo=algo, num_envs=4, unroll_length=4, num_minibatches=2))
    hlo = jax.jit(jax.vmap(trainer.init)).lower(jax.random.split(jax.random.PRNGKey(0), 3)).as_text()
    assert "lapack" not in hlo.lower() and "geqrf" not in hlo.lower()
    assert "while" in hlo  # the Gram-Schmidt loop is there instead
