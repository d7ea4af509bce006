import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from o2v_jax.envs import ENV_NAMES, make_env, observation_size, wrap_for_training
from o2v_jax.envs.registry import BRAX_MJX
from o2v_jax.envs.toy import GOALS, PointGoals

PAPER_TASKS = {"ant", "halfcheetah", "hopper", "walker2d", "humanoid", "humanoidstandup", "swimmer", "reacher",
               "inverted_pendulum", "inverted_double_pendulum"}


def test_registry_has_the_paper_tasks_and_rejects_unknown_names():
    assert PAPER_TASKS <= set(ENV_NAMES)
    with pytest.raises(KeyError, match="valid: .*ant"):
        make_env("antt")


def test_paper_tasks_resolve_to_brax_mjx_envs():
    from brax import envs as brax_envs

    # Building an MJX task costs 10-35 s on CPU; ant is built by the smoke test, swimmer below.
    assert set(BRAX_MJX) | {"swimmer"} == PAPER_TASKS
    assert set(BRAX_MJX) <= set(brax_envs._envs)
    swimmer = make_env("swimmer")
    # observation_size: an abstract reset (Brax's own property runs a real one: 24 s on CPU)
    assert swimmer.backend == "mjx" and observation_size(swimmer) == 8 and swimmer.action_size == 2


def test_a_solver_budget_replaces_what_it_names_and_reaches_the_trainers_physics():
    from dataclasses import replace

    from o2v_jax.config import ConfigError, TrainConfig, validate
    from o2v_jax.engine import make_train

    own = make_env("swimmer").sys.opt
    cheap = make_env("swimmer", solver_iterations=1)
    assert (int(cheap.sys.opt.iterations), int(cheap.sys.opt.ls_iterations)) == (1, int(own.ls_iterations))
    assert int(own.iterations) != 1  # else the line above shows nothing
    both = make_env("swimmer", 2, 3).sys.opt
    assert (int(both.iterations), int(both.ls_iterations)) == (2, 3)
    with pytest.raises(ValueError, match="no MJX solver options"):
        make_env("point_goals", solver_iterations=1)

    config = TrainConfig(env="swimmer", num_envs=4, unroll_length=8, num_minibatches=2, solver_ls_iterations=5)
    physics = make_train(config).env.unwrapped.sys.opt
    assert (int(physics.iterations), int(physics.ls_iterations)) == (int(own.iterations), 5)
    from o2v_jax.run import describe

    assert "env=swimmer solver=env's/5 " in describe(config) and "solver=" not in describe(replace(config, solver_ls_iterations=0))
    with pytest.raises(ConfigError, match="apply to the MJX tasks .*not 'point_goals'"):
        validate(replace(config, env="point_goals"))
    with pytest.raises(ConfigError, match="must be >= 0"):
        validate(replace(config, solver_iterations=-1))


def test_swimmer_fluid_forces_match_mujoco_c():
    """MJX's inertia-box fluid model on Brax's swimmer agrees with MuJoCo's C implementation,
    so the MJX port keeps the viscous medium."""
    env = make_env("swimmer")
    mj_model = env.sys.mj_model
    assert mj_model.opt.viscosity > 0 and mj_model.opt.density > 0
    data = mujoco.MjData(mj_model)
    rng = np.random.default_rng(0)
    data.qpos[:] = rng.uniform(-0.3, 0.3, mj_model.nq)
    data.qvel[:] = rng.uniform(-1.0, 1.0, mj_model.nv)
    mujoco.mj_forward(mj_model, data)
    assert np.abs(data.qfrc_fluid).max() > 1e-3  # the medium does push back
    mx = mjx.put_model(mj_model)
    dx = mjx.put_data(mj_model, mujoco.MjData(mj_model)).replace(qpos=jnp.asarray(data.qpos), qvel=jnp.asarray(data.qvel))
    dx = jax.jit(mjx.forward)(mx, dx)
    # MJX folds the fluid forces into qfrc_passive, as MuJoCo C does.
    np.testing.assert_allclose(dx.qfrc_passive, data.qfrc_passive, rtol=1e-3, atol=1e-3)


def test_wrapped_state_types_are_stable_and_time_limit_truncates():
    env = wrap_for_training(PointGoals(), num_envs=3, episode_length=4, action_repeat=1)
    s0 = jax.jit(env.reset)(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    s = step(s0, jnp.zeros((3, 2)))
    for a, b in zip(jax.tree.leaves(s0), jax.tree.leaves(s)):
        assert jax.typeof(a) == jax.typeof(b)  # dtype, shape and weak type
    for _ in range(3):
        before = s
        s = step(s, jnp.zeros((3, 2)))
    np.testing.assert_allclose(s.done, 1.0)
    np.testing.assert_allclose(s.info["truncation"], 1.0)
    # The observation is the reset one; the pre-reset one is kept for bootstrapping.
    np.testing.assert_allclose(s.obs, s0.info["first_obs"])
    np.testing.assert_allclose(s.info["final_obs"], before.obs, atol=1e-6)  # zero action: no movement
    # with_initial_states swaps in new initial states from a fresh reset
    r = jax.jit(env.with_initial_states)(s, jax.jit(env.reset)(jax.random.PRNGKey(7)))
    assert float(jnp.abs(r.info["first_obs"] - s.info["first_obs"]).max()) > 0


def test_point_goals_reward_does_what_it_says():
    env = PointGoals()
    s = env.reset(jax.random.PRNGKey(0))
    s = s.replace(pipeline_state={"pos": jnp.array([0.0, 0.0]), "goal": jnp.array(1)},
                  obs=env._obs(jnp.array([0.0, 0.0]), jnp.array(1)))
    toward = env.step(s, jnp.array([1.0, 0.0]))
    away = env.step(s, jnp.array([-1.0, 0.0]))
    np.testing.assert_allclose(toward.reward, 0.1, atol=1e-6)  # progress 0.6 -> 0.5
    np.testing.assert_allclose(away.reward, -0.1, atol=1e-6)
    near = s.replace(pipeline_state={"pos": jnp.asarray(GOALS[1]) - jnp.array([0.2, 0.0]), "goal": jnp.array(1)})
    arrive = env.step(near, jnp.array([1.0, 0.0]))
    np.testing.assert_allclose(arrive.reward, 0.1 + 1.0, atol=1e-6)
    assert int(arrive.pipeline_state["goal"]) == 0  # the other goal is next
    np.testing.assert_allclose(arrive.obs[2:], [1.0, 0.0])
