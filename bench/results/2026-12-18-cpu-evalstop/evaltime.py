"""One evaluation of an untrained SAC policy (its episodes end early), as measured on 2026-12-18.

python evaltime.py hopper          # first call (compile + run) and three calls after it
python evaltime.py hopper compile  # trace+lower and XLA compile of the evaluation program
"""

import json
import sys
import time

import jax
import jax.numpy as jnp

from mjxrl import config, train

env = sys.argv[1]
cfg = config.resolve(env, "sac", sets=["train.eval_episodes=10", "train.qbias_episodes=3"])
c = train.build(cfg)
obs = jax.vmap(c.env.reset)(jax.random.split(jax.random.PRNGKey(0), 1)).obs[0]
learner = c.algo.init(jax.random.PRNGKey(0), obs, jnp.zeros(c.space.low.shape))
evaluate = jax.jit(train.make_evaluate(c))
if sys.argv[2:] == ["compile"]:
    t0 = time.perf_counter()
    lowered = evaluate.lower(learner, jax.random.PRNGKey(1))
    t1 = time.perf_counter()
    lowered.compile()
    print(json.dumps({"trace_lower_s": round(t1 - t0, 2), "compile_s": round(time.perf_counter() - t1, 2)}))
    sys.exit()
t0 = time.perf_counter()
jax.block_until_ready(evaluate(learner, jax.random.PRNGKey(1)))
first = time.perf_counter() - t0
times = []
for i in range(3):
    t0 = time.perf_counter()
    out = jax.block_until_ready(evaluate(learner, jax.random.PRNGKey(2 + i)))
    times.append(round(time.perf_counter() - t0, 3))
record = {"env": env, "first_call_s": round(first, 2), "eval_s": times, "lengths": out["lengths"].tolist()}
record.update(returns_mean=float(out["returns"].mean()), q_bias_mean=float(out["q_bias_mean"]))
print(json.dumps(record))
