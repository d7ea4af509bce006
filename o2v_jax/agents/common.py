"""Pieces the baseline agents share: MLPs (one, or K of them as one batched computation), the
Gaussian action head, GAE targets of the two augmented MDPs, and option statistics."""

import math
from typing import Callable, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from o2v_jax import gae as gae_lib
from o2v_jax import losses
from o2v_jax.agents.init import orthogonal

ACTIVATIONS: dict[str, Callable] = {"tanh": nn.tanh, "relu": nn.relu, "swish": nn.swish}
MIN_STD = 1e-3


def choose(greedy, if_greedy: Callable, if_sampled: Callable):
    """The greedy or the sampled value of a choice. A Python bool picks one branch at trace time,
    so training (always sampled) traces only its own; a traced bool [] computes both and selects
    with `where`, so one compiled program serves both modes (`evaluate --decompose`)."""
    if isinstance(greedy, bool):
        return if_greedy() if greedy else if_sampled()
    return jax.tree.map(lambda a, b: jnp.where(greedy, a, b), if_greedy(), if_sampled())


class MLP(nn.Module):
    widths: tuple[int, ...]
    out: int
    activation: str = "tanh"
    out_scale: float = 1.0  # orthogonal gain of the output layer (small for policy heads)
    kernel_init: str = "orthogonal"  # or "lecun_uniform" on every layer, out_scale unused (Brax's MLPs)

    @nn.compact
    def __call__(self, x):
        act = ACTIVATIONS[self.activation]
        lecun = self.kernel_init == "lecun_uniform"
        hidden_init = nn.initializers.lecun_uniform() if lecun else orthogonal(math.sqrt(2.0))
        out_init = nn.initializers.lecun_uniform() if lecun else orthogonal(self.out_scale)
        for i, w in enumerate(self.widths):
            x = act(nn.Dense(w, kernel_init=hidden_init, name=f"hidden_{i}")(x))
        return nn.Dense(self.out, kernel_init=out_init, name="out")(x)


def option_mlps(num_options: int, widths, out: int, activation: str, out_scale: float = 1.0,
                kernel_init: str = "orthogonal") -> nn.Module:
    """K independent MLPs evaluated as one batched computation: x [B, in] -> [B, K, out]."""
    batched = nn.vmap(MLP, variable_axes={"params": 0}, split_rngs={"params": True}, in_axes=None, out_axes=1,
                      axis_size=num_options)
    return batched(widths=tuple(widths), out=out, activation=activation, out_scale=out_scale, kernel_init=kernel_init)


def action_std(scale: jax.Array, max_std: float = 0.0) -> jax.Array:
    """softplus(scale) + MIN_STD, bounded by max_std when > 0 (every policy's std, O2V's too)."""
    std = nn.softplus(scale) + MIN_STD
    return jnp.minimum(std, max_std) if max_std > 0 else std


class GaussianHead(NamedTuple):
    """The action distribution of a raw head output [..., 2A].

    squash=False: mean tanh(loc), std softplus(.) + 1e-3, the sample is the action (O2V's
    decoder). squash=True: Brax's tanh-normal, the action is tanh(sample) and log-probs and
    entropy carry the tanh log-determinant. max_std > 0 bounds the std (of the pre-squash
    Gaussian when squashed), see `action_std`.
    """

    squash: bool
    max_std: float = 0.0

    def split(self, raw):
        loc, scale = jnp.split(raw, 2, axis=-1)
        mean = loc if self.squash else nn.tanh(loc)
        return mean, action_std(scale, self.max_std)

    def sample(self, raw, key, deterministic):
        """(pre-squash sample, action for the environment, log-prob of the sample); `deterministic`
        a bool or a traced bool [] (see `choose`)."""
        mean, std = self.split(raw)
        x = choose(deterministic, lambda: mean, lambda: mean + std * jax.random.normal(key, mean.shape))
        return x, (jnp.tanh(x) if self.squash else x), self.log_prob(raw, x)

    def log_prob(self, raw, x):
        mean, std = self.split(raw)
        logp = losses.gaussian_log_prob(x, mean, std)
        return logp - jnp.sum(_tanh_log_det(x), axis=-1) if self.squash else logp

    def entropy(self, raw, key):
        mean, std = self.split(raw)
        ent = losses.gaussian_entropy(std)
        if not self.squash:
            return ent
        # Like Brax: a one-sample estimate of the squashed entropy's log-determinant term.
        x = mean + std * jax.random.normal(key, mean.shape)
        return ent + jnp.sum(_tanh_log_det(x), axis=-1)

    def std(self, raw):
        return self.split(raw)[1]


def gaussian_head(config) -> GaussianHead:
    """The baselines' action head as `config` (a TrainConfig) sets it."""
    return GaussianHead(squash=config.squash_actions, max_std=config.max_action_std)


def _tanh_log_det(x):
    # log(1 - tanh(x)^2), written stably as Brax (and TFP) do.
    return 2.0 * (jnp.log(2.0) - x - jax.nn.softplus(-2.0 * x))


def two_mdp_targets(rewards, terminations, episode_ends, extras, bootstrap, hparams, normalize: bool,
                    high_value: str, low_value: str) -> dict:
    """GAE for the high MDP (advantage against extras[high_value]) and the low MDP (against
    extras[low_value]), both bootstrapping from `bootstrap`.

    The lambda-returns depend only on rewards, cuts and the bootstrap values, which the two MDPs
    share, so one backward scan serves both; only the advantages differ."""
    est = gae_lib.gae(rewards, extras[high_value], bootstrap, terminations, episode_ends, hparams.discount,
                      hparams.gae_lambda)
    finish = gae_lib.normalize if normalize else (lambda adv: adv)
    return {"option_adv": finish(est.advantages), "option_ret": est.returns,
            "action_adv": finish(est.returns - extras[low_value]), "action_ret": est.returns}


def option_rollout_metrics(extras: dict, num_options: int) -> dict:
    """Mean steps an option stays active, and how often each option is active."""
    option, prev, first = extras["option"], extras["prev_option"], extras["is_first"]
    switches = jnp.sum((option != prev) & ~first) + jnp.sum(first)
    usage = jnp.mean(jax.nn.one_hot(option, num_options), axis=tuple(range(option.ndim)))
    out = {"option_duration": option.size / jnp.maximum(switches, 1)}
    out.update({f"option_usage_{k}": usage[k] for k in range(num_options)})
    return out


class OptionCarry(NamedTuple):
    prev_option: jax.Array  # [B] int32
    is_first: jax.Array  # [B] bool, no o_{t-1} yet (episode start)


class PreviousOptionCarry:
    """The decision state every option agent carries: the previous option and whether the
    episode has just begun. Mixed into agents with a `network` that has `num_options`."""

    @property
    def num_options(self) -> int:
        return self.network.num_options

    def initial_carry(self, num_envs: int) -> OptionCarry:
        return OptionCarry(prev_option=jnp.zeros((num_envs,), jnp.int32), is_first=jnp.ones((num_envs,), bool))

    def carry_from_option(self, prev_option) -> OptionCarry:
        prev_option = jnp.asarray(prev_option, jnp.int32)
        return OptionCarry(prev_option=jnp.maximum(prev_option, 0), is_first=prev_option < 0)

    def next_carry(self, carry, extras: dict, episode_end) -> OptionCarry:
        return OptionCarry(prev_option=extras["option"], is_first=episode_end > 0)

    def rollout_metrics(self, extras: dict) -> dict:
        return option_rollout_metrics(extras, self.num_options)


def termination_and_choice(greedy_options) -> tuple:
    """(greedy termination, greedy choice) of a call-and-return option decision: a pair as given,
    or one flag for both."""
    return greedy_options if isinstance(greedy_options, tuple) else (greedy_options, greedy_options)


def call_and_return(beta_prev, master_logits, carry: OptionCarry, key, deterministic):
    """Terminate o_prev with probability beta_prev [B] (always at an episode's start), then draw
    from pi_O(.|s) = softmax(master_logits) [B, K]: (terminate [B] float, option [B] int32).
    `deterministic` (a bool, or a traced bool []) makes both decisions greedy (terminate where
    beta > 1/2, the argmax of pi_O); a pair (greedy termination, greedy choice) decides them apart,
    which is how `evaluate --decompose` tells which of the two costs a greedy evaluation."""
    greedy_termination, greedy_choice = termination_and_choice(deterministic)
    k_term, k_option = jax.random.split(key)
    terminate = choose(greedy_termination, lambda: beta_prev > 0.5,
                       lambda: jax.random.uniform(k_term, beta_prev.shape) < beta_prev)
    chosen = choose(greedy_choice, lambda: jnp.argmax(master_logits, -1).astype(jnp.int32),
                    lambda: jax.random.categorical(k_option, master_logits).astype(jnp.int32))
    terminate = terminate | carry.is_first
    option = jnp.where(terminate, chosen, carry.prev_option).astype(jnp.int32)
    return terminate.astype(jnp.float32), option
