"""One-step parity of a gym-style task with gymnasium's C MuJoCo env over many states (issue 31).

``python scripts/contact_parity.py ENV [--envs 16] [--steps 200] [--seed 0] [--mjx-contacts] [--cone C]``

Our env (float32, ``--envs`` envs batched under vmap, reset keys ``split(PRNGKey(seed), envs)``,
terminated envs reset) runs ``--steps`` env steps of uniform random actions (numpy seed ``seed``).
Every transition is then replayed in gymnasium's float64 C env re-synced to the MJX state before it
(``tests/test_envs.py::sync_c_to_mjx``) and compared: observation error in units of the parity test's
tolerance (``F32_TOL``: max over elements of ``|mjx - c| / (atol + rtol |c|)``, > 1 fails), reward
error, max |qvel| error, ``terminated`` agreement. "steep": transitions whose start pose has a
capsule-plane contact steeper than 60 degrees (the capsule axis' projection on the plane shorter
than 0.5, where MJX's own collider replaces the tangent; envs/contacts.py). ``--mjx-contacts`` runs
MJX's own collider (``env.physics.faithful_contacts=false``). Prints percentiles and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
from test_envs import F32_TOL, c_env, sync_c_to_mjx  # noqa: E402

from mjxrl import envs  # noqa: E402

PCTS = (50, 90, 99, 100)


def steep_capsule_contact(m: mujoco.MjModel, d: mujoco.MjData, qpos: np.ndarray) -> bool:
    """Whether the pose ``qpos`` has a capsule-plane contact with the capsule axis' projection < 0.5."""
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    mujoco.mj_collision(m, d)
    for c in d.contact[: d.ncon]:
        types = {int(m.geom_type[g]) for g in c.geom}
        if types != {mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_CAPSULE}:
            continue
        g1, g2 = c.geom
        plane, cap = (g1, g2) if m.geom_type[g1] == mujoco.mjtGeom.mjGEOM_PLANE else (g2, g1)
        n, axis = d.geom_xmat[plane].reshape(3, 3)[:, 2], d.geom_xmat[cap].reshape(3, 3)[:, 2]
        if np.linalg.norm(axis - n * n.dot(axis)) < 0.5:
            return True
    return False


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("env")
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mjx-contacts", action="store_true", help="MJX's own plane-capsule collider")
    p.add_argument("--cone", default="model")
    args = p.parse_args()
    physics = {"faithful_contacts": not args.mjx_contacts, "cone": args.cone}
    env = envs.make(args.env, physics=physics)
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    rng = np.random.default_rng(args.seed)
    key = jax.random.PRNGKey(args.seed)
    key, sub = jax.random.split(key)
    state = reset(jax.random.split(sub, args.envs))
    fields = ("qpos", "qvel", "qacc_warmstart", "ctrl", "xpos", "xipos", "time")
    records = []
    t0 = time.time()
    for _ in range(args.steps):
        pre = {f: np.asarray(getattr(state.pipeline_state, f), np.float64) for f in fields}
        action = rng.uniform(env.action_low, env.action_high, (args.envs, env.action_size)).astype(np.float32)
        nxt = step(state, jnp.asarray(action))
        post = dict(obs=np.asarray(nxt.obs, np.float64), reward=np.asarray(nxt.reward, np.float64),
                    done=np.asarray(nxt.done), qvel=np.asarray(nxt.pipeline_state.qvel, np.float64))
        records.append((pre, action, post))
        if post["done"].any():
            key, sub = jax.random.split(key)
            done = jnp.asarray(post["done"] > 0)
            fresh = reset(jax.random.split(sub, args.envs))
            pick = lambda a, b, c=done: jnp.where(c.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
            nxt = jax.tree.map(pick, fresh, nxt)
        state = nxt
    mjx_s = time.time() - t0

    c = c_env(args.env, env.physics)
    c.reset(seed=args.seed)
    probe = mujoco.MjData(c.model)
    tol = F32_TOL[args.env]
    excess, reward_err, qvel_err, steep, mismatch = [], [], [], [], 0
    for pre, action, post in records:
        for e in range(args.envs):
            data = type("D", (), {f: pre[f][e] for f in fields})()
            steep.append(steep_capsule_contact(c.model, probe, pre["qpos"][e]))
            sync_c_to_mjx(c, data)
            obs_c, reward_c, term_c, _, _ = c.step(action[e])
            err = np.abs(post["obs"][e] - obs_c)
            excess.append(float((err / (tol["atol"] + tol["rtol"] * np.abs(obs_c))).max()))
            reward_err.append(abs(post["reward"][e] - reward_c))
            qvel_err.append(float(np.abs(post["qvel"][e] - c.data.qvel).max()))
            mismatch += bool(term_c) != bool(post["done"][e])
    excess, reward_err, qvel_err, steep = map(np.asarray, (excess, reward_err, qvel_err, steep))
    fail = (excess > 1) | (reward_err > tol["reward_atol"])
    result = dict(
        env=args.env, physics=physics, transitions=int(excess.size), envs=args.envs, steps=args.steps,
        seed=args.seed, steep=int(steep.sum()), outside_tol=int(fail.sum()),
        outside_tol_steep=int(fail[steep].sum()), terminated_mismatch=mismatch,
        obs_excess={p: float(np.percentile(excess, p)) for p in PCTS},
        reward_err={p: float(np.percentile(reward_err, p)) for p in PCTS},
        qvel_err={p: float(np.percentile(qvel_err, p)) for p in PCTS},
        qvel_err_steep={p: float(np.percentile(qvel_err[steep], p)) for p in PCTS} if steep.any() else None,
        mjx_seconds=round(mjx_s, 1),
    )
    for name in ("obs_excess", "reward_err", "qvel_err", "qvel_err_steep"):
        if result[name]:
            print(f"{name:15s}", "  ".join(f"p{p}={v:.2e}" for p, v in result[name].items()))
    print(f"{args.env} {physics}: {result['outside_tol']}/{result['transitions']} transitions outside the "
          f"parity tolerance ({result['outside_tol_steep']} of the {result['steep']} steep), "
          f"terminated mismatches {mismatch}")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
