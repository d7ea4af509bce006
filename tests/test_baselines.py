"""The baselines in the same engine: PPO, DAC+PPO, PPOC, AHP."""

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import o2v_jax
from o2v_jax import gae as gae_lib
from o2v_jax import presets
from o2v_jax.agents import AGENT_NAMES
from o2v_jax.agents.ahp import augmented_value, joint_log_prob
from o2v_jax.agents.common import GaussianHead, OptionCarry, call_and_return
from o2v_jax.agents.dac import high_policy_probs
from o2v_jax.agents.ppo import PPONetwork
from o2v_jax.agents.ppoc import arrival_value
from o2v_jax.config import ConfigError, TrainConfig, validate
from o2v_jax.engine import gae_cuts, make_train
from o2v_jax.evaluate import evaluate
from o2v_jax.presets import preset
from o2v_jax.run import RunOptions, train


def test_all_five_algorithms_are_registered():
    assert set(AGENT_NAMES) == {"o2v", "ppo", "dac", "ppoc", "ahp"}


def test_dac_high_policy_against_hand_computed_values():
    beta_prev = jnp.array([0.3, 0.3, 1.0, 0.0])
    master = jnp.array([[0.2, 0.5, 0.3]] * 4)
    prev = jnp.array([1, 1, 0, 2])
    first = jnp.array([False, True, False, False])
    probs = high_policy_probs(beta_prev, master, prev, first)
    expected = np.array([
        [0.3 * 0.2, 0.7 + 0.3 * 0.5, 0.3 * 0.3],  # continue o_prev = 1 with prob 1 - beta
        [0.2, 0.5, 0.3],  # first step: the master policy alone
        [0.2, 0.5, 0.3],  # beta = 1: always re-choose
        [0.0, 0.0, 1.0],  # beta = 0: never leave o_prev = 2
    ])
    np.testing.assert_allclose(probs, expected, atol=1e-6)
    np.testing.assert_allclose(probs.sum(-1), 1.0, atol=1e-6)


def test_ahp_joint_likelihood_against_a_direct_computation():
    beta = 0.25
    pi = np.array([0.1, 0.6, 0.3])
    log_pa = -1.7  # log pi_o(a | s) of the sampled action
    logits = jnp.log(jnp.array([pi] * 4))
    got = joint_log_prob(
        beta_prev=jnp.full((4,), beta), master_logits=logits, action_logp=jnp.full((4,), log_pa),
        option=jnp.array([2, 1, 1, 0]), terminate=jnp.array([1.0, 0.0, 1.0, 1.0]),
        is_first=jnp.array([False, False, False, True]))
    expected = [
        np.log(beta) + np.log(pi[2]) + log_pa,  # terminate, pick option 2
        np.log(1 - beta) + log_pa,  # continue o_prev = 1: the option is then certain
        np.log(beta) + np.log(pi[1]) + log_pa,  # terminate and re-pick the same option
        np.log(pi[0]) + log_pa,  # episode start: b = 1 is certain
    ]
    np.testing.assert_allclose(got, expected, rtol=1e-5)


def test_option_values_upon_arrival_and_augmented():
    beta = jnp.array([[0.5, 0.2]])
    q = jnp.array([[1.0, 3.0]])
    pi = jnp.array([[0.25, 0.75]])
    v = 0.25 * 1.0 + 0.75 * 3.0
    np.testing.assert_allclose(arrival_value(beta, q, pi, jnp.array([1])), [(1 - 0.2) * 3.0 + 0.2 * v])
    np.testing.assert_allclose(augmented_value(beta, q, pi, jnp.array([0]), jnp.array([False])), [0.5 * 1.0 + 0.5 * v])
    np.testing.assert_allclose(augmented_value(beta, q, pi, jnp.array([0]), jnp.array([True])), [v])


def test_tanh_gaussian_density_integrates_to_one_over_actions():
    """The squashed log-prob carries the right log-determinant: its density over y = tanh(x)
    integrates to 1 on (-1, 1), and the plain Gaussian's does not match it."""
    head = GaussianHead(squash=True)
    raw = jnp.array([[0.3, 0.2]])  # loc 0.3, std softplus(0.2) + 1e-3
    y = np.linspace(-1 + 1e-7, 1 - 1e-7, 400_001)
    x = jnp.asarray(np.arctanh(y))[:, None]
    density = np.exp(np.asarray(head.log_prob(jnp.broadcast_to(raw, (len(y), 2)), x)))
    assert np.trapezoid(density, y) == pytest.approx(1.0, abs=1e-3)
    # The one-sample entropy estimate averages to the numerical entropy -E[log p(y)].
    numeric = -np.trapezoid(density * np.log(density + 1e-30), y)
    samples = jax.vmap(lambda k: head.entropy(raw, k))(jax.random.split(jax.random.PRNGKey(0), 20_000))
    assert float(samples.mean()) == pytest.approx(numeric, abs=0.02)


def test_gaussian_head_std_cap_bounds_std_and_log_prob_uses_the_bound():
    raw = jnp.array([[0.1, -3.0, 0.5, 4.0]])  # two actions: scales -3 (std ~0.05) and 4 (std ~4.02)
    x = jnp.array([[0.2, -0.7]])
    for squash in (False, True):
        free, capped = GaussianHead(squash=squash), GaussianHead(squash=squash, max_std=1.0)
        std = np.log1p(np.exp([0.5, 4.0])) + 1e-3
        np.testing.assert_allclose(free.std(raw)[0], std, rtol=1e-6)
        np.testing.assert_allclose(capped.std(raw)[0], [std[0], 1.0], rtol=1e-6)  # only the large one moves
        mean = np.array([0.1, -3.0]) if squash else np.tanh([0.1, -3.0])
        sd = np.array([std[0], 1.0])
        logp = np.sum(-0.5 * ((np.array([0.2, -0.7]) - mean) / sd) ** 2 - np.log(sd) - 0.5 * np.log(2 * np.pi))
        if squash:
            logp -= np.sum(np.log(1 - np.tanh([0.2, -0.7]) ** 2))
        np.testing.assert_allclose(capped.log_prob(raw, x)[0], logp, rtol=1e-5)


def test_gae_cuts_equal_gae_on_each_segment_separately():
    T, B, h = 6, 3, 3
    rng = np.random.default_rng(0)
    rewards, values, boot = (jnp.asarray(rng.normal(size=(T, B)), jnp.float32) for _ in range(3))
    ends = jnp.zeros((T, B)).at[1, 0].set(1.0)
    cuts = gae_cuts(ends, h)
    np.testing.assert_array_equal(np.asarray(cuts)[:, 1], [0, 0, 1, 0, 0, 1])
    np.testing.assert_array_equal(np.asarray(cuts)[:, 0], [0, 1, 1, 0, 0, 1])
    whole = gae_lib.gae(rewards, values, boot, ends, cuts, 0.9, 0.8).advantages
    parts = [gae_lib.gae(rewards[s:s + h], values[s:s + h], boot[s:s + h], ends[s:s + h], ends[s:s + h], 0.9, 0.8)
             .advantages for s in range(0, T, h)]
    np.testing.assert_allclose(whole, jnp.concatenate(parts), atol=1e-6)
    with pytest.raises(ConfigError, match="gae_horizon 5 must be 0 or divide unroll_length 64"):
        validate(TrainConfig(gae_horizon=5))


def test_per_option_heads_are_one_batched_computation():
    config = TrainConfig(env="point_goals", algo="dac", num_options=3, hidden=(16, 16))
    trainer = make_train(config)
    params = trainer.agent.init(jax.random.PRNGKey(0))["params"]
    assert params["actors"]["hidden_0"]["kernel"].shape == (3, 4, 16)  # [K, obs, hidden]
    assert params["terminations"]["out"]["kernel"].shape == (3, 16, 1)
    a = params["actors"]["hidden_0"]["kernel"]
    assert not np.allclose(a[0], a[1])  # independently initialised


@pytest.mark.parametrize("algo", ["ppo", "dac", "ppoc", "ahp"])
def test_every_baseline_solves_point_goals(algo):
    """The point_goals preset from a fixed seed: from a random policy's ~2 to most of the ~10
    an optimal shuttle earns in 50 steps."""
    config = replace(preset("point_goals", accelerator=False), algo=algo)
    _, metrics = jax.jit(make_train(config).train)(jax.random.PRNGKey(0))
    returns = np.asarray(metrics["episode_return"])
    assert returns[0] < 4.0 and returns[-3:].mean() > 8.0, returns
    if algo != "ppo":
        assert float(metrics["option_duration"][-1]) > 1.0


@pytest.mark.parametrize("algo", ["o2v", "dac", "ppoc", "ahp"])
def test_greedy_options_decide_the_option_apart_from_the_actions(algo):
    """act(deterministic, greedy_options): the option part follows greedy_options alone (the same
    key draws the same option as a fully sampled act), the action part follows deterministic."""
    config = replace(preset("point_goals", accelerator=False), algo=algo)
    agent = make_train(config).agent
    params = jax.jit(agent.init)(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (256, 4))
    carry = agent.carry_from_option(jax.random.randint(jax.random.PRNGKey(2), (256,), 0, config.num_options))
    key, other_key = jax.random.PRNGKey(3), jax.random.PRNGKey(4)

    jitted_act = jax.jit(agent.act, static_argnums=(4, 5))

    def act(k, deterministic, greedy_options=None):
        action, extras = jitted_act(params, obs, carry, k, deterministic, greedy_options)
        return np.asarray(action), np.asarray(extras["option"])

    greedy_action, greedy_option = act(key, True)
    sampled_action, sampled_option = act(key, False)
    assert np.any(sampled_option != greedy_option)  # else the test could not tell the modes apart

    action, option = act(other_key, False, greedy_options=True)
    np.testing.assert_array_equal(option, greedy_option)
    assert np.all(np.abs(action - greedy_action).max(-1) > 0)  # actions still sampled

    action, option = act(key, True, greedy_options=False)
    np.testing.assert_array_equal(option, sampled_option)
    same = option == greedy_option
    np.testing.assert_allclose(action[same], greedy_action[same], rtol=1e-6)  # mean of the chosen option
    assert not np.allclose(action[~same], greedy_action[~same])

    # Traced modes (one program for all four, as `evaluate --decompose` runs them) act as the static ones.
    traced_act = jax.jit(agent.act)
    for deterministic in (False, True):
        for greedy_options in (False, True):
            want_action, want_extras = jitted_act(params, obs, carry, key, deterministic, greedy_options)
            got_action, got_extras = traced_act(params, obs, carry, key, jnp.asarray(deterministic),
                                                jnp.asarray(greedy_options))
            np.testing.assert_array_equal(got_extras["option"], want_extras["option"])
            np.testing.assert_allclose(got_action, want_action, rtol=1e-5, atol=1e-6)
    assert traced_act._cache_size() == 1


def test_call_and_return_decides_termination_and_choice_apart():
    """A pair (greedy termination, greedy choice): each half follows its own flag and draws what
    the all-sampled or all-greedy call draws with the same key (rows at an episode's start show
    the choice, since they always terminate; the others show the termination)."""
    batch, num_options = 512, 4
    beta = jax.random.uniform(jax.random.PRNGKey(0), (batch,))
    logits = jax.random.normal(jax.random.PRNGKey(1), (batch, num_options))
    is_first = jnp.arange(batch) % 2 == 0
    carry = OptionCarry(prev_option=jnp.full((batch,), 3, jnp.int32), is_first=is_first)
    key = jax.random.PRNGKey(2)

    def decide(mode):
        terminate, option = call_and_return(beta, logits, carry, key, mode)
        return np.asarray(terminate) > 0, np.asarray(option)

    first, later = np.asarray(is_first), ~np.asarray(is_first)
    sampled_term, sampled_option = decide(False)
    greedy_term, greedy_option = decide(True)
    want_greedy_term = np.asarray(beta) > 0.5
    np.testing.assert_array_equal(greedy_term[later], want_greedy_term[later])
    np.testing.assert_array_equal(greedy_option[first], np.argmax(np.asarray(logits), -1)[first])
    assert np.all(sampled_term[first]) and np.all(greedy_term[first])
    # Else the test could not tell the halves apart.
    assert np.any(sampled_term[later] != greedy_term[later]) and np.any(sampled_option[first] != greedy_option[first])

    for termination in (False, True):
        for choice in (False, True):
            term, option = decide((termination, choice))
            np.testing.assert_array_equal(term[later], (greedy_term if termination else sampled_term)[later])
            np.testing.assert_array_equal(option[first], (greedy_option if choice else sampled_option)[first])
            # A row that did not terminate keeps its option.
            np.testing.assert_array_equal(option[~term], 3)
            traced_mode = (jnp.asarray(termination), jnp.asarray(choice))
            traced = jax.jit(call_and_return)(beta, logits, carry, key, traced_mode)
            np.testing.assert_array_equal(np.asarray(traced[0]) > 0, term)
            np.testing.assert_array_equal(traced[1], option)


def test_flat_ppo_runs_evaluates_and_loads_without_options(tmp_path):
    config = TrainConfig(env="point_goals", algo="ppo", total_steps=512, num_envs=8, unroll_length=16,
                         num_minibatches=2, episode_length=50, squash_actions=True, gae_horizon=4)
    train(config, tmp_path / "run", RunOptions(progress=False, quiet=True, tensorboard=False))
    record = evaluate(tmp_path / "run", episodes=2)
    assert record["algo"] == "ppo" and record["mean_option_duration"] is None
    policy = o2v_jax.load_policy(tmp_path / "run")
    action, option = policy(jnp.zeros((3, 4)), -1, jax.random.PRNGKey(0))
    assert action.shape == (3, 2) and np.all(np.asarray(option) == -1) and np.all(np.abs(action) < 1.0)


def test_brax_preset_is_brax_ppo_on_ant():
    from o2v_jax.train import build_parser, config_from_args

    config = config_from_args(build_parser().parse_args(["--env", "ant", "--preset", "brax"]), accelerator=False)
    assert config.algo == "ppo" and config.num_envs == 4096 and config.unroll_length == 80
    assert config.gae_horizon == 5 and config.num_minibatches == 32 and config.num_epochs == 4
    assert config.batch_size // config.num_minibatches == 2048 * 5  # Brax: 2048 unrolls of 5 per minibatch
    assert config.squash_actions and config.state_dependent_std and config.hidden == (32,) * 4
    assert config.kernel_init == "lecun_uniform" and config.recompute_advantages and config.advantage == "brax" \
        and config.adam_eps == 1e-8
    hp = config.hparams
    assert (hp.discount, hp.reward_scaling, hp.action_entropy_coef, hp.clip_eps, hp.max_grad_norm) == \
        (0.97, 10.0, 1e-2, 0.3, 0.0)
    dac = config_from_args(build_parser().parse_args(["--preset", "brax", "--algo", "dac"]), False)
    assert dac.algo == "dac" and not dac.recompute_advantages  # DAC's values are not recomputed
    assert dac.advantage == "gae"  # Brax's advantage is flat PPO's
    gae = config_from_args(build_parser().parse_args(["--preset", "brax", "--advantage", "gae"]), False)
    assert gae.advantage == "gae" and gae.recompute_advantages
    with pytest.raises(ConfigError, match="advantage 'brax' is flat PPO's; algo 'o2v'"):
        config_from_args(build_parser().parse_args(["--algo", "o2v", "--advantage", "brax"]), False)
    off = config_from_args(build_parser().parse_args(["--preset", "brax", "--no-recompute-advantages"]), False)
    assert not off.recompute_advantages
    # Brax's normaliser (updated before the update, no clip) and its fixed reset states...
    assert config.normalizer_first and config.obs_clip == 0.0 and not config.refresh_resets
    default = config_from_args(build_parser().parse_args(["--env", "ant"]), False)
    assert not default.normalizer_first and default.obs_clip == 10.0 and default.refresh_resets
    # ... each undone or set by its own flag.
    undone = config_from_args(build_parser().parse_args(
        ["--preset", "brax", "--no-normalizer-first", "--obs-clip", "5", "--refresh-resets"]), False)
    assert not undone.normalizer_first and undone.obs_clip == 5.0 and undone.refresh_resets
    # Brax's truncation mask: flat PPO's only, off by default, undone by its flag.
    assert config.drop_truncated and not dac.drop_truncated and not default.drop_truncated
    assert not config_from_args(build_parser().parse_args(["--preset", "brax", "--no-drop-truncated"]),
                                False).drop_truncated
    with pytest.raises(ConfigError, match="drop_truncated is flat PPO's"):
        config_from_args(build_parser().parse_args(["--algo", "dac", "--drop-truncated"]), False)
    with pytest.raises(ConfigError, match="drop_truncated needs bootstrap_truncation"):
        config_from_args(build_parser().parse_args(["--algo", "ppo", "--drop-truncated",
                                                    "--no-bootstrap-truncation"]), False)
    with pytest.raises(ConfigError, match="obs_clip must be >= 0"):
        config_from_args(build_parser().parse_args(["--obs-clip", "-1"]), False)
    with pytest.raises(ConfigError, match="preset gpu"):
        config_from_args(build_parser().parse_args(["--preset", "brax", "--algo", "o2v"]), False)


def test_brax_preset_networks_have_brax_ppo_shapes_and_init():
    """Our `--preset brax` PPO against Brax's own make_ppo_networks: the same layer shapes for the
    policy (whose output holds the tanh-normal's loc and scale) and the value net, the same
    LeCun-uniform weight scale, zero biases."""
    from brax.training.agents.ppo import networks as brax_networks

    obs, act = 27, 8
    c = presets.brax_ppo("ant")
    ours = PPONetwork(action_size=act, hidden=c.hidden, activation=c.actor_activation, critic_hidden=c.critic_hidden,
                      critic_activation=c.critic_activation, state_dependent_std=c.state_dependent_std,
                      kernel_init=c.kernel_init)
    params = ours.init(jax.random.PRNGKey(0), jnp.zeros((1, obs)))["params"]
    brax = brax_networks.make_ppo_networks(obs, act)
    brax_policy = brax.policy_network.init(jax.random.PRNGKey(0))["params"]
    brax_value = brax.value_network.init(jax.random.PRNGKey(0))["params"]

    def shapes(tree):
        return [tuple(layer["kernel"].shape) for layer in tree.values()]

    assert shapes(params["policy"]) == shapes(brax_policy) == [(obs, 32)] + [(32, 32)] * 3 + [(32, 2 * act)]
    assert shapes(params["value"]) == shapes(brax_value)
    for layer in list(params["policy"].values()) + list(params["value"].values()):
        w, bound = np.asarray(layer["kernel"]), np.sqrt(3.0 / layer["kernel"].shape[0])
        assert np.abs(w).max() <= bound and np.abs(w).max() > 0.9 * bound  # U(-bound, bound)
        assert np.all(np.asarray(layer["bias"]) == 0.0)
    raw, _ = ours.apply({"params": params}, jax.random.normal(jax.random.PRNGKey(1), (64, obs)))
    std = GaussianHead(squash=True).std(raw)
    assert np.std(np.asarray(std)) > 1e-3  # the std depends on the state, as Brax's tanh-normal policy


def test_state_independent_std_is_one_learned_parameter_per_action():
    config = TrainConfig(env="point_goals", algo="ppo", state_dependent_std=False, squash_actions=True)
    agent = make_train(config).agent
    params = agent.init(jax.random.PRNGKey(0))
    np.testing.assert_allclose(params["params"]["std_param"], [1.0, 1.0])
    raw, _ = agent.network.apply(params, jnp.ones((5, 4)))
    np.testing.assert_allclose(agent.head.std(raw), np.log1p(np.e) + 1e-3, rtol=1e-6)  # softplus(1) + 1e-3


def test_ppo_critic_pass_trains_only_the_value_net_in_a_pass_of_its_own():
    """critic_pass (the control for a one-option O2V's option pass): a loss term of the value MLP
    alone, value_coef x the value loss, run as its own pass of num_epochs epochs before PPO's."""
    from o2v_jax.agents.base import Minibatch

    config = TrainConfig(env="point_goals", algo="ppo", critic_pass=True, update_mode="alternating", num_envs=8,
                         unroll_length=16, num_minibatches=4, num_epochs=2, total_steps=8 * 16,
                         iterations_per_chunk=1, hidden=(16, 16), critic_hidden=(16, 16))
    agent = make_train(config).agent
    assert agent.loss_groups == ("critic", "ppo")
    params = agent.init(jax.random.PRNGKey(0))
    k_obs, k_act, k_ret = jax.random.split(jax.random.PRNGKey(1), 3)
    obs = jax.random.normal(k_obs, (6, 4))
    raw_action = jax.random.normal(k_act, (6, 2))
    ret = jax.random.normal(k_ret, (6,))
    raw, _ = agent.network.apply(params, obs)
    batch = Minibatch(obs=obs, action=raw_action, extras={"raw_action": raw_action,
                                                          "action_logp": agent.head.log_prob(raw, raw_action)},
                      targets={"action_adv": jnp.linspace(-1.0, 1.0, 6), "action_ret": ret})
    hp = config.hparams
    terms, _ = agent.loss_terms(params, batch, hp, jax.random.PRNGKey(2))
    value = agent.network.apply(params, obs)[1]
    np.testing.assert_allclose(terms["critic"], hp.value_coef * 0.5 * np.mean((np.asarray(value) - np.asarray(ret)) ** 2),
                               rtol=1e-6)
    grads = jax.grad(lambda p: agent.loss_terms(p, batch, hp, jax.random.PRNGKey(2))[0]["critic"])(params)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads["params"]["policy"]))
    assert max(float(jnp.abs(g).max()) for g in jax.tree.leaves(grads["params"]["value"])) > 0.0

    import optax

    def optimiser_steps(cfg):
        trainer = make_train(cfg)
        state, _ = jax.jit(trainer.train_chunk)(jax.jit(trainer.init)(jax.random.PRNGKey(0)))
        return int(optax.tree_utils.tree_get(state.opt_state, "count"))

    steps_per_pass = config.num_epochs * config.num_minibatches
    assert optimiser_steps(config) == 2 * steps_per_pass
    assert optimiser_steps(replace(config, critic_pass=False)) == steps_per_pass
    with pytest.raises(ConfigError, match="critic_pass is flat PPO's"):
        validate(replace(config, algo="o2v"))
