"""Run by tests/test_sharding.py in a subprocess with 4 forced CPU devices (XLA_FLAGS must be set
before jax starts, which the test process has already done). Prints one JSON line of checks."""

import json
import sys
import tempfile

import jax
import numpy as np

from mjxrl import checkpoint
from mjxrl.config import ConfigError, resolve
from mjxrl.trainer import compile_program, entry_mesh, run

SETS = ["algo.hidden_sizes=[16,16]", "train.eval_episodes=2", "train.num_env_steps=1000", "train.num_seeds=4"]


def main() -> None:
    assert len(jax.devices()) == 4, jax.devices()
    res = {}
    progs, finals, saved, at_save = {}, {}, {}, {}
    tmp = tempfile.mkdtemp()
    for d in (1, 4):
        cfg = resolve("point", "sac", sets=[*SETS, f"train.devices={d}", "train.checkpoint_interval=500"])
        progs[d] = (cfg, compile_program(cfg))

        def on_checkpoint(state, chunk, env_steps, d=d, cfg=cfg):
            if chunk == 1:
                saved[d] = checkpoint.save(f"{tmp}/dev{d}", state, cfg, chunk, env_steps)
                at_save[d] = [np.asarray(x) for x in jax.tree.leaves(state)]

        state, evals = run(cfg, program=progs[d][1], on_checkpoint=on_checkpoint)
        finals[d] = np.asarray(evals[-1]["returns"])
        res[f"devices_{d}"] = sorted({len(x.sharding.device_set) for x in jax.tree.leaves(state)})
    res["max_abs_diff"] = float(np.abs(finals[1] - finals[4]).max())
    res["scale"] = float(np.abs(finals[1]).max())
    # Resume the sharded run from its chunk-1 checkpoint, sharded and on one device.
    for d in (4, 1):
        cfg, prog = progs[d]
        template = jax.eval_shape(prog.init, prog.keys())
        restored = checkpoint.restore(saved[4], template)
        leaves = zip(jax.tree.leaves(restored), at_save[4])
        res[f"restore_into_{d}_exact"] = all(np.array_equal(np.asarray(x), y) for x, y in leaves)
        _, evals = run(cfg, program=prog, start=(restored, 1))
        res[f"resume_into_{d}_diff"] = float(np.abs(np.asarray(evals[-1]["returns"]) - finals[4]).max())
    res["auto_mesh_6"] = entry_mesh(6, 0).devices.size  # 4 does not divide 6: 3 devices
    try:
        entry_mesh(6, 4)
        res["refused"] = ""
    except ConfigError as e:
        res["refused"] = str(e)
    print(json.dumps(res))


if __name__ == "__main__":
    sys.exit(main())
