"""Shared machinery of the gymnasium v5 MuJoCo locomotion tasks (hopper, walker2d, ... humanoid).

Each task module holds its config dataclass (gymnasium's constructor arguments and defaults) and
its observation / reward / health rule; this module holds what they share: the MJCF lookup, the
reset (gymnasium's ``reset_model``), the step skeleton (``do_simulation`` followed by
``mj_rnePostConstraint`` where contact forces are used) and the planar-walker observation.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import warnings
from typing import ClassVar

import jax
import jax.numpy as jnp

from .base import MjxEnv, Physics, State, TaskConfig, gymnasium_asset

with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
    warnings.simplefilter("ignore")
    from mujoco import mjx


@dataclasses.dataclass(frozen=True)
class GymTaskConfig(TaskConfig):
    """Fields every gymnasium v5 locomotion task has (each task overrides the defaults)."""

    # MJCF: a file name among gymnasium's installed assets, or a path to a custom model.
    xml_file: str = ""


def model_path(xml_file: str) -> str:
    """Path of ``xml_file``: an existing path as given, else the gymnasium asset of that name."""
    return xml_file if os.path.isfile(xml_file) else gymnasium_asset(xml_file)


def control_cost(weight: float, action: jax.Array) -> jax.Array:
    """gymnasium's ``control_cost``: ``weight * sum(action^2)`` (on the unclipped action)."""
    return weight * jnp.sum(jnp.square(action))


def planar_obs(data: mjx.Data, exclude_x: bool, qvel_clip: float | None) -> jax.Array:
    """Observation of the planar walkers: ``qpos`` (without ``qpos[0]`` = x if asked) and ``qvel``.

    Hopper and walker2d clip the velocities to ``[-qvel_clip, qvel_clip]``; half_cheetah does not.
    """
    qpos = data.qpos[1:] if exclude_x else data.qpos
    qvel = data.qvel if qvel_clip is None else jnp.clip(data.qvel, -qvel_clip, qvel_clip)
    return jnp.concatenate([qpos, qvel])


def cfrc_ext(data: mjx.Data) -> jax.Array:
    """``[nbody, 6]`` external (contact) force on each body, as set by ``mjx.rne_postconstraint``
    (jax) or MuJoCo Warp's step with ``run_rne_postconstraint`` (warp)."""
    return data._impl.cfrc_ext  # a backend field on both; MJX keeps it off the public Data


def cinert(data: mjx.Data) -> jax.Array:
    """``[nbody, 10]`` com-based body inertia (MuJoCo's ``cinert``)."""
    return data._impl.cinert


def in_open_range(x: jax.Array, bounds: tuple[float, float]) -> jax.Array:
    """``low < x < high`` elementwise (gymnasium's strict health checks; NaN is outside)."""
    return (bounds[0] < x) & (x < bounds[1])


class GymTask(MjxEnv):
    """A gymnasium v5 MuJoCo task on MJX: subclasses supply ``_obs`` and ``_rewards``.

    ``step`` mirrors gymnasium's: ``frame_skip`` physics steps with the action as ``ctrl``, then (where
    the task reads ``cfrc_ext``) MJX's ``rne_postconstraint``, as gymnasium's
    ``MujocoEnv._step_mujoco_simulation`` calls ``mj_rnePostConstraint`` once per env step, after
    ``mj_step(..., nstep=frame_skip)`` (for every task; only those reading ``cfrc_ext`` can tell).
    ``reset`` mirrors ``reset_model``; like
    gymnasium's ``mj_forward`` it does not compute ``cfrc_ext``, which is therefore zero at reset.
    """

    config_cls: ClassVar[type[GymTaskConfig]] = GymTaskConfig
    #: gymnasium's reset samples qvel as ``scale * N(0, 1)`` (True) or ``U(-scale, scale)`` (False).
    qvel_noise_normal: ClassVar[bool] = False

    def __init__(self, config: GymTaskConfig | None = None, physics: Physics | None = None):
        config = config if config is not None else self.config_cls()
        super().__init__(model_path(config.xml_file), config, physics)

    @property
    def uses_cfrc_ext(self) -> bool:
        """Whether observation or reward reads ``cfrc_ext`` (then each step runs rne_postconstraint)."""
        return False

    def _obs(self, data: mjx.Data) -> jax.Array:
        raise NotImplementedError

    def _rewards(self, data_before: mjx.Data, data: mjx.Data, action: jax.Array):
        """``(reward, terminated, metrics)`` of the env step that went from ``data_before`` to ``data``."""
        raise NotImplementedError

    def reset(self, rng: jax.Array) -> State:
        scale = self.config.reset_noise_scale
        qpos, qvel = self.reset_noise(rng, scale, scale, qvel_normal=self.qvel_noise_normal)
        data = self.pipeline_init(qpos, qvel)
        _, _, metrics = self._rewards(data, data, jnp.zeros(self.action_size))
        metrics = jax.tree.map(jnp.zeros_like, metrics)
        zero = jnp.zeros(())
        return self.make_state(data, self._obs(data), zero, zero, metrics)

    def step(self, state: State, action: jax.Array) -> State:
        data = self.pipeline_step(state.pipeline_state, action)
        if self.uses_cfrc_ext and self.impl == "jax":
            # warp computes cfrc_ext inside its step (opt.run_rne_postconstraint, set in _put_model)
            data = mjx.rne_postconstraint(self.mjx_model, data)
        reward, terminated, metrics = self._rewards(state.pipeline_state, data, action)
        return self.make_state(data, self._obs(data), reward, terminated, metrics, state.info)


class HealthyPlanarTask(GymTask):
    """Hopper and Walker2d: forward velocity of ``qpos[0]`` + healthy reward - control cost;
    terminated when unhealthy. Subclasses supply ``_is_healthy(data)``.
    """

    def _rewards(self, data_before, data, action):
        """gymnasium's Hopper-v5 / Walker2d-v5 ``step`` reward and termination."""
        cfg = self.config
        x_velocity = (data.qpos[0] - data_before.qpos[0]) / self.dt
        healthy = self._is_healthy(data)
        reward_forward = cfg.forward_reward_weight * x_velocity
        reward_survive = cfg.healthy_reward * healthy
        reward_ctrl = -control_cost(cfg.ctrl_cost_weight, action)
        terminated = ~healthy & cfg.terminate_when_unhealthy
        metrics = {
            "reward_forward": reward_forward,
            "reward_ctrl": reward_ctrl,
            "reward_survive": reward_survive,
            "x_position": data.qpos[0],
            "z_distance_from_origin": data.qpos[1] - self._init_qpos[1],
            "x_velocity": x_velocity,
        }
        return reward_forward + reward_survive + reward_ctrl, terminated, metrics
