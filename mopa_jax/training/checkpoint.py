"""Checkpoints of a training run: pytrees of arrays saved with orbax-checkpoint, each with a JSON `meta`, the
last `keep` of them kept.

A checkpoint folder holds `meta.json` (the newest checkpoint's meta: the run's counters and config, and which
arrays folder is current) and, per kept checkpoint, an `arrays-<ns>/` folder written by
`orbax.checkpoint.StandardCheckpointHandler` (OCDBT/TensorStore) beside its own `arrays-<ns>.json` (its meta,
with the size of every file orbax wrote). The tree (agent state with its optimiser states, the replay buffer,
the PRNG key) is flattened with `jax.tree_util` into a dict keyed by each leaf's path; loading needs a template
tree of the same structure, which the trainer builds from the config, and restores every array with the
template's sharding, so a run saved on N devices resumes on M.

A save is synchronous and commits in three atomic steps: orbax writes the new arrays folder under a temporary
name and renames it when complete, then its `arrays-<ns>.json` is written, then `meta.json` is replaced
(`os.replace`) to point at it, and only then are checkpoints beyond the newest `keep` removed (orbax's
`CheckpointManager(max_to_keep=...)` policy, on this layout). An interruption at any point leaves the previous
checkpoints loadable. `load` reads the newest checkpoint that `meta.json` names and, if that one cannot be read
(a file missing or of another size than saved, data TensorStore refuses: a b-tree node or a zstd frame that
fails its check), the next older one; `Restored.skipped` says which were passed over and why. Checkpoints of the
older `arrays.npz` format are refused with a `CheckpointError`.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import mmap
import os
import re
import shutil
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import jax
import numpy as np

from mopa_jax.paths import absolute

_META, _OLD_ARRAYS, _PREFIX = "meta.json", "arrays.npz", "arrays-"
_FORMAT = "orbax-checkpoint"
_INFO = "checkpoint"  # the key of meta.json that describes the arrays; the rest is the caller's meta
_COMPLETE = re.compile(rf"^{_PREFIX}(\d+)$")  # a committed arrays folder (orbax renames its temp folder to it)


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable or does not fit the run; the message is one line naming the file."""


@dataclass
class Skipped:
    """A checkpoint `load` passed over: its arrays folder, why it could not be read, and its meta (None if its
    meta file could not be read either)."""

    path: Path
    reason: str
    meta: dict | None = None


@dataclass
class Restored:
    """What `load` read: the tree, the meta and arrays folder of the checkpoint it came from, and the newer
    checkpoints it could not read (newest first; empty when the newest was read)."""

    tree: Any
    meta: dict
    path: Path
    skipped: list[Skipped] = field(default_factory=list)

    def __getitem__(self, key: str) -> Any:  # restored["tree"], restored["meta"], as before
        return getattr(self, key)


def _checkpointer():
    """(the orbax.checkpoint module, a synchronous Checkpointer of pytrees, its handler): use the checkpointer in a
    `with` block."""
    import orbax.checkpoint as ocp  # imported on first use: 1-3 s (TensorStore), only for runs that save

    handler = ocp.StandardCheckpointHandler()
    return ocp, ocp.Checkpointer(handler), handler


class _DrainingLoop(asyncio.SelectorEventLoop):
    """An event loop for orbax's reads that lets the reads orbax abandons end quietly.

    orbax runs each metadata read and restore on a fresh loop (`orbax.checkpoint._src.asyncio_utils.run_sync`)
    and closes it as soon as the first array read fails, while TensorStore is still reading the others; each of
    those then completes into the closed loop (`loop.call_soon_threadsafe` from a TensorStore thread), which
    raises there, and TensorStore prints a `RuntimeError: Event loop is closed` traceback for it (dozens for a
    damaged replay), or asyncio logs "Task exception was never retrieved" with the abandoned task's traceback.
    This loop waits for its unfinished tasks before it closes (their errors collected), drops what completes
    after it closed (nothing waits for it), and does not log the errors of the tasks orbax abandoned (the first
    error is the one `load` reports)."""

    def close(self) -> None:
        if not self.is_closed() and not self.is_running():
            pending = [task for task in asyncio.all_tasks(self) if not task.done()]
            if pending:
                self.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
        super().close()

    def call_soon_threadsafe(self, callback, *args, context=None):
        try:
            return super().call_soon_threadsafe(callback, *args, context=context)
        except RuntimeError:
            if self.is_closed():  # an abandoned read completing late
                return None
            raise

    def default_exception_handler(self, context: dict) -> None:
        if context.get("message") == "Task exception was never retrieved":
            return
        super().default_exception_handler(context)


class _DrainingPolicy(asyncio.DefaultEventLoopPolicy):
    def new_event_loop(self) -> asyncio.AbstractEventLoop:
        return _DrainingLoop()


@contextlib.contextmanager
def _draining_loops() -> Iterator[None]:
    """Inside the block, new asyncio loops (orbax's) finish their tasks before they close (`_DrainingLoop`)."""
    previous = asyncio.get_event_loop_policy()
    asyncio.set_event_loop_policy(_DrainingPolicy())
    try:
        yield
    finally:
        asyncio.set_event_loop_policy(previous)


def _one_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}"


def _reason(err: BaseException, arrays: Path) -> str:
    """What a failed orbax read says is wrong, in one line: the innermost TensorStore status of the exception's
    chain, without TensorStore's spec and with the arrays folder's own path left out."""
    chain, seen = [err], {id(err)}
    while (nxt := chain[-1].__cause__ or chain[-1].__context__) is not None and id(nxt) not in seen:
        chain.append(nxt)
        seen.add(id(nxt))
    statuses = [e for e in chain if re.match(r"^[A-Z_]{4,}: ", str(e))]  # "DATA_LOSS: ...", "OUT_OF_RANGE: ..."
    text = _one_line(statuses[-1] if statuses else err)
    text = re.sub(r" \[tensorstore_spec='.*", "", text)
    text = text.replace(f' in OCDBT database at local file "{arrays}/"', "").replace(f"{arrays}/", "")
    return text if len(text) <= 400 else text[:397] + "..."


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


def _checksums() -> dict[str, Callable[[Any], int]]:
    """{name: function(buffer) -> int} of the file checksums this process can compute, the preferred first:
    CRC-32C where google-crc32c's C extension is installed (~10 GB/s: ~20 ms for a 1M-transition replay), and
    zlib's CRC-32."""
    found: dict[str, Callable[[Any], int]] = {}
    try:
        import google_crc32c

        if google_crc32c.implementation == "c":
            found["crc32c"] = google_crc32c.value
    except ImportError:
        pass
    return {**found, "crc32": zlib.crc32}


def _file_sums(arrays: Path, algorithm: str) -> dict[str, list]:
    """{path relative to `arrays`: [size in bytes, `algorithm` checksum (None if this process lacks it)]} of every
    file orbax wrote (~20 files; read through mmap: from the page cache right after a save)."""
    function = _checksums().get(algorithm)
    sums = {}
    for path in sorted(arrays.rglob("*")):
        if path.is_file():
            size, checksum = path.stat().st_size, None
            if function is not None:
                if size == 0:
                    checksum = function(b"")
                else:
                    with path.open("rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
                        checksum = function(data)
            sums[str(path.relative_to(arrays))] = [size, checksum]
    return sums


def _sidecar(arrays: Path) -> Path:
    """The meta file of the checkpoint whose arrays folder is `arrays`."""
    return arrays.with_name(arrays.name + ".json")


def _ns(name: str) -> int:
    match = _COMPLETE.match(name)
    return int(match.group(1)) if match else -1


def save(directory: str | Path, tree: Any, meta: dict | None = None, keep: int = 2) -> Path:
    """Write `tree` (a pytree of arrays) and `meta` (JSON-serialisable) to `directory` (relative to the working
    directory unless absolute) as its newest checkpoint, and remove those beyond the newest `keep` (>= 1)."""
    if keep < 1:
        raise ValueError(f"keep must be >= 1, got {keep}")
    directory = absolute(directory)
    meta = dict(meta or {})
    if _INFO in meta:
        raise ValueError(f"meta key {_INFO!r} is reserved for the checkpoint's own description")
    names, leaves, _ = _flatten(tree)
    ocp, checkpointer, _ = _checkpointer()
    directory.mkdir(parents=True, exist_ok=True)
    arrays = directory / f"{_PREFIX}{time.time_ns()}"
    flat = {name: leaf if isinstance(leaf, jax.Array) else np.asarray(leaf) for name, leaf in zip(names, leaves)}
    with checkpointer:  # synchronous; atomic: orbax writes a temp folder and renames it when complete
        checkpointer.save(arrays, args=ocp.args.StandardSave(flat))
    _keep_previous(directory)
    algorithm = next(iter(_checksums()))
    info = {"format": _FORMAT, "arrays": arrays.name, "num_leaves": len(leaves), "checksum": algorithm,
            "files": _file_sums(arrays, algorithm)}
    _write_json(_sidecar(arrays), {_INFO: info, **meta})
    _write_json(directory / _META, {_INFO: info, **meta})
    _prune(directory, keep)
    return directory


def _keep_previous(directory: Path) -> None:
    """Give the checkpoint that meta.json names its own meta file if it has none (one written before checkpoints
    had them), so that it stays a fallback once meta.json names the new one."""
    try:
        meta = read_meta(directory)
    except CheckpointError:
        return
    arrays = directory / meta[_INFO]["arrays"]
    if arrays.is_dir() and not _sidecar(arrays).exists():
        _write_json(_sidecar(arrays), meta)


def _prune(directory: Path, keep: int) -> None:
    """Remove the checkpoints beyond the newest `keep` that meta.json's one heads, what interrupted saves left
    (orbax temp folders, arrays folders without their meta file or newer than meta.json's) and the npz format."""
    kept = {path.name for path in _candidates(directory)[:keep]}
    kept |= {_sidecar(directory / name).name for name in kept}
    for stale in directory.iterdir():
        if stale.name == _OLD_ARRAYS or (stale.name.startswith(_PREFIX) and stale.name not in kept):
            shutil.rmtree(stale) if stale.is_dir() else stale.unlink()


def _candidates(directory: Path) -> list[Path]:
    """The arrays folders of the checkpoints in `directory`, newest first: the one meta.json names, then the
    older ones that have their own meta file (none newer than meta.json's: a save interrupted before it replaced
    meta.json is not read, until a later save makes it an older one)."""
    try:
        newest = directory / read_meta(directory)[_INFO]["arrays"]
    except CheckpointError:
        return []
    older = sorted((directory / p.name[: -len(".json")] for p in directory.glob(f"{_PREFIX}*.json")
                    if 0 <= _ns(p.name[: -len(".json")]) < _ns(newest.name)), key=lambda p: _ns(p.name), reverse=True)
    return [newest] + older


def exists(directory: str | Path) -> bool:
    return (absolute(directory) / _META).exists()


def _read_meta_file(path: Path, directory: Path | str) -> dict:
    if not path.exists():
        raise CheckpointError(f"no checkpoint in {directory} ({path.name} missing)")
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


def read_meta(directory: str | Path) -> dict:
    """The `meta` dict of the newest checkpoint in `directory` (without reading its arrays); its "checkpoint"
    entry names the arrays folder."""
    return _read_meta_file(absolute(directory) / _META, directory)


def list_checkpoints(directory: str | Path) -> list[tuple[Path, dict | None]]:
    """(arrays folder, meta or None where its meta file cannot be read) of each checkpoint in `directory`, newest
    first (empty if meta.json is missing or unreadable)."""
    directory = absolute(directory)
    out = []
    for i, arrays in enumerate(_candidates(directory)):
        try:
            out.append((arrays, read_meta(directory) if i == 0 else _read_meta_file(_sidecar(arrays), directory)))
        except CheckpointError:
            out.append((arrays, None))
    return out


def _target(leaf: Any) -> Any:
    """What orbax restores `leaf` of the template as: a NumPy array for a NumPy leaf, else a jax.Array placed
    with the leaf's sharding (the default device where it has none)."""
    if isinstance(leaf, (np.ndarray, np.generic, int, float, bool)):
        return np.zeros(np.shape(leaf), np.asarray(leaf).dtype)
    sharding = getattr(leaf, "sharding", None) or jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.ShapeDtypeStruct(np.shape(leaf), leaf.dtype, sharding=sharding)


def load(directory: str | Path, template: Any, partial: bool = False) -> Restored:
    """Read the newest readable checkpoint in `directory` into the structure of `template`.

    `template` may hold arrays or `jax.ShapeDtypeStruct`s; each array is restored with the sharding of its
    template leaf. With `partial`, `template` holds some of the saved subtrees (e.g. the agent alone) and only
    their arrays are read. A checkpoint that cannot be read or does not fit is passed over for the next older
    one (`Restored.skipped`). Raises `CheckpointError` (one line, naming each checkpoint's file or first array
    whose name, shape or dtype differs) if none can be read, or there is none.
    """
    directory = absolute(directory)
    read_meta(directory)  # a missing / unreadable / old-format meta.json: its own error
    if (directory / _OLD_ARRAYS).exists():
        raise CheckpointError(f"cannot read {directory / _OLD_ARRAYS}: the npz format of older mopa_jax versions; "
                              f"this version reads only orbax checkpoints: start a new run")
    names, leaves, treedef = _flatten(template)
    skipped: list[Skipped] = []
    for arrays, meta in list_checkpoints(directory):
        try:
            if meta is None:  # raises the reason
                _read_meta_file(_sidecar(arrays), directory)
            restored = _load_one(directory, arrays, meta, dict(zip(names, leaves)), partial)
        except CheckpointError as err:
            skipped.append(Skipped(arrays, str(err), meta))
            continue
        return Restored(jax.tree_util.tree_unflatten(treedef, [restored[name] for name in names]), meta, arrays,
                        skipped)
    if len(skipped) == 1:
        raise CheckpointError(skipped[0].reason)
    raise CheckpointError(f"no readable checkpoint in {directory}: " + "; ".join(s.reason for s in skipped))


def _load_one(directory: Path, arrays: Path, meta: dict, template: dict[str, Any], partial: bool) -> dict[str, Any]:
    """The arrays of one checkpoint (arrays folder `arrays`, its meta `meta`), after checking that its files are
    all there at their saved sizes and that it fits `template`."""
    info = meta[_INFO]
    if not partial and info["num_leaves"] != len(template):
        raise CheckpointError(f"checkpoint in {directory} has {info['num_leaves']} arrays, the run expects "
                              f"{len(template)} (written by another algorithm or config?)")
    if not arrays.is_dir():
        raise CheckpointError(f"cannot read {arrays}: the arrays folder that its meta file names is missing")
    saved = info.get("files")
    if isinstance(saved, dict):  # checkpoints written before the file list have none
        have = _file_sums(arrays, str(info.get("checksum")))
        for name, (size, checksum) in saved.items():
            if name not in have:
                raise CheckpointError(f"cannot read {arrays}: file {name} is missing")
            if have[name][0] != size:
                raise CheckpointError(f"cannot read {arrays}: file {name} is {have[name][0]} bytes, {size} when "
                                      f"saved (truncated or overwritten)")
            if None not in (checksum, have[name][1]) and have[name][1] != checksum:
                raise CheckpointError(f"cannot read {arrays}: file {name} fails its {info['checksum']} checksum "
                                      f"(its bytes changed since the save)")
    ocp, checkpointer, handler = _checkpointer()
    with checkpointer, _draining_loops():
        return _restore(ocp, checkpointer, handler, directory, arrays, template, partial)


def _restore(ocp, checkpointer, handler, directory: Path, arrays: Path, template: dict[str, Any],
             partial: bool = False) -> dict[str, Any]:
    """The arrays in `arrays` with the names, shapes, dtypes and shardings of `template`'s leaves, after
    checking that they fit."""
    try:  # the handler's own read: Checkpointer.metadata logs a warning and returns None in place of the error
        stored = handler.metadata(arrays).tree
    except Exception as err:  # orbax raises many kinds (ValueError, FileNotFoundError, TensorStore errors)
        raise CheckpointError(f"cannot read {arrays}: {_reason(err, arrays)}") from err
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
        if partial:  # the pytree handler reads the named arrays alone (the standard one wants them all)
            restore_args = {name: ocp.ArrayRestoreArgs(sharding=t.sharding) if isinstance(t, jax.ShapeDtypeStruct)
                            else ocp.RestoreArgs(restore_type=np.ndarray) for name, t in target.items()}
            with ocp.Checkpointer(ocp.PyTreeCheckpointHandler()) as reader:
                return reader.restore(arrays, args=ocp.args.PyTreeRestore(target, restore_args=restore_args,
                                                                         partial_restore=True))
        return checkpointer.restore(arrays, args=ocp.args.StandardRestore(target))
    except Exception as err:  # a truncated or corrupt TensorStore file
        raise CheckpointError(f"cannot read {arrays}: {_reason(err, arrays)}") from err
