"""Brax's Swimmer on the MJX backend.

Brax 0.14.2 allows only its `generalized` backend for Swimmer. MJX implements MuJoCo's
inertia-box fluid model (`density`, `viscosity`; see mujoco/mjx/_src/passive.py), which is the
model gym's Swimmer-v2 uses, so the MJX port keeps the viscous medium; tests/test_envs.py checks
MJX's passive fluid forces against MuJoCo's C implementation on this model.
"""

from brax.envs import swimmer as brax_swimmer
from brax.envs.base import PipelineEnv
from brax.io import mjcf
from etils import epath


class MjxSwimmer(brax_swimmer.Swimmer):
    def __init__(self, backend: str = "mjx", **kwargs):
        path = epath.resource_path("brax") / "envs/assets/swimmer.xml"
        sys = mjcf.load(path)
        kwargs["n_frames"] = kwargs.get("n_frames", 4)
        PipelineEnv.__init__(self, sys=sys, backend=backend, **kwargs)
        self._forward_reward_weight = 1.0
        self._ctrl_cost_weight = 1e-4
        self._reset_noise_scale = 0.1
        self._exclude_current_positions_from_observation = True
