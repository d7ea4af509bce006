"""Option2Vec trained with PPO on MuJoCo MJX in one jitted JAX loop."""


def __getattr__(name):
    # Lazy, so `python -m o2v_jax.train --help` answers without importing JAX.
    if name in ("load_policy", "load_run"):
        from o2v_jax import policy

        return getattr(policy, name)
    raise AttributeError(f"module 'o2v_jax' has no attribute {name!r}")


__all__ = ["load_policy", "load_run"]
