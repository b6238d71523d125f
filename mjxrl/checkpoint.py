"""Save and restore the WHOLE train state (one pytree per run: all seeds' env states, buffers,
learners, optimiser and sampler states, PRNG keys, counters) plus the resolved config.

Layout: ``RUN/checkpoints/step_<env_steps>/{state.npz, meta.json}``. A checkpoint is written to a
temporary folder and renamed into place, so a kill mid-write never leaves a half checkpoint; the
previous checkpoint is deleted only after the new one is complete (``keep`` newest are kept).
"""

from __future__ import annotations

import json
import os
import shutil
import zipfile
import zlib
from typing import Any

import jax
import numpy as np

from .config import Config, to_dict

FORMAT = 1


class CheckpointError(ValueError):
    """A missing, corrupt or incompatible checkpoint; the message says which and why."""


class DamagedCheckpointError(CheckpointError):
    """A checkpoint whose files cannot be read (cut short by a full disk or a killed copy, altered,
    missing); an older checkpoint of the same run may still be intact (``complete``)."""


#: What reading a damaged ``state.npz`` or ``meta.json`` raises: a truncated or altered zip
#: (``BadZipFile``, a bad CRC), a cut-off member (``EOFError``), a bad array header (``ValueError``),
#: a missing array (``KeyError``), an unreadable file (``OSError``).
_READ_ERRORS = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error)


def _dir(run_dir: str) -> str:
    return os.path.join(run_dir, "checkpoints")


def save(run_dir: str, state: Any, cfg: Config, chunk: int, env_steps: int, keep: int = 2) -> str:
    """Write the checkpoint after ``chunk`` chunks (``env_steps`` per seed); returns its folder.

    In a multi-host run every process must call it (the state is gathered from all hosts); only
    process 0 writes."""
    from .distributed import is_main, to_host

    root = _dir(run_dir)
    leaves = jax.tree.leaves(to_host(state))
    final = os.path.join(root, f"step_{env_steps:012d}")
    if not is_main():
        return final
    os.makedirs(root, exist_ok=True)
    from .logging import make_temp_dir

    tmp = make_temp_dir(root, ".tmp-")  # the checkpoint's folder: its mode honours the umask
    np.savez(os.path.join(tmp, "state.npz"), *[np.asarray(x) for x in leaves])
    meta = {
        "format": FORMAT,
        "chunk": chunk,
        "env_steps": env_steps,
        "num_leaves": len(leaves),
        "paths": _paths(state),
        "config": to_dict(cfg),
        "jax": jax.__version__,
    }
    with open(os.path.join(tmp, "meta.json"), "w") as f:
        json.dump(meta, f, indent=1)
    if os.path.exists(final):
        shutil.rmtree(final)
    os.replace(tmp, final)
    for old in sorted(_complete(root))[:-keep]:
        shutil.rmtree(os.path.join(root, old), ignore_errors=True)
    return final


def _paths(tree: Any) -> list[str]:
    """Key path of every leaf: the structure check (treedef strings carry object addresses)."""
    return [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]


#: Leaf paths renamed since a checkpoint format 1 was first written (old prefix -> new prefix):
#: SAC's temperature moved into the learner's own state leaf (``LearnerState.extra``).
RENAMED_PATHS = (
    (".learner.log_alpha", ".learner.extra.log_alpha"),
    (".learner.alpha_opt", ".learner.extra.alpha_opt"),
)


def _saved_paths(meta: dict[str, Any]) -> list[str]:
    """The checkpoint's leaf paths, in today's names (``RENAMED_PATHS``); the leaves keep their order
    whenever a rename keeps the fields' order, as these do (``extra`` is the learner's last field)."""
    out = []
    for path in meta.get("paths", []):
        for old, new in RENAMED_PATHS:
            if path == old or path.startswith((old + ".", old + "[")):
                path = new + path[len(old) :]
                break
        out.append(path)
    return out


def _complete(root: str) -> list[str]:
    if not os.path.isdir(root):
        return []
    return [
        d
        for d in os.listdir(root)
        if d.startswith("step_") and os.path.exists(os.path.join(root, d, "meta.json"))
    ]


def latest(run_dir: str) -> str | None:
    """Folder of the newest complete checkpoint of ``run_dir``, or None."""
    names = sorted(_complete(_dir(run_dir)))
    return os.path.join(_dir(run_dir), names[-1]) if names else None


def complete(run_dir: str) -> list[str]:
    """Folders of every complete checkpoint of ``run_dir``, newest first (``--resume`` falls back
    along this list past damaged ones)."""
    return [os.path.join(_dir(run_dir), d) for d in sorted(_complete(_dir(run_dir)), reverse=True)]


#: Prefix a damaged checkpoint folder is renamed to once a run has resumed from an older one, so
#: that it no longer counts as the run's newest checkpoint (its files are kept for inspection).
DAMAGED_PREFIX = "damaged-"


def set_aside(path: str) -> str:
    """Rename the damaged checkpoint folder ``path`` to ``damaged-step_<N>`` beside it; returns the
    new name."""
    target = os.path.join(os.path.dirname(path), DAMAGED_PREFIX + os.path.basename(path))
    if os.path.exists(target):
        shutil.rmtree(target)
    os.replace(path, target)
    return target


def read_meta(path: str) -> dict[str, Any]:
    """The checkpoint's meta.json (DamagedCheckpointError if missing or unreadable, CheckpointError
    if it is not an mjxrl checkpoint of this format)."""
    try:
        with open(os.path.join(path, "meta.json")) as f:
            meta = json.load(f)
    except (OSError, ValueError) as e:
        raise DamagedCheckpointError(f"checkpoint {path} has no readable meta.json ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} is not an mjxrl checkpoint of format {FORMAT}")
    return meta


def _load(path: str, names: list[str]) -> list[np.ndarray]:
    """The arrays ``names`` of ``path/state.npz``, read in full (so a damaged file fails here, with
    its path, and not later inside jax); DamagedCheckpointError on any read error."""
    try:
        with np.load(os.path.join(path, "state.npz")) as data:
            return [np.asarray(data[n]) for n in names]
    except _READ_ERRORS as e:
        raise DamagedCheckpointError(
            f"checkpoint {path}: state.npz is missing or corrupt ({type(e).__name__}: {e})"
        ) from None


def restore_part(path: str, template: Any, prefix: str) -> Any:
    """Load only the leaves under ``prefix`` (e.g. ``".learner"``) of the state saved in ``path``.

    ``template`` is the structure of that part in the NEW run (leading axis = its seeds). The saved
    part must have the same leaves and per-seed shapes; a checkpoint of one seed is broadcast to every
    seed, otherwise the seed counts must agree. Used by ``mjxrl train --init-from``.
    """
    meta = read_meta(path)
    saved = {p: i for i, p in enumerate(_saved_paths(meta))}
    leaves, treedef = jax.tree.flatten(template)
    wanted = [prefix + p for p in _paths(template)]
    missing = [p for p in wanted if p not in saved]
    extra = [p for p in saved if p.startswith(prefix) and p not in set(wanted)]
    if missing or extra:
        diff = (missing or extra)[0]
        raise CheckpointError(
            f"checkpoint {path} holds a different {prefix.strip('.')} than this config builds "
            f"(e.g. {diff}): use a checkpoint of the same algo and network sizes"
        )
    arrays = _load(path, [f"arr_{saved[p]}" for p in wanted])
    out = []
    for p, a, t in zip(wanted, arrays, leaves):
        if a.shape[1:] != t.shape[1:] or a.dtype != t.dtype:
            raise CheckpointError(
                f"checkpoint {path}: {p} is {a.dtype}{list(a.shape[1:])} per seed, this config needs "
                f"{t.dtype}{list(t.shape[1:])}"
            )
        if a.shape[0] not in (1, t.shape[0]):
            raise CheckpointError(
                f"checkpoint {path} has {a.shape[0]} seeds and this run {t.shape[0]}: --init-from needs "
                "the same number of seeds, or a checkpoint of one seed (copied to every seed)"
            )
        out.append(jax.numpy.asarray(np.broadcast_to(a, t.shape)))
    return jax.tree.unflatten(treedef, out)


def restore(path: str, template: Any) -> Any:
    """Load the state saved in ``path`` into the structure of ``template`` (shapes and dtypes checked)."""
    meta = read_meta(path)
    leaves, treedef = jax.tree.flatten(template)
    if meta.get("num_leaves") != len(leaves) or _saved_paths(meta) != _paths(template):
        raise CheckpointError(
            f"checkpoint {path} holds a different train-state structure than this config builds "
            "(a structural config field changed, or the checkpoint comes from another mjxrl version)"
        )
    arrays = _load(path, [f"arr_{i}" for i in range(len(leaves))])
    for i, (a, t) in enumerate(zip(arrays, leaves)):
        if a.shape != t.shape or a.dtype != t.dtype:
            raise CheckpointError(
                f"checkpoint {path}: leaf {i} is {a.dtype}{list(a.shape)}, "
                f"this config needs {t.dtype}{list(t.shape)}"
            )
    return jax.tree.unflatten(treedef, [jax.numpy.asarray(a) for a in arrays])
