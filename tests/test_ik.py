"""Device IK: from random reachable end-effector targets it converges (checked with CPU MuJoCo forward
kinematics) and stays within the joint limits."""

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mopa_jax import envs
from mopa_jax.ik import (IKConfig, batch_joint_targets, ik_segment_action, ik_site,
                         make_ik_space, solve_ik)

NUM = 16


def _cpu_site(env, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CPU MuJoCo forward kinematics: the IK site's position (3,) and rotation matrix (3, 3)."""
    d = mujoco.MjData(env.mj_model)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(env.mj_model, d)
    site = ik_site(env)
    return d.site_xpos[site].copy(), d.site_xmat[site].reshape(3, 3).copy()


def _random_joints(env, key, num, spread=None):
    lo, hi = env.joint_limits[:, 0], env.joint_limits[:, 1]
    lo, hi = np.where(np.isfinite(lo), lo, -np.pi), np.where(np.isfinite(hi), hi, np.pi)
    if spread is not None:  # stay in the middle of the range (well inside the workspace)
        mid = 0.5 * (lo + hi)
        lo, hi = mid - spread * (mid - lo), mid + spread * (hi - mid)
    return np.asarray(jax.random.uniform(key, (num, env.dof), minval=lo, maxval=hi))


@functools.lru_cache(maxsize=None)
def _reset(env):
    """This file's own jitted batch reset of `env` (compiled once per task and batch; eager: ~20 s). Not the
    env tests' shared `compile_reset` program: these batch sizes would add signatures to it, and the env tests
    check that their shared functions hold one program each."""
    from mopa_jax.rollout import reset_envs

    return jax.jit(functools.partial(reset_envs, env))


def _states(env, key, num):
    return _reset(env.physics_env)(jax.random.split(key, num), jnp.int32(env.horizon))


def _check(env, states, q_goal, result, pos_dims, tol, with_rotation=False):
    lo, hi = env.joint_limits[:, 0], env.joint_limits[:, 1]
    q = np.asarray(result.q)
    assert np.all(q >= lo - 1e-6) and np.all(q <= hi + 1e-6), "IK left the joint limits"
    qpos = np.asarray(states.mjx_data.qpos)
    ids = env.robot_qpos_ids
    for i in range(len(q)):
        goal_qpos, got_qpos = qpos[i].copy(), qpos[i].copy()
        goal_qpos[ids], got_qpos[ids] = q_goal[i], q[i]
        want, want_rot = _cpu_site(env, goal_qpos)
        got, got_rot = _cpu_site(env, got_qpos)
        assert np.linalg.norm(got[:pos_dims] - want[:pos_dims]) < tol, (i, got, want, float(result.error[i]))
        if with_rotation:
            angle = np.arccos(np.clip((np.trace(got_rot.T @ want_rot) - 1) / 2, -1, 1))
            assert angle < tol, (i, angle)


@functools.lru_cache(maxsize=None)
def _solve_2d(env):
    """The batched 2-D position IK with the default settings, one jitted function for the tests that use it."""
    return jax.jit(jax.vmap(functools.partial(solve_ik, env, target_quat=None, config=IKConfig(), pos_dims=2)))


def test_push2d_ik_reaches_random_fingertip_targets_within_limits():
    env = envs.make("push2d")
    states = _states(env, jax.random.PRNGKey(0), NUM)
    q_goal = _random_joints(env, jax.random.PRNGKey(1), NUM, spread=0.8)
    qpos = np.asarray(states.mjx_data.qpos)
    targets = []
    for i in range(NUM):
        full = qpos[i].copy()
        full[env.robot_qpos_ids] = q_goal[i]
        targets.append(_cpu_site(env, full)[0][:2])
    result = _solve_2d(env)(states.mjx_data, jnp.asarray(np.stack(targets), jnp.float32))
    assert np.all(np.asarray(result.error) < 0.01), np.asarray(result.error)
    _check(env, states, q_goal, result, pos_dims=2, tol=0.0105)


def test_push2d_ik_action_moves_the_fingertip_by_the_scaled_offset():
    env = envs.make("push2d")
    states = _states(env, jax.random.PRNGKey(2), NUM)
    space = make_ik_space(env, action_range=0.05, rot_weight=1.0)
    assert space.action_dim == 2
    u = jax.random.uniform(jax.random.PRNGKey(3), (NUM, 2), minval=-1, maxval=1)
    result_q = batch_joint_targets(env, space, states.mjx_data, u)  # the rollout's IK (one program per layout)
    qpos = np.asarray(states.mjx_data.qpos)
    for i in range(NUM):
        start = _cpu_site(env, qpos[i])[0][:2]
        full = qpos[i].copy()
        full[env.robot_qpos_ids] = np.asarray(result_q[i])
        moved = _cpu_site(env, full)[0][:2]
        want = np.clip(start + 0.05 * np.asarray(u[i]), -0.41, 0.41)
        assert np.linalg.norm(moved - want) < 0.0105


def test_unreachable_targets_stay_within_joint_limits():
    env = envs.make("push2d")
    states = _states(env, jax.random.PRNGKey(4), 4)
    far = jnp.array([[2.0, 0.0], [0.0, -2.0], [-3.0, 3.0], [0.0, 0.0]])
    result = _solve_2d(env)(states.mjx_data, far)
    lo, hi = env.joint_limits[:, 0], env.joint_limits[:, 1]
    q = np.asarray(result.q)
    assert np.all(np.isfinite(q)) and np.all(q >= lo - 1e-6) and np.all(q <= hi + 1e-6)
    assert np.all(np.asarray(result.error[:3]) > 0.5)  # out of reach: no false convergence


@pytest.mark.slow
def test_sawyer_ik_reaches_random_poses_within_limits():
    env = envs.make("sawyer_push")
    states = _states(env, jax.random.PRNGKey(5), 8)
    init_q = np.asarray(states.mjx_data.qpos[:, env.robot_qpos_ids])
    # Reachable poses near the start (as the policy's actions are): 0.3 rad per joint at most.
    q_goal = np.clip(init_q + np.asarray(jax.random.uniform(jax.random.PRNGKey(6), init_q.shape, minval=-0.3,
                                                            maxval=0.3)),
                     env.joint_limits[:, 0], env.joint_limits[:, 1])
    qpos = np.asarray(states.mjx_data.qpos)
    pos, quat = [], []
    for i in range(len(q_goal)):
        full = qpos[i].copy()
        full[env.robot_qpos_ids] = q_goal[i]
        p, mat = _cpu_site(env, full)
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, mat.reshape(-1))
        pos.append(p)
        quat.append(q)
    solve = jax.jit(jax.vmap(lambda d, p, q: solve_ik(env, d, p, q, IKConfig(rot_weight=1.0), pos_dims=3)))
    result = solve(states.mjx_data, jnp.asarray(np.stack(pos), jnp.float32), jnp.asarray(np.stack(quat), jnp.float32))
    assert np.all(np.asarray(result.error) < 0.01), np.asarray(result.error)
    _check(env, states, q_goal, result, pos_dims=3, tol=0.0105, with_rotation=True)


# ---- reused segments of MoPA-SAC IK paths ---------------------------------------------------------

def test_push2d_segment_action_is_the_fingertip_move_and_ik_reproduces_it():
    env = envs.make("push2d")
    states = _states(env, jax.random.PRNGKey(7), NUM)
    space = make_ik_space(env, action_range=0.1, rot_weight=1.0)
    q_a = np.asarray(states.mjx_data.qpos[:, env.robot_qpos_ids])
    q_b = np.clip(q_a + np.asarray(jax.random.uniform(jax.random.PRNGKey(8), q_a.shape, minval=-0.15, maxval=0.15)),
                  env.joint_limits[:, 0], env.joint_limits[:, 1])
    waypoints = jnp.asarray(np.stack([q_a, q_b], axis=1), jnp.float32)  # (NUM, 2, dof)

    def one(data, w):
        return ik_segment_action(env, space, data, env.dq_step)(w, jnp.array([0]), jnp.array([1]))

    action, calls_planner = jax.jit(jax.vmap(one))(states.mjx_data, waypoints)
    np.testing.assert_array_equal(np.asarray(calls_planner[:, 0]), np.abs(q_b - q_a).max(axis=1) > env.dq_step)
    qpos = np.asarray(states.mjx_data.qpos)
    for i in range(NUM):
        full = qpos[i].copy()
        full[env.robot_qpos_ids] = q_b[i]
        want = (_cpu_site(env, full)[0][:2] - _cpu_site(env, qpos[i])[0][:2]) / 0.1
        np.testing.assert_allclose(np.asarray(action[i, 0]), want, atol=1e-4)
    # The IK from the segment's start with that action lands where the segment ends.
    inside = np.all(np.abs(np.asarray(action[:, 0])) <= 1.0, axis=1)
    assert inside.sum() >= NUM // 2
    result_q = batch_joint_targets(env, space, states.mjx_data, action[:, 0])
    for i in np.flatnonzero(inside):
        full, got = qpos[i].copy(), qpos[i].copy()
        full[env.robot_qpos_ids], got[env.robot_qpos_ids] = q_b[i], np.asarray(result_q[i])
        assert np.linalg.norm(_cpu_site(env, got)[0][:2] - _cpu_site(env, full)[0][:2]) < 0.0105


def test_sawyer_segment_action_is_the_grip_site_displacement_and_rotation():
    env = envs.make("sawyer_lift")
    states = _states(env, jax.random.PRNGKey(9), 4)
    space = make_ik_space(env, action_range=0.2, rot_weight=1.0)
    assert space.action_dim == 3 + 3 + env.gripper_dim
    q_a = np.asarray(states.mjx_data.qpos[:, env.robot_qpos_ids])
    # Three waypoints: a small move (direct-sized) then a larger one.
    step = np.asarray(jax.random.uniform(jax.random.PRNGKey(10), q_a.shape, minval=-1.0, maxval=1.0))
    path = np.stack([q_a, q_a + 0.02 * step, q_a + 0.2 * step], axis=1)
    path = np.clip(path, env.joint_limits[:, 0], env.joint_limits[:, 1])

    gripper = jnp.array([[0.9], [-0.4], [0.0], [1.0]])  # the command each env executed along its path

    def one(data, w, g):
        return ik_segment_action(env, space, data, env.dq_step, g)(w, jnp.array([0, 0, 1]), jnp.array([1, 2, 2]))

    action, calls_planner = jax.jit(jax.vmap(one))(states.mjx_data, jnp.asarray(path, jnp.float32), gripper)
    action = np.asarray(action)
    np.testing.assert_array_equal(np.asarray(calls_planner),
                                  [[np.abs(path[i, k] - path[i, n]).max() > env.dq_step
                                    for n, k in ((0, 1), (0, 2), (1, 2))] for i in range(len(path))])
    # Gripper entries: the executed command (not 0, which on Lift means "hold the fingers").
    np.testing.assert_array_equal(action[..., 6:], np.broadcast_to(np.asarray(gripper)[:, None, :], (4, 3, 1)))
    qpos = np.asarray(states.mjx_data.qpos)
    for i in range(len(path)):
        for j, (n, k) in enumerate(((0, 1), (0, 2), (1, 2))):
            a, b = qpos[i].copy(), qpos[i].copy()
            a[env.robot_qpos_ids], b[env.robot_qpos_ids] = path[i, n], path[i, k]
            (pa, ra), (pb, rb) = _cpu_site(env, a), _cpu_site(env, b)
            np.testing.assert_allclose(action[i, j, :3], (pb - pa) / 0.2, atol=1e-3)
            rel = rb @ ra.T  # world-frame rotation taking the start orientation to the end's
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, rel.reshape(-1))
            rotvec = np.zeros(3)
            mujoco.mju_quat2Vel(rotvec, quat, 1.0)
            np.testing.assert_allclose(action[i, j, 3:6], rotvec / 0.2, atol=1e-3)
