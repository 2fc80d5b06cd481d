"""Grasp-aware planning (paper Sec. 3.5: a held object is part of the robot) on a 2-link arm with a box."""

from __future__ import annotations

import numpy as np

from mopa_jax.planner import MotionPlanner, PlanStatus


def test_carried_object_is_planned_around_the_post_and_left_behind_otherwise(grasp_spec, recheck):
    planner = MotionPlanner(grasp_spec, seed=0)
    qpos = planner.checker.model.qpos0.copy()  # box just beyond the palm, elbow straight
    goal = np.array([np.pi / 2, 0.0])
    straight = np.stack([np.zeros(2), goal])
    carry = ("box", "hand")
    assert recheck(grasp_spec, qpos, straight) == []                        # the bare arm clears the post
    assert recheck(grasp_spec, qpos, straight, carry=carry) != []           # the carried box does not

    held = planner.plan(qpos, goal, attach=True)
    assert held.status is PlanStatus.PLANNED, held.reason                    # straight line rejected, replanned
    assert np.max(np.abs(held.path[:, 1])) > 0.3                             # it folds the elbow to pass
    assert recheck(grasp_spec, qpos, held.path, carry=carry) == []
    np.testing.assert_allclose(planner.checker.attached_object_qpos(held.path[-1])[2:5], [0.0, 0.67, 0.0],
                               atol=1e-9)                                    # the box arrives with the hand

    loose = planner.plan(qpos, goal, attach=False)
    assert loose.status is PlanStatus.INTERPOLATED                           # nothing to carry: straight line
    np.testing.assert_allclose(planner.checker.attached_object_qpos(loose.path[-1])[2:5], [0.67, 0.0, 0.0])
