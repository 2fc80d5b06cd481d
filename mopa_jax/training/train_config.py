"""`TrainConfig`: every setting of a training run, resolved from the task preset and CLI overrides.

Flags map one-to-one onto fields (`--num-envs` -> `num_envs`). One concern, one group: the SAC hyperparameters
(`sac: SACConfig`, `--batch-size` -> `sac.batch_size`), the TD3 settings (`td3: TD3Settings`, `--td3-target-noise`
-> `td3.target_noise`), the IK setting (`ik: IKSettings`, `--ik-action-range` -> `ik.action_range`) and the task
preset (`preset: TaskPreset`), which holds the motion planner's settings (`preset.planner: PlannerConfig`,
`--planner-workers` -> `preset.planner.workers`, `--invalid-target` -> `preset.planner.invalid_target`,
`--planner-range` -> `preset.planner.range`; `TrainConfig.planner` reads it); `FLAG_PATHS` maps every flag's
field name to its dotted path. config.json holds the groups nested. Task-preset fields (`--omega`, `--dq-mp`,
`--reuse-m`, `--reward-scale`, the planner's, ...) default to the paper's per-task values (see `mopa_jax.config`)
and are applied with `TaskPreset.replace`.

`--resume` continues the run in `--log-dir` from its saved config.json: flags given beside it override
only what they name, and the fields of `FIXED_ON_RESUME` (array shapes, the task, the algorithm) are
refused there.

`ALGORITHMS` lists the paper's systems (Sec. 3 and the baselines of Sec. 4.2); each is an `Algorithm` (agent,
action mode factory, and the two settings of the original's scripts that differ between MoPA and the baselines),
so the trainer has one code path: the mode (`mopa_jax.action_modes`) carries what differs, whether it uses the
planner included.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Mapping

from mopa_jax.action_modes import (ActionMode, DirectJoint, DiscreteJoint, EndEffector, LargeJoint, ModeOptions,
                                   MopaEndEffector, MopaJoint)
from mopa_jax.agents.sac import SACConfig
from mopa_jax.agents.td3 import TD3Settings
from mopa_jax import envs
from mopa_jax.config import TASK_PRESETS, PlannerConfig, TaskPreset, check, flag, flag_of
from mopa_jax.paths import absolute

# The SAC baselines' reward scale in the original's scripts (clvrai/mopa-rl, `scripts/2d/baseline.sh` and
# `scripts/3d/*/baseline*.sh`: `reward_scale=10.`); the MoPA scripts use the task's.
BASELINE_REWARD_SCALE = 10.0

@dataclass(frozen=True)
class Algorithm:
    """What one `--algo` is made of.

    Attributes:
      agent: "sac" or "td3" (`agents.AGENTS`).
      mode: the action mode's class, its factory: `mode.build(env, options)` makes the mode of a run; its class
        attributes (`uses_planner`, `THRESHOLD_ROUTING`, `SPLITS_LARGE`) are the built mode's.
      reward_scale: the critic target's reward scale; None = the task preset's (`TaskPreset.reward_scale`).
      eval_deterministic: evaluate the deterministic policy (the baselines and TD3); the MoPA-SAC scripts set
        `stochastic_eval` (clvrai/mopa-rl, `scripts/2d/mopa.sh`).
    """

    agent: str
    mode: type[ActionMode]
    reward_scale: float | None = None
    eval_deterministic: bool = False


def _baseline(mode: type[ActionMode]) -> Algorithm:
    return Algorithm("sac", mode, reward_scale=BASELINE_REWARD_SCALE, eval_deterministic=True)


# Read-only: every --algo is one entry, and everything the trainer asks about an algorithm is answered here or
# by its mode.
ALGORITHMS: Mapping[str, Algorithm] = types.MappingProxyType({
    "mopa_sac": Algorithm("sac", MopaJoint),
    "sac": _baseline(DirectJoint),
    "sac_large": _baseline(LargeJoint),
    "mopa_td3": Algorithm("td3", MopaJoint, eval_deterministic=True),
    "mopa_sac_discrete": Algorithm("sac", DiscreteJoint),
    "sac_ik": _baseline(EndEffector),
    "mopa_sac_ik": Algorithm("sac", MopaEndEffector),
})
ALGOS = tuple(ALGORITHMS)


@dataclass(frozen=True)
class IKSettings:
    """sac_ik / mopa_sac_ik's settings; flags `--ik-<name>`.

    Attributes:
      action_range: end-effector step per unit action (m, and rad for the Sawyer rotation); 0 = the original
        script's value (`ik.IK_ACTION_RANGES`).
    """

    FLAG_PREFIX: ClassVar[str] = "ik_"

    action_range: float = 0.0

    def __post_init__(self) -> None:
        check(self, "action_range", self.action_range >= 0, ">= 0")


# The settings groups of TrainConfig besides `preset` and `sac`: {attribute: class}.
SETTINGS_GROUPS: dict[str, type] = {"td3": TD3Settings, "ik": IKSettings}
# Tasks whose builder takes `obstacles=False` (the paper's uncluttered variants, appendix C).
UNCLUTTERED_TASKS = ("sawyer_lift", "sawyer_assembly")
# The simulation models of `--physics` (`mopa_jax.envs.make(name, physics=...)`).
PHYSICS = ("lean", "full")
# What a resumed run keeps (dotted paths of config fields, `FLAG_PATHS`): the task and the algorithm, and every
# field that sets an array's shape (the checkpoint's agent and replay, the rollout's buffers, the sampled batch).
# `--resume` refuses a flag that would change one of them.
FIXED_ON_RESUME = ("env", "algo", "obstacles", "physics", "num_envs", "replay_capacity", "max_path_len",
                   "preset.reuse_m", "sac.batch_size", "sac.hidden", "sac.policy_hidden",
                   "preset.critic_layer_norm")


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
      log_dir: where metrics.csv, TensorBoard events, config.json and checkpoints go; a relative path is made
        absolute (against the working directory) when the config is built, so config.json records where the run is.
      direct: MoPA executes small actions directly; `--no-direct` sends every action to the planner (goal
        q + f(u), f as configured; the paper's "w/o direct action execution" ablation).
      obstacles: `--no-obstacles` builds the uncluttered task (Lift without the bin walls, Assembly without
        the other legs; sawyer_lift and sawyer_assembly only).
      physics: "lean" (default: the task's lean simulation model, `mopa_jax.envs.lean`) or "full" (simulate the
        planner's full collision model at the original's timestep; README, Tasks, says what each costs).
      sac_large_h1: sac_large stores H = 1 for a split action, as the original did (clvrai/mopa-rl,
        `rl/rollouts.py`); by default it stores the true number of sub-steps H (discount gamma^H).
      eval_interval: env steps between evaluations.
      eval_episodes: episodes per evaluation: the first episode of each of eval_episodes fresh envs of a batch of
        num_envs (in rounds of num_envs if more; `evaluator.Evaluator`).
      eval_batch: evaluation points evaluated together in one batch of eval_envs envs, eval_episodes envs each
        (0 = as many as fit: eval_envs // eval_episodes, at least 1). The agents of the points wait on the device
        until the batch is full, the run ends or a checkpoint is due; their metrics.csv rows are then written.
      eval_envs: envs of the evaluation batch (0 = num_envs: the training's compiled programs; another size
        compiles the physics for it once per process, and on a GPU, where a step's cost is mostly per call,
        lets more points share one batch).
      ckpt_interval: env steps between checkpoints (and one at the end / on Ctrl-C).
      keep_checkpoints: checkpoints kept in `log_dir/checkpoint` (and agents in `log_dir/best`), the newest
        first: `--resume` and `evaluate` fall back to an older one when the newest cannot be read.
      start_steps: random-action transitions stored before the first update (the original's 10,000).
      updates_per_transition: gradient updates per stored transition (the original: 1).
      update_chunk: updates run per jitted `lax.scan` call.
      iterations_per_call: loop iterations (decide, advance, store, updates) per compiled call, for an algo
        without the planner (`programs.run_iterations`; the host reads nothing in between); 1 = one by one.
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
        clock (`training.status`); 0 = off.
      profile: block after every loop phase so metrics.csv's time_* split is exact (a little slower).
      reproducible: the same seed and flags give the same run (metrics.csv equal but for its timing columns): every
        plan is installed at the iteration that requested it, in request order (`planner_link.PlannerLink`,
        `ordered`), and the planner ends its solves after `--planner-iterations` RRT iterations instead of
        `--planner-time-limit` (`planner.MotionPlanner`, `max_iterations`). `--no-reproducible` is the fast mode:
        plans are installed as they finish, so an env that waits for one skips env steps meanwhile. None (the
        default): reproducible when JAX runs on the CPU, fast on an accelerator (`is_reproducible`).
      video_every: write an MP4 of one eval episode every this many evals to `log_dir/videos/` (0 = off;
        needs a headless GL backend, EGL or OSMesa; rendering costs CPU time).
      preset: the task preset after overrides (filled in by `resolve_config`), with the planner's settings.
      sac: SAC hyperparameters (reward scale comes from the preset for mopa_sac, 10 for sac); TD3 shares them.
      td3: mopa_td3's own settings (`TD3Settings`).
      ik: the end-effector systems' settings (`IKSettings`).
    The motion planner's settings are the preset's (`planner`, a `PlannerConfig`).
    """

    env: str = "push2d"
    algo: str = "mopa_sac"
    total_steps: int = 0
    num_envs: int = 16
    devices: int = 0
    seed: int = 0
    log_dir: str = "runs/default"
    direct: bool = True
    obstacles: bool = True
    physics: str = "lean"
    sac_large_h1: bool = False
    eval_interval: int = 10_000
    eval_episodes: int = 8
    eval_batch: int = 0
    eval_envs: int = 0
    ckpt_interval: int = 50_000
    keep_checkpoints: int = 2
    start_steps: int = 10_000
    updates_per_transition: float = 1.0
    update_chunk: int = 64
    iterations_per_call: int = 1
    replay_capacity: int = 1_000_000
    max_path_len: int = 0
    timeout_terminal: bool = False
    max_minutes: float = 0.0
    resume: bool = False
    progress: bool = True
    status_interval_s: float = 60.0
    profile: bool = False
    reproducible: bool | None = None
    video_every: int = 0
    preset: TaskPreset | None = None
    sac: SACConfig = field(default_factory=SACConfig)
    td3: TD3Settings = field(default_factory=TD3Settings)
    ik: IKSettings = field(default_factory=IKSettings)

    def __post_init__(self) -> None:
        object.__setattr__(self, "log_dir", str(absolute(self.log_dir)))
        if self.env not in TASK_PRESETS:
            raise ValueError(f"unknown env {self.env!r}; valid: {', '.join(TASK_PRESETS)}")
        if self.algo not in ALGOS:
            raise ValueError(f"unknown algo {self.algo!r}; valid: {', '.join(ALGOS)}")
        for name, cls in SETTINGS_GROUPS.items():
            if not isinstance(getattr(self, name), cls):
                raise TypeError(f"TrainConfig.{name} must be a {cls.__name__}, got {getattr(self, name)!r}")
        algo = ALGORITHMS[self.algo]
        if not self.direct and not (algo.mode.uses_planner and algo.mode.THRESHOLD_ROUTING):
            routed = ", ".join(n for n, a in ALGORITHMS.items() if a.mode.uses_planner and a.mode.THRESHOLD_ROUTING)
            raise ValueError(f"--no-direct needs a MoPA algo with threshold routing ({routed}), not {self.algo}")
        if self.planner.invalid_target != "backoff" and not algo.mode.uses_planner:
            raise ValueError(f"--invalid-target {self.planner.invalid_target} needs a MoPA algo, not {self.algo}")
        if not self.obstacles and self.env not in UNCLUTTERED_TASKS:
            raise ValueError(f"--no-obstacles: {self.env} has no uncluttered variant; valid: "
                             f"{', '.join(UNCLUTTERED_TASKS)}")
        if self.physics not in PHYSICS:
            raise ValueError(f"unknown physics {self.physics!r} (--physics); valid: {', '.join(PHYSICS)}")
        if self.sac_large_h1 and not algo.mode.SPLITS_LARGE:
            raise ValueError(f"--sac-large-h1 applies to sac_large only, not {self.algo}")
        if self.preset is not None:
            sub_steps = algo.mode.max_direct_steps(self.preset.dq_step, self.preset.dq_mp)
            if sub_steps > self.path_buffer_len:
                raise ValueError(f"{self.algo} splits an action into up to {sub_steps} sub-steps (dq_mp / dq_step), "
                                 f"more than max_path_len = {self.path_buffer_len}")
        if self.devices < 0:
            raise ValueError(f"devices must be >= 0 (0 = all visible devices), got {self.devices}")
        for name, value in (("num_envs", self.num_envs), ("batch_size", self.sac.batch_size),
                            ("replay_capacity", self.replay_capacity), ("eval_envs", self.eval_envs)):
            if self.devices and value >= 1 and value % self.devices:
                raise ValueError(f"devices = {self.devices} must divide {name} = {value}")
        for name in ("total_steps", "start_steps", "video_every", "max_path_len", "eval_batch", "eval_envs"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.iterations_per_call > 1 and algo.mode.uses_planner:
            raise ValueError(f"iterations_per_call > 1 needs an algo without the planner, not {self.algo}")
        for name in ("num_envs", "eval_interval", "eval_episodes", "ckpt_interval", "keep_checkpoints",
                     "update_chunk", "replay_capacity", "iterations_per_call"):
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
    def planner(self) -> PlannerConfig:
        """The motion planner's settings: the preset's (the task's defaults before `resolve_config` fills it)."""
        return (self.preset or TASK_PRESETS[self.env]()).planner

    @property
    def is_reproducible(self) -> bool:
        """`reproducible`, or when it is None whether JAX's default backend is the CPU."""
        if self.reproducible is not None:
            return self.reproducible
        import jax

        return jax.default_backend() == "cpu"

    @property
    def algorithm(self) -> Algorithm:
        """The `Algorithm` of `algo`."""
        return ALGORITHMS[self.algo]

    @property
    def mode_options(self) -> ModeOptions:
        """What the algorithm's mode factory (`Algorithm.mode.build`) reads of this config."""
        return ModeOptions(task=self.env, direct=self.direct, store_h1=self.sac_large_h1,
                           ik_action_range=self.ik.action_range)

    @property
    def path_buffer_len(self) -> int:
        """Waypoints an env's path buffer holds: `max_path_len`, or the horizon when it is 0."""
        horizon = self.preset.horizon if self.preset else TASK_PRESETS[self.env]().horizon
        return self.max_path_len or horizon

    @property
    def steps(self) -> int:
        """The env-step budget (the preset's when `total_steps` is 0)."""
        return self.total_steps or (self.preset.total_steps if self.preset else TASK_PRESETS[self.env]().total_steps)

    @property
    def q_bound(self) -> float | None:
        """The largest Q the task's shaped rewards allow before any success bonus: `Env.max_step_reward` x
        `sac.reward_scale` / (1 - `sac.gamma`) (paper Alg. 1's semi-MDP target: an option's discounted reward
        sum plus gamma^H times the next value stays under it for every H >= 1). None for gamma = 1 (no bound).
        The entropy bonus of SAC's soft Q (alpha x entropy per decision) comes on top of it."""
        if self.sac.gamma >= 1.0:
            return None
        return envs.max_step_reward(self.env) * self.sac.reward_scale / (1.0 - self.sac.gamma)

    def derived(self) -> dict[str, Any]:
        """Facts that follow from the settings, saved in config.json's `DERIVED` section (not settings: loading
        a config ignores them): the task's `max_step_reward` and the critic's `q_bound`."""
        bound = self.q_bound
        return {"max_step_reward": envs.max_step_reward(self.env),
                "q_bound": None if bound is None else round(bound, 6)}

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)


# config.json's section of `TrainConfig.derived` facts (written beside the settings by `run_dir`, ignored on load).
DERIVED = "derived"

# The preset's `total_steps` is reached through TrainConfig.total_steps (0 = the preset's budget); its planner
# group's fields have flags of their own (`flag_of`).
_PRESET_FIELDS = [f for f in dataclasses.fields(TaskPreset) if f.name not in ("total_steps", "planner")]
_PLANNER_FIELDS = dataclasses.fields(PlannerConfig)
# discrete_actions is set by the trainer from the algo (mopa_sac_discrete), not a flag.
# reward_scale and critic_layer_norm come from the task preset (their flags are the preset's), discrete_actions from
# the algorithm.
_SAC_FIELDS = [f for f in dataclasses.fields(SACConfig)
               if f.name not in ("reward_scale", "critic_layer_norm", "discrete_actions")]
_SECTIONS = ("preset", "sac", *SETTINGS_GROUPS)
_TRAIN_FIELDS = [f for f in dataclasses.fields(TrainConfig) if f.name not in _SECTIONS]


def _flag_paths() -> dict[str, str]:
    paths = {f.name: f.name for f in _TRAIN_FIELDS}
    paths.update({f.name: f"preset.{f.name}" for f in _PRESET_FIELDS})
    paths.update({flag_of(PlannerConfig, f.name): f"preset.planner.{f.name}" for f in _PLANNER_FIELDS})
    paths.update({f.name: f"sac.{f.name}" for f in _SAC_FIELDS})
    for group, cls in SETTINGS_GROUPS.items():
        paths.update({flag_of(cls, f.name): f"{group}.{f.name}" for f in dataclasses.fields(cls)})
    assert len(paths) == len(_TRAIN_FIELDS) + len(_PRESET_FIELDS) + len(_PLANNER_FIELDS) + len(_SAC_FIELDS) + sum(
        len(dataclasses.fields(c)) for c in SETTINGS_GROUPS.values()), "two config fields share a flag"
    return paths


# {flag field name (the flag without "--", "-" as "_"): the field's dotted path in TrainConfig / config.json},
# e.g. "batch_size": "sac.batch_size", "td3_target_noise": "td3.target_noise", "invalid_target":
# "preset.planner.invalid_target", "num_envs": "num_envs". The one map between the flat CLI and the nested config.
FLAG_PATHS: dict[str, str] = _flag_paths()
_PATH_FLAGS = {path: flat for flat, path in FLAG_PATHS.items()}
# --help text of a run setting, before its default (the other fields' docs are in TrainConfig's docstring).
_HELP = {"keep_checkpoints": "checkpoints kept in LOG_DIR/checkpoint and LOG_DIR/best, the newest first: --resume and "
                             "evaluate fall back to an older one when the newest cannot be read",
         "status_interval_s": "seconds of wall clock between status lines on stdout (env steps, steps/s, training "
                              "success, planner use, updates, time split); the first comes after the first loop "
                              "iteration; 0 = off",
         "reproducible": "the same seed and flags give the same metrics.csv (but its timing columns): plans are "
                         "installed at the iteration that requested them and RRT solves end after "
                         "--planner-iterations; --no-reproducible is the fast mode (plans installed as they "
                         "finish, solves timed by --planner-time-limit); unset: reproducible when JAX runs on the "
                         "CPU, fast on a GPU"}
_GROUP_TITLES = {"td3": "TD3 settings (mopa_td3)", "ik": "end-effector settings (sac_ik, mopa_sac_ik)"}

def _add_field(parser: argparse.ArgumentParser, f: dataclasses.Field, default: Any, help_text: str,
               name: str | None = None) -> None:
    """Add the flag of field `f` (named `--<name>`, default `--<f.name>`) to `parser`."""
    option = flag(name or f.name)
    kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    if kind in ("bool", "bool | None"):
        parser.add_argument(option, action=argparse.BooleanOptionalAction, default=default, help=help_text)
    elif kind == "int":
        parser.add_argument(option, type=int, default=default, help=help_text)
    elif kind == "float":
        parser.add_argument(option, type=float, default=default, help=help_text)
    elif kind.startswith("float"):  # "float | None"
        parser.add_argument(option, type=float, default=default, help=help_text)
    elif kind.startswith("tuple"):  # layer widths, "tuple[int, ...] | None"
        parser.add_argument(option, type=int, nargs="+", default=default, help=help_text)
    else:
        parser.add_argument(option, type=str, default=default, help=help_text)


def build_parser(defaults: bool = True) -> argparse.ArgumentParser:
    """The `python -m mopa_jax.train` argument parser (one flag per config field; the namespace holds the flags'
    field names, `FLAG_PATHS`'s keys).

    With `defaults=False` a flag that is not on the command line is left out of the parsed namespace
    (`given_flags`), so `--resume` can tell the flags given from the defaults.
    """
    parser = argparse.ArgumentParser(prog="python -m mopa_jax.train", description="Train MoPA-SAC, its variants or the "
                                     "baselines; `--log-dir DIR --resume` continues the run in DIR.")

    def default(value):
        return value if defaults else argparse.SUPPRESS

    train_defaults = TrainConfig()
    for f in _TRAIN_FIELDS:
        # The log dir's default as typed (TrainConfig makes it absolute against the working directory).
        value = TrainConfig.log_dir if f.name == "log_dir" else getattr(train_defaults, f.name)
        _add_field(parser, f, default(value), " ".join(filter(None, (_HELP.get(f.name), f"(default: {value})"))))
    preset_group = parser.add_argument_group("task preset overrides (default: the paper's per-task value)")
    for f in _PRESET_FIELDS:
        _add_field(preset_group, f, default(None), "")
    planner_group = parser.add_argument_group("motion planner settings (MoPA algos; default: the task preset's)")
    for f in _PLANNER_FIELDS:
        _add_field(planner_group, f, default(None), "", name=flag_of(PlannerConfig, f.name))
    sac_group = parser.add_argument_group("SAC hyperparameters")
    sac_defaults = SACConfig()
    for f in _SAC_FIELDS:
        value = getattr(sac_defaults, f.name)
        _add_field(sac_group, f, default(value), f"(default: {value})")
    for group, cls in SETTINGS_GROUPS.items():
        arg_group, group_defaults = parser.add_argument_group(_GROUP_TITLES[group]), cls()
        for f in dataclasses.fields(cls):
            value = getattr(group_defaults, f.name)
            _add_field(arg_group, f, default(value), f"(default: {value})", name=flag_of(cls, f.name))
    return parser


def given_flags(argv: list[str] | None) -> dict[str, Any]:
    """{flag field name: value} of the flags on the command line `argv` only (lists become tuples)."""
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
    planner_over = {f.name: args.pop(flag_of(PlannerConfig, f.name)) for f in _PLANNER_FIELDS
                    if flag_of(PlannerConfig, f.name) in args}
    preset = preset.replace(planner=preset.planner.replace(**{k: v for k, v in planner_over.items()
                                                               if v is not None}))
    sac_over = {f.name: args.pop(f.name) for f in _SAC_FIELDS if f.name in args}
    algo = args.get("algo", "mopa_sac")
    # Reward scale: the algorithm's (`Algorithm.reward_scale`, the baselines' 10) unless the flag gives one.
    table_scale = ALGORITHMS[algo].reward_scale if algo in ALGORITHMS else None
    reward_scale = preset.reward_scale if table_scale is None or "reward_scale" in preset_over else table_scale
    sac = SACConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in sac_over.items()},
                    reward_scale=reward_scale, critic_layer_norm=preset.critic_layer_norm)
    groups = {group: cls(**{f.name: args.pop(flag_of(cls, f.name)) for f in dataclasses.fields(cls)
                            if flag_of(cls, f.name) in args})
              for group, cls in SETTINGS_GROUPS.items()}
    train_args = {f.name: args[f.name] for f in _TRAIN_FIELDS if f.name in args}
    return TrainConfig(**train_args, preset=preset, sac=sac, **groups)


def _legacy_fields(raw: dict) -> list[str]:
    """What marks a config dict of an older layout (empty for this one): top-level fields that this version nests
    (the flat td3 / ik / planner settings), or a top-level planner group (now the preset's)."""
    flat = sorted(k for k in raw if k in FLAG_PATHS and "." in FLAG_PATHS[k])
    return flat + (["planner"] if isinstance(raw.get("planner"), dict) else [])


def _legacy_message(path: Path, legacy: list[str]) -> str:
    return (f"{path} is the flat config of an older version ({', '.join(legacy)}; this version nests them under "
            f"{' / '.join(SETTINGS_GROUPS)} / preset.planner and names the checkpoint's agent 'agent'), so its run "
            f"cannot be continued or evaluated here")


def _config_from_dict(raw: dict) -> TrainConfig:
    """The TrainConfig of a dict laid out as `TrainConfig.to_json` writes it (TypeError if a section is missing
    or a field unknown); a `DERIVED` section (config.json's) is ignored."""
    raw = dict(raw)
    raw.pop(DERIVED, None)
    missing = [s for s in _SECTIONS if not isinstance(raw.get(s), dict)]
    if missing:
        raise TypeError(f"no {', '.join(missing)} section(s)")
    preset = dict(raw["preset"])
    if not isinstance(preset.get("planner"), dict):
        raise TypeError("no preset.planner section")
    raw["preset"] = TaskPreset(**{**preset, "planner": PlannerConfig(**preset["planner"])})
    sac = dict(raw["sac"])
    for k in ("hidden", "policy_hidden"):
        if sac.get(k) is not None:
            sac[k] = tuple(sac[k])
    raw["sac"] = SACConfig(**sac)
    for group, cls in SETTINGS_GROUPS.items():
        raw[group] = cls(**raw[group])
    return TrainConfig(**raw)


def config_from_json(path: Path) -> TrainConfig:
    """Load a config saved by `TrainConfig.to_json` (a one-line ValueError for an older version's flat layout)."""
    raw = json.loads(Path(path).read_text())
    legacy = _legacy_fields(raw) if isinstance(raw, dict) else []
    if legacy:
        raise ValueError(_legacy_message(Path(path), legacy))
    return _config_from_dict(raw)


def with_flags(config: TrainConfig, **flags: Any) -> TrainConfig:
    """`config` with the settings named by their flag field names (`FLAG_PATHS`'s keys, e.g.
    `planner_workers=2`, `batch_size=64`) replaced; validated again."""
    changes: dict[str, Any] = {}
    for flat, value in flags.items():
        if flat not in FLAG_PATHS:
            raise ValueError(f"unknown setting {flat!r} (no flag {flag(flat)})")
        node = changes
        *sections, name = FLAG_PATHS[flat].split(".")
        for section in sections:
            node = node.setdefault(section, {})
        node[name] = value
    return _replaced(config, changes)


def _replaced(obj: Any, changes: dict[str, Any]) -> Any:
    """`obj` (a dataclass) with `changes` applied, nested dicts replacing inside the nested dataclasses."""
    return dataclasses.replace(obj, **{k: _replaced(getattr(obj, k), v) if isinstance(v, dict) else v
                                       for k, v in changes.items()})


def _read_config_dict(path: Path) -> dict:
    """The raw dict of a saved config.json (one-line ValueError if it is missing, not a config, or an older
    version's flat layout)."""
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"--resume: no run in {path.parent} (no config.json)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"--resume: cannot read {path}: {err}") from err
    if not (isinstance(raw, dict) and isinstance(raw.get("preset"), dict) and isinstance(raw.get("sac"), dict)):
        raise ValueError(f"--resume: {path} is not a training config (no preset / sac sections)")
    legacy = _legacy_fields(raw)
    if legacy:
        raise ValueError(f"--resume: {_legacy_message(path, legacy)}; start a new run in another --log-dir")
    return raw


def _lookup(raw: dict, path: str) -> Any:
    """The value at dotted `path` of a config dict (None where it lacks it)."""
    *sections, name = path.split(".")
    for section in sections:
        raw = raw.get(section) or {}
    return raw.get(name)


def fixed_on_resume(raw: dict) -> dict[str, Any]:
    """{dotted path: value} of the `FIXED_ON_RESUME` fields of a config dict laid out as `TrainConfig.to_json`
    writes it (lists as tuples; None for a field it lacks)."""
    out = {}
    for path in FIXED_ON_RESUME:
        value = _lookup(raw, path)
        out[path] = tuple(value) if isinstance(value, list) else value
    return out


def resume_config(given: dict[str, Any]) -> TrainConfig:
    """The config of the run in `given["log_dir"]` (its config.json) with the other `given` flags applied.

    Args:
      given: {flag field name: value} of the flags on the command line (`given_flags`); lists as tuples.
    Raises:
      ValueError (one line) if there is no saved config, it is an older version's flat one, or a flag of
      `FIXED_ON_RESUME` changes its value.
    """
    log_dir = absolute(given.get("log_dir", TrainConfig.log_dir))  # where the run is now (it may have moved)
    path = log_dir / "config.json"
    raw = _read_config_dict(path)
    over = {k: v for k, v in given.items() if k not in ("log_dir", "resume")}
    saved = fixed_on_resume(raw)
    fixed = [p for p in FIXED_ON_RESUME if _PATH_FLAGS[p] in over and over[_PATH_FLAGS[p]] != saved[p]]
    if fixed:
        changes = ", ".join(f"{_asflag(_PATH_FLAGS[p], over[_PATH_FLAGS[p]])} (it has "
                            f"{_asflag(_PATH_FLAGS[p], saved[p])})" for p in fixed)
        raise ValueError(f"--resume cannot change {changes} of the run in {log_dir}: a run keeps its task, algorithm "
                         f"and array shapes; start a new run in another --log-dir to change them")
    try:
        config = _config_from_dict({**raw, "log_dir": str(log_dir), "resume": True})
    except TypeError as err:  # a field this version does not know (or lacks)
        raise ValueError(f"--resume: {path} does not fit this version's TrainConfig: {err}") from err
    if "reward_scale" in over:  # as in resolve_config: an explicit reward scale is also the SAC one
        config = dataclasses.replace(config, sac=dataclasses.replace(config.sac, reward_scale=over["reward_scale"]))
    return with_flags(config, **over)


def _asflag(name: str, value: Any) -> str:
    """Flag field `name` = `value` as it is typed on the command line (`--num-envs 4`, `--no-obstacles`)."""
    if isinstance(value, bool):
        return flag(name) if value else "--no-" + flag(name)[2:]
    if isinstance(value, (tuple, list)):
        return f"{flag(name)} {' '.join(str(v) for v in value)}"
    return f"{flag(name)} {value}"
