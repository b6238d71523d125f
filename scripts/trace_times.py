"""Python tracing time of a run's three programs (``jax.eval_shape``: nothing is compiled).

python scripts/trace_times.py ENV ALGO SEEDS -> one line: trace seconds of init, chunk, evaluation
(fast physics, capacity 1e5, the config's other defaults).
"""

import sys
import time

import jax
import jax.numpy as jnp

from mjxrl import config
from mjxrl import trainer as train

env_name, algo, seeds = sys.argv[1], sys.argv[2], int(sys.argv[3])
sets = [f"train.num_seeds={seeds}", "env.physics_preset=fast", "buffer.capacity=100000"]
prog = train.compile_program(config.resolve(env_name, algo, sets=sets))
keys = prog.keys()
t0 = time.perf_counter()
state = jax.eval_shape(prog.init, keys)
t_init, t0 = time.perf_counter() - t0, time.perf_counter()
jax.eval_shape(prog.chunk, state, jnp.asarray(0, jnp.int32))
t_chunk, t0 = time.perf_counter() - t0, time.perf_counter()
jax.eval_shape(prog.evaluate, state.learner, keys)
t_eval = time.perf_counter() - t0
times = f"trace init {t_init:.1f} s, chunk {t_chunk:.1f} s, evaluate {t_eval:.1f} s"
print(f"{env_name} {algo} seeds={seeds}: {times}")
