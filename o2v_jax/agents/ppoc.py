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

import jax
import jax.numpy as jnp

from o2v_jax import gae as gae_lib
from o2v_jax import losses
from o2v_jax.agents.base import Minibatch
from o2v_jax.agents.common import GaussianHead, option_rollout_metrics, take
from o2v_jax.agents.dac import OptionCarry, OptionCriticNetwork, option_network


def arrival_value(beta: jax.Array, q: jax.Array, master_probs: jax.Array, option: jax.Array) -> jax.Array:
    """U(s, o) = (1 - beta_o(s)) Q(s, o) + beta_o(s) V(s); all [B, K] but option [B] -> [B]."""
    b = take(beta, option)
    return (1.0 - b) * take(q, option) + b * jnp.sum(master_probs * q, -1)


@dataclass(frozen=True)
class PPOCAgent:
    network: OptionCriticNetwork
    head: GaussianHead
    obs_size: int
    loss_groups: tuple[str, ...] = ("option", "action")

    @property
    def num_options(self) -> int:
        return self.network.num_options

    def init(self, key):
        return self.network.init(key, jnp.zeros((1, self.obs_size), jnp.float32))

    def initial_carry(self, num_envs: int) -> OptionCarry:
        return OptionCarry(prev_option=jnp.zeros((num_envs,), jnp.int32), is_first=jnp.ones((num_envs,), bool))

    def carry_from_option(self, prev_option) -> OptionCarry:
        prev_option = jnp.asarray(prev_option, jnp.int32)
        return OptionCarry(prev_option=jnp.maximum(prev_option, 0), is_first=prev_option < 0)

    def next_carry(self, carry, extras, episode_end) -> OptionCarry:
        return OptionCarry(prev_option=extras["option"], is_first=episode_end > 0)

    def act(self, params, obs, carry: OptionCarry, key, deterministic: bool = False):
        k_term, k_option, k_action = jax.random.split(key, 3)
        actors, beta, master_logits, q = self.network.apply(params, obs)
        beta_prev = take(beta, carry.prev_option)
        if deterministic:
            terminate, chosen = beta_prev > 0.5, jnp.argmax(master_logits, -1)
        else:
            terminate = jax.random.uniform(k_term, beta_prev.shape) < beta_prev
            chosen = jax.random.categorical(k_option, master_logits)
        terminate = terminate | carry.is_first
        option = jnp.where(terminate, chosen, carry.prev_option).astype(jnp.int32)
        raw = jnp.take_along_axis(actors, option[:, None, None], axis=1)[:, 0]
        x, action, action_logp = self.head.sample(raw, k_action, deterministic)
        master_probs = jax.nn.softmax(master_logits)
        extras = {"option": option, "prev_option": carry.prev_option, "is_first": carry.is_first,
                  "terminate": terminate.astype(jnp.float32), "raw_action": x, "action_logp": action_logp,
                  "master_logp": losses.categorical_log_prob(master_logits, option),
                  "q_option": take(q, option), "v": jnp.sum(master_probs * q, -1)}
        return action, extras

    def bootstrap_values(self, params, next_obs, extras):
        _, beta, master_logits, q = self.network.apply(params, next_obs)
        return arrival_value(beta, q, jax.nn.softmax(master_logits), extras["option"])

    def targets(self, rewards, terminations, episode_ends, extras, bootstrap, hparams, normalize: bool):
        est = gae_lib.gae(rewards, extras["q_option"], bootstrap, terminations, episode_ends, hparams.discount,
                          hparams.gae_lambda)
        master_adv = extras["q_option"] - extras["v"]
        if normalize:
            return {"action_adv": gae_lib.normalize(est.advantages), "action_ret": est.returns,
                    "master_adv": gae_lib.normalize(master_adv)}
        return {"action_adv": est.advantages, "action_ret": est.returns, "master_adv": master_adv}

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
        term_adv = take(q_sg, ex["prev_option"]) - v_sg + hparams.termination_reg
        beta_prev = take(beta, ex["prev_option"])
        not_first = 1.0 - ex["is_first"].astype(jnp.float32)
        termination_loss = jnp.sum(beta_prev * term_adv * not_first) / jnp.maximum(jnp.sum(not_first), 1.0)

        raw = jnp.take_along_axis(actors, ex["option"][:, None, None], axis=1)[:, 0]
        action_logp = self.head.log_prob(raw, ex["raw_action"])
        action_pg, action_stats = losses.ppo_clip_objective(action_logp, ex["action_logp"], tg["action_adv"],
                                                            hparams.clip_eps)
        action_entropy = self.head.entropy(raw, key).mean()
        value_loss = 0.5 * jnp.mean(jnp.square(take(q, ex["option"]) - tg["action_ret"]))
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

    def rollout_metrics(self, extras: dict) -> dict:
        return option_rollout_metrics(extras, self.num_options)


def make_ppoc_agent(config, obs_size: int, action_size: int) -> PPOCAgent:
    return PPOCAgent(network=option_network(config, action_size), head=GaussianHead(squash=config.squash_actions),
                     obs_size=obs_size)
