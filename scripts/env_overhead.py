"""Raw task step vs TrainingEnv step (time limit + auto-reset + NaN guard), random actions.

python scripts/env_overhead.py ENV BATCH PRESET STEPS -> one JSON line per variant.
"""

import json
import sys
import time

import jax

from mjxrl import config
from mjxrl import trainer as train

env_name, batch, preset, steps = sys.argv[1], int(sys.argv[2]), sys.argv[3], int(sys.argv[4])
cfg = config.resolve(env_name, "sac", sets=[f"env.physics_preset={preset}"])
c = train.build(cfg)
for name, env in (("raw", c.env), ("training_env", c.train_env)):

    def rollout(state, key, env=env):
        def body(s, k):
            return jax.vmap(env.step)(s, c.space.uniform(k, (batch,))), None

        return jax.lax.scan(body, state, jax.random.split(key, steps))[0]

    run = jax.jit(rollout)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), batch))
    t0 = time.perf_counter()
    state = jax.block_until_ready(run(state, jax.random.PRNGKey(1)))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(run(state, jax.random.PRNGKey(2)))
    dt = time.perf_counter() - t0
    rec = {"env": env_name, "variant": name, "batch": batch, "preset": preset, "steps": steps}
    rec.update(env_steps_per_s=batch * steps / dt, ms_per_step=1e3 * dt / steps, compile_s=compile_s)
    rec["device"] = jax.devices()[0].device_kind
    print(json.dumps(rec), flush=True)
