from dataclasses import replace

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from absl.testing import parameterized

from o2v_jax.agents.base import Minibatch
from o2v_jax.agents.o2v import make_o2v_agent, option_value
from o2v_jax.config import HParams, TrainConfig

OBS, ACT, K, D, B = 6, 3, 4, 8, 5


def make(**kw):
    cfg = replace(TrainConfig(env="point_goals", num_options=K, embed_dim=D, hidden=(16, 16), ff_dim=12), **kw)
    agent = make_o2v_agent(cfg, OBS, ACT)
    return agent, agent.init(jax.random.PRNGKey(0))


def obs_batch(seed=1):
    return jax.random.normal(jax.random.PRNGKey(seed), (B, OBS))


class O2VTest(parameterized.TestCase):
    def test_embeddings_are_one_named_param(self):
        _, params = make()
        emb = params["params"]["option_embeddings"]
        chex.assert_shape(emb, (K, D))
        # orthogonal init: rows orthonormal
        np.testing.assert_allclose(emb @ emb.T, np.eye(K), atol=1e-5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_act_shapes_and_probabilities(self):
        agent, params = make()
        carry = agent.initial_carry(B)
        act = self.variant(lambda p, o, c, k: agent.act(p, o, c, k))
        action, ex = act(params, obs_batch(), carry, jax.random.PRNGKey(2))
        chex.assert_shape(action, (B, ACT))
        chex.assert_shape([ex["option"], ex["option_logp"], ex["action_logp"], ex["vbar"], ex["q_option"]], (B,))
        assert ex["option"].dtype == jnp.int32
        net = agent.network
        for first in (True, False):
            logits = net.apply(params, obs_batch(), jnp.arange(B) % K, jnp.full((B,), first), method=net.option_logits)
            chex.assert_shape(logits, (B, K))
            np.testing.assert_allclose(jax.nn.softmax(logits).sum(-1), 1.0, rtol=1e-6)

    def test_jit_and_eager_agree(self):
        agent, params = make()
        carry = agent.initial_carry(B)
        f = lambda p, o, c, k: agent.act(p, o, c, k)
        eager = f(params, obs_batch(), carry, jax.random.PRNGKey(3))
        jitted = jax.jit(f)(params, obs_batch(), carry, jax.random.PRNGKey(3))
        chex.assert_trees_all_close(eager, jitted, rtol=1e-5, atol=1e-5)

    def test_vbar_identity(self):
        agent, params = make()
        net = agent.network
        obs, prev = obs_batch(), jnp.array([0, 1, 2, 3, 0])
        first = jnp.zeros((B,), bool)
        logits = net.apply(params, obs, prev, first, method=net.option_logits)
        q = net.apply(params, obs, method=net.q_values)
        p = np.asarray(jax.nn.softmax(logits))
        loop = [sum(p[b, o] * float(q[b, o]) for o in range(K)) for b in range(B)]
        np.testing.assert_allclose(option_value(logits, q), loop, rtol=1e-5)
        # act's vbar is the same quantity for the carried o_{t-1}
        _, ex = agent.act(params, obs, agent.initial_carry(B)._replace(prev_option=prev, is_first=first), jax.random.PRNGKey(0))
        np.testing.assert_allclose(ex["vbar"], loop, rtol=1e-5)

    def test_option_policy_depends_on_previous_option(self):
        agent, params = make()
        net = agent.network
        obs = jnp.broadcast_to(obs_batch()[:1], (K, OBS))
        not_first = jnp.zeros((K,), bool)
        logits = net.apply(params, obs, jnp.arange(K), not_first, method=net.option_logits)
        probs = jax.nn.softmax(logits)
        # same state, different o_{t-1}: different distributions
        for i in range(1, K):
            assert float(jnp.abs(probs[0] - probs[i]).max()) > 1e-4
        # the first-step head ignores o_{t-1}
        first = net.apply(params, obs, jnp.arange(K), jnp.ones((K,), bool), method=net.option_logits)
        np.testing.assert_allclose(first, jnp.broadcast_to(first[:1], first.shape), rtol=1e-6)
        assert float(jnp.abs(first[0] - logits[0]).max()) > 1e-4

    def test_decoder_depends_on_option(self):
        agent, params = make()
        net = agent.network
        obs = jnp.broadcast_to(obs_batch()[:1], (K, OBS))
        mean, std = net.apply(params, obs, jnp.arange(K), method=net.action_dist)
        assert float(jnp.abs(mean[0] - mean[1]).max()) > 1e-5
        assert bool(jnp.all(std > 0))

    def _loss_grads(self, agent, params, group):
        obs = obs_batch()
        action, ex = agent.act(params, obs, agent.initial_carry(B), jax.random.PRNGKey(4))
        rng = np.random.default_rng(0)
        targets = {k: jnp.asarray(rng.normal(size=B), jnp.float32) for k in ("option_adv", "option_ret", "action_adv", "action_ret")}
        ex = dict(ex, is_first=jnp.zeros((B,), bool))
        batch = Minibatch(obs=obs, action=action, extras=ex, targets=targets)
        hp = HParams().as_arrays()
        return jax.grad(lambda p: agent.loss_terms(p, batch, hp, jax.random.PRNGKey(5))[0][group])(params)["params"]

    def test_detached_embeddings_learn_only_through_the_option_policy(self):
        agent, params = make(detach_embeddings=True)
        g = self._loss_grads(agent, params, "action")
        assert float(jnp.abs(g["option_embeddings"]).max()) == 0.0
        assert float(jnp.abs(g["decoder_0"]["kernel"]).max()) > 0.0
        g = self._loss_grads(agent, params, "option")
        assert float(jnp.abs(g["option_embeddings"]).max()) > 0.0
        agent, params = make(detach_embeddings=False)
        g = self._loss_grads(agent, params, "action")
        assert float(jnp.abs(g["option_embeddings"]).max()) > 0.0

    def test_ratio_is_one_at_the_behaviour_params(self):
        """Recomputing log-probs in the loss at the acting params gives KL 0 and no clipping."""
        agent, params = make()
        obs = obs_batch()
        action, ex = agent.act(params, obs, agent.initial_carry(B), jax.random.PRNGKey(6))
        targets = {k: jnp.ones((B,)) for k in ("option_adv", "option_ret", "action_adv", "action_ret")}
        _, m = agent.loss_terms(params, Minibatch(obs, action, ex, targets), HParams().as_arrays(), jax.random.PRNGKey(0))
        np.testing.assert_allclose([m["option_approx_kl"], m["action_approx_kl"]], 0.0, atol=1e-6)
        np.testing.assert_allclose([m["option_clip_frac"], m["action_clip_frac"]], 0.0)

    def test_rollout_metrics_duration(self):
        agent, _ = make()
        # one env, 6 steps: first step, then options 1,1,2,2,2 -> segments at t=0 and t=2
        option = jnp.array([[1], [1], [2], [2], [2], [2]])
        prev = jnp.array([[0], [1], [1], [2], [2], [2]])
        first = jnp.array([[True], [False], [False], [False], [False], [False]])
        m = agent.rollout_metrics({"option": option, "prev_option": prev, "is_first": first})
        np.testing.assert_allclose(m["option_duration"], 3.0)
        np.testing.assert_allclose([m[f"option_usage_{k}"] for k in range(K)], [0, 2 / 6, 4 / 6, 0], rtol=1e-6)


def test_option_attention_is_flax_attention_over_broadcast_embeddings():
    """The encoder's attention projects the K embeddings once; flax's MultiHeadDotProductAttention
    fed the embeddings broadcast to every row is the reference: same parameters from the same
    key, same output, same gradients (2 heads, so the head split is exercised)."""
    import flax.linen as nn

    from o2v_jax.agents.o2v import OptionAttention

    b, q, k, d, heads = 7, 2, 5, 12, 2
    query = jax.random.normal(jax.random.PRNGKey(0), (b, q, d))
    emb = jax.random.normal(jax.random.PRNGKey(1), (k, d))
    ours = OptionAttention(num_heads=heads, features=d)
    ref = nn.MultiHeadDotProductAttention(num_heads=heads, qkv_features=d, out_features=d)
    wide = lambda e: jnp.broadcast_to(e, (b, k, d))
    params = ours.init(jax.random.PRNGKey(2), query, emb)
    chex.assert_trees_all_equal(params, ref.init(jax.random.PRNGKey(2), query, wide(emb)))
    np.testing.assert_allclose(ours.apply(params, query, emb), ref.apply(params, query, wide(emb)), atol=1e-5)
    g_ours = jax.grad(lambda p, e: jnp.sum(jnp.sin(ours.apply(p, query, e))), argnums=(0, 1))(params, emb)
    g_ref = jax.grad(lambda p, e: jnp.sum(jnp.sin(ref.apply(p, query, wide(e)))), argnums=(0, 1))(params, emb)
    chex.assert_trees_all_close(g_ours, g_ref, atol=1e-5)
    # With dropout, one mask is shared by every row and head (flax's broadcast_dropout).
    drop = OptionAttention(num_heads=heads, features=d, dropout_rate=0.5)
    out = drop.apply(params, jnp.broadcast_to(query[:1], (b, q, d)), emb, deterministic=False,
                     rngs={"dropout": jax.random.PRNGKey(3)})
    np.testing.assert_allclose(out, jnp.broadcast_to(out[:1], out.shape), atol=1e-6)


def test_embedding_lookup_is_the_gather_with_its_gradient():
    """The one-hot lookup gives table[index] exactly and the gather's gradient (a scatter-add
    over repeated indices, written here as a Python loop)."""
    from o2v_jax.agents.o2v import embedding_lookup

    table = jax.random.normal(jax.random.PRNGKey(0), (K, D)) * 1e3 + 1e-3  # large values: any rounding would show
    index = jnp.array([2, 0, 2, 3, 2, 0, 1])
    np.testing.assert_array_equal(embedding_lookup(table, index), table[index])
    weights = jax.random.normal(jax.random.PRNGKey(1), (index.shape[0], D))
    grad = jax.grad(lambda t: jnp.sum(weights * embedding_lookup(t, index)))(table)
    expected = np.zeros((K, D), np.float32)
    for row, k in enumerate(np.asarray(index)):
        expected[k] += np.asarray(weights[row])
    np.testing.assert_allclose(grad, expected, rtol=1e-6)


def test_max_action_std_bounds_the_decoder_std_only_where_it_exceeds_the_bound():
    # The authors' ReLU decoder, where the cap matters: its features, and so the std, grow with
    # far-out observations.
    free, params = make(actor_activation="relu")
    capped, _ = make(actor_activation="relu", max_action_std=0.7)
    obs = jnp.concatenate([obs_batch(), 300.0 * obs_batch(2)])
    option = jnp.arange(obs.shape[0]) % K
    _, std_free = free.network.apply(params, obs, option, method=free.network.action_dist)
    _, std_capped = capped.network.apply(params, obs, option, method=capped.network.action_dist)
    assert float(std_free.max()) > 0.7  # the unbounded head does exceed it on these inputs
    np.testing.assert_allclose(std_capped, np.minimum(std_free, 0.7), rtol=1e-6)
    assert float(std_capped.min()) < 0.7  # and leaves the rest alone


def test_orthogonal_head_init_is_the_baselines_and_leaves_the_encoder_alone():
    """The default o2v_init="orthogonal": the decoder, critic and option heads get the baselines'
    init (orthonormal columns times sqrt 2 on hidden layers, 0.01 on the policy heads, 1 on Q_O),
    zero biases; every other parameter (encoder, embeddings) is the same as under "lecun_normal"
    (the init before session 21), bit for bit."""
    _, orth = make()
    _, lecun = make(o2v_init="lecun_normal")
    d, o = lecun["params"], orth["params"]
    gains = {"decoder_0": np.sqrt(2), "decoder_1": np.sqrt(2), "critic_0": np.sqrt(2), "critic_1": np.sqrt(2),
             "first_hidden": np.sqrt(2), "mean_head": 0.01, "std_head": 0.01, "option_head": 0.01,
             "first_head": 0.01, "q_head": 1.0}
    for name, gain in gains.items():
        w = np.asarray(o[name]["kernel"], np.float64)
        small = min(w.shape)
        gram = w.T @ w if w.shape[0] >= w.shape[1] else w @ w.T
        np.testing.assert_allclose(gram, gain**2 * np.eye(small), atol=1e-5 * max(1.0, gain**2), err_msg=name)
        assert not np.allclose(w, d[name]["kernel"]), name
        np.testing.assert_array_equal(o[name]["bias"], 0.0)
    for name in set(d) - set(gains):
        chex.assert_trees_all_equal(o[name], d[name])
    # LeCun normal's decoder kernels are not orthogonal.
    w = np.asarray(d["decoder_1"]["kernel"], np.float64)
    assert np.abs(w.T @ w - np.diag(np.diag(w.T @ w))).max() > 1e-2


def test_unknown_o2v_init_is_refused_before_any_compile():
    from o2v_jax.config import ConfigError, validate

    with pytest.raises(ConfigError, match="o2v_init"):
        validate(TrainConfig(env="point_goals", o2v_init="xavier"))


def test_a_config_saved_before_o2v_init_existed_loads_as_the_lecun_network_it_trained():
    """config.json of a run from before the field (sessions 1-19) has no o2v_init; reloading it
    must rebuild that run's LeCun-normal network, not the orthogonal default of session 21 on."""
    from o2v_jax.config import from_dict, to_dict

    saved = to_dict(TrainConfig(env="point_goals"))
    assert saved["o2v_init"] == "orthogonal"
    assert from_dict(saved).o2v_init == "orthogonal"  # a new run's config round-trips
    del saved["o2v_init"]
    assert from_dict(saved).o2v_init == "lecun_normal"
