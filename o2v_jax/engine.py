"""The training engine: rollout scan -> targets -> epoch/minibatch scan, all in one jitted
function. `make_train(config)` returns a `Trainer` whose `init(key)`, `train_chunk(state)` and
`train(key)` are pure, so `jax.jit(jax.vmap(trainer.train))(keys)` trains several seeds at once.
The engine never asks which agent it runs: see `o2v_jax.agents.base.Agent`.
"""

import collections
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree

from o2v_jax import normalizer, sharding
from o2v_jax.agents import make_agent
from o2v_jax.agents.base import Minibatch
from o2v_jax.config import HParams, TrainConfig, validate
from o2v_jax.envs import make_env, observation_size, wrap_for_training


class EpisodeStats(NamedTuple):
    ret: jax.Array  # [B] undiscounted, unscaled return of the running episode
    length: jax.Array  # [B] steps of the running episode


class TrainState(flax.struct.PyTreeNode):
    params: Any
    opt_state: Any
    obs_stats: normalizer.RunningStats
    env_state: Any  # brax State, leaves [B, ...]
    agent_carry: Any  # agent-defined, leaves [B, ...]
    episode: EpisodeStats
    hparams: HParams  # scalars; in the state so sweeps can vmap them and checkpoints keep them
    key: jax.Array
    iteration: jax.Array  # [] int32, iterations done


class Transition(NamedTuple):
    obs: jax.Array  # [T, B, obs] raw observation the action was taken at
    next_obs: jax.Array  # [T, B, obs] raw true next observation (before any auto-reset)
    action: jax.Array  # [T, B, act] sampled, unclipped
    reward: jax.Array  # [T, B] unscaled
    termination: jax.Array  # [T, B] 1: next_obs is terminal
    episode_end: jax.Array  # [T, B] 1: terminated or truncated, obs[t+1] is a reset
    extras: dict  # agent's, [T, B]


class Segments(NamedTuple):
    """The batch as whole GAE segments of `gae_horizon` steps of one env, for targets
    recomputed at every minibatch step (config.recompute_advantages)."""

    obs: jax.Array  # [S, h, obs] normalised
    # [S, h, obs] normalised true next observation (before any auto-reset); [S, 1, obs], the
    # segment's last, when only that one is read (Trainer.bootstraps_from_next_values)
    next_obs: jax.Array
    action: jax.Array  # [S, h, act]
    extras: dict  # agent's, [S, h], recorded at acting time
    reward: jax.Array  # [S, h] scaled
    termination: jax.Array  # [S, h] 1: no bootstrap from next_obs
    episode_end: jax.Array  # [S, h] 1: the GAE recursion stops here


def to_segments(x: jax.Array, horizon: int) -> jax.Array:
    """[T, B, ...] -> [T/h * B, h, ...]: each row holds `horizon` consecutive steps of one env."""
    t, b = x.shape[:2]
    x = x.reshape((t // horizon, horizon, b) + x.shape[2:])
    return jnp.swapaxes(x, 1, 2).reshape((t // horizon * b, horizon) + x.shape[3:])


class RolloutCarry(NamedTuple):
    env_state: Any
    agent_carry: Any
    episode: EpisodeStats


def _flatten_time(tree):
    return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), tree)


def gae_cuts(episode_end: jax.Array, horizon: int) -> jax.Array:
    """[T, B] where the GAE recursion stops: episode ends, and every `horizon` steps (0: never)."""
    if horizon <= 0:
        return episode_end
    segment_end = (jnp.arange(episode_end.shape[0]) % horizon == horizon - 1)[:, None]
    return jnp.maximum(episode_end, segment_end.astype(episode_end.dtype))


def _leading(batch) -> int:
    """Rows of a batch (steps of a Minibatch, segments of Segments)."""
    return jax.tree.leaves(batch)[0].shape[0]


def clip_by_global_norm(grads, max_norm):
    """Rescale to at most max_norm; max_norm 0 leaves the gradients as they are."""
    norm = optax.global_norm(grads)
    scale = jnp.where(max_norm > 0, jnp.minimum(1.0, max_norm / (norm + 1e-6)), 1.0)
    return jax.tree.map(lambda g: g * scale, grads), norm


# The episode stagger draws from its own fold of a key, so turning it on leaves every other draw
# (params, resets, rollouts) as it was.
STAGGER_STREAM = 0x57A6


@dataclass(frozen=True)
class Trainer:
    config: TrainConfig
    env: Any  # wrapped, vectorised
    agent: Any
    optimizer: optax.GradientTransformation
    obs_size: int
    action_size: int
    mesh: Any = None  # jax.sharding.Mesh to split envs and minibatches over (None: one device)
    frozen: tuple[str, ...] = ()  # parameter names whose updates are zeroed (e.g. option_embeddings)
    trace_counts: collections.Counter = field(default_factory=collections.Counter, compare=False, hash=False)

    # ---- initial state --------------------------------------------------------------------
    def init(self, key: jax.Array, hparams: HParams | None = None) -> TrainState:
        return self.init_with_envs(key, self.env.reset(self.env_key(key)), hparams)

    @staticmethod
    def env_key(key: jax.Array) -> jax.Array:
        """The key `init(key)` resets the envs with."""
        return jax.random.split(key, 3)[1]

    def init_with_envs(self, key: jax.Array, env_state, hparams: HParams | None = None) -> TrainState:
        """`init(key)` given `env.reset(env_key(key))`: a host that runs that reset as its own
        executable reuses it for `refresh_resets` (one compile of the physics' reset, not two)."""
        k_params, _, k_next = jax.random.split(key, 3)
        params = self.agent.init(k_params)
        n = self.config.num_envs
        return TrainState(
            params=params,
            opt_state=self.optimizer.init(ravel_pytree(params)[0]),
            obs_stats=normalizer.RunningStats.create(self.obs_size),
            env_state=self.stagger(env_state, jax.random.fold_in(key, STAGGER_STREAM)),
            agent_carry=self.agent.initial_carry(n),
            episode=EpisodeStats(ret=jnp.zeros((n,), jnp.float32), length=jnp.zeros((n,), jnp.float32)),
            hparams=(hparams or self.config.hparams).as_arrays(),
            key=k_next,
            iteration=jnp.zeros((), jnp.int32),
        )

    def stagger(self, env_state, key: jax.Array):
        """`env_state` with each env's time-limit counter at a random whole number of agent steps
        in [0, episode_length) where config.stagger_episodes; else unchanged."""
        cfg = self.config
        if not cfg.stagger_episodes:
            return env_state
        steps = env_state.info["steps"]  # [num_envs]
        agent_steps = -(-cfg.episode_length // cfg.action_repeat)
        offsets = jax.random.randint(key, steps.shape, 0, agent_steps) * cfg.action_repeat
        return env_state.replace(info=dict(env_state.info, steps=offsets.astype(steps.dtype)))

    # ---- between chunks: fresh initial states for the auto-reset --------------------------
    @staticmethod
    def reset_key(state: TrainState) -> jax.Array:
        """The key the envs are reset with after a chunk (`refresh`)."""
        return jax.random.split(state.key)[0]

    def refresh_resets(self, state: TrainState, fresh_env_state) -> TrainState:
        """Finished envs restart from `fresh_env_state` (= `env.reset(reset_key(state))`) from
        now on; envs mid-episode are untouched. Done between chunks, not inside them: an MJX
        reset compiles much of a step's physics (9-25% of an ant chunk's CPU compile).
        With config.refresh_resets False, a no-op: each env keeps its first reset state (the
        hosts still pass a fresh reset, one batched reset per chunk, so they need no branch)."""
        if not self.config.refresh_resets:
            return state
        return state.replace(env_state=self.env.with_initial_states(state.env_state, fresh_env_state),
                             key=jax.random.split(state.key)[1])

    def refresh(self, state: TrainState) -> TrainState:
        return self.refresh_resets(state, self.env.reset(self.reset_key(state)))

    def normalize(self, stats, obs):
        cfg = self.config
        return normalizer.normalize(stats, obs, clip=cfg.obs_clip) if cfg.normalize_observations else obs

    # ---- rollout --------------------------------------------------------------------------
    def env_step(self, params, obs_stats, carry: RolloutCarry, key):
        obs = carry.env_state.obs
        action, extras = self.agent.act(params, self.normalize(obs_stats, obs), carry.agent_carry, key)
        nxt = self.env.step(carry.env_state, jnp.clip(action, -1.0, 1.0))
        end = nxt.done
        termination = end * (1.0 - nxt.info["truncation"])
        ep_ret = carry.episode.ret + nxt.reward
        ep_len = carry.episode.length + self.config.action_repeat
        finished = {
            "episode_return_sum": jnp.sum(end * ep_ret),
            "episode_length_sum": jnp.sum(end * ep_len),
            "episode_count": jnp.sum(end),
        }
        new_carry = RolloutCarry(
            env_state=nxt,
            agent_carry=self.agent.next_carry(carry.agent_carry, extras, end),
            episode=EpisodeStats(ret=jnp.where(end > 0, 0.0, ep_ret), length=jnp.where(end > 0, 0.0, ep_len)),
        )
        transition = Transition(obs, nxt.info["final_obs"], action, nxt.reward, termination, end, extras)
        return new_carry, (transition, finished)

    def rollout(self, state: TrainState, key):
        def body(carry, k):
            return self.env_step(state.params, state.obs_stats, carry, k)

        keys = jax.random.split(key, self.config.unroll_length)
        carry = RolloutCarry(state.env_state, state.agent_carry, state.episode)
        carry, (traj, finished) = jax.lax.scan(body, carry, keys)
        return carry, traj, jax.tree.map(jnp.sum, finished)

    # ---- update ---------------------------------------------------------------------------
    def frozen_mask(self, params):
        """[P] 0 where a parameter is frozen, 1 elsewhere, in `ravel_pytree(params)` order;
        None when nothing is frozen."""
        if not self.frozen:
            return None
        return ravel_pytree(freeze(jax.tree.map(jnp.ones_like, params), self.frozen))[0]

    def minibatch_step(self, groups, hparams, unravel, frozen_mask, carry, xs):
        """One Adam step. Clipping, Adam, the frozen mask (`frozen_mask`) and the step run on all
        parameters as one flat vector [P] (`unravel` rebuilds the tree): a handful of kernels
        instead of a handful per parameter array (O2V has ~50). With update_carry 'flat' the
        carry holds that vector and the loss unravels it; with 'tree' it holds the param tree,
        and only the gradient is flattened."""
        params, opt_state = carry  # [P] or the param tree; Adam's moments of [P]
        batch, key = xs
        tree_carry = self.config.update_carry == "tree"

        def loss_fn(p):
            tree = p if tree_carry else unravel(p)
            terms, metrics = self.agent.loss_terms(tree, self.as_minibatch(tree, batch, hparams), hparams, key)
            return sum(terms[g] for g in groups), metrics

        if self.config.step_metrics:
            (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
            metrics = dict(metrics, loss=loss)
        else:
            # Only the gradient: the loss values and diagnostics (KL, clip fractions) are
            # reductions of their own, ~15% of O2V's launching instructions per step (CPU
            # count); `diagnostics` computes them once per iteration instead.
            (grads, _), metrics = jax.grad(loss_fn, has_aux=True)(params), {}
        flat_grads = ravel_pytree(grads)[0] if tree_carry else grads
        flat_grads, grad_norm = clip_by_global_norm(flat_grads, hparams.max_grad_norm)
        updates, opt_state = self.optimizer.update(flat_grads, opt_state)
        if frozen_mask is not None:
            updates = updates * frozen_mask
        if tree_carry:
            params = jax.tree.map(lambda p, u: p - hparams.learning_rate * u, params, unravel(updates))
        else:
            params = params - hparams.learning_rate * updates
        return (params, opt_state), dict(metrics, grad_norm=grad_norm)

    def as_minibatch(self, params, batch: Minibatch | Segments, hparams) -> Minibatch:
        """`batch` itself, or for Segments [M, h] the [M*h] steps with their GAE targets
        recomputed at `params` (no gradient flows through them), standardised over the M*h."""
        if isinstance(batch, Minibatch):
            return batch
        params = jax.lax.stop_gradient(params)
        m, h = batch.reward.shape
        flat = lambda x: x.reshape((m * h,) + x.shape[2:])
        time_major = lambda x: jnp.swapaxes(x.reshape((m, h) + x.shape[1:]), 0, 1)  # [m*h, ...] -> [h, m, ...]
        obs, recorded = flat(batch.obs), jax.tree.map(flat, batch.extras)
        extras = dict(recorded, **self.agent.value_extras(params, obs, recorded))
        extras_by_time = jax.tree.map(time_major, extras)
        if self.bootstraps_from_next_values:
            bootstrap = self.agent.bootstrap_from_next_values(params, batch.next_obs[:, -1], extras_by_time)
        else:
            bootstrap = time_major(self.agent.bootstrap_values(params, flat(batch.next_obs), extras))
        targets = self.agent.targets(
            batch.reward.T, batch.termination.T, batch.episode_end.T, extras_by_time,
            bootstrap, hparams, self.config.normalize_advantages,
            **self.dropped_steps(batch.termination.T, batch.episode_end.T))
        targets = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1).reshape(m * h), jax.lax.stop_gradient(targets))
        return Minibatch(obs=obs, action=flat(batch.action), extras=recorded, targets=targets)

    def diagnostics(self, params, batch: Minibatch | Segments, hparams, key) -> dict:
        """The agent's loss terms and metrics at `params` on up to DIAGNOSTIC_ROWS steps of the
        batch (every stride-th row: all envs and times alike)."""
        per_row = batch.reward.shape[1] if isinstance(batch, Segments) else 1
        rows_wanted = max(1, DIAGNOSTIC_ROWS // per_row)
        stride = max(1, _leading(batch) // rows_wanted)
        rows = jax.tree.map(lambda x: x[::stride][:rows_wanted], batch)
        terms, metrics = self.agent.loss_terms(params, self.as_minibatch(params, rows, hparams), hparams, key)
        return dict(metrics, loss=sum(terms.values()))

    def epoch(self, groups, hparams, unravel, frozen_mask, batch, carry, key):
        cfg = self.config
        k_perm, k_mb = jax.random.split(key)
        perm = jax.random.permutation(k_perm, _leading(batch))
        shuffled = jax.tree.map(lambda x: x[perm].reshape((cfg.num_minibatches, -1) + x.shape[1:]), batch)
        # Every device takes its share of every minibatch (a no-op on one device).
        shuffled = sharding.constrain_batch(shuffled, self.mesh, axis=1)
        keys = jax.random.split(k_mb, cfg.num_minibatches)
        step = lambda c, xs: self.minibatch_step(groups, hparams, unravel, frozen_mask, c, xs)
        return jax.lax.scan(step, carry, (shuffled, keys), unroll=cfg.update_unroll)

    def update(self, params, opt_state, batch: Minibatch, hparams, key):
        if self.config.update_mode == "joint":
            phases = (tuple(self.agent.loss_groups),)
        else:
            phases = tuple((g,) for g in self.agent.loss_groups)
        flat_params, unravel = ravel_pytree(params)
        frozen_mask = self.frozen_mask(params)
        tree_carry = self.config.update_carry == "tree"
        carry, all_metrics = (params if tree_carry else flat_params, opt_state), []
        for groups, k in zip(phases, jax.random.split(key, len(phases))):
            body = lambda c, kk: self.epoch(groups, hparams, unravel, frozen_mask, batch, c, kk)
            carry, metrics = jax.lax.scan(body, carry, jax.random.split(k, self.config.num_epochs))
            all_metrics.append(jax.tree.map(jnp.mean, metrics))
        merged = jax.tree.map(lambda *m: jnp.mean(jnp.stack(m)), *all_metrics)
        params = carry[0] if tree_carry else unravel(carry[0])
        if not self.config.step_metrics:
            merged.update(self.diagnostics(params, batch, hparams, jax.random.fold_in(key, len(phases))))
        return params, carry[1], merged

    @property
    def bootstraps_from_next_values(self) -> bool:
        """Recomputed targets take each step's bootstrap from the next step's value and run the
        value net on a segment's last next observation only (1/h of those passes), as Brax's
        compute_gae does. Exact when no episode end's own bootstrap is read: time limits
        dropped (drop_truncated) or terminal (no bootstrap_truncation), so every end is either
        discounted to 0 or trains nothing; inside an episode V(x'_t) is V(x_{t+1})."""
        cfg = self.config
        return (cfg.recompute_advantages and hasattr(self.agent, "bootstrap_from_next_values")
                and (cfg.drop_truncated or not cfg.bootstrap_truncation))

    def dropped_steps(self, termination, episode_end) -> dict:
        """agent.targets' `truncations` under config.drop_truncated: the episode ends that are
        not terminations (validate makes termination the true one: bootstrap_truncation)."""
        if not self.config.drop_truncated:
            return {}
        return {"truncations": episode_end * (1.0 - termination)}

    def make_batch(self, state: TrainState, traj: Transition) -> Minibatch | Segments:
        """The update's data: steps with targets from the acting parameters, or (with
        recompute_advantages) whole segments whose targets each minibatch step recomputes."""
        cfg, hp = self.config, state.hparams
        obs = self.normalize(state.obs_stats, traj.obs)
        next_obs = self.normalize(state.obs_stats, traj.next_obs)
        termination = traj.termination if cfg.bootstrap_truncation else traj.episode_end
        reward = traj.reward * hp.reward_scaling
        if cfg.recompute_advantages:
            seg = lambda x: to_segments(x, cfg.gae_horizon)
            # Only the segments' last next observations when no other is read: less to shuffle.
            next_obs = seg(next_obs)[:, -1:] if self.bootstraps_from_next_values else seg(next_obs)
            return Segments(obs=seg(obs), next_obs=next_obs, action=seg(traj.action),
                            extras=jax.tree.map(seg, traj.extras), reward=seg(reward),
                            termination=seg(termination), episode_end=seg(traj.episode_end))
        flat_extras = _flatten_time(traj.extras)
        bootstrap = self.agent.bootstrap_values(state.params, _flatten_time(next_obs), flat_extras)
        bootstrap = bootstrap.reshape(traj.reward.shape)
        targets = self.agent.targets(
            reward, termination, gae_cuts(traj.episode_end, cfg.gae_horizon), traj.extras, bootstrap, hp,
            cfg.normalize_advantages, **self.dropped_steps(traj.termination, traj.episode_end),
        )
        return Minibatch(obs=_flatten_time(obs), action=_flatten_time(traj.action), extras=flat_extras,
                         targets=_flatten_time(targets))

    # ---- one iteration --------------------------------------------------------------------
    def iteration(self, state: TrainState, _=None):
        cfg, hp = self.config, state.hparams
        key, k_roll, k_update = jax.random.split(state.key, 3)
        carry, traj, finished = self.rollout(state, k_roll)

        obs_stats = normalizer.update(state.obs_stats, traj.obs) if cfg.normalize_observations else state.obs_stats
        batch = self.make_batch(state.replace(obs_stats=obs_stats) if cfg.normalizer_first else state, traj)
        params, opt_state, metrics = self.update(state.params, state.opt_state, batch, hp, k_update)

        metrics.update(self.agent.rollout_metrics(traj.extras))
        metrics.update(finished)
        metrics["reward_mean"] = jnp.mean(traj.reward)
        # A diverged simulation (NaN state) poisons every loss; counted here so the error names it.
        metrics["diverged_env_steps"] = jnp.sum(~jnp.all(jnp.isfinite(traj.next_obs), axis=-1)).astype(jnp.float32)
        new_state = state.replace(
            params=params, opt_state=opt_state, obs_stats=obs_stats, env_state=carry.env_state,
            agent_carry=carry.agent_carry, episode=carry.episode, key=key, iteration=state.iteration + 1,
        )
        return new_state, metrics

    def switch_task(self, state: TrainState, fresh_env_state=None) -> TrainState:
        """Carry a state trained on another task over to this trainer's task: everything learnt
        stays (params, optimiser, normaliser, options); the envs and episodes start afresh, from
        `fresh_env_state` (default: `env.reset(reset_key(state))`, computed here)."""
        if fresh_env_state is None:
            fresh_env_state = self.env.reset(self.reset_key(state))
        n = self.config.num_envs
        return state.replace(
            env_state=self.stagger(fresh_env_state, jax.random.fold_in(state.key, STAGGER_STREAM)),
            agent_carry=self.agent.initial_carry(n),
            episode=EpisodeStats(ret=jnp.zeros((n,), jnp.float32), length=jnp.zeros((n,), jnp.float32)),
            key=jax.random.split(state.key)[1])

    # ---- chunks and whole runs ------------------------------------------------------------
    def train_chunk(self, state: TrainState, num_iterations: int | None = None):
        """`num_iterations` (default: config.chunk_iterations) iterations; metrics summarised."""
        self.trace_counts["train_chunk"] += 1
        n = num_iterations or self.config.chunk_iterations
        state, metrics = jax.lax.scan(self.iteration, state, None, length=n)
        metrics = summarize(metrics)
        finite = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(state.params)]
        metrics["params_finite"] = jnp.all(jnp.stack(finite)).astype(jnp.float32)
        return state, metrics

    def train(self, key: jax.Array, hparams: HParams | None = None):
        """A whole run from a key: init, then every chunk followed by `refresh`, as
        `o2v_jax.run.train` does it. Returns (state, per-chunk metrics)."""

        def chunk(state, _):
            state, metrics = self.train_chunk(state)
            return self.refresh(state), metrics

        return jax.lax.scan(chunk, self.init(key, hparams), None, length=self.config.num_chunks)


# Rows of the batch the after-update diagnostics are computed on: all of the paper protocol's
# 8,192, a fifth of the GPU preset's 327,680.
DIAGNOSTIC_ROWS = 65_536


def freeze(updates, names: tuple[str, ...]):
    """Zero the updates of every parameter whose path names one of `names` (after Adam, so
    its momentum cannot move them either)."""
    if not names:
        return updates

    def one(path, u):
        keys = {str(getattr(k, "key", getattr(k, "name", k))) for k in path}
        return jnp.zeros_like(u) if keys & set(names) else u

    return jax.tree_util.tree_map_with_path(one, updates)


SUM_KEYS = ("episode_return_sum", "episode_length_sum", "episode_count")


def summarize(metrics: dict) -> dict:
    """[n_iter] metrics of a chunk -> scalars: means, except finished-episode statistics."""
    out = {k: jnp.mean(v) for k, v in metrics.items() if k not in SUM_KEYS}
    count = jnp.sum(metrics["episode_count"])
    safe = jnp.maximum(count, 1.0)
    nan = jnp.asarray(jnp.nan, jnp.float32)
    out["episode_return"] = jnp.where(count > 0, jnp.sum(metrics["episode_return_sum"]) / safe, nan)
    out["episode_length"] = jnp.where(count > 0, jnp.sum(metrics["episode_length_sum"]) / safe, nan)
    out["episode_count"] = count
    return out


def make_optimizer(eps: float) -> optax.GradientTransformation:
    # Clipping and the learning rate are applied by the engine from the HParams pytree, so a
    # sweep can vmap them; Adam's eps (config.adam_eps) is structural.
    return optax.scale_by_adam(eps=eps)


def make_train(config: TrainConfig, mesh=None, frozen: tuple[str, ...] = ()) -> Trainer:
    """`mesh`: a one-axis `jax.sharding.Mesh` (see `o2v_jax.sharding`) to split the envs and
    every minibatch over; the state must then be placed with `sharding.state_shardings`."""
    validate(config)
    base_env = make_env(config.env, solver_iterations=config.solver_iterations,
                        solver_ls_iterations=config.solver_ls_iterations)
    env = wrap_for_training(base_env, config.num_envs, config.episode_length, config.action_repeat)
    obs_size = observation_size(base_env)
    agent = make_agent(config, obs_size, base_env.action_size)
    return Trainer(config=config, env=env, agent=agent, optimizer=make_optimizer(config.adam_eps),
                   obs_size=obs_size, action_size=base_env.action_size, mesh=mesh,
                   frozen=tuple(frozen))
