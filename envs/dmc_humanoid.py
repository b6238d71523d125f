"""``humanoid-stand|walk|run``: dm_control's 21-joint humanoid domain on MJX.

``reward = small_control * standing * upright * (dont_move | move)`` with ``standing =
tolerance(head_z, (1.4, inf), margin=0.35)``, ``upright = tolerance(torso xmat[zz], (0.9, inf),
margin=1.9, value_at_margin=0, linear)``, ``small_control = (4 + mean(tolerance(ctrl, margin=1,
value_at_margin=0, quadratic))) / 5``; humanoid-stand: ``dont_move = mean(tolerance(com_vel[:2],
margin=2))``; walk/run: ``move = (5 * tolerance(|com_vel[:2]|, (move_speed, inf), margin=move_speed,
value_at_margin=0, linear) + 1) / 6`` (``com_vel``: the torso subtree's linear velocity sensor).
Observation (67): ``joint_angles = qpos[7:]`` (21), ``head_height`` (1), ``extremities`` (hands and
feet relative to the torso, in its frame: left hand, left foot, right hand, right foot; 12),
``torso_vertical`` (torso ``xmat[zx, zy, zz]``, 3), ``com_velocity`` (3), ``velocity = qvel`` (27);
with ``pure_state`` (dm_control's ``run_pure_state``): ``qpos`` (28) and ``qvel`` (27).
Control timestep 0.025 s = 5 x 0.005 s.

Initial state: dm_control draws ``randomize_limited_and_rotational_joints`` until the pose has no
contact (``ncon == 0``), about 1.36 draws on average (acceptance 0.74, measured over 3000 draws). A
jitted reset has a fixed shape, so it draws ``init_tries`` candidates at once, checks each with MJX's
collision detection and keeps the first contact-free one: exactly dm_control's distribution unless
all candidates touch, which happens with probability ~0.26^init_tries (2.4e-5 for the default 8);
then the last candidate is used as it is.

The model's sensors other than ``torso_subtreelinvel`` (accelerometer, velocimeter, gyro, 12
force/torque and 18 touch sensors) are read by no observation or reward and are dropped from the
MJCF: sensors do not act on the dynamics, and MJX would otherwise compute contact forces and
``rne_postconstraint`` for them on every physics step.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ._dmc import (
    DmcConfig,
    DmcTask,
    egocentric,
    keep_sensors,
    mjx,
    randomize_joints,
    small_control,
    tolerance,
    variant,
)

_SENSORS = ("torso_subtreelinvel",)
_EXTREMITIES = ("left_hand", "left_foot", "right_hand", "right_foot")


@dataclasses.dataclass(frozen=True)
class HumanoidConfig(DmcConfig):
    """dm_control humanoid's constants (same defaults; ``move_speed`` is set per task)."""

    # Physics steps per env step (control timestep 0.025 s = 5 x 0.005 s).
    frame_skip: int = 5
    # Head height (m) from which the standing term is 1.
    stand_height: float = 1.4
    # Target horizontal speed (m/s): 0 = stand (and don't move), 1 = walk, 10 = run.
    move_speed: float = 0.0
    # Observe the raw (qpos, qvel) instead of the egocentric features (dm_control's run_pure_state).
    pure_state: bool = False
    # Contact-free initial poses are drawn from this many candidates per reset (rejection sampling).
    init_tries: int = 8


class Humanoid(DmcTask):
    """3D humanoid: observation 67 (55 with pure_state), action 21, episode 1000 steps, no termination."""

    config_cls = HumanoidConfig
    xml_file = "humanoid.xml"

    def __init__(self, config: HumanoidConfig | None = None, physics=None):
        super().__init__(config, physics)
        if self.config.init_tries < 1:
            raise ValueError(f"humanoid init_tries={self.config.init_tries} must be >= 1")
        self._torso, self._head = self.obj_id("body", "torso"), self.obj_id("body", "head")
        self._extremities = [self.obj_id("body", name) for name in _EXTREMITIES]
        self._com_velocity = self.sensor_slice("torso_subtreelinvel")

    def edit_model(self, root, config):
        keep_sensors(root, _SENSORS)

    def _in_contact(self, qpos: jax.Array) -> jax.Array:
        """Whether the pose ``qpos`` has any contact (dm_control's ``ncon > 0`` after ``mj_forward``).

        A contact exists where a candidate pair's distance is below its margin (MJX's
        ``includemargin`` = margin - gap; gap is 0 in every geom of this model).
        """
        model = self.jax_model  # a collision check of candidate poses, on jax Data whatever the impl
        data = mjx.make_data(model, impl="jax").replace(qpos=qpos)
        data = mjx.collision(model, mjx.kinematics(model, data))
        contact = data._impl.contact  # JAX-backend field
        return jnp.any(contact.dist < contact.includemargin)

    def sample_init(self, key):
        keys = jax.random.split(key, self.config.init_tries)
        candidates = jax.vmap(lambda k: randomize_joints(self.mj_model, self._init_qpos, k))(keys)
        in_contact = jax.vmap(self._in_contact)(candidates)
        chosen = jnp.where(jnp.all(in_contact), len(keys) - 1, jnp.argmin(in_contact))
        return {
            "qpos": candidates[chosen],
            "candidates": candidates,
            "in_contact": in_contact,
            "chosen": chosen,
        }

    def _obs(self, data, info):
        if self.config.pure_state:
            return jnp.concatenate([data.qpos, data.qvel])
        torso_pos, torso_frame = data.xpos[self._torso], data.xmat[self._torso]
        extremities = egocentric(data.xpos[jnp.array(self._extremities)] - torso_pos, torso_frame)
        return jnp.concatenate(
            [
                data.qpos[7:],
                data.xpos[self._head, 2:],
                extremities.ravel(),
                torso_frame[2],
                data.sensordata[self._com_velocity],
                data.qvel,
            ]
        )

    def _reward(self, data, info):
        cfg = self.config
        head_height = data.xpos[self._head, 2]
        standing = tolerance(head_height, (cfg.stand_height, float("inf")), cfg.stand_height / 4)
        upright = tolerance(data.xmat[self._torso, 2, 2], (0.9, float("inf")), 1.9, "linear", 0.0)
        control = small_control(data.ctrl)
        horizontal_velocity = data.sensordata[self._com_velocity][:2]
        metrics = {
            "reward_standing": standing,
            "reward_upright": upright,
            "reward_small_control": control,
            "head_height": head_height,
            "speed": jnp.linalg.norm(horizontal_velocity),
        }
        if cfg.move_speed == 0:
            dont_move = tolerance(horizontal_velocity, margin=2.0).mean()
            return control * standing * upright * dont_move, {**metrics, "reward_dont_move": dont_move}
        speed = jnp.linalg.norm(horizontal_velocity)
        move = tolerance(speed, (cfg.move_speed, float("inf")), cfg.move_speed, "linear", 0.0)
        move = (5 * move + 1) / 6
        return control * standing * upright * move, {**metrics, "reward_move": move}


HumanoidStand = variant(Humanoid, "HumanoidStand", "humanoid-stand: stand up and stay still.", move_speed=0.0)
HumanoidWalk = variant(Humanoid, "HumanoidWalk", "humanoid-walk: stand and move at >= 1 m/s.", move_speed=1.0)
HumanoidRun = variant(Humanoid, "HumanoidRun", "humanoid-run: stand and move at >= 10 m/s.", move_speed=10.0)
