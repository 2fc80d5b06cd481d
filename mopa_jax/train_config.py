"""`TrainConfig`: every setting of a training run, resolved from the task preset and CLI overrides.

Flags map one-to-one onto fields (`--num-envs` -> `num_envs`). Task-preset fields (`--omega`,
`--dq-mp`, `--reuse-m`, `--reward-scale`, ...) default to the paper's per-task values (see
`mopa_jax.config`) and are applied with `TaskPreset.replace`.

`--resume` continues the run in `--log-dir` from its saved config.json: flags given beside it override
only what they name, and the fields of `FIXED_ON_RESUME` (array shapes, the task, the algorithm) are
refused there.

`ALGORITHMS` lists the paper's systems (Sec. 4.2, TASKS.md sections 5-7); each is an `Algorithm`
(planner or not, SAC or TD3, action space), so the trainer has one code path with static switches.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mopa_jax.agents.sac import SACConfig
from mopa_jax.config import TASK_PRESETS, TaskPreset



@dataclass(frozen=True)
class Algorithm:
    """What one `--algo` is made of.

    Attributes:
      planner: MoPA (large actions go to the motion planner) or a plain RL baseline.
      agent: "sac" or "td3".
      actions: "joint" (joint displacements; MoPA rescaling f(u) or the baseline's dq_step * u),
        "large" (SAC Large: u * dq_mp split into direct sub-steps of at most dq_step) or "ik"
        (end-effector displacements turned into joint targets by the device IK, `mopa_jax.ik`).
      discrete: an extra two-way output chooses planner vs direct (MoPA-SAC Discrete).
    """

    planner: bool
    agent: str = "sac"
    actions: str = "joint"
    discrete: bool = False


ALGORITHMS: dict[str, Algorithm] = {
    "mopa_sac": Algorithm(planner=True),
    "sac": Algorithm(planner=False),
    "sac_large": Algorithm(planner=False, actions="large"),
    "mopa_td3": Algorithm(planner=True, agent="td3"),
    "mopa_sac_discrete": Algorithm(planner=True, discrete=True),
    "sac_ik": Algorithm(planner=False, actions="ik"),
    "mopa_sac_ik": Algorithm(planner=True, actions="ik"),
}
ALGOS = tuple(ALGORITHMS)
INVALID_TARGETS = ("backoff", "naive")
# Tasks whose builder takes `obstacles=False` (the paper's uncluttered variants, appendix C).
UNCLUTTERED_TASKS = ("sawyer_lift", "sawyer_assembly")
# What a resumed run keeps (config field names, the task preset's and SAC's included): the task and the
# algorithm, and every field that sets an array's shape (the checkpoint's agent and replay, the rollout's
# buffers, the sampled batch). `--resume` refuses a flag that would change one of them.
FIXED_ON_RESUME = ("env", "algo", "obstacles", "num_envs", "replay_capacity", "max_path_len", "reuse_m",
                   "batch_size", "hidden", "policy_hidden")


@dataclass(frozen=True)
class TrainConfig:
    """One training run.

    Attributes:
      env: task name.
      algo: a key of `ALGORITHMS`: "mopa_sac" (the paper's method), "sac" (direct actions only, in
        [-dq_step, dq_step]), "sac_large", "mopa_td3", "mopa_sac_discrete", "sac_ik", "mopa_sac_ik"
        (README has the table).
      total_steps: env steps to train for; 0 means the task preset's budget (1M push2d, 1.5M Sawyer).
      num_envs: envs stepped in parallel on the device(s).
      devices: devices of this host to train on, data-parallel (0 = all visible; `mopa_jax.parallel`); must
        divide num_envs, batch_size and replay_capacity.
      seed: PRNG seed (JAX and planners).
      log_dir: where metrics.csv, TensorBoard events, config.json and checkpoints go.
      planner_workers: planner processes (0 = one per CPU core).
      planner_algorithm: "rrt_connect" or "rrt_star" (the paper's planner ablation).
      direct: MoPA executes small actions directly; `--no-direct` sends every action to the planner (goal
        q + f(u), f as configured; the paper's "w/o direct action execution" ablation).
      invalid_target: "backoff" (the paper's invalid-target handling) or "naive" (an invalid goal fails and
        the robot stays in place, the paper's ablation).
      planner_simplify: shortcut RRT paths (the paper, default); `--no-planner-simplify` uses the raw
        RRT-Connect paths as the original code did (TASKS.md section 4).
      obstacles: `--no-obstacles` builds the uncluttered task (Lift without the bin walls, Assembly without
        the other legs; sawyer_lift and sawyer_assembly only).
      sac_large_h1: sac_large stores H = 1 for a split action, as the original did (TASKS.md section 6
        quirk); by default it stores the true number of sub-steps H (discount gamma^H).
      td3_target_noise / td3_noise_clip / td3_action_noise / td3_policy_delay: mopa_td3's target policy
        smoothing noise, its clip, the exploration noise (std, in policy-output units) and the number of
        critic updates per actor (and target) update.
      ik_action_range: sac_ik / mopa_sac_ik end-effector step per unit action (m, and rad for the Sawyer
        rotation); 0 = the original script's value (`ik.IK_ACTION_RANGES`).
      eval_interval: env steps between evaluations.
      eval_episodes: episodes per evaluation (the first episode of each of num_envs fresh envs, in rounds).
      ckpt_interval: env steps between checkpoints (and one at the end / on Ctrl-C).
      start_steps: random-action transitions stored before the first update (the original's 10,000).
      updates_per_transition: gradient updates per stored transition (the original: 1).
      update_chunk: updates run per jitted `lax.scan` call.
      replay_capacity: replay size in transitions.
      max_path_len: the path buffer in waypoints; 0 (default) = the task's horizon, which no env can execute
        past, so no plan is cut where it matters (a longer one runs until the time limit, as the original).
        With a smaller buffer a longer plan fails instead. Both are counted as `plan_too_long`.
      timeout_terminal: store time-limit ends as terminal (the original's quirk); default bootstraps.
      max_minutes: wall-clock budget in minutes (0 = none): the run stops at the first loop iteration past it,
        writes a final eval row and a checkpoint, and can be continued with --resume.
      resume: continue the run in `log_dir` from its config.json and checkpoint (`resume_config`: flags given
        beside it override only what they name; `FIXED_ON_RESUME` fields cannot change).
      progress: show a progress bar.
      status_interval_s: print a one-line status (env steps, steps/s, training success, planner use, updates,
        the loop's time split) to stdout after the first loop iteration and then every this many seconds of wall
        clock (`mopa_jax.status`); 0 = off.
      profile: block after every loop phase so metrics.csv's time_* split is exact (a little slower).
      video_every: write an MP4 of one eval episode every this many evals to `log_dir/videos/` (0 = off;
        needs a headless GL backend, EGL or OSMesa; rendering costs CPU time).
      preset: the task preset after overrides (filled in by `resolve_config`).
      sac: SAC hyperparameters (reward scale comes from the preset for mopa_sac, 10 for sac).
    """

    env: str = "push2d"
    algo: str = "mopa_sac"
    total_steps: int = 0
    num_envs: int = 16
    devices: int = 0
    seed: int = 0
    log_dir: str = "runs/default"
    planner_workers: int = 0
    planner_algorithm: str = "rrt_connect"
    direct: bool = True
    invalid_target: str = "backoff"
    planner_simplify: bool = True
    obstacles: bool = True
    sac_large_h1: bool = False
    td3_target_noise: float = 0.2
    td3_noise_clip: float = 0.5
    td3_action_noise: float = 0.1
    td3_policy_delay: int = 2
    ik_action_range: float = 0.0
    eval_interval: int = 10_000
    eval_episodes: int = 8
    ckpt_interval: int = 50_000
    start_steps: int = 10_000
    updates_per_transition: float = 1.0
    update_chunk: int = 64
    replay_capacity: int = 1_000_000
    max_path_len: int = 0
    timeout_terminal: bool = False
    max_minutes: float = 0.0
    resume: bool = False
    progress: bool = True
    status_interval_s: float = 60.0
    profile: bool = False
    video_every: int = 0
    preset: TaskPreset | None = None
    sac: SACConfig = field(default_factory=SACConfig)

    def __post_init__(self) -> None:
        if self.env not in TASK_PRESETS:
            raise ValueError(f"unknown env {self.env!r}; valid: {', '.join(TASK_PRESETS)}")
        if self.algo not in ALGOS:
            raise ValueError(f"unknown algo {self.algo!r}; valid: {', '.join(ALGOS)}")
        if self.planner_algorithm not in ("rrt_connect", "rrt_star"):
            raise ValueError(f"unknown planner_algorithm {self.planner_algorithm!r}; valid: rrt_connect, rrt_star")
        if self.invalid_target not in INVALID_TARGETS:
            raise ValueError(f"unknown invalid_target {self.invalid_target!r}; valid: {', '.join(INVALID_TARGETS)}")
        algo = ALGORITHMS[self.algo]
        if not self.direct and (not algo.planner or algo.discrete):
            raise ValueError(f"--no-direct needs a MoPA algo with threshold routing (mopa_sac, mopa_td3, "
                             f"mopa_sac_ik), not {self.algo}")
        if self.invalid_target != "backoff" and not algo.planner:
            raise ValueError(f"--invalid-target {self.invalid_target} needs a MoPA algo, not {self.algo}")
        if not self.obstacles and self.env not in UNCLUTTERED_TASKS:
            raise ValueError(f"--no-obstacles: {self.env} has no uncluttered variant; valid: "
                             f"{', '.join(UNCLUTTERED_TASKS)}")
        if self.sac_large_h1 and algo.actions != "large":
            raise ValueError(f"--sac-large-h1 applies to sac_large only, not {self.algo}")
        for name in ("td3_target_noise", "td3_noise_clip", "td3_action_noise"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.ik_action_range >= 0:
            raise ValueError(f"ik_action_range must be >= 0, got {self.ik_action_range}")
        if self.td3_policy_delay < 1:
            raise ValueError(f"td3_policy_delay must be >= 1, got {self.td3_policy_delay}")
        if algo.actions == "large" and self.preset is not None:
            sub_steps = math.ceil(self.preset.dq_mp / self.preset.dq_step - 1e-9)
            if sub_steps > self.path_buffer_len:
                raise ValueError(f"sac_large splits an action into up to {sub_steps} sub-steps (dq_mp / dq_step), "
                                 f"more than max_path_len = {self.path_buffer_len}")
        if self.devices < 0:
            raise ValueError(f"devices must be >= 0 (0 = all visible devices), got {self.devices}")
        for name, value in (("num_envs", self.num_envs), ("batch_size", self.sac.batch_size),
                            ("replay_capacity", self.replay_capacity)):
            if self.devices and value >= 1 and value % self.devices:
                raise ValueError(f"devices = {self.devices} must divide {name} = {value}")
        for name in ("total_steps", "planner_workers", "start_steps", "video_every", "max_path_len"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("num_envs", "eval_interval", "eval_episodes", "ckpt_interval", "update_chunk",
                     "replay_capacity"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.replay_capacity < max(self.sac.batch_size, self.start_steps):
            raise ValueError(f"replay_capacity = {self.replay_capacity} must be >= batch_size = {self.sac.batch_size} "
                             f"and >= start_steps = {self.start_steps} (the replay holds one batch and the warm-up)")
        for name in ("max_minutes", "status_interval_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.updates_per_transition >= 0:
            raise ValueError(f"updates_per_transition must be >= 0, got {self.updates_per_transition}")

    @property
    def algorithm(self) -> Algorithm:
        """The `Algorithm` of `algo`."""
        return ALGORITHMS[self.algo]

    @property
    def path_buffer_len(self) -> int:
        """Waypoints an env's path buffer holds: `max_path_len`, or the horizon when it is 0."""
        horizon = self.preset.horizon if self.preset else TASK_PRESETS[self.env]().horizon
        return self.max_path_len or horizon

    @property
    def steps(self) -> int:
        """The env-step budget (the preset's when `total_steps` is 0)."""
        return self.total_steps or (self.preset.total_steps if self.preset else TASK_PRESETS[self.env]().total_steps)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)


# The preset's `total_steps` is reached through TrainConfig.total_steps (0 = the preset's budget).
_PRESET_FIELDS = [f for f in dataclasses.fields(TaskPreset) if f.name != "total_steps"]
# discrete_actions is set by the trainer from the algo (mopa_sac_discrete), not a flag.
_SAC_FIELDS = [f for f in dataclasses.fields(SACConfig) if f.name not in ("reward_scale", "discrete_actions")]
_TRAIN_FIELDS = [f for f in dataclasses.fields(TrainConfig) if f.name not in ("preset", "sac")]
# --help text of a run setting, before its default (the other fields' docs are in TrainConfig's docstring).
_HELP = {"status_interval_s": "seconds of wall clock between status lines on stdout (env steps, steps/s, training "
                              "success, planner use, updates, time split); the first comes after the first loop "
                              "iteration; 0 = off"}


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


def build_parser(defaults: bool = True) -> argparse.ArgumentParser:
    """The `python -m mopa_jax.train` argument parser (one flag per config field).

    With `defaults=False` a flag that is not on the command line is left out of the parsed namespace
    (`given_flags`), so `--resume` can tell the flags given from the defaults.
    """
    parser = argparse.ArgumentParser(prog="python -m mopa_jax.train", description="Train MoPA-SAC, its variants or the "
                                     "baselines; `--log-dir DIR --resume` continues the run in DIR.")

    def default(value):
        return value if defaults else argparse.SUPPRESS

    train_defaults = TrainConfig()
    for f in _TRAIN_FIELDS:
        value = getattr(train_defaults, f.name)
        _add_field(parser, f, default(value), " ".join(filter(None, (_HELP.get(f.name), f"(default: {value})"))))
    preset_group = parser.add_argument_group("task preset overrides (default: the paper's per-task value)")
    for f in _PRESET_FIELDS:
        _add_field(preset_group, f, default(None), "")
    sac_group = parser.add_argument_group("SAC hyperparameters")
    sac_defaults = SACConfig()
    for f in _SAC_FIELDS:
        value = getattr(sac_defaults, f.name)
        _add_field(sac_group, f, default(value), f"(default: {value})")
    return parser


def given_flags(argv: list[str] | None) -> dict[str, Any]:
    """{field name: value} of the flags on the command line `argv` only (lists become tuples)."""
    args = vars(build_parser(defaults=False).parse_args(argv or []))
    return {k: tuple(v) if isinstance(v, list) else v for k, v in args.items()}


def resolve_config(argv: list[str] | None = None, **overrides: Any) -> TrainConfig:
    """Parse `argv` (and keyword `overrides`, same names as the flags) into a validated TrainConfig.

    With `--resume` the config is the one saved in the log dir, with the flags given applied (`resume_config`).
    """
    given = {**given_flags(argv), **overrides}
    if given.get("resume"):
        return resume_config(given)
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
    # Reward scale: the preset's for the MoPA systems; the SAC baselines used 10 (TASKS.md section 7).
    is_mopa = algo in ALGORITHMS and ALGORITHMS[algo].planner
    reward_scale = preset.reward_scale if is_mopa or "reward_scale" in preset_over else 10.0
    sac = SACConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in sac_over.items()},
                    reward_scale=reward_scale)
    train_args = {f.name: args[f.name] for f in _TRAIN_FIELDS if f.name in args}
    return TrainConfig(**train_args, preset=preset, sac=sac)


def _config_from_dict(raw: dict) -> TrainConfig:
    raw = dict(raw)
    raw["preset"] = TaskPreset(**raw["preset"])
    sac = dict(raw["sac"])
    for k in ("hidden", "policy_hidden"):
        if sac.get(k) is not None:
            sac[k] = tuple(sac[k])
    raw["sac"] = SACConfig(**sac)
    return TrainConfig(**raw)


def config_from_json(path: Path) -> TrainConfig:
    """Load a config saved by `TrainConfig.to_json`."""
    return _config_from_dict(json.loads(Path(path).read_text()))


def _read_config_dict(path: Path) -> dict:
    """The raw dict of a saved config.json (one-line ValueError if it is missing or not a config)."""
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"--resume: no run in {path.parent} (no config.json)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"--resume: cannot read {path}: {err}") from err
    if not (isinstance(raw, dict) and isinstance(raw.get("preset"), dict) and isinstance(raw.get("sac"), dict)):
        raise ValueError(f"--resume: {path} is not a training config (no preset / sac sections)")
    return raw


_TRAIN_NAMES = frozenset(f.name for f in _TRAIN_FIELDS)
_PRESET_NAMES = frozenset(f.name for f in _PRESET_FIELDS)


def _section(name: str) -> str | None:
    """Where field `name` lives in a saved config dict: None (top level), "preset" or "sac"."""
    return None if name in _TRAIN_NAMES else "preset" if name in _PRESET_NAMES else "sac"


def fixed_on_resume(raw: dict) -> dict[str, Any]:
    """{name: value} of the `FIXED_ON_RESUME` fields of a config dict laid out as `TrainConfig.to_json` writes
    it (lists as tuples; None for a field it lacks)."""
    out = {}
    for name in FIXED_ON_RESUME:
        section = _section(name)
        value = (raw if section is None else raw.get(section) or {}).get(name)
        out[name] = tuple(value) if isinstance(value, list) else value
    return out


def resume_config(given: dict[str, Any]) -> TrainConfig:
    """The config of the run in `given["log_dir"]` (its config.json) with the other `given` flags applied.

    Args:
      given: {field name: value} of the flags on the command line (`given_flags`); lists as tuples.
    Raises:
      ValueError (one line) if there is no saved config, or a flag of `FIXED_ON_RESUME` changes its value.
    """
    log_dir = Path(given.get("log_dir", TrainConfig.log_dir))
    path = log_dir / "config.json"
    raw = _read_config_dict(path)
    over = {k: v for k, v in given.items() if k not in ("log_dir", "resume")}
    saved = fixed_on_resume(raw)
    fixed = [name for name in FIXED_ON_RESUME if name in over and over[name] != saved[name]]
    if fixed:
        changes = ", ".join(f"{_as_flag(n, over[n])} (it has {_as_flag(n, saved[n])})" for n in fixed)
        raise ValueError(f"--resume cannot change {changes} of the run in {log_dir}: a run keeps its task, algorithm "
                         f"and array shapes; start a new run in another --log-dir to change them")
    raw = {**raw, "preset": dict(raw["preset"]), "sac": dict(raw["sac"])}
    for name, value in over.items():
        section = _section(name)
        (raw if section is None else raw[section])[name] = value
    if "reward_scale" in over:  # as in resolve_config: an explicit reward scale is also the SAC one
        raw["sac"]["reward_scale"] = over["reward_scale"]
    raw.update(log_dir=str(log_dir), resume=True)
    try:
        return _config_from_dict(raw)
    except TypeError as err:  # a field this version does not know (or lacks)
        raise ValueError(f"--resume: {path} does not fit this version's TrainConfig: {err}") from err


def _as_flag(name: str, value: Any) -> str:
    """Field `name` = `value` as it is typed on the command line (`--num-envs 4`, `--no-obstacles`)."""
    if isinstance(value, bool):
        return _flag(name) if value else "--no-" + _flag(name)[2:]
    if isinstance(value, (tuple, list)):
        return f"{_flag(name)} {' '.join(str(v) for v in value)}"
    return f"{_flag(name)} {value}"
