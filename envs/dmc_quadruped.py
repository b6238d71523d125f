"""``quadruped-walk|run``: dm_control's quadruped domain on MJX (four legs, 12 filtered position actuators).

``reward = upright * move`` with ``upright = tolerance(torso xmat[zz], (1, inf), margin=2,
value_at_margin=0, linear)`` and ``move = tolerance(vx, (desired_speed, inf), margin=desired_speed,
value_at_margin=0.5, linear)``, ``vx`` the torso velocimeter's x (torso frame). Observation (78):
``egocentric_state`` (the 16 hinges' qpos and qvel, the 12 actuator activations; 44),
``torso_velocity`` (3), ``torso_upright`` (1), ``imu`` (accelerometer then gyro, 6), ``force_torque``
(``arcsinh`` of the 4 toe force then 4 toe torque sensors, 24). Control timestep 0.02 s = 4 x 0.005 s.

Model: dm_control's ``make_model(floor_size=20 s * desired_speed)``: walls, ball, target, terrain
height field and rangefinders removed. Initial state as ``Move.initialize_episode``: a uniform random
torso orientation (``randn(4)`` normalised), joints at rest, and the torso raised from z = 0 in 1 cm
steps until no contact remains (``_find_non_contacting_height``). Raising the body only changes its
distance to the (infinite) floor plane, so that search has a closed form: with ``L_g`` the lowest
point of floor-colliding geom ``g`` at z = 0, the height is the first ``0.01 k`` with ``L_g + 0.01 k``
above the pair's contact margin for every ``g``. ``sample_init`` computes ``L_g`` from the geoms'
support points along -z (spheres, capsules, ellipsoids, cylinders, boxes), which is the distance C
MuJoCo's plane colliders report. Contacts between the
quadruped's own parts do not depend on the height; at the rest pose there are none.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from ._dmc import DmcConfig, DmcTask, find_element, mjx, remove_elements, tolerance, unit, variant

_WALLS = ("wall_px", "wall_py", "wall_nx", "wall_ny")
#: dm_control quadruped's ``_DEFAULT_TIME_LIMIT`` (s): the floor is ``time limit * speed`` wide.
_TIME_LIMIT_S = 20.0
#: Height increment (m) of dm_control's ``_find_non_contacting_height``.
_HEIGHT_STEP = 0.01


@dataclasses.dataclass(frozen=True)
class QuadrupedConfig(DmcConfig):
    """dm_control quadruped's constants (same defaults; ``desired_speed`` is set per task)."""

    # Physics steps per env step (control timestep 0.02 s = 4 x 0.005 s).
    frame_skip: int = 4
    # Forward speed (m/s) from which the move term is 1: 0.5 = walk, 5 = run.
    desired_speed: float = 0.5


def lowest_point(geom_type: int, size: np.ndarray, pos: jax.Array, mat: jax.Array) -> jax.Array:
    """Lowest world z of a geom (its support point along -z) at ``pos`` [3], orientation ``mat`` [3, 3]."""
    up, geom_type = mat[2], int(geom_type)  # z components of the geom's local axes
    if geom_type == mujoco.mjtGeom.mjGEOM_SPHERE:
        return pos[2] - size[0]
    if geom_type == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return pos[2] - jnp.abs(up[2]) * size[1] - size[0]
    if geom_type == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        return pos[2] - jnp.linalg.norm(up * size)
    if geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return pos[2] - jnp.abs(up[2]) * size[1] - size[0] * jnp.sqrt(jnp.maximum(1 - up[2] ** 2, 0.0))
    if geom_type == mujoco.mjtGeom.mjGEOM_BOX:
        return pos[2] - jnp.sum(jnp.abs(up) * size)
    raise NotImplementedError(f"lowest point of {mujoco.mjtGeom(geom_type)}")


class Quadruped(DmcTask):
    """Quadruped: observation 78, action 12, episode 1000 steps, no termination."""

    config_cls = QuadrupedConfig
    xml_file = "quadruped.xml"

    def __init__(self, config: QuadrupedConfig | None = None, physics=None):
        super().__init__(config, physics)
        model = self.mj_model
        self._torso = self.obj_id("body", "torso")
        self._root = int(model.jnt_qposadr[self.obj_id("joint", "root")])
        hinges = np.flatnonzero(model.jnt_type == int(mujoco.mjtJoint.mjJNT_HINGE))
        self._hinge_qpos, self._hinge_qvel = model.jnt_qposadr[hinges], model.jnt_dofadr[hinges]
        self._velocimeter = self.sensor_slice("velocimeter")
        self._imu = self._sensors_of_type(mujoco.mjtSensor.mjSENS_GYRO, mujoco.mjtSensor.mjSENS_ACCELEROMETER)
        self._force_torque = self._sensors_of_type(
            mujoco.mjtSensor.mjSENS_FORCE, mujoco.mjtSensor.mjSENS_TORQUE
        )
        floor = self.obj_id("geom", "floor")
        if np.any(model.geom_pos[floor]) or np.any(model.geom_quat[floor] != [1, 0, 0, 0]):
            raise ValueError("the quadruped's height search assumes the floor plane z = 0")
        touches = (model.geom_contype & model.geom_conaffinity[floor]) | (
            model.geom_conaffinity & model.geom_contype[floor]
        )
        self._floor_geoms = [g for g in range(model.ngeom) if touches[g] and model.geom_bodyid[g] != 0]
        # a pair's contact margin is the larger of its two geoms' (MuJoCo's mj_collideGeoms)
        self._floor_margins = jnp.asarray(
            np.maximum(model.geom_margin[self._floor_geoms], model.geom_margin[floor])
        )

    def _sensors_of_type(self, *types: mujoco.mjtSensor) -> np.ndarray:
        """``sensordata`` indices of the sensors of ``types`` in sensor order (``_get_sensor_names``)."""
        ids = np.flatnonzero(np.isin(self.mj_model.sensor_type, [int(t) for t in types]))
        return np.concatenate(
            [np.arange(self.mj_model.sensor_dim[i]) + self.mj_model.sensor_adr[i] for i in ids]
        )

    def edit_model(self, root, config):
        floor_size = _TIME_LIMIT_S * config.desired_speed
        find_element(root, "geom", "floor").set("size", f"{floor_size} {floor_size} .5")
        doomed = {("geom", w) for w in _WALLS} | {("body", "ball"), ("site", "target"), ("geom", "terrain")}
        remove_elements(root, lambda e: (e.tag, e.get("name")) in doomed or e.tag == "rangefinder")

    def sample_init(self, key):
        quat = unit(jax.random.normal(key, (4,)))
        qpos = (
            self._init_qpos.at[self._root : self._root + 3]
            .set(0.0)
            .at[self._root + 3 : self._root + 7]
            .set(quat)
        )
        model = self.jax_model  # kinematics of a candidate pose, on jax Data whatever the impl
        data = mjx.kinematics(model, mjx.make_data(model, impl="jax").replace(qpos=qpos))
        lowest = jnp.stack(
            [
                lowest_point(
                    self.mj_model.geom_type[g],
                    self.mj_model.geom_size[g],
                    data.geom_xpos[g],
                    data.geom_xmat[g],
                )
                for g in self._floor_geoms
            ]
        )
        # dm_control stops at the first 1 cm step at which every geom's distance exceeds its margin
        steps = jnp.max(jnp.maximum(jnp.floor((self._floor_margins - lowest) / _HEIGHT_STEP) + 1, 0.0))
        return {"qpos": qpos.at[self._root + 2].set(steps * _HEIGHT_STEP), "lowest": jnp.min(lowest)}

    def _obs(self, data, info):
        egocentric_state = jnp.concatenate(
            [data.qpos[self._hinge_qpos], data.qvel[self._hinge_qvel], data.act]
        )
        return jnp.concatenate(
            [
                egocentric_state,
                data.sensordata[self._velocimeter],
                data.xmat[self._torso, 2, 2:],
                data.sensordata[self._imu],
                jnp.arcsinh(data.sensordata[self._force_torque]),
            ]
        )

    def _reward(self, data, info):
        speed = self.config.desired_speed
        upright = tolerance(data.xmat[self._torso, 2, 2], (1.0, float("inf")), 2.0, "linear", 0.0)
        forward_velocity = data.sensordata[self._velocimeter][0]
        move = tolerance(forward_velocity, (speed, float("inf")), speed, "linear", 0.5)
        return upright * move, {
            "reward_upright": upright,
            "reward_move": move,
            "forward_velocity": forward_velocity,
        }


QuadrupedWalk = variant(
    Quadruped, "QuadrupedWalk", "quadruped-walk: move forward at >= 0.5 m/s.", desired_speed=0.5
)
QuadrupedRun = variant(
    Quadruped, "QuadrupedRun", "quadruped-run: move forward at >= 5 m/s.", desired_speed=5.0
)
