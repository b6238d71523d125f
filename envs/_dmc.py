"""Shared machinery of the DeepMind Control suite tasks (cheetah, walker, hopper, humanoid, fish, quadruped).

Each domain module (``dmc_<domain>.py``) holds its config dataclass, its observation and reward, and
its ``initialize_episode``; this module holds what they share: the MJCF lookup in the installed
``dm_control`` package (read as files; no dm_control Python module is imported), the XML edits that
dm_control's own loaders make, ``tolerance`` (dm_control's ``rewards.tolerance``), the joint
randomiser (``randomize_limited_and_rotational_joints``) and the step/reset skeleton that
reproduces ``control.Environment`` with dm_control's ``legacy_step`` physics.

dm_control's env step, for the Euler integrator all these models use, is ``n_sub_steps`` full
``mj_step`` calls followed by one ``mj_step1`` (positions and velocities of the new state, no new
accelerations). MJX's ``step`` leaves kinematics from before its last integration, so after the
sub-steps :meth:`DmcTask.step` recomputes kinematics, com quantities and the position/velocity
sensors at the new state (:func:`sync_position_velocity`) and keeps the acceleration-stage sensors
(touch, force, torque, accelerometer) of the last sub-step, exactly as ``mj_step1`` does. A reset
ends with ``mj_forward`` with actuation disabled (dm_control's ``after_reset``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import importlib.util
import io
import math
import os
import shutil
import tempfile
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from .base import MjxEnv, Physics, State, TaskConfig

with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
    warnings.simplefilter("ignore")
    from mujoco import mjx

#: dm_control's default ``value_at_margin`` of ``rewards.tolerance``.
DEFAULT_VALUE_AT_MARGIN = 0.1


def suite_dir() -> str:
    """Directory of the installed ``dm_control/suite`` (MJCF files and ``common/``), found without import."""
    spec = importlib.util.find_spec("dm_control")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError(
            "dm_control is not installed (pip install dm-control); its MJCF files are needed"
        )
    return os.path.join(list(spec.submodule_search_locations)[0], "suite")


def parse_model(filename: str) -> ET.ElementTree:
    """dm_control's MJCF ``filename`` (e.g. ``"walker.xml"``) as an XML tree, to edit as its loader does."""
    path = os.path.join(suite_dir(), filename)
    if not os.path.exists(path):
        raise FileNotFoundError(f"dm_control suite model {filename!r} not found at {path}")
    return ET.parse(path)


@contextlib.contextmanager
def model_file(tree: ET.ElementTree, filename: str) -> Iterator[str]:
    """Path of ``tree`` written beside a copy of dm_control's ``common/`` (its ``<include>`` files)."""
    with tempfile.TemporaryDirectory() as tmp:
        shutil.copytree(os.path.join(suite_dir(), "common"), os.path.join(tmp, "common"))
        path = os.path.join(tmp, filename)
        tree.write(path)
        yield path


def find_element(root: ET.Element, tag: str, name: str) -> ET.Element:
    """The ``<tag name="name">`` element below ``root`` (ValueError if absent)."""
    for element in root.iter(tag):
        if element.get("name") == name:
            return element
    raise ValueError(f"no <{tag} name={name!r}> in the model")


def remove_elements(root: ET.Element, predicate: Callable[[ET.Element], bool]) -> int:
    """Remove every element below ``root`` for which ``predicate`` holds; returns how many."""
    removed = 0
    for parent in list(root.iter()):
        for child in list(parent):
            if predicate(child):
                parent.remove(child)
                removed += 1
    return removed


def keep_sensors(root: ET.Element, names: tuple[str, ...]) -> None:
    """Drop every sensor not in ``names``: sensors never feed back into the dynamics, so removing those
    no observation or reward reads changes nothing but the cost of computing them."""
    for sensor in root.iter("sensor"):
        for child in list(sensor):
            if child.get("name") not in names:
                sensor.remove(child)


def _sigmoid(x: jax.Array, value_at_1: float, sigmoid: str) -> jax.Array:
    """dm_control's ``rewards._sigmoids``: 1 at ``x == 0``, ``value_at_1`` at ``|x| == 1``."""
    if sigmoid in ("cosine", "linear", "quadratic"):
        if not 0 <= value_at_1 < 1:
            raise ValueError(f"value_at_margin must be in [0, 1) for {sigmoid!r}, got {value_at_1}")
    elif not 0 < value_at_1 < 1:
        raise ValueError(f"value_at_margin must be in (0, 1) for {sigmoid!r}, got {value_at_1}")
    if sigmoid == "gaussian":
        return jnp.exp(-0.5 * (x * math.sqrt(-2 * math.log(value_at_1))) ** 2)
    if sigmoid == "hyperbolic":
        return 1 / jnp.cosh(x * math.acosh(1 / value_at_1))
    if sigmoid == "long_tail":
        return 1 / ((x * math.sqrt(1 / value_at_1 - 1)) ** 2 + 1)
    if sigmoid == "reciprocal":
        return 1 / (jnp.abs(x) * (1 / value_at_1 - 1) + 1)
    if sigmoid == "cosine":
        scaled = x * math.acos(2 * value_at_1 - 1) / math.pi
        return jnp.where(jnp.abs(scaled) < 1, (1 + jnp.cos(jnp.pi * scaled)) / 2, 0.0)
    if sigmoid == "linear":
        scaled = x * (1 - value_at_1)
        return jnp.where(jnp.abs(scaled) < 1, 1 - scaled, 0.0)
    if sigmoid == "quadratic":
        scaled = x * math.sqrt(1 - value_at_1)
        return jnp.where(jnp.abs(scaled) < 1, 1 - scaled**2, 0.0)
    if sigmoid == "tanh_squared":
        return 1 - jnp.tanh(x * math.atanh(math.sqrt(1 - value_at_1))) ** 2
    raise ValueError(
        f"unknown sigmoid {sigmoid!r}; valid: gaussian, hyperbolic, long_tail, reciprocal, cosine, "
        "linear, quadratic, tanh_squared"
    )


def tolerance(
    x: jax.Array,
    bounds: tuple[float, float] = (0.0, 0.0),
    margin: float = 0.0,
    sigmoid: str = "gaussian",
    value_at_margin: float = DEFAULT_VALUE_AT_MARGIN,
) -> jax.Array:
    """dm_control's ``rewards.tolerance``: 1 where ``bounds[0] <= x <= bounds[1]``, else a sigmoid of the
    distance to the nearest bound in units of ``margin`` (0 outside if ``margin == 0``). Elementwise."""
    lower, upper = bounds
    if lower > upper:
        raise ValueError(f"tolerance bounds {bounds}: lower bound must be <= upper bound")
    if margin < 0:
        raise ValueError(f"tolerance margin={margin} must be non-negative")
    x = jnp.asarray(x)
    in_bounds = (lower <= x) & (x <= upper)
    if margin == 0:
        return jnp.where(in_bounds, 1.0, 0.0)
    distance = jnp.where(x < lower, lower - x, x - upper) / margin
    return jnp.where(in_bounds, 1.0, _sigmoid(distance, value_at_margin, sigmoid))


def small_control(ctrl: jax.Array) -> jax.Array:
    """dm_control's small-control factor of hopper-stand and humanoid: ``(4 + mean(tolerance(ctrl,
    margin=1, value_at_margin=0, quadratic))) / 5`` (``ctrl`` is the action as given, unclipped)."""
    return (4 + tolerance(ctrl, margin=1.0, sigmoid="quadratic", value_at_margin=0.0).mean()) / 5


def randomize_joints(model: mujoco.MjModel, qpos: jax.Array, key: jax.Array, rotational: bool = True):
    """dm_control's ``randomize_limited_and_rotational_joints`` on ``qpos`` ([nq]), joint by joint.

    Limited hinges/slides: U(range); limited balls: a random axis turned by U(0, limit). With
    ``rotational`` also unlimited hinges U(-pi, pi), unlimited balls a uniform unit quaternion, free
    joints' quaternion ``u / |u|`` with ``u ~ U(0, 1)^4`` (dm_control's own, deliberately kept rule);
    free joints' positions and unlimited slides keep ``qpos``. ``rotational=False`` randomises the
    limited hinges/slides only (cheetah's rule).
    """
    hinge, slide = int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)
    ball, free = int(mujoco.mjtJoint.mjJNT_BALL), int(mujoco.mjtJoint.mjJNT_FREE)
    keys = jax.random.split(key, max(model.njnt, 1))
    for joint in range(model.njnt):
        adr, kind, limited = (
            int(model.jnt_qposadr[joint]),
            int(model.jnt_type[joint]),
            bool(model.jnt_limited[joint]),
        )
        low, high = (float(v) for v in model.jnt_range[joint])
        key_a, key_b = jax.random.split(keys[joint])
        if limited and kind in (hinge, slide):
            qpos = qpos.at[adr].set(jax.random.uniform(key_a, (), minval=low, maxval=high))
        elif limited and kind == ball:
            axis = jax.random.normal(key_a, (3,))
            angle = jax.random.uniform(key_b, ()) * high
            quat = jnp.concatenate(
                [jnp.cos(angle / 2)[None], jnp.sin(angle / 2) * axis / jnp.linalg.norm(axis)]
            )
            qpos = qpos.at[adr : adr + 4].set(quat)
        elif not rotational or limited:
            continue
        elif kind == hinge:
            qpos = qpos.at[adr].set(jax.random.uniform(key_a, (), minval=-jnp.pi, maxval=jnp.pi))
        elif kind == ball:
            qpos = qpos.at[adr : adr + 4].set(unit(jax.random.normal(key_a, (4,))))
        elif kind == free:
            qpos = qpos.at[adr + 3 : adr + 7].set(unit(jax.random.uniform(key_a, (4,))))
    return qpos


def unit(v: jax.Array) -> jax.Array:
    """``v / |v|`` (last axis)."""
    return v / jnp.linalg.norm(v, axis=-1, keepdims=True)


def sync_position_velocity(model: mjx.Model, data: mjx.Data) -> mjx.Data:
    """MuJoCo's ``mj_step1`` as far as observations read it: kinematics, com position/velocity and the
    position/velocity-stage sensors at ``data``'s (qpos, qvel); acceleration-stage sensors are kept."""
    data = mjx.kinematics(model, data)
    data = mjx.com_pos(model, data)
    data = mjx.com_vel(model, data)
    data = mjx.sensor_pos(model, data)
    return mjx.sensor_vel(model, data)


def egocentric(vectors: jax.Array, xmat: jax.Array) -> jax.Array:
    """World-frame ``vectors`` ([..., 3]) in a body frame with orientation ``xmat`` ([3, 3]): ``v @ R``."""
    return vectors @ xmat


@dataclasses.dataclass(frozen=True)
class DmcConfig(TaskConfig):
    """Fields every DeepMind Control task has (each domain sets its own defaults)."""

    # Physics steps per env step: dm_control's n_sub_steps = control_timestep / physics timestep.
    frame_skip: int = 1
    # Must stay 0: the initial states follow dm_control's own rules (a nonzero value is an error).
    reset_noise_scale: float = 0.0


class DmcTask(MjxEnv):
    """A DeepMind Control suite task on MJX; subclasses supply ``_obs``, ``_reward`` and (if not the
    joint randomiser) ``sample_init``.

    No task terminates: ``done`` is always 0 and every episode ends by the time limit (1000 env steps,
    dm_control's ``time_limit / control_timestep`` for every task here), so the final transition
    bootstraps as dm_control's ``discount = 1`` does.
    """

    config_cls: ClassVar[type[DmcConfig]] = DmcConfig
    episode_length: ClassVar[int] = 1000
    #: dm_control's MJCF of the domain (in ``dm_control/suite``).
    xml_file: ClassVar[str] = ""

    def __init__(self, config: DmcConfig | None = None, physics: Physics | None = None):
        config = config if config is not None else self.config_cls()
        if config.reset_noise_scale != 0:
            raise ValueError(
                f"{type(self).__name__}: reset_noise_scale={config.reset_noise_scale} is not used by the "
                "DeepMind Control tasks (their initial states follow dm_control's rules); leave it 0"
            )
        tree = parse_model(self.xml_file)
        self.edit_model(tree.getroot(), config)
        with model_file(tree, self.xml_file) as path:
            super().__init__(path, config, physics)
        noact = self.mjx_model.opt.disableflags | mjx.DisableBit.ACTUATION
        #: The model with actuation disabled: dm_control's ``after_reset`` runs ``mj_forward`` so.
        self.mjx_model_noact = self.mjx_model.replace(opt=self.mjx_model.opt.replace(disableflags=noact))

    def edit_model(self, root: ET.Element, config: DmcConfig) -> None:
        """Edit the MJCF as dm_control's task loader does (default: none)."""

    def obj_id(self, kind: str, name: str) -> int:
        """Id of the named ``kind`` ("body", "geom", "site", "sensor", "joint") object of the model."""
        obj = {
            "body": mujoco.mjtObj.mjOBJ_BODY,
            "geom": mujoco.mjtObj.mjOBJ_GEOM,
            "site": mujoco.mjtObj.mjOBJ_SITE,
            "sensor": mujoco.mjtObj.mjOBJ_SENSOR,
            "joint": mujoco.mjtObj.mjOBJ_JOINT,
        }[kind]
        index = mujoco.mj_name2id(self.mj_model, obj, name)
        if index < 0:
            raise ValueError(f"{type(self).__name__}: no {kind} named {name!r} in the model")
        return int(index)

    def sensor_slice(self, *names: str) -> np.ndarray:
        """Indices into ``sensordata`` of the named sensors, in the order given."""
        ids = [self.obj_id("sensor", n) for n in names]
        return np.concatenate(
            [np.arange(self.mj_model.sensor_dim[i]) + self.mj_model.sensor_adr[i] for i in ids]
        )

    def joint_qpos_index(self, names: tuple[str, ...]) -> np.ndarray:
        """``qpos`` indices of the named scalar joints."""
        return np.array([self.mj_model.jnt_qposadr[self.obj_id("joint", n)] for n in names])

    def joint_qvel_index(self, names: tuple[str, ...]) -> np.ndarray:
        """``qvel`` indices of the named scalar joints."""
        return np.array([self.mj_model.jnt_dofadr[self.obj_id("joint", n)] for n in names])

    def sample_init(self, key: jax.Array) -> dict[str, jax.Array]:
        """dm_control's ``initialize_episode`` up to (not including) any settling: ``{"qpos": [nq], ...}``
        plus task extras. Default: ``randomize_limited_and_rotational_joints``."""
        return {"qpos": randomize_joints(self.mj_model, self._init_qpos, key)}

    def initial_data(self, init: dict[str, jax.Array]) -> mjx.Data:
        """``mjx.Data`` of ``init`` (zero qvel, act, ctrl and time) before dm_control's ``after_reset``."""
        return self.make_data().replace(qpos=init["qpos"])

    def episode_info(self, init: dict[str, jax.Array]) -> dict[str, jax.Array]:
        """Per-episode constants kept in ``State.info`` (default: none)."""
        return {}

    def _obs(self, data: mjx.Data, info: dict) -> jax.Array:
        raise NotImplementedError

    def _reward(self, data: mjx.Data, info: dict) -> tuple[jax.Array, dict[str, jax.Array]]:
        """``(reward, metrics)`` of the state ``data`` reached (dm_control's ``get_reward``)."""
        raise NotImplementedError

    # Staged reset: ``reset(k) == finish_reset(advance_reset^reset_stages(begin_reset(k)))``. The
    # training wrapper (envs/wrappers.py) uses the stages to spread an expensive reset (cheetah's 200
    # settling steps) over the previous episode, one stage per env step, instead of computing a whole
    # candidate reset on every step.
    @property
    def reset_stages(self) -> int:
        """Zero-control physics steps of the reset after ``initial_data`` (default: none)."""
        return 0

    def begin_reset(self, rng: jax.Array) -> dict[str, Any]:
        """The reset's first part: the sampled initial state before any settling steps."""
        init = self.sample_init(rng)
        return {"init": init, "data": self.initial_data(init)}

    def advance_reset(self, pending: dict[str, Any]) -> dict[str, Any]:
        """One settling stage: a physics step with zero control (dm_control's ``physics.step()``)."""
        data = pending["data"].replace(ctrl=jnp.zeros_like(pending["data"].ctrl))
        data = self.cphysics.step(data, 1) if self.impl == "c" else mjx.step(self.mjx_model, data)
        return {"init": pending["init"], "data": data}

    def finish_reset(self, pending: dict[str, Any]) -> State:
        """The reset's last part: time set to 0, dm_control's ``after_reset`` forward, the observation."""
        init, data = pending["init"], pending["data"]
        data = data.replace(time=jnp.zeros_like(data.time))
        if self.impl == "c":
            data = self.cphysics.forward(data, noact=True)
        else:
            data = mjx.forward(self.mjx_model_noact, data)
        info = self.episode_info(init)
        _, metrics = self._reward(data, info)
        metrics = jax.tree.map(jnp.zeros_like, metrics)
        zero = jnp.zeros(())
        return self.make_state(data, self._obs(data, info), zero, zero, metrics, info)

    def reset(self, rng: jax.Array) -> State:
        pending = self.begin_reset(rng)
        if self.reset_stages:
            pending = jax.lax.fori_loop(0, self.reset_stages, lambda _, p: self.advance_reset(p), pending)
        return self.finish_reset(pending)

    def _sync(self, data: mjx.Data) -> mjx.Data:
        """``sync_position_velocity`` on jax or warp. MJX's stage functions past kinematics are
        JAX-only, so on warp a full ``forward`` at the new state stands in, with the acceleration-stage
        sensors put back to the last sub-step's values (``mj_step1`` keeps them)."""
        if self.impl != "warp":
            return sync_position_velocity(self.mjx_model, data)
        acc = self._acc_sensor_index
        synced = mjx.forward(self.mjx_model, data)
        if acc.size == 0:
            return synced
        return synced.replace(sensordata=synced.sensordata.at[acc].set(data.sensordata[acc]))

    @functools.cached_property
    def _acc_sensor_index(self) -> np.ndarray:
        m = self.mj_model
        acc = [
            np.arange(m.sensor_adr[i], m.sensor_adr[i] + m.sensor_dim[i])
            for i in range(m.nsensor)
            if m.sensor_needstage[i] == mujoco.mjtStage.mjSTAGE_ACC
        ]
        return np.concatenate(acc).astype(np.int32) if acc else np.zeros(0, np.int32)

    def step(self, state: State, action: jax.Array) -> State:
        if self.impl == "c":  # C MuJoCo: the sub-steps, then mj_step1 itself (dm_control's legacy step)
            data = state.pipeline_state.replace(ctrl=action)
            data = self.cphysics.step(data, self.config.frame_skip, step1=True)
        else:
            data = self._sync(self.pipeline_step(state.pipeline_state, action))
        reward, metrics = self._reward(data, state.info)
        return self.make_state(data, self._obs(data, state.info), reward, 0.0, metrics, state.info)


def variant(base: type[DmcTask], name: str, doc: str, **defaults: Any) -> type[DmcTask]:
    """A registered task of ``base``'s domain: a subclass whose config defaults are ``defaults``."""
    fields = {f.name: f for f in dataclasses.fields(base.config_cls)}
    unknown = sorted(set(defaults) - set(fields))
    if unknown:
        raise ValueError(f"{base.__name__} has no config field(s) {unknown}")
    config_cls = dataclasses.make_dataclass(
        f"{name}Config",
        [(k, fields[k].type, dataclasses.field(default=v)) for k, v in defaults.items()],
        bases=(base.config_cls,),
        frozen=True,
    )
    config_cls.__module__ = base.__module__
    config_cls.__doc__ = f"Config of ``{name}`` ({base.config_cls.__name__} with its own defaults)."
    return type(name, (base,), {"config_cls": config_cls, "__module__": base.__module__, "__doc__": doc})
