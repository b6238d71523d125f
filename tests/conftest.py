"""Test setup: CPU backend, compile-speed XLA flags, a persistent compilation cache for the run."""

import os
import subprocess
import sys

os.environ.setdefault("JAX_PLATFORMS", "cpu")

# Tests only: compilation is most of the suite's time, so XLA:CPU is told to compile fast and run
# slower. Every comparison in the suite is between programs compiled with the same flags, and
# subprocesses inherit them. MJXRL_TEST_XLA_OPT=1 keeps XLA's defaults.
#  - LLVM -O0: programs compile ~2-3x faster and run ~2x slower (measured on
#    tests/test_{train,cli,sweep}.py, 2 cores: 190 s -> 142 s).
#  - XLA's older (non-MLIR) fusion emitters: tests/test_{train,reliability}.py 290 s -> 199 s on
#    2 cores with an empty cache (the point SAC training chunk compiles in ~5.4 s instead of 7-10 s).
#    A jax without this flag would abort at start-up ("Unknown flag"), so it is first tried in a
#    subprocess (~2 s, once: pytest-xdist's workers inherit the result) and left out if that fails.
_O0, _EMITTERS = "--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false"


def _accepted(flag: str, base: str) -> bool:
    env = dict(os.environ, XLA_FLAGS=f"{base} {flag}".strip(), JAX_PLATFORMS="cpu")
    code = "import jax.numpy as jnp; jnp.zeros(2).block_until_ready()"
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True).returncode == 0


_flags = os.environ.get("XLA_FLAGS", "")
if os.environ.get("MJXRL_TEST_XLA_OPT") != "1":
    if "xla_backend_optimization_level" not in _flags:
        _flags = f"{_flags} {_O0}".strip()
    if "xla_cpu_use_fusion_emitters" not in _flags and _accepted(_EMITTERS, _flags):
        _flags = f"{_flags} {_EMITTERS}".strip()
    os.environ["XLA_FLAGS"] = _flags

import jax  # noqa: E402

_cache = os.environ.get("MJXRL_TEST_JAX_CACHE", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", os.path.abspath(_cache))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
