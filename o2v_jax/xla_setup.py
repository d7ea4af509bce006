"""XLA settings an environment needs that must be in place before JAX starts its CPU client.

jaxlib 0.10's batched CPU LAPACK kernels (Cholesky here) fan a large batch out over XLA's intra-op
thread pool from inside a worker of that pool and block until it is done. Two such kernels running
at once can hold every worker and wait on each other for ever. On 2 cores, MJX's Newton solver hung
that way for good: humanoidstandup (nv 23) at 2 seeds x 64 envs in its first chunk, halfcheetah
(nv 9) at 5 x 256 (not at 10 x 64). Both factorise twice per step; ant and humanoid factorise once,
and ran: ant at 5 x 256, humanoid at 10 x 64. XLA's concurrency-optimised scheduler is what lets two
run at once; with it off they run one after another and nothing hung. It costs speed, so it stays on
for the envs seen to be safe: on the same 2 cores our CPU O2V on ant ran ~19% slower with the
scheduler off and our PPO ~4% (benchmarks.throughput --cpu-sizes, two runs each way: 4,236 / 4,561
vs 5,645 / 5,270 and 5,823 / 5,350 vs 6,123 / 5,558 steps/s). jaxlib 0.11 runs these kernels inline,
so it needs nothing, and a GPU's programs do not read the flag.
"""

import os
import sys
import warnings
from importlib import metadata
from typing import Iterable

SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"
# Envs that keep the scheduler: one Cholesky factorisation per step (tests/test_cpu_lapack.py checks it on
# their lowered steps) or none. Every other env turns it off: a hang loses the run, the flag some speed.
SCHEDULER_SAFE_ENVS = frozenset({"ant", "humanoid", "point_goals", "point_goals_vertical"})


def jaxlib_fans_out_lapack_batches() -> bool:
    try:
        major, minor = (int(part) for part in metadata.version("jaxlib").split(".")[:2])
    except (metadata.PackageNotFoundError, ValueError):
        return False
    return (major, minor) < (0, 11)


def needs_serial_lapack(env_names: Iterable[str]) -> bool:
    return any(name and name not in SCHEDULER_SAFE_ENVS for name in env_names) and jaxlib_fans_out_lapack_batches()


def _jax_started() -> bool:
    bridge = sys.modules.get("jax._src.xla_bridge")
    return bridge is not None and bridge.backends_are_initialized()


def serialise_cpu_lapack_for(env_names: Iterable[str]) -> bool:
    """Turn XLA's CPU concurrency scheduler off if one of `env_names` needs it, while JAX has not yet
    started (else warn: the flag is read once). A scheduler flag the user set wins. Returns whether
    the flag is off now."""
    env_names = list(env_names)
    flags = os.environ.get("XLA_FLAGS", "")
    if SCHEDULER_FLAG in flags:
        return f"{SCHEDULER_FLAG}=false" in flags
    if not needs_serial_lapack(env_names):
        return False
    if _jax_started():
        import jax

        if jax.default_backend() == "cpu":
            risky = sorted({name for name in env_names if name and name not in SCHEDULER_SAFE_ENVS})
            warnings.warn(f"{', '.join(risky)} can hang for good on a CPU with jaxlib < 0.11 (its LAPACK kernels "
                          f"wait on their own thread pool) and JAX started before o2v_jax could prevent it: set "
                          f"XLA_FLAGS={SCHEDULER_FLAG}=false before JAX starts", stacklevel=3)
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {SCHEDULER_FLAG}=false".strip()
    return True


def run_envs(run_dirs: Iterable[str]) -> list[str]:
    """The env names (and transfer targets) in run directories' config.json, for
    `serialise_cpu_lapack_for` before JAX starts; an unreadable config gives none (loading reports it)."""
    import json

    names = []
    for run_dir in run_dirs:
        try:
            with open(os.path.join(run_dir, "config.json")) as f:
                config = json.load(f)
            names += [name for name in (config.get("env"), config.get("transfer_env")) if name]
        except (OSError, ValueError, AttributeError):
            pass
    return names
