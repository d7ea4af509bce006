"""PPOC, the proximal policy option-critic (Klissarov et al. 2017).

Call-and-return options: at each step the previous option terminates with probability
beta_{o_prev}(s) (always at an episode's start); a terminated option is replaced by a sample of
the policy over options pi_O(o|s). Intra-option policies are trained by PPO with advantages
against Q(s, o_t) (bootstrapping from the value upon arrival U(s', o) = (1 - beta_o(s')) Q(s', o)
+ beta_o(s') V(s'), V(s) = sum_o pi_O(o|s) Q(s, o)); terminations by the option-critic
termination gradient with a deliberation margin xi (`termination_reg`); pi_O by PPO on the
steps where it chose, with advantage Q(s, o) - V(s).
"""

from dataclasses import dataclass
from typing import ClassVar

import jax
import jax.numpy as jnp

from o2v_jax import gae as gae_lib
from o2v_jax import losses
from o2v_jax.agents.base import Minibatch
from o2v_jax.agents.common import GaussianHead, OptionCarry, call_and_return, gaussian_head
from o2v_jax.agents.dac import OptionCriticAgent, OptionCriticNetwork, option_network


def arrival_value(beta: jax.Array, q: jax.Array, master_probs: jax.Array, option: jax.Array) -> jax.Array:
    """U(s, o) = (1 - beta_o(s)) Q(s, o) + beta_o(s) V(s); all [B, K] but option [B] -> [B]."""
    b = losses.select(beta, option)
    return (1.0 - b) * losses.select(q, option) + b * jnp.sum(master_probs * q, -1)


@dataclass(frozen=True)
class PPOCAgent(OptionCriticAgent):
    network: OptionCriticNetwork
    head: GaussianHead
    obs_size: int
    loss_groups: tuple[str, ...] = ("option", "action")
    # act's greedy_options may be a pair (greedy termination, greedy choice): `call_and_return`.
    split_option_modes: ClassVar[bool] = True

    def act(self, params, obs, carry: OptionCarry, key, deterministic: bool = False,
            greedy_options: bool | None = None):
        greedy_options = deterministic if greedy_options is None else greedy_options
        k_option, k_action = jax.random.split(key)
        actors, beta, master_logits, q = self.network.apply(params, obs)
        terminate, option = call_and_return(losses.select(beta, carry.prev_option), master_logits, carry, k_option,
                                            greedy_options)
        raw = self.chosen_actor(actors, option)
        x, action, action_logp = self.head.sample(raw, k_action, deterministic)
        master_probs = jax.nn.softmax(master_logits)
        extras = {"option": option, "prev_option": carry.prev_option, "is_first": carry.is_first,
                  "terminate": terminate, "raw_action": x, "action_logp": action_logp,
                  "master_logp": losses.categorical_log_prob(master_logits, option),
                  "q_option": losses.select(q, option), "v": jnp.sum(master_probs * q, -1)}
        return action, extras

    def bootstrap_values(self, params, next_obs, extras):
        _, beta, master_logits, q = self.network.apply(params, next_obs)
        return arrival_value(beta, q, jax.nn.softmax(master_logits), extras["option"])

    def targets(self, rewards, terminations, episode_ends, extras, bootstrap, hparams, normalize: bool):
        est = gae_lib.gae(rewards, extras["q_option"], bootstrap, terminations, episode_ends, hparams.discount,
                          hparams.gae_lambda)
        norm = gae_lib.normalize if normalize else (lambda x: x)
        return {"action_adv": norm(est.advantages), "action_ret": est.returns,
                "master_adv": norm(extras["q_option"] - extras["v"])}

    def loss_terms(self, params, batch: Minibatch, hparams, key):
        ex, tg = batch.extras, batch.targets
        actors, beta, master_logits, q = self.network.apply(params, batch.obs)
        master_probs = jax.nn.softmax(master_logits)
        master_logp = losses.categorical_log_prob(master_logits, ex["option"])
        master_pg, master_stats = losses.ppo_clip_objective(master_logp, ex["master_logp"], tg["master_adv"],
                                                            hparams.clip_eps, mask=ex["terminate"])
        option_entropy = losses.categorical_entropy(master_logits).mean()
        # Termination gradient: terminate less where the previous option is better than average.
        q_sg, v_sg = jax.lax.stop_gradient(q), jax.lax.stop_gradient(jnp.sum(master_probs * q, -1))
        term_adv = losses.select(q_sg, ex["prev_option"]) - v_sg + hparams.termination_reg
        beta_prev = losses.select(beta, ex["prev_option"])
        not_first = 1.0 - ex["is_first"].astype(jnp.float32)
        termination_loss = jnp.sum(beta_prev * term_adv * not_first) / jnp.maximum(jnp.sum(not_first), 1.0)

        raw = self.chosen_actor(actors, ex["option"])
        action_logp = self.head.log_prob(raw, ex["raw_action"])
        action_pg, action_stats = losses.ppo_clip_objective(action_logp, ex["action_logp"], tg["action_adv"],
                                                            hparams.clip_eps)
        action_entropy = self.head.entropy(raw, key).mean()
        value_loss = 0.5 * jnp.mean(jnp.square(losses.select(q, ex["option"]) - tg["action_ret"]))
        terms = {
            "option": master_pg - hparams.option_entropy_coef * option_entropy + termination_loss,
            "action": action_pg - hparams.action_entropy_coef * action_entropy + hparams.value_coef * value_loss,
        }
        metrics = {"option_pg_loss": master_pg, "option_entropy": option_entropy,
                   "option_approx_kl": master_stats["approx_kl"], "option_clip_frac": master_stats["clip_frac"],
                   "termination_loss": termination_loss, "termination_prob": jnp.mean(beta_prev),
                   "action_pg_loss": action_pg, "action_value_loss": value_loss, "action_entropy": action_entropy,
                   "action_approx_kl": action_stats["approx_kl"], "action_clip_frac": action_stats["clip_frac"],
                   "action_std": self.head.std(raw).mean()}
        return terms, metrics


def make_ppoc_agent(config, obs_size: int, action_size: int) -> PPOCAgent:
    return PPOCAgent(network=option_network(config, action_size), head=gaussian_head(config),
                     obs_size=obs_size)
