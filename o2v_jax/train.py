"""`python -m o2v_jax.train --env ant`: train Option2Vec on an MJX task.

Defaults come from `o2v_jax.presets` for the env and the device (a minutes-long run on a CPU,
Brax scale on a GPU); every flag given overrides its preset value.
"""

import argparse
import sys
import time
from dataclasses import fields, replace

from o2v_jax.config import ACTIVATIONS, UPDATE_MODES, ConfigError, HParams, TrainConfig, validate

# flag -> TrainConfig field (None: same name with dashes)
_CONFIG_FLAGS = {
    "total_steps": int, "num_envs": int, "unroll_length": int, "num_epochs": int, "num_minibatches": int,
    "episode_length": int, "action_repeat": int, "num_options": int, "embed_dim": int, "num_heads": int,
    "ff_dim": int, "dropout": float, "iterations_per_chunk": int, "seed": int, "num_seeds": int,
}
_HPARAM_FLAGS = {
    "lr": "learning_rate", "clip_eps": "clip_eps", "discount": "discount", "gae_lambda": "gae_lambda",
    "option_entropy": "option_entropy_coef", "action_entropy": "action_entropy_coef",
    "value_coef": "value_coef", "max_grad_norm": "max_grad_norm", "reward_scaling": "reward_scaling",
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m o2v_jax.train", description=__doc__.splitlines()[0])
    p.add_argument("--env", default="ant", help="environment name (default: ant)")
    p.add_argument("--algo", default="o2v", help="algorithm (default: o2v)")
    p.add_argument("--preset", choices=("auto", "cpu", "gpu"), default="auto",
                   help="default settings family; auto picks by the JAX backend")
    p.add_argument("--out", default=None, help="run directory (default: runs/ENV-ALGO-TIME)")
    for name, typ in _CONFIG_FLAGS.items():
        p.add_argument("--" + name.replace("_", "-"), type=typ, default=None)
    for flag in _HPARAM_FLAGS:
        p.add_argument("--" + flag.replace("_", "-"), type=float, default=None)
    p.add_argument("--hidden", default=None, help="decoder hidden widths, comma-separated, e.g. 64,64")
    p.add_argument("--critic-hidden", default=None, help="critic hidden widths, comma-separated")
    p.add_argument("--critic-activation", choices=ACTIVATIONS, default=None)
    p.add_argument("--update-mode", choices=UPDATE_MODES, default=None)
    p.add_argument("--no-detach-embeddings", action="store_true", help="let decoder/critic gradients reach the embeddings")
    p.add_argument("--no-bootstrap-truncation", action="store_true", help="treat time limits as terminal (authors)")
    p.add_argument("--no-normalize-observations", action="store_true")
    p.add_argument("--no-progress", action="store_true", help="plain log lines instead of a progress bar")
    return p


def config_from_args(args: argparse.Namespace, accelerator: bool) -> TrainConfig:
    from o2v_jax.envs import ENV_NAMES
    from o2v_jax.presets import preset

    if args.env not in ENV_NAMES:  # before the preset lookup, so the message lists the choices
        raise ConfigError(f"unknown env {args.env!r}; valid: {', '.join(ENV_NAMES)}")
    use_gpu = accelerator if args.preset == "auto" else args.preset == "gpu"
    config = replace(preset(args.env, use_gpu), algo=args.algo)
    changes = {name: getattr(args, name) for name in _CONFIG_FLAGS if getattr(args, name) is not None}
    for name in ("hidden", "critic_hidden"):
        text = getattr(args, name)
        if text is not None:
            try:
                changes[name] = tuple(int(h) for h in text.split(","))
            except ValueError:
                flag = "--" + name.replace("_", "-")
                raise ConfigError(f"{flag} must be comma-separated integers, got {text!r}") from None
    if args.critic_activation is not None:
        changes["critic_activation"] = args.critic_activation
    if args.update_mode is not None:
        changes["update_mode"] = args.update_mode
    if args.no_detach_embeddings:
        changes["detach_embeddings"] = False
    if args.no_bootstrap_truncation:
        changes["bootstrap_truncation"] = False
    if args.no_normalize_observations:
        changes["normalize_observations"] = False
    hp = {field: getattr(args, flag) for flag, field in _HPARAM_FLAGS.items() if getattr(args, flag) is not None}
    config = replace(config, **changes, hparams=replace(config.hparams, **hp))
    validate(config)
    return config


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    import jax

    accelerator = jax.default_backend() != "cpu"
    try:
        config = config_from_args(args, accelerator)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    out = args.out or f"runs/{config.env}-{config.algo}-{time.strftime('%Y%m%d-%H%M%S')}"
    from o2v_jax.run import train

    train(config, out, progress=not args.no_progress)
    return 0


if __name__ == "__main__":
    sys.exit(main())
