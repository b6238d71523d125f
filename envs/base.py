"""Env protocol, physics knobs and the MJX stepping helper shared by every task.

Every task is a brax ``Env`` (``reset(key) -> State``, ``step(state, action) -> State``) whose
``pipeline_state`` is an ``mjx.Data``, so brax's own trainers run on our envs unchanged. A raw task
never resets itself and never truncates: ``done`` is the task's *termination* only. Time limits,
auto-reset (keeping the true final observation) and the NaN guard live in ``wrappers.py``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import os
import warnings
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# mujoco.mjx prints "Failed to import warp" when the optional Warp backend is absent; we use impl="jax".
with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
    warnings.simplefilter("ignore")
    from brax.envs.base import Env as BraxEnv
    from brax.envs.base import State
    from mujoco import mjx

from . import contacts  # noqa: E402  (C MuJoCo's plane-capsule contact frame)

__all__ = ["State", "Physics", "TaskConfig", "MjxEnv", "gymnasium_asset", "resolve_impl", "tree_where", "IMPLS"]

_SOLVERS = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}
_CONES = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}
#: Physics implementations (``env.physics.impl``); "auto" resolves to one of the others (``resolve_impl``).
IMPLS = ("auto", "jax", "warp", "c")
#: MuJoCo Warp's overflow bits that mean a buffer was too small and something was dropped (its
#: ``OverflowType``: NEFC, NJMAX_NNZ, BROADPHASE, NARROWPHASE, CCD, NVMAX). ITERATIONS/LS_ITERATIONS
#: (the solver stopped at its iteration limit) are the normal case under fixed iteration counts.
WARP_OVERFLOW_MASK = (1 << 0) | (1 << 1) | (1 << 2) | (1 << 3) | (1 << 4) | (1 << 7)


@dataclasses.dataclass(frozen=True)
class Physics:
    """Physics knobs that trade fidelity for speed. Defaults keep the model's own (faithful) values."""

    # Solver: "model" keeps the MJCF's choice (PGS is mapped to newton: MJX has no PGS), or newton|cg.
    solver: str = "model"
    # Constraint-solver iterations; 0 keeps the model's own value.
    iterations: int = 0
    # Line-search iterations of the solver; 0 keeps the model's own value.
    ls_iterations: int = 0
    # Friction cone: "model" keeps the MJCF's choice, or pyramidal|elliptic.
    cone: str = "model"
    # Disable Euler damping (implicit joint damping); MJX runs faster without it. False is faithful.
    disable_eulerdamp: bool = False
    # Physics implementation: jax (MJX's JAX pipeline), warp (MuJoCo Warp through MJX; GPU, needs
    # warp-lang), c (C MuJoCo, float64, through a host callback; CPU backend only, not differentiable),
    # auto (warp on a GPU where warp-lang imports, else jax). docs/envs.md compares them.
    impl: str = "auto"
    # warp: contact slots shared by ALL worlds (envs) of one physics call; 0 = sized from the model
    # (an upper bound on one world's contacts) times the program's largest batch.
    naconmax: int = 0
    # warp: constraint rows per world; 0 = sized from the model (limits, equalities, friction loss and
    # the contact upper bound). An overflow of either stops the run and names the field to raise.
    njmax: int = 0
    # C MuJoCo's plane-capsule contact frame (MJX swaps in a world axis for steep capsules, which turns
    # pyramidal friction cones; envs/contacts.py). jax and warp; True is faithful, False is MJX's own.
    faithful_contacts: bool = True

    def validate(self) -> None:
        """Raise ValueError naming the bad field and the valid choices."""
        if self.impl not in IMPLS:
            raise ValueError(f"physics.impl={self.impl!r}; valid: {', '.join(IMPLS)}")
        if self.solver not in ("model", *_SOLVERS):
            raise ValueError(f"physics.solver={self.solver!r}; valid: model, {', '.join(_SOLVERS)}")
        if self.cone not in ("model", *_CONES):
            raise ValueError(f"physics.cone={self.cone!r}; valid: model, {', '.join(_CONES)}")
        for name in ("iterations", "ls_iterations"):
            if getattr(self, name) < 0:
                raise ValueError(f"physics.{name}={getattr(self, name)} must be >= 0 (0 = model's own)")
        for name in ("naconmax", "njmax"):
            if getattr(self, name) < 0:
                raise ValueError(f"physics.{name}={getattr(self, name)} must be >= 0 (0 = sized from the model)")
        if not isinstance(self.faithful_contacts, bool):
            raise ValueError(f"physics.faithful_contacts={self.faithful_contacts!r}; valid: true, false")


def warp_available() -> bool:
    """Whether MJX's Warp backend can run here (warp-lang imports and MJX found mujoco_warp)."""
    from mujoco.mjx import warp as mjx_warp

    return bool(getattr(mjx_warp, "WARP_INSTALLED", False)) and getattr(mjx_warp, "mujoco_warp", None) is not None


def resolve_impl(requested: str, backend: str | None = None) -> str:
    """The implementation ``env.physics.impl=requested`` runs on ``backend`` (default: JAX's).

    ``auto`` is ``warp`` on a GPU where warp-lang imports, else ``jax``. An explicit ``warp`` without
    warp-lang raises ValueError saying how to install it.
    """
    backend = backend or jax.default_backend()
    if requested not in IMPLS:
        raise ValueError(f"physics.impl={requested!r}; valid: {', '.join(IMPLS)}")
    if requested == "auto":
        return "warp" if backend == "gpu" and warp_available() else "jax"
    if requested == "c" and backend != "cpu":
        raise ValueError(
            f"env.physics.impl=c steps C MuJoCo on the host CPU through a callback and runs only on the "
            f"CPU backend (this one is {backend!r}); use env.physics.impl=jax or warp here, or JAX_PLATFORMS=cpu"
        )
    if requested == "warp" and not warp_available():
        raise ValueError(
            "env.physics.impl=warp needs warp-lang (the version mujoco-mjx asks for): "
            "pip install 'mjxrl[warp]'; or use env.physics.impl=jax"
        )
    return requested


def tree_where(cond: jax.Array, new: Any, old: Any) -> Any:
    """``new`` where ``cond`` else ``old``, leaf by leaf, for pytrees that may hold ``mjx.Data``.

    ``mjx.Data`` goes through its own ``Data.where``: on the warp backend some of its fields (the
    contact buffers shared by all worlds) are not per env and must not be selected per env; on the
    jax backend it is exactly ``jnp.where`` on every leaf.
    """

    def select(a, b):
        if isinstance(b, mjx.Data):
            return b.where(cond, a)
        return jnp.where(cond, a, b)

    return jax.tree.map(select, new, old, is_leaf=lambda x: isinstance(x, mjx.Data))


def _max_contacts(m: mujoco.MjModel) -> tuple[int, int]:
    """``(all, world)``: upper bounds on one world's contacts, from every geom pair the collision filter
    admits (and explicit pairs) times the most contacts MuJoCo's collider makes for that pair of
    shapes; ``world`` counts only the pairs with a geom of the world body (floor, terrain, walls)."""
    g = mujoco.mjtGeom
    most = {
        frozenset([g.mjGEOM_PLANE, g.mjGEOM_SPHERE]): 1,
        frozenset([g.mjGEOM_PLANE, g.mjGEOM_CAPSULE]): 2,
        frozenset([g.mjGEOM_PLANE, g.mjGEOM_ELLIPSOID]): 1,
        frozenset([g.mjGEOM_PLANE, g.mjGEOM_CYLINDER]): 4,
        frozenset([g.mjGEOM_PLANE, g.mjGEOM_BOX]): 4,
        frozenset([g.mjGEOM_SPHERE]): 1,
        frozenset([g.mjGEOM_SPHERE, g.mjGEOM_CAPSULE]): 1,
        frozenset([g.mjGEOM_CAPSULE]): 2,
        frozenset([g.mjGEOM_BOX]): 8,
    }
    body_parent = m.body_parentid
    weld = m.body_weldid
    # <exclude> pairs of bodies: MuJoCo packs each as (body1 << 16) + body2.
    exclude = set()
    for sig in np.asarray(m.exclude_signature, np.int64).reshape(-1):
        b1, b2 = int(sig >> 16), int(sig & 0xFFFF)
        exclude.add((min(b1, b2), max(b1, b2)))
    filterparent = not (m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)
    total = world = 0
    for i in range(m.ngeom):
        for j in range(i + 1, m.ngeom):
            if not ((m.geom_contype[i] & m.geom_conaffinity[j]) or (m.geom_contype[j] & m.geom_conaffinity[i])):
                continue
            bi, bj = int(weld[m.geom_bodyid[i]]), int(weld[m.geom_bodyid[j]])
            if bi == bj:
                continue
            if filterparent and bi != 0 and bj != 0 and (
                weld[body_parent[bi]] == bj or weld[body_parent[bj]] == bi
            ):
                continue
            body_i, body_j = int(m.geom_bodyid[i]), int(m.geom_bodyid[j])
            if (min(body_i, body_j), max(body_i, body_j)) in exclude:
                continue
            n = most.get(frozenset([int(m.geom_type[i]), int(m.geom_type[j])]), 4)
            total += n
            world += n if 0 in (bi, bj) else 0
    for k in range(m.npair):
        g1, g2 = m.pair_geom1[k], m.pair_geom2[k]
        n = most.get(frozenset([int(m.geom_type[g1]), int(m.geom_type[g2])]), 4)
        total += n
        world += n if 0 in (int(weld[m.geom_bodyid[g1]]), int(weld[m.geom_bodyid[g2]])) else 0
    return max(total, 1), world


#: Contacts per world that warp's buffers are sized for at least (MuJoCo Warp's own default nconmax
#: for a model without height fields or SDFs), when the model admits more (``warp_sizes``).
WARP_MIN_CONTACTS = 48


def contacts_per_world(m: mujoco.MjModel) -> int:
    """Contacts per world warp's buffers are sized for: the model's upper bound where it is at most
    the ground contacts' bound or ``WARP_MIN_CONTACTS``; else the larger of those two (all links on
    the floor at once, plus room for some self-contacts). More is detected as an overflow."""
    total, world = _max_contacts(m)
    return min(total, max(world, WARP_MIN_CONTACTS))


def warp_sizes(m: mujoco.MjModel, physics: Physics, worlds: int) -> tuple[int, int]:
    """``(naconmax, njmax)`` for MuJoCo Warp: the physics fields where set, else sized from the model.

    naconmax (all worlds of one call) = ``contacts_per_world`` x ``worlds``; njmax (per world) = limit,
    equality and friction-loss rows plus that many contacts' rows (pyramidal: 2 (condim - 1) per
    contact, elliptic: condim), rounded up to a multiple of 8.
    """
    contacts = contacts_per_world(m)
    naconmax = physics.naconmax or contacts * max(int(worlds), 1)
    if physics.njmax:
        return naconmax, physics.njmax
    condim = int(max(m.geom_condim.max(initial=1), m.pair_dim.max(initial=1)))
    per_contact = condim if m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC else max(1, 2 * (condim - 1))
    limits = int(np.sum(m.jnt_limited)) + int(np.sum(m.tendon_limited))
    equality = 6 * m.neq
    friction = int(np.sum(m.dof_frictionloss > 0)) + int(np.sum(m.tendon_frictionloss > 0))
    rows = limits + equality + friction + contacts * per_contact
    return naconmax, int(-(-rows // 8) * 8)


#: Named physics presets. "faithful" keeps the model. "fast": fewer of the gym models' solver
#: iterations (100 -> 25; line search 50 -> 6, 12 until 2026-12-18), Euler damping kept (dropping it
#: cost halfcheetah 13% of |qvel| per step for ~1% speed on CPU; docs/envs.md). "brax": brax's own MJX speed
#: setting for ant/humanoid (Newton, 1 iteration, 4 line-search iterations, no Euler damping), the
#: "1/4" rows of shared/MEASURED.md (~10x faster than faithful on the GPU); it can diverge where the
#: others do not (the NaN guard resets such envs). Fidelity and speed of each: docs/envs.md.
PHYSICS_PRESETS: dict[str, dict[str, Any]] = {
    "faithful": {},
    "fast": {"iterations": 25, "ls_iterations": 6},  # line search 12 -> 6 on 2026-12-18 (docs/envs.md)
    "brax": {"iterations": 1, "ls_iterations": 4, "disable_eulerdamp": True},
}


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """Fields every task config has; a task's own config dataclass extends this one."""

    # Number of MuJoCo physics steps per env step (gymnasium's frame_skip).
    frame_skip: int = 1
    # Scale of the uniform/normal noise added to the initial qpos/qvel.
    reset_noise_scale: float = 0.0


def gymnasium_asset(filename: str) -> str:
    """Path of one of gymnasium's installed MuJoCo MJCF files (the faithful task models)."""
    import gymnasium

    path = os.path.join(os.path.dirname(gymnasium.__file__), "envs", "mujoco", "assets", filename)
    if not os.path.exists(path):
        raise FileNotFoundError(f"gymnasium asset {filename!r} not found at {path}")
    return path


def apply_physics(model: mujoco.MjModel, physics: Physics) -> mujoco.MjModel:
    """Return ``model`` with the physics knobs applied (in place; MJX-compatible solver forced)."""
    physics.validate()
    if physics.solver != "model":
        model.opt.solver = _SOLVERS[physics.solver]
    elif model.opt.solver == mujoco.mjtSolver.mjSOL_PGS:
        model.opt.solver = mujoco.mjtSolver.mjSOL_NEWTON  # MJX has no PGS (docs/envs.md)
    if physics.cone != "model":
        model.opt.cone = _CONES[physics.cone]
    if physics.iterations:
        model.opt.iterations = physics.iterations
    if physics.ls_iterations:
        model.opt.ls_iterations = physics.ls_iterations
    if physics.disable_eulerdamp:
        model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    return model


def _traced_once(method):
    """``method`` run through a per-object ``jax.jit`` (see ``MjxEnv.__init_subclass__``)."""

    @functools.wraps(method)
    def wrapper(self, *args):
        # Keyed by the object too: a shallow copy shares ``__dict__`` entries but not ``self``.
        jitted = self.__dict__.setdefault("_jitted", {})
        fn = jitted.get((method, id(self)))
        if fn is None:
            fn = jitted[(method, id(self))] = jax.jit(functools.partial(method, self))
        return fn(*args)

    wrapper._traced_once = True
    return wrapper


class MjxEnv(BraxEnv):
    """Base of the MJX tasks: loads an MJCF, applies ``Physics``, steps ``frame_skip`` times.

    Subclasses set ``config_cls`` and implement ``reset``/``step`` with ``pipeline_init`` and
    ``pipeline_step``; they report reward terms in ``State.metrics`` and termination in ``done``.
    """

    config_cls: ClassVar[type[TaskConfig]] = TaskConfig
    #: Natural episode length of the task in env steps (the episode wrapper's default).
    episode_length: ClassVar[int] = 1000

    def __init_subclass__(cls, **kwargs):
        """Wrap every task's own ``reset`` and ``step``.

        - Each runs through a ``jax.jit`` of this env object, so a program that resets or steps the
          task in several places (the training chunk's auto-reset, init, the evaluation program)
          traces MJX from Python once per argument signature and reuses the jaxpr; batching and
          lowering that nested call are cached too. This changes tracing only (XLA inlines the call).
        - ``step`` carries metrics that outer wrappers added (brax's EvalWrapper adds ``reward`` at
          reset), so brax's trainers can scan over our envs; our own keys win.
        """
        super().__init_subclass__(**kwargs)
        own_reset = cls.__dict__.get("reset")
        if own_reset is not None and not getattr(own_reset, "_traced_once", False):
            cls.reset = _traced_once(own_reset)
        inner = cls.__dict__.get("step")
        if inner is None or getattr(inner, "_carries_metrics", False):
            return
        inner = _traced_once(inner)

        @functools.wraps(inner)
        def step(self, state: State, action: jax.Array) -> State:
            nxt = inner(self, state, action)
            extra = {k: v for k, v in state.metrics.items() if k not in nxt.metrics}
            return nxt.replace(metrics={**extra, **nxt.metrics}) if extra else nxt

        step._carries_metrics = True
        cls.step = step

    def __init__(self, xml_path: str, config: TaskConfig | None = None, physics: Physics | None = None):
        self.config = config if config is not None else self.config_cls()
        self.physics = physics if physics is not None else Physics()
        self.mj_model = apply_physics(mujoco.MjModel.from_xml_path(xml_path), self.physics)
        #: The implementation that runs (``env.physics.impl`` resolved on this backend).
        self.impl = resolve_impl(self.physics.impl)
        #: Worlds (envs) in the largest physics call of the program (sizes warp's contact buffer);
        #: the trainer sets it with ``set_worlds`` before tracing.
        self.worlds = 1
        # This process's own device: mjx's default (jax.devices()[0]) belongs to process 0 in a
        # multi-host run, and a program cannot close over another host's arrays.
        self.mjx_model = self._put_model(self.mj_model)
        self._init_qpos = jnp.asarray(self.mj_model.qpos0)
        self._nq, self._nv = self.mj_model.nq, self.mj_model.nv
        ctrl_range = np.asarray(self.mj_model.actuator_ctrlrange, dtype=np.float32)
        limited = np.asarray(self.mj_model.actuator_ctrllimited, dtype=bool)
        self.action_low = np.where(limited, ctrl_range[:, 0], -1.0).astype(np.float32)
        self.action_high = np.where(limited, ctrl_range[:, 1], 1.0).astype(np.float32)

    def _put_model(self, mj_model: mujoco.MjModel) -> mjx.Model:
        """``mj_model`` on this process's device, for ``self.impl``."""
        device = jax.local_devices()[0]
        if self.impl in ("jax", "c"):
            model = mjx.put_model(mj_model, impl="jax", device=device)
            if self.impl == "jax":  # C MuJoCo's plane-capsule contact frame, if asked (envs/contacts.py)
                model = contacts.for_jax_model(model, self.physics.faithful_contacts)
            if self.impl == "c":  # C MuJoCo on the host; the JAX model gives the layout (envs/cphysics.py)
                from .cphysics import CPhysics

                self.cphysics = CPhysics(
                    mj_model, model, rne_post=getattr(self, "uses_cfrc_ext", False),
                    extra_fields=getattr(self, "c_extra_fields", ()),
                )
            return model
        contacts.for_warp(self.physics.faithful_contacts)  # process-global on warp (envs/contacts.py)
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                model = mjx.put_model(mj_model, impl="warp", device=device)
        except NotImplementedError as e:
            raise ValueError(
                f"{type(self).__name__}: MuJoCo Warp does not support this model ({e}); "
                "use env.physics.impl=jax"
            ) from e
        if getattr(self, "uses_cfrc_ext", False):
            # MJWarp computes cfrc_ext inside its step when asked (mjx.rne_postconstraint is JAX-only).
            model = model.replace(opt=model.opt.replace(_impl=model.opt._impl.replace(run_rne_postconstraint=True)))
        return model

    @functools.cached_property
    def jax_model(self) -> mjx.Model:
        """The model on MJX's JAX pipeline whatever ``impl`` is: for the few task computations that
        only it offers (e.g. a reset's collision check of candidate poses on jax Data)."""
        return mjx.put_model(self.mj_model, impl="jax") if self.impl == "warp" else self.mjx_model

    def set_worlds(self, worlds: int) -> None:
        """Size warp's shared contact buffer for programs that step up to ``worlds`` envs in one call.

        Drops this env's cached traces of ``reset``/``step``, so later calls see the new size (a program
        already traced keeps the size it saw: call this before building programs). No effect on jax.
        """
        if int(worlds) < 1:
            raise ValueError(f"worlds={worlds} must be >= 1")
        if int(worlds) != self.worlds:
            self.worlds = int(worlds)
            # reset/step traced before (e.g. by observation_size) saw the old size: trace them anew.
            self.__dict__.pop("_jitted", None)

    @property
    def warp_sizes(self) -> tuple[int, int]:
        """``(naconmax, njmax)`` warp allocates for ``self.worlds`` worlds (``warp_sizes``)."""
        return warp_sizes(self.mj_model, self.physics, self.worlds)

    def make_data(self) -> mjx.Data:
        """A fresh ``mjx.Data`` of this env's implementation (warp: sized by ``warp_sizes``)."""
        if self.impl == "jax":
            return mjx.make_data(self.mjx_model, impl="jax")
        if self.impl == "c":
            return self.cphysics.make_data()
        naconmax, njmax = self.warp_sizes
        with contextlib.redirect_stdout(io.StringIO()):
            return mjx.make_data(self.mj_model, impl="warp", naconmax=naconmax, njmax=njmax)

    @property
    def dt(self) -> float:
        """Seconds of simulated time per env step."""
        return float(self.mj_model.opt.timestep) * self.config.frame_skip

    @property
    def action_size(self) -> int:
        return int(self.mj_model.nu)

    @functools.cached_property
    def observation_size(self) -> int:
        state = jax.eval_shape(self.reset, jax.random.PRNGKey(0))
        return int(state.obs.shape[-1])

    @property
    def backend(self) -> str:
        return "mjx"

    def pipeline_init(self, qpos: jax.Array, qvel: jax.Array) -> mjx.Data:
        """mjx.Data at (qpos, qvel) after ``mjx.forward`` (positions, contacts, sensors computed)."""
        data = self.make_data()
        data = data.replace(qpos=qpos, qvel=qvel, ctrl=jnp.zeros(self.mj_model.nu))
        if self.impl == "c":
            return self.cphysics.forward(data)
        return mjx.forward(self.mjx_model, data)

    def pipeline_step(self, data: mjx.Data, ctrl: jax.Array) -> mjx.Data:
        """``frame_skip`` physics steps with ``ctrl`` held (gymnasium's ``do_simulation``)."""
        data = data.replace(ctrl=ctrl)
        if self.impl == "c":  # one host callback for the whole batch and all frame_skip steps
            return self.cphysics.step(data, self.config.frame_skip)

        def body(d, _):
            return mjx.step(self.mjx_model, d), None

        data, _ = jax.lax.scan(body, data, None, length=self.config.frame_skip)
        return data

    def reset_noise(self, key: jax.Array, qpos_scale: float, qvel_scale: float, *, qvel_normal: bool = False):
        """gymnasium-style initial state: qpos0 + U(-s, s) and zero + U(-s, s) (or s * N(0, 1))."""
        key_q, key_v = jax.random.split(key)
        qpos = self._init_qpos + jax.random.uniform(key_q, (self._nq,), minval=-qpos_scale, maxval=qpos_scale)
        if qvel_normal:
            qvel = qvel_scale * jax.random.normal(key_v, (self._nv,))
        else:
            qvel = jax.random.uniform(key_v, (self._nv,), minval=-qvel_scale, maxval=qvel_scale)
        return qpos, qvel

    @staticmethod
    def make_state(data: mjx.Data, obs: jax.Array, reward, terminated, metrics: dict, info=None) -> State:
        """Build a ``State`` with float32 reward/done and every metric as float32.

        On the warp backend the metrics gain ``physics_overflow`` (1 where MuJoCo Warp dropped contacts
        or constraint rows: its buffers, sized by ``env.physics.naconmax``/``njmax``, were too small).
        """
        if data.impl == mjx.Impl.WARP:
            overflow = (data._impl.overflow & WARP_OVERFLOW_MASK) != 0
            metrics = {**metrics, "physics_overflow": overflow}
        return State(
            pipeline_state=data,
            obs=obs.astype(jnp.float32),
            reward=jnp.asarray(reward, jnp.float32),
            done=jnp.asarray(terminated, jnp.float32),
            metrics={k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()},
            info={} if info is None else info,
        )


def config_from_overrides(config_cls: type, overrides: dict[str, Any], where: str) -> Any:
    """Build ``config_cls(**overrides)``; unknown keys raise ValueError listing the valid ones."""
    valid = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(overrides) - valid)
    if unknown:
        raise ValueError(f"unknown {where} key(s) {unknown}; valid: {sorted(valid)}")
    return config_cls(**overrides)
