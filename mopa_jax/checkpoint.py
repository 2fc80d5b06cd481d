"""Checkpoints of a training run: a pytree of arrays in a NumPy `.npz` plus a JSON `meta` file.

The tree (agent state with its optimiser states, the replay buffer, the PRNG key) is flattened
with `jax.tree_util`; loading needs a template tree of the same structure, which the trainer
builds from the config. Writes go to a temporary folder that replaces the old checkpoint with a
rename, so an interruption mid-write never leaves a broken checkpoint.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import jax
import numpy as np

_ARRAYS, _META = "arrays.npz", "meta.json"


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


def load(directory: str | Path, template: Any) -> dict:
    """Read a checkpoint into the structure of `template`; returns {"tree": ..., "meta": ...}."""
    directory = Path(directory)
    if not exists(directory):
        raise FileNotFoundError(f"no checkpoint in {directory}")
    meta = json.loads((directory / _META).read_text())
    leaves, treedef = jax.tree_util.tree_flatten(template)
    with np.load(directory / _ARRAYS) as data:
        stored = [data[f"leaf_{i:05d}"] for i in range(meta["num_leaves"])]
    if len(stored) != len(leaves):
        raise ValueError(f"checkpoint in {directory} has {len(stored)} arrays, the run expects {len(leaves)} "
                         f"(different config?)")
    for i, (a, b) in enumerate(zip(stored, leaves)):
        if a.shape != np.shape(b):
            raise ValueError(f"checkpoint array {i} has shape {a.shape}, the run expects {np.shape(b)}")
    tree = jax.tree_util.tree_unflatten(treedef, [jax.numpy.asarray(a) for a in stored])
    return {"tree": tree, "meta": meta}
