"""Agent registry: name -> factory(config, obs_size, action_size). Adding an algorithm is adding
one module that implements `o2v_jax.agents.base.Agent` and one line here."""

from o2v_jax.agents.ahp import make_ahp_agent
from o2v_jax.agents.dac import make_dac_agent
from o2v_jax.agents.o2v import O2VAgent, make_o2v_agent
from o2v_jax.agents.ppo import make_ppo_agent
from o2v_jax.agents.ppoc import make_ppoc_agent

_FACTORIES = {"o2v": make_o2v_agent, "ppo": make_ppo_agent, "dac": make_dac_agent, "ppoc": make_ppoc_agent,
              "ahp": make_ahp_agent}
AGENT_NAMES = tuple(sorted(_FACTORIES))
# Agents with `value_extras` (their values recomputed at the current parameters; config
# recompute_advantages).
VALUE_RECOMPUTING = ("o2v", "ppo")


def make_agent(config, obs_size: int, action_size: int):
    if config.algo not in _FACTORIES:
        raise KeyError(f"unknown algo {config.algo!r}; valid: {', '.join(AGENT_NAMES)}")
    return _FACTORIES[config.algo](config, obs_size, action_size)


__all__ = ["AGENT_NAMES", "VALUE_RECOMPUTING", "make_agent", "O2VAgent"]
