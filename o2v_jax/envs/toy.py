"""PointGoals: a 2-D point mass that must shuttle between two goals in turn.

Pure JAX on Brax's `Env` interface, so it goes through the same wrappers as the MJX tasks and
compiles in about a second. Options have an obvious use: "go to goal A" and "go to goal B" are
two reusable skills, and which one is active is the temporal structure of the task.
"""

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

GOALS = ((-0.6, 0.0), (0.6, 0.0))
VERTICAL_GOALS = ((0.0, -0.6), (0.0, 0.6))


class PointGoals(Env):
    def __init__(self, speed: float = 0.1, goal_radius: float = 0.15, goal_bonus: float = 1.0, goals=GOALS):
        self._goals = jnp.asarray(goals, jnp.float32)
        self._speed = speed
        self._goal_radius = goal_radius
        self._goal_bonus = goal_bonus

    @property
    def observation_size(self) -> int:
        return 4  # position (2) + one-hot of the current goal (2)

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "jax"

    def _obs(self, pos: jax.Array, goal: jax.Array) -> jax.Array:
        return jnp.concatenate([pos, jax.nn.one_hot(goal, 2, dtype=jnp.float32)])

    def reset(self, rng: jax.Array) -> State:
        k_pos, k_goal = jax.random.split(rng)
        pos = jax.random.uniform(k_pos, (2,), jnp.float32, -1.0, 1.0)
        goal = jax.random.randint(k_goal, (), 0, 2)
        zero = jnp.zeros((), jnp.float32)
        pipeline_state = {"pos": pos, "goal": goal}
        metrics = {"goals_reached": zero}
        return State(pipeline_state, self._obs(pos, goal), zero, zero, metrics, {})

    def step(self, state: State, action: jax.Array) -> State:
        pos, goal = state.pipeline_state["pos"], state.pipeline_state["goal"]
        new_pos = jnp.clip(pos + self._speed * jnp.clip(action, -1.0, 1.0), -1.0, 1.0)
        before = jnp.linalg.norm(pos - self._goals[goal])
        after = jnp.linalg.norm(new_pos - self._goals[goal])
        reached = after < self._goal_radius
        # Dense progress towards the current goal, a bonus on arrival, then the other goal.
        reward = (before - after) + self._goal_bonus * reached.astype(jnp.float32)
        new_goal = jnp.where(reached, 1 - goal, goal)
        # Update, not replace: wrappers (Brax's trainer's among them) add their own metrics.
        metrics = dict(state.metrics, goals_reached=state.metrics["goals_reached"] + reached.astype(jnp.float32))
        return state.replace(
            pipeline_state={"pos": new_pos, "goal": new_goal},
            obs=self._obs(new_pos, new_goal),
            reward=reward.astype(jnp.float32),
            metrics=metrics,
        )
