"""Datasets on disk: Minari dataset directories (the main format) and D4RL-layout HDF5 files.

``save(path, dataset, meta)``, ``load(path) -> (dataset, meta)`` and ``info(path)``; the format follows
the path: a ``.hdf5``/``.h5`` file is D4RL-layout HDF5, anything else a Minari dataset directory.

- **Minari** (``minari`` 0.5.x, offline): ``PATH/data/metadata.json`` + ``PATH/data/main_data.hdf5``
  with one group ``episode_<i>`` per episode holding ``observations [T+1, O]`` (the final observation
  included), ``actions [T, A]``, ``rewards [T]``, ``terminations [T]``, ``truncations [T]``. Written
  in the layout of minari's hdf5 storage (what ``MinariStorage.new`` + ``update_episodes`` write), so
  ``minari.MinariDataset(PATH/"data")`` reads it, and so does ``minari.load_dataset(NAME)`` with
  ``MINARI_DATASETS_PATH`` set to the parent of a directory named ``NAME`` (``name-v0``: minari ids
  carry a version). Our metadata is the ``"mjxrl"`` entry of ``metadata.json``. Oracle continuation
  returns (``Dataset.continuation``, optional) are the per-episode attribute ``oracle_continuation``
  of each episode group (minari's episode metadata: ``MinariDataset.episode_metadata``); they are
  present on every episode or on none.
- **D4RL HDF5**: root datasets ``observations [N, O]``, ``actions [N, A]``, ``rewards [N]``,
  ``terminals [N]``, ``timeouts [N]``, ``next_observations [N, O]`` and ``timesteps [N]`` (ours; derived
  from the flags when a file lacks it), optionally ``oracle_continuations [N]`` (ours: each row's
  episode's oracle continuation return, the same on all rows of an episode); the metadata as the JSON
  attribute ``metadata``.

Reading never unpickles anything (h5py datasets and JSON only); a file that does not hold a valid
dataset raises ``DatasetError`` naming the file, what is wrong and what is expected.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Callable
from typing import Any

import numpy as np

from .base import Dataset

FORMATS = ("minari", "hdf5")
HDF5_EXTENSIONS = (".hdf5", ".h5")
#: Version of our on-disk conventions (stored with both formats).
FORMAT_VERSION = 1

#: Dataset field -> D4RL key.
D4RL_KEYS = {
    "obs": "observations",
    "action": "actions",
    "reward": "rewards",
    "next_obs": "next_observations",
    "terminated": "terminals",
    "truncated": "timeouts",
}
D4RL_TIMESTEPS = "timesteps"
#: Optional D4RL-file key of ``Dataset.continuation`` (per row) and its Minari episode attribute.
D4RL_CONTINUATIONS = "oracle_continuations"
MINARI_CONTINUATION = "oracle_continuation"
MINARI_DATA = "data"
MINARI_FILE = "main_data.hdf5"
MINARI_META = "metadata.json"
#: The minari release whose layout ``save`` writes (any 0.4.0-0.5.x reader accepts it).
MINARI_VERSION = "0.5.4"
_MINARI_ID = re.compile(r"^(?:[-_\w][-_\w/]*[-_\w]+/)?[-_\w]+?-v\d+$")


class DatasetError(ValueError):
    """A dataset file is missing, malformed or of an unknown format; the message names file and problem."""


# ------------------------------------------------------------------------------ validation


def _float(where: str, key: str, x: Any, ndim: int) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim != ndim:
        shape = "[N, dim]" if ndim == 2 else "[N]"
        raise DatasetError(f"{where}: '{key}' has shape {list(x.shape)}; expected {shape}")
    if not np.issubdtype(x.dtype, np.floating):
        raise DatasetError(f"{where}: '{key}' has dtype {x.dtype}; expected float32 (any float dtype)")
    if not np.all(np.isfinite(x)):
        bad = int(np.argmax(~np.isfinite(x).reshape(x.shape[0], -1).all(axis=1)))
        raise DatasetError(f"{where}: '{key}' holds non-finite values (first at row {bad}); expected finite")
    return x.astype(np.float32, copy=False)


def _flag(where: str, key: str, x: Any) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim != 1:
        raise DatasetError(f"{where}: '{key}' has shape {list(x.shape)}; expected [N]")
    if x.dtype == bool:
        return x
    if not (np.issubdtype(x.dtype, np.integer) or np.issubdtype(x.dtype, np.floating)):
        raise DatasetError(f"{where}: '{key}' has dtype {x.dtype}; expected bool (or 0/1 numbers)")
    if not np.all((x == 0) | (x == 1)):
        raise DatasetError(f"{where}: '{key}' holds values other than 0 and 1; expected bool flags")
    return x.astype(bool)


def episode_bounds(terminated: Any, truncated: Any) -> tuple[np.ndarray, np.ndarray]:
    """(first row [K], last row [K]) of each episode, in stream order; an episode ends at either flag."""
    ends = np.flatnonzero(np.asarray(terminated) | np.asarray(truncated))
    return np.concatenate([[0], ends[:-1] + 1])[: len(ends)].astype(np.int64), ends


def derive_timestep(terminated: np.ndarray, truncated: np.ndarray, first: int = 0) -> np.ndarray:
    """Steps since the episode's start [N] int32 from the end flags (the first row at ``first``)."""
    n = terminated.shape[0]
    starts = np.zeros(n, bool)
    starts[0] = True
    starts[1:] = (terminated | truncated)[:-1]
    index = np.arange(n)
    since = index - np.maximum.accumulate(np.where(starts, index, 0))
    return (since + np.where(np.cumsum(starts) == 1, first, 0)).astype(np.int32)


def check(dataset: Dataset, where: str, names: dict[str, str] | None = None) -> Dataset:
    """Validated copy of ``dataset`` with the contract's dtypes (host numpy); DatasetError otherwise.

    Checks: shapes ([N, O], [N, A], [N]; N >= 1 rows everywhere), float fields finite, flags 0/1,
    never both flags on one row, the last row an episode end, ``timestep`` 0 after every end and
    +1 inside episodes (``timestep=None`` derives it), and the optional ``continuation`` [N] finite
    and constant inside each episode. ``names`` maps fields to the file's keys.
    """
    names = {**{f: f for f in Dataset._fields}, **(names or {})}
    obs = _float(where, names["obs"], dataset.obs, 2)
    next_obs = _float(where, names["next_obs"], dataset.next_obs, 2)
    action = _float(where, names["action"], dataset.action, 2)
    reward = _float(where, names["reward"], dataset.reward, 1)
    terminated = _flag(where, names["terminated"], dataset.terminated)
    truncated = _flag(where, names["truncated"], dataset.truncated)
    n = obs.shape[0]
    if n < 1:
        raise DatasetError(f"{where}: '{names['obs']}' has no rows; expected at least one transition")
    for field, x in (("next_obs", next_obs), ("action", action), ("reward", reward)):
        if x.shape[0] != n:
            raise DatasetError(
                f"{where}: '{names[field]}' has {x.shape[0]} rows; expected {n} (one per transition, "
                f"like '{names['obs']}')"
            )
    for field, x in (("terminated", terminated), ("truncated", truncated)):
        if x.shape[0] != n:
            raise DatasetError(f"{where}: '{names[field]}' has {x.shape[0]} rows; expected {n}")
    if next_obs.shape[1] != obs.shape[1]:
        raise DatasetError(
            f"{where}: '{names['next_obs']}' has {next_obs.shape[1]} columns; expected {obs.shape[1]} "
            f"(the observation size of '{names['obs']}')"
        )
    both = terminated & truncated
    if both.any():
        raise DatasetError(
            f"{where}: row {int(np.argmax(both))} is both '{names['terminated']}' and "
            f"'{names['truncated']}'; expected at most one flag per row"
        )
    if not (terminated[-1] or truncated[-1]):
        raise DatasetError(
            f"{where}: the last row is neither '{names['terminated']}' nor '{names['truncated']}'; "
            "expected every episode to end (a cut stream ends truncated)"
        )
    if dataset.timestep is None:
        timestep = derive_timestep(terminated, truncated)
    else:
        raw = np.asarray(dataset.timestep)
        if raw.ndim != 1 or raw.shape[0] != n:
            raise DatasetError(f"{where}: '{names['timestep']}' has shape {list(raw.shape)}; expected [{n}]")
        if not np.issubdtype(raw.dtype, np.integer):
            raise DatasetError(f"{where}: '{names['timestep']}' has dtype {raw.dtype}; expected int32")
        timestep = raw.astype(np.int32)
        expected = derive_timestep(terminated, truncated, max(int(timestep[0]), 0))
        if timestep[0] < 0 or not np.array_equal(timestep, expected):
            row = int(np.argmax(timestep != expected)) if timestep[0] >= 0 else 0
            raise DatasetError(
                f"{where}: '{names['timestep']}'[{row}] = {int(timestep[row])}; expected "
                f"{int(expected[row])} (0 after an episode end, +1 inside an episode)"
            )
    continuation = None
    if dataset.continuation is not None:
        continuation = _float(where, names["continuation"], dataset.continuation, 1)
        if continuation.shape[0] != n:
            key = names["continuation"]
            raise DatasetError(f"{where}: '{key}' has {continuation.shape[0]} rows; expected {n}")
        starts, ends = episode_bounds(terminated, truncated)
        episode_value = np.repeat(continuation[ends], ends - starts + 1)
        differs = continuation != episode_value
        if differs.any():
            row = int(np.argmax(differs))
            raise DatasetError(
                f"{where}: '{names['continuation']}'[{row}] = {float(continuation[row])} differs from its "
                f"episode's last row ({float(episode_value[row])}); expected one value per episode"
            )
    return Dataset(obs, action, reward, next_obs, terminated, truncated, timestep, continuation)


def _check_meta(meta: Any, where: str) -> str:
    if not isinstance(meta, dict):
        raise DatasetError(f"{where}: metadata must be a dict, got {type(meta).__name__}")
    try:
        return json.dumps(meta, allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{where}: metadata is not JSON-serialisable ({e})") from None


# ------------------------------------------------------------------------------ formats


def detect_format(path: str) -> str:
    """``"minari"`` or ``"hdf5"`` for an existing dataset at ``path`` (DatasetError otherwise)."""
    if os.path.isdir(path):
        if os.path.isfile(os.path.join(path, MINARI_DATA, MINARI_META)) or os.path.isfile(
            os.path.join(path, MINARI_META)
        ):
            return "minari"
        raise DatasetError(
            f"{path}: a directory without {MINARI_DATA}/{MINARI_META}; expected a Minari dataset "
            "directory or a D4RL-layout .hdf5 file"
        )
    if not os.path.exists(path):
        raise DatasetError(f"{path}: no such file or directory")
    import h5py

    if not h5py.is_hdf5(path):
        raise DatasetError(
            f"{path}: not an HDF5 file (unknown format); expected a D4RL-layout .hdf5 file or a "
            "Minari dataset directory"
        )
    parent = os.path.dirname(os.path.abspath(path))
    if os.path.basename(path) == MINARI_FILE and os.path.isfile(os.path.join(parent, MINARI_META)):
        return "minari"
    return "hdf5"


def _target_format(path: str, format: str | None) -> str:
    is_h5 = os.path.splitext(path)[1].lower() in HDF5_EXTENSIONS
    if format is None:
        return "hdf5" if is_h5 else "minari"
    if format not in FORMATS:
        raise DatasetError(f"{path}: unknown dataset format {format!r}; valid: {', '.join(FORMATS)}")
    if format == "minari" and is_h5:
        raise DatasetError(f"{path}: a Minari dataset is a directory; drop the .hdf5/.h5 extension")
    if format == "hdf5" and not is_h5:
        raise DatasetError(f"{path}: an HDF5 dataset file needs a .hdf5 or .h5 extension")
    return format


def check_target(path: str, format: str | None = None, overwrite: bool = False) -> str:
    """The format ``save`` would write to ``path``; DatasetError if it would refuse (check before work).

    An existing path is replaced only with ``overwrite`` and only if it holds a dataset of the same
    format (anything else is never deleted); the nearest existing parent directory must be writable.
    """
    kind = _target_format(path, format)
    ancestor = os.path.dirname(os.path.abspath(path))
    while not os.path.isdir(ancestor) and os.path.dirname(ancestor) != ancestor:
        ancestor = os.path.dirname(ancestor)
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise DatasetError(f"{path}: cannot write there ({ancestor} is not writable)")
    if os.path.lexists(path):
        if not overwrite:
            raise DatasetError(f"{path} already exists; choose another path or pass --overwrite")
        try:
            existing = detect_format(path)
        except DatasetError:
            existing = None
        if existing != kind:
            raise DatasetError(f"{path} exists and is not a {kind} dataset; refusing to replace it")
    return kind


def _write_atomically(path: str, overwrite: bool, kind: str, write: Callable[[str], None]) -> None:
    """Run ``write(tmp)`` into a temporary sibling, then rename it to ``path`` (no half-written dataset)."""
    check_target(path, kind, overwrite)
    path = os.path.abspath(path)
    parent = os.path.dirname(path)
    try:
        os.makedirs(parent, exist_ok=True)
        from ..logging import make_temp_dir

        # a minari dataset is this folder, renamed: its mode honours the umask (mkdtemp's is 0700)
        tmp_dir = make_temp_dir(parent, f".{os.path.basename(path)}.tmp-")
    except OSError as e:
        raise DatasetError(f"{path}: cannot write ({e.strerror})") from None
    try:
        target = tmp_dir if kind == "minari" else os.path.join(tmp_dir, os.path.basename(path))
        write(target)
        if os.path.lexists(path):
            shutil.rmtree(path) if os.path.isdir(path) else os.remove(path)
        os.replace(target, path)
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)


def minari_dataset_id(path: str) -> str:
    """Minari id recorded for a directory: its name if it is ``name-v<N>``, else ``name-v0``."""
    name = os.path.basename(os.path.abspath(path))
    return name if _MINARI_ID.match(name) else re.sub(r"[^-_\w]", "_", name) + "-v0"


def _box(shape: tuple, low: float, high: float) -> str:
    """A float32 gymnasium Box as minari serialises it (``minari.serialization.serialize_space``)."""
    n = int(np.prod(shape))
    return json.dumps(
        {"type": "Box", "dtype": "float32", "shape": list(shape), "low": [low] * n, "high": [high] * n}
    )


def _save_minari(target: str, ds: Dataset, meta: dict[str, Any], meta_json: str, where: str) -> None:
    """Minari's hdf5-storage layout, written directly with h5py.

    Same files, keys, attributes and metadata fields as ``MinariStorage.new`` + ``update_episodes``
    write (minari's own reader is checked against it in tests/test_datasets.py), but several times
    faster for the tens of thousands of short episodes of an early training stream.
    """
    import h5py

    end = ds.terminated | ds.truncated
    jump = np.any(ds.obs[1:] != ds.next_obs[:-1], axis=-1) & ~end[:-1]
    if jump.any():
        row = int(np.argmax(jump))
        raise DatasetError(
            f"{where}: next_obs[{row}] differs from obs[{row + 1}] inside an episode; a Minari episode "
            "stores one observation sequence, so this dataset can be written exactly only as .hdf5"
        )
    data_dir = os.path.join(target, MINARI_DATA)
    os.makedirs(data_dir)
    starts, ends = episode_bounds(ds.terminated, ds.truncated)
    with h5py.File(
        os.path.join(data_dir, MINARI_FILE), "w", libver=("v110", "latest"), track_order=True
    ) as f:
        for i, (s, e) in enumerate(zip(starts, ends)):
            group = f.create_group(f"episode_{i}")
            group.attrs["id"] = i
            group.attrs["total_steps"] = e - s + 1
            group.create_dataset(
                "observations", data=np.concatenate([ds.obs[s : e + 1], ds.next_obs[e : e + 1]])
            )
            group.create_dataset("actions", data=ds.action[s : e + 1])
            group.create_dataset("rewards", data=ds.reward[s : e + 1])
            group.create_dataset("terminations", data=ds.terminated[s : e + 1])
            group.create_dataset("truncations", data=ds.truncated[s : e + 1])
            if ds.continuation is not None:
                group.attrs[MINARI_CONTINUATION] = np.float32(ds.continuation[e])
    in_unit_box = ds.action.min() >= -1 and ds.action.max() <= 1
    generator = meta.get("generator", {}) if isinstance(meta.get("generator"), dict) else {}
    metadata = {
        "total_episodes": len(ends),
        "total_steps": ds.size,
        "data_format": "hdf5",
        "jpeg_encoding": False,
        "observation_space": _box(ds.obs.shape[1:], -np.inf, np.inf),
        "action_space": _box(ds.action.shape[1:], *((-1.0, 1.0) if in_unit_box else (-np.inf, np.inf))),
        "dataset_id": minari_dataset_id(where),
        "minari_version": MINARI_VERSION,
        "algorithm_name": str(generator.get("algo", "unknown")),
        "description": f"mjxrl {meta.get('kind', 'offline')} dataset of {meta.get('env', 'an env')}",
        "dataset_size": round(os.path.getsize(os.path.join(data_dir, MINARI_FILE)) / 1e6, 1),
        "mjxrl_format": {"version": FORMAT_VERSION, "first_timestep": int(ds.timestep[0])},
        "mjxrl": json.loads(meta_json),
    }
    with open(os.path.join(data_dir, MINARI_META), "w") as f:
        json.dump(metadata, f)


def _save_hdf5(target: str, ds: Dataset, meta: dict[str, Any], meta_json: str) -> None:
    import h5py

    with h5py.File(target, "w") as f:
        for field, key in D4RL_KEYS.items():
            f.create_dataset(key, data=getattr(ds, field))
        f.create_dataset(D4RL_TIMESTEPS, data=ds.timestep)
        if ds.continuation is not None:
            f.create_dataset(D4RL_CONTINUATIONS, data=ds.continuation)
        f.attrs["mjxrl_format"] = FORMAT_VERSION
        f.attrs["metadata"] = meta_json
        f.attrs["env"] = str(meta.get("env", ""))


def save(
    path: str, dataset: Dataset, meta: dict[str, Any], format: str | None = None, overwrite: bool = False
) -> str:
    """Write ``dataset`` and its JSON-safe ``meta`` to ``path``; returns the absolute path.

    ``format``: ``"minari"`` (a directory) or ``"hdf5"`` (a .hdf5/.h5 file); None follows the path's
    extension. The dataset is validated first (``check``); nothing is left behind on failure.
    """
    kind = check_target(path, format, overwrite)
    ds = check(dataset, f"dataset for {path}")
    meta_json = _check_meta(meta, path)
    if kind == "minari":
        _write_atomically(path, overwrite, kind, lambda t: _save_minari(t, ds, meta, meta_json, path))
    else:
        _write_atomically(path, overwrite, kind, lambda t: _save_hdf5(t, ds, meta, meta_json))
    return os.path.abspath(path)


def _read(where: str, node: Any, key: str) -> np.ndarray:
    import h5py

    item = node.get(key)
    if item is None:
        raise DatasetError(f"{where}: missing key '{key}'; expected {_expected(node)}")
    if not isinstance(item, h5py.Dataset):
        raise DatasetError(
            f"{where}: '{key}' is a group; expected an array (dict/tuple spaces are unsupported)"
        )
    if item.dtype.kind not in "biuf":
        raise DatasetError(f"{where}: '{key}' has dtype {item.dtype}; expected numbers")
    return item[()]


def _expected(node: Any) -> str:
    if "observations" in node and "actions" in node and "next_observations" not in node:
        return "the Minari episode keys observations, actions, rewards, terminations, truncations"
    return "the D4RL keys " + ", ".join(D4RL_KEYS.values())


def _open_hdf5(path: str):
    import h5py

    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"{path}: cannot be read as HDF5 ({e})") from None


def _load_hdf5(path: str) -> tuple[Dataset, dict[str, Any]]:
    with _open_hdf5(path) as f:
        arrays = {field: _read(path, f, key) for field, key in D4RL_KEYS.items()}
        timestep = _read(path, f, D4RL_TIMESTEPS) if D4RL_TIMESTEPS in f else None
        continuation = _read(path, f, D4RL_CONTINUATIONS) if D4RL_CONTINUATIONS in f else None
        raw_meta = f.attrs.get("metadata")
    meta = {}
    if raw_meta is not None:
        try:
            meta = json.loads(raw_meta if isinstance(raw_meta, str) else bytes(raw_meta).decode())
        except (ValueError, TypeError, UnicodeDecodeError) as e:
            raise DatasetError(f"{path}: attribute 'metadata' is not valid JSON ({e})") from None
        if not isinstance(meta, dict):
            raise DatasetError(f"{path}: attribute 'metadata' is not a JSON object")
    names = {**D4RL_KEYS, "timestep": D4RL_TIMESTEPS, "continuation": D4RL_CONTINUATIONS}
    return check(Dataset(**arrays, timestep=timestep, continuation=continuation), path, names), meta


def _minari_dir(path: str) -> str:
    """The directory holding metadata.json and main_data.hdf5 of a Minari dataset at ``path``."""
    if os.path.isfile(path):
        return os.path.dirname(os.path.abspath(path))
    data = os.path.join(path, MINARI_DATA)
    return data if os.path.isdir(data) else path


def _minari_metadata(data_dir: str) -> dict[str, Any]:
    file = os.path.join(data_dir, MINARI_META)
    try:
        with open(file) as f:
            raw = json.load(f)
    except OSError as e:
        raise DatasetError(f"{file}: cannot be read ({e.strerror})") from None
    except ValueError as e:
        raise DatasetError(f"{file}: not valid JSON ({e})") from None
    if not isinstance(raw, dict):
        raise DatasetError(f"{file}: expected a JSON object (Minari metadata)")
    if raw.get("data_format", "hdf5") != "hdf5":
        raise DatasetError(
            f"{file}: data_format {raw.get('data_format')!r}; only Minari's hdf5 storage is read"
        )
    if not isinstance(raw.get("total_episodes"), int) or raw["total_episodes"] < 1:
        raise DatasetError(f"{file}: 'total_episodes' is {raw.get('total_episodes')!r}; expected an int >= 1")
    return raw


def _load_minari(path: str) -> tuple[Dataset, dict[str, Any]]:
    data_dir = _minari_dir(path)
    metadata = _minari_metadata(data_dir)
    file = os.path.join(data_dir, MINARI_FILE)
    if not os.path.isfile(file):
        raise DatasetError(
            f"{file}: missing; a Minari dataset keeps its episodes in {MINARI_DATA}/{MINARI_FILE}"
        )
    cols: dict[str, list[np.ndarray]] = {f: [] for f in D4RL_KEYS}
    continuations: list[np.ndarray] = []
    with _open_hdf5(file) as f:
        for i in range(metadata["total_episodes"]):
            name = f"episode_{i}"
            if name not in f:
                raise DatasetError(
                    f"{file}: missing group '{name}'; metadata.json lists "
                    f"{metadata['total_episodes']} episodes"
                )
            ep, where = f[name], f"{file} ({name})"
            obs = _read(where, ep, "observations")
            act = _read(where, ep, "actions")
            steps = act.shape[0] if act.ndim else 0
            if steps < 1 or obs.ndim != 2 or obs.shape[0] != steps + 1:
                raise DatasetError(
                    f"{where}: 'observations' has shape {list(obs.shape)} for {steps} actions; expected "
                    f"[{steps + 1}, obs_dim] (one more row than actions: the final observation)"
                )
            flags = {}
            for key in ("rewards", "terminations", "truncations"):
                x = _read(where, ep, key)
                if x.shape != (steps,):
                    raise DatasetError(f"{where}: '{key}' has shape {list(x.shape)}; expected [{steps}]")
                flags[key] = x
            term = _flag(where, "terminations", flags["terminations"])
            trunc = _flag(where, "truncations", flags["truncations"])
            if term[:-1].any() or trunc[:-1].any():
                raise DatasetError(
                    f"{where}: a termination/truncation before the last step; expected one episode"
                )
            if not (term[-1] or trunc[-1]):  # a collection cut without a flag
                trunc = trunc.copy()
                trunc[-1] = True
            for field, x in (
                ("obs", obs[:-1]),
                ("next_obs", obs[1:]),
                ("action", act),
                ("reward", flags["rewards"]),
                ("terminated", term),
                ("truncated", trunc),
            ):
                cols[field].append(x)
            value = ep.attrs.get(MINARI_CONTINUATION)
            if i and (value is not None) != bool(continuations):
                has, other = ("has", "lacks") if value is not None else ("lacks", "has")
                raise DatasetError(
                    f"{where}: {has} the attribute '{MINARI_CONTINUATION}' that episode_0 {other}; "
                    "expected it on every episode or on none"
                )
            if value is not None:
                value = np.asarray(value)
                if value.shape != () or value.dtype.kind not in "iuf" or not np.isfinite(value):
                    raise DatasetError(
                        f"{where}: attribute '{MINARI_CONTINUATION}' is {value!r}; expected a finite number"
                    )
                continuations.append(np.full(steps, value, np.float32))
    try:
        arrays = {k: np.concatenate(v) for k, v in cols.items()}
    except ValueError as e:
        raise DatasetError(f"{file}: episodes differ in observation or action size ({e})") from None
    fmt = metadata.get("mjxrl_format") if isinstance(metadata.get("mjxrl_format"), dict) else {}
    first = int(fmt.get("first_timestep", 0))
    timestep = derive_timestep(arrays["terminated"], arrays["truncated"], first)
    names = {
        "obs": "observations",
        "next_obs": "observations",
        "action": "actions",
        "reward": "rewards",
        "terminated": "terminations",
        "truncated": "truncations",
    }
    continuation = np.concatenate(continuations) if continuations else None
    names["continuation"] = MINARI_CONTINUATION
    ds = check(Dataset(**arrays, timestep=timestep, continuation=continuation), file, names)
    if isinstance(metadata.get("mjxrl"), dict):
        meta = metadata["mjxrl"]
    else:  # a dataset written by another tool: keep minari's own description
        keep = ("dataset_id", "algorithm_name", "description", "env_spec", "minari_version")
        meta = {"minari": {k: metadata[k] for k in keep if k in metadata}}
    return ds, meta


def load(path: str) -> tuple[Dataset, dict[str, Any]]:
    """``(dataset, meta)`` from a Minari directory or a D4RL-layout HDF5 file (format from the path)."""
    kind = detect_format(path)
    return _load_minari(path) if kind == "minari" else _load_hdf5(path)


def info(path: str) -> dict[str, Any]:
    """Summary of the dataset at ``path``: format, sizes, episodes, flags, returns, env, generator."""
    ds, meta = load(path)
    starts, ends = episode_bounds(ds.terminated, ds.truncated)
    returns = np.add.reduceat(ds.reward.astype(np.float64), starts)
    gen = meta.get("generator") if isinstance(meta.get("generator"), dict) else {}
    return {
        "path": os.path.abspath(path),
        "format": detect_format(path),
        "transitions": ds.size,
        "episodes": len(ends),
        "terminated": int(ds.terminated.sum()),
        "truncated": int(ds.truncated.sum()),
        "obs_dim": int(ds.obs.shape[1]),
        "action_dim": int(ds.action.shape[1]),
        "episode_length_mean": float(np.mean(ends - starts + 1)),
        "reward_mean": float(ds.reward.mean()),
        "episode_return_mean": float(returns.mean()),
        "env": meta.get("env"),
        "kind": meta.get("kind"),
        "generator": {
            k: gen[k] for k in ("algo", "sigma", "seed", "source_run", "checkpoint_step") if k in gen
        },
        "policy_return_mean": meta.get("policy_return_mean"),
        "policy_episodes": meta.get("policy_episodes"),
        "oracle_continuations": ds.continuation is not None,
        "oracle": meta.get("oracle"),
        "versions": meta.get("versions"),
        **({"minari": meta["minari"]} if "minari" in meta else {}),
    }


def convert(src: str, dst: str, overwrite: bool = False) -> str:
    """Copy the dataset at ``src`` into ``dst``'s format (Minari <-> HDF5), metadata included."""
    ds, meta = load(src)
    return save(dst, ds, meta, overwrite=overwrite)
