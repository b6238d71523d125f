import json, sys, time
import jax, jax.numpy as jnp
from mjxrl import config, train
cfg = config.resolve(sys.argv[1], "sac", sets=["train.eval_episodes=10", "train.qbias_episodes=3"])
c = train.build(cfg)
obs = jax.vmap(c.env.reset)(jax.random.split(jax.random.PRNGKey(0), 1)).obs[0]
learner = c.algo.init(jax.random.PRNGKey(0), obs, jnp.zeros(c.space.low.shape))
t0 = time.perf_counter(); low = jax.jit(train.make_evaluate(c)).lower(learner, jax.random.PRNGKey(1)); t1 = time.perf_counter()
low.compile(); t2 = time.perf_counter()
print(json.dumps({"trace_lower_s": round(t1 - t0, 2), "compile_s": round(t2 - t1, 2)}))
