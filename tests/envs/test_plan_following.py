"""The original's plan-following controller on the Sawyer tasks (clvrai/mopa-rl,
`rl/mopa_rollouts.py`; `rollout.plan_follow_target`).

A real planner path (9 waypoints, joints moving 0.033-0.05 rad per waypoint) from a reset state is executed
one waypoint per env step through the task's compiled MJX step (tests/envs/conftest.py: no new compile).
Row 0 follows it with the original's rule q_des,k = q_des,k-1 + clip(w_k - q, +-dq_step); row 1, from the
same state, targets each waypoint itself (what the collector did before).

Measured end errors (rad): joints that move below dq_step per waypoint end 0.0002-0.008 rad from the goal
with the rule (0.007-0.039 without; Lift's shoulder joints j1, j2 0.027-0.032 either way, their lag
exceeding what the clip leaves). A joint that moves a full dq_step per waypoint, as the fastest joint of
every path resampled at dq_step does, gets the clipped increment +-dq_step on every step, so the rule
cannot lead the path: it ends ~0.044 rad short with or without the rule, in the original as well. Hence
the stated tolerance is dq_step on every joint, and the rule must leave less total lag. 2D Push has no
clip and runs the rule end to end in the trainer (tests/training/test_collect.py: within 0.01 rad of the path's end).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from mopa_jax.planner import MotionPlanner
from mopa_jax.rollout import plan_follow_target

# Largest joint error (rad) at the end of the path with the original's rule: one clipped step (dq_step).
END_TOLERANCE = 0.05
# The rule's summed end error over the joints, as a fraction of the plain waypoint targets' (measured
# 0.55 Push, 0.73 Lift, 0.55 Assembly).
LESS_TOTAL_LAG = 0.8
GOAL_MOVE = np.array([0.45, -0.3, 0.3, 0.4, -0.45, 0.4, 0.45])  # rad, within dq_mp = 0.5 per joint


@pytest.mark.parametrize("name", ["sawyer_push", "sawyer_lift", "sawyer_assembly"])
def test_a_planned_path_ends_at_its_goal(name, get_compiled):
    c = get_compiled(name)
    env = c.env
    s = c.reset_seed(4)
    qpos = np.repeat(np.asarray(s.mjx_data.qpos[:1], np.float64), c.batch, axis=0)
    s = c.with_qpos(s, qpos)  # every row starts from row 0's reset state, at rest
    ids = env.robot_qpos_ids
    q0 = qpos[0, ids]
    lo, hi = env.joint_limits[:, 0], env.joint_limits[:, 1]
    plan = MotionPlanner(env.planner_spec(), seed=0).plan(qpos[0], np.clip(q0 + GOAL_MOVE, lo, hi))
    assert plan.success and plan.num_steps >= 9, (plan.status, plan.num_steps, plan.reason)
    gripper = np.zeros((c.batch, env.gripper_dim), np.float32)
    q_des = jnp.asarray(qpos[:, ids], jnp.float32)  # the measured joints at the decision
    for waypoint in plan.path[1:]:
        q = s.mjx_data.qpos[:, ids]
        w = jnp.broadcast_to(jnp.asarray(waypoint, jnp.float32), q.shape)
        q_des = plan_follow_target(env, q, w, q_des)
        joints = jnp.concatenate([q_des[:1], w[1:]])  # row 0: the original's rule; the others: the waypoint
        s = c.step(s, jnp.concatenate([joints, jnp.asarray(gripper)], axis=-1))
        assert not np.any(np.asarray(s.done))
    error = np.abs(np.asarray(s.mjx_data.qpos[:2][:, ids]) - plan.path[-1])  # (2, 7): rule, plain
    assert error[0].max() < END_TOLERANCE, (name, error)
    assert error[0].sum() < LESS_TOTAL_LAG * error[1].sum(), (name, error)
    assert np.all(error[0] <= error[1] + 2e-3), (name, error)  # no joint ends farther than without the rule
