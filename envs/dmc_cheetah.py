"""``cheetah-run``: dm_control's cheetah domain on MJX (planar cheetah rewarded for running at >= 10 m/s).

``reward = tolerance(speed, bounds=(run_speed, inf), margin=run_speed, value_at_margin=0, linear)``
with ``speed`` the torso subtree's linear x velocity (sensor ``torso_subtreelinvel``). Observation
(17): ``position = qpos[1:]`` (8), ``velocity = qvel`` (9). Control timestep 0.01 s = 1 physics step.

Initial state as dm_control's ``Cheetah.initialize_episode``: the limited (leg) joints ~ U(range), then
200 physics steps with zero control to let the cheetah settle, then time reset to 0. dm_control takes
the first of those steps with ``mj_step2`` on the data of its reset, whose accelerations were computed
at ``qpos0`` (before the joints were randomised); that first step is reproduced from the same
accelerations, computed once at construction with C MuJoCo.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import mujoco
import numpy as np

from ._dmc import DmcConfig, DmcTask, randomize_joints, tolerance


@dataclasses.dataclass(frozen=True)
class CheetahConfig(DmcConfig):
    """dm_control cheetah's constants (same defaults)."""

    # Physics steps per env step (control timestep 0.01 s = 1 x 0.01 s).
    frame_skip: int = 1
    # Zero-control physics steps that settle the randomised initial pose (dm_control: 200).
    settle_steps: int = 200
    # Speed (m/s) from which the reward is 1; it falls linearly to 0 at speed 0.
    run_speed: float = 10.0


class Cheetah(DmcTask):
    """cheetah-run: observation 17, action 6, episode 1000 steps, no termination."""

    config_cls = CheetahConfig
    xml_file = "cheetah.xml"

    def __init__(self, config: CheetahConfig | None = None, physics=None):
        super().__init__(config, physics)
        model = self.mj_model
        if model.nq != model.njnt or not np.all(model.jnt_type >= int(mujoco.mjtJoint.mjJNT_SLIDE)):
            raise ValueError("cheetah's initial state assumes one hinge/slide dof per joint")
        self._speed = self.sensor_slice("torso_subtreelinvel")[0]
        # dm_control's first settling step: mj_step2 on the data mj_forward left at qpos0, zero qvel.
        data = mujoco.MjData(model)
        flags = model.opt.disableflags
        model.opt.disableflags = flags | int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
        mujoco.mj_forward(model, data)
        model.opt.disableflags = flags
        mujoco.mj_step2(model, data)
        self._first_qvel = jnp.asarray(data.qvel, jnp.float32)
        self._first_warmstart = jnp.asarray(data.qacc_warmstart, jnp.float32)

    def sample_init(self, key):
        return {"qpos": randomize_joints(self.mj_model, self._init_qpos, key, rotational=False)}

    @property
    def reset_stages(self) -> int:
        # The first settling step is taken in initial_data; the other settle_steps - 1 are stages.
        return max(self.config.settle_steps - 1, 0)

    def initial_data(self, init):
        data = super().initial_data(init)
        if self.config.settle_steps == 0:
            return data
        if self.impl == "c":  # the same first step, taken by C MuJoCo itself (exact, float64)
            return self.cphysics.stale_step2(data)
        dt = self.mj_model.opt.timestep
        return data.replace(
            qpos=data.qpos + dt * self._first_qvel,
            qvel=self._first_qvel,
            qacc_warmstart=self._first_warmstart,
        )

    def _obs(self, data, info):
        return jnp.concatenate([data.qpos[1:], data.qvel])

    def _reward(self, data, info):
        speed = data.sensordata[self._speed]
        run_speed = self.config.run_speed
        reward = tolerance(speed, (run_speed, float("inf")), run_speed, "linear", value_at_margin=0.0)
        return reward, {"reward_run": reward, "speed": speed}
