"""Post-compile wall time of one evaluation (hopper SAC, untrained policy: episodes end early)."""
import json, sys, time
import jax, jax.numpy as jnp
from mjxrl import config, train
env = sys.argv[1]
cfg = config.resolve(env, "sac", sets=["train.eval_episodes=10", "train.qbias_episodes=3"])
c = train.build(cfg)
obs = jax.vmap(c.env.reset)(jax.random.split(jax.random.PRNGKey(0), 1)).obs[0]
learner = c.algo.init(jax.random.PRNGKey(0), obs, jnp.zeros(c.space.low.shape))
ev = jax.jit(train.make_evaluate(c))
t0 = time.perf_counter(); out = jax.block_until_ready(ev(learner, jax.random.PRNGKey(1))); comp = time.perf_counter() - t0
times = []
for i in range(3):
    t0 = time.perf_counter(); out = jax.block_until_ready(ev(learner, jax.random.PRNGKey(2 + i))); times.append(time.perf_counter() - t0)
print(json.dumps({"env": env, "first_call_s": round(comp, 2), "eval_s": [round(t, 3) for t in times],
                  "lengths": out["lengths"].tolist(), "returns_mean": float(out["returns"].mean()),
                  "q_bias_mean": float(out["q_bias_mean"])}))
