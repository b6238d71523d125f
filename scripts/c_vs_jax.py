"""Paired speed of ``env.physics.impl=c`` against ``jax`` on the CPU, in one process.

python scripts/c_vs_jax.py [ENV] [ROUNDS]
    SAC in thesis mode (2 seeds x 1 env, UTD 1, no warm-up), the same config on both impls. Both
    programs are compiled first (their compile seconds are printed), then ROUNDS (default 6) rounds
    each time a raw rollout (the training wrapper, random actions, 200 steps) and one training chunk
    (500 env steps per seed) of c, then of jax, so the two share the machine's state round by round.
    Prints each round's rates and the medians and paired c/jax ratios (env-steps/s, both seeds
    together). docs/envs.md ("C MuJoCo") has the figures.
"""

import json
import sys
import time

import jax
import numpy as np

from mjxrl import config
from mjxrl import trainer as train

LOG = 500
SEEDS = 2
RAW_STEPS = 200


def build(env_name: str, impl: str) -> dict:
    sets = [
        f"env.physics.impl={impl}",
        f"train.num_seeds={SEEDS}",
        "algo.warmup_steps=0",
        "algo.update_after=2",
        f"train.log_interval={LOG}",
        f"train.eval_interval={LOG * 100}",
        f"train.num_env_steps={LOG * 100}",
    ]
    cfg = config.resolve(env_name, "sac", sets=sets)
    t0 = time.perf_counter()
    prog = train.compile_program(cfg)
    state = prog.init(prog.keys())
    state, row = prog.chunk(state, np.int32(0))
    jax.block_until_ready(row)
    compile_s = time.perf_counter() - t0
    c = prog.components

    def rollout(s, key):
        def body(s, k):
            return jax.vmap(c.train_env.step)(s, c.space.uniform(k, (SEEDS,))), None

        return jax.lax.scan(body, s, jax.random.split(key, RAW_STEPS))[0]

    raw = jax.jit(rollout)
    rs = jax.jit(jax.vmap(c.train_env.reset))(jax.random.split(jax.random.PRNGKey(0), SEEDS))
    t0 = time.perf_counter()
    rs = jax.block_until_ready(raw(rs, jax.random.PRNGKey(1)))
    return dict(
        prog=prog,
        state=state,
        i=1,
        raw=raw,
        rs=rs,
        compile_s=compile_s,
        raw_compile_s=time.perf_counter() - t0,
    )


def main(env_name: str = "hopper", rounds: int = 6) -> None:
    progs = {impl: build(env_name, impl) for impl in ("c", "jax")}
    print(
        json.dumps(
            {
                k: {
                    "train_compile_s": round(v["compile_s"], 1),
                    "raw_compile_s": round(v["raw_compile_s"], 1),
                }
                for k, v in progs.items()
            }
        ),
        flush=True,
    )
    res = {k: {"raw": [], "train": []} for k in progs}
    for r in range(rounds):
        for impl, p in progs.items():
            t0 = time.perf_counter()
            p["rs"] = jax.block_until_ready(p["raw"](p["rs"], jax.random.PRNGKey(r + 2)))
            res[impl]["raw"].append(SEEDS * RAW_STEPS / (time.perf_counter() - t0))
            t0 = time.perf_counter()
            p["state"], row = p["prog"].chunk(p["state"], np.int32(p["i"]))
            jax.block_until_ready(row)
            p["i"] += 1
            res[impl]["train"].append(SEEDS * LOG / (time.perf_counter() - t0))
        load = open("/proc/loadavg").read().split()[0] if sys.platform.startswith("linux") else "?"
        print(
            r,
            {k: (round(v["raw"][-1]), round(v["train"][-1], 1)) for k, v in res.items()},
            "load",
            load,
            flush=True,
        )
    for kind in ("raw", "train"):
        ratio = [c / j for c, j in zip(res["c"][kind], res["jax"][kind])]
        print(
            json.dumps(
                {
                    "measure": kind,
                    "env": env_name,
                    "c_median": round(float(np.median(res["c"][kind])), 1),
                    "jax_median": round(float(np.median(res["jax"][kind])), 1),
                    "c_over_jax_median": round(float(np.median(ratio)), 2),
                    "c_over_jax_min": round(min(ratio), 2),
                    "c_over_jax_max": round(max(ratio), 2),
                }
            )
        )


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "hopper", int(sys.argv[2]) if len(sys.argv) > 2 else 6)
