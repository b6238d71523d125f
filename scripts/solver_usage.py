"""How many constraint-solver and line-search iterations MJX really uses, and what capping them costs.

python scripts/solver_usage.py counts ENV [STEPS] [--run RUN_DIR]
    Faithful physics, 16 envs, uniform random actions (or, with ``--run``, the deterministic
    policy of seed 0 of that ``mjxrl train`` run's newest checkpoint, whose env must be ENV): the
    distribution of Newton iterations per
    solve and of line-search iterations per line search (one JSON line). It counts by re-executing
    MJX's ``solve`` and ``_linesearch`` with a ``jax.debug.callback`` added after their loops (the
    source is patched in memory; the assertions below fail loudly if MJX's code has changed), so run
    it in its own process and read no timing from it.
python scripts/solver_usage.py fidelity ENV [STEPS] [LS ...] [--run RUN_DIR]
    ``mjxrl.bench.physics_presets`` with the "fast" preset's 25 iterations and each line-search cap
    LS (default 12 8 6 4): one-step |qvel| error against faithful, and CPU ms per step (one JSON line
    per setting). ``--run`` drives the envs with that run's trained policy, as for ``counts``.
python scripts/solver_usage.py ab ENV [STEPS] [LS ...]
    Paired timing of the raw step, 16 envs, 25 iterations and each line-search cap LS (default 12 6
    4): every setting compiled once, then five timed runs of STEPS (default 200) steps alternating
    between the settings (one JSON line of ms per batched step). Run it with nothing else running.
"""

import collections
import inspect
import json
import sys

import jax
import numpy as np

from mjxrl import config


def _summary(counts: collections.Counter) -> dict:
    total = sum(counts.values())
    if not total:  # an env with no constraints (e.g. point) never runs the solver
        return {"n": 0, "mean": None, "p99": None, "max": None, "hist": {}}
    acc, p99 = 0, None
    for k in sorted(counts):
        acc += counts[k]
        if p99 is None and acc >= 0.99 * total:
            p99 = k
    return {
        "n": total,
        "mean": round(sum(k * v for k, v in counts.items()) / total, 2),
        "p99": p99,
        "max": max(counts),
        "hist": {int(k): v for k, v in sorted(counts.items())},
    }


def trained_policy(run_dir: str, env_name: str):
    """``obs [n, O] -> actions [n, A]``: the deterministic actor of seed 0 of ``run_dir``'s newest
    checkpoint."""
    from mjxrl.render import load_source
    from mjxrl.trainer import build

    cfg, learner = load_source(run_dir)
    if learner is None:
        sys.exit(f"{run_dir} has no checkpoint of trained parameters")
    if cfg.env.name != env_name:
        sys.exit(f"{run_dir} trained on {cfg.env.name!r}, not {env_name!r}")
    act = build(cfg).algo.act
    return lambda obs: act(learner, obs)


def _rollout(env, n: int, steps: int, policy=None):
    """``(jit(keys -> final state), keys)``: ``steps`` steps of ``n`` envs from their resets, with
    uniform random actions (the same for every physics setting) or ``policy``'s."""
    shape = (steps, n, env.action_size)
    actions = jax.random.uniform(jax.random.PRNGKey(0), shape, minval=env.action_low, maxval=env.action_high)

    def rollout(keys):
        def step(s, a):
            return jax.vmap(env.step)(s, a if policy is None else policy(s.obs)), None

        return jax.lax.scan(step, jax.vmap(env.reset)(keys), actions)[0]

    return jax.jit(rollout), jax.random.split(jax.random.PRNGKey(1), n)


def counts(env_name: str, steps: int, policy=None) -> dict:
    from mujoco.mjx._src import solver

    niter, ls = collections.Counter(), collections.Counter()
    solver._count_niter = lambda x: niter.update(np.asarray(x).ravel().tolist())
    solver._count_ls = lambda x: ls.update(np.asarray(x).ravel().tolist())
    src = inspect.getsource(solver._linesearch)
    loop = "  ls_ctx = _while_loop_scan(cond, body, ls_ctx, m.opt.ls_iterations)\n"
    assert loop in src, "mjx's _linesearch changed: update this script"
    src = src.replace(loop, loop + "  jax.debug.callback(_count_ls, ls_ctx.ls_iter)\n")
    exec(compile(src, "_linesearch", "exec"), solver.__dict__)
    src = inspect.getsource(solver.solve)
    end = "  d = d.tree_replace({"
    assert end in src, "mjx's solve changed: update this script"
    src = src.replace(end, "  jax.debug.callback(_count_niter, ctx.solver_niter)\n" + end, 1)
    exec(compile(src, "solve", "exec"), solver.__dict__)

    from mjxrl.envs import make

    env, n = make(env_name), 16
    run, keys = _rollout(env, n, steps, policy)
    jax.block_until_ready(run(keys))
    opt = env.mj_model.opt
    return {
        "env": env_name,
        "envs": n,
        "steps": steps,
        "actions": "random" if policy is None else "trained",
        "iterations_cap": int(opt.iterations),
        "ls_iterations_cap": int(opt.ls_iterations),
        "solver_iterations": _summary(niter),
        "line_search_iterations": _summary(ls),
    }


def fidelity(env_name: str, steps: int, caps: list[int], policy=None) -> list[dict]:
    from mjxrl.bench import physics_presets

    cfg = config.resolve(env_name, "sac", sets=["train.num_seeds=16"])
    variants = {f"ls{c}": {"iterations": 25, "ls_iterations": c} for c in caps}
    records = physics_presets(cfg, steps, variants, policy=policy)
    return [{**r, "actions": "random" if policy is None else "trained"} for r in records]


def ab(env_name: str, steps: int, caps: list[int], rounds: int = 5) -> dict:
    import time

    from mjxrl.envs import make

    n, runs = 16, {}
    for cap in caps:
        f, keys = _rollout(make(env_name, physics={"iterations": 25, "ls_iterations": cap}), n, steps)
        jax.block_until_ready(f(keys))
        runs[cap] = (f, keys)
    times = {cap: [] for cap in caps}
    for r in range(rounds):
        for cap in caps if r % 2 == 0 else caps[::-1]:
            f, keys = runs[cap]
            t0 = time.perf_counter()
            jax.block_until_ready(f(keys))
            times[cap].append(round(1e3 * (time.perf_counter() - t0) / steps, 2))
    return {"env": env_name, "envs": n, "steps": steps, "ms_per_step": times}


if __name__ == "__main__":
    args = sys.argv[1:]
    run_dir = None
    if "--run" in args:
        i = args.index("--run")
        run_dir, args = args[i + 1], args[:i] + args[i + 2 :]
    mode, env_name = args[0], args[1]
    steps = int(args[2]) if len(args) > 2 else 100
    policy = trained_policy(run_dir, env_name) if run_dir else None
    if mode == "counts":
        print(json.dumps(counts(env_name, steps, policy)))
    elif mode == "fidelity":
        for rec in fidelity(env_name, steps, [int(c) for c in args[3:]] or [12, 8, 6, 4], policy):
            print(json.dumps(rec))
    elif mode == "ab":
        steps = int(args[2]) if len(args) > 2 else 200
        print(json.dumps(ab(env_name, steps, [int(c) for c in args[3:]] or [12, 6, 4])))
    else:
        sys.exit(f"mode {mode!r}: valid are counts, fidelity, ab")
