"""Speed and fidelity of the physics presets (envs/base.py PHYSICS_PRESETS) on one task.

python scripts/physics_presets.py ENV [BATCH] [STEPS] -> one JSON line per preset:
- ms_per_step: the raw task step of BATCH envs (jit(scan(vmap(step)))), random actions, compile excluded;
- one_step_qvel_rel_error: from states of a faithful random-action rollout (every 10th of STEPS steps,
  BATCH envs), one env step under the preset against the faithful step with the same action:
  mean |qvel - qvel_faithful| / mean |qvel_faithful| (a local fidelity measure; trajectories of
  contact-rich tasks diverge chaotically, so their distance says little);
- rollout_qpos_max_abs_diff: max |qpos - qpos_faithful| over the whole STEPS-step rollout (same
  initial states and actions);
- nonfinite_fraction: envs whose physics became NaN/Inf within STEPS steps of random actions.
"""

import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from mjxrl.envs import PHYSICS_PRESETS

from mjxrl import envs

name = sys.argv[1]
batch = int(sys.argv[2]) if len(sys.argv) > 2 else 16
steps = int(sys.argv[3]) if len(sys.argv) > 3 else 200
faithful = envs.make(name)
low, high = -1.0, 1.0
key = jax.random.PRNGKey(0)
actions = jax.random.uniform(key, (steps, batch, faithful.action_size), minval=low, maxval=high)


def rollout(env):
    def body(s, a):
        s = jax.vmap(env.step)(s, a)
        return s, (s, jnp.all(jnp.isfinite(s.pipeline_state.qvel), axis=-1))

    def run(keys):
        return jax.lax.scan(body, jax.vmap(env.reset)(keys), actions)

    return jax.jit(run)


keys = jax.random.split(jax.random.PRNGKey(1), batch)
_, (states, _) = rollout(faithful)(keys)
ref_traj = np.asarray(states.pipeline_state.qpos)
n_picked = len(range(0, steps, 10)) * batch
picked = jax.tree.map(lambda x: x[::10].reshape((n_picked, *x.shape[2:])), states)
acts = actions[::10].reshape((-1, faithful.action_size))
ref = jax.jit(jax.vmap(faithful.step))(picked, acts).pipeline_state.qvel
for preset, physics in PHYSICS_PRESETS.items():
    env = envs.make(name, physics=physics)
    run = rollout(env)
    t0 = time.perf_counter()
    jax.block_until_ready(run(keys))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    _, (traj, finite) = jax.block_until_ready(run(keys))
    dt = time.perf_counter() - t0
    # The same states under this preset's model: the pipeline state is model-independent data.
    qvel = jax.jit(jax.vmap(env.step))(picked, acts).pipeline_state.qvel
    ok = np.all(np.isfinite(np.asarray(qvel)), axis=-1)
    err = float(np.mean(np.abs(np.asarray(qvel - ref))[ok]) / np.mean(np.abs(np.asarray(ref))[ok]))
    rec = {"env": name, "preset": preset, "physics": physics, "batch": batch, "steps": steps}
    rec.update(ms_per_step=1e3 * dt / steps, compile_s=compile_s, one_step_qvel_rel_error=err)
    # The whole random-action rollout (same keys and actions) against the faithful one.
    rec["rollout_qpos_max_abs_diff"] = float(np.max(np.abs(np.asarray(traj.pipeline_state.qpos) - ref_traj)))
    rec["nonfinite_fraction"] = float(1.0 - np.mean(np.all(np.asarray(finite), axis=0)))
    rec["device"] = jax.devices()[0].device_kind
    print(json.dumps(rec), flush=True)
