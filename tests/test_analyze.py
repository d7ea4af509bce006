"""python -m o2v_jax.analyze on tiny runs: figures, page, replayed options, perturbation, GIF."""

import os
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("matplotlib")
from PIL import Image  # noqa: E402 (a matplotlib dependency)

import o2v_jax  # noqa: E402
from o2v_jax import analyze  # noqa: E402
from o2v_jax.config import TrainConfig  # noqa: E402
from o2v_jax.envs.toy import PointGoals  # noqa: E402
from o2v_jax.run import RunOptions, train  # noqa: E402

QUIET = RunOptions(progress=False, quiet=True, tensorboard=False)
TINY = TrainConfig(env="point_goals", total_steps=4096, num_envs=16, unroll_length=32, num_minibatches=4,
                   episode_length=50, iterations_per_chunk=2, num_seeds=2)


@pytest.fixture(scope="module")
def analysed(tmp_path_factory):
    root = tmp_path_factory.mktemp("analyze")
    train(TINY, root / "o2v", QUIET)
    train(replace(TINY, algo="ppo", num_seeds=1), root / "ppo", QUIET)
    result = analyze.analyze([root / "o2v", root / "ppo"], episodes=3, video=False)
    return root, result


def test_every_figure_exists_with_its_size_and_the_page_holds_them_all(analysed):
    root, result = analysed
    expected = {"learning_curves.png": (640, 400), "option_duration_usage.png": (1100, 400),
                "option_timeline.png": (1000, 185), "pca.png": (1000, 400)}
    for name, size in expected.items():
        path = root / "o2v" / "analysis" / name
        assert path.stat().st_size > 2000, name
        assert Image.open(path).size == size, name
    assert (root / "o2v" / "analysis" / "embedding_perturbation.png").stat().st_size > 2000
    page = result["html"].read_text()
    for path in result["figures"].values():
        assert f"data-file='{path.name}'" in page
    assert page.count("data:image/png;base64,") == len(result["figures"]) == 5


def test_timeline_is_what_the_policy_chose_in_a_replayed_episode(analysed):
    root, result = analysed
    trace = result["trace"]
    policy = o2v_jax.load_policy(root / "o2v", deterministic=True)
    reset_key, _ = jax.random.split(jax.random.PRNGKey(0))
    env = PointGoals()
    for episode, key in enumerate(jax.random.split(reset_key, 3)):
        state, prev, chosen = env.reset(key), -1, []
        for _ in range(50):
            action, option = policy(state.obs, prev, jax.random.PRNGKey(0))
            chosen.append(int(option))
            prev = int(option)
            state = env.step(state, action)
        np.testing.assert_array_equal(trace["option"][:, episode], chosen)
    assert trace["alive"].shape == (50, 3) and trace["alive"].min() == 1.0  # no termination in point_goals


def test_perturbation_at_offset_zero_is_the_decoder_itself(analysed):
    root, result = analysed
    run = o2v_jax.load_run(root / "o2v")
    obs = result["trace"]["obs"][0, 0]
    probe = analyze.perturbation(run, obs, option=1, top=3)
    assert probe["means"].shape == (3, len(analyze.OFFSETS), 2)
    net = run.trainer.agent.network
    params = jax.tree.map(lambda x: x[0], run.state.params)
    from o2v_jax import normalizer

    x = normalizer.normalize(jax.tree.map(lambda x: x[0], run.state.obs_stats), jnp.asarray(obs)[None])
    mean, _ = net.apply(params, x, jnp.array([1]), method=net.action_dist)
    for row in probe["means"]:
        np.testing.assert_allclose(row[analyze.OFFSETS.index(0)], mean[0], atol=1e-5)
    moved = np.abs(probe["means"] - probe["means"][:, [analyze.OFFSETS.index(0)]]).sum(axis=(1, 2))
    assert np.all(np.diff(moved) <= 1e-6)  # dimensions sorted by how far they move the action


def test_gif_has_one_frame_per_step():
    import mujoco

    model = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><light pos='0 0 3'/><geom type='plane' size='2 2 .1'/>"
        "<body pos='0 0 .5'><freejoint/><geom size='.2'/></body></worldbody></mujoco>")
    qpos = np.tile(np.array([0, 0, 0.5, 1, 0, 0, 0], float), (5, 1))
    qpos[:, 0] = np.linspace(-0.5, 0.5, 5)
    path = os.path.join(os.environ.get("TMPDIR", "/tmp"), "o2v_test_episode.gif")
    try:
        frames = analyze.render_gif(model, qpos, np.array([0, 0, 1, 1, 2]), 3, path, size=(60, 80))
    except Exception as err:  # no OpenGL context on this machine
        pytest.skip(f"MuJoCo cannot render here: {err}")
    gif = Image.open(path)
    assert frames == 5 and gif.n_frames == 5 and gif.size == (80, 60)


def test_missing_run_is_one_clear_line(tmp_path, capsys):
    assert analyze.main([str(tmp_path / "nope")]) == 2
    assert "has no metrics.jsonl" in capsys.readouterr().err
