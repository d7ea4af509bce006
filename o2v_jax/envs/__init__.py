from o2v_jax.envs.registry import ENV_NAMES, SOLVER_TUNABLE, make_env, observation_size, with_solver
from o2v_jax.envs.wrappers import AutoResetWrapper, strip_weak_types, wrap_for_training

__all__ = ["ENV_NAMES", "SOLVER_TUNABLE", "make_env", "observation_size", "with_solver", "AutoResetWrapper",
           "strip_weak_types", "wrap_for_training"]
