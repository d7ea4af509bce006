"""jaxlib 0.10's batched CPU LAPACK kernels wait on their own thread pool: two at once hung humanoidstandup and
halfcheetah on 2 cores for good. o2v_jax.xla_setup turns off the XLA scheduling that lets them run at once, for
every env but those that factorise once per step."""

import os
import subprocess
import sys
import warnings

import pytest

from o2v_jax import xla_setup
from o2v_jax.xla_setup import SCHEDULER_FLAG

OFF = f"{SCHEDULER_FLAG}=false"

# Four independent batched Cholesky factorisations of humanoidstandup's size (nv 23) in one program. On this
# machine's 2 cores (jaxlib 0.10.2), with the scheduler on, such programs (n 14 to 27, batch 640 or 2560, 2 to 8
# factorisations, 30 calls) hung in all 12 tries; with the flag all 6 tries finished.
CONCURRENT_CHOLESKY = """
from o2v_jax.xla_setup import serialise_cpu_lapack_for
assert serialise_cpu_lapack_for(["humanoidstandup"])
import jax, jax.numpy as jnp
n, batch = 23, 640
a = jax.random.normal(jax.random.PRNGKey(0), (batch, n, n))
a = a @ jnp.swapaxes(a, -1, -2) + n * jnp.eye(n)
factorise_four = jax.jit(lambda a: sum(jnp.linalg.cholesky(a * (i + 1.0)).sum() for i in range(4)))
for _ in range(30):
    factorise_four(a).block_until_ready()
print("finished")
"""


def _flags_without_ours() -> str:
    return " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(SCHEDULER_FLAG))


def _run(code: str, timeout: float, xla_flags: str | None = None):
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": _flags_without_ours() if xla_flags is None else xla_flags}
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def before_jax(monkeypatch):
    monkeypatch.setattr(xla_setup, "_jax_started", lambda: False)
    monkeypatch.setattr(xla_setup, "jaxlib_fans_out_lapack_batches", lambda: True)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")


def test_flag_only_for_the_envs_that_hang(before_jax):
    assert not xla_setup.serialise_cpu_lapack_for(["ant", "humanoid", "point_goals", ""])
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=false"
    assert xla_setup.serialise_cpu_lapack_for(["ant", "humanoidstandup"])
    assert os.environ["XLA_FLAGS"] == f"--xla_cpu_use_fusion_emitters=false {OFF}"
    assert xla_setup.serialise_cpu_lapack_for(["humanoidstandup"])  # once
    assert os.environ["XLA_FLAGS"].split().count(OFF) == 1


@pytest.mark.parametrize("name, factorisations", [("ant", 1), ("humanoid", 1), ("humanoidstandup", 2)])
def test_safe_envs_factorise_once_per_step(name, factorisations):
    import jax
    import jax.numpy as jnp

    from o2v_jax.envs import make_env

    assert (name in xla_setup.SCHEDULER_SAFE_ENVS) == (factorisations == 1)
    env = make_env(name)
    states = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.PRNGKey(0), 4))
    actions = jax.ShapeDtypeStruct((4, env.action_size), jnp.float32)
    lowered = jax.jit(jax.vmap(env.step)).lower(states, actions).as_text()
    assert lowered.count("lapack_spotrf") == factorisations


def test_users_flag_wins_and_new_jaxlib_needs_none(before_jax, monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", f"{SCHEDULER_FLAG}=true")
    assert not xla_setup.serialise_cpu_lapack_for(["humanoidstandup"])
    assert os.environ["XLA_FLAGS"] == f"{SCHEDULER_FLAG}=true"
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setattr(xla_setup, "jaxlib_fans_out_lapack_batches", lambda: False)
    assert not xla_setup.serialise_cpu_lapack_for(["humanoidstandup"])
    assert os.environ["XLA_FLAGS"] == ""


def test_warns_once_jax_has_started(before_jax, monkeypatch):
    monkeypatch.setattr(xla_setup, "_jax_started", lambda: True)
    with pytest.warns(UserWarning, match="humanoidstandup can hang"):
        assert not xla_setup.serialise_cpu_lapack_for(["humanoidstandup"])
    assert SCHEDULER_FLAG not in os.environ["XLA_FLAGS"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        xla_setup.serialise_cpu_lapack_for(["ant"])


def test_run_envs_reads_configs(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "config.json").write_text('{"env": "cheetah_run", "transfer_env": "cheetah_run_backward"}')
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "config.json").write_text("not json")
    names = xla_setup.run_envs([str(tmp_path / "a"), str(tmp_path / "b"), str(tmp_path / "missing")])
    assert names == ["cheetah_run", "cheetah_run_backward"]


def test_train_cli_sets_it_before_jax_starts():
    show = ("import os; from o2v_jax.train import main; rc = main(['--env', '{env}', '--num-envs', '0']); "
            "print(rc, os.environ.get('XLA_FLAGS', ''))")
    assert _run(show.format(env="humanoidstandup"), 120, "").stdout.split() == ["2", OFF]
    assert _run(show.format(env="ant"), 120, "").stdout.split() == ["2"]
    transfer = show.replace("'--env', '{env}'", "'--transfer', 'cheetah'")
    assert _run(transfer, 120, "").stdout.split() == ["2", OFF]  # DM Control tasks are not on the safe list


def test_concurrent_batched_choleskys_finish_with_the_flag():
    result = _run(CONCURRENT_CHOLESKY, timeout=240)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "finished" in result.stdout


@pytest.mark.parametrize("script, argv", [("mujoco_1m", "'--tasks', 'hopper'"), ("transfer", "'--pairs', 'fish'")])
def test_experiment_scripts_set_it_before_jax_starts(script, argv):
    """Each script trains its tasks in one process: the flag must be set before the first compile (the
    transfer script ran fish and walker without it until session 43)."""
    show = (f"import os; from experiments.{script} import main; "
            f"rc = main([{argv}, '--algos', 'ppo', '--num-envs', '100', '--out', '/nonexistent/r.json']); "
            "print(rc, os.environ.get('XLA_FLAGS', ''))")
    assert _run(show, 120, "").stdout.split() == ["2", OFF]
