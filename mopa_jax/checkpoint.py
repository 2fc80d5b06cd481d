"""Checkpoints of a training run: a pytree of arrays in a NumPy `.npz` plus a JSON `meta` file.

The tree (agent state with its optimiser states, the replay buffer, the PRNG key) is flattened
with `jax.tree_util`; loading needs a template tree of the same structure, which the trainer
builds from the config. Writes go to a temporary folder that replaces the old checkpoint with a
rename, so an interruption mid-write never leaves a broken checkpoint.
"""

from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path
from typing import Any

import jax
import numpy as np

_ARRAYS, _META = "arrays.npz", "meta.json"


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable or does not fit the run; the message is one line naming the file."""


def save(directory: str | Path, tree: Any, meta: dict | None = None) -> Path:
    """Write `tree` (a pytree of arrays) and `meta` (JSON-serialisable) to `directory`."""
    directory = Path(directory)
    tmp = directory.with_name(directory.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    leaves = jax.tree_util.tree_leaves(jax.device_get(tree))
    np.savez(tmp / _ARRAYS, **{f"leaf_{i:05d}": np.asarray(x) for i, x in enumerate(leaves)})
    (tmp / _META).write_text(json.dumps({"num_leaves": len(leaves), **(meta or {})}, indent=2, default=str))
    old = directory.with_name(directory.name + ".old")
    if directory.exists():
        if old.exists():
            shutil.rmtree(old)
        directory.rename(old)
    tmp.rename(directory)
    if old.exists():
        shutil.rmtree(old)
    return directory


def exists(directory: str | Path) -> bool:
    return (Path(directory) / _META).exists()


def read_meta(directory: str | Path) -> dict:
    """The `meta` dict of the checkpoint in `directory` (without reading its arrays)."""
    path = Path(directory) / _META
    if not path.exists():
        raise CheckpointError(f"no checkpoint in {directory} ({_META} missing)")
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(f"cannot read {path}: {err}") from err
    if not isinstance(meta, dict) or not isinstance(meta.get("num_leaves"), int):
        raise CheckpointError(f"{path} is not a checkpoint's meta file (no num_leaves)")
    return meta


def load(directory: str | Path, template: Any) -> dict:
    """Read a checkpoint into the structure of `template`; returns {"tree": ..., "meta": ...}.

    `template` may hold arrays or `jax.ShapeDtypeStruct`s. Raises `CheckpointError` (one line, naming
    the file or the first array whose shape or dtype differs) if the checkpoint does not fit it.
    """
    directory = Path(directory)
    meta = read_meta(directory)
    paths, treedef = jax.tree_util.tree_flatten_with_path(template)
    if meta["num_leaves"] != len(paths):
        raise CheckpointError(f"checkpoint in {directory} has {meta['num_leaves']} arrays, the run expects "
                              f"{len(paths)} (written by another algorithm or config?)")
    try:
        with np.load(directory / _ARRAYS) as data:
            stored = [data[f"leaf_{i:05d}"] for i in range(meta["num_leaves"])]
    except (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile) as err:
        raise CheckpointError(f"cannot read {directory / _ARRAYS}: {type(err).__name__}: {err}") from err
    for a, (path, b) in zip(stored, paths):
        name = jax.tree_util.keystr(path, simple=True, separator=".")
        want = np.dtype(b.dtype) if hasattr(b, "dtype") else np.asarray(b).dtype
        if a.shape != tuple(np.shape(b)) or a.dtype != want:
            raise CheckpointError(f"checkpoint in {directory}: {name} is {a.dtype}{list(a.shape)}, the run expects "
                                  f"{want}{list(np.shape(b))} (written by another config?)")
    tree = jax.tree_util.tree_unflatten(treedef, [jax.numpy.asarray(a) for a in stored])
    return {"tree": tree, "meta": meta}
