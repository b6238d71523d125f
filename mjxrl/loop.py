"""The one host loop: run a ``Program``'s chunks, evaluate on a schedule, checkpoint, stop when asked.

``trainer.run`` (every online run and each program of a sweep) and ``offline.loop.run_offline`` call
``run``; what differs between them is the data source inside the compiled chunk (env + replay buffer,
or a fixed dataset passed as the chunk's ``data``) and the callbacks they pass: their writers and
progress lines (``on_chunk``, ``on_eval``), checkpoints (``on_checkpoint``), the unsafe-state checks
(``check_chunk``: a non-finite learner, an overflowed observation ring or physics buffer;
``check_eval``) and a signal handler's ``should_stop``.

Per chunk, in this order: run it (timed) -> ``check_chunk`` (an error: ``on_chunk`` logs the chunk,
then the error is raised before that state could be saved) -> evaluate if the ``Schedule`` says so
(``check_eval``, then ``on_eval``) -> ``on_chunk`` -> ``on_checkpoint`` every
``checkpoint_interval`` units, at the end, and when ``should_stop()`` says True (which then ends the
run).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from .distributed import to_host
from .program import Program


class UnsafeStateError(RuntimeError):
    """A chunk left a state that must not be continued; the run stopped before saving that state."""


class Schedule(NamedTuple):
    """How a run advances, in chunks: when it evaluates and when it checkpoints.

    A chunk advances every entry by ``units_per_chunk`` units (env steps per seed online, updates
    offline); rates and the checkpoint interval count these units.
    """

    num_chunks: int
    units_per_chunk: int
    eval_every: int = 1  # chunks between evaluations; the last chunk is always evaluated
    eval_from: int = 0  # units before which only the last chunk is evaluated (offline: BAIL's envelope)
    checkpoint_interval: int = 0  # units between checkpoints (0: at the end and on a stop only)

    def units(self, chunks_done: int) -> int:
        return chunks_done * self.units_per_chunk

    def eval_index(self, chunks_done: int) -> int | None:
        """The evaluation after ``chunks_done`` chunks: its index k (the k-th of the interval; the end's
        is one past the last whole interval), or None for no evaluation there."""
        last = chunks_done == self.num_chunks
        if not last and (chunks_done % self.eval_every or self.units(chunks_done) < self.eval_from):
            return None
        return -(-chunks_done // self.eval_every)

    def checkpoint_due(self, chunks_done: int) -> bool:
        """Whether the chunk that ended at ``chunks_done`` crossed a multiple of ``checkpoint_interval``."""
        every, units = self.checkpoint_interval, self.units(chunks_done)
        return every > 0 and units // every > (units - self.units_per_chunk) // every


def run(
    program: Program,
    schedule: Schedule,
    state: Any,
    *,
    first: int = 0,
    data: tuple = (),
    on_chunk: Callable[[int, dict[str, np.ndarray], float], None] | None = None,
    on_eval: Callable[[int, dict[str, np.ndarray]], None] | None = None,
    on_checkpoint: Callable[[Any, int], None] | None = None,
    check_chunk: Callable[[int, dict[str, np.ndarray]], Exception | None] | None = None,
    check_eval: Callable[[int, dict[str, np.ndarray]], Exception | None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    background: bool = False,
    on_state: Callable[[int, Any], None] | None = None,
) -> tuple[Any, list[tuple[int, dict[str, np.ndarray]]]]:
    """Run chunks ``first .. schedule.num_chunks - 1`` of ``program`` from ``state``; returns (final
    state, [(chunks_done, evaluation result)]).

    Every callback gets ``chunks_done`` (the chunks done after the one just run) first; results and
    rows are host numpy with a leading entry axis. ``on_chunk(chunks_done, row, rate)``: ``rate`` is
    units per second over all entries. ``check_chunk``/``check_eval`` return the error to stop the run
    with (or None; ``check_eval`` may remove keys from the result, e.g. overflow flags).
    ``on_checkpoint(state, chunks_done)``. ``should_stop()`` is asked after every chunk.
    ``background``: compile the evaluation program in a thread while the chunks run (``program``'s
    ``compile_evaluate_in_background``). ``data``: the unbatched arguments of the chunk.
    ``on_state(chunks_done, state)``: after ``on_chunk``, with the state the next chunk will consume
    (and donate): read it there, do not keep it (training videos).
    """
    evals: list[tuple[int, dict[str, np.ndarray]]] = []
    if background and schedule.num_chunks > first:  # (the run ends with an evaluation)
        # Trace and lower the chunk first (cached for its first call), so that the background
        # job's Python tracing overlaps the chunk's XLA compile rather than its tracing. (A chunk
        # wrapped in Python, e.g. dataset generation's oracle, has no ``lower``: it compiles as called.)
        if hasattr(program.chunk, "lower"):
            program.chunk.lower(state, np.int32(first), *data)
        program.compile_evaluate_in_background(state.learner)
    for i in range(first, schedule.num_chunks):
        start_time = time.perf_counter()
        state, row = program.chunk(state, np.int32(i), *data)
        row = to_host(row)
        elapsed = time.perf_counter() - start_time
        done = i + 1
        rate = schedule.units_per_chunk * program.num_entries / max(elapsed, 1e-9)
        error = check_chunk(done, row) if check_chunk else None
        if error is not None:  # log the chunk that went wrong, then stop before its state is saved
            if on_chunk:
                on_chunk(done, row, rate)
            raise error
        index = schedule.eval_index(done)
        if index is not None:
            result = to_host(program.evaluate(state.learner, program.eval_keys(index)))
            error = check_eval(done, result) if check_eval else None
            if error is not None:
                raise error
            evals.append((done, result))
            if on_eval:
                on_eval(done, result)
        if on_chunk:
            on_chunk(done, row, rate)
        if on_state:
            on_state(done, state)
        stop = should_stop is not None and should_stop()
        if on_checkpoint and (schedule.checkpoint_due(done) or done == schedule.num_chunks or stop):
            on_checkpoint(state, done)
        if stop:
            break
    return state, evals
