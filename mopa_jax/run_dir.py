"""A training run's log dir: the checks before a run starts or continues in it, and its saved config.json.

A new run needs an empty (or new) log dir; `--resume` needs the run's config.json and a checkpoint that fits the
config (`train_config.FIXED_ON_RESUME`) and is short of the env-step budget. Every failure is a `TrainingError`
with one line naming the path.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

from mopa_jax import checkpoint as ckpt_lib
from mopa_jax.train_config import DERIVED, FIXED_ON_RESUME, TrainConfig, fixed_on_resume


class TrainingError(RuntimeError):
    """A run stopped on purpose (NaN losses, bad log dir)."""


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
    fits the config (the fields of `train_config.FIXED_ON_RESUME`) and is short of the env-step budget.
    Every failure is a `TrainingError` with one line naming the path.
    """
    log_dir = Path(config.log_dir)
    if log_dir.exists() and not log_dir.is_dir():
        raise TrainingError(f"log dir {log_dir} is a file, not a directory; choose another --log-dir")
    if config.resume:
        check_resumable(config)
    elif log_dir.exists() and any(log_dir.iterdir()):
        raise TrainingError(f"log dir {log_dir} already holds a run; pass --resume to continue it or choose "
                            f"another --log-dir")
    try:
        log_dir.mkdir(parents=True, exist_ok=True)
        _write_config(log_dir, config)
    except OSError as err:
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
