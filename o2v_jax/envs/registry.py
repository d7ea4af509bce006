"""Names -> environment factories."""

import contextlib
import io
import warnings
from typing import Callable

# mujoco.mjx prints "Failed to import warp" to stdout when the optional MuJoCo Warp backend is
# absent; we use MJX's JAX implementation, so that line is noise in every run and test log.
with contextlib.redirect_stdout(io.StringIO()):
    import mujoco.mjx  # noqa: F401
from brax import envs as brax_envs
from brax.envs.base import Env

warnings.filterwarnings("ignore", message="Brax System, piplines and environments are not actively")

from o2v_jax.envs import dmc
from o2v_jax.envs.swimmer import MjxSwimmer
from o2v_jax.envs.toy import PointGoals, VERTICAL_GOALS
from o2v_jax.xla_setup import serialise_cpu_lapack_for

# Brax names of the paper's ten MuJoCo tasks, all on the MJX backend.
BRAX_MJX = (
    "ant",
    "halfcheetah",
    "hopper",
    "walker2d",
    "humanoid",
    "humanoidstandup",
    "reacher",
    "inverted_pendulum",
    "inverted_double_pendulum",
)


def _brax(name: str) -> Callable[..., Env]:
    return lambda **kw: brax_envs.get_environment(name, backend="mjx", **kw)


_FACTORIES: dict[str, Callable[..., Env]] = {name: _brax(name) for name in BRAX_MJX}
_FACTORIES["swimmer"] = lambda **kw: MjxSwimmer(**kw)
_FACTORIES["point_goals"] = lambda **kw: PointGoals(**kw)
# The same point mass with the goals above and below: a transfer target for tests.
_FACTORIES["point_goals_vertical"] = lambda **kw: PointGoals(goals=VERTICAL_GOALS, **kw)
for _name in dmc.TASKS:  # DM Control (MuJoCo Playground, the `dmc` extra), built on first use
    _FACTORIES[_name] = (lambda n: lambda **kw: dmc.PlaygroundEnv(n, **kw))(_name)

ENV_NAMES = tuple(sorted(_FACTORIES))
# Brax pipeline envs on MJX: their constraint solver's budget is `sys.opt` (see with_solver).
SOLVER_TUNABLE = tuple(sorted(BRAX_MJX + ("swimmer",)))


def make_env(name: str, solver_iterations: int = 0, solver_ls_iterations: int = 0, **kwargs) -> Env:
    """The unwrapped single-instance environment called `name`; non-zero solver budgets replace
    the env's own (see with_solver)."""
    if name not in _FACTORIES:
        raise KeyError(f"unknown env {name!r}; valid: {', '.join(ENV_NAMES)}")
    serialise_cpu_lapack_for([name])  # too late once JAX has started: the entry points call it first
    env = _FACTORIES[name](**kwargs)
    if solver_iterations or solver_ls_iterations:
        env = with_solver(env, solver_iterations, solver_ls_iterations)
    return env


def with_solver(env: Env, iterations: int = 0, ls_iterations: int = 0) -> Env:
    """`env` with MJX's solver budget replaced where non-zero. Under vmap MJX's solver loops run
    until the slowest env of the batch has converged, so the cap, not the average need, sets a
    batched step's cost: a line search capped at 8 keeps most envs' physics bit for bit at 1.7-4x
    less (benchmarks/README.md), where one Newton iteration makes halfcheetah diverge."""
    if not hasattr(getattr(env, "sys", None), "opt"):
        raise ValueError(f"{type(env).__name__} has no MJX solver options to set")
    opt = env.sys.opt
    env.sys = env.sys.replace(opt=opt.replace(iterations=iterations or int(opt.iterations),
                                              ls_iterations=ls_iterations or int(opt.ls_iterations)))
    return env


def observation_size(env: Env) -> int:
    """The observation width from an abstract reset. Brax's `Env.observation_size` runs a real
    reset op by op (hundreds of tiny compiles: ~15 s for an MJX task on a CPU) every time it is read."""
    import jax

    return int(jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs.shape[-1])
