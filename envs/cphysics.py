"""``env.physics.impl = "c"``: C MuJoCo (float64, the engine gymnasium and dm_control run) stepped
through ONE batched host callback inside the jitted program.

On the CPU backend the "host" is the device: the callback (:func:`host_call`: a direct lowering to
XLA's CPU Python callback, else ``jax.pure_callback``) gets the batch's buffers and nothing crosses a
bus. ``vmap_method="broadcast_all"`` makes every ``vmap`` level (seeds x envs, evaluation episodes)
arrive as leading batch axes of one call, which loops over the envs in C (``mj_setState`` ->
``mj_step`` x frame_skip [-> ``mj_rnePostConstraint``] [-> ``mj_step1``] -> ``mj_getState``), on a
thread pool when the batch is large enough. The physics is not differentiable: a gradient through
it raises (model-free RL never needs one).

State. ``pipeline_state`` stays an ``mjx.Data`` of the JAX layout (a subclass, :class:`CData`),
so every task's observation and reward code reads ``qpos``, ``xpos``, ``sensordata``,
``_impl.cfrc_ext``, ... unchanged: after every operation those fields are refreshed from the
MjData (as float32, or float64 under ``jax_enable_x64``). Beside them ``CData.c_state`` carries
the exact float64 integration state (``mjSTATE_INTEGRATION``: time, qpos, qvel, act, warm start,
ctrl, applied forces, mocap, ...) as raw bits (uint32 pairs), so C continues from exactly where it
stopped and a trajectory equals gymnasium's / dm_control's C env bit for bit. An edit of a public
state field in JAX (``data.replace(qpos=...)``, a reset's draws, ``time=0``) is honoured element by
element: where a public value differs from its exact value rounded to the public dtype, the public
value (cast to float64) wins; elsewhere the exact value is kept.

Scratch ``MjData`` objects are only workspaces: each operation starts with ``mj_setState`` of the
env's own full integration state and recomputes every field it returns, so any worker may serve any
env and the result depends on the env's state alone (never on which env the workspace served before).

Fields that C keeps in variable-size arenas (contacts, constraint rows) and JAX-layout-only fields
(dense ``M``, ``actuator_moment``, ...) are not refreshed: they keep ``mjx.make_data``'s values.
A step during which C MuJoCo flagged a bad state (``mjWARN_BADQPOS/QVEL/QACC``: C then silently
resets the data to ``qpos0``, as gymnasium would see it) returns NaN ``qpos``, so the training
wrapper's NaN guard discards the step and resets the env, as on the JAX path.
"""

import contextlib
import copy
import functools
import io
import os
import queue
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
    warnings.simplefilter("ignore")
    from mujoco import mjx

__all__ = ["CData", "CPhysics", "exact_state", "host_call", "THREADS_ENV", "CALLBACK_ENV"]

#: The state C needs to continue exactly (what ``mujoco.rollout`` and ``mj_step`` depend on).
STATE_SPEC = int(mujoco.mjtState.mjSTATE_INTEGRATION)
#: ``mjSTATE_INTEGRATION``'s components in the order ``mj_getState`` writes them, each with the
#: ``mjx.Data`` field that mirrors it (None: no mirror; the exact value is always kept).
_COMPONENTS = (
    ("mjSTATE_TIME", "time"),
    ("mjSTATE_QPOS", "qpos"),
    ("mjSTATE_QVEL", "qvel"),
    ("mjSTATE_ACT", "act"),
    ("mjSTATE_HISTORY", "history"),
    ("mjSTATE_WARMSTART", "qacc_warmstart"),
    ("mjSTATE_CTRL", "ctrl"),
    ("mjSTATE_QFRC_APPLIED", "qfrc_applied"),
    ("mjSTATE_XFRC_APPLIED", "xfrc_applied"),
    ("mjSTATE_EQ_ACTIVE", "eq_active"),
    ("mjSTATE_MOCAP_POS", "mocap_pos"),
    ("mjSTATE_MOCAP_QUAT", "mocap_quat"),
    ("mjSTATE_USERDATA", "userdata"),
    ("mjSTATE_PLUGIN", "plugin_state"),
    ("mjSTATE_PLASTIC", None),
)
#: Public ``mjx.Data`` fields refreshed from the MjData after every operation (besides the state
#: fields): what the tasks read (positions, orientations, sensors, velocities, actuator forces)
#: and their close kin. Each is one more output of the callback, so the list is kept to these; the
#: other fields keep ``mjx.make_data``'s values (a task needing more sets ``c_extra_fields``).
REFRESHED = ("qacc", "act_dot", "sensordata", "xpos", "xquat", "xmat", "xipos", "ximat", "geom_xpos",
             "geom_xmat", "site_xpos", "site_xmat", "subtree_com", "cvel", "qfrc_actuator",
             "actuator_force", "actuator_length", "ten_length")
#: Fields of the JAX backend's ``data._impl`` refreshed the same way (``cfrc_ext`` only where the
#: task reads it, i.e. where each step ends with ``mj_rnePostConstraint``).
REFRESHED_IMPL = ("cinert",)
#: C MuJoCo's warnings that mean it found the state invalid and reset the data (mj_checkPos/Vel/Acc).
_BAD_STATE = tuple(int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                                    mujoco.mjtWarning.mjWARN_BADQACC))
#: Environment variable: worker threads of the C loop (default: the machine's cores; 1 = no pool).
THREADS_ENV = "MJXRL_C_THREADS"
#: Smallest number of envs a worker thread is given: the pool is used from 2 x this many envs. Measured
#: on 2 shared cores (docs/envs.md): 2 threads were 0.8-1.0x of one at 4-16 envs (hopper, humanoid)
#: and 1.0x (hopper) / 1.6x (humanoid) at 128.
MIN_ENVS_PER_THREAD = 16


#: Environment variable: "pure" forces ``jax.pure_callback`` instead of the direct host call below.
CALLBACK_ENV = "MJXRL_C_CALLBACK"


def _direct_host_call():
    """A host-call primitive lowered straight to XLA's CPU Python callback.

    ``jax.pure_callback`` ``device_put``s every argument back into a ``jax.Array`` before calling
    the function (~70 us for one small array, ~35 us more per further one, on the 2-core CPU
    machine): a trivial 17-output callback cost ~270 us per call that way and ~40 us through this
    primitive, where one env step of hopper's C physics costs ~100 us. The primitive hands the
    callback the numpy buffers themselves, with JAX's own batching rule (``vmap_method=
    "broadcast_all"``) and callback sharding. It uses JAX internals (``jax._src``), so it is probed
    once (:func:`host_call`) and ``jax.pure_callback`` is used wherever the probe fails or
    ``MJXRL_C_CALLBACK=pure``.
    """
    from jax._src import core, dispatch, ffi
    from jax._src.callback import _callback_op_sharding, emit_python_callback
    from jax._src.interpreters import batching, mlir

    prim = core.Primitive("mjxrl_c_physics")
    prim.multiple_results = True
    prim.def_impl(functools.partial(dispatch.apply_primitive, prim))
    prim.def_abstract_eval(lambda *avals, callback, result_avals, vmap_method: result_avals)

    def lowering(ctx, *args, callback, result_avals, vmap_method):
        sharding = _callback_op_sharding(ctx.module_context.axis_context, None, ctx.avals_out)
        result, _, _ = emit_python_callback(
            ctx, lambda *a: tuple(callback(*a)), None, list(args), ctx.avals_in, ctx.avals_out,
            has_side_effect=False, returns_token=False, sharding=sharding,
        )
        return result

    mlir.register_lowering(prim, lowering, cacheable=False)
    batching.primitive_batchers[prim] = functools.partial(ffi.ffi_batching_rule, prim)

    def call(fn, result_shapes, *args):
        avals = tuple(core.ShapedArray(r.shape, r.dtype) for r in result_shapes)
        return tuple(prim.bind(*args, callback=fn, result_avals=avals, vmap_method="broadcast_all"))

    return call


def _pure_host_call(fn, result_shapes, *args):
    return tuple(jax.pure_callback(fn, tuple(result_shapes), *args, vmap_method="broadcast_all"))


_HOST_CALL: list = []


def host_call():
    """``call(fn, result_shapes, *args)``: the direct primitive where its probe (a nested vmap of
    a tiny callback, compiled and run) passes, else ``jax.pure_callback``. Decided once per process,
    on the first call, which must not be inside a trace (``CPhysics`` calls it when built)."""
    if not _HOST_CALL:
        choice = _pure_host_call
        if os.environ.get(CALLBACK_ENV, "") != "pure":
            try:
                direct = _direct_host_call()
                shape = (jax.ShapeDtypeStruct((3,), jnp.float32),)
                double = lambda x: direct(lambda a: (np.asarray(a) * 2,), shape, x)[0]
                probe = jax.jit(jax.vmap(jax.vmap(double)))
                x = np.arange(12, dtype=np.float32).reshape(2, 2, 3)
                if np.array_equal(np.asarray(probe(x)), 2 * x):
                    choice = direct
            except Exception as e:  # a JAX whose internals moved: the public path still works
                warnings.warn(
                    f"env.physics.impl=c: using jax.pure_callback (direct host call failed: {e!r})",
                    stacklevel=2,
                )
        _HOST_CALL.append(choice)
    return _HOST_CALL[0]


class CData(mjx.Data):
    """``mjx.Data`` (JAX layout) plus the exact float64 C state, as uint32 bits (``[2 * nstate]``).

    (This module has no ``from __future__ import annotations``: mjx registers a field as a pytree
    leaf only if its annotation IS ``jax.Array``, not the string.)
    """

    c_state: jax.Array


@jax.custom_jvp
def _not_differentiable(x: jax.Array) -> jax.Array:
    """Identity that refuses differentiation (the callback's inputs are bit-cast to integers, which
    would otherwise make every gradient through the physics a silent zero)."""
    return x


@_not_differentiable.defjvp
def _not_differentiable_jvp(primals, tangents):
    raise ValueError(
        "env.physics.impl=c is not differentiable (C MuJoCo runs in a host callback); "
        "use env.physics.impl=jax to differentiate through the physics"
    )


def _bits(state: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(state, np.float64).view(np.uint32)


def exact_state(data: CData, model: mujoco.MjModel) -> dict[str, np.ndarray]:
    """The exact float64 state of ``data`` (batched or not) by component: ``{"qpos": [..., nq], ...}``."""
    bits = np.asarray(data.c_state)
    state = np.ascontiguousarray(bits).view(np.float64)
    out, offset = {}, 0
    for bit_name, field in _COMPONENTS:
        size = mujoco.mj_stateSize(model, int(getattr(mujoco.mjtState, bit_name)))
        out[field or bit_name] = state[..., offset : offset + size]
        offset += size
    out["time"] = out["time"][..., 0]
    return out


class _Workspace:
    """One scratch MjData with a flat float64 view over its main buffer for one-op field gathers."""

    def __init__(self, model: mujoco.MjModel, names: list[str]):
        self.data = mujoco.MjData(model)
        views = [np.ravel(getattr(self.data, n)) for n in names]
        addresses = [v.__array_interface__["data"][0] for v in views]
        low = int(np.argmin(addresses)) if views else 0
        self.index = None
        if views:
            start = addresses[low]
            offsets = [(a - start) for a in addresses]
            end = max(o + v.nbytes for o, v in zip(offsets, views))
            if all(o % 8 == 0 for o in offsets) and end <= self.data.nbuffer and all(
                v.flags.c_contiguous for v in views
            ):
                # Every gathered field lies in MjData's one main buffer (MJDATA_POINTERS): one view
                # over the span and a precomputed index copy all of them in one operation.
                self.span = np.lib.stride_tricks.as_strided(views[low], shape=(end // 8,), strides=(8,))
                self.index = np.concatenate(
                    [np.arange(v.size) + o // 8 for o, v in zip(offsets, views)]
                ).astype(np.intp)
        self.views = views
        self.warning = self.data.warning

    def gather(self, out: np.ndarray) -> None:
        if self.index is not None:
            np.take(self.span, self.index, out=out)
        elif self.views:
            np.concatenate(self.views, out=out)


class CPhysics:
    """C MuJoCo for one env's model: fresh ``CData``, ``forward`` and ``step`` as batched callbacks.

    ``rne_post``: call ``mj_rnePostConstraint`` after the last physics step of each env step (what
    gymnasium does after ``mj_step``) and refresh ``cfrc_ext``; tasks that read it set it.
    ``extra_fields``: more public ``mjx.Data`` fields to refresh than ``REFRESHED``.
    """

    def __init__(self, mj_model: mujoco.MjModel, mjx_model: mjx.Model, *, rne_post: bool = False,
                 extra_fields: tuple = (), threads: int | None = None):
        self.model = mj_model
        self.model_noact = copy.deepcopy(mj_model)
        self.model_noact.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
        self.rne_post = bool(rne_post)
        if threads is None:
            threads = int(os.environ.get(THREADS_ENV, 0) or (os.cpu_count() or 1))
        self.threads = max(1, int(threads))
        template = mjx.make_data(mjx_model, impl="jax")
        self.nstate = mujoco.mj_stateSize(mj_model, STATE_SPEC)

        # State layout and the public fields that mirror it (reconciled element by element).
        self.state_fields: list[tuple[str, int, int]] = []  # (field, offset in the state, size)
        offset = 0
        for bit_name, field in _COMPONENTS:
            size = mujoco.mj_stateSize(mj_model, int(getattr(mujoco.mjtState, bit_name)))
            if size and field is not None and np.size(getattr(template, field)) == size:
                self.state_fields.append((field, offset, size))
            offset += size
        if offset != self.nstate:
            raise RuntimeError(f"C state components add up to {offset}, mj_stateSize says {self.nstate}")
        self.mirror = np.concatenate(
            [np.arange(o, o + n) for _, o, n in self.state_fields] or [np.zeros(0, int)]
        ).astype(np.intp)

        # The refreshed fields C computes in the JAX layout (same name, float64, same size).
        probe = mujoco.MjData(mj_model)
        impl_names = REFRESHED_IMPL + (("cfrc_ext",) if self.rne_post else ())
        self.gathered: list[tuple[str, bool, tuple[int, ...]]] = []  # (name, in _impl, JAX shape)
        for name in dict.fromkeys(REFRESHED + tuple(extra_fields)):
            self._add_gathered(probe, name, False, getattr(template, name))
        for name in impl_names:
            self._add_gathered(probe, name, True, getattr(template._impl, name))
        self.ngather = sum(int(np.prod(shape)) for _, _, shape in self.gathered)
        self._workspaces: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._pool: ThreadPoolExecutor | None = None

        # A fresh state: MjData's defaults (qpos0, zero velocities, the model's eq_active0 and
        # mocap poses), as ``mjx.make_data`` sets the public fields.
        default = np.zeros(self.nstate)
        mujoco.mj_getState(mj_model, probe, default, STATE_SPEC)
        self._template = template
        self._default_bits = _bits(default)
        self._host_call = host_call()  # probed here, outside any trace

    def _add_gathered(self, probe: mujoco.MjData, name: str, in_impl: bool, jax_value) -> None:
        c_value = getattr(probe, name, None)
        if not isinstance(c_value, np.ndarray) or c_value.dtype != np.float64:
            raise ValueError(f"env.physics.impl=c: MjData has no float64 field {name!r} to refresh")
        if c_value.size != np.size(jax_value):
            raise ValueError(
                f"env.physics.impl=c: {name!r} has {c_value.size} values in C, {np.size(jax_value)} in MJX"
            )
        if c_value.size:
            self.gathered.append((name, in_impl, tuple(np.shape(jax_value))))

    # ------------------------------------------------------------------ JAX side

    def make_data(self) -> CData:
        """A fresh ``CData``: ``mjx.make_data``'s fields and the default C state."""
        t = self._template
        fields = {f.name: getattr(t, f.name) for f in mjx.Data.fields()}
        return CData(**fields, c_state=jnp.asarray(self._default_bits))

    def forward(self, data: CData, *, noact: bool = False) -> CData:
        """``mj_forward`` at ``data``'s state (``noact``: actuation disabled, dm_control's after_reset)."""
        return self._call(("forward", bool(noact)), data)

    def step(self, data: CData, nstep: int, *, step1: bool = False) -> CData:
        """``nstep`` ``mj_step`` calls with ``data.ctrl`` held [then ``mj_rnePostConstraint`` if
        ``rne_post``] [then ``mj_step1`` if ``step1``: dm_control's legacy step]."""
        return self._call(("step", int(nstep), bool(step1)), data)

    def stale_step2(self, data: CData) -> CData:
        """dm_control cheetah's first settling step: ``mj_forward`` (actuation disabled) at
        ``qpos0``, then ``data``'s ``qpos`` written in and ``mj_step2`` on those stale accelerations."""
        return self._call(("stale_step2",), data)

    def _call(self, op: tuple, data: CData) -> CData:
        """One host callback: in, the exact state and the public state fields packed in ONE uint32
        array (each callback argument costs a device_put); out, one array per field (cheaper than
        slicing one array in XLA)."""
        if not isinstance(data, CData):
            raise TypeError(
                "env.physics.impl=c needs its own Data (env.make_data(), not mjx.make_data); "
                f"got {type(data).__name__}"
            )
        ftype = np.dtype(data.qpos.dtype)
        public = [jnp.ravel(getattr(data, f)).astype(ftype) for f, _, _ in self.state_fields]
        public = jnp.concatenate(public) if public else jnp.zeros(0, ftype)
        public = _not_differentiable(public)
        packed = jnp.concatenate([data.c_state, jax.lax.bitcast_convert_type(public, jnp.uint32).ravel()])
        outs = [jax.ShapeDtypeStruct(data.c_state.shape, jnp.uint32)]
        for field, _, _ in self.state_fields:
            outs.append(jax.ShapeDtypeStruct(getattr(data, field).shape, getattr(data, field).dtype))
        for name, in_impl, shape in self.gathered:
            outs.append(jax.ShapeDtypeStruct(shape, getattr(data._impl if in_impl else data, name).dtype))
        dtypes = [np.dtype(o.dtype) for o in outs]
        host = functools.partial(self._host, op, ftype, dtypes)
        results = self._host_call(host, outs, packed)
        updates: dict[str, Any] = {"c_state": results[0]}
        impl_updates = {}
        for (field, _, _), value in zip(self.state_fields, results[1:]):
            updates[field] = value
        for (name, in_impl, _), value in zip(self.gathered, results[1 + len(self.state_fields):]):
            (impl_updates if in_impl else updates)[name] = value
        if impl_updates:
            updates["_impl"] = data._impl.replace(**impl_updates)
        return data.replace(**updates)

    # ------------------------------------------------------------------ host side

    def _host(self, op: tuple, ftype: np.dtype, dtypes: list, packed) -> tuple:
        # jax.pure_callback hands over a jax.Array (a CPU buffer): view it as numpy (no copy) before
        # any arithmetic, which on a jax.Array would dispatch one JAX op each.
        packed = np.asarray(packed)
        batch = packed.shape[:-1]
        flat = packed.reshape(-1, packed.shape[-1])
        nbits = 2 * self.nstate
        state = flat[:, :nbits].copy().view(np.float64)  # [n, nstate], exact
        public = np.ascontiguousarray(flat[:, nbits:]).view(ftype)
        if self.mirror.size:
            exact = state[:, self.mirror]
            state[:, self.mirror] = np.where(exact.astype(ftype) == public, exact, public)
        n = state.shape[0]
        gathered = np.empty((n, self.ngather))
        bad = np.zeros(n, bool)
        chunks = min(self.threads, n // MIN_ENVS_PER_THREAD)
        if chunks > 1:
            bounds = np.linspace(0, n, chunks + 1).astype(int)
            pool = self._thread_pool()
            futures = [pool.submit(self._run, op, state, gathered, bad, lo, hi)
                       for lo, hi in zip(bounds[:-1], bounds[1:])]
            for f in futures:
                f.result()
        else:
            self._run(op, state, gathered, bad, 0, n)

        mirrored = state[:, self.mirror].astype(ftype)
        if bad.any():  # C reset these envs to qpos0: mark them as diverged (NaN), as the jax path would
            pos = 0
            for field, _, size in self.state_fields:
                if field == "qpos":
                    mirrored[bad, pos : pos + size] = np.nan
                pos += size
        out = [_bits(state).reshape(*batch, -1)]
        values = iter(dtypes[1:])
        pos = 0
        for field, _, size in self.state_fields:
            shape = np.shape(getattr(self._template, field))
            out.append(mirrored[:, pos : pos + size].astype(next(values)).reshape(batch + shape))
            pos += size
        gathered = gathered.astype(ftype)
        pos = 0
        for _, _, shape in self.gathered:
            size = int(np.prod(shape))
            value = np.ascontiguousarray(gathered[:, pos : pos + size]).astype(next(values), copy=False)
            out.append(value.reshape(batch + shape))
            pos += size
        return tuple(out)

    def _thread_pool(self) -> ThreadPoolExecutor:
        with self._lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="mjxrl-c")
            return self._pool

    def _workspace(self) -> _Workspace:
        try:
            return self._workspaces.get_nowait()
        except queue.Empty:
            return _Workspace(self.model, [name for name, _, _ in self.gathered])

    def _run(
        self, op: tuple, state: np.ndarray, gathered: np.ndarray, bad: np.ndarray, lo: int, hi: int
    ) -> None:
        """Apply ``op`` to envs ``lo:hi`` of the batch, in place (one workspace, reused env to env).

        Every input the operation reads is set from the env's own state (``mj_setState`` of
        ``mjSTATE_INTEGRATION``) and every refreshed field is recomputed by it (``cfrc_ext`` after a
        forward is zeroed, as gymnasium's reset leaves it), so the result never depends on what the
        workspace computed before; ``tests/test_cphysics.py`` checks batched against one at a time.
        """
        ws = self._workspace()
        m, d = self.model, ws.data
        kind = op[0]
        try:
            for i in range(lo, hi):
                mujoco.mj_setState(m, d, state[i], STATE_SPEC)
                if kind == "step":
                    mujoco.mj_step(m, d, op[1])
                    if self.rne_post:
                        mujoco.mj_rnePostConstraint(m, d)
                    if op[2]:
                        mujoco.mj_step1(m, d)
                elif kind == "forward":
                    mujoco.mj_forward(self.model_noact if op[1] else m, d)
                    if self.rne_post:
                        d.cfrc_ext[:] = 0.0  # gymnasium's reset (mj_resetData + mj_forward) leaves it 0
                elif kind == "stale_step2":
                    qpos = d.qpos.copy()
                    d.qpos[:] = m.qpos0
                    mujoco.mj_forward(self.model_noact, d)
                    d.qpos[:] = qpos
                    mujoco.mj_step2(m, d)
                else:  # pragma: no cover
                    raise ValueError(f"unknown C physics op {op!r}")
                if any(ws.warning[w].number for w in _BAD_STATE):
                    bad[i] = True
                    mujoco.mj_resetData(m, d)  # clears the warning counters too
                mujoco.mj_getState(m, d, state[i], STATE_SPEC)
                ws.gather(gathered[i])
        finally:
            self._workspaces.put(ws)
