"""Transfer runs (task switch with everything carried over, optional frozen embeddings) and the
DM Control reward variants the paper's transfer pairs need."""

import json
from dataclasses import replace

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from o2v_jax import checkpoint
from o2v_jax.config import ConfigError, TrainConfig, validate
from o2v_jax.envs import dmc
from o2v_jax.run import RunOptions, seed_keys, train
from o2v_jax.train import build_parser, config_from_args

# 3 chunks of 2 iterations (256 steps each) on the horizontal goals, then 3 on the vertical ones.
TINY = TrainConfig(env="point_goals", transfer_env="point_goals_vertical", total_steps=1536, transfer_at=768,
                   num_envs=8, unroll_length=16, num_minibatches=2, num_epochs=2, episode_length=50,
                   iterations_per_chunk=2, freeze_embeddings_on_transfer=True)


def _embeddings_and_rest(run_dir, step):
    from o2v_jax.engine import make_train

    trainer = make_train(TINY)
    abstract = jax.eval_shape(jax.vmap(trainer.init), seed_keys(TINY))
    state, _ = checkpoint.restore(run_dir, abstract, step)
    params = jax.device_get(state.params)["params"]
    rest = {k: v for k, v in params.items() if k != "option_embeddings"}
    return np.asarray(params["option_embeddings"]), rest


def test_transfer_switches_task_carries_everything_and_freezes_embeddings(tmp_path):
    out = tmp_path / "run"
    summary = train(TINY, out, RunOptions(progress=False, quiet=True, tensorboard=False, checkpoint_every=256,
                                          keep_checkpoints=10))
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["task"] for r in records] == ["point_goals"] * 3 + ["point_goals_vertical"] * 3
    assert summary["transfer"]["switch_step"] == 768
    assert summary["transfer"]["task1_final_return"] == records[2]["episode_return"]

    first, _ = _embeddings_and_rest(out, 256)
    at_switch, rest_at_switch = _embeddings_and_rest(out, 768)
    final, rest_final = _embeddings_and_rest(out, 1536)
    assert not np.allclose(first, at_switch)  # the embeddings learn on task 1 ...
    np.testing.assert_array_equal(at_switch, final)  # ... and not at all after the switch
    # Every other parameter keeps learning on task 2, except the attention's key bias: softmax
    # over the keys ignores a shift shared by all of them, so its gradient is zero by design.
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(rest_at_switch)[0], jax.tree.leaves(rest_final)):
        name = jax.tree_util.keystr(path)
        moved = float(np.max(np.abs(a - b)))
        assert moved < 1e-6 if name == "['attention']['key']['bias']" else moved > 1e-4, (name, moved)


def test_transfer_cli_pairs_and_errors():
    parse = lambda *a: config_from_args(build_parser().parse_args(list(a)), accelerator=False)
    config = parse("--transfer", "cheetah")
    assert (config.env, config.transfer_env) == ("dmc_cheetah_run", "dmc_cheetah_run_backward")
    assert (config.total_steps, config.transfer_at) == (2_000_000, 1_000_000)
    halfway = parse("--env", "point_goals", "--transfer-env", "point_goals_vertical", "--total-steps", "4096",
                    "--iterations-per-chunk", "1")
    assert halfway.transfer_at == 2048
    with pytest.raises(ConfigError, match="reaches the end of the run"):  # one chunk of 10 x 512 steps
        parse("--env", "point_goals", "--transfer-env", "point_goals_vertical", "--total-steps", "4096")
    with pytest.raises(ConfigError, match="unknown transfer pair 'cheeta'"):
        parse("--transfer", "cheeta")
    with pytest.raises(ConfigError, match="transfer_at .* must be in"):
        validate(replace(TINY, transfer_at=1536))
    with pytest.raises(ConfigError, match="need a transfer_env"):
        validate(replace(TINY, transfer_env="", transfer_at=0))


def test_transfer_between_different_bodies_fails_before_any_compile(tmp_path):
    config = replace(TINY, transfer_env="dmc_cartpole_balance")
    with pytest.raises(ConfigError, match="cannot transfer point_goals -> dmc_cartpole_balance"):
        train(config, tmp_path / "run", RunOptions(progress=False, quiet=True, tensorboard=False))


# ---- reward variants, on states that MuJoCo's C forward pass fills in (no JAX compile) ------

def _reward(name, qpos=None, qvel=None):
    env = dmc.make_playground(name)
    # The rewards read positions and velocities only; without contacts a body may sink into the
    # floor (a squat pose) without MJX's contact buffer overflowing.
    env.mj_model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    data = mujoco.MjData(env.mj_model)
    if qpos is not None:
        data.qpos[:] = qpos
    if qvel is not None:
        data.qvel[:] = qvel
    mujoco.mj_forward(env.mj_model, data)
    mdata = mjx.put_data(env.mj_model, data)
    return float(env._get_reward(mdata, np.zeros(env.mj_model.nu), {}, {}))


def _qvel(name, index, value):
    model = dmc.make_playground(name).mj_model
    qvel = np.zeros(model.nv)
    qvel[index] = value
    return qvel


def test_cheetah_backward_rewards_the_negated_run_speed():
    # rootx is the cheetah's first dof; 10 m/s is the speed at which the run reward saturates.
    fast = _qvel("dmc_cheetah_run", 0, 12.0)
    assert _reward("dmc_cheetah_run", qvel=fast) == pytest.approx(1.0)
    assert _reward("dmc_cheetah_run_backward", qvel=fast) == pytest.approx(0.0)
    assert _reward("dmc_cheetah_run_backward", qvel=-fast) == pytest.approx(1.0)
    assert _reward("dmc_cheetah_run", qvel=-fast) == pytest.approx(0.0)
    # Linear ramp: at -5 m/s the backward reward is halfway.
    assert _reward("dmc_cheetah_run_backward", qvel=-fast * 5 / 12) == pytest.approx(0.5, abs=0.02)


def test_walker_squat_rewards_a_lower_torso_than_stand():
    model = dmc.make_playground("dmc_walker_stand").mj_model
    rootz = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "rootz")
    qpos = np.zeros(model.nq)
    qpos[model.jnt_qposadr[rootz]] = -0.6  # torso at about 1.3 - 0.6 = 0.7 m, upright
    squat, stand = _reward("dmc_walker_squat", qpos=qpos), _reward("dmc_walker_stand", qpos=qpos)
    assert squat == pytest.approx(1.0)  # above 0.6 m and upright: squat reward saturates
    assert stand < 0.8  # below stand's 1.2 m
    upright = np.zeros(model.nq)  # standing tall: both saturate
    assert _reward("dmc_walker_squat", qpos=upright) == pytest.approx(1.0)
    assert _reward("dmc_walker_stand", qpos=upright) == pytest.approx(1.0)


def test_walker_backward_rewards_walking_the_other_way():
    model = dmc.make_playground("dmc_walker_walk").mj_model
    rootx = model.jnt_dofadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "rootx")]
    forward = _qvel("dmc_walker_walk", rootx, 2.0)
    assert _reward("dmc_walker_walk", qvel=forward) == pytest.approx(1.0, abs=1e-3)
    assert _reward("dmc_walker_walk_backward", qvel=-forward) == pytest.approx(1.0, abs=1e-3)
    # Walking the wrong way keeps only the standing part: stand * (5 * 0 + 1) / 6.
    assert _reward("dmc_walker_walk_backward", qvel=forward) == pytest.approx(1 / 6, abs=1e-3)


def test_fish_upright_and_upside_down_are_mirror_images():
    model = dmc.make_playground("dmc_fish_upright").mj_model
    upright = model.qpos0.copy()
    upright[3:7] = [1, 0, 0, 0]
    flipped = upright.copy()
    flipped[3:7] = [0, 1, 0, 0]  # 180 degrees about x: the torso's z axis points down
    assert _reward("dmc_fish_upright", qpos=upright) == pytest.approx(1.0)
    assert _reward("dmc_fish_upside_down", qpos=flipped) == pytest.approx(1.0)
    # dm_control's gaussian tolerance, 2 margins from the bound: 0.1 ** (2 ** 2) = 1e-4.
    assert _reward("dmc_fish_upright", qpos=flipped) == pytest.approx(1e-4, rel=1e-3)
    assert _reward("dmc_fish_upside_down", qpos=upright) == pytest.approx(1e-4, rel=1e-3)
