"""mjxrl: massively vectorised off-policy and offline deep RL on MJX, entirely on the accelerator.

The Python API (docs/api.md): ``Config.from_preset``, ``train`` -> ``Run``, ``load_policy``,
``envs.register``. The command line (``mjxrl --help``) runs on the same functions. The names are
imported on first use (``import mjxrl`` alone does not import jax), so ``mjxrl --version`` stays quick.
"""

__version__ = "0.1.0"

_API = {
    "Callback": "api",
    "Run": "api",
    "TrainingStopped": "api",
    "train": "api",
    "Config": "config",
    "ConfigError": "config",
    "PolicyError": "policy",
    "load_policy": "policy",
}
__all__ = sorted(_API)


def __getattr__(name: str):
    if name == "envs":  # ``mjxrl.envs.register(...)`` after a plain ``import mjxrl``
        import importlib

        return importlib.import_module(".envs", __name__)
    if name in _API:
        import importlib

        value = getattr(importlib.import_module(f".{_API[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'mjxrl' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *_API])
