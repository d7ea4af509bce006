"""recompute_advantages: GAE targets recomputed at the current parameters in every minibatch
step, over whole segments (Brax PPO's way), checked against Brax's own compute_gae and a
plain loop."""

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from o2v_jax.config import ConfigError, TrainConfig, validate
from o2v_jax.engine import Segments, make_train, to_segments
from o2v_jax.presets import preset

PPO = TrainConfig(env="point_goals", algo="ppo", num_envs=4, unroll_length=8, num_minibatches=2, num_epochs=2,
                  episode_length=50, total_steps=4 * 8 * 2, hidden=(16, 16), critic_hidden=(16, 16),
                  gae_horizon=4, recompute_advantages=True)


def test_to_segments_keeps_each_envs_consecutive_steps():
    t, b, h = 6, 2, 3
    x = jnp.arange(t * b).reshape(t, b)  # x[t, b] = 2 t + b
    seg = np.asarray(to_segments(x, h))
    # Rows: (steps 0-2 of env 0), (steps 0-2 of env 1), (steps 3-5 of env 0), (steps 3-5 of env 1).
    np.testing.assert_array_equal(seg, [[0, 2, 4], [1, 3, 5], [6, 8, 10], [7, 9, 11]])
    assert to_segments(jnp.zeros((t, b, 5)), h).shape == (4, 3, 5)


def test_recompute_needs_an_agent_with_values_and_whole_segments_per_minibatch():
    validate(PPO)
    validate(replace(PPO, algo="o2v", num_options=2))
    with pytest.raises(ConfigError, match="algo 'dac' cannot recompute"):
        validate(replace(PPO, algo="dac"))
    with pytest.raises(ConfigError, match="needs gae_horizon > 0"):
        validate(replace(PPO, gae_horizon=0))
    with pytest.raises(ConfigError, match="8 segments of gae_horizon 4 steps are not divisible by num_minibatches = 16"):
        validate(replace(PPO, num_minibatches=16))


@pytest.fixture(scope="module")
def ppo_segments():
    """A PPO trainer with recompute_advantages, its initial state and its first rollout as segments."""
    trainer = make_train(PPO)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    _, traj, _ = jax.jit(trainer.rollout)(state, jax.random.PRNGKey(1))
    batch = jax.jit(trainer.make_batch)(state, traj)
    return trainer, state, batch


def test_recomputed_targets_are_brax_compute_gae_at_the_given_params(ppo_segments):
    """No episode ends in the first 8 of 50 steps, so next_obs[t] is obs[t+1] inside a segment
    and our lambda-returns must be Brax's `vs` on each segment, at whichever params are given."""
    from brax.training.agents.ppo.losses import compute_gae

    trainer, state, batch = ppo_segments
    assert isinstance(batch, Segments) and batch.obs.shape == (8, 4, 4)
    assert float(jnp.max(batch.episode_end)) == 0.0
    hp = state.hparams
    other = jax.tree.map(lambda p: p + 0.3 * jax.random.normal(jax.random.PRNGKey(5), p.shape), state.params)
    recompute = jax.jit(trainer.as_minibatch)
    for params in (state.params, other):
        mb = recompute(params, batch, hp)
        value = lambda o: trainer.agent.network.apply(params, o)[1]
        values = value(batch.obs).T  # [h, S], time-major as Brax's unrolls
        vs, _ = compute_gae(truncation=jnp.zeros((4, 8)), termination=batch.termination.T,
                            rewards=batch.reward.T, values=values,
                            bootstrap_value=value(batch.next_obs[:, -1]), lambda_=float(hp.gae_lambda),
                            discount=float(hp.discount))
        np.testing.assert_allclose(mb.targets["action_ret"].reshape(8, 4), vs.T, rtol=1e-5, atol=1e-5)
        adv = (vs - values).T.reshape(-1)
        np.testing.assert_allclose(mb.targets["action_adv"], (adv - adv.mean()) / (adv.std() + 1e-8),
                                   rtol=1e-4, atol=1e-4)
    moved = recompute(other, batch, hp).targets["action_ret"] - recompute(state.params, batch, hp).targets["action_ret"]
    assert float(jnp.abs(moved).max()) > 1e-3


def test_recomputed_brax_advantages_are_brax_compute_gae_advantages(ppo_segments):
    """With advantage='brax' each minibatch's policy advantages are compute_gae's own (its
    r_t + gamma vs_{t+1} - V_t), standardised over the minibatch; the value targets are unchanged."""
    from brax.training.agents.ppo.losses import compute_gae

    gae_trainer, state, batch = ppo_segments
    trainer = make_train(replace(PPO, advantage="brax"))
    hp = state.hparams
    mb = jax.jit(trainer.as_minibatch)(state.params, batch, hp)
    value = lambda o: trainer.agent.network.apply(state.params, o)[1]
    values = value(batch.obs).T
    vs, adv = compute_gae(truncation=jnp.zeros((4, 8)), termination=batch.termination.T, rewards=batch.reward.T,
                          values=values, bootstrap_value=value(batch.next_obs[:, -1]),
                          lambda_=float(hp.gae_lambda), discount=float(hp.discount))
    adv = adv.T.reshape(-1)
    np.testing.assert_allclose(mb.targets["action_adv"], (adv - adv.mean()) / (adv.std() + 1e-8), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(mb.targets["action_ret"], vs.T.reshape(-1), rtol=1e-5, atol=1e-5)
    gae_adv = gae_trainer.as_minibatch(state.params, batch, hp).targets["action_adv"]
    assert float(jnp.abs(mb.targets["action_adv"] - gae_adv).max()) > 1e-2


def test_recomputed_targets_cut_at_episode_ends_like_a_plain_loop(ppo_segments):
    """Hand-made segments with a truncation (bootstraps from the true final observation) and a
    termination (no bootstrap) inside them, against a plain Python loop over steps."""
    trainer, state, batch = ppo_segments
    rng = np.random.default_rng(0)
    m, h = batch.reward.shape
    seg = batch._replace(next_obs=jnp.asarray(rng.normal(size=batch.next_obs.shape), jnp.float32),
                         reward=jnp.asarray(rng.normal(size=(m, h)), jnp.float32),
                         episode_end=batch.episode_end.at[0, 1].set(1.0).at[3, 2].set(1.0),
                         termination=batch.termination.at[3, 2].set(1.0))
    hp = state.hparams
    gamma, lam = float(hp.discount), float(hp.gae_lambda)
    mb = trainer.as_minibatch(state.params, seg, hp)
    value = lambda o: np.asarray(trainer.agent.network.apply(state.params, o)[1])
    v, boot = value(seg.obs), value(seg.next_obs)
    r, end, term = (np.asarray(x) for x in (seg.reward, seg.episode_end, seg.termination))
    returns = np.zeros((m, h))
    for i in range(m):
        later = 0.0
        for t in reversed(range(h)):
            cut = t == h - 1 or end[i, t]
            nxt = boot[i, t] if cut else (1 - lam) * boot[i, t] + lam * later
            returns[i, t] = r[i, t] + gamma * (1 - term[i, t]) * nxt
            later = returns[i, t]
    np.testing.assert_allclose(mb.targets["action_ret"], returns.reshape(-1), rtol=1e-5, atol=1e-5)
    assert returns[3, 2] == pytest.approx(r[3, 2])  # terminal: the reward alone


def test_ppo_with_recomputed_advantages_solves_point_goals():
    """The point_goals preset (as the other baselines' learning test) with Brax's update: the
    first chunk's mean (which already learns) under 5, the last three's over 8 of the ~10 an
    optimal shuttle earns."""
    config = replace(preset("point_goals", accelerator=False), algo="ppo", gae_horizon=4, recompute_advantages=True)
    _, metrics = jax.jit(make_train(config).train)(jax.random.PRNGKey(0))
    returns = np.asarray(metrics["episode_return"])
    assert returns[0] < 5.0 and returns[-3:].mean() > 8.0, returns


def test_o2v_recomputes_its_option_values():
    """O2V's value_extras are what `act` recorded when evaluated at the acting parameters."""
    config = replace(PPO, algo="o2v", num_options=3, embed_dim=8, ff_dim=8, first_option_hidden=8)
    trainer = make_train(config)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    _, traj, _ = jax.jit(trainer.rollout)(state, jax.random.PRNGKey(1))
    obs = trainer.normalize(state.obs_stats, traj.obs).reshape(-1, traj.obs.shape[-1])
    extras = jax.tree.map(lambda x: x.reshape(-1), traj.extras)
    again = trainer.agent.value_extras(state.params, obs, extras)
    for name in ("vbar", "q_option"):
        np.testing.assert_allclose(again[name], extras[name], rtol=1e-5, atol=1e-6)
    state, metrics = jax.jit(trainer.train_chunk)(state)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(state.params))


def _ours_and_brax_ppo_loss(episode_length=50, **changes):
    """Our `--preset brax` PPO loss on one rollout's segments and Brax's own `compute_ppo_loss`
    on Brax's own networks holding our weights (both as value_and_grad), the acting and moved
    parameters (moved so that clipping is active), and the segments."""
    import flax.linen as nn
    from brax.training import types
    from brax.training.agents.ppo import losses as brax_losses
    from brax.training.agents.ppo import networks as brax_networks

    config = replace(PPO, hidden=(16, 16), critic_hidden=(16, 16), actor_activation="swish",
                     critic_activation="swish", squash_actions=True, state_dependent_std=True,
                     kernel_init="lecun_uniform", advantage="brax", episode_length=episode_length, **changes)
    config = replace(config, hparams=replace(config.hparams, action_entropy_coef=0.0, clip_eps=0.3,
                                             reward_scaling=1.0, value_coef=0.5))
    trainer = make_train(config)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    _, traj, _ = jax.jit(trainer.rollout)(state, jax.random.PRNGKey(1))
    batch = jax.jit(trainer.make_batch)(state, traj)  # [S=8 segments, h=4 steps]; statistics at count 0: identity
    hp = state.hparams
    moved = jax.tree.map(lambda p: p + 0.15 * jax.random.normal(jax.random.PRNGKey(7), p.shape), state.params)

    brax_net = brax_networks.make_ppo_networks(
        4, 2, preprocess_observations_fn=types.identity_observation_preprocessor, policy_hidden_layer_sizes=(16, 16),
        value_hidden_layer_sizes=(16, 16), activation=nn.swish)

    def to_brax(params):
        ours = params["params"]
        mlp = lambda m: {"params": {"hidden_0": m["hidden_0"], "hidden_1": m["hidden_1"], "hidden_2": m["out"]}}
        return brax_losses.PPONetworkParams(policy=mlp(ours["policy"]), value=mlp(ours["value"]))

    acting_logits = trainer.agent.network.apply(state.params, batch.obs)[0]
    # Brax reads next_observation only at each unroll's last step, which is no episode end here.
    assert float(jnp.max(batch.episode_end[:, -1])) == 0.0
    data = types.Transition(
        observation=batch.obs, action=jnp.tanh(batch.extras["raw_action"]), reward=batch.reward,
        discount=1.0 - batch.termination, next_observation=batch.next_obs,
        extras={"state_extras": {"truncation": batch.episode_end * (1.0 - batch.termination)},
                "policy_extras": {"raw_action": batch.extras["raw_action"], "log_prob": batch.extras["action_logp"],
                                  "distribution_params": acting_logits}})

    def brax_loss(params):
        return brax_losses.compute_ppo_loss(
            to_brax(params), None, data, jax.random.PRNGKey(2), brax_net, entropy_cost=0.0,
            discounting=float(hp.discount), reward_scaling=1.0, gae_lambda=float(hp.gae_lambda),
            clipping_epsilon=0.3, normalize_advantage=True)[0]

    def our_loss(params):
        terms, _ = trainer.agent.loss_terms(params, trainer.as_minibatch(params, batch, hp), hp, jax.random.PRNGKey(2))
        return terms["ppo"]

    ratio = jnp.exp(trainer.agent.head.log_prob(trainer.agent.network.apply(moved, batch.obs)[0],
                                                  batch.extras["raw_action"]) - batch.extras["action_logp"])
    assert float(jnp.mean(jnp.abs(ratio - 1.0) > 0.3)) > 0.05  # clipping is exercised
    ours_fn, brax_fn = jax.jit(jax.value_and_grad(our_loss)), jax.jit(jax.value_and_grad(brax_loss))
    return ours_fn, brax_fn, (state.params, moved), batch


def _assert_same_loss_and_gradients(ours_fn, brax_fn, params):
    (our_value, ours), (brax_value, theirs) = ours_fn(params), brax_fn(params)
    np.testing.assert_allclose(our_value, brax_value, rtol=1e-5, atol=1e-6)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6), ours, theirs)


def test_brax_preset_ppo_loss_and_gradients_are_brax_compute_ppo_loss():
    """The whole update loss of `--preset brax` (networks, tanh-normal log-probs, clipped ratio,
    Brax's advantage standardised per minibatch, value loss against the lambda-returns)
    against Brax's own `compute_ppo_loss`, at the acting parameters and at moved ones where
    5%+ of the ratios are clipped. Entropy is off in both: each draws its own sample for its
    one-sample estimate."""
    ours_fn, brax_fn, params, batch = _ours_and_brax_ppo_loss()
    assert float(jnp.max(batch.episode_end)) == 0.0
    for p in params:
        _assert_same_loss_and_gradients(ours_fn, brax_fn, p)


def test_dropped_time_limits_make_the_loss_brax_compute_ppo_loss_with_truncations():
    """Episodes of 6 steps put a time limit at step 5 of every env's 8 (inside the second
    4-step segment): with drop_truncated the loss and its gradients are Brax's with its
    truncation mask; without, the time-limit steps train and the gradients differ."""
    ours_fn, brax_fn, params, batch = _ours_and_brax_ppo_loss(episode_length=6, drop_truncated=True)
    truncated = np.asarray(batch.episode_end * (1.0 - batch.termination))
    assert truncated.sum() >= 4 and truncated[:, 1].sum() > 0  # time limits, at step 5 = segment step 1
    for p in params:
        _assert_same_loss_and_gradients(ours_fn, brax_fn, p)
    kept_fn, _, _, _ = _ours_and_brax_ppo_loss(episode_length=6)
    (_, kept), (_, theirs) = kept_fn(params[1]), brax_fn(params[1])
    gap = max(float(jnp.abs(a - b).max()) for a, b in zip(jax.tree.leaves(kept), jax.tree.leaves(theirs)))
    assert gap > 1e-3, gap


def _targets_both_ways(config, monkeypatch, edit=lambda b: b):
    """as_minibatch's targets at moved params, with the next-value bootstraps and with the
    value net on every next observation (the general path, forced), on one rollout's segments."""
    from o2v_jax.engine import Trainer

    trainer = make_train(config)
    state = trainer.init(jax.random.PRNGKey(0))
    _, traj, _ = trainer.rollout(state, jax.random.PRNGKey(1))
    params = jax.tree.map(lambda p: p + 0.2 * jax.random.normal(jax.random.PRNGKey(3), p.shape), state.params)
    fast_batch = edit(trainer.make_batch(state, traj))
    fast = trainer.as_minibatch(params, fast_batch, state.hparams).targets
    monkeypatch.setattr(Trainer, "bootstraps_from_next_values", property(lambda self: False))
    full_batch = edit(trainer.make_batch(state, traj))
    full = trainer.as_minibatch(params, full_batch, state.hparams).targets
    return fast_batch, full_batch, fast, full


@pytest.mark.parametrize("changes", [dict(drop_truncated=True), dict(bootstrap_truncation=False)],
                         ids=["dropped", "terminal"])
def test_next_value_bootstraps_give_the_same_targets_where_no_end_bootstraps(changes, monkeypatch):
    """With time limits dropped or terminal, bootstrapping step t from the recomputed V(x_{t+1})
    and running the value net on each segment's last next observation only gives the targets of
    the value net on every next observation: 6-step episodes put a time limit inside a segment,
    and a termination set by hand at another step."""
    config = replace(PPO, episode_length=6, advantage="brax", **changes)
    assert make_train(config).bootstraps_from_next_values
    terminate = lambda b: b._replace(termination=b.termination.at[2, 0].set(1.0),
                                     episode_end=b.episode_end.at[2, 0].set(1.0))
    fast_batch, full_batch, fast, full = _targets_both_ways(config, monkeypatch, terminate)
    assert fast_batch.next_obs.shape == (8, 1, 4) and full_batch.next_obs.shape == (8, 4, 4)
    ends = np.asarray(full_batch.episode_end)
    assert ends[:, 1].sum() >= 4 and ends[:, :-1].sum() > ends[:, 1].sum()  # time limits and a termination inside
    for k in ("action_adv", "action_ret"):
        np.testing.assert_allclose(fast[k], full[k], rtol=1e-5, atol=1e-5)


def test_time_limits_that_bootstrap_keep_the_value_net_on_every_next_observation(monkeypatch):
    """A bootstrapped time limit reads V(final observation), which the next step's value (of
    the reset state) is not, so the shortcut is off there and would change the targets."""
    config = replace(PPO, episode_length=6)
    assert not make_train(config).bootstraps_from_next_values
    o2v = replace(config, algo="o2v", num_options=2, bootstrap_truncation=False)
    assert not make_train(o2v).bootstraps_from_next_values  # its bootstraps are option values
    assert not make_train(replace(config, recompute_advantages=False, drop_truncated=True)).bootstraps_from_next_values
    trainer = make_train(config)
    state = trainer.init(jax.random.PRNGKey(0))
    _, traj, _ = trainer.rollout(state, jax.random.PRNGKey(1))
    batch = trainer.make_batch(state, traj)
    assert batch.next_obs.shape == (8, 4, 4)
    m, h = batch.reward.shape
    flat = lambda x: x.reshape((m * h,) + x.shape[2:])
    values = trainer.agent.value_extras(state.params, flat(batch.obs), {})
    shortcut = trainer.agent.bootstrap_from_next_values(
        state.params, batch.next_obs[:, -1], {"value": values["value"].reshape(m, h).T})
    full = trainer.agent.bootstrap_values(state.params, flat(batch.next_obs), {}).reshape(m, h).T
    truncated = np.asarray((batch.episode_end * (1 - batch.termination)).T) > 0
    inside = np.asarray(batch.episode_end.T) == 0
    np.testing.assert_allclose(np.asarray(shortcut)[inside], np.asarray(full)[inside], rtol=1e-5, atol=1e-5)
    assert truncated.any() and np.abs(np.asarray(shortcut) - np.asarray(full))[truncated].min() > 1e-4
