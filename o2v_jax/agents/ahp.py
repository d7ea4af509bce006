"""AHP, the augmented hierarchical policy (Levy & Shimkin 2011): the option framework as one
flat policy on the augmented state (s, o_prev) whose action is the triple (b, o, a): terminate
b ~ beta_{o_prev}(s) (b = 1 at an episode's start), option o ~ pi_O(.|s) if b else o_prev,
action a ~ pi_o(.|s). One PPO ratio on the joint likelihood, advantage against the augmented
value V(s, o_prev) = (1 - beta_{o_prev}(s)) Q(s, o_prev) + beta_{o_prev}(s) sum_o pi_O(o|s) Q(s, o).
"""

from dataclasses import dataclass
from typing import ClassVar

import jax
import jax.numpy as jnp

from o2v_jax import losses
from o2v_jax.agents.base import Minibatch
from o2v_jax.agents.common import GaussianHead, OptionCarry, call_and_return, gaussian_head, two_mdp_targets
from o2v_jax.agents.dac import OptionCriticAgent, OptionCriticNetwork, option_network
from o2v_jax.agents.ppoc import arrival_value

TINY = 1e-8


def joint_log_prob(beta_prev, master_logits, action_logp, option, terminate, is_first):
    """log P(b, o, a | s, o_prev) [B]: beta_prev [B], master_logits [B, K], action_logp [B] =
    log pi_o(a|s), option [B], terminate [B] in {0, 1}, is_first [B] (b = 1 is certain there)."""
    log_b = jnp.where(terminate > 0, jnp.log(beta_prev + TINY), jnp.log(1.0 - beta_prev + TINY))
    log_b = jnp.where(is_first, 0.0, log_b)
    log_o = jnp.where(terminate > 0, losses.categorical_log_prob(master_logits, option), 0.0)
    return log_b + log_o + action_logp


def augmented_value(beta, q, master_probs, prev_option, is_first):
    """V(s, o_prev) [B]; at an episode's start sum_o pi_O(o|s) Q(s, o)."""
    v = jnp.sum(master_probs * q, -1)
    return jnp.where(is_first, v, arrival_value(beta, q, master_probs, prev_option))


@dataclass(frozen=True)
class AHPAgent(OptionCriticAgent):
    network: OptionCriticNetwork
    head: GaussianHead
    obs_size: int
    loss_groups: tuple[str, ...] = ("joint",)
    # act's greedy_options may be a pair (greedy termination, greedy choice): `call_and_return`.
    split_option_modes: ClassVar[bool] = True

    def act(self, params, obs, carry: OptionCarry, key, deterministic: bool = False,
            greedy_options: bool | None = None):
        greedy_options = deterministic if greedy_options is None else greedy_options
        k_option, k_action = jax.random.split(key)
        actors, beta, master_logits, q = self.network.apply(params, obs)
        beta_prev = losses.select(beta, carry.prev_option)
        terminate, option = call_and_return(beta_prev, master_logits, carry, k_option, greedy_options)
        raw = self.chosen_actor(actors, option)
        x, action, action_logp = self.head.sample(raw, k_action, deterministic)
        extras = {"option": option, "prev_option": carry.prev_option, "is_first": carry.is_first,
                  "terminate": terminate, "raw_action": x,
                  "joint_logp": joint_log_prob(beta_prev, master_logits, action_logp, option, terminate,
                                               carry.is_first),
                  "v_aug": augmented_value(beta, q, jax.nn.softmax(master_logits), carry.prev_option, carry.is_first),
                  "q_option": losses.select(q, option)}
        return action, extras

    def bootstrap_values(self, params, next_obs, extras):
        _, beta, master_logits, q = self.network.apply(params, next_obs)
        return arrival_value(beta, q, jax.nn.softmax(master_logits), extras["option"])

    def targets(self, rewards, terminations, episode_ends, extras, bootstrap, hparams, normalize: bool):
        # option_*: the joint policy's advantage and V(s, o_prev)'s target; action_ret: Q(s, o_t)'s.
        return two_mdp_targets(rewards, terminations, episode_ends, extras, bootstrap, hparams, normalize,
                               high_value="v_aug", low_value="q_option")

    def loss_terms(self, params, batch: Minibatch, hparams, key):
        ex, tg = batch.extras, batch.targets
        actors, beta, master_logits, q = self.network.apply(params, batch.obs)
        raw = self.chosen_actor(actors, ex["option"])
        action_logp = self.head.log_prob(raw, ex["raw_action"])
        beta_prev = losses.select(beta, ex["prev_option"])
        logp = joint_log_prob(beta_prev, master_logits, action_logp, ex["option"], ex["terminate"], ex["is_first"])
        pg, stats = losses.ppo_clip_objective(logp, ex["joint_logp"], tg["option_adv"], hparams.clip_eps)
        option_entropy = losses.categorical_entropy(master_logits).mean()
        action_entropy = self.head.entropy(raw, key).mean()
        master_probs = jax.lax.stop_gradient(jax.nn.softmax(master_logits))
        v_aug = augmented_value(jax.lax.stop_gradient(beta), q, master_probs, ex["prev_option"], ex["is_first"])
        value_loss = 0.5 * jnp.mean(jnp.square(v_aug - tg["option_ret"]))
        q_loss = 0.5 * jnp.mean(jnp.square(losses.select(q, ex["option"]) - tg["action_ret"]))
        loss = (pg - hparams.option_entropy_coef * option_entropy - hparams.action_entropy_coef * action_entropy
                + hparams.value_coef * (value_loss + q_loss))
        metrics = {"joint_pg_loss": pg, "joint_approx_kl": stats["approx_kl"], "joint_clip_frac": stats["clip_frac"],
                   "option_value_loss": value_loss, "action_value_loss": q_loss, "option_entropy": option_entropy,
                   "action_entropy": action_entropy, "termination_prob": jnp.mean(beta_prev),
                   "action_std": self.head.std(raw).mean()}
        return {"joint": loss}, metrics


def make_ahp_agent(config, obs_size: int, action_size: int) -> AHPAgent:
    return AHPAgent(network=option_network(config, action_size), head=gaussian_head(config),
                    obs_size=obs_size)
