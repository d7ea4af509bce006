from o2v_jax.envs.registry import ENV_NAMES, make_env
from o2v_jax.envs.wrappers import AutoResetWrapper, strip_weak_types, wrap_for_training

__all__ = ["ENV_NAMES", "make_env", "AutoResetWrapper", "strip_weak_types", "wrap_for_training"]
