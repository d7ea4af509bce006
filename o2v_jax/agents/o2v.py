"""Option2Vec: options as embedding vectors, an attention encoder for the option policy
P(o_t | s_t, o_{t-1}) and one decoder P(a_t | s_t, o_t) shared by all options.

Value functions (REFERENCE.md, paper Eq. 6-8): the critic gives Q_O[s, .] for all K options;
Vbar[s_t, o_{t-1}] = sum_o P(o | s_t, o_{t-1}) Q_O[s_t, o]. The option policy's advantage is
taken against Vbar[s_t, o_{t-1}], the action policy's against Q_O[s_t, o_t]; both bootstrap
from Vbar[s_{t+1}, o_t].
"""

import functools
import math
from dataclasses import dataclass

import flax.linen as nn
import jax
import jax.numpy as jnp

from o2v_jax import losses
from o2v_jax.agents.base import Minibatch
from o2v_jax.agents.common import (ACTIVATIONS, OptionCarry, PreviousOptionCarry, action_std, choose,
                                   two_mdp_targets)
from o2v_jax.agents.init import orthogonal
from o2v_jax.config import HParams, TrainConfig



class OptionAttention(nn.Module):
    """Multi-head attention of queries [B, Q, d] over the K option embeddings [K, d].

    The parameters are those of `nn.MultiHeadDotProductAttention(num_heads, qkv_features=d,
    out_features=d)` (same names, shapes and init), and so is the output; but the keys and values
    are the same K embeddings for every row, so they are projected once ([K, H, d/H]) instead of
    once per row of the batch ([B, K, H, d/H]): B-fold less work and memory in the key/value
    projections and their gradients, which grow with K.
    """

    num_heads: int
    features: int
    dropout_rate: float = 0.0

    @nn.compact
    def __call__(self, query, embeddings, deterministic: bool = True):
        head_dim = self.features // self.num_heads
        dense = functools.partial(nn.DenseGeneral, axis=-1, features=(self.num_heads, head_dim))
        q = dense(name="query")(query)  # [B, Q, H, dh]
        k = dense(name="key")(embeddings)  # [K, H, dh]
        v = dense(name="value")(embeddings)  # [K, H, dh]
        q = q / jnp.sqrt(head_dim).astype(q.dtype)
        weights = jax.nn.softmax(jnp.einsum("bqhd,khd->bhqk", q, k), axis=-1)  # [B, H, Q, K]
        if self.dropout_rate > 0.0 and not deterministic:
            # As flax's broadcast_dropout: one mask for every row and head.
            weights = nn.Dropout(self.dropout_rate, broadcast_dims=(0, 1))(weights, deterministic=False)
        out = jnp.einsum("bhqk,khd->bqhd", weights, v)  # [B, Q, H, dh]
        return nn.DenseGeneral(features=self.features, axis=(-2, -1), name="out")(out)


def embedding_lookup(table: jax.Array, index: jax.Array) -> jax.Array:
    """table[index] ([K, d], [B] -> [B, d]) as a one-hot matmul.

    Same values and gradient as the gather, but the gather's gradient is a scatter-add of B rows
    into K (on a GPU, B x d atomic adds onto K x d addresses, serialised by contention), while
    this one's is a [K, B] x [B, d] matmul. HIGHEST precision keeps it exact where the default
    would round the table to TF32.
    """
    one_hot = jax.nn.one_hot(index, table.shape[0], dtype=table.dtype)
    return jnp.matmul(one_hot, table, precision=jax.lax.Precision.HIGHEST)


class O2VNetwork(nn.Module):
    action_size: int
    num_options: int = 4
    embed_dim: int = 40
    num_heads: int = 1
    ff_dim: int = 50
    hidden: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    critic_hidden: tuple[int, ...] = (64, 64)
    critic_activation: str = "tanh"
    first_option_hidden: int = 64
    dropout: float = 0.0
    max_action_std: float = 0.0
    detach_embeddings: bool = True
    head_init: str = "orthogonal"  # the baselines' init on the decoder, critic and option heads; or "lecun_normal"

    def setup(self):
        d, k = self.embed_dim, self.num_options
        if self.head_init == "orthogonal":  # as the baselines' MLPs (agents.common.MLP); the encoder keeps Flax's
            hidden, policy_out, value_out = orthogonal(math.sqrt(2.0)), orthogonal(0.01), orthogonal(1.0)
        else:
            hidden = policy_out = value_out = nn.initializers.lecun_normal()
        self.option_embeddings = self.param("option_embeddings", orthogonal(), (k, d))
        self.state_token = nn.Dense(d, name="state_token")
        self.state_norm = nn.LayerNorm(name="state_norm")
        self.attention = OptionAttention(num_heads=self.num_heads, features=d, dropout_rate=self.dropout,
                                         name="attention")
        self.attn_dropout = nn.Dropout(self.dropout)
        self.attn_norm = nn.LayerNorm(name="attn_norm")
        self.ff_in = nn.Dense(self.ff_dim, name="ff_in")
        self.ff_out = nn.Dense(d, name="ff_out")
        self.ff_dropout = nn.Dropout(self.dropout)
        self.ff_norm = nn.LayerNorm(name="ff_norm")
        self.out_norm = nn.LayerNorm(name="out_norm")
        self.option_head = nn.Dense(k, kernel_init=policy_out, name="option_head")
        self.first_hidden = nn.Dense(self.first_option_hidden, kernel_init=hidden, name="first_hidden")
        self.first_head = nn.Dense(k, kernel_init=policy_out, name="first_head")
        self.decoder = [nn.Dense(h, kernel_init=hidden, name=f"decoder_{i}") for i, h in enumerate(self.hidden)]
        self.mean_head = nn.Dense(self.action_size, kernel_init=policy_out, name="mean_head")
        self.std_head = nn.Dense(self.action_size, kernel_init=policy_out, name="std_head")
        self.critic = [nn.Dense(h, kernel_init=hidden, name=f"critic_{i}") for i, h in enumerate(self.critic_hidden)]
        self.q_head = nn.Dense(k, kernel_init=value_out, name="q_head")

    def _embed(self, option: jax.Array, detach: bool) -> jax.Array:
        table = jax.lax.stop_gradient(self.option_embeddings) if detach else self.option_embeddings
        return embedding_lookup(table, option)

    def option_logits(self, obs, prev_option, is_first, deterministic: bool = True):
        """Logits [B, K] of P(o_t | s_t, o_{t-1}); the first-step head where is_first [B]."""
        token = self.state_norm(nn.relu(self.state_token(obs)))  # [B, d]
        query = jnp.stack([token, self._embed(prev_option, detach=False)], axis=1)  # [B, 2, d]
        attended = self.attention(query, self.option_embeddings, deterministic=deterministic)  # [B, 2, d]
        x = self.attn_norm(query + self.attn_dropout(attended, deterministic=deterministic))
        ff = self.ff_out(nn.relu(self.ff_in(x)))
        x = self.out_norm(self.ff_norm(x + self.ff_dropout(ff, deterministic=deterministic)))
        logits = self.option_head(x.reshape(x.shape[0], -1))  # [B, K]
        first_logits = self.first_head(nn.tanh(self.first_hidden(obs)))
        return jnp.where(is_first[:, None], first_logits, logits)

    def action_dist(self, obs, option):
        """Mean and std [B, A] of the Gaussian P(a_t | s_t, o_t)."""
        return self.decode(obs, self._embed(option, self.detach_embeddings))

    def decode(self, obs, embedding):
        """Mean and std [B, A] of the decoder given any embedding vectors [B, d] (used to probe
        what each dimension of an option's embedding does)."""
        x = jnp.concatenate([obs, embedding], axis=-1)
        act = ACTIVATIONS[self.activation]
        for layer in self.decoder:
            x = act(layer(x))
        # ReLU features are unbounded, and so is a softplus std on them: on reacher a few
        # states' std grew into the hundreds while the median stayed < 0.1 (see README).
        return nn.tanh(self.mean_head(x)), action_std(self.std_head(x), self.max_action_std)

    def q_values(self, obs):
        """Q_O[s, .] [B, K]."""
        act = ACTIVATIONS[self.critic_activation]
        x = obs
        for layer in self.critic:
            x = act(layer(x))
        return self.q_head(x)

    def __call__(self, obs, prev_option, is_first, option):
        return self.option_logits(obs, prev_option, is_first), self.action_dist(obs, option), self.q_values(obs)


def option_value(option_logits: jax.Array, q_values: jax.Array) -> jax.Array:
    """Vbar[s, o_prev] = sum_o P(o | s, o_prev) Q_O[s, o]; [..., K] -> [...]."""
    return jnp.sum(jax.nn.softmax(option_logits, axis=-1) * q_values, axis=-1)


O2VCarry = OptionCarry  # (previous option [B], episode-start flag [B])


@dataclass(frozen=True)
class O2VAgent(PreviousOptionCarry):
    network: O2VNetwork
    obs_size: int
    loss_groups: tuple[str, ...] = ("option", "action")

    def init(self, key):
        dummy_obs = jnp.zeros((1, self.obs_size), jnp.float32)
        zero = jnp.zeros((1,), jnp.int32)
        return self.network.init(key, dummy_obs, zero, jnp.zeros((1,), bool), zero)

    def act(self, params, obs, carry: O2VCarry, key, deterministic: bool = False,
            greedy_options: bool | None = None):
        greedy_options = deterministic if greedy_options is None else greedy_options
        net = self.network
        k_option, k_action = jax.random.split(key)
        logits = net.apply(params, obs, carry.prev_option, carry.is_first, method=net.option_logits)
        option = choose(greedy_options, lambda: jnp.argmax(logits, -1).astype(jnp.int32),
                        lambda: jax.random.categorical(k_option, logits).astype(jnp.int32))
        mean, std = net.apply(params, obs, option, method=net.action_dist)
        action = choose(deterministic, lambda: mean, lambda: mean + std * jax.random.normal(k_action, mean.shape))
        q = net.apply(params, obs, method=net.q_values)
        extras = {
            "option": option,
            "prev_option": carry.prev_option,
            "is_first": carry.is_first,
            "option_logp": losses.categorical_log_prob(logits, option),
            "action_logp": losses.gaussian_log_prob(action, mean, std),
            "vbar": option_value(logits, q),
            "q_option": losses.select(q, option),
        }
        return action, extras

    def bootstrap_values(self, params, next_obs, extras):
        net = self.network
        option = extras["option"]
        not_first = jnp.zeros(option.shape, bool)
        logits = net.apply(params, next_obs, option, not_first, method=net.option_logits)
        q = net.apply(params, next_obs, method=net.q_values)
        return option_value(logits, q)

    def value_extras(self, params, obs, extras):
        net = self.network
        logits = net.apply(params, obs, extras["prev_option"], extras["is_first"], method=net.option_logits)
        q = net.apply(params, obs, method=net.q_values)
        return {"vbar": option_value(logits, q),
                "q_option": losses.select(q, extras["option"])}

    def targets(self, rewards, terminations, episode_ends, extras, bootstrap, hparams: HParams, normalize: bool):
        return two_mdp_targets(rewards, terminations, episode_ends, extras, bootstrap, hparams, normalize,
                               high_value="vbar", low_value="q_option")

    def loss_terms(self, params, batch: Minibatch, hparams: HParams, key):
        net = self.network
        ex, tg = batch.extras, batch.targets
        stochastic = net.dropout > 0
        rngs = {"dropout": key} if stochastic else None
        logits = net.apply(
            params, batch.obs, ex["prev_option"], ex["is_first"], deterministic=not stochastic, rngs=rngs,
            method=net.option_logits,
        )
        mean, std = net.apply(params, batch.obs, ex["option"], method=net.action_dist)
        q = net.apply(params, batch.obs, method=net.q_values)

        option_logp = losses.categorical_log_prob(logits, ex["option"])
        option_pg, option_stats = losses.ppo_clip_objective(option_logp, ex["option_logp"], tg["option_adv"], hparams.clip_eps)
        option_entropy = losses.categorical_entropy(logits).mean()
        # The value loss trains the critic only: letting it move P(o|s,o_prev) would make the
        # option policy chase the value targets instead of the advantage.
        vbar = option_value(jax.lax.stop_gradient(logits), q)
        option_value_loss = 0.5 * jnp.mean(jnp.square(vbar - tg["option_ret"]))

        action_logp = losses.gaussian_log_prob(batch.action, mean, std)
        action_pg, action_stats = losses.ppo_clip_objective(action_logp, ex["action_logp"], tg["action_adv"], hparams.clip_eps)
        action_entropy = losses.gaussian_entropy(std).mean()
        q_option = losses.select(q, ex["option"])
        action_value_loss = 0.5 * jnp.mean(jnp.square(q_option - tg["action_ret"]))

        terms = {
            "option": option_pg - hparams.option_entropy_coef * option_entropy + hparams.value_coef * option_value_loss,
            "action": action_pg - hparams.action_entropy_coef * action_entropy + hparams.value_coef * action_value_loss,
        }
        metrics = {
            "option_pg_loss": option_pg,
            "option_value_loss": option_value_loss,
            "option_entropy": option_entropy,
            "option_approx_kl": option_stats["approx_kl"],
            "option_clip_frac": option_stats["clip_frac"],
            "action_pg_loss": action_pg,
            "action_value_loss": action_value_loss,
            "action_entropy": action_entropy,
            "action_approx_kl": action_stats["approx_kl"],
            "action_clip_frac": action_stats["clip_frac"],
            "action_std": std.mean(),
        }
        return terms, metrics


def make_o2v_agent(config: TrainConfig, obs_size: int, action_size: int) -> O2VAgent:
    network = O2VNetwork(
        action_size=action_size,
        num_options=config.num_options,
        embed_dim=config.embed_dim,
        num_heads=config.num_heads,
        ff_dim=config.ff_dim,
        hidden=tuple(config.hidden),
        # tanh, not the authors' ReLU: on ReLU features the softplus std is unbounded, and on
        # reacher it grew into the hundreds in a few states and the return collapsed (README).
        activation=config.actor_activation or "tanh",
        critic_hidden=tuple(config.critic_hidden),
        critic_activation=config.critic_activation,
        first_option_hidden=config.first_option_hidden,
        dropout=config.dropout,
        max_action_std=config.max_action_std,
        detach_embeddings=config.detach_embeddings,
        head_init=config.o2v_init,
    )
    return O2VAgent(network=network, obs_size=obs_size)
