"""What the motion planner needs to know about a task, as plain picklable data.

An `Env` produces a `PlannerSpec` (`env.planner_spec()`); planner worker processes rebuild a CPU
`mujoco.MjModel` from `mjcf_xml` so they never import JAX. It encodes the original's validity rule
(clvrai/mopa-rl, `motion_planners/src/mujoco_ompl_interface.cpp`, `MujocoStateValidityChecker::isValid`): no
contact deeper than `contact_threshold` except the ignored pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AttachedObject:
    """An object that moves rigidly with a robot body while grasped (paper Sec. 3.5, grasp-aware planning).

    Attributes:
      object_body: name of the object's body (it must have a free joint).
      gripper_body: name of the robot body it is held by.
    """

    object_body: str
    gripper_body: str


@dataclass(frozen=True)
class PlannerSpec:
    """Everything a planner worker needs, as plain data.

    Attributes:
      mjcf_xml: the task's MJCF as a string (the CPU twin of the MJX model).
      robot_qpos_ids: (dof,) qpos indices of the planned robot joints.
      joint_limits: (dof, 2) lower/upper limits; an unlimited joint has (-inf, inf) and is planned
        as an angle with no bounds (SO(2)-like).
      dq_step: largest per-joint step of the returned path (rad): one waypoint per env step.
      contact_threshold: a contact with dist <= this (m, negative = penetration) makes a state invalid.
      ignored_geom_pairs: pairs of geom names whose contacts never invalidate a state (e.g. the pushed
        object against the table); order within a pair does not matter.
      ignored_body_pairs: pairs of body names; a contact between any geom of the first body and any geom
        of the second is ignored (shorthand for many geom pairs, e.g. ("cube", "table")).
      attached: the graspable object, if the task has one; the planner request says whether it is held.
      time_limit: seconds for one RRT solve.
      planner_range: RRT range.
      ith_step_size: invalid-target back-off step (rad, Euclidean over the robot joints).
      ith_trials: maximum number of back-off steps.
      joint_margin: a start outside limits is clipped to [lo + margin, hi - margin].
      check_resolution: largest joint-space step (rad, Euclidean over the robot joints) between two
        validity checks along any motion: the straight-line shortcut, RRT edges and shortcuts alike
        (`resolution`; 0 = dq_step / 10), finer than the original's 0.8 * dq_step straight-line spacing.
    """

    mjcf_xml: str
    robot_qpos_ids: tuple[int, ...]
    joint_limits: np.ndarray
    dq_step: float
    contact_threshold: float
    ignored_geom_pairs: tuple[tuple[str, str], ...] = ()
    ignored_body_pairs: tuple[tuple[str, str], ...] = ()
    attached: AttachedObject | None = None
    time_limit: float = 1.0
    planner_range: float = 0.1
    ith_step_size: float = 0.02
    ith_trials: int = 100
    joint_margin: float = 0.0
    check_resolution: float = 0.0

    @property
    def dof(self) -> int:
        return len(self.robot_qpos_ids)

    @property
    def resolution(self) -> float:
        """Motion-check resolution (rad, Euclidean): `check_resolution` if set, else dq_step / 10.

        dq_step / 10 is 0.01 rad on 2D Push: a 0.01 rad joint-space step moves any point of that arm by at
        most sqrt(sum_j r_j^2) * 0.01 ~ 6.4 mm (r_j = 0.45, 0.35, 0.25, 0.15 m, the reach beyond joint j),
        far less than the 20 mm thickness of its thinnest obstacle or of its links, so no motion can jump
        across an obstacle between two checks, and an undetected penetration between checks is at most
        ~3 mm beyond `contact_threshold`. On the Sawyer tasks it is 0.005 rad.
        """
        return self.check_resolution if self.check_resolution > 0 else 0.1 * self.dq_step
