"""Configuration: a frozen dataclass of static (shape-setting) settings and a small pytree of
scalar hyperparameters that a sweep can vmap."""

import dataclasses
from dataclasses import dataclass, field

import flax.struct
import jax.numpy as jnp

from o2v_jax.gae import ADVANTAGES

UPDATE_MODES = ("joint", "alternating")
UPDATE_CARRIES = ("flat", "tree")
ACTIVATIONS = ("tanh", "relu", "swish")
KERNEL_INITS = ("orthogonal", "lecun_uniform")  # the baselines' MLPs; o2v's layers: O2V_INITS
O2V_INITS = ("orthogonal", "lecun_normal")  # o2v's decoder, critic and option heads


class HParams(flax.struct.PyTreeNode):
    """Scalar hyperparameters: leaves of a pytree, so `jax.vmap` can sweep them."""

    learning_rate: float = 3e-4
    clip_eps: float = 0.2
    discount: float = 0.99
    gae_lambda: float = 0.95
    option_entropy_coef: float = 0.01
    action_entropy_coef: float = 0.0
    value_coef: float = 0.5
    max_grad_norm: float = 0.5  # 0 disables clipping
    reward_scaling: float = 1.0
    termination_reg: float = 0.01  # PPOC's deliberation margin xi in the termination gradient

    def as_arrays(self) -> "HParams":
        return HParams(**{f.name: jnp.asarray(getattr(self, f.name), jnp.float32) for f in dataclasses.fields(self)})


@dataclass(frozen=True)
class TrainConfig:
    """Everything that fixes shapes or the program's structure (static under jit)."""

    env: str = "ant"
    """Environment name from `o2v_jax.envs.ENV_NAMES`."""
    algo: str = "o2v"
    """Agent name from `o2v_jax.agents.AGENT_NAMES`."""
    total_steps: int = 500_000
    """Environment steps per seed (rounded up to whole iterations)."""
    num_envs: int = 128
    """Parallel environments per seed."""
    unroll_length: int = 64
    """Steps per environment per iteration; num_envs * unroll_length samples feed one update."""
    num_epochs: int = 4
    """Passes over each batch."""
    num_minibatches: int = 32
    """Minibatches per epoch; must divide num_envs * unroll_length."""
    episode_length: int = 1000
    """Time limit; reaching it truncates the episode (bootstrapped, not terminal)."""
    action_repeat: int = 1
    """Physics steps per agent step."""
    solver_iterations: int = 0
    """MJX constraint-solver (Newton) iterations per physics step; 0: the env's own (Brax: 1 on ant
    and humanoid, 4 on hopper, halfcheetah, walker2d; elsewhere the XML's, 8 on humanoidstandup)."""
    solver_ls_iterations: int = 0
    """Line-search iterations per solver iteration; 0: the env's own (4 on ant and humanoid, 50 on
    the others above). 8 keeps most envs' physics bit for bit at a fraction of the cost."""
    num_options: int = 4
    """K, the number of options (rows of `option_embeddings`)."""
    embed_dim: int = 40
    """d, the width of an option embedding and of the encoder's tokens."""
    num_heads: int = 1
    """Attention heads of the option-policy encoder; must divide embed_dim."""
    ff_dim: int = 50
    """Hidden width of the encoder's feed-forward block."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the action decoder."""
    critic_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the critic Q_O[s, .]."""
    critic_activation: str = "tanh"
    """Critic activation: tanh, relu or swish."""
    actor_activation: str = ""
    """Policy-network activation; '' is tanh (the authors' O2V decoder: relu, see README)."""
    squash_actions: bool = False
    """Baselines: Brax's tanh-Gaussian (action = tanh(sample)) instead of a Gaussian with tanh mean."""
    state_dependent_std: bool = True
    """PPO: std from the policy network (True, also Brax's tanh-normal) or one learned parameter per action dim."""
    kernel_init: str = "orthogonal"
    """Baselines' MLP weights: 'orthogonal' (gain sqrt 2, policy outputs 0.01) or Brax's 'lecun_uniform'."""
    o2v_init: str = "orthogonal"
    """O2V's decoder, critic and option-logit heads: the baselines' orthogonal (gain sqrt 2 on hidden
    layers, 0.01 on the action and option heads, 1 on Q_O) or Flax's LeCun normal (before session 21);
    the encoder keeps Flax's."""
    first_option_hidden: int = 64
    """Hidden width of the first-step option head P(o_0 | s_0)."""
    dropout: float = 0.0
    """Dropout in the encoder during updates (authors: 0.2; here 0 keeps PPO's ratio on-policy)."""
    max_action_std: float = 0.0
    """Upper bound on the policy's action std, every algorithm (0: none, the authors' softplus heads)."""
    detach_embeddings: bool = True
    """Stop gradients from the decoder and critic into the embeddings (the authors' choice)."""
    update_mode: str = "joint"
    """'joint': one loss for both policies; 'alternating': option epochs, then action epochs (authors)."""
    critic_pass: bool = False
    """ppo only: a value-loss-only pass before the PPO pass ('joint': the value loss counts twice),
    what a one-option O2V's option pass does to its critic; a control for that ablation."""
    bootstrap_truncation: bool = True
    """Bootstrap at time limits (True) or treat them as terminal like the authors (False)."""
    drop_truncated: bool = False
    """ppo only: a time-limit step trains nothing (advantage 0, its own value as target) and the
    step before it bootstraps from the last observation's value, as Brax PPO's truncation mask
    does; False: it trains as a step that bootstraps from the true final observation."""
    normalize_observations: bool = True
    """Running mean/std normalisation of observations inside the loop."""
    obs_clip: float = 10.0
    """Clip normalised observations to +-obs_clip; 0: no clip (Brax's normaliser has none)."""
    normalizer_first: bool = False
    """Update the observation normaliser with the rollout before the update, whose losses then
    normalise with the new statistics (Brax PPO); False: after the update, so the update sees
    the statistics the rollout acted with."""
    refresh_resets: bool = True
    """After every chunk, give the envs fresh initial states for their next resets; False keeps
    each env's first reset state for the whole run, as Brax's AutoResetWrapper does."""
    stagger_episodes: bool = False
    """Start each env's first episode (and its first after a task switch) at a uniformly random
    step of its time limit, cut short there as a time limit, so that many envs' fixed-length
    episodes end spread over the run: unstaggered, 256 envs x 1,000 steps all end on one step
    every 256k steps, none in a 1M-step run's last 10%. False: every env starts at 0 (Brax)."""
    normalize_advantages: bool = True
    """Standardise each advantage over the whole batch (authors' choice)."""
    gae_horizon: int = 0
    """Cut GAE into segments of this many steps, each bootstrapping from its last value (Brax
    PPO's unroll_length); 0: one segment per unroll. Must divide unroll_length."""
    recompute_advantages: bool = False
    """Recompute each minibatch's GAE targets with the current parameters at every minibatch
    step, over whole gae_horizon segments, advantages standardised per minibatch (Brax PPO);
    False: once per rollout, at the acting parameters (cleanrl, SB3). o2v and ppo only."""
    adam_eps: float = 1e-5
    """Adam's epsilon: 1e-5 (the authors', cleanrl's); 1e-8 is optax's default, which Brax PPO uses."""
    advantage: str = "gae"
    """PPO's policy advantage: 'gae', G^lambda_t - V_t (cleanrl, SB3, the authors); 'brax',
    r_t + gamma G^lambda_{t+1} - V_t, Brax PPO's compute_gae (lambda 1 for the first step). ppo only."""
    step_metrics: bool = False
    """Log losses, KL and clip fractions as means over every minibatch step (as Brax and SB3
    do; ~15% more kernels per O2V step, counted on CPU). Default: once per iteration, after
    the update, at the updated parameters on up to 65,536 rows of the batch."""
    update_carry: str = "flat"
    """What the minibatch loop carries: 'flat', the params as one vector [P] that the loss
    unravels (on a GPU, one slice copy per weight array and step: 22 of O2V's 199 launches);
    'tree', the param tree itself. Gradient clipping and Adam run on one flat vector in both."""
    update_unroll: int = 1
    """Minibatch steps per pass of the update loop's body (`lax.scan`'s unroll). Same steps in the
    same order; on a GPU each loop iteration costs a launch of its own and XLA fuses only inside
    one body, so >1 trades compile time for fewer, larger fusions (see benchmarks/README.md); the GPU
    presets take 2."""
    iterations_per_chunk: int = 0
    """Iterations per jitted chunk between host logs; 0 picks about 20 log points per run."""
    seed: int = 0
    """Base PRNG seed; seed i of a vmapped run uses fold_in(seed, first_seed + i)."""
    num_seeds: int = 1
    """Independent seeds trained together under `jax.vmap`."""
    first_seed: int = 0
    """Index of the first of them: seed i of the run uses fold_in(seed, first_seed + i), so a run
    with first_seed=5 trains seeds 5-9, new to a five-seed run of 0-4."""
    transfer_env: str = ""
    """Transfer: the task the run switches to after `transfer_at` steps ('' = no switch); params,
    optimiser, normaliser and options carry over, the envs restart on the new task."""
    transfer_at: int = 0
    """Transfer: env steps per seed on the first task (rounded up to whole chunks)."""
    freeze_embeddings_on_transfer: bool = False
    """Transfer: stop updating `option_embeddings` after the switch (the authors tried both)."""
    hparams: HParams = field(default_factory=HParams)
    """Scalar hyperparameters (vmappable)."""

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.unroll_length

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def steps_per_iteration(self) -> int:
        return self.batch_size * self.action_repeat

    @property
    def num_iterations(self) -> int:
        return max(1, -(-self.total_steps // self.steps_per_iteration))

    @property
    def chunk_iterations(self) -> int:
        if self.iterations_per_chunk > 0:
            return min(self.iterations_per_chunk, self.num_iterations)
        return max(1, self.num_iterations // 20)

    @property
    def num_chunks(self) -> int:
        return -(-self.num_iterations // self.chunk_iterations)

    @property
    def switch_chunk(self) -> int | None:
        """Transfer runs: the chunk that starts on the second task (transfer_at rounded up)."""
        if not self.transfer_env:
            return None
        return -(-self.transfer_at // (self.chunk_iterations * self.steps_per_iteration))

    @property
    def switch_step(self) -> int | None:
        """Transfer runs: the step per seed at which the second task starts (switch_chunk's first)."""
        if not self.transfer_env:
            return None
        return self.switch_chunk * self.chunk_iterations * self.steps_per_iteration

    @property
    def steps_total(self) -> int:
        """Steps a run really takes per seed: total_steps rounded up to whole chunks."""
        return self.num_chunks * self.chunk_iterations * self.steps_per_iteration


class ConfigError(ValueError):
    """A configuration that cannot run; raised before anything is compiled."""


def parse_overrides(items: list[str], flag: str = "--set") -> dict:
    """`field=value` strings (a script's `flag`, e.g. ablations) -> TrainConfig changes, each
    value parsed as the field's type: true/false for bools, comma-separated ints for tuples.
    A scalar hyperparameter's name (an HParams field, e.g. option_entropy_coef) goes into a
    dict under "hparams"; `with_overrides` applies both."""
    fields = {f.name for f in dataclasses.fields(TrainConfig)} - {"hparams", "seed"}
    hparam_fields = {f.name for f in dataclasses.fields(HParams)}
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in fields | hparam_fields:
            raise ConfigError(f"{flag} takes FIELD=VALUE with a TrainConfig or HParams field, got {item!r}")
        default = getattr(TrainConfig() if name in fields else HParams(), name)
        try:
            if isinstance(default, bool):
                if value not in ("true", "false"):
                    raise ValueError
                parsed = value == "true"
            elif isinstance(default, tuple):
                parsed = tuple(int(v) for v in value.split(","))
            else:
                parsed = type(default)(value)
        except ValueError:
            kind = "true or false" if isinstance(default, bool) else type(default).__name__
            raise ConfigError(f"{flag} {name} takes {kind}, got {value!r}") from None
        if name in fields:
            out[name] = parsed
        else:
            out.setdefault("hparams", {})[name] = parsed
    return out


def with_overrides(config: TrainConfig, items: list[str], flag: str = "--set") -> TrainConfig:
    """`config` with the `field=value` changes of `parse_overrides` applied."""
    changes = parse_overrides(items, flag)
    hparams = changes.pop("hparams", None)
    if hparams:
        changes["hparams"] = config.hparams.replace(**hparams)
    return dataclasses.replace(config, **changes)


def validate(config: TrainConfig) -> None:
    from o2v_jax.agents import AGENT_NAMES
    from o2v_jax.envs import ENV_NAMES

    if config.env not in ENV_NAMES:
        raise ConfigError(f"unknown env {config.env!r}; valid: {', '.join(ENV_NAMES)}")
    if config.algo not in AGENT_NAMES:
        raise ConfigError(f"unknown algo {config.algo!r}; valid: {', '.join(AGENT_NAMES)}")
    positive = (
        "total_steps num_envs unroll_length num_epochs num_minibatches episode_length "
        "action_repeat num_options embed_dim num_heads ff_dim first_option_hidden num_seeds"
    ).split()
    for name in positive:
        if getattr(config, name) <= 0:
            raise ConfigError(f"{name} must be positive, got {getattr(config, name)}")
    if config.solver_iterations < 0 or config.solver_ls_iterations < 0:
        raise ConfigError("solver_iterations and solver_ls_iterations must be >= 0 (0: the env's own)")
    if config.solver_iterations or config.solver_ls_iterations:
        from o2v_jax.envs import SOLVER_TUNABLE

        for name in filter(None, (config.env, config.transfer_env)):
            if name not in SOLVER_TUNABLE:
                raise ConfigError(f"solver_iterations / solver_ls_iterations apply to the MJX tasks "
                                  f"({', '.join(SOLVER_TUNABLE)}), not {name!r}")
    if config.iterations_per_chunk < 0:
        raise ConfigError("iterations_per_chunk must be >= 0")
    if config.first_seed < 0:
        raise ConfigError(f"first_seed must be >= 0, got {config.first_seed}")
    for name in ("hidden", "critic_hidden"):
        widths = getattr(config, name)
        if not widths or any(h <= 0 for h in widths):
            raise ConfigError(f"{name} widths must be positive, got {widths}")
    if config.kernel_init not in KERNEL_INITS:
        raise ConfigError(f"unknown kernel_init {config.kernel_init!r}; valid: {', '.join(KERNEL_INITS)}")
    if config.kernel_init != "orthogonal" and config.algo == "o2v":
        raise ConfigError(f"kernel_init {config.kernel_init!r} applies to the baselines' MLPs; o2v's layers take "
                          f"o2v_init ({', '.join(O2V_INITS)})")
    if config.o2v_init not in O2V_INITS:
        raise ConfigError(f"unknown o2v_init {config.o2v_init!r}; valid: {', '.join(O2V_INITS)}")
    if config.actor_activation not in ("",) + ACTIVATIONS:
        raise ConfigError(f"unknown actor_activation {config.actor_activation!r}; valid: {', '.join(ACTIVATIONS)}")
    if config.gae_horizon < 0 or (config.gae_horizon and config.unroll_length % config.gae_horizon):
        raise ConfigError(f"gae_horizon {config.gae_horizon} must be 0 or divide unroll_length {config.unroll_length}")
    if config.recompute_advantages:
        from o2v_jax.agents import VALUE_RECOMPUTING

        if config.algo not in VALUE_RECOMPUTING:
            raise ConfigError(f"recompute_advantages: algo {config.algo!r} cannot recompute its values; "
                              f"supported: {', '.join(VALUE_RECOMPUTING)}")
        if not config.gae_horizon:
            raise ConfigError("recompute_advantages needs gae_horizon > 0 (the segments a minibatch holds)")
        segments = config.batch_size // config.gae_horizon
        if segments % config.num_minibatches:
            raise ConfigError(f"recompute_advantages: {segments} segments of gae_horizon {config.gae_horizon} steps "
                              f"are not divisible by num_minibatches = {config.num_minibatches}")
    if config.critic_activation not in ACTIVATIONS:
        raise ConfigError(f"unknown critic_activation {config.critic_activation!r}; valid: {', '.join(ACTIVATIONS)}")
    if config.batch_size % config.num_minibatches:
        raise ConfigError(
            f"num_envs * unroll_length = {config.batch_size} is not divisible by "
            f"num_minibatches = {config.num_minibatches}"
        )
    if config.embed_dim % config.num_heads:
        raise ConfigError(f"embed_dim {config.embed_dim} is not divisible by num_heads {config.num_heads}")
    if config.advantage not in ADVANTAGES:
        raise ConfigError(f"unknown advantage {config.advantage!r}; valid: {', '.join(ADVANTAGES)}")
    if config.advantage != "gae" and config.algo != "ppo":
        raise ConfigError(f"advantage {config.advantage!r} is flat PPO's; algo {config.algo!r} uses 'gae'")
    if config.drop_truncated and config.algo != "ppo":
        raise ConfigError(f"drop_truncated is flat PPO's (Brax PPO's); algo {config.algo!r}")
    if config.drop_truncated and not config.bootstrap_truncation:
        raise ConfigError("drop_truncated needs bootstrap_truncation (with time limits terminal, a time limit "
                          "and a termination look the same)")
    if config.update_carry not in UPDATE_CARRIES:
        raise ConfigError(f"unknown update_carry {config.update_carry!r}; valid: {', '.join(UPDATE_CARRIES)}")
    if config.update_unroll < 1:
        raise ConfigError(f"update_unroll must be >= 1 (1: no unrolling), got {config.update_unroll}")
    if config.update_mode not in UPDATE_MODES:
        raise ConfigError(f"unknown update_mode {config.update_mode!r}; valid: {', '.join(UPDATE_MODES)}")
    if config.critic_pass and config.algo != "ppo":
        raise ConfigError(f"critic_pass is flat PPO's (a one-option O2V has one already); algo {config.algo!r}")
    if not config.obs_clip >= 0:
        raise ConfigError(f"obs_clip must be >= 0 (0: no clip), got {config.obs_clip}")
    if not config.adam_eps > 0:
        raise ConfigError(f"adam_eps must be > 0, got {config.adam_eps}")
    if config.max_action_std < 0:
        raise ConfigError(f"max_action_std must be >= 0 (0: unbounded), got {config.max_action_std}")
    if not 0.0 <= config.dropout < 1.0:
        raise ConfigError(f"dropout must be in [0, 1), got {config.dropout}")
    if config.transfer_env:
        if config.transfer_env not in ENV_NAMES:
            raise ConfigError(f"unknown transfer env {config.transfer_env!r}; valid: {', '.join(ENV_NAMES)}")
        if not 0 < config.transfer_at < config.total_steps:
            raise ConfigError(f"transfer_at ({config.transfer_at}) must be in (0, total_steps={config.total_steps})")
        if config.switch_chunk >= config.num_chunks:
            per_chunk = config.chunk_iterations * config.steps_per_iteration
            raise ConfigError(f"transfer_at ({config.transfer_at}) rounds up to whole chunks of {per_chunk} steps "
                              f"and reaches the end of the run: lower --iterations-per-chunk or --transfer-at")
    elif config.transfer_at or config.freeze_embeddings_on_transfer:
        raise ConfigError("transfer_at and freeze_embeddings_on_transfer need a transfer_env")
    hp = config.hparams
    if not 0.0 < hp.discount <= 1.0 or not 0.0 <= hp.gae_lambda <= 1.0:
        raise ConfigError("discount must be in (0, 1] and gae_lambda in [0, 1]")
    if hp.termination_reg < 0:
        raise ConfigError(f"termination_reg must be >= 0, got {hp.termination_reg}")
    if hp.learning_rate <= 0 or hp.clip_eps <= 0 or hp.max_grad_norm < 0:
        raise ConfigError("learning_rate and clip_eps must be positive, max_grad_norm >= 0 (0: no clipping)")


def to_dict(config: TrainConfig) -> dict:
    out = dataclasses.asdict(config)
    out["hparams"] = {f.name: getattr(config.hparams, f.name) for f in dataclasses.fields(config.hparams)}
    out["hidden"] = list(config.hidden)
    out["critic_hidden"] = list(config.critic_hidden)
    return out


def from_dict(data: dict) -> TrainConfig:
    data = dict(data)
    # A config saved before o2v_init existed (sessions 1-19) is a LeCun-normal O2V; the field's
    # default became orthogonal in session 21, which such a run's network never was.
    data.setdefault("o2v_init", "lecun_normal")
    data["hparams"] = HParams(**data.get("hparams", {}))
    data["hidden"] = tuple(data.get("hidden", (64, 64)))
    data["critic_hidden"] = tuple(data.get("critic_hidden", (64, 64)))
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    return TrainConfig(**{k: v for k, v in data.items() if k in known})
