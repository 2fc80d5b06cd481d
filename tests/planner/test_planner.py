"""MotionPlanner on push2d (real OMPL, real MuJoCo): each status, invalid goals, failures, paths, inputs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mopa_jax.planner import MotionPlanner, PlanStatus, resample_path

STEP_TOL = 1e-9


def _assert_executable(result, spec, start, goal):
    path = result.path
    assert path.dtype == np.float64 and path.shape[1] == spec.dof
    np.testing.assert_allclose(path[0], start, atol=1e-12)
    np.testing.assert_allclose(path[-1], goal, atol=1e-12)
    np.testing.assert_allclose(result.goal, goal, atol=1e-12)
    assert np.max(np.abs(np.diff(path, axis=0))) <= spec.dq_step + STEP_TOL


@pytest.fixture(scope="module")
def planner(push2d_spec):
    # A seeded solve is the same search whatever the time limit, as long as it finishes; the known planned
    # query takes ~20k checks (~0.4 s on an idle 2-core CPU), so 5 s keeps it from timing out under load.
    return MotionPlanner(push2d_spec, seed=0, time_limit=5.0)


def test_planned_path_is_collision_free_under_dense_recheck(planner, push2d_spec, push2d_qpos, push2d_queries,
                                                              recheck):
    start, goal = np.zeros(4), push2d_queries.planned
    assert recheck(push2d_spec, push2d_qpos, np.stack([start, goal])), "the straight line must cross an obstacle"
    solves = planner.num_solves
    result = planner.plan(push2d_qpos, goal, seed=11)
    assert result.status is PlanStatus.PLANNED, result.reason
    assert not result.goal_adjusted and result.solver_calls == 1 and planner.num_solves == solves + 1
    _assert_executable(result, push2d_spec, start, goal)
    assert recheck(push2d_spec, push2d_qpos, result.path, step=0.01) == []
    assert 0 < result.solve_time < result.plan_time <= planner.time_limit + 0.5
    assert result.num_checks > 0


def test_unlimited_joint_path_is_continuous(planner, push2d_spec, push2d_qpos, push2d_queries, recheck):
    """joint0 is unlimited: a start 2 pi away plans in the caller's angle, with no wrap-around jump."""
    qpos = push2d_qpos.copy()
    qpos[0] = 2 * np.pi
    goal = push2d_queries.planned + np.array([2 * np.pi, 0, 0, 0])
    result = planner.plan(qpos, goal, seed=11)
    assert result.status is PlanStatus.PLANNED, result.reason
    _assert_executable(result, push2d_spec, qpos[:4], goal)
    assert np.all(np.abs(result.path[:, 0] - 2 * np.pi) < 2 * np.pi)
    assert recheck(push2d_spec, qpos, result.path, step=0.02) == []


def test_free_straight_line_is_interpolated_without_ompl(planner, push2d_spec, push2d_qpos, push2d_queries):
    solves = planner.num_solves
    result = planner.plan(push2d_qpos, push2d_queries.free)
    assert result.status is PlanStatus.INTERPOLATED
    assert planner.num_solves == solves and result.solver_calls == 0 and result.solve_time == 0.0
    _assert_executable(result, push2d_spec, np.zeros(4), push2d_queries.free)
    steps = np.diff(result.path, axis=0)
    np.testing.assert_allclose(steps, np.broadcast_to(steps[0], steps.shape), atol=1e-12)  # evenly on the line
    assert len(steps) == int(np.ceil(0.5 / push2d_spec.dq_step - 1e-9))


def test_goal_within_dq_step_is_direct(planner, push2d_qpos):
    goal = np.array([0.05, -0.08, 0.02, 0.0])
    result = planner.plan(push2d_qpos, goal)
    assert result.status is PlanStatus.DIRECT
    np.testing.assert_allclose(result.path, [np.zeros(4), goal])


def test_goal_in_obstacle_is_backed_off_and_naive_fails(push2d_spec, push2d_qpos, push2d_queries, recheck):
    requested = push2d_queries.in_obstacle
    assert recheck(push2d_spec, push2d_qpos, requested[None]), "the requested goal must be in collision"
    result = MotionPlanner(push2d_spec, invalid_target="backoff").plan(push2d_qpos, requested)
    assert result.status is PlanStatus.GOAL_ADJUSTED and result.goal_adjusted, result.reason
    _assert_executable(result, push2d_spec, np.zeros(4), result.goal)
    assert recheck(push2d_spec, push2d_qpos, result.path) == []
    # Backed off along the line to the start in whole steps of ith_step_size.
    backed = np.linalg.norm(requested - result.goal) / push2d_spec.ith_step_size
    assert backed == pytest.approx(round(backed)) and 1 <= round(backed) <= push2d_spec.ith_trials
    on_line = np.linalg.norm(result.goal) + np.linalg.norm(requested - result.goal)
    assert on_line == pytest.approx(np.linalg.norm(requested))

    naive = MotionPlanner(push2d_spec, invalid_target="naive").plan(push2d_qpos, requested)
    assert naive.status is PlanStatus.FAILED and "invalid goal" in naive.reason
    assert naive.path.shape == (1, 4) and naive.solver_calls == 0


def test_goal_out_of_limits_is_clipped_and_start_is_clipped(push2d_spec, push2d_qpos):
    limits = np.array(push2d_spec.joint_limits, np.float64)
    limits[3] = (-1.0, 1.0)
    planner = MotionPlanner(dataclasses.replace(push2d_spec, joint_limits=limits))
    result = planner.plan(push2d_qpos, np.array([0.0, 0.0, 0.0, 1.5]))
    assert result.status is PlanStatus.GOAL_ADJUSTED and result.goal_adjusted
    np.testing.assert_allclose(result.goal, [0.0, 0.0, 0.0, 1.0])
    qpos = push2d_qpos.copy()
    qpos[3] = 1.3  # start outside the limit: clipped to the limit (joint_margin is 0 on push2d)
    result = planner.plan(qpos, np.array([0.0, 0.0, 0.0, 0.5]))
    assert result.status is PlanStatus.INTERPOLATED
    np.testing.assert_allclose(result.path[0], [0.0, 0.0, 0.0, 1.0])


def test_disconnected_goal_fails_within_time_limit(rigid_arm_spec, push2d_qpos, push2d_queries, recheck):
    goal = push2d_queries.enclosed
    assert recheck(rigid_arm_spec, push2d_qpos, goal[None]) == [], "the goal itself must be valid"
    result = MotionPlanner(rigid_arm_spec, seed=0).plan(push2d_qpos, goal)
    assert result.status is PlanStatus.FAILED and "no exact solution" in result.reason
    assert result.path.shape == (1, 4) and result.solver_calls == 1
    assert result.plan_time < rigid_arm_spec.time_limit + 0.3


def test_invalid_start_fails(planner, push2d_qpos, push2d_queries):
    qpos = push2d_qpos.copy()
    qpos[:4] = push2d_queries.in_obstacle
    result = planner.plan(qpos, np.zeros(4))
    assert result.status is PlanStatus.FAILED and "start state invalid" in result.reason
    assert "obstacle2_geom" in result.reason


def test_bad_input_raises(planner, push2d_spec, push2d_qpos):
    with pytest.raises(ValueError, match="shape"):
        planner.plan(push2d_qpos[:5], np.zeros(4))
    with pytest.raises(ValueError, match="shape"):
        planner.plan(push2d_qpos, np.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        planner.plan(push2d_qpos, np.array([0.0, np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="attached"):
        planner.plan(push2d_qpos, np.zeros(4), attach=True)
    with pytest.raises(ValueError, match="rrt_connect"):
        MotionPlanner(push2d_spec, algorithm="prm")
    with pytest.raises(ValueError, match="backoff"):
        MotionPlanner(push2d_spec, invalid_target="ignore")


def test_seeded_plans_repeat_and_rrt_star_is_selectable(grasp_spec):
    planner = MotionPlanner(grasp_spec)
    qpos = planner.checker.model.qpos0.copy()
    goal = np.array([np.pi / 2, 0.0])
    first = planner.plan(qpos, goal, attach=True, seed=3)
    again = planner.plan(qpos, goal, attach=True, seed=3)
    assert first.status is PlanStatus.PLANNED
    np.testing.assert_array_equal(first.path, again.path)

    star = MotionPlanner(grasp_spec, algorithm="rrt_star", time_limit=0.5).plan(qpos, goal, attach=True, seed=3)
    assert star.status is PlanStatus.PLANNED, star.reason
    assert star.solve_time == pytest.approx(0.5, abs=0.2)  # RRT* uses its whole budget


def test_resample_path_hand_computed():
    path = np.array([[0.0, 0.0], [0.25, 0.0], [0.25, -0.1]])
    out = resample_path(path, 0.1)
    np.testing.assert_allclose(out, [[0, 0], [0.25 / 3, 0], [0.5 / 3, 0], [0.25, 0], [0.25, -0.1]])
    # Repeated vertices are dropped; a path that never moves keeps two rows.
    np.testing.assert_allclose(resample_path(np.array([[0.0], [0.0], [0.05]]), 0.1), [[0.0], [0.05]])
    np.testing.assert_allclose(resample_path(np.array([[0.3], [0.3]]), 0.1), [[0.3], [0.3]])


def test_an_iteration_limited_solve_ends_on_its_count_not_the_clock(push2d_spec, push2d_qpos, push2d_queries):
    """With `max_iterations` the solve ignores the time limit (the known planned query, ~0.4 s of RRT-Connect, is
    solved under a 1 ms limit, with the path of a generous limit) and fails after its iterations, naming them."""
    goal = push2d_queries.planned
    timed = MotionPlanner(push2d_spec, time_limit=10.0).plan(push2d_qpos, goal, seed=11)
    counted = MotionPlanner(push2d_spec, time_limit=1e-3, max_iterations=50_000).plan(push2d_qpos, goal, seed=11)
    assert timed.status is counted.status is PlanStatus.PLANNED
    assert counted.solve_time > 1e-3
    np.testing.assert_array_equal(counted.path, timed.path)
    short = MotionPlanner(push2d_spec, max_iterations=1).plan(push2d_qpos, goal, seed=11)
    assert short.status is PlanStatus.FAILED and "within 1 iterations" in short.reason
    with pytest.raises(ValueError, match="max_iterations"):
        MotionPlanner(push2d_spec, max_iterations=0)
