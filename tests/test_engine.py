from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from o2v_jax.config import HParams, TrainConfig
from o2v_jax.engine import make_train
from o2v_jax.evaluate import eval_keys
from o2v_jax.presets import preset
from o2v_jax.run import seed_keys

TINY = TrainConfig(env="point_goals", num_envs=8, unroll_length=16, num_minibatches=4, num_epochs=2,
                   episode_length=20, total_steps=8 * 16 * 4, iterations_per_chunk=2, num_options=3,
                   embed_dim=8, hidden=(16, 16), ff_dim=8, first_option_hidden=8)


def finite(tree):
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(tree))


def test_update_step_compiles_once():
    trainer = make_train(TINY)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    chunk = jax.jit(trainer.train_chunk)
    for _ in range(3):
        state, metrics = chunk(state)
    assert trainer.trace_counts["train_chunk"] == 1
    assert chunk._cache_size() == 1
    assert int(state.iteration) == 6
    assert finite(metrics) or np.isnan(metrics["episode_return"])  # nan only if no episode ended
    assert finite(state.params)


SEED_KEYS = jax.random.split(jax.random.PRNGKey(2), 2)


@pytest.fixture(scope="module")
def single_run():
    """TINY trained from SEED_KEYS[1] (joint updates): shared by two tests, one compile."""
    state, _ = jax.jit(make_train(TINY).train)(SEED_KEYS[1])
    return state


def test_alternating_update_mode_runs_and_differs_from_joint(single_run):
    trainer = make_train(replace(TINY, update_mode="alternating"))
    state, _ = jax.jit(trainer.train)(SEED_KEYS[1])
    assert finite(state.params) and finite(single_run.params)
    joint, alternating = (s.params["params"]["option_embeddings"] for s in (single_run, state))
    assert float(jnp.abs(joint - alternating).max()) > 1e-6


def test_vmapped_seeds_match_single_runs(single_run):
    trainer = make_train(TINY)
    both, _ = jax.jit(jax.vmap(trainer.train))(SEED_KEYS)
    one = single_run
    for a, b in zip(jax.tree.leaves(both.params), jax.tree.leaves(one.params)):
        np.testing.assert_allclose(a[1], b, rtol=2e-4, atol=2e-5)
    diff = jax.tree.map(lambda x: float(jnp.abs(x[0] - x[1]).max()), both.params)
    assert max(jax.tree.leaves(diff)) > 1e-4  # different seeds learn different things


def test_a_seed_gets_the_same_key_whatever_the_number_of_seeds():
    # Seed i of a ten-wide run is seed i of a five-wide one (fold_in, not split): what is left
    # between two such runs is float rounding of the wider vmap, which RL amplifies over 1M steps.
    five, ten = (np.asarray(jax.random.key_data(seed_keys(replace(TINY, num_seeds=n)))) for n in (5, 10))
    np.testing.assert_array_equal(ten[:5], five)
    assert len(np.unique(ten, axis=0)) == 10
    # first_seed=5 gives the second half: a five-seed run that adds seeds 5-9 to one of 0-4
    later = np.asarray(jax.random.key_data(seed_keys(replace(TINY, num_seeds=5, first_seed=5))))
    np.testing.assert_array_equal(later, ten[5:])
    evals = [np.asarray(jax.random.key_data(eval_keys(7, replace(TINY, num_seeds=n, first_seed=f))))
             for n, f in ((5, 0), (5, 5), (10, 0))]
    np.testing.assert_array_equal(evals[0], np.asarray(jax.random.key_data(jax.random.split(jax.random.PRNGKey(7), 5))))
    np.testing.assert_array_equal(evals[1], evals[2][5:])


def test_hparams_sweep_vmaps_over_learning_rate():
    trainer = make_train(TINY)
    hps = jax.tree.map(lambda *x: jnp.stack(x), HParams(learning_rate=0.0).as_arrays(),
                       HParams(learning_rate=1e-3).as_arrays())
    init = jax.jit(jax.vmap(trainer.init, in_axes=(None, 0)))(jax.random.PRNGKey(3), hps)
    final, _ = jax.jit(jax.vmap(trainer.train_chunk))(init)
    moved = jax.tree.map(lambda a, b: jnp.abs(a - b).max(axis=tuple(range(1, a.ndim))), final.params, init.params)
    moved = np.max(np.stack(jax.tree.leaves(moved)), axis=0)
    assert moved[0] == 0.0 and moved[1] > 1e-4


def test_o2v_learns_point_goals():
    """From a fixed seed, the preset's 30k steps lift the return from a random policy's ~1.5 to
    most of the ~10 an optimal shuttle earns in 50 steps."""
    config = preset("point_goals", accelerator=False)
    trainer = make_train(config)
    _, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(0))
    returns = np.asarray(metrics["episode_return"])
    assert returns[0] < 4.0
    # Mean of the last three chunks: single chunks swing by ~1.5 as the shuttle's phase drifts.
    assert returns[-3:].mean() > 7.5, returns
    assert float(metrics["option_duration"][-1]) > 1.0


@pytest.fixture(scope="module")
def ant():
    """A tiny MJX ant trainer and its initial state: one compile of the reset for both tests."""
    config = TrainConfig(env="ant", num_envs=4, unroll_length=8, num_minibatches=2, num_epochs=1,
                         total_steps=64, iterations_per_chunk=1)
    trainer = make_train(config)
    return trainer, jax.jit(trainer.init)(jax.random.PRNGKey(0))


def test_mjx_ant_smoke(ant):
    trainer, state = ant
    chunk = jax.jit(trainer.train_chunk)
    for _ in range(2):
        state, metrics = chunk(state)
    assert chunk._cache_size() == 1  # Brax's weak-typed state would force a second compile
    for name in ("loss", "option_pg_loss", "action_pg_loss", "option_value_loss", "grad_norm", "reward_mean",
                 "option_duration", "option_entropy"):
        assert np.isfinite(metrics[name]), name
    assert finite(state.params) and finite(state.obs_stats)
    assert float(state.obs_stats.count) == 2 * 4 * 8


def test_mjx_ant_state_with_empty_arrays_checkpoints_exactly(ant, tmp_path):
    """MJX states hold zero-size arrays (an ant has no actuator activations), which Orbax
    refuses; they are rebuilt from the abstract state on restore."""
    from o2v_jax import checkpoint

    _, state = ant
    assert any(leaf.size == 0 for leaf in jax.tree.leaves(state))
    manager = checkpoint.make_manager(tmp_path, keep=1)
    checkpoint.save(manager, 8, state, {"step": 8, "chunk": 1, "wall_time_s": 0.0})
    manager.close()
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state)
    restored, _ = checkpoint.restore(tmp_path, abstract)
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(restored)):
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _count_resets(env):
    """Make `env.reset` count the times it is traced or called."""
    calls, reset = [], env.reset
    env.reset = lambda rng: calls.append(1) or reset(rng)
    return calls


def test_init_with_envs_is_init_and_only_refresh_resets_the_envs():
    trainer = make_train(TINY)
    key = jax.random.PRNGKey(5)
    state = jax.jit(trainer.init)(key)
    parts = jax.jit(trainer.init_with_envs)(key, jax.jit(trainer.env.reset)(trainer.env_key(key)))
    jax.tree.map(np.testing.assert_array_equal, state, parts)
    calls = _count_resets(trainer.env)
    jax.eval_shape(trainer.train_chunk, state)
    assert not calls  # no reset compiled into the chunk
    jax.eval_shape(trainer.refresh, state)
    assert len(calls) == 1


def test_refresh_gives_finished_envs_new_initial_states_and_leaves_the_running_ones():
    trainer = make_train(TINY)
    state, _ = jax.jit(trainer.train_chunk)(jax.jit(trainer.init)(jax.random.PRNGKey(6)))
    fresh = jax.jit(trainer.env.reset)(trainer.reset_key(state))
    new = jax.jit(trainer.refresh)(state)
    info, new_info = state.env_state.info, new.env_state.info
    np.testing.assert_array_equal(new_info["first_obs"], fresh.obs)
    assert float(jnp.abs(new_info["first_obs"] - info["first_obs"]).max()) > 0
    jax.tree.map(np.testing.assert_array_equal, new_info["first_pipeline_state"], fresh.pipeline_state)
    # What the envs are doing now, and everything learnt, is untouched; the key moves on.
    np.testing.assert_array_equal(new.env_state.obs, state.env_state.obs)
    jax.tree.map(np.testing.assert_array_equal, new.env_state.pipeline_state, state.env_state.pipeline_state)
    jax.tree.map(np.testing.assert_array_equal, new.params, state.params)
    assert not np.array_equal(new.key, state.key)


def _state_and_batch(trainer, hp):
    """An initial state and the flat batch of its first rollout (advantages from zero bootstraps)."""
    from o2v_jax.agents.base import Minibatch
    from o2v_jax.engine import _flatten_time

    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    _, traj, _ = jax.jit(trainer.rollout)(state, jax.random.PRNGKey(1))
    targets = trainer.agent.targets(traj.reward, traj.termination, traj.episode_end, traj.extras,
                                    jnp.zeros_like(traj.reward), hp, True)
    batch = Minibatch(obs=_flatten_time(traj.obs), action=_flatten_time(traj.action),
                      extras=_flatten_time(traj.extras), targets=_flatten_time(targets))
    return state, batch


def test_logged_losses_are_those_of_the_updated_params_and_leave_the_update_alone():
    """Default: the minibatch steps take only gradients and the losses, KL and clip fractions
    are computed once, at the updated parameters; --step-metrics means them over the steps.
    Either way the update itself is the same."""
    hp = TINY.hparams.as_arrays()
    fast, slow = make_train(TINY), make_train(replace(TINY, step_metrics=True))
    state, batch = _state_and_batch(fast, hp)
    key = jax.random.PRNGKey(3)
    params, _, metrics = jax.jit(fast.update)(state.params, state.opt_state, batch, hp, key)
    params_slow, _, metrics_slow = jax.jit(slow.update)(state.params, state.opt_state, batch, hp, key)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7), params, params_slow)
    assert set(metrics) == set(metrics_slow)
    terms, direct = fast.agent.loss_terms(params, batch, hp, key)  # TINY's 128 rows: all of them
    for name in ("option_pg_loss", "action_value_loss", "option_entropy", "action_approx_kl", "option_clip_frac"):
        np.testing.assert_allclose(metrics[name], direct[name], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(metrics["loss"], terms["option"] + terms["action"], rtol=1e-5)
    # After 2 epochs the policy has moved from the behaviour policy: the KL at the end exceeds
    # the mean over steps, whose first step is at the behaviour parameters (KL 0).
    assert float(metrics["action_approx_kl"]) > float(metrics_slow["action_approx_kl"]) > 0


@pytest.mark.parametrize("update_carry,adam_eps", [("flat", 1e-5), ("tree", 1e-5), ("flat", 1e-8)])
def test_minibatch_step_is_optax_adam_on_the_param_tree(update_carry, adam_eps):
    """The engine's flat-vector Adam step (clipping, learning rate, frozen embeddings), with the
    loop carrying the flat vector or the tree, against optax's clip_by_global_norm +
    scale_by_adam applied leaf by leaf to the param tree."""
    import optax

    from jax.flatten_util import ravel_pytree

    hp = HParams(learning_rate=1e-2, max_grad_norm=0.05).as_arrays()  # small norm: clipping active
    trainer = make_train(replace(TINY, update_carry=update_carry, adam_eps=adam_eps), frozen=("option_embeddings",))
    state, batch = _state_and_batch(trainer, hp)
    groups, key = tuple(trainer.agent.loss_groups), jax.random.PRNGKey(2)
    flat, unravel = ravel_pytree(state.params)
    mask = trainer.frozen_mask(state.params)
    step = jax.jit(lambda c, xs: trainer.minibatch_step(groups, hp, unravel, mask, c, xs))
    carry = (flat if update_carry == "flat" else state.params, state.opt_state)
    loss = lambda p: sum(trainer.agent.loss_terms(p, batch, hp, key)[0][g] for g in groups)

    def reference_params(eps):
        reference = optax.chain(optax.clip_by_global_norm(0.05), optax.scale_by_adam(eps=eps))

        @jax.jit
        def ref_step(params, opt):
            updates, opt = reference.update(jax.grad(loss)(params), opt)
            updates["params"]["option_embeddings"] = jnp.zeros_like(updates["params"]["option_embeddings"])
            return jax.tree.map(lambda p, u: p - 1e-2 * u, params, updates), opt

        params, opt = state.params, reference.init(state.params)
        for _ in range(3):
            params, opt = ref_step(params, opt)
        return params

    for _ in range(3):
        carry, metrics = step(carry, (batch, key))
    assert float(metrics["grad_norm"]) > 0.05
    params = unravel(carry[0]) if update_carry == "flat" else carry[0]
    # With eps 1e-8, Adam divides near-zero gradients by their own size, so rounding noise
    # between the flat and the tree gradient shows up to ~1e-5 in a step of 1e-2.
    atol = 1e-6 if adam_eps >= 1e-5 else 5e-5
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-4, atol=atol), params, reference_params(adam_eps))
    other = reference_params(1e-8 if adam_eps >= 1e-5 else 1e-5)  # the eps is the config's, not fixed
    assert max(jax.tree.leaves(jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), params, other))) > 1e-3
    np.testing.assert_array_equal(params["params"]["option_embeddings"], state.params["params"]["option_embeddings"])
    moved = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), params, state.params)
    assert moved["params"]["decoder_0"]["kernel"] > 1e-3


def test_unknown_update_carry_is_rejected_before_any_compile():
    from o2v_jax.config import ConfigError, validate

    with pytest.raises(ConfigError, match="unknown update_carry 'nested'; valid: flat, tree"):
        validate(replace(TINY, update_carry="nested"))
    with pytest.raises(ConfigError, match="adam_eps must be > 0, got 0.0"):
        validate(replace(TINY, adam_eps=0.0))


def assert_same_update(configs, rtol):
    """A whole update (epochs x minibatch steps, diagnostics) from the same state and batch under each
    of two configs: the same parameters, Adam state and loss, and an update that moved something."""
    hp = TINY.hparams.as_arrays()
    results = []
    for config in configs:
        trainer = make_train(config)
        state, batch = _state_and_batch(trainer, hp)
        update = jax.jit(lambda s, b: trainer.update(s.params, s.opt_state, b, hp, jax.random.PRNGKey(3)))
        results.append(update(state, batch))
    (p_a, opt_a, m_a), (p_b, opt_b, m_b) = results
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=rtol, atol=1e-6), p_a, p_b)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=rtol, atol=1e-7), opt_a, opt_b)
    np.testing.assert_allclose(m_a["loss"], m_b["loss"], rtol=rtol)
    moved = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), p_b, state.params)
    assert moved["params"]["decoder_0"]["kernel"] > 1e-3  # the update did something to compare


def test_tree_and_flat_update_carries_give_the_same_update():
    """The loop carrying the param tree matches the one carrying the flat vector."""
    assert_same_update([replace(TINY, update_carry="flat"), replace(TINY, update_carry="tree")], rtol=1e-4)


# 3 does not divide the 4 minibatches: scan's remainder path; the tree carry unrolled is the GPU A/B's fourth row
@pytest.mark.parametrize("unroll,carry", [(2, "flat"), (3, "flat"), (2, "tree")])
def test_unrolled_update_loop_takes_the_same_steps(unroll, carry):
    """update_unroll only changes how many minibatch steps one loop body holds: the same steps in
    the same order, so the same update as the rolled loop."""
    rolled = replace(TINY, update_carry=carry)
    assert_same_update([rolled, replace(rolled, update_unroll=unroll)], rtol=1e-5)


def test_update_unroll_below_one_is_rejected_before_any_compile():
    from o2v_jax.config import ConfigError, validate

    with pytest.raises(ConfigError, match="update_unroll must be >= 1 \\(1: no unrolling\\), got 0"):
        validate(replace(TINY, update_unroll=0))


def test_normalizer_first_updates_with_statistics_that_include_the_rollout():
    """normalizer_first (Brax PPO): the update's inputs are normalised with the statistics
    after this rollout was added; the default normalises with those the rollout acted with.
    Both end the iteration with the same statistics."""
    from o2v_jax import normalizer

    config = replace(TINY, algo="ppo", hidden=(8,), critic_hidden=(8,))
    first, after = make_train(replace(config, normalizer_first=True)), make_train(config)
    state = jax.jit(first.init)(jax.random.PRNGKey(4))
    # A state past its first iteration, so the statistics before and after a rollout differ
    # (at count 0 the normaliser passes observations through).
    state, _ = jax.jit(after.iteration)(state)
    new_first, _ = jax.jit(first.iteration)(state)
    new_after, _ = jax.jit(after.iteration)(state)
    np.testing.assert_allclose(new_first.obs_stats.mean, new_after.obs_stats.mean, rtol=1e-6)

    # By hand: the same rollout, statistics updated with it, then the batch and the update.
    _, k_roll, k_update = jax.random.split(state.key, 3)
    _, traj, _ = first.rollout(state, k_roll)
    stats = normalizer.update(state.obs_stats, traj.obs)
    batch = first.make_batch(state.replace(obs_stats=stats), traj)
    params, _, _ = first.update(state.params, state.opt_state, batch, state.hparams, k_update)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6), new_first.params, params)
    gap = max(float(jnp.abs(a - b).max()) for a, b in zip(jax.tree.leaves(new_first.params),
                                                              jax.tree.leaves(new_after.params)))
    assert gap > 1e-6


def test_refresh_resets_off_keeps_every_envs_first_initial_state():
    trainer = make_train(replace(TINY, refresh_resets=False))
    state, _ = jax.jit(trainer.train_chunk)(jax.jit(trainer.init)(jax.random.PRNGKey(6)))
    new = jax.jit(trainer.refresh)(state)
    jax.tree.map(np.testing.assert_array_equal, new, state)


def test_drop_truncated_without_recompute_zeroes_the_time_limit_steps():
    """drop_truncated on the once-per-rollout targets: a time-limit step's advantage is 0 and
    its target its value at acting time; the step before it bootstraps from that value
    (r + gamma V(x_t)) where the default continues the lambda-return into the dropped step."""
    config = replace(TINY, algo="ppo", hidden=(8,), critic_hidden=(8,), episode_length=6, normalize_advantages=False,
                     drop_truncated=True)
    trainer = make_train(config)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(3))
    _, traj, _ = jax.jit(trainer.rollout)(state, jax.random.PRNGKey(1))
    truncated = np.asarray(traj.episode_end * (1.0 - traj.termination))  # [T, B]
    assert truncated[5].all() and truncated[11].all()  # 6-step episodes in 16 steps
    shape = traj.reward.shape
    targets = {k: np.asarray(v).reshape(shape) for k, v in jax.jit(trainer.make_batch)(state, traj).targets.items()}
    value, reward = np.asarray(traj.extras["value"]), np.asarray(traj.reward) * float(state.hparams.reward_scaling)
    np.testing.assert_array_equal(targets["action_adv"][truncated > 0], 0.0)
    np.testing.assert_allclose(targets["action_ret"][truncated > 0], value[truncated > 0], rtol=1e-6)
    gamma = float(state.hparams.discount)
    np.testing.assert_allclose(targets["action_ret"][4], reward[4] + gamma * value[5], rtol=1e-5, atol=1e-5)
    kept = jax.jit(make_train(replace(config, drop_truncated=False)).make_batch)(state, traj).targets
    assert np.abs(np.asarray(kept["action_ret"]).reshape(shape)[4] - targets["action_ret"][4]).max() > 1e-3


def test_staggered_episodes_end_spread_over_the_first_time_limit_and_again_after_a_switch():
    """Each env's first episode starts at a random step of its time limit and ends there as a
    time limit; every later one is full length. Unstaggered, all eight envs end on step 20."""
    config = replace(TINY, stagger_episodes=True)
    trainer = make_train(config)
    key = jax.random.PRNGKey(7)
    state = jax.jit(trainer.init)(key)
    offsets = np.asarray(state.env_state.info["steps"])
    assert offsets.dtype == np.float32 and np.all(offsets == np.round(offsets))
    assert offsets.min() >= 0 and offsets.max() < config.episode_length and len(set(offsets)) > 2
    step, zeros = jax.jit(trainer.env.step), jnp.zeros((config.num_envs, trainer.action_size))
    env_state, ends, truncated = state.env_state, [[] for _ in offsets], []
    for t in range(1, 2 * config.episode_length + 1):
        env_state = step(env_state, zeros)
        for i in np.flatnonzero(np.asarray(env_state.done)):
            ends[i].append(t)
            truncated.append(float(env_state.info["truncation"][i]))
    for i, off in enumerate(offsets):
        first = config.episode_length - int(off)  # in 1..20, so the full-length second one ends by step 40
        assert ends[i] == [first, first + config.episode_length]
    assert truncated and all(t == 1.0 for t in truncated)  # the point env never terminates
    plain = jax.jit(make_train(TINY).init)(key)
    assert np.all(np.asarray(plain.env_state.info["steps"]) == 0)
    # the stagger draws its own key: params, resets and the rest of the state are the unstaggered run's
    jax.tree.map(np.testing.assert_array_equal, plain.params, state.params)
    np.testing.assert_array_equal(plain.env_state.obs, state.env_state.obs)
    switched = jax.jit(trainer.switch_task)(state)
    again = np.asarray(switched.env_state.info["steps"])
    assert len(set(again)) > 2 and not np.array_equal(again, offsets)
    # the staggered state's types are the step's: one compile of the chunk over two calls
    chunk = jax.jit(trainer.train_chunk)
    state, _ = chunk(state)
    state, _ = chunk(state)
    assert chunk._cache_size() == 1


def test_the_paper_protocol_staggers_episodes_where_its_envs_would_end_them_together():
    from o2v_jax.presets import paper

    # 256 x 1,000 steps end every 256k (none in a 1M run's last 100k); 64 x 1,000 every 64k
    assert paper("ant", "o2v", 256).stagger_episodes and not paper("ant", "o2v", 64).stagger_episodes
