"""2D Reach behind a wall (mopa_jax/envs/reach2d.py): lean model, servo, wall, reset, reward, scripted solution."""

from __future__ import annotations

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mopa_jax.envs import make, reach2d, scripted
from mopa_jax.envs.lean import candidate_pairs, contact_budget

NAME = "reach2d"


def _names(m, pairs):
    return {frozenset(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in p) for p in pairs}


def test_lean_model_is_small_and_keeps_every_reachable_pair():
    lean, full = make(NAME), make(NAME, physics="full")
    assert lean.n_substeps == 10 and lean.control_dt == pytest.approx(0.5)
    assert full.n_substeps == 250 and full.control_dt == pytest.approx(0.5)
    lean_pairs = _names(lean.mj_model, candidate_pairs(lean.mj_model))
    full_pairs = _names(full.mj_model, candidate_pairs(full.mj_model))
    # Only link0 - wall is dropped: the wall's nearest point is 0.165 m from the base, link0 reaches 0.11 m.
    assert full_pairs - lean_pairs == {frozenset(("link0", "wall"))} and lean_pairs < full_pairs
    assert contact_budget(lean.mj_model)["pairs"] == 9


def _step_and_hold(env, steps=4):
    d = reach2d.cpu_reset(env, env.initial_qpos())
    target = d.qpos[env.robot_qpos_ids] + np.array([0.2, -0.2, 0.2, -0.2])
    err, speed = [], []
    for _ in range(steps):
        reach2d.cpu_step(env, d, target)
        err.append(float(np.abs(d.qpos[env.robot_qpos_ids] - target).max()))
        speed.append(float(np.abs(d.qvel[env.robot_qvel_ids]).max()))
    return np.array(err), np.array(speed)


@pytest.mark.parametrize("physics", ["lean", "full"])
def test_servo_tracks_a_step_and_does_not_ring(physics):
    """A dq_step move is 87% done after one env step and settles without oscillating while the target is held."""
    err, speed = _step_and_hold(make(NAME, physics=physics))
    assert err[0] < 0.035 and err[-1] < 1e-3
    assert np.all(np.diff(speed) < 0) and speed[-1] < 1e-3, speed  # velocity decays monotonically step to step


def test_lean_matches_full_model_on_cpu():
    """Random direct steps from reset states: the lean model's joints stay close to the full model's."""
    lean, full = make(NAME), make(NAME, physics="full")
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(3):
        qpos = lean.cpu_reset_qpos(rng)
        dl, df = reach2d.cpu_reset(lean, qpos), reach2d.cpu_reset(full, qpos)
        for _ in range(15):
            target = dl.qpos[lean.robot_qpos_ids] + lean.dq_step * rng.uniform(-1, 1, 4)
            reach2d.cpu_step(lean, dl, target)
            reach2d.cpu_step(full, df, target)
            worst = max(worst, float(np.abs(dl.qpos[:4] - df.qpos[:4]).max()))
    assert worst < 0.02, worst


def test_wall_blocks_the_direct_swing():
    """Swinging the stretched arm towards the goal presses it against the wall's underside: the tip stays below it."""
    env = make(NAME)
    d = reach2d.cpu_reset(env, env.initial_qpos())
    for _ in range(10):
        reach2d.cpu_step(env, d, d.qpos[env.robot_qpos_ids] + np.array([env.dq_step, 0, 0, 0]))
    tip = d.site_xpos[env.fingertip_site]
    assert tip[1] < 0.088 and d.qpos[0] > 0.3  # it moved, and the wall (y >= 0.088) stopped it
    assert reach2d.cpu_reward(env, d)["dist_fingertip_goal"] > 0.09


def test_reset_state_and_reward(get_compiled):
    c = get_compiled(NAME)
    s = c.reset_seed(0)
    qpos = np.asarray(s.mjx_data.qpos)
    goal = qpos[:, list(c.env.target_qpos)]
    assert np.all(goal >= reach2d.GOAL_LOW - 1e-6) and np.all(goal <= reach2d.GOAL_HIGH + 1e-6)
    assert np.all(np.abs(qpos[:, c.env.robot_qpos_ids]) <= reach2d.QPOS_NOISE + 1e-6)
    tip = np.asarray(s.mjx_data.site_xpos[:, c.env.fingertip_site, :2])
    obs = np.asarray(s.obs)
    np.testing.assert_allclose(obs[:, 12:14], tip, atol=1e-6)
    np.testing.assert_allclose(obs[:, 16:18], goal - tip, atol=1e-6)
    # One held step: reward is -0.1 times the distance (no success from the start pose).
    s1 = c.step(s, jnp.asarray(qpos[:, c.env.robot_qpos_ids]))
    d = np.asarray(s1.reward_terms["dist_fingertip_goal"])
    np.testing.assert_allclose(np.asarray(s1.reward), -reach2d.DISTANCE_WEIGHT * d, rtol=1e-6)
    assert np.all(d > 0.15) and not np.any(np.asarray(s1.success))
    for i in range(c.batch):
        data = reach2d.cpu_reset(c.env, np.asarray(s1.mjx_data.qpos[i], np.float64))
        assert data.ncon == 0  # the start pose touches nothing
        assert reach2d.cpu_reward(c.env, data)["dist_fingertip_goal"] == pytest.approx(float(d[i]), abs=1e-5)


def test_scripted_solution_reaches_the_goal(get_compiled):
    """One planner path round the wall's end to an IK pose on the goal solves the task, on CPU and on MJX."""
    c = get_compiled(NAME)
    s = c.reset_seed(1)
    qpos = np.asarray(s.mjx_data.qpos, np.float64)
    targets = []
    for i in range(c.batch):
        t, plan = scripted.scripted_solution(c.env, qpos[i], seed=i)
        assert plan.success and len(t) <= c.env.horizon
        _, log = scripted.run_cpu(c.env, qpos[i], t)
        assert log[-1]["success"], (i, log[-1])
        targets.append(t)
    # The same targets on the batched MJX env (padded by holding the last one).
    steps = max(len(t) for t in targets)
    padded = np.stack([np.concatenate([t, np.repeat(t[-1:], steps - len(t), 0)]) for t in targets])
    done = np.zeros(c.batch, bool)
    for k in range(steps):
        s = c.step(s, jnp.asarray(padded[:, k]))
        done |= np.asarray(s.success)
    assert done.all()
