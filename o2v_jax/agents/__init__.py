"""Agent registry: name -> factory(config, obs_size, action_size)."""

from o2v_jax.agents.o2v import O2VAgent, make_o2v_agent

_FACTORIES = {"o2v": make_o2v_agent}
AGENT_NAMES = tuple(sorted(_FACTORIES))


def make_agent(config, obs_size: int, action_size: int):
    if config.algo not in _FACTORIES:
        raise KeyError(f"unknown algo {config.algo!r}; valid: {', '.join(AGENT_NAMES)}")
    return _FACTORIES[config.algo](config, obs_size, action_size)


__all__ = ["AGENT_NAMES", "make_agent", "O2VAgent"]
