"""Flat PPO: a Gaussian (or Brax's tanh-Gaussian) policy MLP and a separate value MLP."""

from dataclasses import dataclass

import flax.linen as nn
import jax.numpy as jnp

from o2v_jax import gae as gae_lib
from o2v_jax import losses
from o2v_jax.agents.base import Minibatch
from o2v_jax.agents.common import MLP, GaussianHead, gaussian_head


class PPONetwork(nn.Module):
    action_size: int
    hidden: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    critic_hidden: tuple[int, ...] = (64, 64)
    critic_activation: str = "tanh"
    state_dependent_std: bool = True
    kernel_init: str = "orthogonal"

    def setup(self):
        outputs = (2 if self.state_dependent_std else 1) * self.action_size
        self.policy = MLP(self.hidden, outputs, self.activation, out_scale=0.01, kernel_init=self.kernel_init,
                          name="policy")
        self.value = MLP(self.critic_hidden, 1, self.critic_activation, kernel_init=self.kernel_init, name="value")
        if not self.state_dependent_std:
            # A raw std parameter initialised to 1 (std = softplus(1) + 1e-3), like Brax's 'normal'
            # policy (its default tanh-normal policy takes the std from the network instead).
            self.std_param = self.param("std_param", nn.initializers.ones, (self.action_size,))

    def __call__(self, obs):
        """(raw head output [B, 2A] for GaussianHead, value [B])."""
        raw = self.policy(obs)
        if not self.state_dependent_std:
            raw = jnp.concatenate([raw, jnp.broadcast_to(self.std_param, raw.shape)], axis=-1)
        return raw, self.value(obs)[..., 0]


@dataclass(frozen=True)
class PPOAgent:
    network: PPONetwork
    head: GaussianHead
    obs_size: int
    advantage: str = "gae"  # config.advantage
    loss_groups: tuple[str, ...] = ("ppo",)

    def init(self, key):
        return self.network.init(key, jnp.zeros((1, self.obs_size), jnp.float32))

    def initial_carry(self, num_envs: int):
        return ()  # flat PPO has no decision state across steps

    def carry_from_option(self, prev_option):
        return ()

    def next_carry(self, carry, extras, episode_end):
        return ()

    def act(self, params, obs, carry, key, deterministic: bool = False, greedy_options: bool | None = None):
        del greedy_options  # no options to choose
        raw, value = self.network.apply(params, obs)
        x, action, logp = self.head.sample(raw, key, deterministic)
        return action, {"raw_action": x, "action_logp": logp, "value": value}

    def bootstrap_values(self, params, next_obs, extras):
        return self.network.apply(params, next_obs)[1]

    def bootstrap_from_next_values(self, params, last_next_obs, extras):
        """Segments' bootstraps [h, S] from their values (`extras`, time-major [h, S]) one step
        on, and the value of each segment's last next observation [S, obs] at its end."""
        last = self.network.apply(params, last_next_obs)[1]
        return jnp.concatenate([extras["value"][1:], last[None]], axis=0)

    def value_extras(self, params, obs, extras):
        return {"value": self.network.apply(params, obs)[1]}

    def targets(self, rewards, terminations, episode_ends, extras, bootstrap, hparams, normalize: bool,
                truncations=None):
        """truncations: the time-limit steps to drop (config.drop_truncated), else None."""
        est = gae_lib.gae(rewards, extras["value"], bootstrap, terminations, episode_ends, hparams.discount,
                          hparams.gae_lambda, advantage=self.advantage, truncations=truncations)
        adv = gae_lib.normalize(est.advantages) if normalize else est.advantages
        return {"action_adv": adv, "action_ret": est.returns}

    def loss_terms(self, params, batch: Minibatch, hparams, key):
        raw, value = self.network.apply(params, batch.obs)
        logp = self.head.log_prob(raw, batch.extras["raw_action"])
        pg, stats = losses.ppo_clip_objective(logp, batch.extras["action_logp"], batch.targets["action_adv"],
                                              hparams.clip_eps)
        entropy = self.head.entropy(raw, key).mean()
        value_loss = 0.5 * jnp.mean(jnp.square(value - batch.targets["action_ret"]))
        loss = pg - hparams.action_entropy_coef * entropy + hparams.value_coef * value_loss
        metrics = {"action_pg_loss": pg, "action_value_loss": value_loss, "action_entropy": entropy,
                   "action_approx_kl": stats["approx_kl"], "action_clip_frac": stats["clip_frac"],
                   "action_std": self.head.std(raw).mean()}
        terms = {"ppo": loss}
        if "critic" in self.loss_groups:
            terms["critic"] = hparams.value_coef * value_loss
        return terms, metrics

    def rollout_metrics(self, extras: dict) -> dict:
        return {}


def make_ppo_agent(config, obs_size: int, action_size: int) -> PPOAgent:
    network = PPONetwork(action_size=action_size, hidden=tuple(config.hidden),
                         activation=config.actor_activation or "tanh", critic_hidden=tuple(config.critic_hidden),
                         critic_activation=config.critic_activation,
                         state_dependent_std=config.state_dependent_std, kernel_init=config.kernel_init)
    return PPOAgent(network=network, head=gaussian_head(config), obs_size=obs_size, advantage=config.advantage,
                    # The critic pass comes first, as the option pass does in O2V's alternating update.
                    loss_groups=("critic", "ppo") if config.critic_pass else ("ppo",))
