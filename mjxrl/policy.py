"""Trained policies as plain functions: load a run's checkpoint, act with it, score it.

- ``load(run, seed=0, checkpoint=None) -> LoadedPolicy``: the config, one seed's learner, the
  checkpoint's env step and folder, the run's components and the actor's network spec (what
  ``mjxrl export`` writes beside the weights). ``run`` is an ``mjxrl train`` run directory (its newest
  checkpoint), one of its ``checkpoints/step_<N>`` folders, or a run directory with ``checkpoint=N``.
  Only the learner's leaves of the checkpoint are read (``checkpoint.restore_part``), not the replay
  buffer.
- ``load_policy(run, seed=0, deterministic=True) -> (params, act_fn)``: Brax's ``make_inference_fn``
  shape. ``params`` are the actor's parameters (a pytree of arrays); ``act_fn(params, obs, key=None)``
  is a pure, jittable function of obs [O] or [B, O] that returns actions in env units exactly as the
  run applies them: the deterministic action its evaluation takes (``algo.act``: SAC's
  ``center + half * tanh(mean)``, a deterministic actor's squashed, SOP-normalised mu), or with
  ``deterministic=False`` a sample of its exploring policy (``algo.explore``: SAC's tanh-Gaussian, a
  deterministic actor's exploration noise ``algo.explore_sigma``), which needs ``key``.
- ``evaluate(run, ...)``: ``mjxrl eval``. The deterministic policy is scored with the run's own
  evaluation program (``train.compile_program(cfg).evaluate``, Q-bias episodes included) on the keys
  of the run's own evaluation at the checkpoint's env step (``loop.Schedule.eval_index``), so the
  final checkpoint reproduces the run's last eval.csv rows; the stochastic policy with the same reset
  keys and its own per-step sampling keys.

Seeds are *indices* into the run's seeds axis, 0 .. train.num_seeds - 1 (eval.csv's ``seed`` column
is the PRNG seed ``train.seed + index``; the same number unless train.seed was set). Offline runs
(``mjxrl offline``) keep no checkpoints, and sweep directories several programs of vmapped points:
neither can be loaded yet (``PolicyError`` says so).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

#: Version of the network spec layout (``network_spec``; ``mjxrl export``'s ``spec``).
SPEC_FORMAT = 1


class PolicyError(ValueError):
    """A policy cannot be loaded from this input; the message says why and what would work.

    ``kind`` names the cause for callers that word it their own way (``"seed"``: the seed index is
    outside the run's seeds, whose count is ``num_seeds``)."""

    def __init__(self, message: str, kind: str = "", num_seeds: int | None = None):
        super().__init__(message)
        self.kind, self.num_seeds = kind, num_seeds


@dataclasses.dataclass
class LoadedPolicy:
    """One seed's trained policy of a run (``load``)."""

    cfg: Any  # the run's resolved Config (its config.json)
    learner: Any  # algos.LearnerState of this seed (actor, critics, optimiser states, ...)
    env_steps: int  # env steps per seed at the checkpoint
    checkpoint: str  # the checkpoint folder RUN/checkpoints/step_<N>
    run_dir: str
    seed_index: int  # index into the run's seeds (0 .. train.num_seeds - 1)
    components: Any  # train.Components of the run (env, algo, action space, ...)
    spec: dict[str, Any]  # the actor's network spec (``network_spec``)

    @property
    def seed(self) -> int:
        """The seed's PRNG seed, ``train.seed + seed_index`` (eval.csv's ``seed`` column)."""
        return int(self.cfg.train.seed) + self.seed_index

    @property
    def params(self) -> Any:
        """What ``act_fn`` takes: the actor's parameters, or ``(obs_norm, actor)`` for a run with
        ``env.normalize_obs`` (``policy_params``)."""
        return policy_params(self.learner)

    def act_fn(self, deterministic: bool = True) -> Callable:
        """``act_fn(params, obs, key=None) -> action`` of this run's learner (``make_act_fn``)."""
        return make_act_fn(self.components.algo, deterministic)


# ------------------------------------------------------------------------------ locating a run


def split_checkpoint(run: str) -> tuple[str, str | None]:
    """(run directory, checkpoint folder or None) of RUN_DIR or RUN_DIR/checkpoints/step_N."""
    run = os.path.abspath(run)
    parent = os.path.dirname(run)
    if os.path.isfile(os.path.join(run, "meta.json")) and os.path.basename(parent) == "checkpoints":
        return os.path.dirname(parent), run
    return run, None


def _steps_of(run_dir: str) -> list[int]:
    from . import checkpoint

    return sorted(int(os.path.basename(p)[len("step_") :]) for p in checkpoint.complete(run_dir))


def locate(run: str, checkpoint_step: int | None = None) -> tuple[str, Any, str]:
    """(run directory, resolved config, checkpoint folder) of ``run``; PolicyError if there is none.

    ``checkpoint_step``: the checkpoint at that env step (default: the one ``run`` names, else the
    newest)."""
    from . import checkpoint, render
    from .config import ConfigError

    run_dir, path = split_checkpoint(run)
    if not os.path.isdir(run_dir):
        raise PolicyError(
            f"{run_dir} does not exist (pass an `mjxrl train` run directory or one of its "
            "checkpoints/step_N folders)"
        )
    if os.path.isfile(os.path.join(run_dir, "sweep.json")):
        raise PolicyError(
            f"{run_dir} is an `mjxrl sweep` directory: loading the policy of one sweep point (its "
            f"checkpoints are in {run_dir}/programs/N, all points x seeds in one state) is not "
            "supported yet; train that point with `mjxrl train --set ...` to load it"
        )
    config_file = os.path.join(run_dir, "config.json")
    if not os.path.isfile(config_file):
        raise PolicyError(f"{run_dir} has no config.json (not an `mjxrl train` run directory)")
    try:
        with open(config_file) as f:
            raw = json.load(f)
    except (OSError, ValueError) as e:
        raise PolicyError(f"{config_file} is not valid JSON ({e})") from None
    if isinstance(raw, dict) and "offline" in raw:
        raise PolicyError(
            f"{run_dir} is an `mjxrl offline` run: offline runs keep no checkpoints (only eval.csv, "
            "train.csv and score.json), so loading, evaluating or exporting their policy is not "
            "supported yet; only `mjxrl train` runs can be loaded"
        )
    try:
        cfg, _ = render.load_source(config_file)
    except (render.RenderError, ConfigError) as e:
        raise PolicyError(str(e)) from None
    if checkpoint_step is not None:
        named = os.path.join(run_dir, "checkpoints", f"step_{int(checkpoint_step):012d}")
        if path is not None and os.path.abspath(path) != named:
            raise PolicyError(
                f"{run} names one checkpoint and --checkpoint {checkpoint_step} another: give one of them"
            )
        if not os.path.isfile(os.path.join(named, "meta.json")):
            steps = _steps_of(run_dir)
            have = ", ".join(str(s) for s in steps) if steps else "none"
            raise PolicyError(
                f"{run_dir} has no checkpoint at env step {checkpoint_step}; its checkpoints are at "
                f"env steps: {have} (a run keeps only its newest two)"
            )
        path = named
    path = path or checkpoint.latest(run_dir)
    if path is None:
        raise PolicyError(
            f"no checkpoint of trained parameters in {run_dir}/checkpoints (train with `mjxrl train`; "
            "it checkpoints every train.checkpoint_interval and at the end)"
        )
    return run_dir, cfg, path


def check_seed(cfg: Any, seed: int) -> None:
    """PolicyError unless ``seed`` indexes one of the run's seeds."""
    n = int(cfg.train.num_seeds)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < n:
        first = int(cfg.train.seed)
        prng = f"; their PRNG seeds are {first} to {first + n - 1}" if first else ""
        raise PolicyError(
            f"seed {seed} is outside the run's {n} seed(s): valid seed indices are 0 to {n - 1}{prng}",
            kind="seed",
            num_seeds=n,
        )


def learner_template(c: Any) -> Any:
    """Shapes of the run's ``TrainState.learner`` (leaves [num_seeds, ...]), traced without the envs."""
    from .trainer import seed_keys

    obs = jax.ShapeDtypeStruct((int(c.env.observation_size),), jnp.float32)
    action = jax.ShapeDtypeStruct(c.space.low.shape, jnp.float32)
    init = jax.vmap(c.algo.init, in_axes=(0, None, None))
    return jax.eval_shape(init, seed_keys(c.cfg), obs, action)


def restore_learners(c: Any, path: str, template: Any = None) -> tuple[Any, dict[str, Any]]:
    """(every seed's learner, leaves [num_seeds, ...]; the checkpoint's meta.json) of ``path``;
    ``template``: ``learner_template(c)`` if already traced."""
    from . import checkpoint

    try:
        template = learner_template(c) if template is None else template
        learners = checkpoint.restore_part(path, template, ".learner")
        meta = checkpoint.read_meta(path)
        int(meta["env_steps"])
    except checkpoint.CheckpointError as e:
        raise PolicyError(str(e)) from None
    except (KeyError, TypeError, ValueError):
        raise PolicyError(f"checkpoint {path}: its meta.json has no env_steps") from None
    return learners, meta


#: Per resolved config (its JSON), the pieces loading and evaluating trace or compile: components,
#: learner template, evaluation programs; the newest few, so that repeated loads and evaluations of
#: one run in a process (a notebook, the tests) trace each program once.
_CACHE: dict[str, dict[str, Any]] = {}
_CACHE_SIZE = 4


def _cached(cfg: Any) -> dict[str, Any]:
    """This process's cache entry of ``cfg``: ``components`` (``train.build``), ``template``."""
    from . import trainer as train
    from .config import to_json

    key = to_json(cfg)
    entry = _CACHE.pop(key, None)
    if entry is None:
        c = train.build(cfg)
        entry = {"components": c, "template": learner_template(c)}
        while len(_CACHE) >= _CACHE_SIZE:
            _CACHE.pop(next(iter(_CACHE)))
    else:
        train.set_matmul_precision(cfg.train.matmul_precision)  # (as build does)
    _CACHE[key] = entry
    return entry


def load(run: str, seed: int = 0, checkpoint: int | None = None) -> LoadedPolicy:
    """Seed ``seed``'s policy of ``run`` (a run directory or one of its checkpoint folders) at its
    newest checkpoint, or at the checkpoint of env step ``checkpoint``."""
    run_dir, cfg, path = locate(run, checkpoint)
    check_seed(cfg, seed)
    entry = _cached(cfg)
    c = entry["components"]
    spec = network_spec(cfg, c.space, int(c.env.observation_size))
    learners, meta = restore_learners(c, path, entry["template"])
    learner = jax.tree.map(lambda x: x[seed], learners)
    return LoadedPolicy(cfg, learner, int(meta["env_steps"]), path, run_dir, int(seed), c, spec)


# ------------------------------------------------------------------------------------ acting


def policy_params(learner: Any) -> Any:
    """The part of one seed's learner a policy needs: its actor's parameters, or, where the run
    normalises observations (``env.normalize_obs``), ``(obs_norm, actor)`` (Brax's
    ``(normalizer_params, policy_params)`` order)."""
    if getattr(learner, "obs_norm", None) is None:
        return learner.actor
    return (learner.obs_norm, learner.actor)


def make_act_fn(algo: Any, deterministic: bool = True) -> Callable:
    """``act_fn(actor_params, obs [..., O], key=None) -> action [..., A]`` in env units.

    Deterministic: ``algo.act`` (what evaluation applies); else ``algo.explore``'s action (what
    collection applies after the warm-up), which needs ``key``. Pure and jittable; the learner's other
    parts (critics, optimiser states) are not needed."""
    from .algos import LearnerState

    from .normalizer import RunningStats

    def act_fn(params: Any, obs: jax.Array, key: jax.Array | None = None) -> jax.Array:
        empty = LearnerState(*[None] * len(LearnerState._fields))
        if isinstance(params, tuple) and len(params) == 2 and isinstance(params[0], RunningStats):
            learner = empty._replace(obs_norm=params[0], actor=params[1])
        elif algo.observe is not None:
            raise PolicyError(
                "this run normalises observations (env.normalize_obs): act_fn takes params = "
                "(obs_norm, actor), as load_policy returns them, not the actor alone"
            )
        else:
            learner = empty._replace(actor=params)
        obs = jnp.asarray(obs, jnp.float32)
        if deterministic:
            return algo.act(learner, obs)
        if key is None:
            raise PolicyError("the stochastic policy samples: call act_fn(params, obs, key) with a PRNG key")
        return algo.explore(learner, obs, key)[0]

    return act_fn


def load_policy(
    run: str, seed: int = 0, deterministic: bool = True, checkpoint: int | None = None
) -> tuple[Any, Callable]:
    """``(params, act_fn)`` of seed ``seed``'s policy of ``run`` (``load``, ``make_act_fn``), e.g.
    ``params, act_fn = load_policy("runs/hopper-sop")`` then ``jax.jit(act_fn)(params, obs)``."""
    p = load(run, seed, checkpoint)
    return p.params, p.act_fn(deterministic)


# ------------------------------------------------------------------------------ network spec


def network_spec(cfg: Any, space: Any, obs_dim: int) -> dict[str, Any]:
    """The deterministic actor's forward pass as JSON-safe data (``mjxrl export``'s ``spec``).

    ``x = (obs - obs_mean) / obs_std``, clipped to +-``obs_normalizer["clip"]`` when that is > 0
    (``env.normalize_obs``; ``obs_normalizer`` null and the statistics the identity otherwise); ``num_layers`` dense layers ``x @ kernel + bias``, ``activation``
    between them (none after the last); the first ``action_dim`` outputs (SAC's mean; its other half
    is log std); SOP's ``normalize_output`` (``x / max(mean|x| / beta, 1)``, null if off); ``squash``
    ``tanh``: ``center + half * tanh(x)``, ``none``: x; then ``clip`` to [low, high] if true."""
    learner = type(cfg.algo).learner
    a = cfg.algo
    action_dim = int(space.low.shape[0])
    hidden = [int(h) for h in a.hidden_sizes]
    low, high = np.asarray(space.low, np.float32), np.asarray(space.high, np.float32)
    spec: dict[str, Any] = {
        "format": SPEC_FORMAT,
        "learner": learner,
        "algo": a.name,
        "env": cfg.env.name,
        "obs_dim": int(obs_dim),
        "action_dim": action_dim,
        "hidden_sizes": hidden,
        "activation": "relu",
        "action_low": [float(x) for x in low],
        "action_high": [float(x) for x in high],
        "action_center": [float(x) for x in (high + low) / 2],
        "action_half": [float(x) for x in (high - low) / 2],
        "obs_normalizer": (
            {"kind": "running_mean_std", "clip": float(cfg.env.normalize_obs_clip), "eps": 1e-8}
            if cfg.env.normalize_obs
            else None
        ),
    }
    if learner == "sac":
        from .algos.sac import LOG_STD_MAX, LOG_STD_MIN

        spec.update(
            output_size=2 * action_dim,
            normalize_output=None,
            squash="tanh",
            clip=False,
            deterministic="center + half * tanh(mean), mean = the first action_dim outputs",
            stochastic={
                "kind": "tanh_gaussian",
                "log_std": "the last action_dim outputs, clipped to [log_std_min, log_std_max]",
                "log_std_min": LOG_STD_MIN,
                "log_std_max": LOG_STD_MAX,
            },
        )
    elif learner == "dpg":
        squash = {"tanh": ("tanh", False), "tanh_net": ("tanh", True), "none": ("none", True)}[a.squash]
        spec.update(
            output_size=action_dim,
            normalize_output={"beta": float(a.normalize_beta)} if a.normalize_output else None,
            squash=squash[0],
            clip=squash[1],
            deterministic={
                "tanh": "center + half * tanh(mu)",
                "tanh_net": "clip(center + half * tanh(mu), low, high)",
                "none": "clip(mu, low, high)",
            }[a.squash],
            stochastic={
                "kind": "gaussian_noise",
                "sigma": float(a.explore_sigma),
                "where": "added to mu before tanh"
                if a.squash == "tanh"
                else "times half, added to the action",
            },
        )
    else:
        raise PolicyError(f"the {learner!r} learner's actor has no network spec (known: sac, dpg)")
    spec["num_layers"] = len(hidden) + 1
    spec["layer_sizes"] = [int(obs_dim), *hidden, spec["output_size"]]
    return spec


def actor_layers(actor_params: Any, spec: dict[str, Any]) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(kernel [in, out], bias [out])] of the actor's dense layers, input first (host float32)."""
    try:
        mlp = actor_params["params"]["MLP_0"]
        names = sorted(mlp, key=lambda n: int(n.rsplit("_", 1)[1]))
        layers = [
            (np.asarray(mlp[n]["kernel"], np.float32), np.asarray(mlp[n]["bias"], np.float32)) for n in names
        ]
    except (KeyError, TypeError, ValueError, IndexError):
        raise PolicyError("the actor's parameters are not the MLP of mjxrl.networks.Actor") from None
    sizes = [layers[0][0].shape[0], *(k.shape[1] for k, _ in layers)] if layers else []
    if sizes != spec["layer_sizes"]:
        raise PolicyError(f"the actor's layer sizes {sizes} differ from the config's {spec['layer_sizes']}")
    return layers


# -------------------------------------------------------------------------------- evaluation


def make_stochastic_evaluate(c: Any, episodes: int) -> Callable:
    """Per-seed ``(learner, key) -> {"returns", "lengths"}`` [episodes] of the exploring policy in the
    raw task: the deterministic evaluation's reset keys (``split(key, episodes)``), time limit and
    episode ends (termination or a non-finite step), with one sampling key per step."""
    env, horizon = c.env, c.train_env.episode_length
    warp = getattr(env, "impl", "jax") == "warp"

    def evaluate(learner: Any, key: jax.Array) -> dict[str, jax.Array]:
        state = jax.vmap(env.reset)(jax.random.split(key, episodes))
        keys = jax.random.split(jax.random.fold_in(key, 3), horizon)

        def body(carry):
            t, state, alive, ret, length, over = carry
            action = c.algo.explore(learner, state.obs, keys[t])[0]
            nxt = jax.vmap(env.step)(state, action)
            finite = jnp.isfinite(nxt.reward) & jnp.all(jnp.isfinite(nxt.obs), axis=-1)
            ret = ret + jnp.where(alive & finite, nxt.reward, 0.0)
            length = length + alive.astype(jnp.int32)
            if warp:
                over = over | jnp.any(alive & (nxt.metrics["physics_overflow"] > 0))
            return t + 1, nxt, alive & finite & (nxt.done == 0), ret, length, over

        zeros = jnp.zeros(episodes)
        carry = (
            jnp.int32(0),
            state,
            jnp.ones(episodes, bool),
            zeros,
            zeros.astype(jnp.int32),
            jnp.array(False),
        )
        if warp:  # (as evaluation.py: warp's shared buffers must not be batched by a while loop)
            carry = jax.lax.scan(lambda c_, _: (body(c_), None), carry, None, length=horizon)[0]
        else:
            carry = jax.lax.while_loop(lambda c_: (c_[0] < horizon) & jnp.any(c_[2]), body, carry)
        out = {"returns": carry[3], "lengths": carry[4]}
        if warp:
            out["physics_overflow"] = carry[5].astype(jnp.float32)
        return out

    return evaluate


def eval_index_at(cfg: Any, env_steps: int, meta: dict[str, Any] | None = None) -> tuple[int, bool]:
    """(index of the run's evaluation at ``env_steps``, whether the run evaluated there).

    ``loop.Schedule.eval_index`` of the run's schedule, whose length comes from the checkpoint's own
    config (``meta``; a resumed run may have been extended since). Where the run did not evaluate (a
    checkpoint between two evaluations), the index of the next evaluation it would have made."""
    from . import trainer as train

    sched = train.schedule(cfg)
    saved = ((meta or {}).get("config") or {}).get("train", {}).get("num_env_steps")
    if isinstance(saved, int) and saved > 0 and saved % cfg.train.log_interval == 0:
        sched = sched._replace(num_chunks=saved // cfg.train.log_interval)
    done = env_steps // cfg.train.log_interval
    index = sched.eval_index(done) if env_steps % cfg.train.log_interval == 0 else None
    if index is None:
        return -(-done // sched.eval_every), False
    return index, True


def parse_seeds(text: str | None) -> list[int] | None:
    """``--seeds 0,2,3`` (or ``0-3``) as a list of indices; None for None."""
    if text is None:
        return None
    out: list[int] = []
    try:
        for part in (p.strip() for p in text.split(",")):
            if not part:
                continue
            if "-" in part[1:]:
                a, b = part.split("-", 1)
                out += list(range(int(a), int(b) + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise PolicyError(f"--seeds {text!r}: give seed indices, e.g. 0,1,2 or 0-3") from None
    if not out:
        raise PolicyError(f"--seeds {text!r}: give at least one seed index")
    return list(dict.fromkeys(out))


def _stats(returns: np.ndarray, lengths: np.ndarray) -> dict[str, float]:
    """eval.csv's statistics of one seed's episodes (``logging.RunWriter.eval_row``)."""
    ret, length = np.asarray(returns, np.float64), np.asarray(lengths, np.float64)
    return {
        "return_mean": float(ret.mean()),
        "return_std": float(ret.std()),
        "return_min": float(ret.min()),
        "return_max": float(ret.max()),
        "length_mean": float(length.mean()),
    }


def evaluate(
    run: str,
    seeds: Sequence[int] | None = None,
    episodes: int | None = None,
    checkpoint: int | None = None,
    deterministic: bool = True,
) -> dict[str, Any]:
    """Score ``run``'s checkpoint (newest, or the one at env step ``checkpoint``) for the seed indices
    ``seeds`` (default all), ``episodes`` per seed (default ``train.eval_episodes``); JSON-safe.

    Every seed is evaluated in one vmapped program (results kept for ``seeds``), so a seed's numbers
    do not depend on which others are asked for. Deterministic: the run's own evaluation program
    (``train.compile_program(cfg).evaluate``, its Q-bias episodes included) on the keys of its
    evaluation at the checkpoint's env step, so with the run's own settings the numbers are those of
    that evaluation's eval.csv rows, bit for bit on the same backend, versions and devices.
    Stochastic (``deterministic=False``): the exploring policy on the same reset keys, no Q-bias
    diagnostic."""
    from . import trainer as train
    from .distributed import to_host
    from .evaluation import pop_eval_overflow

    run_dir, cfg, path = locate(run, checkpoint)
    chosen = list(range(cfg.train.num_seeds)) if seeds is None else [int(s) for s in seeds]
    for s in chosen:
        check_seed(cfg, s)
    if episodes is not None and episodes < 1:
        raise PolicyError(f"--episodes {episodes}: must be >= 1")
    ecfg = cfg
    if episodes is not None and episodes != cfg.train.eval_episodes:
        ecfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, eval_episodes=int(episodes)))
    entry = _cached(ecfg)
    c = entry["components"]
    learners, meta = restore_learners(c, path, entry["template"])
    env_steps = int(meta["env_steps"])
    index, evaluated = eval_index_at(cfg, env_steps, meta)
    if deterministic:  # the run's own program, every seed (as the run evaluated them)
        if "program" not in entry:
            entry["program"] = train.compile_program(ecfg, components=c)
        prog = entry["program"]
        result = to_host(prog.evaluate(prog.place(learners), prog.eval_keys(index)))
        names = train.entry_names(ecfg, prog)
    else:  # every seed too, so that a seed's numbers do not depend on which others are asked for
        if "stochastic" not in entry:
            train.size_physics(c, ecfg.train.num_seeds)
            entry["stochastic"] = jax.jit(jax.vmap(make_stochastic_evaluate(c, ecfg.train.eval_episodes)))
        keys = jnp.stack([train.eval_key(cfg, s, index) for s in range(cfg.train.num_seeds)])
        result = to_host(entry["stochastic"](learners, keys))
        names = [f"seed {cfg.train.seed + s}" for s in range(cfg.train.num_seeds)]
    error = pop_eval_overflow(result, c.env, names, f"checkpoint {path}")
    if error is not None:
        raise PolicyError(str(error))
    per_seed = []
    for s in chosen:
        row = {"seed_index": s, "seed": int(cfg.train.seed) + s}
        row.update(_stats(result["returns"][s], result["lengths"][s]))
        for k in ("q_bias_mean", "q_bias_std"):
            if k in result:
                row[k] = float(np.asarray(result[k])[s])
        row["returns"] = [float(x) for x in np.asarray(result["returns"][s])]
        row["lengths"] = [int(x) for x in np.asarray(result["lengths"][s])]
        per_seed.append(row)
    means = np.asarray([e["return_mean"] for e in per_seed], np.float64)
    return {
        "run": run_dir,
        "checkpoint": path,
        "env_steps": env_steps,
        "env": cfg.env.name,
        "algo": cfg.algo.name,
        "policy": "deterministic" if deterministic else "stochastic",
        "episodes": int(ecfg.train.eval_episodes),
        "eval_index": int(index),
        "run_evaluated_here": bool(evaluated),
        "same_as_run_eval": bool(evaluated and deterministic and ecfg is cfg),
        "seeds": per_seed,
        "return_mean_over_seeds": float(means.mean()),
        "return_std_over_seeds": float(means.std()),
    }


def format_table(res: dict[str, Any]) -> str:
    """``mjxrl eval``'s table: one line per seed, then the mean over seeds."""
    lines = [
        f"{res['run']}: checkpoint {os.path.basename(res['checkpoint'])} ({res['env_steps']:,} env steps), "
        f"{res['policy']} policy, {res['episodes']} episode(s) per seed, keys of the run's evaluation "
        f"{res['eval_index']}"
        + (" (its eval.csv rows at these env steps)" if res["same_as_run_eval"] else ""),
        f"{'seed':>6}  {'return mean ± std':>24}  {'min':>10}  {'max':>10}  {'length':>8}",
    ]
    for e in res["seeds"]:
        ms = f"{e['return_mean']:.4g} ± {e['return_std']:.3g}"
        lines.append(
            f"{e['seed']:>6}  {ms:>24}  {e['return_min']:>10.4g}  {e['return_max']:>10.4g}  "
            f"{e['length_mean']:>8.4g}"
        )
    if len(res["seeds"]) > 1:
        ms = f"{res['return_mean_over_seeds']:.4g} ± {res['return_std_over_seeds']:.3g}"
        lines.append(f"{'seeds':>6}  {ms:>24}  (mean ± std of the seeds' means)")
    return "\n".join(lines)
