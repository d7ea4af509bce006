"""Data parallelism: a run split over fake CPU devices (and over two processes) computes what the
one-device run computes. Device counts are fixed when a JAX backend starts, so each layout runs
in its own subprocess."""

import json
import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from flax import serialization

from o2v_jax.config import ConfigError
from o2v_jax import presets, sharding

TINY = ["--env", "point_goals", "--num-envs", "8", "--unroll-length", "16", "--num-minibatches", "2",
        "--num-epochs", "2", "--iterations-per-chunk", "2", "--no-progress", "--no-tensorboard"]


def _env(devices: int) -> dict:
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}"  # keeps conftest's
    return {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": flags.strip()}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _params(run_dir):
    return serialization.msgpack_restore((run_dir / "params.msgpack").read_bytes())


TINY_STEPS = 512  # 4 iterations of 128 env steps, 2 chunks


@pytest.fixture(scope="module")
def one_device_run(tmp_path_factory):
    """The tiny run in this process, on its one CPU device: the reference."""
    from o2v_jax.envs.wrappers import AutoResetWrapper
    from o2v_jax.run import RunOptions, train
    from o2v_jax.train import build_parser, config_from_args

    out = tmp_path_factory.mktemp("sharding") / "single"
    config = config_from_args(build_parser().parse_args([*TINY, "--total-steps", str(TINY_STEPS)]), accelerator=False)
    reset, reset_traces = AutoResetWrapper.reset, []
    with pytest.MonkeyPatch.context() as patch:  # the function-scoped fixture can't serve a module fixture
        patch.setattr(AutoResetWrapper, "reset", lambda self, rng: reset_traces.append(1) or reset(self, rng))
        train(config, out, RunOptions(progress=False, quiet=True, tensorboard=False))
    return config, out, len(reset_traces)


def test_a_run_compiles_one_env_reset_for_init_and_every_refresh(one_device_run):
    config, _, reset_traces = one_device_run
    assert config.num_chunks == 2
    # Traced twice: for the abstract state (eval_shape), and for the one executable that init
    # and both refreshes share. A refresh that compiled its own reset would trace it again.
    assert reset_traces == 2


# The same run as `run.train` makes it (seed keys, vmapped init, chunks and refreshes), on a 4-device mesh.
FOUR_DEVICES = textwrap.dedent("""
    import json, sys
    import jax
    from flax import serialization
    from o2v_jax import config as cfg_mod, sharding
    from o2v_jax.engine import make_train
    from o2v_jax.run import seed_keys

    config = cfg_mod.from_dict(json.loads(open(sys.argv[1]).read()))
    mesh = sharding.make_mesh(4)
    trainer = make_train(config, mesh=mesh)
    keys = seed_keys(config)
    shard = sharding.state_shardings(jax.eval_shape(jax.vmap(trainer.init), keys), mesh, config.num_envs)
    state = jax.jit(jax.vmap(trainer.init), out_shardings=shard)(keys)
    compiled = jax.jit(jax.vmap(trainer.train_chunk), in_shardings=(shard,),
                       out_shardings=(shard, sharding.replicated(mesh))).lower(state).compile()
    refresh = jax.jit(jax.vmap(trainer.refresh), out_shardings=shard)
    for _ in range(config.num_chunks):
        state, _ = compiled(state)
        state = refresh(state)
    obs = state.env_state.obs
    policy = jax.device_get({"params": state.params, "obs_stats": state.obs_stats})
    open(sys.argv[2], "wb").write(serialization.to_bytes(policy))
    print(json.dumps({"devices": len(obs.sharding.device_set), "shard_shape": list(obs.addressable_shards[0].data.shape),
                      "all_reduce": "all-reduce" in compiled.as_text(),
                      "params_replicated": all(x.sharding.is_fully_replicated for x in jax.tree.leaves(state.params))}))
""")


def _assert_close(a, b):
    import jax

    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        # Same maths, another summation order: float32 round-off only.
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-5)


def test_four_devices_compute_what_one_device_computes(one_device_run, tmp_path):
    config, single, _ = one_device_run
    proc = subprocess.run([sys.executable, "-c", FOUR_DEVICES, str(single / "config.json"), str(tmp_path / "p")],
                          capture_output=True, text=True, env=_env(4), timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    # 1 seed x 8 envs: each of the 4 devices steps 2 of them.
    assert report["devices"] == 4 and report["shard_shape"][:2] == [1, 2]
    assert report["all_reduce"]  # gradients and normaliser statistics are reduced across devices
    assert report["params_replicated"]
    four = serialization.msgpack_restore((tmp_path / "p").read_bytes())
    _assert_close(four, _params(single))


def test_two_processes_with_a_resume_agree_with_one_process(one_device_run, tmp_path):
    """Two processes over loopback (one CPU device each) train half the run, stop, resume from
    their checkpoint and finish; the reference ran straight through on one device."""
    config, single, _ = one_device_run
    multi = tmp_path / "multi"
    half = TINY_STEPS // 2
    for steps, resume in ((half, []), (TINY_STEPS, ["--resume", str(multi)])):
        port = _free_port()
        procs = [subprocess.Popen([sys.executable, "-m", "o2v_jax.train", *TINY, "--total-steps", str(steps),
                                   "--out", str(multi), *resume, "--coordinator-address", f"127.0.0.1:{port}",
                                   "--num-processes", "2", "--process-id", str(i)],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(1))
                 for i in range(2)]
        outs = [p.communicate(timeout=300) for p in procs]
        for p, (out, err) in zip(procs, outs):
            assert p.returncode == 0, err[-3000:]
        assert "devices=2 processes=2" in outs[0][0] and "o2v_jax:" not in outs[1][0]  # only process 0 prints
    summary = json.loads((multi / "summary.json").read_text())
    assert summary["num_processes"] == 2 and summary["resumed_from_step"] == half
    steps = [json.loads(line)["step"] for line in (multi / "metrics.jsonl").read_text().splitlines()]
    assert steps == [half, TINY_STEPS]
    _assert_close(_params(multi), _params(single))


def test_device_count_errors_come_before_any_compile():
    config = presets.point_goals(False)
    with pytest.raises(ConfigError, match="this run sees 1 device"):
        sharding.check_devices(config, 2)
    assert sharding.check_devices(config, 0) == 1


def test_num_envs_must_divide_over_devices():
    proc = subprocess.run([sys.executable, "-m", "o2v_jax.train", "--env", "point_goals", "--num-envs", "18",
                           "--devices", "4", "--out", "/nonexistent/never"], capture_output=True, text=True,
                          env=_env(4), timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "num_envs (18) must be divisible by the number of devices (4)" in proc.stderr


def test_multi_host_flags_must_come_together():
    with pytest.raises(ConfigError, match="needs all three"):
        sharding.initialize_distributed("127.0.0.1:1234", None, None)
    with pytest.raises(ConfigError, match="--process-id 2 is not in"):
        sharding.initialize_distributed("127.0.0.1:1234", 2, 2)
