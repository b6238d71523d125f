"""``point``: a tiny, fast MJX task for tests and the CPU quick start (not a thesis benchmark).

A point mass on a plane (two slide joints, two motors, no contacts) starts at a random position and
is rewarded for being near the origin: ``reward = -|x| - ctrl_cost_weight * |a|^2``. A random
policy scores about -1.1 per step; a policy that drives to the origin and stays scores near 0.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile

import jax
import jax.numpy as jnp

from .base import MjxEnv, Physics, State, TaskConfig

_XML = """
<mujoco model="point">
  <option timestep="0.02" integrator="Euler"/>
  <worldbody>
    <body name="mass">
      <joint name="x" type="slide" axis="1 0 0" damping="1"/>
      <joint name="y" type="slide" axis="0 1 0" damping="1"/>
      <geom type="sphere" size="0.05" mass="1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="x" gear="5" ctrlrange="-1 1" ctrllimited="true"/>
    <motor joint="y" gear="5" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>
"""


@dataclasses.dataclass(frozen=True)
class PointConfig(TaskConfig):
    """Config of the ``point`` task."""

    # Physics steps per env step.
    frame_skip: int = 2
    # Initial position is uniform in [-reset_noise_scale, reset_noise_scale]^2.
    reset_noise_scale: float = 1.0
    # Weight of the squared-action penalty.
    ctrl_cost_weight: float = 0.1
    # Testing aid for the NaN guard (0 = off): the physics state becomes NaN whenever |x| exceeds it.
    nan_above: float = 0.0
    # Testing aid for termination (0 = off; the task itself never terminates): the episode
    # terminates at a step that ends with |x| above it.
    terminate_above: float = 0.0


class Point(MjxEnv):
    """Point mass driven to the origin (observation: position and velocity, 4 numbers)."""

    config_cls = PointConfig
    episode_length = 50

    def __init__(self, config: PointConfig | None = None, physics: Physics | None = None):
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "point.xml")
            with open(path, "w") as f:
                f.write(_XML)
            super().__init__(path, config, physics)

    def _obs(self, data) -> jax.Array:
        return jnp.concatenate([data.qpos, data.qvel])

    def reset(self, rng: jax.Array) -> State:
        s = self.config.reset_noise_scale
        qpos = jax.random.uniform(rng, (2,), minval=-s, maxval=s)
        data = self.pipeline_init(qpos, jnp.zeros(2))
        zero = jnp.zeros(())
        return self.make_state(data, self._obs(data), zero, zero, {"reward_dist": zero, "reward_ctrl": zero})

    def step(self, state: State, action: jax.Array) -> State:
        data = self.pipeline_step(state.pipeline_state, action)
        if self.config.nan_above > 0:
            blown = jnp.abs(data.qpos[0]) > self.config.nan_above
            data = data.replace(qpos=jnp.where(blown, jnp.nan, data.qpos))
        reward_dist = -jnp.linalg.norm(data.qpos)
        reward_ctrl = -self.config.ctrl_cost_weight * jnp.sum(jnp.square(action))
        metrics = {"reward_dist": reward_dist, "reward_ctrl": reward_ctrl}
        terminated = 0.0
        if self.config.terminate_above > 0:
            terminated = jnp.abs(data.qpos[0]) > self.config.terminate_above
        return self.make_state(
            data, self._obs(data), reward_dist + reward_ctrl, terminated, metrics, state.info
        )
