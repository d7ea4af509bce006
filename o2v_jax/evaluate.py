"""`python -m o2v_jax.evaluate RUN_DIR [--episodes N] [--deterministic] [--decompose]`: run a trained policy.

Loads the latest checkpoint (or `--step`), plays N whole episodes per seed in parallel (no
auto-reset: an episode ends at termination or the run's time limit), prints mean +- std return
and mean option duration, and writes RUN_DIR/eval.json. `--options greedy|sampled` decides the
option choice apart from the actions; `--decompose` plays the same episodes with options and
actions each greedy or sampled (four ways; two for flat PPO) and writes RUN_DIR/eval-modes.json,
which splits the gap between training returns (all sampled) and the greedy eval in two. For
call-and-return options (PPOC, AHP) it splits the option decision as well, into termination
(terminate where beta > 1/2) and choice (the argmax of pi_O): eight ways.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def episode_rollout(trainer, episodes: int, deterministic: bool = False, record: bool = False,
                    greedy_options: bool | None = None):
    """rollout(params, obs_stats, key, modes=None) -> per-episode return [N], length [N], option
    segments [N] and, with `record`, a trace of every step: option [T, N], alive [T, N] (1 while
    the episode runs), raw obs [T, N, obs], action [T, N, act] and, for MJX tasks, qpos [T, N, nq].
    `deterministic` takes mean actions and, unless `greedy_options` says otherwise, most likely
    options; `modes`, a pair of traced bools [] (greedy actions, greedy options), replaces both,
    so one compiled rollout plays every mode. Its option part may be a pair itself (greedy
    termination, greedy choice) for an agent with `split_option_modes`."""
    import jax
    import jax.numpy as jnp
    from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper

    config, agent = trainer.config, trainer.agent
    # the trainer's own env, unwrapped: the physics it trained on (a solver budget included)
    env = VmapWrapper(EpisodeWrapper(trainer.env.unwrapped, config.episode_length, config.action_repeat),
                      batch_size=episodes)
    num_steps = -(-config.episode_length // config.action_repeat)

    def rollout(params, obs_stats, key, modes=None):
        greedy_actions, greedy_opts = (deterministic, greedy_options) if modes is None else modes
        k_reset, k_act = jax.random.split(key)
        env_state = env.reset(k_reset)
        zeros = jnp.zeros((episodes,), jnp.float32)
        init = (env_state, agent.initial_carry(episodes), jnp.ones((episodes,), jnp.float32),
                zeros, zeros, zeros, jnp.full((episodes,), -1, jnp.int32))

        def step(carry, k):
            env_state, agent_carry, alive, ret, length, segments, last_option = carry
            obs = trainer.normalize(obs_stats, env_state.obs)
            action, extras = agent.act(params, obs, agent_carry, k, greedy_actions, greedy_opts)
            nxt = env.step(env_state, jnp.clip(action, -1.0, 1.0))
            option = extras.get("option", jnp.zeros((episodes,), jnp.int32))
            new_segment = (option != last_option).astype(jnp.float32)
            # An ended episode keeps stepping un-reset until the scan ends, and its physics may
            # blow up (inverted_double_pendulum's does): `where`, not `alive *`, as 0 * nan = nan.
            reward = jnp.where(alive > 0, nxt.reward, 0.0)
            carry = (nxt, agent.next_carry(agent_carry, extras, jnp.zeros((episodes,), jnp.float32)),
                     alive * (1.0 - nxt.done), ret + reward, length + alive * config.action_repeat,
                     segments + alive * new_segment, option)
            trace = None
            if record:
                trace = {"option": option, "alive": alive, "obs": env_state.obs, "action": jnp.clip(action, -1, 1)}
                if hasattr(env_state.pipeline_state, "qpos"):
                    trace["qpos"] = env_state.pipeline_state.qpos
            return carry, trace

        final, trace = jax.lax.scan(step, init, jax.random.split(k_act, num_steps))
        return (final[3], final[4], final[5], trace) if record else (final[3], final[4], final[5])

    return rollout


def evaluate(run_dir, episodes: int = 10, deterministic: bool = False, seed: int = 0, step: int | None = None,
             write: bool = True, greedy_options: bool | None = None) -> dict:
    """Evaluate every seed of the run's checkpoint; returns (and writes) the eval record.
    `greedy_options` (default: `deterministic`) picks the most likely option apart from the
    actions."""
    greedy_options = deterministic if greedy_options is None else greedy_options
    record = play(run_dir, step, episodes, seed, lambda agent: [(deterministic, greedy_options)])[0]
    if write:
        (Path(run_dir) / "eval.json").write_text(json.dumps(record, indent=2))
    return record


def decompose(run_dir, episodes: int = 10, seed: int = 0, step: int | None = None, write: bool = True) -> list:
    """The same episodes (same reset keys) with options and actions each sampled or greedy:
    four eval records, all-sampled first (what training returns measure) and all-greedy last;
    two for an agent without options, eight for call-and-return options (`option_modes`).
    Written to RUN_DIR/eval-modes.json."""
    def every_mode(agent):
        return [(actions, options) for options in option_modes(agent) for actions in (False, True)]

    records = play(run_dir, step, episodes, seed, every_mode)
    if write:
        (Path(run_dir) / "eval-modes.json").write_text(json.dumps(records, indent=2))
    return records


def option_modes(agent) -> tuple:
    """The option part of every evaluation mode: none for flat PPO; sampled, greedy; and for
    call-and-return options the two halves between them, as (greedy termination, greedy choice)."""
    if not hasattr(agent, "num_options"):
        return (False,)
    if getattr(agent, "split_option_modes", False):
        return ((False, False), (True, False), (False, True), (True, True))
    return (False, True)


def option_part(agent, greedy_options):
    """`greedy_options` (a bool or a pair) as the traced argument `agent.act` gets: a pair of bool
    arrays for an agent with `split_option_modes`, so that every mode has the same structure and
    one compiled rollout plays them all; a bool array otherwise."""
    import jax.numpy as jnp

    from o2v_jax.agents.common import termination_and_choice

    if getattr(agent, "split_option_modes", False):
        return tuple(jnp.asarray(bool(g)) for g in termination_and_choice(greedy_options))
    if isinstance(greedy_options, tuple):
        raise ValueError(f"{type(agent).__name__} does not split its option decision; "
                         f"got greedy_options={greedy_options}")
    return jnp.asarray(greedy_options)


def eval_keys(seed: int, config):
    """One eval key per seed of the run; seeds first_seed.. get the keys that a run of seeds
    0..first_seed + num_seeds - 1 would give them, so a run of seeds 5-9 does not replay the
    eval episodes of one of 0-4."""
    import jax

    return jax.random.split(jax.random.PRNGKey(seed), config.first_seed + config.num_seeds)[config.first_seed:]


def play(run_dir, step: int | None, episodes: int, seed: int, modes) -> list:
    """One eval record per (greedy_actions, greedy_options) pair of `modes(agent)`, every
    mode on the same episodes (same reset and action keys). The modes are traced arguments of one
    compiled rollout, so several modes compile once."""
    import jax
    import jax.numpy as jnp

    from o2v_jax.config import ConfigError
    from o2v_jax.policy import load_run

    if episodes <= 0:
        raise ConfigError(f"--episodes must be positive, got {episodes}")
    run = load_run(run_dir, step)
    rollout = mode_rollout(run, episodes)
    keys = eval_keys(seed, run.config)
    records = []
    agent = run.trainer.agent
    for greedy_actions, greedy_options in modes(agent):
        outcome = rollout(run.state.params, run.state.obs_stats, keys,
                          (jnp.asarray(greedy_actions), option_part(agent, greedy_options)))
        records.append(eval_record(run, episodes, greedy_actions, greedy_options, *jax.device_get(outcome)))
    return records


def mode_rollout(run, episodes: int):
    """The jitted rollout of every seed with the modes as its last, traced argument."""
    import jax

    return jax.jit(jax.vmap(episode_rollout(run.trainer, episodes), in_axes=(0, 0, 0, None)))


def eval_record(run, episodes: int, deterministic: bool, greedy_options, returns, lengths, segments) -> dict:
    """The eval record of per-episode returns, lengths and option segments, each [seeds, N].
    `greedy_options` is true where the whole option decision was greedy; for an agent with
    `split_option_modes` the record also names its parts (`greedy_termination`, `greedy_choice`)."""
    import jax

    from o2v_jax.agents.common import termination_and_choice

    agent = run.trainer.agent
    has_options = hasattr(agent, "num_options")
    split = getattr(agent, "split_option_modes", False)
    termination, choice = termination_and_choice(greedy_options)
    whole_options = termination and choice
    agent_steps = np.sum(lengths) / run.config.action_repeat
    return {
        "step": run.step, "env": run.config.env, "algo": run.config.algo, "episodes_per_seed": episodes,
        "deterministic": deterministic and (whole_options or not has_options),
        "greedy_actions": deterministic, "greedy_options": whole_options if has_options else None,
        **({"greedy_termination": termination, "greedy_choice": choice} if split else {}),
        "device": jax.devices()[0].device_kind,
        "mean_return": float(np.mean(returns)), "std_return": float(np.std(returns)),
        "mean_episode_length": float(np.mean(lengths)),
        "mean_option_duration": float(agent_steps / np.sum(segments)) if has_options else None,
        "mean_return_per_seed": [float(r) for r in np.mean(returns, axis=1)],
        "returns": np.round(returns, 4).tolist(),
    }


def mode_name(record: dict) -> str:
    def way(greedy):
        return "greedy" if greedy else "sampled"

    if record["greedy_options"] is None:
        return f"actions {way(record['greedy_actions'])}"
    if "greedy_termination" in record:
        return (f"termination {way(record['greedy_termination'])}, choice {way(record['greedy_choice'])}, "
                f"actions {way(record['greedy_actions'])}")
    return f"options {way(record['greedy_options'])}, actions {way(record['greedy_actions'])}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m o2v_jax.evaluate", description=__doc__.splitlines()[0])
    p.add_argument("run_dir", metavar="RUN_DIR")
    p.add_argument("--episodes", type=int, default=10, help="episodes per seed (default 10)")
    p.add_argument("--deterministic", action="store_true", help="most likely option and mean action")
    p.add_argument("--options", choices=("greedy", "sampled"), default=None,
                   help="option choice apart from the actions (default: greedy with --deterministic)")
    p.add_argument("--decompose", action="store_true",
                   help="the same episodes with options (for PPOC / AHP: termination and choice) and actions each "
                        "greedy or sampled; writes eval-modes.json")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the evaluation episodes")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    args = p.parse_args(argv)
    from o2v_jax.xla_setup import run_envs, serialise_cpu_lapack_for

    serialise_cpu_lapack_for(run_envs([args.run_dir]))
    from o2v_jax.config import ConfigError

    if args.decompose and (args.deterministic or args.options):
        print("error: --decompose plays every mode; drop --deterministic / --options", file=sys.stderr)
        return 2
    try:
        if args.decompose:
            records = decompose(args.run_dir, args.episodes, args.seed, args.step)
        else:
            greedy_options = None if args.options is None else args.options == "greedy"
            record = evaluate(args.run_dir, args.episodes, args.deterministic, args.seed, args.step,
                              greedy_options=greedy_options)
    except ConfigError as err:  # CheckpointError included
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.decompose:
        first = records[0]
        print(f"{first['env']} {first['algo']} step {first['step']:,}, {len(first['returns'])} seed(s) x "
              f"{args.episodes} episodes, the same episodes each way:")
        width = max(len(mode_name(record)) for record in records)
        for record in records:
            duration = record["mean_option_duration"]
            print(f"  {mode_name(record):<{width}} return {record['mean_return']:10.2f} +- {record['std_return']:.2f}"
                  f"{'' if duration is None else f', option duration {duration:.2f}'}")
        print(f"wrote {Path(args.run_dir) / 'eval-modes.json'}")
        return 0
    duration = record["mean_option_duration"]
    print(f"{record['env']} {record['algo']} step {record['step']:,}: return {record['mean_return']:.2f} "
          f"+- {record['std_return']:.2f} over {len(record['returns'])} seed(s) x {args.episodes} episodes"
          f"{'' if args.options is None else f' ({mode_name(record)})'}"
          f"{'' if duration is None else f', mean option duration {duration:.2f} steps'}; "
          f"wrote {Path(args.run_dir) / 'eval.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
