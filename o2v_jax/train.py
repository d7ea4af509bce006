"""`python -m o2v_jax.train --env ant`: train Option2Vec on an MJX task.

Defaults come from `o2v_jax.presets` for the env and the device (a minutes-long run on a CPU,
Brax scale on a GPU); every flag given overrides its preset value.
"""

import argparse
import os
import signal
import sys
import time
from dataclasses import replace
from typing import Callable, NoReturn

from o2v_jax.config import ACTIVATIONS, ADVANTAGES, KERNEL_INITS, O2V_INITS, UPDATE_MODES, ConfigError, TrainConfig, validate

# flag -> TrainConfig field (None: same name with dashes)
_CONFIG_FLAGS = {
    "total_steps": int, "num_envs": int, "unroll_length": int, "num_epochs": int, "num_minibatches": int,
    "episode_length": int, "action_repeat": int, "num_options": int, "embed_dim": int, "num_heads": int,
    "ff_dim": int, "dropout": float, "iterations_per_chunk": int, "seed": int, "num_seeds": int, "first_seed": int,
    "gae_horizon": int, "max_action_std": float, "obs_clip": float, "solver_iterations": int,
    "solver_ls_iterations": int, "update_unroll": int,
}
# flags with choices that set the TrainConfig field of the same name
_CHOICE_FLAGS = ("critic_activation", "actor_activation", "kernel_init", "o2v_init", "update_mode", "advantage")
# store_true flags: the config field each one sets, and to what.
_SWITCHES = {"squash_actions": ("squash_actions", True), "critic_pass": ("critic_pass", True),
             "no_detach_embeddings": ("detach_embeddings", False),
             "no_bootstrap_truncation": ("bootstrap_truncation", False),
             "no_normalize_observations": ("normalize_observations", False),
             "step_metrics": ("step_metrics", True)}
_HPARAM_FLAGS = {
    "lr": "learning_rate", "clip_eps": "clip_eps", "discount": "discount", "gae_lambda": "gae_lambda",
    "option_entropy": "option_entropy_coef", "action_entropy": "action_entropy_coef",
    "value_coef": "value_coef", "max_grad_norm": "max_grad_norm", "reward_scaling": "reward_scaling",
    "termination_reg": "termination_reg",
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m o2v_jax.train", description=__doc__.splitlines()[0])
    p.add_argument("--env", default=None, help="environment name (default: ant)")
    p.add_argument("--algo", default=None, help="o2v (default), ppo, dac, ppoc or ahp")
    p.add_argument("--preset", choices=("auto", "cpu", "gpu", "brax"), default="auto",
                   help="default settings family; auto picks cpu or gpu by the JAX backend; brax: Brax's own "
                        "PPO settings and networks (algo ppo)")
    p.add_argument("--out", default=None, help="run directory (default: runs/ENV-ALGO-TIME)")
    for name, typ in _CONFIG_FLAGS.items():
        p.add_argument("--" + name.replace("_", "-"), type=typ, default=None)
    for flag in _HPARAM_FLAGS:
        p.add_argument("--" + flag.replace("_", "-"), type=float, default=None)
    p.add_argument("--hidden", default=None, help="decoder hidden widths, comma-separated, e.g. 64,64")
    p.add_argument("--critic-hidden", default=None, help="critic hidden widths, comma-separated")
    p.add_argument("--critic-activation", choices=ACTIVATIONS, default=None)
    p.add_argument("--actor-activation", choices=ACTIVATIONS, default=None,
                   help="policy activation (default tanh, o2v's decoder too; the authors' o2v decoder used relu)")
    p.add_argument("--squash-actions", action="store_true", help="baselines: Brax's tanh-Gaussian policy")
    p.add_argument("--kernel-init", choices=KERNEL_INITS, default=None, help="baselines' MLP weight init")
    p.add_argument("--o2v-init", choices=O2V_INITS, default=None,
                   help="o2v's decoder, critic and option heads: the baselines' orthogonal (default) or Flax's lecun_normal")
    p.add_argument("--update-mode", choices=UPDATE_MODES, default=None)
    p.add_argument("--critic-pass", action="store_true",
                   help="ppo: a value-loss-only pass before each PPO pass (a one-option O2V's option pass)")
    p.add_argument("--no-detach-embeddings", action="store_true", help="let decoder/critic gradients reach the embeddings")
    p.add_argument("--no-bootstrap-truncation", action="store_true", help="treat time limits as terminal (authors)")
    p.add_argument("--no-normalize-observations", action="store_true")
    p.add_argument("--step-metrics", action="store_true",
                   help="losses, KL, clip fractions as means over every minibatch step (slower) instead of "
                        "once after each update")
    p.add_argument("--recompute-advantages", action=argparse.BooleanOptionalAction, default=None,
                   help="recompute GAE targets with the current parameters at every minibatch step over "
                        "--gae-horizon segments, as Brax PPO does (default: on for --preset brax, else off)")
    p.add_argument("--advantage", choices=ADVANTAGES, default=None,
                   help="ppo's policy advantage: GAE's G_t - V_t, or Brax PPO's r_t + gamma G_{t+1} - V_t "
                        "(default: brax for --preset brax, else gae)")
    p.add_argument("--normalizer-first", action=argparse.BooleanOptionalAction, default=None,
                   help="update the observation normaliser before the update, as Brax PPO does "
                        "(default: on for --preset brax, else after)")
    p.add_argument("--drop-truncated", action=argparse.BooleanOptionalAction, default=None,
                   help="ppo: time-limit steps train nothing, as Brax PPO's truncation mask does "
                        "(default: on for --preset brax, else off: they bootstrap from the final observation)")
    p.add_argument("--refresh-resets", action=argparse.BooleanOptionalAction, default=None,
                   help="fresh initial states for the envs after every chunk (default: on; off for --preset "
                        "brax, whose AutoResetWrapper keeps each env's first)")
    p.add_argument("--stagger-episodes", action=argparse.BooleanOptionalAction, default=None,
                   help="start each env's first episode at a random step of its time limit, so many envs' "
                        "fixed-length episodes do not all end on one step (default: off; on in the paper "
                        "protocol above 100 envs per seed)")
    p.add_argument("--no-progress", action="store_true", help="plain log lines instead of a progress bar")
    p.add_argument("--compile-cache", default=None, metavar="DIR",
                   help="persistent XLA compilation cache, so a rerun or a resume of the same configuration "
                        "loads its programs instead of compiling them (default: $JAX_COMPILATION_CACHE_DIR, "
                        f"else {DEFAULT_COMPILE_CACHE}; 'off' disables it)")
    g = p.add_argument_group("checkpoints and logging")
    g.add_argument("--resume", metavar="RUN_DIR", default=None,
                   help="continue RUN_DIR from its latest checkpoint (only --total-steps may change)")
    g.add_argument("--checkpoint-every", type=int, default=0, metavar="STEPS",
                   help="env steps per seed between checkpoints, rounded up to whole chunks (0: ~10 per run)")
    g.add_argument("--keep-checkpoints", type=int, default=3, metavar="N", help="checkpoints kept (default 3)")
    g.add_argument("--no-tensorboard", action="store_true", help="no TensorBoard event files")
    g.add_argument("--wandb", metavar="PROJECT", default=None, help="also log to this Weights & Biases project")
    t = p.add_argument_group("transfer")
    t.add_argument("--transfer", default=None, metavar="PAIR",
                   help="one of the paper's DM Control pairs (cartpole, reacher, cheetah, fish, walker1, walker2): "
                        "task 1 for --transfer-at steps (default 1M), then task 2 (default total 2M)")
    t.add_argument("--transfer-env", default=None, metavar="ENV", help="switch to this env after --transfer-at steps")
    t.add_argument("--transfer-at", type=int, default=None, metavar="STEPS", help="steps per seed on the first task")
    t.add_argument("--freeze-embeddings", action="store_true", help="no option-embedding updates after the switch")
    d = p.add_argument_group("devices and hosts")
    d.add_argument("--devices", type=int, default=0, metavar="N",
                   help="split the envs over the first N devices (default 0: all)")
    d.add_argument("--coordinator-address", default=None, metavar="HOST:PORT",
                   help="multi-host: process 0's address (or JAX_COORDINATOR_ADDRESS)")
    d.add_argument("--num-processes", type=int, default=None, help="multi-host: processes (or JAX_NUM_PROCESSES)")
    d.add_argument("--process-id", type=int, default=None, help="multi-host: this process (or JAX_PROCESS_ID)")
    return p


DEFAULT_COMPILE_CACHE = "~/.cache/o2v_jax/xla"


def compile_cache_dir(flag: str | None, environ=os.environ) -> str | None:
    """Where compiled programs persist: the flag, else JAX's own variable, else our default;
    None for 'off'."""
    if flag is not None:
        return None if flag == "off" else os.path.expanduser(flag)
    return environ.get("JAX_COMPILATION_CACHE_DIR") or os.path.expanduser(DEFAULT_COMPILE_CACHE)


def _changes_from_args(args: argparse.Namespace) -> tuple[dict, dict]:
    """(TrainConfig fields, HParams fields) that the command line sets explicitly."""
    changes = {name: getattr(args, name) for name in _CONFIG_FLAGS if getattr(args, name) is not None}
    for name in ("env", "algo"):
        if getattr(args, name) is not None:
            changes[name] = getattr(args, name)
    for name in ("hidden", "critic_hidden"):
        text = getattr(args, name)
        if text is not None:
            try:
                changes[name] = tuple(int(h) for h in text.split(","))
            except ValueError:
                flag = "--" + name.replace("_", "-")
                raise ConfigError(f"{flag} must be comma-separated integers, got {text!r}") from None
    for name in _CHOICE_FLAGS:
        if getattr(args, name) is not None:
            changes[name] = getattr(args, name)
    for flag, (field, value) in _SWITCHES.items():
        if getattr(args, flag):
            changes[field] = value
    if args.recompute_advantages is not None:
        changes["recompute_advantages"] = args.recompute_advantages
    for field in ("normalizer_first", "refresh_resets", "drop_truncated", "stagger_episodes"):
        if getattr(args, field) is not None:
            changes[field] = getattr(args, field)
    if args.transfer is not None:
        from o2v_jax.envs.dmc import TRANSFER_PAIRS

        if args.transfer not in TRANSFER_PAIRS:
            raise ConfigError(f"unknown transfer pair {args.transfer!r}; valid: {', '.join(TRANSFER_PAIRS)}")
        if args.env is not None or args.transfer_env is not None:
            raise ConfigError("--transfer names both tasks: leave out --env and --transfer-env")
        changes["env"], changes["transfer_env"] = TRANSFER_PAIRS[args.transfer]
        changes.setdefault("total_steps", 2_000_000)
        changes["transfer_at"] = 1_000_000
    if args.transfer_env is not None:
        changes["transfer_env"] = args.transfer_env  # switching halfway unless --transfer-at says otherwise
    if args.transfer_at is not None:
        changes["transfer_at"] = args.transfer_at
    if args.freeze_embeddings:
        changes["freeze_embeddings_on_transfer"] = True
    hp = {field: getattr(args, flag) for flag, field in _HPARAM_FLAGS.items() if getattr(args, flag) is not None}
    return changes, hp


def config_from_args(args: argparse.Namespace, accelerator: bool) -> TrainConfig:
    from o2v_jax.envs import ENV_NAMES
    from o2v_jax.envs.dmc import TRANSFER_PAIRS
    from o2v_jax import presets
    from o2v_jax.presets import preset

    env = args.env or TRANSFER_PAIRS.get(args.transfer, ("ant",))[0]
    if env not in ENV_NAMES:  # before the preset lookup, so the message lists the choices
        raise ConfigError(f"unknown env {env!r}; valid: {', '.join(ENV_NAMES)}")
    if args.preset == "brax":
        if args.algo == "o2v":
            raise ConfigError("--preset brax is Brax's PPO networks for the baselines (ppo, dac, ppoc, ahp); "
                              "for o2v use --preset gpu")
        config = presets.brax_ppo(env, args.algo or "ppo")
    else:
        use_gpu = accelerator if args.preset == "auto" else args.preset == "gpu"
        config = preset(env, use_gpu)
        config = replace(config, algo=args.algo or config.algo)
    changes, hp = _changes_from_args(args)
    config = replace(config, **changes, hparams=replace(config.hparams, **hp))
    if config.transfer_env and not config.transfer_at:
        config = replace(config, transfer_at=config.total_steps // 2)
    validate(config)
    return config


# What a resumed run may change: how long it trains.
RESUMABLE_CHANGES = ("total_steps",)


def resume_config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The checkpointed run's config with the allowed changes; contradictions are errors."""
    from o2v_jax import checkpoint

    run_dir = args.resume
    if args.out is not None and os.path.abspath(args.out) != os.path.abspath(run_dir):
        raise ConfigError("--out and --resume name different directories; a resumed run writes where it began")
    config = checkpoint.load_resumable_config(run_dir)
    changes, hp = _changes_from_args(args)
    for name, value in list(changes.items()) + [("hparams." + k, v) for k, v in hp.items()]:
        if name in RESUMABLE_CHANGES:
            continue
        old = getattr(config.hparams, name[8:]) if name.startswith("hparams.") else getattr(config, name)
        if old != value:
            short = name.split(".")[-1]
            flag = "--" + {v: k for k, v in _HPARAM_FLAGS.items()}.get(short, short).replace("_", "-")
            raise ConfigError(f"{flag} {value} contradicts the checkpoint ({name}={old}); a resumed run may "
                              f"change only --total-steps")
    config = replace(config, **{k: v for k, v in changes.items() if k in RESUMABLE_CHANGES})
    validate(config)
    return config


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from o2v_jax.xla_setup import run_envs, serialise_cpu_lapack_for

    if args.resume:
        envs = run_envs([args.resume])
    elif args.transfer:
        from o2v_jax.envs.dmc import TRANSFER_PAIRS

        envs = list(TRANSFER_PAIRS.get(args.transfer, ()))  # an unknown pair is reported below
    else:
        envs = [args.env or "ant", args.transfer_env or ""]
    serialise_cpu_lapack_for(envs)
    import jax

    cache = compile_cache_dir(args.compile_cache)
    if cache is None:
        jax.config.update("jax_enable_compilation_cache", False)
    else:
        # A chunk takes 30-40 s to compile on a GPU (ant); reruns and resumes load it in seconds.
        jax.config.update("jax_compilation_cache_dir", cache)

    from o2v_jax import sharding
    from o2v_jax.run import NonFiniteError, RunInterrupted, RunOptions, StopAtOnce, check_options, train

    try:  # before anything asks JAX about devices
        distributed = sharding.initialize_distributed(args.coordinator_address, args.num_processes, args.process_id)
        if distributed and not (args.out or args.resume):
            raise ConfigError("a multi-host run needs --out (every process must write to the same directory)")
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    accelerator = jax.default_backend() != "cpu"
    options = RunOptions(progress=not args.no_progress, checkpoint_every=args.checkpoint_every,
                         keep_checkpoints=args.keep_checkpoints, resume=args.resume is not None,
                         tensorboard=not args.no_tensorboard, wandb_project=args.wandb, devices=args.devices)
    out = None
    try:
        config = resume_config_from_args(args) if args.resume else config_from_args(args, accelerator)
        check_options(options)
        out = args.resume or args.out or f"runs/{config.env}-{config.algo}-{time.strftime('%Y%m%d-%H%M%S')}"
        train(config, out, options)
    except ConfigError as err:  # bad input, caught before any compile
        print(f"error: {err}", file=sys.stderr)
        return 2
    except NonFiniteError as err:
        print(f"error: {err}", file=sys.stderr)
        return 3
    except RunInterrupted as err:
        print(str(err), file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt as err:  # the second Ctrl-C or SIGTERM (StopAtOnce), or a Ctrl-C outside the loop
        resume = f"; resume with: python -m o2v_jax.train --resume {out}" if out else ""
        _stopped_at_once(err.signum if isinstance(err, StopAtOnce) else None, resume)
    return 0


def run_command(main: Callable[[], int], resume_hint: str = "") -> NoReturn:
    """End a command's own process with `main`'s exit code. A second stop signal that `main`
    lets through (StopAtOnce) exits at once with 128 + signal, since a normal exit would wait for
    the chunk still running in XLA (minutes on a CPU); and a signal during Python's teardown,
    which joins XLA's and orbax's threads and can take seconds, exits at once with main's code
    rather than a traceback and -2/-15: what the run wrote is complete by then."""
    from o2v_jax.run import StopAtOnce

    try:
        code = main()
    except StopAtOnce as err:
        _stopped_at_once(err.signum, resume_hint)

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda signum, frame: _exit_now(code))
    sys.exit(code)


def _stopped_at_once(second_signum: int | None, resume_hint: str) -> NoReturn:
    """A second stop signal (or a Ctrl-C outside the loop: None): say so and exit 128 + signal at
    once, since exiting normally would wait for the computation still running in XLA."""
    signum = signal.SIGINT if second_signum is None else second_signum
    cause = "SIGINT" if second_signum is None else f"a second {signal.Signals(signum).name}"
    print(f"stopped at once by {cause}; the chunk in flight is not saved, the earlier checkpoints are "
          f"kept{resume_hint}", file=sys.stderr)
    _exit_now(128 + signum)


def _exit_now(code: int) -> NoReturn:
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    run_command(main)
