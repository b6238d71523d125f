"""Seeds sharded over devices (4 forced CPU devices in a subprocess): same results as one device,
checkpoint/resume of sharded state, clear refusal of a device count that does not divide."""

import json
import os
import subprocess
import sys


def test_sharded_seeds_equal_one_device_and_resume(tmp_path):
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
    env["JAX_PLATFORMS"] = "cpu"
    default = os.path.join(os.path.dirname(__file__), "..", ".jax_cache")
    cache = os.environ.get("MJXRL_TEST_JAX_CACHE", default)
    env.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.abspath(cache))
    script = os.path.join(os.path.dirname(__file__), "sharded_check.py")
    proc = subprocess.run([sys.executable, script], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["devices_1"] == [1] and res["devices_4"] == [4]  # every state leaf spans 4 devices
    # A checkpoint of sharded state restores bit for bit, sharded or on one device, and the same
    # program continues it bit for bit.
    assert res["restore_into_4_exact"] and res["restore_into_1_exact"], res
    assert res["resume_into_4_diff"] == 0.0, res
    # One device and four run different programs, whose float rounding differs; training amplifies
    # that (measured: states 1.5e-8 apart at step 500 gave one seed's return 0.017 = 2.5e-4 x scale
    # apart at step 1000, under tests/conftest.py's compiler flags). Seeds swapped or a shard
    # misplaced err by O(1) x scale (the seeds' returns differ by tens).
    tol = 2e-3 * max(1.0, res["scale"])
    assert res["max_abs_diff"] <= tol and res["resume_into_1_diff"] <= tol, res
    assert res["auto_mesh_6"] == 3
    assert "train.devices=4 does not divide the 6 vmapped entries" in res["refused"]
    assert "one of [1, 2, 3]" in res["refused"]
