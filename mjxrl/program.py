"""The one program builder: ``jit(vmap(...))`` of a run's per-entry init, chunk and evaluation.

Online training and sweeps (``trainer.compile_program``) and offline learning
(``offline.loop.compile_program``) each describe ONE entry of the vmapped axis (a seed, or a sweep point
x seed) by three pure functions, and ``build_program`` turns them into the compiled ``Program`` the host
loop (``mjxrl.loop``) drives:

```
init     = jit(vmap(init))                                 # (keys [E, 2], entry_args, *data) -> state
chunk    = jit(vmap(chunk, in_axes=(0, None, *data None)), donate_argnums=0)
evaluate = jit(vmap(evaluate))                             # (learner, keys [E, 2], entry_args) -> result
```

``entry_args`` are per-entry values with a leading entry axis (a sweep's vmapped hyper-parameters;
None for a plain run); ``data`` are arrays every entry reads, passed unbatched to init and chunk (the
offline dataset; none online). With a ``mesh`` (axis ``seeds``), every state leaf's entry axis is
sharded over its devices and ``data`` replicated; entries never communicate.

The one seed scheme of every run lives here too: entry e's root key is ``PRNGKey(seeds[e])`` and its
k-th evaluation's key ``fold_in(fold_in(PRNGKey(seeds[e]), 0x5EED), k)``: evaluation keys are separate
from training keys, so changing the evaluation frequency never changes training.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .distributed import put


def set_matmul_precision(precision: str) -> None:
    """Set jax's process-wide default matmul precision (``train.matmul_precision``); "default" leaves
    jax's own. The one place it is set: ``jax.config.update``, not a thread-local context, so that the
    background compile threads (``BackgroundCompile``) see it too."""
    if precision != "default":
        jax.config.update("jax_default_matmul_precision", precision)


def seed_keys(seeds: Sequence[int] | np.ndarray) -> jax.Array:
    """Root PRNG key of every entry: ``PRNGKey(seeds[e])`` ([E] ints -> [E, 2])."""
    return jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds))


def eval_key(seed: int, eval_index: int) -> jax.Array:
    """Key of the ``eval_index``-th evaluation of the entry with seed ``seed``: separate from the
    training keys (which all derive from ``PRNGKey(seed)`` by splits), so evaluating never changes
    training."""
    root = jax.random.PRNGKey(seed)
    return jax.random.fold_in(jax.random.fold_in(root, 0x5EED), eval_index)


def background_compile(setting: str = "auto") -> bool:
    """Whether ``train.background_compile`` = ``setting`` compiles in the background here ("auto": off
    the CPU backend, where the compile would compete with the chunks for the same cores)."""
    return setting == "on" or (setting == "auto" and jax.default_backend() != "cpu")


class BackgroundCompile(threading.Thread):
    """``jitted.lower(*args).compile()`` in a daemon thread; calling this object runs the result.

    ``args`` may be arrays (only their shapes, dtypes and shardings are used, so they may be donated
    afterwards), ``jax.ShapeDtypeStruct``s or None. XLA compiles without holding Python's GIL, so the
    compile overlaps the caller's own compiles and the device work it queues meanwhile. A call waits
    for the thread and runs the compiled program; if the compile failed, or produced a program for
    other argument types, it calls ``jitted`` instead (which compiles as usual and raises what that
    raises). The thread sees jax's global config (``jax.config.update``), not a caller's
    thread-local context managers.
    """

    def __init__(self, jitted: Callable, *args: Any):
        super().__init__(daemon=True, name="mjxrl-compile")
        self.jitted, self.compiled = jitted, None
        self._specs = jax.tree.map(_spec, args)
        self.start()

    def run(self) -> None:
        try:
            self.compiled = self.jitted.lower(*self._specs).compile()
        except Exception:  # the foreground call compiles again and reports it, with its traceback
            self.compiled = None

    def __call__(self, *args: Any) -> Any:
        self.join()
        if self.compiled is not None:
            try:
                return self.compiled(*args)
            except TypeError:  # compiled for other types (e.g. a thread-local jax config differed)
                self.compiled = None
        return self.jitted(*args)


def _spec(x: Any) -> Any:
    if isinstance(x, jax.Array):
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding, weak_type=x.aval.weak_type)
    return jax.ShapeDtypeStruct(x.shape, x.dtype) if isinstance(x, np.ndarray) else x


@dataclasses.dataclass
class Program:
    """The compiled pieces of a run (built once by ``build_program``; compiled lazily on first call).

    ``init(keys, *data)``, ``chunk(state, chunk_index, *data)`` (the jitted function itself: it has
    ``.lower`` / ``.trace``), ``evaluate(learner, keys)``; ``place(state)``; ``keys()`` and
    ``eval_keys(index)`` of the entries' seeds; ``compile_evaluate_in_background(learner)`` (the host
    loop calls it; docs/design.md). ``trainer.Program`` and ``offline.loop.OfflineProgram`` add what
    their side describes the run with.
    """

    init_jit: Callable  # jit(vmap(per-entry init)) of (keys, entry_args, *data)
    chunk: Callable  # jit(vmap(per-entry chunk)) of (state, chunk_index, *data), donating the state
    evaluate_jit: Callable  # jit(vmap(per-entry evaluation)) of (learner, keys, entry_args)
    seeds: np.ndarray  # [E] each entry's seed: its root key is PRNGKey(seeds[e])
    entry_args: Any = None  # per-entry arguments of init and evaluate ([E, ...] leaves, placed)
    sharding: jax.sharding.NamedSharding | None = None  # of every state leaf; None = one device
    _evaluate_job: Any = dataclasses.field(default=None, repr=False)

    @property
    def num_entries(self) -> int:
        return len(self.seeds)

    def place(self, state: Any) -> Any:
        """``state`` (e.g. restored from a checkpoint), or entry keys, laid out as the programs expect."""
        return state if self.sharding is None else put(state, self.sharding)

    def keys(self) -> np.ndarray:
        """Root PRNG key of every entry, ``PRNGKey(seeds[e])`` (host array, so that every process of a
        multi-host run passes the same global value)."""
        return np.asarray(seed_keys(self.seeds))

    def eval_keys(self, eval_index: int) -> np.ndarray:
        """Every entry's key of its ``eval_index``-th evaluation (``eval_key``), [E, 2]."""
        return np.stack([eval_key(int(s), eval_index) for s in self.seeds])

    def init(self, keys: Any, *data: Any) -> Any:
        """Fresh state of every entry from its root key (``keys`` [E, 2])."""
        return self.init_jit(self.place(keys), self.entry_args, *data)

    def evaluate(self, learner: Any, keys: Any) -> dict[str, jax.Array]:
        """Evaluate every entry's policy; keys [E, 2]."""
        evaluate = self._evaluate_job or self.evaluate_jit
        return evaluate(learner, self.place(keys), self.entry_args)

    def compile_evaluate_in_background(self, learner: Any) -> None:
        """Start compiling the evaluation program for ``learner``'s shapes (``BackgroundCompile``);
        ``evaluate`` then waits for it and runs it."""
        if self._evaluate_job is None:
            keys = jax.ShapeDtypeStruct((self.num_entries, 2), jnp.uint32, sharding=self.sharding)
            self._evaluate_job = BackgroundCompile(self.evaluate_jit, learner, keys, self.entry_args)


def build_program(
    init: Callable,
    chunk: Callable,
    evaluate: Callable,
    seeds: Sequence[int] | np.ndarray,
    mesh: jax.sharding.Mesh | None = None,
    *,
    entry_args: Any = None,
    num_data: int = 0,
    compiler_options: dict[str, Any] | None = None,
    cls: type[Program] = Program,
    **fields: Any,
) -> Program:
    """jit(vmap) the per-entry ``init(key, entry_args, *data) -> state``, ``chunk(state, chunk_index,
    *data) -> (state, row)`` and ``evaluate(learner, key, entry_args) -> result`` of ``len(seeds)``
    entries.

    ``chunk_index`` stays unbatched under vmap (counters derived from it keep branches real branches,
    docs/design.md), and the chunk donates its state (the replay buffer is updated in place).
    ``entry_args``: host or device values with a leading entry axis (placed with the entries'
    sharding), or None. ``num_data``: how many unbatched ``data`` arguments init and chunk take (after
    their own). ``mesh``: a 1-D mesh (axis ``seeds``) to shard the entries over, or None for one
    device. ``compiler_options`` go to every ``jax.jit``. Returns ``cls(..., **fields)`` (a
    ``Program`` subclass adds its own fields).
    """
    jit = functools.partial(jax.jit, compiler_options=compiler_options)
    seeds = np.asarray(seeds)
    init_v = jax.vmap(init, in_axes=(0, 0, *[None] * num_data))
    chunk_v = jax.vmap(chunk, in_axes=(0, None, *[None] * num_data))
    evaluate_v = jax.vmap(evaluate)
    if mesh is None:
        shard = None
        if entry_args is not None:
            entry_args = jax.tree.map(jnp.asarray, entry_args)
        init_j, evaluate_j = jit(init_v), jit(evaluate_v)
        chunk_j = jit(chunk_v, donate_argnums=0)
    else:
        shard = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("seeds"))
        replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
        if entry_args is not None:
            entry_args = put(entry_args, shard)
        data = (replicated,) * num_data
        init_j = jit(init_v, in_shardings=(shard, shard, *data) if num_data else shard, out_shardings=shard)
        evaluate_j = jit(evaluate_v, in_shardings=shard, out_shardings=shard)
        chunk_j = jit(chunk_v, in_shardings=(shard, replicated, *data), out_shardings=shard, donate_argnums=0)
    return cls(init_j, chunk_j, evaluate_j, seeds, entry_args, shard, **fields)
