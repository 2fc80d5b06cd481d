"""Typed configuration: the per-task MoPA presets of the paper's hyperparameter table.

`TaskPreset` holds what the paper's appendix table lists per task (Yamada et al. 2020, Table 2:
action dim, reward scale, dq_step, dq_mp, omega, M, horizon) plus the planner constants of the
original code (TASKS.md section 7). Where the paper and the original scripts disagree on a method
hyperparameter we take the paper's table and name the script value in the preset's docstring;
every value can be overridden (`mopa_jax.envs.make(name, omega=0.5)` or `--omega 0.5`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass


@dataclass(frozen=True)
class TaskPreset:
    """MoPA-RL values for one task (paper Table 2, TASKS.md section 7).

    Attributes:
      dq_step: largest per-joint displacement executed directly in one env step (rad).
      dq_mp: largest per-joint displacement of a planner action (rad).
      omega: policy-output threshold between direct and planner actions (paper Eq. 1).
      reuse_m: number M of reused sub-segments per planned path.
      reward_scale: multiplies the reward inside the critic target.
      horizon: episode length in env steps.
      total_steps: the paper's training budget in env steps.
      planner_time_limit: seconds for one RRT-Connect solve.
      planner_range: RRT-Connect range (max edge length).
      ith_step_size: invalid-target back-off step (Euclidean, rad).
      ith_trials: maximum number of back-off steps.
      contact_threshold: planner validity threshold on contact distance (negative = allowed depth, m).
      joint_margin: clip margin inside joint limits for a planner start (rad).
    """

    dq_step: float
    dq_mp: float
    omega: float
    reuse_m: int
    reward_scale: float
    horizon: int
    total_steps: int
    planner_time_limit: float = 1.0
    planner_range: float = 0.1
    ith_step_size: float = 0.02
    ith_trials: int = 100
    contact_threshold: float = -0.002
    joint_margin: float = 0.001

    def __post_init__(self) -> None:
        if not self.dq_step > 0:
            raise ValueError(f"dq_step must be > 0, got {self.dq_step}")
        if not self.dq_mp > self.dq_step:
            raise ValueError(f"dq_mp must be > dq_step ({self.dq_step}), got {self.dq_mp}")
        if not 0.0 <= self.omega < 1.0:
            raise ValueError(f"omega must be in [0, 1), got {self.omega}")
        if self.reuse_m < 0:
            raise ValueError(f"reuse_m must be >= 0, got {self.reuse_m}")
        if not self.reward_scale > 0:
            raise ValueError(f"reward_scale must be > 0, got {self.reward_scale}")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.total_steps < 0:
            raise ValueError(f"total_steps must be >= 0, got {self.total_steps}")
        if not self.planner_time_limit > 0:
            raise ValueError(f"planner_time_limit must be > 0, got {self.planner_time_limit}")

    def replace(self, **overrides) -> "TaskPreset":
        """A copy with `overrides` applied; unknown names raise a ValueError listing the fields."""
        valid = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - valid)
        if unknown:
            raise ValueError(f"unknown TaskPreset field(s) {unknown}; valid: {sorted(valid)}")
        return dataclasses.replace(self, **overrides)


def push2d_preset() -> TaskPreset:
    """2D Push. Paper table: omega 0.7 (the original script ran 0.5), M 30, reward scale 0.2, T 400."""
    return TaskPreset(
        dq_step=0.1, dq_mp=1.0, omega=0.7, reuse_m=30, reward_scale=0.2, horizon=400,
        total_steps=1_000_000, planner_time_limit=1.0, planner_range=0.2, ith_step_size=0.04,
        contact_threshold=-0.0015, joint_margin=0.0,
    )


def sawyer_push_preset() -> TaskPreset:
    """Sawyer Push. Paper table: reward scale 1.0 (the original script ran 0.8 with a 2 s planner limit)."""
    return TaskPreset(dq_step=0.05, dq_mp=0.5, omega=0.7, reuse_m=15, reward_scale=1.0, horizon=250,
                      total_steps=1_500_000)


def sawyer_lift_preset() -> TaskPreset:
    """Sawyer Lift (8-D action: 7 joints + gripper)."""
    return TaskPreset(dq_step=0.05, dq_mp=0.5, omega=0.5, reuse_m=15, reward_scale=0.5, horizon=250,
                      total_steps=1_500_000)


def sawyer_assembly_preset() -> TaskPreset:
    """Sawyer Assembly."""
    return TaskPreset(dq_step=0.05, dq_mp=0.5, omega=0.7, reuse_m=15, reward_scale=1.0, horizon=250,
                      total_steps=1_500_000)


def reach2d_preset() -> TaskPreset:
    """2D Reach behind a wall (our task, not the paper's; `mopa_jax.envs.reach2d`): dq_step 0.2, dq_mp 1.2 (the goal
    poses above the wall lie within 1.2 rad per joint of the start), omega 0.5, M 15, horizon 60, reward scale 10
    (the SAC baseline's), contact threshold -5 mm. The budget, 12,500 env steps, is the README quick start's:
    there MoPA-SAC's eval success was 1.0 on seeds 0-2 (results/README.md)."""
    return TaskPreset(
        dq_step=0.2, dq_mp=1.2, omega=0.5, reuse_m=15, reward_scale=10.0, horizon=60, total_steps=12_500,
        planner_time_limit=0.5, planner_range=0.3, ith_step_size=0.05, contact_threshold=-0.005, joint_margin=0.0,
    )


TASK_PRESETS = {
    "push2d": push2d_preset,
    "reach2d": reach2d_preset,
    "sawyer_push": sawyer_push_preset,
    "sawyer_lift": sawyer_lift_preset,
    "sawyer_assembly": sawyer_assembly_preset,
}
