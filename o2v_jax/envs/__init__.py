from o2v_jax.envs.registry import ENV_NAMES, make_env, observation_size
from o2v_jax.envs.wrappers import AutoResetWrapper, strip_weak_types, wrap_for_training

__all__ = ["ENV_NAMES", "make_env", "observation_size", "AutoResetWrapper", "strip_weak_types", "wrap_for_training"]
