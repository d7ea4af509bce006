"""DeepMind Control Suite tasks from MuJoCo Playground, on MJX's JAX implementation, behind
Brax's `Env` interface (so they take the same wrappers as every other task), plus the paper's
transfer variants that the suite lacks.

Needs the `dmc` extra (`pip install -e '.[dmc]'`); Playground 0.2.0 defaults to MuJoCo Warp,
so every task is built with `impl='jax'`.

Variants (REFERENCE.md): cheetah run backward and walker walk backward are the forward tasks'
rewards on the negated horizontal velocity; walker squat is the stand reward with a target
torso height of 0.6 (stand: 1.2); fish upright is dm_control's Fish-Upright reward (torso zz
axis up) and fish upside-down the same reward on the torso pointing down.
"""

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

# Our name -> (Playground class maker, kwargs). Resolved lazily: Playground is an optional extra.
TASKS = (
    "dmc_cartpole_balance", "dmc_cartpole_balance_sparse", "dmc_reacher_easy", "dmc_reacher_hard",
    "dmc_cheetah_run", "dmc_cheetah_run_backward", "dmc_fish_upright", "dmc_fish_upside_down",
    "dmc_walker_squat", "dmc_walker_stand", "dmc_walker_walk", "dmc_walker_walk_backward",
)
# The paper's six transfer pairs: task 1 -> task 2.
TRANSFER_PAIRS = {
    "cartpole": ("dmc_cartpole_balance", "dmc_cartpole_balance_sparse"),
    "reacher": ("dmc_reacher_easy", "dmc_reacher_hard"),
    "cheetah": ("dmc_cheetah_run", "dmc_cheetah_run_backward"),
    "fish": ("dmc_fish_upright", "dmc_fish_upside_down"),
    "walker1": ("dmc_walker_squat", "dmc_walker_stand"),
    "walker2": ("dmc_walker_walk", "dmc_walker_walk_backward"),
}
SQUAT_HEIGHT = 0.6


class MissingExtra(ImportError):
    pass


def _playground():
    try:
        from mujoco_playground._src import reward
        from mujoco_playground._src.dm_control_suite import cartpole, cheetah, fish, reacher, walker
    except ImportError as err:
        raise MissingExtra("the DM Control tasks need MuJoCo Playground: pip install -e '.[dmc]'") from err
    return reward, cartpole, cheetah, fish, reacher, walker


def _variants():
    """Subclasses of Playground's tasks for the rewards the suite lacks (built on first use)."""
    reward, cartpole, cheetah, fish, reacher, walker = _playground()
    from mujoco_playground._src import mjx_env

    class CheetahRunBackward(cheetah.Run):
        def _get_reward(self, data, action, info, metrics):
            speed = -mjx_env.get_sensor_data(self.mj_model, data, "torso_subtreelinvel")[0]
            return reward.tolerance(speed, bounds=(cheetah._RUN_SPEED, float("inf")), margin=cheetah._RUN_SPEED,
                                    value_at_margin=0, sigmoid="linear")

    class WalkerSquat(walker.PlanarWalker):
        def _get_stand_reward(self, data, action, info, metrics):
            height = data.xpos[self._torso_id, -1]
            standing = reward.tolerance(height, bounds=(SQUAT_HEIGHT, float("inf")), margin=SQUAT_HEIGHT / 2)
            upright = (1 + data.xmat[self._torso_id, 2, 2]) / 2
            return (3 * standing + upright) / 4

    class WalkerWalkBackward(walker.PlanarWalker):
        def _get_move_reward(self, data, action, info, metrics):
            stand = self._get_stand_reward(data, action, info, metrics)
            velocity = -mjx_env.get_sensor_data(self.mj_model, data, "torso_subtreelinvel")[0]
            move = reward.tolerance(velocity, bounds=(self._move_speed, float("inf")), margin=self._move_speed / 2,
                                    value_at_margin=0.5, sigmoid="linear")
            return stand * (5 * move + 1) / 6

    class FishUpright(fish.Swim):
        """dm_control's fish.Upright: reward for the torso's z axis pointing up."""
        sign = 1.0

        def _get_reward(self, data, action, info, metrics):
            zz = data.xmat[self._torso_body_id, 2, 2]
            return reward.tolerance(self.sign * zz, bounds=(1.0, 1.0), margin=1.0)

    class FishUpsideDown(FishUpright):
        sign = -1.0

    return {
        "dmc_cartpole_balance": (cartpole.Balance, dict(swing_up=False, sparse=False), cartpole.default_config),
        "dmc_cartpole_balance_sparse": (cartpole.Balance, dict(swing_up=False, sparse=True), cartpole.default_config),
        "dmc_reacher_easy": (reacher.Reacher, dict(target_size=reacher.BIG_TARGET), reacher.default_config),
        "dmc_reacher_hard": (reacher.Reacher, dict(target_size=reacher.SMALL_TARGET), reacher.default_config),
        "dmc_cheetah_run": (cheetah.Run, {}, cheetah.default_config),
        "dmc_cheetah_run_backward": (CheetahRunBackward, {}, cheetah.default_config),
        "dmc_fish_upright": (FishUpright, {}, fish.default_config),
        "dmc_fish_upside_down": (FishUpsideDown, {}, fish.default_config),
        "dmc_walker_squat": (WalkerSquat, dict(move_speed=0.0), walker.default_config),
        "dmc_walker_stand": (walker.PlanarWalker, dict(move_speed=0.0), walker.default_config),
        "dmc_walker_walk": (walker.PlanarWalker, dict(move_speed=walker.WALK_SPEED), walker.default_config),
        "dmc_walker_walk_backward": (WalkerWalkBackward, dict(move_speed=walker.WALK_SPEED), walker.default_config),
    }


def make_playground(name: str):
    """The Playground task (an `mjx_env.MjxEnv`) on MJX's JAX implementation."""
    cls, kwargs, default_config = _variants()[name]
    config = default_config()
    config.impl = "jax"
    return cls(config=config, **kwargs)


class PlaygroundEnv(Env):
    """Brax's `Env` interface over a Playground `MjxEnv`: its `data` is Brax's `pipeline_state`."""

    def __init__(self, name: str):
        self._env = make_playground(name)

    @property
    def observation_size(self) -> int:
        size = self._env.observation_size
        return int(size if isinstance(size, int) else size[0])

    @property
    def action_size(self) -> int:
        return int(self._env.action_size)

    @property
    def backend(self) -> str:
        return "mjx"

    def _to_brax(self, s) -> State:
        return State(pipeline_state=s.data, obs=s.obs, reward=jnp.asarray(s.reward, jnp.float32),
                     done=jnp.asarray(s.done, jnp.float32), metrics=dict(s.metrics), info=dict(s.info))

    def reset(self, rng: jax.Array) -> State:
        return self._to_brax(self._env.reset(rng))

    def step(self, state: State, action: jax.Array) -> State:
        from mujoco_playground._src import mjx_env

        inner = mjx_env.State(data=state.pipeline_state, obs=state.obs, reward=state.reward, done=state.done,
                              metrics=state.metrics, info=state.info)
        out = self._env.step(inner, action)
        # Keep the keys the outer wrappers added (steps, truncation, ...), with the task's values.
        return state.replace(pipeline_state=out.data, obs=out.obs, reward=jnp.asarray(out.reward, jnp.float32),
                             done=jnp.asarray(out.done, jnp.float32), metrics={**state.metrics, **out.metrics},
                             info={**state.info, **out.info})
