"""Host side of a run: output directory, compile, the chunk loop, logging (metrics.jsonl,
TensorBoard, optional W&B), progress, checkpoints, resume, signals and the non-finite guard."""

import contextlib
import json
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from o2v_jax import checkpoint, provenance, sharding
from o2v_jax.config import ConfigError, TrainConfig, to_dict, validate

# Metrics that are NaN by design when no episode finished inside a chunk.
MAY_BE_NAN = ("episode_return", "episode_length")


def seed_keys(config: TrainConfig) -> jax.Array:
    base = jax.random.PRNGKey(config.seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(config.first_seed + jnp.arange(config.num_seeds))


def _jsonable(value):
    value = float(value)
    return value if np.isfinite(value) else None


def log_record(config: TrainConfig, step: int, wall: float, sps: float, metrics: dict) -> dict:
    """One line of metrics.jsonl: seed-mean of every metric; returns per seed as well."""
    record = {"step": step, "wall_time_s": round(wall, 3), "sps": round(sps, 1)}
    for name, value in metrics.items():
        value = np.asarray(value)
        with np.errstate(all="ignore"):
            record[name] = _jsonable(np.nanmean(value)) if np.isfinite(value).any() else None
    record["episode_return_per_seed"] = [_jsonable(v) for v in np.asarray(metrics["episode_return"]).reshape(-1)]
    record["episode_count_per_seed"] = [int(v) for v in np.asarray(metrics["episode_count"]).reshape(-1)]
    return record


def _describe_networks(config: TrainConfig) -> str:
    """The network line of `describe`: only the sizes and inits that the algorithm has."""
    actor = f"{config.hidden}/{config.actor_activation or 'tanh'}"
    critic = f"critic={config.critic_hidden}/{config.critic_activation}"
    if config.algo == "o2v":
        return (f"options K={config.num_options} d={config.embed_dim} heads={config.num_heads} ff={config.ff_dim} "
                f"decoder={actor} {critic} init={config.o2v_init} detach_embeddings={config.detach_embeddings} "
                f"dropout={config.dropout}")
    policy = "tanh-gaussian" if config.squash_actions else "gaussian"
    if config.algo == "ppo":
        std = "state-dependent" if config.state_dependent_std else "parameter"
        return f"policy={actor} {policy} std={std} {critic} init={config.kernel_init}"
    return f"options K={config.num_options} actors={actor} {policy} {critic} init={config.kernel_init}"


def _time_limits(config: TrainConfig) -> str:
    if not config.bootstrap_truncation:
        return "terminal"
    return "dropped" if config.drop_truncated else "bootstrapped"


def _entropy_coefs(config: TrainConfig) -> str:
    # flat PPO's loss reads only the action coefficient; printing the option one would suggest it acts
    hp = config.hparams
    if config.algo == "ppo":
        return f"entropy={hp.action_entropy_coef}"
    return f"option_entropy={hp.option_entropy_coef} action_entropy={hp.action_entropy_coef}"


def describe(config: TrainConfig, num_devices: int = 1) -> str:
    hp = config.hparams
    hosts = f" processes={jax.process_count()}" if jax.process_count() > 1 else ""
    own = lambda n: n or "env's"
    physics = (f" solver={own(config.solver_iterations)}/{own(config.solver_ls_iterations)}"
               if config.solver_iterations or config.solver_ls_iterations else "")
    return (
        f"o2v_jax: algo={config.algo} env={config.env}{physics} device={jax.devices()[0].device_kind} "
        f"({jax.default_backend()}) devices={num_devices}{hosts}\n"
        f"  steps={config.steps_total:,} seeds={config.num_seeds} "
        f"num_envs={config.num_envs} unroll={config.unroll_length} batch={config.batch_size} "
        f"minibatch={config.minibatch_size} epochs={config.num_epochs} update={config.update_mode}\n"
        f"  {_describe_networks(config)}\n"
        f"  targets: advantage={config.advantage} gae_horizon={config.gae_horizon or config.unroll_length} "
        f"recompute={config.recompute_advantages} time_limits={_time_limits(config)} "
        f"obs_norm={config.normalize_observations} obs_clip={config.obs_clip} "
        f"normalizer_first={config.normalizer_first} refresh_resets={config.refresh_resets} "
        f"stagger_episodes={config.stagger_episodes} "
        f"adam_eps={config.adam_eps:g}\n"
        f"  lr={hp.learning_rate} clip={hp.clip_eps} discount={hp.discount} lambda={hp.gae_lambda} "
        f"reward_scaling={hp.reward_scaling} {_entropy_coefs(config)} max_grad_norm={hp.max_grad_norm}\n"
        f"  chunks={config.num_chunks} x {config.chunk_iterations} iterations "
        f"update_loop=carry:{config.update_carry},unroll:{config.update_unroll}"
    )


@dataclass(frozen=True)
class RunOptions:
    """How the host runs a config; none of it changes the maths."""

    progress: bool = True
    """A tqdm bar (else one line per log point)."""
    quiet: bool = False
    """Print nothing."""
    checkpoint_every: int = 0
    """Env steps per seed between checkpoints, rounded up to whole chunks; 0: about 10 per run."""
    keep_checkpoints: int = 3
    """How many of the latest checkpoints to keep."""
    resume: bool = False
    """Continue from the latest checkpoint in the output directory."""
    tensorboard: bool = True
    """Write TensorBoard event files beside metrics.jsonl."""
    wandb_project: str | None = None
    """Also log to this Weights & Biases project (needs `pip install wandb`)."""
    devices: int = 0
    """Devices to split the envs over (0: all; a multi-host run always uses all)."""


class NonFiniteError(RuntimeError):
    """A loss, gradient or parameter went NaN/inf; the state of that chunk was not saved."""


class RunInterrupted(RuntimeError):
    """SIGINT/SIGTERM: the chunk in flight finished and a checkpoint was written."""

    def __init__(self, signum: int, step: int, out_dir: Path):
        self.signum, self.step, self.out_dir = signum, step, out_dir
        name = signal.Signals(signum).name
        super().__init__(f"{name} at step {step:,}: checkpoint written; resume with: "
                         f"python -m o2v_jax.train --resume {out_dir}")

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


class StopAtOnce(KeyboardInterrupt):
    """A second SIGINT/SIGTERM: stop now, the chunk in flight unsaved, earlier checkpoints kept."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


class _StopFlag:
    """First SIGINT/SIGTERM asks the loop to stop after the chunk in flight; a second one of
    either raises StopAtOnce, the chunk in flight unsaved (`sharding.wait_ready` lets it arrive
    mid-chunk). A scheduler's repeated SIGTERM before its SIGKILL then ends the run cleanly."""

    finishing = False  # the loop is over, however it ended: only files are left to write and close

    def __init__(self):
        self.signum = None

    def handler(self, signum, frame):
        if self.signum is not None and not self.finishing:
            raise StopAtOnce(signum)
        self.signum = self.signum or signum


@contextlib.contextmanager
def _catch_stop_signals(teardown=lambda: None):
    """While the loop runs, a first stop signal asks it to stop and a second stops it at once
    (_StopFlag); once it is over, however it ended, `teardown` runs with the signals still caught,
    so one then waits for the files to close (well under a second) instead of cutting the close
    with a KeyboardInterrupt."""
    flag = _StopFlag()
    # signal.signal works only in the main thread (a notebook's worker thread keeps Python's handlers).
    if threading.current_thread() is threading.main_thread():
        old = {s: signal.signal(s, flag.handler) for s in (signal.SIGINT, signal.SIGTERM)}
    else:
        old = {}
    try:
        yield flag
    finally:
        flag.finishing = True
        try:
            teardown()
        finally:
            for s, h in old.items():
                signal.signal(s, h)


def check_finite(metrics: dict, step: int) -> None:
    """Raise NonFiniteError naming the first non-finite metric (and seed) of a chunk; a diverged
    simulation first, since it makes every other metric non-finite."""
    diverged = np.asarray(metrics.get("diverged_env_steps", 0.0)).reshape(-1)
    bad = np.flatnonzero(~(diverged == 0))
    if bad.size:
        raise NonFiniteError(f"the physics diverged at step {step:,} (seed {int(bad[0])}): non-finite observations "
                             f"in {float(diverged[bad[0]]):.3g} env steps per iteration (a solver budget below the "
                             f"env's own, --solver-iterations / --solver-ls-iterations, is one cause)")
    for name, value in metrics.items():
        if name in MAY_BE_NAN:
            continue
        value = np.asarray(value).reshape(-1)
        bad = np.flatnonzero(~np.isfinite(value) | ((name == "params_finite") & (value < 1)))
        if bad.size:
            what = "parameters" if name == "params_finite" else name
            raise NonFiniteError(f"non-finite {what} at step {step:,} (seed {int(bad[0])})")


class _Loggers:
    """metrics.jsonl (always), TensorBoard and W&B (when asked)."""

    def __init__(self, out: Path, config: TrainConfig, options: RunOptions, keep_until_step: int | None,
                 write: bool = True):
        path = out / "metrics.jsonl"
        if not write:  # not process 0 of a multi-host run
            path = Path(os.devnull)
        elif keep_until_step is not None and path.exists():
            # Records past the checkpoint belong to chunks the resumed run does again.
            kept = [line for line in path.read_text().splitlines()
                    if line.strip() and json.loads(line)["step"] <= keep_until_step]
            path.write_text("".join(line + "\n" for line in kept))
        self.jsonl = open(path, "a" if keep_until_step is not None else "w")
        self.tb = None
        if options.tensorboard:
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(logdir=str(out), flush_secs=30)
        self.wandb = None
        if options.wandb_project:
            import wandb

            self.wandb = wandb.init(project=options.wandb_project, name=out.name, dir=str(out),
                                    config=to_dict(config), resume="allow")

    def write(self, record: dict) -> None:
        self.jsonl.write(json.dumps(record) + "\n")
        self.jsonl.flush()
        scalars = {k: v for k, v in record.items() if isinstance(v, (int, float)) and k != "step"}
        if self.tb is not None:
            for name, value in scalars.items():
                self.tb.add_scalar(name, value, record["step"])
            self.tb.flush()
        if self.wandb is not None:
            self.wandb.log(scalars, step=record["step"])

    def close(self) -> None:
        self.jsonl.close()
        if self.tb is not None:
            self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()


def _second_task_trainer(config: TrainConfig, mesh, abstract):
    """The trainer of a transfer run's second task, or a ConfigError if its train state is not
    shaped like the first task's (another body)."""
    from o2v_jax.engine import make_train

    second = replace(config, env=config.transfer_env, transfer_env="", transfer_at=0,
                     freeze_embeddings_on_transfer=False)
    frozen = ("option_embeddings",) if config.freeze_embeddings_on_transfer else ()
    trainer = make_train(second, mesh=mesh, frozen=frozen)
    other = jax.eval_shape(jax.vmap(trainer.init), seed_keys(config))
    describe_leaves = lambda tree: [(k, x.shape, x.dtype) for k, x in zip(checkpoint.leaf_paths(tree), jax.tree.leaves(tree))]
    mine, theirs = describe_leaves(abstract), describe_leaves(other)
    if mine != theirs:
        diff = next((a, b) for a, b in zip(mine + [None], theirs + [None]) if a != b)
        raise ConfigError(f"cannot transfer {config.env} -> {config.transfer_env}: their train states differ "
                          f"({diff[0]} vs {diff[1]}); the tasks need the same body (observation and action sizes)")
    return trainer


def check_options(options: RunOptions) -> None:
    if options.checkpoint_every < 0 or options.keep_checkpoints < 1:
        raise ConfigError("checkpoint_every must be >= 0 and keep_checkpoints >= 1")
    if options.wandb_project:
        try:
            import wandb  # noqa: F401
        except ImportError:
            raise ConfigError("--wandb needs the wandb package: pip install wandb") from None


class _HostSteps:
    """The jitted steps the host runs around the chunks. One executable resets the envs for
    `init`, for every refresh of the auto-reset's initial states after a chunk and for a task
    switch, so the physics' reset compiles once per task (and never inside the chunk)."""

    def __init__(self, trainer, shardings, mesh):
        replicated = sharding.replicated(mesh)
        self._env_keys = jax.jit(jax.vmap(trainer.env_key), out_shardings=replicated)
        self._reset_keys = jax.jit(jax.vmap(trainer.reset_key), out_shardings=replicated)
        self._reset = jax.jit(jax.vmap(trainer.env.reset), out_shardings=shardings.env_state)
        self._init = jax.jit(jax.vmap(trainer.init_with_envs), out_shardings=shardings)
        self._refresh = jax.jit(jax.vmap(trainer.refresh_resets), out_shardings=shardings)
        self._switch = jax.jit(jax.vmap(trainer.switch_task), out_shardings=shardings)

    def init(self, keys):
        return self._init(keys, self._reset(self._env_keys(keys)))

    def refresh(self, state):
        return self._refresh(state, self._reset(self._reset_keys(state)))

    def switch_task(self, state):
        return self._switch(state, self._reset(self._reset_keys(state)))


def written_config(config: TrainConfig) -> TrainConfig:
    """The config as a run writes it to config.json: with the chunk size resolved, so a resume
    with more total_steps keeps it."""
    return replace(config, iterations_per_chunk=config.chunk_iterations)


def train(config: TrainConfig, out_dir: str | os.PathLike, options: RunOptions = RunOptions()) -> dict:
    """Run `config` to completion (or from the last checkpoint, with options.resume)."""
    from o2v_jax.engine import make_train

    validate(config)
    check_options(options)
    num_devices = sharding.check_devices(config, options.devices)
    out = Path(out_dir).absolute()
    main = sharding.is_main_process()  # only process 0 logs and writes files beside the checkpoints
    say = (lambda *a: None) if options.quiet or not main else (lambda *a: print(*a, flush=True))
    mesh = sharding.make_mesh(num_devices)
    trainer = make_train(config, mesh=mesh)
    keys = seed_keys(config)
    abstract = jax.eval_shape(jax.vmap(trainer.init), keys)
    shardings = sharding.state_shardings(abstract, mesh, config.num_envs)
    second_trainer = _second_task_trainer(config, mesh, abstract) if config.transfer_env else None

    host = {"step": 0, "chunk": 0, "wall_time_s": 0.0}
    host_steps = _HostSteps(trainer, shardings, mesh)
    t_start = time.perf_counter()
    if options.resume:
        state, host = checkpoint.restore(out, abstract, shardings=shardings)  # a CheckpointError before any compile
        say(describe(config, num_devices))
        say(f"  resumed from step {host['step']:,} (chunk {host['chunk']})")
    else:
        out.mkdir(parents=True, exist_ok=True)
        if checkpoint.available_steps(out):
            raise ConfigError(f"{str(out)!r} already holds checkpoints: pass --resume {out} or another --out")
        if main:
            (out / "config.json").write_text(json.dumps(to_dict(written_config(config)), indent=2))
        say(describe(config, num_devices))
        state = host_steps.init(keys)
        jax.block_until_ready(state)
    t_init = time.perf_counter() - t_start
    # Ahead-of-time compile: timed apart, and a state whose types drifted is refused rather
    # than silently traced again.
    t0 = time.perf_counter()
    donate = () if jax.default_backend() == "cpu" else (0,)  # CPU cannot donate buffers
    compile_chunk = lambda tr: jax.jit(jax.vmap(tr.train_chunk), in_shardings=(shardings,),
                                       out_shardings=(shardings, sharding.replicated(mesh)),
                                       donate_argnums=donate).lower(state).compile()
    steps_per_chunk = config.chunk_iterations * config.steps_per_iteration
    switch_chunk = config.switch_chunk
    on_second_task = switch_chunk is not None and host["chunk"] >= switch_chunk
    chunk = compile_chunk(second_trainer if on_second_task else trainer)
    if on_second_task:
        host_steps = _HostSteps(second_trainer, shardings, mesh)
    t_compile = time.perf_counter() - t0
    say(f"  init {t_init:.1f}s (includes its compile), train-chunk compile {t_compile:.1f}s")

    total = config.num_chunks * steps_per_chunk
    if options.checkpoint_every > 0:
        checkpoint_chunks = math.ceil(options.checkpoint_every / steps_per_chunk)
    else:
        checkpoint_chunks = max(1, config.num_chunks // 10)
    manager = checkpoint.make_manager(out, options.keep_checkpoints)
    loggers = _Loggers(out, config, options if main else replace(options, tensorboard=False, wandb_project=None),
                       keep_until_step=host["step"] if options.resume else None, write=main)
    bar = None
    if options.progress and not options.quiet and main:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=host["step"], unit="step", unit_scale=True, dynamic_ncols=True,
                   file=sys.stderr)
    wall_before = host["wall_time_s"]
    if host["chunk"] >= config.num_chunks:
        say(f"  the run is already complete at step {host['step']:,}; pass a larger --total-steps to train on")
    t_train = time.perf_counter()
    first_chunk = host["chunk"]
    last_record = task1_record = None

    def write_results() -> dict:
        """params.msgpack and summary.json of the complete run."""
        train_time = time.perf_counter() - t_train
        chunks_run = config.num_chunks - first_chunk
        policy = sharding.to_host({"params": state.params, "obs_stats": state.obs_stats})
        if main:
            (out / "params.msgpack").write_bytes(serialization.to_bytes(policy))
        summary = {
            "env": config.env, "algo": config.algo, "device": jax.devices()[0].device_kind,
            "steps": total, "num_seeds": config.num_seeds, "resumed_from_step": first_chunk * steps_per_chunk,
            "wall_time_s": round(wall_before + time.perf_counter() - t_start, 2),
            "num_devices": num_devices, "num_processes": jax.process_count(), "init_s": round(t_init, 2), "compile_s": round(t_compile, 2), "train_s": round(train_time, 2),
            "sps_train": round(chunks_run * steps_per_chunk * config.num_seeds / max(train_time, 1e-9), 1),
            "final_episode_return": None if last_record is None else last_record["episode_return"],
            "final_episode_return_per_seed": None if last_record is None else last_record["episode_return_per_seed"],
            "jax_version": jax.__version__, "versions": provenance.versions(), "host": provenance.host(),
        }
        if second_trainer is not None:
            summary["transfer"] = {"task1": config.env, "task2": config.transfer_env, "switch_step": config.switch_step,
                                   "task1_final_return": None if task1_record is None else task1_record["episode_return"],
                                   "task1_final_return_per_seed": None if task1_record is None
                                   else task1_record["episode_return_per_seed"]}
        if main:
            (out / "summary.json").write_text(json.dumps(summary, indent=2))
        return summary

    def close_outputs():
        if bar is not None:
            bar.close()
        loggers.close()
        manager.close()

    try:
        with _catch_stop_signals(close_outputs) as stop:
            for c in range(first_chunk, config.num_chunks):
                if c == switch_chunk and not on_second_task:
                    t_switch = time.perf_counter()
                    host_steps = _HostSteps(second_trainer, shardings, mesh)
                    state = host_steps.switch_task(state)
                    chunk, on_second_task = compile_chunk(second_trainer), True
                    say(f"  step {c * steps_per_chunk:,}: switched to {config.transfer_env} "
                        f"(compile {time.perf_counter() - t_switch:.1f}s)")
                t_chunk = time.perf_counter()
                state, metrics = chunk(state)
                state = host_steps.refresh(state)
                sharding.wait_ready(metrics)
                metrics = sharding.to_host(metrics)
                now = time.perf_counter()
                step = (c + 1) * steps_per_chunk
                sps = steps_per_chunk * config.num_seeds / (now - t_chunk)
                wall = wall_before + now - t_start
                last_record = log_record(config, step, wall, sps, metrics)
                if second_trainer is not None:
                    last_record["task"] = config.transfer_env if on_second_task else config.env
                    if not on_second_task:
                        task1_record = last_record
                loggers.write(last_record)
                check_finite(metrics, step)
                host = {"step": step, "chunk": c + 1, "wall_time_s": round(wall, 3)}
                last = c + 1 == config.num_chunks
                if last or stop.signum is not None or (c + 1) % checkpoint_chunks == 0:
                    checkpoint.save(manager, step, state, host)
                if bar is not None:
                    ret = last_record["episode_return"]
                    bar.set_postfix(sps=f"{sps:,.0f}", ret="n/a" if ret is None else f"{ret:.1f}", refresh=False)
                    bar.update(steps_per_chunk)
                elif not options.quiet:
                    say(f"  step {step:>12,}  sps {sps:>10,.0f}  return {last_record['episode_return']}")
                if stop.signum is not None and not last:
                    raise RunInterrupted(stop.signum, step, out)
            # The run is complete: a signal from here on waits for its results to be written
            # (milliseconds) rather than cutting them, as during the close.
            stop.finishing = True
            summary = write_results()
    except NonFiniteError as err:
        saved = checkpoint.available_steps(out)
        where = f"last good checkpoint: step {saved[-1]:,} in {out}" if saved else "no checkpoint was written"
        raise NonFiniteError(f"{err}; {where}") from None
    say(f"done: {json.dumps(summary)}")
    return summary
