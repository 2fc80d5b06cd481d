"""Typed configuration: the per-task MoPA presets of the paper's hyperparameter table and the planner's settings.

`TaskPreset` holds what the paper's appendix table lists per task (Yamada et al. 2020, appendix B, Table 1:
action dim, reward scale, dq_step, dq_mp, omega, M, horizon) and the task's `PlannerConfig`: the motion
planner's settings, whose per-task constants (time limit, RRT range, invalid-target back-off, contact
threshold, joint margin) are the original code's defaults (clvrai/mopa-rl, `config/pusher.py` for 2D Push,
`config/sawyer.py` for the Sawyer tasks; docs/ORIGINAL_CODE.md). Where the paper and the original scripts disagree on a
method hyperparameter we take the paper's table and name the script value in the preset's docstring;
every value can be overridden (`mopa_jax.envs.make(name, omega=0.5)` or `--omega 0.5`, `--planner-range 0.2`).

The settings groups validate themselves with errors that name their command-line flag (`check`, `flag_of`):
a group has a `FLAG_PREFIX` ("planner_": field `workers` is `--planner-workers`) unless a field's metadata
names its flag ("flag").
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

PLANNER_ALGORITHMS = ("rrt_connect", "rrt_star")
INVALID_TARGETS = ("backoff", "naive")


def flag(name: str) -> str:
    """The command-line flag of a flag field name: "planner_workers" -> "--planner-workers"."""
    return "--" + name.replace("_", "-")


def flag_of(group: Any, name: str) -> str:
    """The flag field name (`--td3-policy-delay` -> "td3_policy_delay") of field `name` of settings `group`:
    `FLAG_PREFIX + name` unless the field's metadata names it ("flag")."""
    f = next(f for f in dataclasses.fields(group) if f.name == name)
    return f.metadata.get("flag", group.FLAG_PREFIX + name)


def check(group: Any, name: str, ok: bool, requirement: str) -> None:
    """Raise a ValueError naming the flag of `group.name` unless `ok`."""
    if not ok:
        flat = flag_of(group, name)
        raise ValueError(f"{flat} must be {requirement} ({flag(flat)}), got {getattr(group, name)}")


def check_choice(group: Any, name: str, choices: tuple[str, ...]) -> None:
    """Raise a ValueError naming the flag and the valid values unless `group.name` is one of `choices`."""
    value = getattr(group, name)
    if value not in choices:
        flat = flag_of(group, name)
        raise ValueError(f"unknown {flat} {value!r} ({flag(flat)}); valid: {', '.join(choices)}")


def check_joint_steps(dq_step: float, dq_mp: float, omega: float) -> None:
    """Raise a ValueError unless 0 < dq_step < dq_mp and 0 <= omega < 1 (the MoPA action space, paper Eq. 1)."""
    if not dq_step > 0:
        raise ValueError(f"dq_step must be > 0, got {dq_step}")
    if not dq_mp > dq_step:
        raise ValueError(f"dq_mp must be > dq_step ({dq_step}), got {dq_mp}")
    if not 0.0 <= omega < 1.0:
        raise ValueError(f"omega must be in [0, 1), got {omega}")


@dataclass(frozen=True)
class PlannerConfig:
    """Every setting of the motion planner (MoPA algos): the pool's and the planning constants of a task.

    The pool's settings are host only (no device program depends on them); the constants go into the task's
    `PlannerSpec` (`Env.planner_spec`). Flags `--planner-<name>`, and `--invalid-target`, `--ith-step-size`,
    `--ith-trials`, `--contact-threshold`, `--joint-margin`.

    Attributes:
      workers: planner processes (0 = one per CPU core).
      algorithm: "rrt_connect" or "rrt_star" (the paper's planner ablation, appendix C).
      simplify: shortcut RRT paths (paper Sec. 3.5, default); `--no-planner-simplify` uses the raw RRT-Connect
        paths as the original code did (clvrai/mopa-rl, `motion_planners/sampling_based_planner.py`).
      invalid_target: "backoff" (the paper's invalid-target handling, appendix B) or "naive" (an invalid goal
        fails and the robot stays in place, the paper's ablation).
      time_limit: seconds for one RRT-Connect solve.
      iterations: RRT iterations of one solve in the trainer's reproducible mode (`--reproducible`), which counts
        where the time limit would time (OMPL's termination condition evaluated once per iteration); on 2D Reach
        on a 2-core CPU an iteration costs ~30 us (20,000 ~ 0.6 s) and the solved queries take at most ~1,100.
      range: RRT-Connect range (max edge length).
      ith_step_size: invalid-target back-off step (Euclidean, rad).
      ith_trials: maximum number of back-off steps.
      contact_threshold: planner validity threshold on contact distance (negative = allowed depth, m).
      joint_margin: clip margin inside joint limits for a planner start (rad).
    """

    FLAG_PREFIX: ClassVar[str] = "planner_"

    workers: int = 0
    algorithm: str = "rrt_connect"
    simplify: bool = True
    invalid_target: str = field(default="backoff", metadata={"flag": "invalid_target"})
    time_limit: float = 1.0
    iterations: int = 20_000
    range: float = 0.1
    ith_step_size: float = field(default=0.02, metadata={"flag": "ith_step_size"})
    ith_trials: int = field(default=100, metadata={"flag": "ith_trials"})
    contact_threshold: float = field(default=-0.002, metadata={"flag": "contact_threshold"})
    joint_margin: float = field(default=0.001, metadata={"flag": "joint_margin"})

    def __post_init__(self) -> None:
        check(self, "workers", self.workers >= 0, ">= 0")
        check_choice(self, "algorithm", PLANNER_ALGORITHMS)
        check_choice(self, "invalid_target", INVALID_TARGETS)
        check(self, "time_limit", self.time_limit > 0, "> 0")
        check(self, "iterations", self.iterations >= 1, ">= 1")
        check(self, "range", self.range > 0, "> 0")
        check(self, "ith_step_size", self.ith_step_size > 0, "> 0")
        check(self, "ith_trials", self.ith_trials >= 0, ">= 0")
        check(self, "joint_margin", self.joint_margin >= 0, ">= 0")

    def replace(self, **overrides) -> "PlannerConfig":
        """A copy with `overrides` applied; unknown names raise a ValueError listing the fields."""
        return _replace(self, overrides)


def _replace(obj: Any, overrides: dict[str, Any]) -> Any:
    valid = {f.name for f in dataclasses.fields(obj)}
    unknown = sorted(set(overrides) - valid)
    if unknown:
        raise ValueError(f"unknown {type(obj).__name__} field(s) {unknown}; valid: {sorted(valid)}")
    return dataclasses.replace(obj, **overrides)


@dataclass(frozen=True)
class TaskPreset:
    """MoPA-RL values for one task (paper Table 1, appendix B) and its planner settings.

    Attributes:
      dq_step: largest per-joint displacement executed directly in one env step (rad).
      dq_mp: largest per-joint displacement of a planner action (rad).
      omega: policy-output threshold between direct and planner actions (paper Eq. 1).
      reuse_m: number M of reused sub-segments per planned path.
      reward_scale: multiplies the reward inside the critic target.
      horizon: episode length in env steps.
      total_steps: the paper's training budget in env steps.
      critic_layer_norm: a LayerNorm before each hidden ReLU of the critics (`--critic-layer-norm`,
        `agents.networks.TwinQModule`). Not in the paper or the original code; on where a preset turns it on.
      planner: the motion planner's settings (`PlannerConfig`), with the task's planning constants.
    """

    dq_step: float
    dq_mp: float
    omega: float
    reuse_m: int
    reward_scale: float
    horizon: int
    total_steps: int
    critic_layer_norm: bool = False
    planner: PlannerConfig = field(default_factory=PlannerConfig)

    def __post_init__(self) -> None:
        check_joint_steps(self.dq_step, self.dq_mp, self.omega)
        if self.reuse_m < 0:
            raise ValueError(f"reuse_m must be >= 0, got {self.reuse_m}")
        if not self.reward_scale > 0:
            raise ValueError(f"reward_scale must be > 0, got {self.reward_scale}")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.total_steps < 0:
            raise ValueError(f"total_steps must be >= 0, got {self.total_steps}")
        if not isinstance(self.planner, PlannerConfig):
            raise TypeError(f"TaskPreset.planner must be a PlannerConfig, got {self.planner!r}")

    def replace(self, **overrides) -> "TaskPreset":
        """A copy with `overrides` applied (`planner=` a `PlannerConfig`); unknown names raise a ValueError
        listing the fields."""
        return _replace(self, overrides)


def push2d_preset() -> TaskPreset:
    """2D Push. Paper table: omega 0.7 (the original script, clvrai/mopa-rl `scripts/2d/mopa.sh`, ran 0.5), M 30,
    reward scale 0.2, T 400."""
    return TaskPreset(
        dq_step=0.1, dq_mp=1.0, omega=0.7, reuse_m=30, reward_scale=0.2, horizon=400, total_steps=1_000_000,
        planner=PlannerConfig(time_limit=1.0, range=0.2, ith_step_size=0.04, contact_threshold=-0.0015,
                              joint_margin=0.0),
    )


# Why Push, Assembly and 2D Reach turn `critic_layer_norm` on (not the paper's or the original code's critic): with
# the plain critics, MoPA-SAC's Q on Sawyer Assembly (1,024 envs, one H200) grew from 20 to 35,000 in 640k env steps
# while every episode's return was 0 (no return here exceeds 40 without the success bonus), alpha followed it to 50
# and the policy stopped taking direct actions; with the LayerNorm, Q stayed within 0-20 over 1M env steps and the
# policy kept taking direct actions (Push: Q within 35-67 over 400k). On 2D Reach the critic's value of the first
# decision then matches the return within 2% (21% under without) and all 10 seeds learn by 5,000 env steps (2 of
# 10 without; results/README.md). Lift and 2D Push are unmeasured: off.
_LAYER_NORM_CRITICS = True


def sawyer_push_preset() -> TaskPreset:
    """Sawyer Push. Paper table: reward scale 1.0 (the original script, clvrai/mopa-rl `scripts/3d/push/mopa.sh`,
    ran 0.8 with a 2 s planner limit). Critics with LayerNorm (`_LAYER_NORM_CRITICS`)."""
    return TaskPreset(dq_step=0.05, dq_mp=0.5, omega=0.7, reuse_m=15, reward_scale=1.0, horizon=250,
                      total_steps=1_500_000, critic_layer_norm=_LAYER_NORM_CRITICS)


def sawyer_lift_preset() -> TaskPreset:
    """Sawyer Lift (8-D action: 7 joints + gripper)."""
    return TaskPreset(dq_step=0.05, dq_mp=0.5, omega=0.5, reuse_m=15, reward_scale=0.5, horizon=250,
                      total_steps=1_500_000)


def sawyer_assembly_preset() -> TaskPreset:
    """Sawyer Assembly. Critics with LayerNorm (`_LAYER_NORM_CRITICS`)."""
    return TaskPreset(dq_step=0.05, dq_mp=0.5, omega=0.7, reuse_m=15, reward_scale=1.0, horizon=250,
                      total_steps=1_500_000, critic_layer_norm=_LAYER_NORM_CRITICS)


def reach2d_preset() -> TaskPreset:
    """2D Reach behind a wall (our task, not the paper's; `mopa_jax.envs.reach2d`): dq_step 0.2, dq_mp 1.2 (the goal
    poses above the wall lie within 1.2 rad per joint of the start), omega 0.5, M 15, horizon 60, reward scale 10
    (the SAC baseline's), contact threshold -5 mm, critics with LayerNorm (`_LAYER_NORM_CRITICS`). The budget,
    12,500 env steps, is the README quick start's (results/README.md has the curves)."""
    return TaskPreset(
        dq_step=0.2, dq_mp=1.2, omega=0.5, reuse_m=15, reward_scale=10.0, horizon=60, total_steps=12_500,
        critic_layer_norm=_LAYER_NORM_CRITICS,
        planner=PlannerConfig(time_limit=0.5, range=0.3, ith_step_size=0.05, contact_threshold=-0.005,
                              joint_margin=0.0),
    )


TASK_PRESETS = {
    "push2d": push2d_preset,
    "reach2d": reach2d_preset,
    "sawyer_push": sawyer_push_preset,
    "sawyer_lift": sawyer_lift_preset,
    "sawyer_assembly": sawyer_assembly_preset,
}
