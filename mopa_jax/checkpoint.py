"""Checkpoints of a training run: a pytree of arrays saved with orbax-checkpoint plus a JSON `meta` file.

A checkpoint folder holds `meta.json` (the run's counters and config, and which arrays folder is current)
and one `arrays-<ns>/` folder written by `orbax.checkpoint.StandardCheckpointHandler` (OCDBT/TensorStore).
The tree (agent state with its optimiser states, the replay buffer, the PRNG key) is flattened with
`jax.tree_util` into a dict keyed by each leaf's path; loading needs a template tree of the same structure,
which the trainer builds from the config, and restores every array with the template's sharding, so a
run saved on N devices resumes on M.

A save is synchronous and commits in two atomic steps: orbax writes the new arrays folder under a
temporary name and renames it when complete, then `meta.json` is replaced (`os.replace`) to point at it,
and only then are older arrays folders removed. An interruption at any point leaves the previous
checkpoint loadable. Checkpoints of the older `arrays.npz` format are refused with a `CheckpointError`.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from mopa_jax.paths import absolute

_META, _OLD_ARRAYS, _PREFIX = "meta.json", "arrays.npz", "arrays-"
_FORMAT = "orbax-checkpoint"
_INFO = "checkpoint"  # the key of meta.json that describes the arrays; the rest is the caller's meta


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable or does not fit the run; the message is one line naming the file."""


def _checkpointer():
    """(the orbax.checkpoint module, a synchronous Checkpointer of pytrees): use it in a `with` block."""
    import orbax.checkpoint as ocp  # imported on first use: 1-3 s (TensorStore), only for runs that save

    return ocp, ocp.Checkpointer(ocp.StandardCheckpointHandler())


def _one_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}"


def _flatten(tree: Any) -> tuple[list[str], list[Any], Any]:
    """(leaf names, leaves, treedef); names are the leaves' paths ("sac.actor.params.kernel")."""
    paths, treedef = jax.tree_util.tree_flatten_with_path(tree)
    names = [jax.tree_util.keystr(path, simple=True, separator=".") or "leaf" for path, _ in paths]
    if len(set(names)) != len(names):
        raise ValueError(f"checkpoint leaves with the same path name: {sorted(n for n in names if names.count(n) > 1)}")
    return names, [leaf for _, leaf in paths], treedef


def _write_json(path: Path, data: dict) -> None:
    """Write `data` to `path` atomically (a temporary file, fsynced, then renamed over it)."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w") as f:
        f.write(json.dumps(data, indent=2, default=str))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save(directory: str | Path, tree: Any, meta: dict | None = None) -> Path:
    """Write `tree` (a pytree of arrays) and `meta` (JSON-serialisable) to `directory` (relative to the working
    directory unless absolute), replacing its checkpoint."""
    directory = absolute(directory)
    meta = dict(meta or {})
    if _INFO in meta:
        raise ValueError(f"meta key {_INFO!r} is reserved for the checkpoint's own description")
    names, leaves, _ = _flatten(tree)
    ocp, checkpointer = _checkpointer()
    directory.mkdir(parents=True, exist_ok=True)
    arrays = f"{_PREFIX}{time.time_ns()}"
    flat = {name: leaf if isinstance(leaf, jax.Array) else np.asarray(leaf) for name, leaf in zip(names, leaves)}
    with checkpointer:  # synchronous; atomic: orbax writes a temp folder and renames it when complete
        checkpointer.save(directory / arrays, args=ocp.args.StandardSave(flat))
    _write_json(directory / _META, {_INFO: {"format": _FORMAT, "arrays": arrays, "num_leaves": len(leaves)}, **meta})
    for stale in directory.iterdir():  # older arrays, orbax temp dirs of an interrupted save, the npz format
        if stale.name == _OLD_ARRAYS or (stale.name.startswith(_PREFIX) and stale.name != arrays):
            shutil.rmtree(stale) if stale.is_dir() else stale.unlink()
    return directory


def exists(directory: str | Path) -> bool:
    return (absolute(directory) / _META).exists()


def read_meta(directory: str | Path) -> dict:
    """The `meta` dict of the checkpoint in `directory` (without reading its arrays); its "checkpoint" entry
    names the arrays folder."""
    path = absolute(directory) / _META
    if not path.exists():
        raise CheckpointError(f"no checkpoint in {directory} ({_META} missing)")
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(f"cannot read {path}: {err}") from err
    if isinstance(meta, dict) and _INFO not in meta and "num_leaves" in meta:
        raise CheckpointError(f"{path} is the meta file of an npz checkpoint, written by an older mopa_jax; this "
                              f"version reads only orbax checkpoints: start a new run")
    info = meta.get(_INFO) if isinstance(meta, dict) else None
    if not (isinstance(info, dict) and info.get("format") == _FORMAT and isinstance(info.get("arrays"), str)
            and isinstance(info.get("num_leaves"), int)):
        raise CheckpointError(f"{path} is not a checkpoint's meta file (no {_FORMAT} description)")
    return meta


def _target(leaf: Any) -> Any:
    """What orbax restores `leaf` of the template as: a NumPy array for a NumPy leaf, else a jax.Array placed
    with the leaf's sharding (the default device where it has none)."""
    if isinstance(leaf, (np.ndarray, np.generic, int, float, bool)):
        return np.zeros(np.shape(leaf), np.asarray(leaf).dtype)
    sharding = getattr(leaf, "sharding", None) or jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.ShapeDtypeStruct(np.shape(leaf), leaf.dtype, sharding=sharding)


def load(directory: str | Path, template: Any) -> dict:
    """Read a checkpoint into the structure of `template`; returns {"tree": ..., "meta": ...}.

    `template` may hold arrays or `jax.ShapeDtypeStruct`s; each array is restored with the sharding of its
    template leaf. Raises `CheckpointError` (one line, naming the file or the first array whose name, shape
    or dtype differs) if the checkpoint is missing, unreadable or does not fit the template.
    """
    directory = absolute(directory)
    meta = read_meta(directory)
    if (directory / _OLD_ARRAYS).exists():
        raise CheckpointError(f"cannot read {directory / _OLD_ARRAYS}: the npz format of older mopa_jax versions; "
                              f"this version reads only orbax checkpoints: start a new run")
    info, arrays = meta[_INFO], directory / meta[_INFO]["arrays"]
    names, leaves, treedef = _flatten(template)
    if info["num_leaves"] != len(leaves):
        raise CheckpointError(f"checkpoint in {directory} has {info['num_leaves']} arrays, the run expects "
                              f"{len(leaves)} (written by another algorithm or config?)")
    if not arrays.is_dir():
        raise CheckpointError(f"cannot read {arrays}: the arrays folder that {directory / _META} names is missing")
    ocp, checkpointer = _checkpointer()
    with checkpointer:
        restored = _restore(ocp, checkpointer, directory, arrays, dict(zip(names, leaves)))
    return {"tree": jax.tree_util.tree_unflatten(treedef, [restored[name] for name in names]), "meta": meta}


def _restore(ocp, checkpointer, directory: Path, arrays: Path, template: dict[str, Any]) -> dict[str, Any]:
    """The arrays in `arrays` with the names, shapes, dtypes and shardings of `template`'s leaves, after
    checking that they fit."""
    try:
        stored = checkpointer.metadata(arrays).item_metadata.tree
    except Exception as err:  # orbax raises many kinds (ValueError, FileNotFoundError, TensorStore errors)
        raise CheckpointError(f"cannot read {arrays}: {_one_line(err)}") from err
    if not isinstance(stored, dict):
        raise CheckpointError(f"cannot read {arrays}: no orbax array metadata in it")
    for name, leaf in template.items():
        want = np.dtype(leaf.dtype) if hasattr(leaf, "dtype") else np.asarray(leaf).dtype
        if name not in stored:
            raise CheckpointError(f"checkpoint in {directory} has no array {name} (written by another version?)")
        have = stored[name]
        if tuple(have.shape) != tuple(np.shape(leaf)) or np.dtype(have.dtype) != want:
            raise CheckpointError(f"checkpoint in {directory}: {name} is {np.dtype(have.dtype)}{list(have.shape)}, "
                                  f"the run expects {want}{list(np.shape(leaf))} (written by another config?)")
    target = {name: _target(leaf) for name, leaf in template.items()}
    try:
        return checkpointer.restore(arrays, args=ocp.args.StandardRestore(target))
    except Exception as err:  # a truncated or corrupt TensorStore file
        raise CheckpointError(f"cannot read {arrays}: {_one_line(err)}") from err
