"""A trained run used outside the trainer: load_policy and python -m o2v_jax.evaluate."""

import json
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import o2v_jax
from o2v_jax import evaluate as evaluate_cli
from o2v_jax.envs.toy import PointGoals
from o2v_jax.presets import preset
from o2v_jax.run import RunOptions, train

EPISODES = 4


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """The point_goals preset (30k steps) for two seeds: enough to shuttle between the goals."""
    out = tmp_path_factory.mktemp("policy") / "run"
    config = replace(preset("point_goals", accelerator=False), num_seeds=2)
    train(config, out, RunOptions(progress=False, quiet=True, tensorboard=False))
    return out


def test_policy_shapes_options_and_action_bounds(trained_run):
    policy = o2v_jax.load_policy(trained_run)
    key = jax.random.PRNGKey(0)
    obs = np.array([[0.1, -0.2, 1.0, 0.0], [0.5, 0.5, 0.0, 1.0], [-0.9, 0.3, 1.0, 0.0]], np.float32)
    action, option = policy(obs, np.array([-1, 0, 3]), key)
    assert action.shape == (3, 2) and option.shape == (3,)
    assert np.all(np.abs(action) <= 1.0) and np.all((option >= 0) & (option < 4))
    single_action, single_option = policy(obs[0], -1, key)
    assert single_action.shape == (2,) and single_option.shape == ()
    # Sampling depends on the key; the deterministic policy does not.
    other, _ = policy(obs, np.array([-1, 0, 3]), jax.random.PRNGKey(1))
    assert not np.allclose(action, other)
    greedy = o2v_jax.load_policy(trained_run, deterministic=True)
    np.testing.assert_array_equal(greedy(obs, 0, key)[0], greedy(obs, 0, jax.random.PRNGKey(5))[0])
    with pytest.raises(o2v_jax.checkpoint.CheckpointError, match="seed_index 2 out of range"):
        o2v_jax.load_policy(trained_run, seed_index=2)


def test_evaluate_matches_a_plain_python_loop_over_load_policy(trained_run, capsys):
    assert evaluate_cli.main([str(trained_run), "--episodes", str(EPISODES), "--deterministic"]) == 0
    printed = capsys.readouterr().out
    record = json.loads((trained_run / "eval.json").read_text())
    assert f"return {record['mean_return']:.2f} +- {record['std_return']:.2f}" in printed
    assert record["step"] == 30_720 and record["deterministic"] is True
    assert np.array(record["returns"]).shape == (2, EPISODES)
    # A random policy earns ~1.5 in 50 steps; the trained shuttle most of the optimal ~10.
    assert record["mean_return"] > 6.0, record

    # The same episodes, stepped one at a time through the loaded policy: same returns.
    env = PointGoals()
    run_keys = jax.random.split(jax.random.PRNGKey(0), 2)
    steps, segments = 0, 0
    for seed_index in range(2):
        policy = o2v_jax.load_policy(trained_run, deterministic=True, seed_index=seed_index)
        reset_key, _ = jax.random.split(run_keys[seed_index])
        for episode, env_key in enumerate(jax.random.split(reset_key, EPISODES)):
            state, prev, total = env.reset(env_key), -1, 0.0
            for _ in range(50):
                action, option = policy(state.obs, prev, jax.random.PRNGKey(0))
                segments += int(option) != prev
                prev = int(option)
                state = env.step(state, action)
                total += float(state.reward)
                steps += 1
            assert total == pytest.approx(record["returns"][seed_index][episode], abs=1e-3)
    assert record["mean_option_duration"] == pytest.approx(steps / segments)


def test_decompose_plays_the_same_episodes_with_options_and_actions_each_greedy_or_sampled(trained_run, capsys):
    assert evaluate_cli.main([str(trained_run), "--episodes", str(EPISODES), "--decompose"]) == 0
    records = json.loads((trained_run / "eval-modes.json").read_text())
    modes = [(r["greedy_options"], r["greedy_actions"]) for r in records]
    assert modes == [(False, False), (False, True), (True, False), (True, True)]
    printed = capsys.readouterr().out
    width = max(len(evaluate_cli.mode_name(record)) for record in records)
    for record in records:
        assert f"{evaluate_cli.mode_name(record):<{width}} return {record['mean_return']:10.2f}" in printed
    # The ends of the table are the plain evaluations of the same episodes.
    for record, deterministic in ((records[0], False), (records[-1], True)):
        plain = evaluate_cli.evaluate(trained_run, episodes=EPISODES, deterministic=deterministic, write=False)
        np.testing.assert_allclose(record["returns"], plain["returns"])
        assert record["deterministic"] is deterministic
    # Each mode changes what is played.
    returns = [np.array(r["returns"]) for r in records]
    assert all(not np.allclose(returns[i], returns[j]) for i in range(4) for j in range(i))
    mixed = evaluate_cli.evaluate(trained_run, episodes=EPISODES, deterministic=True, greedy_options=False,
                                  write=False)
    np.testing.assert_allclose(mixed["returns"], records[1]["returns"])
    assert mixed["deterministic"] is False
    assert evaluate_cli.main([str(trained_run), "--episodes", str(EPISODES), "--deterministic",
                              "--options", "sampled"]) == 0
    printed = capsys.readouterr().out
    assert f"return {mixed['mean_return']:.2f}" in printed and "(options sampled, actions greedy)" in printed
    assert evaluate_cli.main([str(trained_run), "--decompose", "--deterministic"]) == 2
    assert "--decompose plays every mode" in capsys.readouterr().err


def test_decompose_compiles_one_rollout_for_every_mode(trained_run, monkeypatch):
    rollouts = []
    real = evaluate_cli.mode_rollout
    monkeypatch.setattr(evaluate_cli, "mode_rollout", lambda *args: rollouts.append(real(*args)) or rollouts[-1])
    records = evaluate_cli.decompose(trained_run, episodes=EPISODES, write=False)
    assert len(records) == 4 and len(rollouts) == 1
    assert rollouts[0]._cache_size() == 1  # the modes are traced: four modes, one program


def test_decompose_splits_call_and_return_options_into_termination_and_choice(tmp_path, capsys):
    """PPOC: eight modes on the same episodes, one program; the all-sampled and all-greedy ends are
    the plain evaluations, and each half of the option decision changes what is played."""
    out = tmp_path / "ppoc"
    config = replace(preset("point_goals", accelerator=False), algo="ppoc", total_steps=4096)
    train(config, out, RunOptions(progress=False, quiet=True, tensorboard=False))
    rollouts = []
    real = evaluate_cli.mode_rollout
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(evaluate_cli, "mode_rollout", lambda *args: rollouts.append(real(*args)) or rollouts[-1])
        assert evaluate_cli.main([str(out), "--episodes", str(EPISODES), "--decompose"]) == 0
    assert len(rollouts) == 1 and rollouts[0]._cache_size() == 1
    records = json.loads((out / "eval-modes.json").read_text())
    modes = [(r["greedy_termination"], r["greedy_choice"], r["greedy_actions"]) for r in records]
    assert modes == [(t, c, a) for t, c in ((False, False), (True, False), (False, True), (True, True))
                     for a in (False, True)]
    assert [r["greedy_options"] for r in records] == [False] * 6 + [True] * 2
    printed = capsys.readouterr().out
    assert "termination greedy, choice sampled, actions sampled" in printed
    for record, deterministic in ((records[0], False), (records[-1], True)):
        plain = evaluate_cli.evaluate(out, episodes=EPISODES, deterministic=deterministic, write=False)
        np.testing.assert_allclose(record["returns"], plain["returns"])
        assert record["deterministic"] is deterministic
    # Each half of the option decision changes what is played (actions sampled alike).
    returns = [np.array(r["returns"]) for r in records[::2]]
    assert all(not np.allclose(returns[i], returns[j]) for i in range(4) for j in range(i))
    half = evaluate_cli.evaluate(out, episodes=EPISODES, greedy_options=(True, False), write=False)
    np.testing.assert_allclose(half["returns"], records[2]["returns"])
    with pytest.raises(ValueError, match="does not split its option decision"):
        evaluate_cli.option_part(make_agent("o2v"), (True, False))


def make_agent(algo):
    from o2v_jax.engine import make_train

    return make_train(replace(preset("point_goals", accelerator=False), algo=algo)).agent


class EndsAtFirstGoal(PointGoals):
    """Terminates on reaching the first goal; every reward after the end is nan, as a
    blown-up physics' would be (the evaluation keeps stepping ended episodes)."""

    def step(self, state, action):
        nxt = super().step(state, action)
        reached = nxt.metrics["goals_reached"] > state.metrics["goals_reached"]
        return nxt.replace(reward=jnp.where(state.done > 0, jnp.nan, nxt.reward),
                           done=jnp.maximum(state.done, reached.astype(jnp.float32)))


def test_evaluate_counts_nothing_an_episode_earns_after_its_end(trained_run, monkeypatch):
    monkeypatch.setattr("o2v_jax.engine.make_env", lambda name, **kwargs: EndsAtFirstGoal())
    record = evaluate_cli.evaluate(trained_run, episodes=EPISODES, deterministic=True, write=False)
    returns = np.array(record["returns"])
    assert np.all(np.isfinite(returns)), returns
    assert record["mean_episode_length"] < 50  # the episodes did end early
    # What is left is the progress to the first goal plus its bonus: at most ~2.4 + 1.
    assert np.all((returns > 0.5) & (returns < 3.5)), returns


def test_evaluate_of_a_missing_run_is_one_clear_line(tmp_path, capsys):
    assert evaluate_cli.main([str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: run directory") and "does not exist" in err and err.count("\n") == 1
    assert evaluate_cli.main([str(tmp_path), "--episodes", "0"]) == 2
