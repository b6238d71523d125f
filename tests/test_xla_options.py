"""``train.xla_command_buffers``: the XLA flag is set before the backend starts, or a warning says why not.

Each check runs in a fresh Python process, since XLA reads its flags once, when the first backend starts.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

from mjxrl.trainer import XLA_COMMAND_BUFFER_FLAG

SCRIPT = r"""
import json, os, sys, warnings
from jax._src import xla_bridge
from mjxrl import cli
from mjxrl.trainer import apply_xla_command_buffers

args = cli.build_parser().parse_args(sys.argv[1:])
cfg = cli._resolve(args)
out = {"flags": os.environ.get("XLA_FLAGS", ""), "started": xla_bridge.backends_are_initialized()}
import jax.numpy as jnp
out["runs"] = float(jnp.ones(3).sum())  # the GPU-only flag is harmless on the CPU backend
os.environ["XLA_FLAGS"] = ""
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    out["late"] = apply_xla_command_buffers("on")
out["warning"] = " ".join(str(w.message) for w in caught)
print(json.dumps(out))
"""


def _run(*sets: str) -> dict:
    env = {**os.environ, "XLA_FLAGS": "", "JAX_PLATFORMS": "cpu"}
    argv = ["train", "--env", "point", "--algo", "sac", *[a for s in sets for a in ("--set", s)]]
    res = subprocess.run(
        [sys.executable, "-c", SCRIPT, *argv], capture_output=True, text=True, env=env, timeout=240
    )
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_command_buffers_flag_is_set_before_the_backend_starts():
    on = _run("train.xla_command_buffers=on")
    assert XLA_COMMAND_BUFFER_FLAG in on["flags"].split() and not on["started"]
    assert on["runs"] == 3.0
    # Too late once the backend runs: nothing changes, and the warning says how to set it instead.
    assert on["late"] is False and "no effect in this process" in on["warning"]
    off = _run()
    assert "xla_gpu_enable_command_buffer" not in off["flags"]
