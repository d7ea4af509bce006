"""DAC+PPO (Zhang & Whiteson 2019): options as two augmented MDPs.

K intra-option actors pi_o(a|s) and termination heads beta_o(s) (each one batched computation
over o), a master policy pi(o|s) and one critic Q(s, o). The high policy is
    pi_H(o | s, o_prev) = (1 - beta_{o_prev}(s)) 1[o = o_prev] + beta_{o_prev}(s) pi(o | s)
(pi(o|s) at an episode's first step), the low policy pi_{o_t}(a|s). PPO on both, advantages
against V_H(s, o_prev) = sum_o pi_H(o|s,o_prev) Q(s,o) and V_L = Q(s, o_t).
"""

from dataclasses import dataclass
import flax.linen as nn
import jax
import jax.numpy as jnp

from o2v_jax import losses
from o2v_jax.agents.base import Minibatch
from o2v_jax.agents.common import (MLP, GaussianHead, OptionCarry, PreviousOptionCarry, choose, gaussian_head,
                                   option_mlps, two_mdp_targets)

TINY = 1e-8  # keeps log pi_H finite where a probability is exactly 0


class OptionCriticNetwork(nn.Module):
    """The network DAC, PPOC and AHP share: per-option actors and terminations, a policy over
    options and a critic Q(s, .)."""

    action_size: int
    num_options: int = 4
    hidden: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    critic_hidden: tuple[int, ...] = (64, 64)
    critic_activation: str = "tanh"
    kernel_init: str = "orthogonal"

    def setup(self):
        k, init = self.num_options, self.kernel_init
        self.actors = option_mlps(k, self.hidden, 2 * self.action_size, self.activation, out_scale=0.01,
                                  kernel_init=init)
        self.terminations = option_mlps(k, self.hidden, 1, self.activation, kernel_init=init)
        self.master = MLP(self.hidden, k, self.activation, out_scale=0.01, kernel_init=init, name="master")
        self.critic = MLP(self.critic_hidden, k, self.critic_activation, kernel_init=init, name="critic")

    def __call__(self, obs):
        """(actor outputs [B, K, 2A], termination probabilities [B, K], master logits [B, K], Q [B, K])."""
        return (self.actors(obs), jax.nn.sigmoid(self.terminations(obs)[..., 0]), self.master(obs),
                self.critic(obs))


def high_policy_probs(beta_prev: jax.Array, master_probs: jax.Array, prev_option: jax.Array,
                      is_first: jax.Array) -> jax.Array:
    """pi_H(. | s, o_prev) [B, K] from beta_{o_prev}(s) [B], pi(.|s) [B, K], o_prev [B], first [B]."""
    stay = jax.nn.one_hot(prev_option, master_probs.shape[-1], dtype=master_probs.dtype)
    mixed = (1.0 - beta_prev)[:, None] * stay + beta_prev[:, None] * master_probs
    return jnp.where(is_first[:, None], master_probs, mixed)


def option_network(config, action_size: int) -> OptionCriticNetwork:
    return OptionCriticNetwork(action_size=action_size, num_options=config.num_options, hidden=tuple(config.hidden),
                               activation=config.actor_activation or "tanh", critic_hidden=tuple(config.critic_hidden),
                               critic_activation=config.critic_activation, kernel_init=config.kernel_init)


class OptionCriticAgent(PreviousOptionCarry):
    """What DAC, PPOC and AHP share: the network, its init and the previous-option carry."""

    def init(self, key):
        return self.network.init(key, jnp.zeros((1, self.obs_size), jnp.float32))

    def chosen_actor(self, actors, option):
        """The raw head output [B, 2A] of each row's option from actors [B, K, 2A]."""
        return losses.select(actors, option, axis=1)


@dataclass(frozen=True)
class DACAgent(OptionCriticAgent):
    network: OptionCriticNetwork
    head: GaussianHead
    obs_size: int
    loss_groups: tuple[str, ...] = ("option", "action")

    def _high(self, params, obs, prev_option, is_first):
        actors, beta, master_logits, q = self.network.apply(params, obs)
        beta_prev = losses.select(beta, prev_option)
        probs = high_policy_probs(beta_prev, jax.nn.softmax(master_logits), prev_option, is_first)
        return actors, probs, q

    def act(self, params, obs, carry: OptionCarry, key, deterministic: bool = False,
            greedy_options: bool | None = None):
        greedy_options = deterministic if greedy_options is None else greedy_options
        k_option, k_action = jax.random.split(key)
        actors, probs, q = self._high(params, obs, carry.prev_option, carry.is_first)
        log_probs = jnp.log(probs + TINY)
        option = choose(greedy_options, lambda: jnp.argmax(probs, -1).astype(jnp.int32),
                        lambda: jax.random.categorical(k_option, log_probs).astype(jnp.int32))
        raw = self.chosen_actor(actors, option)
        x, action, action_logp = self.head.sample(raw, k_action, deterministic)
        extras = {"option": option, "prev_option": carry.prev_option, "is_first": carry.is_first,
                  "raw_action": x, "option_logp": losses.select(log_probs, option), "action_logp": action_logp,
                  "v_high": jnp.sum(probs * q, -1), "q_option": losses.select(q, option)}
        return action, extras

    def bootstrap_values(self, params, next_obs, extras):
        option = extras["option"]
        _, probs, q = self._high(params, next_obs, option, jnp.zeros(option.shape, bool))
        return jnp.sum(probs * q, -1)

    def targets(self, rewards, terminations, episode_ends, extras, bootstrap, hparams, normalize: bool):
        return two_mdp_targets(rewards, terminations, episode_ends, extras, bootstrap, hparams, normalize,
                               high_value="v_high", low_value="q_option")

    def loss_terms(self, params, batch: Minibatch, hparams, key):
        ex, tg = batch.extras, batch.targets
        actors, probs, q = self._high(params, batch.obs, ex["prev_option"], ex["is_first"])
        option_logp = losses.select(jnp.log(probs + TINY), ex["option"])
        option_pg, option_stats = losses.ppo_clip_objective(option_logp, ex["option_logp"], tg["option_adv"],
                                                            hparams.clip_eps)
        option_entropy = -jnp.sum(probs * jnp.log(probs + TINY), -1).mean()
        v_high = jnp.sum(jax.lax.stop_gradient(probs) * q, -1)
        option_value_loss = 0.5 * jnp.mean(jnp.square(v_high - tg["option_ret"]))

        raw = self.chosen_actor(actors, ex["option"])
        action_logp = self.head.log_prob(raw, ex["raw_action"])
        action_pg, action_stats = losses.ppo_clip_objective(action_logp, ex["action_logp"], tg["action_adv"],
                                                            hparams.clip_eps)
        action_entropy = self.head.entropy(raw, key).mean()
        action_value_loss = 0.5 * jnp.mean(jnp.square(losses.select(q, ex["option"]) - tg["action_ret"]))
        terms = {
            "option": option_pg - hparams.option_entropy_coef * option_entropy + hparams.value_coef * option_value_loss,
            "action": action_pg - hparams.action_entropy_coef * action_entropy + hparams.value_coef * action_value_loss,
        }
        metrics = {"option_pg_loss": option_pg, "option_value_loss": option_value_loss,
                   "option_entropy": option_entropy, "option_approx_kl": option_stats["approx_kl"],
                   "option_clip_frac": option_stats["clip_frac"], "action_pg_loss": action_pg,
                   "action_value_loss": action_value_loss, "action_entropy": action_entropy,
                   "action_approx_kl": action_stats["approx_kl"], "action_clip_frac": action_stats["clip_frac"],
                   "action_std": self.head.std(raw).mean()}
        return terms, metrics


def make_dac_agent(config, obs_size: int, action_size: int) -> DACAgent:
    return DACAgent(network=option_network(config, action_size), head=gaussian_head(config),
                    obs_size=obs_size)
