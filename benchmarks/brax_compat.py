"""The smallest shim that lets Brax 0.14.2's own trainers run on current JAX.

Brax calls `jax.device_put_replicated(tree, devices)`, which JAX removed. It put one copy of
each leaf on every device, stacked on a new leading axis; this rebuilds exactly that with
`jax.device_put` and a sharding over the listed devices. Nothing else of Brax is touched.
"""

import jax
import jax.numpy as jnp
import numpy as np


def device_put_replicated(tree, devices):
    devices = list(devices)
    mesh = jax.sharding.Mesh(np.array(devices), ("replica",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("replica"))
    stack = lambda x: jnp.stack([jnp.asarray(x)] * len(devices))
    return jax.device_put(jax.tree.map(stack, tree), sharding)


def install() -> None:
    """Give `jax` the removed function if it lacks it (idempotent)."""
    if not hasattr(jax, "device_put_replicated"):
        jax.device_put_replicated = device_put_replicated
