"""Checkpoints, exact resume, signals, the non-finite guard and bad run directories."""

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from o2v_jax import checkpoint
from o2v_jax.config import TrainConfig
from o2v_jax.engine import Trainer, make_train
from o2v_jax.run import NonFiniteError, RunOptions, seed_keys, train

TINY = TrainConfig(env="point_goals", total_steps=2048, num_envs=8, unroll_length=16, num_minibatches=2,
                   episode_length=50, iterations_per_chunk=2, num_seeds=2)
QUIET = RunOptions(progress=False, quiet=True, tensorboard=False, checkpoint_every=1)
CPU_ENV = {**os.environ, "JAX_PLATFORMS": "cpu"}


def run_cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "o2v_jax.train", *args], capture_output=True, text=True,
                          timeout=timeout, env=CPU_ENV)


def metrics_without_timing(run_dir):
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in ("wall_time_s", "sps")} for r in records]


def test_stopped_and_resumed_run_is_bitwise_identical_to_an_unstopped_one(tmp_path):
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    train(TINY, whole, QUIET)
    train(replace(TINY, total_steps=1024), parts, QUIET)  # stops after chunk 2 of 4
    assert checkpoint.available_steps(parts)[-1] == 1024
    summary = train(TINY, parts, replace(QUIET, resume=True))
    assert summary["resumed_from_step"] == 1024 and summary["steps"] == 2048
    assert metrics_without_timing(parts) == metrics_without_timing(whole)
    assert (parts / "params.msgpack").read_bytes() == (whole / "params.msgpack").read_bytes()
    assert checkpoint.available_steps(parts) == [1536, 1792, 2048]  # keep_checkpoints=3: the newest three


def test_checkpoint_holds_the_whole_state_and_restores_it_exactly(tmp_path):
    trainer = make_train(TINY)
    keys = seed_keys(TINY)
    state = jax.jit(jax.vmap(trainer.init))(keys)
    state, _ = jax.jit(jax.vmap(trainer.train_chunk))(state)
    manager = checkpoint.make_manager(tmp_path, keep=2)
    checkpoint.save(manager, 256, state, {"step": 256, "chunk": 1, "wall_time_s": 0.5})
    manager.close()
    restored, host = checkpoint.restore(tmp_path, jax.eval_shape(jax.vmap(trainer.init), keys))
    assert host == {"step": 256, "chunk": 1, "wall_time_s": 0.5}
    assert "option_embeddings" in str(jax.tree_util.tree_flatten_with_path(restored.params)[0])
    same = jax.tree.map(lambda a, b: np.array_equal(np.asarray(a), np.asarray(b)), state, restored)
    assert all(jax.tree.leaves(same))
    assert int(restored.iteration[0]) == 2  # counters and RNG keys come back too
    np.testing.assert_array_equal(restored.key, state.key)


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("finished") / "run"
    train(replace(TINY, total_steps=1024), out, replace(QUIET, tensorboard=True))
    return out


def test_checkpoint_of_another_configuration_is_refused(finished_run):
    other = make_train(replace(TINY, num_options=8))
    abstract = jax.eval_shape(jax.vmap(other.init), seed_keys(TINY))
    with pytest.raises(checkpoint.CheckpointError, match=r"checkpoint leaf .*first_head.* is float32\[2, 4\], this configuration builds"):
        checkpoint.restore(finished_run, abstract)


def test_corrupt_latest_checkpoint_is_a_clear_error_naming_earlier_ones(tmp_path, finished_run):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    steps = checkpoint.available_steps(run)
    latest = checkpoint.checkpoint_dir(run) / str(steps[-1]) / "state"
    for path in latest.rglob("*"):
        if path.is_file():
            path.write_bytes(b"garbage")
    proc = run_cli("--resume", str(run), "--total-steps", "2048")
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and proc.stderr.strip().count("\n") == 0
    assert f"checkpoint at step {steps[-1]}" in proc.stderr and "unreadable" in proc.stderr
    assert str(steps[:-1]) in proc.stderr


@pytest.mark.parametrize(
    "args, message",
    [
        (["--num-options", "8"], "--num-options 8 contradicts the checkpoint (num_options=4)"),
        (["--env", "ant"], "--env ant contradicts the checkpoint"),
        (["--hidden", "32,32"], "--hidden (32, 32) contradicts the checkpoint"),
        (["--lr", "0.1"], "--lr 0.1 contradicts the checkpoint"),
    ],
)
def test_resume_with_contradicting_settings_fails_fast(finished_run, args, message):
    proc = run_cli("--resume", str(finished_run), *args)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert message in proc.stderr, proc.stderr


def test_resume_of_missing_or_non_run_directory_fails_fast(tmp_path):
    proc = run_cli("--resume", str(tmp_path / "nope"))
    assert proc.returncode == 2 and "does not exist" in proc.stderr and "Traceback" not in proc.stderr
    proc = run_cli("--resume", str(tmp_path))
    assert proc.returncode == 2 and "config.json" in proc.stderr and "missing" in proc.stderr


def test_fresh_run_into_a_directory_with_checkpoints_is_refused(finished_run):
    from o2v_jax.config import ConfigError

    with pytest.raises(ConfigError, match="already holds checkpoints: pass --resume"):
        train(TINY, finished_run, QUIET)


def start_training_until_logged(args, out, lines: int, timeout_s: float = 300):
    """`python -m o2v_jax.train ARGS` in a subprocess, returned once metrics.jsonl has `lines` lines:
    (process, metrics path, the deadline it was given)."""
    proc = subprocess.Popen([sys.executable, "-m", "o2v_jax.train", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=CPU_ENV)
    metrics = out / "metrics.jsonl"
    deadline = time.time() + timeout_s
    while time.time() < deadline and not (metrics.exists() and metrics.read_text().count("\n") >= lines):
        time.sleep(0.1)
    return proc, metrics, deadline


def test_sigint_finishes_the_chunk_writes_a_checkpoint_and_the_run_resumes(tmp_path):
    out = tmp_path / "run"
    args = ["--env", "point_goals", "--total-steps", "400000", "--num-envs", "8", "--unroll-length", "16",
            "--num-minibatches", "2", "--iterations-per-chunk", "2", "--checkpoint-every", "10000000",
            "--no-progress", "--no-tensorboard", "--out", str(out)]
    proc, metrics, _ = start_training_until_logged(args, out, lines=2)
    assert checkpoint.available_steps(out) == []  # the schedule alone would write only at the end
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "SIGINT at step" in stderr and f"--resume {out}" in stderr and "Traceback" not in stderr
    steps = checkpoint.available_steps(out)
    assert len(steps) == 1
    lines = metrics.read_text().splitlines()
    assert json.loads(lines[-1])["step"] == steps[0]  # the checkpoint is of the last logged chunk
    proc = run_cli("--resume", str(out), "--total-steps", str(steps[0] + 512), "--no-progress", "--no-tensorboard")
    assert proc.returncode == 0, proc.stderr
    assert f"resumed from step {steps[0]:,}" in proc.stdout
    records = metrics_without_timing(out)
    assert [r["step"] for r in records] == list(range(256, steps[0] + 512 + 1, 256))


def test_non_finite_parameters_stop_the_run_and_keep_the_last_good_checkpoint(tmp_path, monkeypatch):
    honest = Trainer.iteration

    def poisoned(self, state, _=None):
        new, metrics = honest(self, state, _)
        broken = new.iteration > 5  # iteration 6 is in chunk 3
        return new.replace(params=jax.tree.map(lambda p: jnp.where(broken, jnp.nan, p), new.params)), metrics

    monkeypatch.setattr(Trainer, "iteration", poisoned)
    out = tmp_path / "run"
    with pytest.raises(NonFiniteError, match=r"non-finite .* at step 768 .*last good checkpoint: step 512"):
        train(TINY, out, QUIET)
    assert checkpoint.available_steps(out) == [256, 512]
    abstract = jax.eval_shape(jax.vmap(make_train(TINY).init), seed_keys(TINY))
    state, host = checkpoint.restore(out, abstract)
    assert host["step"] == 512 and all(bool(jnp.all(jnp.isfinite(p))) for p in jax.tree.leaves(state.params))


def test_a_diverged_simulation_is_named_as_such_before_the_metrics_it_poisons(tmp_path, monkeypatch, finished_run):
    from o2v_jax.envs.toy import PointGoals
    from o2v_jax.run import check_finite

    # the host's check, alone: seed 1's physics diverged, and every metric of both seeds is NaN
    metrics = {"action_approx_kl": np.array([np.nan, np.nan]), "diverged_env_steps": np.array([0.0, 2.5])}
    with pytest.raises(NonFiniteError, match=r"physics diverged at step 512 \(seed 1\): .* in 2.5 env steps"):
        check_finite(metrics, 512)
    assert all(json.loads(line)["diverged_env_steps"] == 0 for line in (finished_run / "metrics.jsonl").open())

    honest = PointGoals.step
    monkeypatch.setattr(PointGoals, "step", lambda self, state, action: (
        lambda new: new.replace(obs=new.obs * jnp.nan))(honest(self, state, action)))
    with pytest.raises(NonFiniteError, match=r"physics diverged at step 256 \(seed 0\).*no checkpoint was written"):
        train(replace(TINY, total_steps=512), tmp_path / "run", QUIET)


def test_non_finite_loss_from_the_command_line_exits_3_with_one_line(tmp_path, capsys):
    # The command's main in-process (the SIGINT test above runs the real process): TINY's shapes,
    # so its programs are the ones this module has compiled already; reward scaling is a leaf.
    from o2v_jax.train import main

    code = main(["--env", "point_goals", "--total-steps", "1024", "--num-envs", "8", "--unroll-length", "16",
                 "--num-minibatches", "2", "--iterations-per-chunk", "2", "--num-seeds", "2", "--reward-scaling",
                 "1e30", "--no-progress", "--no-tensorboard", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 3, err
    assert "error: non-finite" in err and "at step 256" in err and err.strip().count("\n") == 0


def test_tensorboard_events_are_written_beside_metrics(finished_run):
    events = list(finished_run.glob("events.out.tfevents.*"))
    assert events and events[0].stat().st_size > 100
    from tensorboardX.proto import event_pb2  # read the records back, independent of our writer

    import struct

    data = events[0].read_bytes()
    tags, pos = set(), 0
    while pos < len(data):
        (length,) = struct.unpack("<Q", data[pos:pos + 8])
        event = event_pb2.Event.FromString(data[pos + 12:pos + 12 + length])
        tags |= {v.tag for v in event.summary.value}
        pos += 12 + length + 4
    assert {"episode_return", "loss", "option_entropy"} <= tags


def test_a_second_stop_signal_stops_a_long_chunk_at_once_and_keeps_the_last_checkpoint(tmp_path):
    """Two chunks of 164k steps (~6 s each on 2 cores); a Ctrl-C, then a SIGTERM (a second of
    either stops at once: one real process checks both handlers) early in the second chunk must
    end the process long before that chunk could finish. The in-process test below checks two
    of the same signal."""
    out = tmp_path / "run"
    args = ["--env", "point_goals", "--total-steps", "327680", "--num-envs", "64", "--unroll-length", "16",
            "--num-minibatches", "2", "--num-epochs", "1", "--iterations-per-chunk", "160", "--no-progress",
            "--no-tensorboard", "--compile-cache", "off", "--out", str(out)]
    proc, metrics, deadline = start_training_until_logged(args, out, lines=1)
    first_chunk_s = 163_840 / json.loads(metrics.read_text().splitlines()[0])["sps"]
    while time.time() < deadline and checkpoint.available_steps(out) != [163_840]:
        time.sleep(0.1)
    # The loop checks for a stop right after writing that checkpoint: a signal sent the moment it
    # appears can end the run there, gracefully, with the second signal landing in the teardown
    # (CI saw exit -2 so). Waiting a fifth of a chunk puts the first signal in the second chunk.
    time.sleep(0.2 * first_chunk_s)
    proc.send_signal(signal.SIGINT)
    time.sleep(0.5)
    t_second = time.time()
    stop = signal.SIGTERM
    proc.send_signal(stop)
    _, stderr = proc.communicate(timeout=120)
    stopped_after_s = time.time() - t_second
    assert proc.returncode == 128 + stop, stderr
    assert f"stopped at once by a second {stop.name}" in stderr and f"--resume {out}" in stderr, stderr
    assert stopped_after_s < 0.5 * first_chunk_s, (stopped_after_s, first_chunk_s)
    assert checkpoint.available_steps(out) == [163_840]  # the first chunk's, intact
    assert metrics.read_text().count("\n") == 1


def test_a_repeated_stop_signal_stops_the_loop_at_once_but_waits_for_the_files_to_close():
    """In the loop a second signal raises StopAtOnce; once the loop is over (its checkpoint
    written) the close of the loggers and checkpoint manager runs with the signals still caught,
    so a signal then cuts nothing (it used to meet Python's own handlers there: a KeyboardInterrupt)."""
    import threading

    from o2v_jax import run

    assert threading.current_thread() is threading.main_thread()  # else no handler is installed
    before = signal.getsignal(signal.SIGINT)
    # raise_signal, not os.kill: the process has XLA's threads, and a signal sent to the process
    # may reach one of them and be handled by the main thread only some bytecodes later;
    # raise_signal runs the handler before it returns.
    seen = {}

    def teardown():
        try:
            signal.raise_signal(signal.SIGINT)  # a third signal, while the files close
            seen["closed"] = True
        except KeyboardInterrupt:
            seen["cut"] = True

    with pytest.raises(run.StopAtOnce):
        with run._catch_stop_signals(teardown) as stop:
            signal.raise_signal(signal.SIGINT)  # the first only asks the loop to stop
            assert stop.signum == signal.SIGINT
            signal.raise_signal(signal.SIGINT)  # the second, mid-chunk: at once
            seen["not stopped"] = True
    assert seen == {"closed": True}, seen
    assert signal.getsignal(signal.SIGINT) is before  # restored after the teardown


def test_stop_signals_while_a_complete_runs_results_are_written_cut_nothing(tmp_path, monkeypatch):
    # The results (params.msgpack, summary.json) are written with the signals still caught, as the
    # close: two Ctrl-Cs there used to meet Python's own handler (a KeyboardInterrupt, no summary).
    from o2v_jax import run

    honest = run.provenance.versions

    def versions_with_two_signals():
        signal.raise_signal(signal.SIGINT)
        signal.raise_signal(signal.SIGINT)  # a second would stop a running loop at once
        return honest()

    monkeypatch.setattr(run.provenance, "versions", versions_with_two_signals)
    out = tmp_path / "run"
    try:
        summary = train(replace(TINY, total_steps=512), out, QUIET)
    except KeyboardInterrupt:  # let through, it would end pytest's whole session
        pytest.fail("a stop signal while the results were written cut the run")
    assert summary["steps"] == 512 and json.loads((out / "summary.json").read_text())["steps"] == 512
    assert (out / "params.msgpack").stat().st_size > 0 and checkpoint.available_steps(out)[-1] == 512


def run_command_in_a_process(body: str, timeout=120):
    """`o2v_jax.train.run_command(main)` as a command's process runs it; `body` defines main."""
    script = "import atexit, os, signal, sys, threading, time\nfrom o2v_jax.train import run_command\n" + body
    t0 = time.time()
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=timeout, env=CPU_ENV)
    return proc, time.time() - t0


@pytest.mark.parametrize("stop", [signal.SIGINT, signal.SIGTERM], ids=["sigint", "sigterm"])
def test_a_stop_signal_during_the_commands_teardown_exits_with_mains_code_at_once(stop):
    # Python's teardown after main has returned, where XLA's and orbax's threads are joined:
    # stood in for by an atexit hook that signals the process and then blocks.
    proc, took_s = run_command_in_a_process(
        f"atexit.register(lambda: (os.kill(os.getpid(), {int(stop)}), time.sleep(60)))\n"
        "def main():\n    print('written', flush=True)\n    return 7\n"
        "run_command(main)\n")
    assert proc.returncode == 7, (proc.returncode, proc.stderr)
    assert proc.stdout == "written\n" and "Traceback" not in proc.stderr and took_s < 50


def test_a_second_stop_signal_that_main_lets_through_exits_at_once_with_128_plus_signal():
    # An experiment script's main lets StopAtOnce through; a normal exit would then wait for the
    # chunk still running in XLA, stood in for by a thread that runs for a minute.
    proc, took_s = run_command_in_a_process(
        "from o2v_jax.run import StopAtOnce\n"
        "def main():\n    threading.Thread(target=time.sleep, args=(60,)).start()\n"
        "    raise StopAtOnce(signal.SIGTERM)\n"
        "run_command(main, '; the same command resumes it')\n")
    assert proc.returncode == 128 + signal.SIGTERM, (proc.returncode, proc.stderr)
    assert proc.stderr.strip() == ("stopped at once by a second SIGTERM; the chunk in flight is not saved, "
                                   "the earlier checkpoints are kept; the same command resumes it"), proc.stderr
    assert took_s < 50
