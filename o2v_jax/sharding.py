"""Data parallelism with JAX's own sharding: one Mesh axis over the devices, the environments
(and everything per-env in the train state) split along it, everything else replicated.

The jitted program is the one-device program; `jit` with NamedSharding lets XLA partition it
(GSPMD): each device steps its share of the envs, and the means inside the update (the loss
over a minibatch, the normaliser's batch moments) become all-reduces across devices. So a
4-device run computes the same numbers as a 1-device run with the same global batch and seed,
up to the order of floating-point sums. Each minibatch is constrained to be split across the
devices, so every device computes the gradient of its share of every minibatch.

Multi-host: `initialize_distributed` wraps `jax.distributed.initialize`; after it the mesh
spans every process's devices and the same code runs unchanged on each process.
"""

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from o2v_jax.config import ConfigError

AXIS = "envs"
# TrainState fields whose leaves carry the env batch axis (after the seed axis).
PER_ENV_FIELDS = ("env_state", "agent_carry", "episode")


def initialize_distributed(coordinator_address: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None) -> bool:
    """Start JAX's distributed runtime from arguments or the usual environment variables
    (JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID). False when neither asks for it."""
    coordinator_address = coordinator_address or os.environ.get("JAX_COORDINATOR_ADDRESS")
    if num_processes is None and os.environ.get("JAX_NUM_PROCESSES"):
        num_processes = int(os.environ["JAX_NUM_PROCESSES"])
    if process_id is None and os.environ.get("JAX_PROCESS_ID"):
        process_id = int(os.environ["JAX_PROCESS_ID"])
    if coordinator_address is None and num_processes is None:
        return False
    if coordinator_address is None or num_processes is None or process_id is None:
        raise ConfigError("multi-host needs all three of --coordinator-address, --num-processes, --process-id "
                          "(or JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID)")
    if not 0 <= process_id < num_processes:
        raise ConfigError(f"--process-id {process_id} is not in [0, {num_processes})")
    # CPU collectives across processes go through gloo (no effect on GPU backends). Asking
    # jax.default_backend() here would start the backend too early.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator_address, num_processes=num_processes,
                               process_id=process_id)
    return True


def check_devices(config, num_devices: int) -> int:
    """The number of devices to use (0: all), or a ConfigError before any compile."""
    num_envs = config.num_envs
    available = jax.device_count()
    n = available if num_devices == 0 else num_devices
    if n < 1 or n > available:
        raise ConfigError(f"--devices {num_devices}: this run sees {available} device(s)")
    if jax.process_count() > 1 and n != available:
        raise ConfigError("a multi-host run uses every device of every process: leave --devices at 0")
    if num_envs % n:
        raise ConfigError(f"num_envs ({num_envs}) must be divisible by the number of devices ({n})")
    if config.minibatch_size % n:
        raise ConfigError(f"the minibatch ({config.minibatch_size} samples) must be divisible by the number "
                          f"of devices ({n})")
    if config.recompute_advantages and (config.minibatch_size // config.gae_horizon) % n:
        raise ConfigError(f"the minibatch's {config.minibatch_size // config.gae_horizon} segments must be divisible "
                          f"by the number of devices ({n})")
    return n


def make_mesh(num_devices: int) -> Mesh:
    return Mesh(np.array(jax.devices()[:num_devices]), (AXIS,))


def state_shardings(abstract_state, mesh: Mesh, num_envs: int, seed_axis: bool = True):
    """NamedSharding for every leaf of a (seed-vmapped) TrainState: per-env leaves split along
    their env axis, all others (params, optimiser, normaliser, keys, counters) replicated."""
    env_dim = 1 if seed_axis else 0
    split = NamedSharding(mesh, P(*([None] * env_dim), AXIS))
    replicated = NamedSharding(mesh, P())

    def per_env(x):
        return split if len(x.shape) > env_dim and x.shape[env_dim] == num_envs else replicated

    fields = {name: jax.tree.map(per_env if name in PER_ENV_FIELDS else (lambda _: replicated), value)
              for name, value in vars(abstract_state).items()}
    return abstract_state.replace(**fields)


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def constrain_batch(tree, mesh: Mesh | None, axis: int):
    """Split dimension `axis` of every leaf across the mesh (a no-op without a mesh)."""
    if mesh is None or mesh.size == 1:
        return tree
    spec = NamedSharding(mesh, P(*([None] * axis), AXIS))
    return jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, spec), tree)


def wait_ready(tree, longest_sleep_s: float = 0.005) -> None:
    """Return once every array of `tree` is computed, sleeping in short steps: a blocking read
    holds the main thread inside XLA, where Python runs no signal handler until the chunk ends,
    so a second Ctrl-C could not stop a long chunk. The sleeps stay short (at most 5 ms late on a
    GPU chunk of seconds)."""
    import time

    for x in jax.tree.leaves(tree):
        sleep = 1e-4
        while isinstance(x, jax.Array) and not x.is_ready():
            time.sleep(sleep)
            sleep = min(2 * sleep, longest_sleep_s)


def to_host(tree):
    """numpy copies of replicated (or fully addressable) arrays, on every process."""
    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return np.asarray(x.addressable_data(0))
        return np.asarray(x)

    return jax.tree.map(one, tree)


def is_main_process() -> bool:
    return jax.process_index() == 0
