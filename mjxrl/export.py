"""``mjxrl export``: a trained actor as a plain ``.npz`` of numpy arrays plus a JSON spec.

``export_policy(run, out, seed=0, checkpoint=None)`` writes

- ``layer_<i>_kernel`` [in, out] and ``layer_<i>_bias`` [out] (float32), i = 0 .. num_layers - 1,
  input layer first: the actor MLP (``mjxrl.networks.Actor``);
- ``obs_mean`` / ``obs_std`` [O]: the observation normaliser; identity (zeros, ones) while no config
  normalises observations (the spec's ``obs_normalizer`` is then null);
- ``spec``: a 0-d string array holding the JSON of ``mjxrl.policy.network_spec`` (layer sizes,
  activation, output slice, SOP's output normalisation, squashing, clipping, action bounds as
  low/high and center/half) and where the weights came from (run, checkpoint, env steps, seed).

``numpy_policy(path) -> policy(obs)``: the deterministic policy in numpy alone (this function imports
no jax; docs/api.md shows it verbatim to copy), matching ``mjxrl.policy.load_policy``'s ``act_fn`` to
float32 rounding: obs [O] or [B, O] -> action in env units, as the run's evaluation applies it.
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

#: The npz's layout version (its spec's ``export_format``).
EXPORT_FORMAT = 1


def export_policy(run: str, out: str, seed: int = 0, checkpoint: int | None = None) -> dict[str, Any]:
    """Write seed ``seed``'s actor of ``run`` (newest checkpoint, or the one at env step ``checkpoint``)
    to ``out`` (.npz, written whole or not at all); returns the spec written."""
    from . import __version__
    from .policy import PolicyError, actor_layers, load

    if not out.endswith(".npz"):
        raise PolicyError(f"--out {out}: the exported policy is an .npz file (e.g. policy.npz)")
    p = load(run, seed, checkpoint)
    layers = actor_layers(p.learner.actor, p.spec)
    spec = {
        **p.spec,
        "export_format": EXPORT_FORMAT,
        "source": {
            "run": p.run_dir,
            "checkpoint": p.checkpoint,
            "env_steps": p.env_steps,
            "seed_index": p.seed_index,
            "seed": p.seed,
            "mjxrl": __version__,
        },
    }
    stats = p.learner.obs_norm
    obs = (np.asarray(stats.mean), np.asarray(stats.std)) if stats is not None else None
    write_npz(out, spec, layers, obs)
    return spec


def write_npz(
    out: str,
    spec: dict[str, Any],
    layers: list[tuple[np.ndarray, np.ndarray]],
    obs_stats: tuple[np.ndarray, np.ndarray] | None = None,
) -> None:
    """Write ``spec`` (JSON) and the dense ``layers`` [(kernel, bias)], input first, to the .npz ``out``
    with the observation normaliser ``obs_stats`` = (mean, std) (None: the identity); a temporary
    file renamed into place, so ``out`` is whole or absent."""
    arrays: dict[str, np.ndarray] = {}
    for i, (kernel, bias) in enumerate(layers):
        arrays[f"layer_{i}_kernel"] = np.asarray(kernel, np.float32)
        arrays[f"layer_{i}_bias"] = np.asarray(bias, np.float32)
    obs_dim = spec["obs_dim"]
    mean, std = obs_stats if obs_stats is not None else (np.zeros(obs_dim), np.ones(obs_dim))
    arrays["obs_mean"] = np.asarray(mean, np.float32)
    arrays["obs_std"] = np.asarray(std, np.float32)
    arrays["spec"] = np.asarray(json.dumps(spec, sort_keys=True))
    folder = os.path.dirname(os.path.abspath(out))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".{os.path.basename(out)}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def read_spec(path: str) -> dict[str, Any]:
    """The JSON spec of an exported policy."""
    with np.load(path) as data:
        return json.loads(str(data["spec"]))


# The block below is shown verbatim in docs/api.md: numpy only.
def numpy_policy(npz_path):
    """The deterministic policy of an ``mjxrl export`` file: obs [O] or [B, O] -> env-unit action."""
    import json

    import numpy as np

    with np.load(npz_path) as f:
        data = {k: f[k] for k in f.files}
    spec = json.loads(str(data["spec"]))
    n = spec["num_layers"]
    layers = [(data[f"layer_{i}_kernel"], data[f"layer_{i}_bias"]) for i in range(n)]
    mean, std = data["obs_mean"], data["obs_std"]
    low, high = (np.asarray(spec[k], np.float32) for k in ("action_low", "action_high"))
    center, half = (np.asarray(spec[k], np.float32) for k in ("action_center", "action_half"))
    norm = spec["normalize_output"]
    obs_clip = (spec["obs_normalizer"] or {}).get("clip", 0.0)

    def policy(obs):
        x = (np.asarray(obs, np.float32) - mean) / std
        if obs_clip > 0:  # env.normalize_obs: the normalised observation is clipped
            x = np.clip(x, -obs_clip, obs_clip)
        for i, (kernel, bias) in enumerate(layers):
            x = x @ kernel + bias
            if i < n - 1:
                x = np.maximum(x, 0.0)  # relu
        x = x[..., : spec["action_dim"]]  # SAC: the mean (the other half is log std)
        if norm is not None:  # SOP's output normalisation
            g = np.mean(np.abs(x), axis=-1, keepdims=True) / norm["beta"]
            x = x / np.maximum(g, 1.0)
        if spec["squash"] == "tanh":
            x = center + half * np.tanh(x)
        if spec["clip"]:
            x = np.clip(x, low, high)
        return x

    return policy
