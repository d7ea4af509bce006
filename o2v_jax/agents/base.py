"""The protocol that lets one engine serve every algorithm: the engine never asks which agent
it is running. Arrays in `extras` and `targets` are per step: [T, B] in a rollout, [N] in a
minibatch."""

from typing import Any, NamedTuple, Protocol

import jax

Params = Any
Carry = Any


class Minibatch(NamedTuple):
    obs: jax.Array  # [N, obs] normalised observation the action was taken at
    action: jax.Array  # [N, act] the sampled (unclipped) action
    extras: dict  # agent-defined, recorded at acting time (log-probs, values, options)
    targets: dict  # agent-defined, from `targets` (advantages, returns)


class Agent(Protocol):
    def init(self, key: jax.Array) -> Params: ...

    def initial_carry(self, num_envs: int) -> Carry:
        """Per-env decision state carried across steps (e.g. the previous option)."""

    def act(self, params: Params, obs: jax.Array, carry: Carry, key: jax.Array, deterministic: bool = False,
            greedy_options: bool | None = None):
        """obs [B, obs] -> (action [B, act], extras dict of [B] arrays). `deterministic`: the most
        likely option and the mean action; `greedy_options`, where given, decides the option part
        alone (an option agent's evaluation can then sample one and not the other). Either may be a
        traced bool [] (`agents.common.choose`): one compiled program then serves every mode. An
        agent with `split_option_modes` (call-and-return options: PPOC, AHP) also takes a pair
        (greedy termination, greedy choice) as `greedy_options`."""

    def carry_from_option(self, prev_option: jax.Array) -> Carry:
        """The carry of a caller who tracks only the previous option [B] (< 0: episode start);
        what `o2v_jax.load_policy` exposes."""

    def next_carry(self, carry: Carry, extras: dict, episode_end: jax.Array) -> Carry:
        """The carry for the next step; reset where `episode_end` [B] is set."""

    def bootstrap_values(self, params: Params, next_obs: jax.Array, extras: dict) -> jax.Array:
        """Value of the true next state [N] given what was chosen at this step."""

    def value_extras(self, params: Params, obs: jax.Array, extras: dict) -> dict:
        """Optional: the value entries of `extras` [N] recomputed at `params` (what `targets`
        reads), for config.recompute_advantages; agents without it cannot use that option."""

    def bootstrap_from_next_values(self, params: Params, last_next_obs: jax.Array, extras: dict) -> jax.Array:
        """Optional: segments' bootstraps [h, S] from the recomputed `extras` [h, S] one step on
        and the value of each segment's last next observation [S, obs]; used where no episode
        end's own bootstrap is read (`Trainer.bootstraps_from_next_values`)."""

    def targets(self, rewards, terminations, episode_ends, extras, bootstrap, hparams, normalize) -> dict:
        """[T, B] advantages and returns for each policy of the agent."""

    def loss_terms(self, params: Params, batch: Minibatch, hparams, key: jax.Array) -> tuple[dict, dict]:
        """({group name: scalar loss}, {metric name: scalar}). Groups are optimised together
        (`update_mode='joint'`) or in separate passes in `loss_groups` order."""

    loss_groups: tuple[str, ...]

    def rollout_metrics(self, extras: dict) -> dict:
        """Scalars summarising a rollout's [T, B] extras (e.g. option durations)."""
