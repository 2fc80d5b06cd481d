"""`TrainConfig`: every setting of a training run, resolved from the task preset and CLI overrides.

Flags map one-to-one onto fields (`--num-envs` -> `num_envs`). Task-preset fields (`--omega`,
`--dq-mp`, `--reuse-m`, `--reward-scale`, ...) default to the paper's per-task values (see
`mopa_jax.config`) and are applied with `TaskPreset.replace`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mopa_jax.agents.sac import SACConfig
from mopa_jax.config import TASK_PRESETS, TaskPreset

ALGOS = ("mopa_sac", "sac")


@dataclass(frozen=True)
class TrainConfig:
    """One training run.

    Attributes:
      env: task name.
      algo: "mopa_sac" (the paper's method) or "sac" (direct actions only, in [-dq_step, dq_step]).
      total_steps: env steps to train for; 0 means the task preset's budget (1M push2d, 1.5M Sawyer).
      num_envs: envs stepped in parallel on the device.
      seed: PRNG seed (JAX and planners).
      log_dir: where metrics.csv, TensorBoard events, config.json and checkpoints go.
      planner_workers: planner processes (0 = one per CPU core).
      planner_algorithm: "rrt_connect" or "rrt_star".
      eval_interval: env steps between evaluations.
      eval_episodes: episodes per evaluation (the first episode of each of num_envs fresh envs, in rounds).
      ckpt_interval: env steps between checkpoints (and one at the end / on Ctrl-C).
      start_steps: random-action transitions stored before the first update (the original's 10,000).
      updates_per_transition: gradient updates per stored transition (the original: 1).
      update_chunk: updates run per jitted `lax.scan` call.
      replay_capacity: replay size in transitions.
      max_path_len: longest executable path in waypoints (longer plans are cut).
      timeout_terminal: store time-limit ends as terminal (the original's quirk); default bootstraps.
      max_minutes: wall-clock budget in minutes (0 = none): the run stops at the first loop iteration past it,
        writes a final eval row and a checkpoint, and can be continued with --resume.
      resume: continue the run in `log_dir`.
      progress: show a progress bar.
      profile: block after every loop phase so metrics.csv's time_* split is exact (a little slower).
      preset: the task preset after overrides (filled in by `resolve_config`).
      sac: SAC hyperparameters (reward scale comes from the preset for mopa_sac, 10 for sac).
    """

    env: str = "push2d"
    algo: str = "mopa_sac"
    total_steps: int = 0
    num_envs: int = 16
    seed: int = 0
    log_dir: str = "runs/default"
    planner_workers: int = 0
    planner_algorithm: str = "rrt_connect"
    eval_interval: int = 10_000
    eval_episodes: int = 8
    ckpt_interval: int = 50_000
    start_steps: int = 10_000
    updates_per_transition: float = 1.0
    update_chunk: int = 64
    replay_capacity: int = 1_000_000
    max_path_len: int = 64
    timeout_terminal: bool = False
    max_minutes: float = 0.0
    resume: bool = False
    progress: bool = True
    profile: bool = False
    preset: TaskPreset | None = None
    sac: SACConfig = field(default_factory=SACConfig)

    def __post_init__(self) -> None:
        if self.env not in TASK_PRESETS:
            raise ValueError(f"unknown env {self.env!r}; valid: {', '.join(TASK_PRESETS)}")
        if self.algo not in ALGOS:
            raise ValueError(f"unknown algo {self.algo!r}; valid: {', '.join(ALGOS)}")
        if self.planner_algorithm not in ("rrt_connect", "rrt_star"):
            raise ValueError(f"unknown planner_algorithm {self.planner_algorithm!r}; valid: rrt_connect, rrt_star")
        for name in ("total_steps", "planner_workers", "start_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("num_envs", "eval_interval", "eval_episodes", "ckpt_interval", "update_chunk",
                     "replay_capacity", "max_path_len"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.max_minutes >= 0:
            raise ValueError(f"max_minutes must be >= 0, got {self.max_minutes}")
        if not self.updates_per_transition >= 0:
            raise ValueError(f"updates_per_transition must be >= 0, got {self.updates_per_transition}")

    @property
    def steps(self) -> int:
        """The env-step budget (the preset's when `total_steps` is 0)."""
        return self.total_steps or (self.preset.total_steps if self.preset else TASK_PRESETS[self.env]().total_steps)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)


# The preset's `total_steps` is reached through TrainConfig.total_steps (0 = the preset's budget).
_PRESET_FIELDS = [f for f in dataclasses.fields(TaskPreset) if f.name != "total_steps"]
_SAC_FIELDS = [f for f in dataclasses.fields(SACConfig) if f.name != "reward_scale"]
_TRAIN_FIELDS = [f for f in dataclasses.fields(TrainConfig) if f.name not in ("preset", "sac")]


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _add_field(parser: argparse.ArgumentParser, f: dataclasses.Field, default: Any, help_text: str) -> None:
    kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    if kind == "bool":
        parser.add_argument(_flag(f.name), action=argparse.BooleanOptionalAction, default=default, help=help_text)
    elif kind == "int":
        parser.add_argument(_flag(f.name), type=int, default=default, help=help_text)
    elif kind == "float":
        parser.add_argument(_flag(f.name), type=float, default=default, help=help_text)
    elif kind.startswith("float"):  # "float | None"
        parser.add_argument(_flag(f.name), type=float, default=default, help=help_text)
    elif kind.startswith("tuple"):  # layer widths, "tuple[int, ...] | None"
        parser.add_argument(_flag(f.name), type=int, nargs="+", default=default, help=help_text)
    else:
        parser.add_argument(_flag(f.name), type=str, default=default, help=help_text)


def build_parser() -> argparse.ArgumentParser:
    """The `python -m mopa_jax.train` argument parser (one flag per config field)."""
    parser = argparse.ArgumentParser(prog="python -m mopa_jax.train", description="Train MoPA-SAC or SAC.")
    defaults = TrainConfig()
    for f in _TRAIN_FIELDS:
        _add_field(parser, f, getattr(defaults, f.name), f"(default: {getattr(defaults, f.name)})")
    preset_group = parser.add_argument_group("task preset overrides (default: the paper's per-task value)")
    for f in _PRESET_FIELDS:
        _add_field(preset_group, f, None, "")
    sac_group = parser.add_argument_group("SAC hyperparameters")
    sac_defaults = SACConfig()
    for f in _SAC_FIELDS:
        _add_field(sac_group, f, getattr(sac_defaults, f.name), f"(default: {getattr(sac_defaults, f.name)})")
    return parser


def resolve_config(argv: list[str] | None = None, **overrides: Any) -> TrainConfig:
    """Parse `argv` (and keyword `overrides`, same names as the flags) into a validated TrainConfig."""
    parser = build_parser()
    args = vars(parser.parse_args(argv or []))
    args.update(overrides)
    env = args["env"]
    if env not in TASK_PRESETS:
        raise ValueError(f"unknown env {env!r}; valid: {', '.join(TASK_PRESETS)}")
    preset_over = {f.name: args.pop(f.name) for f in _PRESET_FIELDS if f.name in args}
    preset_over = {k: v for k, v in preset_over.items() if v is not None}
    preset = TASK_PRESETS[env]().replace(**preset_over)
    sac_over = {f.name: args.pop(f.name) for f in _SAC_FIELDS if f.name in args}
    algo = args.get("algo", "mopa_sac")
    # Reward scale: the preset's for MoPA-SAC; the SAC baselines used 10 (TASKS.md section 7).
    reward_scale = preset.reward_scale if algo == "mopa_sac" or "reward_scale" in preset_over else 10.0
    sac = SACConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in sac_over.items()},
                    reward_scale=reward_scale)
    train_args = {f.name: args[f.name] for f in _TRAIN_FIELDS if f.name in args}
    return TrainConfig(**train_args, preset=preset, sac=sac)


def config_from_json(path: Path) -> TrainConfig:
    """Load a config saved by `TrainConfig.to_json`."""
    raw = json.loads(Path(path).read_text())
    raw["preset"] = TaskPreset(**raw["preset"])
    sac = raw["sac"]
    for k in ("hidden", "policy_hidden"):
        if sac.get(k) is not None:
            sac[k] = tuple(sac[k])
    raw["sac"] = SACConfig(**sac)
    return TrainConfig(**raw)
