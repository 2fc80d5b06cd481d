"""A training run's log dir: the checks before a run starts or continues in it, its owner, and its saved
config.json.

A new run needs an empty (or new) log dir; `--resume` needs the run's config.json and a checkpoint that fits the
config (`train_config.FIXED_ON_RESUME`) and is short of the env-step budget. Every failure is a `TrainingError`
with one line naming the path.

A log dir has one owner: the process that prepared it holds an exclusive `fcntl.flock` on its `LOCK_FILE`
(which names it: PID, host, start time) until `release`, or until it exits, however it ends: the kernel drops
the lock of a killed process. A second trainer or a `--resume` of a live run is refused naming the owner; the
lock file of a process that is gone is taken over with a line saying so.
"""

from __future__ import annotations

import dataclasses
import datetime
import fcntl
import json
import os
import socket
import sys
from pathlib import Path

from mopa_jax.training import checkpoint as ckpt_lib
from mopa_jax.training.train_config import DERIVED, FIXED_ON_RESUME, TrainConfig, fixed_on_resume

LOCK_FILE = "trainer.lock"  # in the log dir: who trains in it (JSON: pid, host, since)
_HELD: dict[Path, int] = {}  # log dir -> the open, flock-ed lock file of this process


class TrainingError(RuntimeError):
    """A run stopped on purpose (NaN losses, bad log dir)."""


def _owner(fd: int) -> str:
    """'PID 123 on host h (since ...)' of the lock file open as `fd` (what it says, if it is not JSON)."""
    os.lseek(fd, 0, os.SEEK_SET)
    text = os.read(fd, 4096).decode(errors="replace").strip()
    try:
        info = json.loads(text)
        return f"PID {info['pid']} on host {info['host']} (since {info['since']})"
    except (ValueError, KeyError, TypeError):
        return repr(text) if text else "an unknown process (empty lock file)"


def _in_use(log_dir: Path, fd: int) -> TrainingError:
    return TrainingError(f"log dir {log_dir} is in use by the trainer of {_owner(fd)}, which holds "
                         f"{log_dir / LOCK_FILE}; wait for it to finish or stop it, or choose another --log-dir")


def refuse_if_owned(log_dir: Path) -> None:
    """Raise `TrainingError` naming the owner if another process holds `log_dir`'s lock (taking nothing)."""
    path = log_dir / LOCK_FILE
    if log_dir in _HELD or not path.exists():
        return
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # released meanwhile, or not ours to read: `claim` says why
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise _in_use(log_dir, fd) from None
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def claim(log_dir: Path) -> None:
    """Make this process the owner of `log_dir` (a no-op if it is already): lock its `LOCK_FILE` and write this
    process into it. Raises `TrainingError` naming the owner if another process holds it; a lock file left by
    a process that is gone (killed: it could not remove it) is taken over with a line on stderr."""
    log_dir = Path(log_dir)
    if log_dir in _HELD:
        return
    path = log_dir / LOCK_FILE
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)  # not inherited by the planner workers (spawned)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            err = _in_use(log_dir, fd)
            os.close(fd)
            raise err from None
        try:  # the file we locked may have been released and removed by its owner since we opened it
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    if os.fstat(fd).st_size:
        print(f"log dir {log_dir}: taking over the lock of the trainer of {_owner(fd)}: it is gone without "
              f"releasing it (killed?)", file=sys.stderr)
    since = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    os.ftruncate(fd, 0)
    os.pwrite(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "since": since}).encode(), 0)
    _HELD[log_dir] = fd


def release(log_dir: str | Path) -> None:
    """End this process's ownership of `log_dir` (if it has it): remove the lock file and unlock it."""
    fd = _HELD.pop(Path(log_dir), None)
    if fd is None:
        return
    try:
        os.unlink(Path(log_dir) / LOCK_FILE)
    except FileNotFoundError:
        pass
    os.close(fd)  # drops the flock


def fallback_line(what: str, restored: ckpt_lib.Restored, action: str = "resuming from",
                  cost: str = "env steps lost") -> str:
    """The one line that says which checkpoints `ckpt_lib.load` passed over and why, which one it read instead
    (`what` `action` it: "--resume" "resuming from") and the env steps between them (`cost`)."""
    def steps(meta: dict | None) -> str:
        try:
            return str(int(meta["counters"]["env_steps"]))
        except (KeyError, TypeError, ValueError):
            return "?"

    have = steps(restored.meta)
    skipped = "; ".join(f"skipped the checkpoint of env step {steps(s.meta)}: {s.reason}" for s in restored.skipped)
    newest = steps(restored.skipped[0].meta) if restored.skipped else have
    lost = f" ({int(newest) - int(have)} {cost})" if "?" not in (newest, have) else ""
    return f"{what}: {skipped}; {action} the previous checkpoint {restored.path} (env step {have}){lost}"


def _write_config(log_dir: Path, config: TrainConfig) -> None:
    """Write config.json (atomically: a crash mid-write leaves the old one); `resume` is saved off. Beside the
    settings, its `derived` section holds what follows from them (`TrainConfig.derived`: the Q bound)."""
    path = log_dir / "config.json"
    tmp = path.with_name(path.name + ".tmp")
    raw = {**json.loads(dataclasses.replace(config, resume=False).to_json()), DERIVED: config.derived()}
    tmp.write_text(json.dumps(raw, indent=2, sort_keys=True))
    os.replace(tmp, path)


def prepare_log_dir(config: TrainConfig) -> TrainConfig:
    """Check the log dir and save the resolved config as its config.json.

    A new run needs an empty (or new) log dir; `--resume` needs the run's config.json and a checkpoint that
    fits the config (the fields of `train_config.FIXED_ON_RESUME`) and is short of the env-step budget; neither
    may be owned by another process (a live run). This process then owns the log dir (`claim`) until `release`.
    Every failure is a `TrainingError` with one line naming the path.
    """
    log_dir = Path(config.log_dir)
    if log_dir.exists() and not log_dir.is_dir():
        raise TrainingError(f"log dir {log_dir} is a file, not a directory; choose another --log-dir")
    if log_dir.is_dir():
        refuse_if_owned(log_dir)
    if config.resume:
        check_resumable(config)
    elif log_dir.exists() and any(p.name != LOCK_FILE for p in log_dir.iterdir()):
        raise TrainingError(f"log dir {log_dir} already holds a run; pass --resume to continue it or choose "
                            f"another --log-dir")
    try:
        log_dir.mkdir(parents=True, exist_ok=True)
        claim(log_dir)
        _write_config(log_dir, config)
    except OSError as err:
        release(log_dir)
        raise TrainingError(f"cannot create or write the log dir {log_dir}: {err.strerror or err}") from err
    return config


def check_resumable(config: TrainConfig) -> dict:
    """The checkpoint meta of the run in `config.log_dir`, after checking that `config` can continue it."""
    log_dir = Path(config.log_dir)
    if not (log_dir / "config.json").is_file():
        raise TrainingError(f"--resume: no run in {log_dir} (no config.json)")
    ckpt_dir = log_dir / "checkpoint"
    if not ckpt_lib.exists(ckpt_dir):
        raise TrainingError(f"--resume: the run in {log_dir} has no checkpoint yet (it stopped before its first one); "
                            f"start a new run in another --log-dir")
    try:
        meta = ckpt_lib.read_meta(ckpt_dir)
        steps = int(meta["counters"]["env_steps"])
    except ckpt_lib.CheckpointError as err:
        raise TrainingError(f"--resume: {err}") from err
    except (KeyError, TypeError, ValueError) as err:
        raise TrainingError(f"--resume: {ckpt_dir / 'meta.json'} has no env step count ({err!r})") from err
    if isinstance(meta.get("config"), dict):  # config.json edited, or another run's checkpoint copied in
        have, want = fixed_on_resume(meta["config"]), fixed_on_resume(json.loads(config.to_json()))
        for name in FIXED_ON_RESUME:
            if have[name] != want[name]:
                raise TrainingError(f"--resume: the checkpoint in {ckpt_dir} has {name} = {have[name]}, the run's "
                                    f"config has {want[name]}")
    if steps >= config.steps:
        raise TrainingError(f"--resume: the run in {log_dir} is done ({steps} of {config.steps} env steps); pass a "
                            f"larger --total-steps to train on")
    return meta
