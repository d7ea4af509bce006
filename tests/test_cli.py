import importlib.metadata
import json
import os
import platform
import subprocess
import sys

import pytest

from o2v_jax.config import ConfigError
from o2v_jax.train import build_parser, config_from_args


def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "o2v_jax.train", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=300, env={**os.environ, "JAX_PLATFORMS": "cpu"})


def test_cli_tiny_run_writes_its_files(tmp_path):
    out = tmp_path / "run"
    proc = run_cli("--env", "point_goals", "--total-steps", "1024", "--num-envs", "8", "--unroll-length", "16",
                   "--num-minibatches", "2", "--iterations-per-chunk", "2", "--num-seeds", "2",
                   "--out", str(out), "--no-progress", "--compile-cache", str(tmp_path / "xla"))
    assert proc.returncode == 0, proc.stderr
    assert any((tmp_path / "xla").iterdir()), "the run's programs are in its compilation cache"
    assert "env=point_goals" in proc.stdout and "num_envs=8" in proc.stdout
    config = json.loads((out / "config.json").read_text())
    assert config["env"] == "point_goals" and config["num_envs"] == 8 and config["num_seeds"] == 2
    lines = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    assert [l["step"] for l in lines] == [256, 512, 768, 1024]
    for key in ("step", "wall_time_s", "sps", "episode_return", "loss", "option_pg_loss", "action_pg_loss",
                "option_entropy", "option_duration", "option_usage_0", "option_clip_frac", "action_approx_kl"):
        assert key in lines[-1], key
    assert len(lines[-1]["episode_return_per_seed"]) == 2
    assert (out / "params.msgpack").stat().st_size > 1000
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 1024 and summary["compile_s"] > 0
    # What the run was made with, so that a rerun elsewhere that disagrees can be told apart.
    assert summary["versions"]["mujoco-mjx"] == importlib.metadata.version("mujoco-mjx")
    assert summary["versions"]["jax"] == summary["jax_version"] == importlib.metadata.version("jax")
    assert summary["host"]["cpu_count"] == os.cpu_count() and summary["host"]["python"] == platform.python_version()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env", "antt"], "unknown env 'antt'; valid: ant,"),
        (["--algo", "sac"], "unknown algo 'sac'; valid: ahp, dac, o2v, ppo, ppoc"),
        (["--num-envs", "0"], "num_envs must be positive"),
        (["--first-seed", "-1"], "first_seed must be >= 0, got -1"),
        (["--num-minibatches", "7"], "not divisible by num_minibatches = 7"),
        (["--embed-dim", "10", "--num-heads", "3"], "not divisible by num_heads"),
        (["--hidden", "64,x"], "--hidden must be comma-separated integers"),
    ],
)
def test_bad_input_fails_fast_with_one_line(args, message, capsys):
    # In-process (a subprocess per case costs ~8 s of imports); the real process is checked below.
    from o2v_jax.train import main

    assert main([*args, "--out", "/nonexistent/never-written"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.strip().count("\n") == 0


def test_bad_input_from_the_real_command_exits_2_with_one_line_and_no_traceback():
    proc = run_cli("--env", "antt", "--out", "/nonexistent/never-written")
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert "unknown env 'antt'; valid: ant," in proc.stderr
    assert proc.stderr.strip().count("\n") == 0


def test_compile_cache_location():
    from o2v_jax.train import DEFAULT_COMPILE_CACHE, compile_cache_dir

    assert compile_cache_dir("off", {"JAX_COMPILATION_CACHE_DIR": "/x"}) is None
    assert compile_cache_dir("/given", {"JAX_COMPILATION_CACHE_DIR": "/x"}) == "/given"
    assert compile_cache_dir(None, {"JAX_COMPILATION_CACHE_DIR": "/x"}) == "/x"
    assert compile_cache_dir(None, {}) == __import__("os").path.expanduser(DEFAULT_COMPILE_CACHE)


def test_defaults_follow_the_device():
    args = build_parser().parse_args(["--env", "ant"])
    cpu = config_from_args(args, accelerator=False)
    gpu = config_from_args(args, accelerator=True)
    assert cpu.num_envs * cpu.unroll_length == 8192 and cpu.total_steps == 1_000_000
    assert gpu.num_envs == 4096 and gpu.total_steps >= 10_000_000
    args = build_parser().parse_args(["--env", "ant", "--lr", "1e-3", "--num-envs", "256", "--preset", "gpu"])
    cfg = config_from_args(args, accelerator=False)
    assert cfg.hparams.learning_rate == 1e-3 and cfg.num_envs == 256 and cfg.total_steps >= 10_000_000
    with pytest.raises(ConfigError):
        config_from_args(build_parser().parse_args(["--env", "ant", "--discount", "1.5"]), accelerator=False)
    capped = config_from_args(build_parser().parse_args(["--env", "reacher", "--max-action-std", "1"]), accelerator=False)
    assert capped.max_action_std == 1.0
    with pytest.raises(ConfigError, match="max_action_std must be >= 0"):
        config_from_args(build_parser().parse_args(["--env", "ant", "--max-action-std", "-1"]), accelerator=False)
    baseline = config_from_args(build_parser().parse_args(["--env", "ant", "--algo", "dac", "--max-action-std", "1"]),
                                accelerator=False)
    assert baseline.max_action_std == 1.0  # every algorithm's Gaussian head reads it
    ppo = config_from_args(build_parser().parse_args(["--env", "ant", "--algo", "ppo", "--critic-pass"]),
                           accelerator=False)
    assert ppo.critic_pass and not config_from_args(build_parser().parse_args(["--env", "ant"]), accelerator=False).critic_pass
    with pytest.raises(ConfigError, match="critic_pass is flat PPO's"):
        config_from_args(build_parser().parse_args(["--env", "ant", "--critic-pass"]), accelerator=False)


def test_field_value_overrides_parse_by_field_type_and_reject_unknown_fields():
    """The `--set` / `--ours-set` parser of the experiment and parity scripts."""
    from o2v_jax.config import HParams, TrainConfig, parse_overrides, with_overrides

    assert parse_overrides(["kernel_init=orthogonal", "state_dependent_std=false", "hidden=64,64",
                            "num_epochs=8", "option_entropy_coef=0"]) == {
        "kernel_init": "orthogonal", "state_dependent_std": False, "hidden": (64, 64), "num_epochs": 8,
        "hparams": {"option_entropy_coef": 0.0}}
    for bad, message in ((["nope=1"], "FIELD=VALUE"), (["num_epochs"], "FIELD=VALUE"), (["seed=3"], "FIELD=VALUE"),
                         (["hparams=1"], "FIELD=VALUE"), (["state_dependent_std=yes"], "true or false"),
                         (["num_epochs=x"], "num_epochs takes int"), (["clip_eps=wide"], "clip_eps takes float")):
        with pytest.raises(ConfigError, match=message):
            parse_overrides(bad, flag="--set")
    # A hyperparameter change keeps the config's other hyperparameters, not HParams' defaults.
    base = TrainConfig(num_epochs=3, hparams=HParams(learning_rate=1e-3, discount=0.9))
    changed = with_overrides(base, ["option_entropy_coef=0", "max_action_std=1"])
    assert changed.hparams == HParams(learning_rate=1e-3, discount=0.9, option_entropy_coef=0.0)
    assert changed.max_action_std == 1.0 and changed.num_epochs == 3
    assert with_overrides(base, []) == base


def test_the_settings_header_names_what_each_algorithm_has_and_the_data_path():
    """`describe` (a run's first lines): options only for option algorithms, o2v's own sizes and
    init, and the target / normaliser switches that tell `--preset brax` from the defaults."""
    from dataclasses import replace

    from o2v_jax.presets import brax_ppo, preset
    from o2v_jax.run import describe

    brax = describe(brax_ppo("ant"))
    assert "options" not in brax and "init=lecun_uniform" in brax and "tanh-gaussian" in brax
    assert "advantage=brax gae_horizon=5 recompute=True time_limits=dropped" in brax
    assert "obs_clip=0.0 normalizer_first=True refresh_resets=False stagger_episodes=False adam_eps=1e-08" in brax
    assert "entropy=0.01 " in brax and "option_entropy" not in brax and "action_entropy" not in brax
    cpu = preset("ant", accelerator=False)
    o2v = describe(replace(cpu, num_options=6))
    assert "options K=6 d=" in o2v and "init=orthogonal detach_embeddings=True" in o2v
    assert "time_limits=bootstrapped" in o2v and "normalizer_first=False refresh_resets=True" in o2v
    assert "option_entropy=" in o2v and "action_entropy=" in o2v
    dac = describe(replace(cpu, algo="dac", num_options=3, bootstrap_truncation=False))
    assert "options K=3 actors=" in dac and "d=" not in dac and "time_limits=terminal" in dac
    # the update loop's program shape: the GPU presets unroll it (session 62), the CPU's keep it rolled
    assert "update_loop=carry:flat,unroll:2" in brax and "update_loop=carry:flat,unroll:1" in o2v
