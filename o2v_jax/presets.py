"""Per-environment default configurations.

Two families: `cpu` (the paper's protocol at a size two CPU cores finish in minutes: 8192
samples per update, 1M steps, gamma 0.99, lambda 0.95) and `gpu` (Brax scale: thousands of envs,
tens of millions of steps, Brax's tuned PPO settings per task where Brax published them, with our agents'
measured changes on top: `_OUR_GPU_CHANGES`; `brax_ppo` keeps Brax's own).
"""

from dataclasses import replace

from o2v_jax.config import HParams, TrainConfig


def cpu_base(env: str) -> TrainConfig:
    return TrainConfig(
        env=env, total_steps=1_000_000, num_envs=128, unroll_length=64, num_epochs=4, num_minibatches=32,
        hparams=HParams(discount=0.99, gae_lambda=0.95, clip_eps=0.2, learning_rate=3e-4),
    )


def gpu_base(env: str) -> TrainConfig:
    # Brax's ant settings: 4096 envs x 80 steps (Brax: 32 minibatches of 2048 x unroll 5),
    # 4 epochs, clip 0.3, discount 0.97, reward scaling 10, entropy 1e-2, no gradient clipping,
    # Brax's value network (5 x 256 swish). With clipping at 0.5 the critic's gradient (norm
    # ~300 at this reward scale) left the policies almost no step (return 307 at 62M on ant).
    # Two minibatch steps per update-loop body: the same steps, and 2.2% / 2.7% more O2V SPS than the rolled loop
    # on ant at 4096 envs in two processes on an H100 (sessions 61 and 62; benchmarks/README.md)
    return TrainConfig(
        env=env, total_steps=50_000_000, num_envs=4096, unroll_length=80, num_epochs=4, num_minibatches=32,
        critic_hidden=(256,) * 5, critic_activation="swish", update_unroll=2,
        hparams=HParams(discount=0.97, gae_lambda=0.95, clip_eps=0.3, learning_rate=3e-4, max_grad_norm=0.0,
                        reward_scaling=10.0, action_entropy_coef=1e-2, option_entropy_coef=1e-2),
    )


def _hp(config: TrainConfig, **kw) -> TrainConfig:
    return replace(config, hparams=replace(config.hparams, **kw))


def point_goals(accelerator: bool) -> TrainConfig:
    base = TrainConfig(
        env="point_goals", total_steps=30_720, num_envs=16, unroll_length=32, num_epochs=4, num_minibatches=4,
        episode_length=50, iterations_per_chunk=10, hparams=HParams(discount=0.95, learning_rate=1e-3),
    )
    return replace(base, num_envs=1024, total_steps=2_000_000, iterations_per_chunk=0) if accelerator else base


# Brax's published PPO settings (brax/training/learner notebook) expressed as (num_envs,
# unroll_length, epochs, total_steps, hparams); tasks Brax tuned only for SAC keep gpu_base.
_GPU_OVERRIDES = {
    "halfcheetah": dict(num_envs=2048, unroll_length=160, num_epochs=8,
                        hp=dict(discount=0.95, reward_scaling=1.0, action_entropy_coef=1e-3)),
    "humanoid": dict(num_envs=2048, unroll_length=160, num_epochs=8,
                     hp=dict(discount=0.97, reward_scaling=0.1, action_entropy_coef=1e-3)),
    "humanoidstandup": dict(num_envs=2048, unroll_length=240, num_epochs=8, total_steps=100_000_000,
                            hp=dict(discount=0.97, reward_scaling=0.1, learning_rate=6e-4)),
    "reacher": dict(num_envs=2048, unroll_length=200, num_epochs=8, action_repeat=4,
                    hp=dict(discount=0.95, reward_scaling=5.0, action_entropy_coef=1e-3)),
    "inverted_pendulum": dict(num_envs=2048, unroll_length=80, total_steps=2_000_000),
    "inverted_double_pendulum": dict(num_envs=2048, unroll_length=80, total_steps=20_000_000),
    "hopper": dict(hp=dict(reward_scaling=1.0, action_entropy_coef=1e-3)),
    "walker2d": dict(hp=dict(reward_scaling=1.0, action_entropy_coef=1e-3)),
    "swimmer": dict(hp=dict(reward_scaling=1.0, discount=0.995, action_entropy_coef=1e-3)),
}


# Where our own agents (O2V and the baselines with this engine's networks) part from Brax's published settings,
# each measured at Brax scale (experiments/README.md). Brax's PPO in this engine (`brax_ppo`) and Brax's trainer keep
# the published ones.
# halfcheetah, discount 0.95 -> 0.99 (one NVIDIA H100, 20M steps, one seed each, sessions 61-63): at 0.95 O2V ends at
# 2,055 and our PPO with O2V's networks at 2,061, where Brax's PPO reaches 6,207; O2V at 0.99 reaches 5,576 (and
# 5,178 with the protocol's clip 0.2 and gradient clip 0.5 besides).
_OUR_GPU_CHANGES = {
    "halfcheetah": dict(discount=0.99),
}


# Brax PPO's unroll_length per task (its GAE horizon); our unroll_length is Brax's
# batch_size * num_minibatches * unroll_length / num_envs, the steps per env per update.
_BRAX_GAE_HORIZON = {"ant": 5, "halfcheetah": 20, "humanoid": 10, "humanoidstandup": 15, "reacher": 50,
                     "point_goals": 4}


def brax_ppo(env: str, algo: str = "ppo") -> TrainConfig:
    """Brax's own PPO, as exactly as this engine expresses it: flat PPO with Brax's networks
    (policy 4 x 32 swish whose output gives a tanh-Gaussian's mean and std, value 5 x 256 swish,
    both LeCun-uniform initialised), GAE over Brax's short unrolls, and Brax's published sizes and
    hyperparameters (`brax_gpu`, without our agents' changes).
    Like Brax: GAE targets are recomputed with the current value net in every minibatch step
    (recompute_advantages), the policy advantage is r_t + gamma G_{t+1} - V_t (advantage=
    "brax"), not GAE's G_t - V_t, Adam's eps is optax's 1e-8 (adam_eps), the normaliser is
    updated before the update (normalizer_first) and does not clip (obs_clip 0), and every env
    restarts from its first reset state all run (refresh_resets off), and a time-limit step
    trains nothing (drop_truncated; Brax's truncation mask).
    `algo` another baseline (dac, ppoc, ahp): the same networks, sizes and optimiser; the
    recompute only where its values can be recomputed, Brax's advantage and truncation mask
    only for flat PPO."""
    from o2v_jax.agents import VALUE_RECOMPUTING

    base = brax_gpu(env)
    return replace(base, algo=algo, hidden=(32,) * 4, actor_activation="swish", critic_hidden=(256,) * 5,
                   critic_activation="swish", squash_actions=True, state_dependent_std=True,
                   kernel_init="lecun_uniform", gae_horizon=_BRAX_GAE_HORIZON.get(env, 5),
                   recompute_advantages=algo in VALUE_RECOMPUTING, advantage="brax" if algo == "ppo" else "gae",
                   drop_truncated=algo == "ppo", adam_eps=1e-8, normalizer_first=True, obs_clip=0.0,
                   refresh_resets=False)


def brax_gpu(env: str) -> TrainConfig:
    """`gpu_base` with Brax's published PPO settings for `env`: what Brax's PPO gets."""
    override = dict(_GPU_OVERRIDES.get(env, {}))
    hp = override.pop("hp", {})
    return _hp(replace(gpu_base(env), **override), **hp)


def preset(env: str, accelerator: bool) -> TrainConfig:
    """The default configuration for `env` on a CPU (accelerator=False) or a GPU (Brax's settings, with our
    agents' measured changes)."""
    if env.startswith("point_goals"):
        return replace(point_goals(accelerator), env=env)
    if not accelerator:
        return cpu_base(env)
    return _hp(brax_gpu(env), **_OUR_GPU_CHANGES.get(env, {}))


# The authors' update (REFERENCE.md): 8192 samples per update, minibatch 64, 10 epochs per
# loss (DAC: 5), gamma 0.99, lambda 0.95, clip 0.2, Adam 3e-4, gradient clip 0.5, separate
# option and action passes, time limits terminal, 1M steps.
_PAPER_EPOCHS = {"dac": 5}


def paper(env: str, algo: str, num_envs: int = 256) -> TrainConfig:
    """The paper's MuJoCo protocol in this engine. The authors ran 4 workers x 2048 steps; here
    the same 8192 samples per update come from `num_envs` envs x 8192/num_envs steps, so a seed
    takes 8192/num_envs sequential steps per update instead of 2048 (the GPU's latency sets the
    run time, see experiments/README.md)."""
    if 8192 % num_envs:
        raise ValueError(f"num_envs must divide 8192, got {num_envs}")
    total_steps = 1_000_000
    return TrainConfig(
        env=env, algo=algo, total_steps=total_steps, num_envs=num_envs, unroll_length=8192 // num_envs,
        num_epochs=_PAPER_EPOCHS.get(algo, 10), num_minibatches=8192 // 64, update_mode="alternating",
        bootstrap_truncation=False, iterations_per_chunk=4,
        # Unstaggered, 256 envs' 1,000-step episodes all end every 256k steps, none in the last 10% that
        # the final return averages (a GPU row's came from 786k until session 51); 64 envs' end every 64k.
        stagger_episodes=num_envs * TrainConfig.episode_length > total_steps // 10,
        hparams=HParams(discount=0.99, gae_lambda=0.95, clip_eps=0.2, learning_rate=3e-4, max_grad_norm=0.5,
                        option_entropy_coef=0.01, action_entropy_coef=0.0),
    )
