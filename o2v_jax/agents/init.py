"""Orthogonal initialisation without LAPACK.

`jax.nn.initializers.orthogonal` calls a LAPACK QR. Batched (under `nn.vmap` over options or
`jax.vmap` over seeds) that QR splits its batch over XLA:CPU's intra-op pool and blocks a pool
thread until the pieces finish; two such QRs running side by side in one program can hold
every thread of a 2-core pool and wait on each other forever (seen here: DAC/PPOC/AHP inits
hung in about half of the runs; gdb showed both pool threads in `ParallelBatchMap`). Gram-
Schmidt with re-orthogonalisation is matmuls only, and gives the same matrix: the QR factor
with a positive diagonal of R, which is what JAX's initializer returns after its sign fix.
"""

import math

import jax
import jax.numpy as jnp


def gram_schmidt(a: jax.Array) -> jax.Array:
    """Orthonormal columns Q [m, n] (m >= n) with a = Q R, diag(R) > 0 (CGS2, column by column)."""
    m, n = a.shape
    q = jnp.zeros_like(a)

    def column(j, q):
        v = a[:, j]
        for _ in range(2):  # "twice is enough" for float32 orthogonality
            v = v - q @ (q.T @ v)
        return q.at[:, j].set(v / jnp.linalg.norm(v))

    return jax.lax.fori_loop(0, n, column, q)


def orthogonal(scale: float = 1.0):
    """Same contract as `jax.nn.initializers.orthogonal(scale)` (column axis last)."""

    def init(key, shape, dtype=jnp.float32):
        n_cols = shape[-1]
        n_rows = math.prod(shape) // n_cols
        transpose = n_rows < n_cols
        a = jax.random.normal(key, (n_cols, n_rows) if transpose else (n_rows, n_cols), dtype)
        q = gram_schmidt(a)
        q = q.T if transpose else q
        return (scale * q).reshape(shape).astype(dtype)

    return init
